"""The main loop's heartbeat, as the supervisor sees it: a hung process is found by its silence.

A node's main loop calls ``beat()`` every turn (``Node.running``). At most once a second it touches the
file the launcher named in ``FEWHUG_WATCHDOG_FILE`` (the launcher kills and restarts a child whose file
is older than ``bus.watchdog_s``) and, under systemd (``NOTIFY_SOCKET``, ``Type=notify``), tells systemd
``WATCHDOG=1`` (``WatchdogSec=``). The HTTP metrics thread never beats: only the loop that does the work.
"""

from __future__ import annotations

import os
import socket
import time

ENV_FILE = "FEWHUG_WATCHDOG_FILE"
_EVERY_S = 1.0
_last = 0.0


def _notify(message: bytes) -> None:
    address = os.environ.get("NOTIFY_SOCKET")
    if not address:
        return
    if address.startswith("@"):
        address = "\0" + address[1:]  # an abstract socket
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        try:
            sock.sendto(message, address)
        except OSError:
            pass  # systemd gone: nothing to tell


def beat() -> None:
    """The main loop is alive (cheap: does real work at most once a second)."""
    global _last
    now = time.monotonic()
    if now - _last < _EVERY_S:
        return
    _last = now
    path = os.environ.get(ENV_FILE)
    if path:
        try:
            os.utime(path)
        except FileNotFoundError:
            try:
                with open(path, "a"):
                    pass
            except OSError:
                pass  # the supervisor's directory is gone or full: its watchdog sees the silence
        except OSError:
            pass
    _notify(b"WATCHDOG=1")


def ready() -> None:
    """The node serves (after ``Node.announce``): systemd's ``Type=notify`` start is complete."""
    _notify(b"READY=1")
