"""The one base every role's process subclasses: a bus session, the channels it uses, a main loop.

A role's process is a ``Node`` subclass (``LearnerNode``, ``SelectorNode``, ``ActorNode``,
``LabellerNode``, ``GatewayNode``, ``RecorderNode``) whose state is fields. It builds its algorithm
(the plain classes ``fewhug train`` drives too: ``learner.loop``, ``selector.loop``, ``actors.loop``),
asks for the channels it uses by name (``listen`` / ``serve``; ``fewhug.bus.channels`` says what
travels on each, and the Bus drops anything else, so no callback checks a type), and implements
``tick()``, one turn of its main loop. ``run()`` announces the node (its liveliness token is what the
launcher, the census and Prometheus see), calls ``tick()`` while it runs, beating the heartbeat the
supervisor's watchdog reads, and closes. The CLI starts each node under ``stop_on_signals()``, so
SIGTERM / SIGINT end the loop (``fewhug.stopping``).
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any, Callable

from fewhug import watchdog
from fewhug.bus import metrics
from fewhug.bus.channels import ROLES, channel
from fewhug.bus.keys import incarnation
from fewhug.config import TrainConfig
from fewhug.stopping import StopEvent

#: exit code of a role that asks for the whole run to stop (the supervisor does not restart it)
EXIT_FATAL = 3

# a beat from a long phase (an evaluation, a selector round) moves the heartbeat metric too, so
# FewhugHeartbeatStale and the supervisor's watchdog hear the same loop
watchdog.also_beat(lambda: metrics.HEARTBEAT.set(time.time()))


class Channels:
    """A bus session spoken through the channels table (``fewhug.bus.channels``), as one sender: what a ``Node``
    is built on, and what a tool holding a bare session uses (``Channels(bus, ident)``)."""

    def __init__(self, bus, ident: str):
        self.bus = bus
        self.keys = bus.keys
        self.sender = incarnation(ident)
        """This life's sender name, ``<id>@<nonce>``: a restarted process never collides with its former self."""
        self.incarnation = self.sender.split("@", 1)[1]

    def key(self, name: str, **segments) -> str:
        """The key of channel ``name`` with ``segments`` filled (a segment not given: every one, ``*``)."""
        return self.keys.key(name, **segments)

    def listen(self, name: str, callback: Callable[[str, Any], None], **segments) -> None:
        """``callback(key, msg)`` for every well-formed message on channel ``name`` (reliably where it is)."""
        self.bus.subscribe(self.key(name, **segments), callback, reliable=channel(name).reliable)

    def serve(self, name: str, handler: Callable, **segments) -> None:
        """Answer queries on channel ``name``: ``handler(request)``, or ``handler(key, request)`` where the key has
        a segment left open (a version, an id)."""
        with_key = any(part not in segments for part in channel(name).segments)
        self.bus.queryable(self.key(name, **segments), handler, with_key=with_key)

    def publish(self, name: str, msg, block: bool = False, **segments) -> None:
        self.bus.publish(self.key(name, **segments), msg, block=block)

    def reliable_publisher(self, name: str, **segments):
        """A recovering publisher on channel ``name`` (trajectories, answers: what must survive a router restart)."""
        return self.bus.reliable_publisher(self.key(name, **segments))

    def ask(self, name: str, request=None, timeout: float = 1.0, **segments):
        """The first good reply to a query on channel ``name``, or None."""
        return self.bus.query(self.key(name, **segments), request, timeout=timeout)

    def ask_all(self, name: str, request=None, timeout: float = 1.0, **segments) -> list:
        return self.bus.query_all(self.key(name, **segments), request, timeout=timeout)


class Node(Channels):
    """One process of the run: a bus session, a metrics port, a liveliness token, a heartbeat and a stop event.

    Subclasses set ``role`` and implement ``tick()``; ``run()`` is their main loop. Used as it is (a role
    given), it is the bare session the router and the launcher hold."""

    role: str = ""
    """The role this node plays (``fewhug.bus.channels.ROLES``)."""

    def __init__(self, cfg: TrainConfig, ident: str, spec=None, stop_event: threading.Event | None = None,
                 role: str | None = None, mode: str = "client", listen: str | None = None,
                 connect_timeout_s: float | None = None):
        from fewhug.bus.session import bus_from_config  # here: importing Zenoh starts threads (stop_on_signals)

        self.cfg, self.ident = cfg, ident
        self.role = role or self.role
        self.stop_event = stop_event or threading.Event()
        self.metrics_port = None if mode == "router" else metrics.serve_metrics(self.role)
        super().__init__(bus_from_config(cfg.bus, mode=mode, listen=listen, spec=spec,
                                         connect_timeout_s=connect_timeout_s, identity=self.role, ident=ident),
                         ident)  # an actor or labeller: its host's user, by its id
        self._last_census = 0.0

    # -- the main loop -----------------------------------------------------------------------------------
    def announce(self) -> None:
        """Declare this process alive on the bus (after its subscriptions: it is serving from now)."""
        self.bus.declare_alive(self.role, self.ident, self.metrics_port)
        watchdog.ready()

    def beat(self) -> None:
        """The heartbeat: the metric, and the supervisor's watchdog (``fewhug.watchdog``). Also for a wait that
        holds the main loop while the node is healthy (an operator's pause)."""
        metrics.HEARTBEAT.set(time.time())
        watchdog.beat()

    def running(self) -> bool:
        """One turn of the main loop: beat the heartbeat; False once asked to stop."""
        self.beat()
        return not self.stop_event.is_set()

    def tick(self) -> bool | None:
        """One turn of the main loop; False ends it (the node is done)."""
        raise NotImplementedError

    def finish(self) -> Any:
        """After the main loop, before closing: what ``run()`` returns."""
        return None

    def run(self) -> Any:
        """Announce, tick while running, finish, close."""
        try:
            self.announce()
            while self.running():
                if self.tick() is False:
                    break
            watchdog.stopping()  # no more beats: the supervisor gives what is left bus.stop_grace_s
            if isinstance(self.stop_event, StopEvent):  # and so does the signal's grace (fewhug.stopping)
                self.stop_event.grace_s = max(self.stop_event.grace_s, self.cfg.bus.stop_grace_s)
            return self.finish()
        finally:
            self.close()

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

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
