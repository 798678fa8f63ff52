"""The main loop's heartbeat, as the supervisor sees it: a hung process is found by its silence.

A node's main loop calls ``beat()`` every turn (``Node.running``), and so do the long phases it runs (an
evaluation, a selector's training round). At most once a second it touches the file the launcher named in
``FEWHUG_WATCHDOG_FILE`` (the launcher kills and restarts a child whose file is older than ``bus.watchdog_s``)
and, under systemd (``NOTIFY_SOCKET``, ``Type=notify``), tells systemd ``WATCHDOG=1`` (``WatchdogSec=``). The
HTTP metrics thread never beats: only the loop that does the work. ``ready()`` says the node serves (systemd's
start is complete), ``stopping()`` that its loop has ended. ``also_beat(fn)`` adds what else a beat sets (the
node's ``fewhug_heartbeat_timestamp`` metric: one heartbeat for the supervisor and for Prometheus alike).
"""

from __future__ import annotations

import os
import socket
import time
from typing import Callable

ENV_FILE = "FEWHUG_WATCHDOG_FILE"
_EVERY_S = 1.0
_last = 0.0
_also: list[Callable[[], None]] = []


def also_beat(fn: Callable[[], None]) -> None:
    """Call ``fn`` with every beat that does its work (at most once a second)."""
    _also.append(fn)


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
    for fn in _also:
        fn()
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


def stopping() -> None:
    """The main loop has ended and no more beats come: what is left (a summary, plots, closing) ends the process.
    The file then says so (the launcher gives it ``bus.stop_grace_s`` to end, not the heartbeat's limit), and systemd
    hears ``STOPPING=1`` (its stop timeout, not the watchdog's, then applies)."""
    path = os.environ.get(ENV_FILE)
    if path:
        try:
            with open(path, "w") as f:
                f.write("stopping\n")
        except OSError:
            pass  # the supervisor's directory is gone or full: it sees the silence
    _notify(b"STOPPING=1")


def ready() -> None:
    """The node serves (after ``Node.announce``): systemd's ``Type=notify`` start is complete."""
    _notify(b"READY=1")
