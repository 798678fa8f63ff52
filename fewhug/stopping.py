"""Stopping a process cleanly on SIGTERM / SIGINT. Imports nothing but the standard library, on purpose: call
``stop_on_signals()`` before anything else is imported, since a library that starts native threads (numpy's
OpenBLAS, Zenoh) would give them the signal unblocked, and the process would die without closing its files."""

from __future__ import annotations

import os
import signal
import threading
import time


class StopEvent(threading.Event):
    """Set by SIGTERM / SIGINT; the process exits anyway ``grace_s`` after the signal (a node whose main loop has
    ended raises it to ``bus.stop_grace_s``: the learner's summary and plots)."""

    def __init__(self, grace_s: float):
        super().__init__()
        self.grace_s = grace_s


def stop_on_signals(grace_s: float = 10.0) -> StopEvent:
    """A threading.Event set by SIGTERM / SIGINT, so nodes close their Zenoh session cleanly.

    The signals are taken by a thread of their own (sigwait), not by a Python handler, which
    would only run once the main thread is back in Python: a call blocked inside Zenoh (say,
    waiting for a router that died) would never see it. If a clean stop takes longer than
    ``grace_s``, the process exits anyway: no orphan outlives its launcher. Call it first, before
    anything (Zenoh's import) starts threads that would take the signal.
    """
    event = StopEvent(grace_s)
    signals = {signal.SIGTERM, signal.SIGINT}
    signal.pthread_sigmask(signal.SIG_BLOCK, signals)  # threads started from here on inherit the mask

    def wait_for_signal():
        signal.sigwait(signals)
        event.set()
        start = time.monotonic()
        while time.monotonic() - start < event.grace_s:  # read each time: the grace may be raised meanwhile
            time.sleep(0.1)
        os._exit(143)

    threading.Thread(target=wait_for_signal, name="stop-signal", daemon=True).start()
    return event
