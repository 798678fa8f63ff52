"""The one service base: what every role's process has, written once.

A role's service (learner, selector, actor, labeller, gateway, recorder, router) opens a
``Service``, sets up its subscriptions and queryables on ``service.bus``, calls ``announce()``
once it can serve (its liveliness token is what the launcher, the census and Prometheus see),
and loops ``while service.running():`` (which beats the heartbeat). Closing it closes the bus
session. The CLI starts each role under ``stop_on_signals()``, so SIGTERM / SIGINT end the loop.
The role's algorithm is not here: it lives in plain classes (``learner.loop``, ``selector.loop``,
``actors.rollout``) that ``fewhug train`` drives too.
"""

from __future__ import annotations

import collections
import os
import signal
import threading
import time

from fewhug.bus import metrics
from fewhug.config import TrainConfig

#: exit code of a role that asks for the whole run to stop (the supervisor does not restart it)
EXIT_FATAL = 3

ROLES = ("learner", "selector", "actor", "labeller", "gateway", "recorder")


class Service:
    """A bus session, a metrics port, a liveliness token, a heartbeat and a stop event."""

    def __init__(self, cfg: TrainConfig, role: str, ident: str, spec=None, stop_event: threading.Event | None = None,
                 mode: str = "client", listen: str | None = None, connect_timeout_s: float | None = None):
        from fewhug.bus.session import bus_from_config  # here: importing Zenoh starts threads (stop_on_signals)

        self.cfg, self.role, self.ident = cfg, role, ident
        self.stop_event = stop_event or threading.Event()
        self.metrics_port = None if mode == "router" else metrics.serve_metrics(role)
        self.bus = bus_from_config(cfg.bus, mode=mode, listen=listen, spec=spec, connect_timeout_s=connect_timeout_s,
                                   identity=role, ident=ident)  # an actor or labeller: its host's user, by its id
        self.keys = self.bus.keys
        self._last_census = 0.0

    def announce(self) -> None:
        """Declare this process alive on the bus (after its subscriptions: it is serving from now)."""
        self.bus.declare_alive(self.role, self.ident, self.metrics_port)

    def running(self) -> bool:
        """One turn of the main loop: beat the heartbeat; False once asked to stop."""
        metrics.HEARTBEAT.set(time.time())
        return not self.stop_event.is_set()

    def census(self, every_s: float = 2.0) -> None:
        """Export the alive processes by role (``fewhug_alive_processes``), at most every ``every_s``: distinct
        (role, id), so an id holding two tokens counts once (``Bus.alive`` leaves out tokens of another shape)."""
        if time.monotonic() - self._last_census < every_s:
            return
        processes = {(role, ident) for role, ident, _port in self.bus.alive(timeout=0.2)}
        roles = collections.Counter(role for role, _ident in processes)
        for role in ROLES:
            metrics.ALIVE.labels(role).set(roles.get(role, 0))
        self._last_census = time.monotonic()

    def close(self) -> None:
        self.bus.close()

    def __enter__(self) -> Service:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def stop_on_signals(grace_s: float = 10.0) -> threading.Event:
    """A threading.Event set by SIGTERM / SIGINT, so services close their Zenoh session cleanly.

    The signals are taken by a thread of their own (sigwait), not by a Python handler, which
    would only run once the main thread is back in Python: a call blocked inside Zenoh (say,
    waiting for a router that died) would never see it. If a clean stop takes longer than
    ``grace_s``, the process exits anyway: no orphan outlives its launcher. Call it first, before
    anything (Zenoh's import) starts threads that would take the signal.
    """
    event = threading.Event()
    signals = {signal.SIGTERM, signal.SIGINT}
    signal.pthread_sigmask(signal.SIG_BLOCK, signals)  # threads started from here on inherit the mask

    def wait_for_signal():
        signal.sigwait(signals)
        event.set()
        time.sleep(grace_s)
        os._exit(143)

    threading.Thread(target=wait_for_signal, name="stop-signal", daemon=True).start()
    return event
