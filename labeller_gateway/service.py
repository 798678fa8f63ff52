"""``fewhug gateway``: the label gateway process (web app + bus intake + outbox).

Bus in: label requests -> rendered, stored questions; learner status -> the admin learning curve.
Bus out: committed answers, from the outbox in id order (seq = answer id, so a resend after a
crash is dropped by the selector's deduplicator); operator selector controls and weights; an
audit entry for every admin action. Bus in, besides: the operator CLI's audit entries, kept with
the gateway's own in the database's audit table (the admin page's history).
Writes OUT/gateway.json (mode 0600) with the URLs to share (invite link, admin page with its token).
"""

from __future__ import annotations

import collections
import io
import json
import logging
import os
import secrets
import socket
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import uvicorn

from fewhug import atomic
from fewhug.bus import metrics
from fewhug.bus.codec import (
    ActorControl,
    ActorState,
    AuditEntry,
    DistanceReply,
    DistanceRequest,
    LabelAnswer,
    LabelRequest,
    LearnerStatus,
    SelectorControl,
    SelectorVersions,
)
from fewhug.bus.keys import GATEWAY_PREFIX
from fewhug.config import GatewayConfig, TrainConfig
from fewhug.labeller_gateway.app import create_app
from fewhug.labeller_gateway.intake import QuestionIntake
from fewhug.labeller_gateway.store import LabelStore
from fewhug.node import Channels, Node

if TYPE_CHECKING:
    from fewhug.bus.session import Bus  # (not imported to run: Zenoh starts threads on import)

log = logging.getLogger("fewhug.gateway")


class GatewayBus:
    """The admin API's view of the bus (see ``app.BusLinks``), through a node's channels (the gateway node's, or
    a bare session's). With a ``store``, the audit entries of other senders (the operator CLI's) are kept in its
    audit table beside the admin page's own."""

    def __init__(self, node: Channels | Bus, env_task, goal, store: LabelStore | None = None,
                 gateway_id: str = "gateway"):
        self.node = node if isinstance(node, Channels) else Channels(node, gateway_id)
        self.task = env_task
        self.goal = goal
        self.store = store
        self.sender = self.node.sender  # this life's: its own audit echo is skipped
        self.curve: collections.deque[dict] = collections.deque(maxlen=2000)
        """The learner's statuses, one point per env-step count (the admin page's learning curve)."""
        self.node.listen("learner_status", self._on_status)
        if store is not None:
            self.node.listen("audit", self._on_audit)

    def _on_audit(self, key, msg: AuditEntry) -> None:
        if msg.sender != self.sender and self.store is not None:
            self.store.add_audit(msg.action, msg.operator, msg.target, at=msg.at, sender=msg.sender, published=True)

    def audit(self, action: str, operator: str, target: str, at: float) -> None:
        self.node.publish("audit", AuditEntry(action, operator, at, target, self.sender), block=True)

    def _on_status(self, key, msg: LearnerStatus) -> None:
        if not self.curve or self.curve[-1]["env_steps"] != msg.env_steps:
            self.curve.append({"env_steps": msg.env_steps, "success_rate": msg.success_rate,
                               "policy_version": msg.policy_version})

    def versions(self) -> dict | None:
        reply: SelectorVersions | None = self.node.ask("selector_versions", timeout=0.5)
        if reply is None:
            return None
        return {"versions": reply.versions, "active": reply.active, "pinned": reply.pinned}

    def control(self, action: str, version: int | None) -> None:
        self.node.publish("selector_control", SelectorControl(action, version), block=True)

    def weight(self, annotator_id: str, weight: float) -> None:
        # an annotator's labels reach the selector under their annotator id as the labeller id
        self.node.publish("selector_control", SelectorControl("weight", labeller_id=annotator_id, weight=weight),
                          block=True)

    def actors(self) -> list[dict]:
        """Every actor's state and control rate (robot-time operation)."""
        states: list[ActorState] = self.node.ask_all("actor_state", timeout=0.5)
        return sorted((s.__dict__ for s in states), key=lambda s: s["actor_id"])

    def actor_control(self, action: str, actor_id: str) -> None:
        self.node.publish("actor_control", ActorControl(action, actor_id, "gateway-admin"), block=True)

    def learning_curve(self) -> list[dict]:
        # successive statuses repeat the last evaluation; keep the points where it changed
        points, last = [], None
        for p in list(self.curve):
            if p["success_rate"] != last:
                points.append(p)
                last = p["success_rate"]
        if self.curve and (not points or points[-1] is not self.curve[-1]):
            points.append(self.curve[-1])
        return points

    def heatmap_png(self) -> bytes | None:
        from fewhug import plots

        try:
            self.task.heatmap_grid(2)
        except (NotImplementedError, AttributeError):
            return None
        info = self.versions()
        if info is None:
            return None
        version = info["active"]

        def distance(states, goal):
            reply: DistanceReply | None = self.node.ask("selector_distance", DistanceRequest(states=states, goal=goal),
                                                        timeout=2.0, version=version)
            if reply is None:
                raise RuntimeError("the selector did not answer")
            return reply.distances

        buf = io.BytesIO()
        try:
            plots.distance_heatmap(self.task, distance, self.goal, buf, f"selector v{version}", n=40,
                                   units="learned f(s, g): unitless, only its order matters")
        except RuntimeError:
            return None
        return buf.getvalue()


def admin_token_from(gateway_json: Path) -> str | None:
    """The admin token in a gateway.json's admin_url (``.../admin#token=...``), if there is one."""
    try:
        url = json.loads(gateway_json.read_text())["admin_url"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return url.partition("#token=")[2] or None


def choose_admin_token(store: LabelStore, configured: str | None, gateway_json: Path) -> str:
    """The admin token this start accepts (the store keeps its hash): the configured one
    (--gateway.admin-token), else the previous gateway.json's if it matches the stored hash, else a new
    one. (A token that a gateway from before issue 38 kept in clear, in a file readable by all, is
    dropped: ``set_admin_token`` erases it, and a new one is made.)

    The database holds only the hash, so a restart cannot re-derive the token: it reads it back from
    OUT/gateway.json (mode 0600, where the operator finds the admin link anyway). That keeps one copy of
    the secret on disk rather than adding a token file; without gateway.json a restart makes a new one."""
    if configured:
        store.set_admin_token(configured)
        return configured
    previous = admin_token_from(gateway_json)
    if previous and store.is_admin_token(previous):
        return previous
    return store.rotate_admin_token()


def publish_pending_audit(store: LabelStore, links: GatewayBus) -> None:
    """Put on the bus the audit entries of this database that are not there yet: a rotation by
    ``fewhug gateway rotate-admin-token`` (another process, with no bus), so the recording holds it too."""
    pending = store.unpublished_audit()
    for e in pending:
        links.audit(e["action"], e["operator"], e["target"], e["at"])
    store.mark_audit_published([e["id"] for e in pending])


def write_admin_url(gateway_json: Path, token: str) -> str:
    """Put the admin URL with ``token`` into gateway.json (0600); returns it."""
    info = json.loads(gateway_json.read_text())
    info["admin_url"] = f"{info['url']}/admin#token={token}"
    atomic.write_json(gateway_json, info, mode=0o600)
    return info["admin_url"]


def rotate_admin_token(db: Path, gateway_json: Path | None, operator: str) -> str:
    """``fewhug gateway rotate-admin-token``: a new token in the database (a running gateway refuses the old
    one from its next request), gateway.json's admin_url rewritten, the rotation audited; returns the
    admin URL (just ``/admin#token=...`` when there is no gateway.json)."""
    if not db.exists():
        raise FileNotFoundError(f"no gateway database at {db}")
    if gateway_json is not None and gateway_json.exists() and "url" not in json.loads(gateway_json.read_text()):
        raise ValueError(f"{gateway_json} has no url: not a gateway's")  # (before the old token is gone)
    store = LabelStore(db)
    try:
        token = store.rotate_admin_token()
        store.add_audit("rotate_admin_token", operator)
    finally:
        store.close()
    if gateway_json is not None and gateway_json.exists():
        return write_admin_url(gateway_json, token)
    return f"/admin#token={token}"


def _bind(host: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # restart at once after a crash
    sock.bind((host, port))
    sock.listen(1024)
    sock.set_inheritable(True)
    return sock


def run_outbox(store: LabelStore, publisher, wake: threading.Event, stop: threading.Event,
               batch_s: float = 0.05, sender: str = "") -> None:
    """Publish committed answers in id order; mark each batch sent only after its puts. Waiting
    ``batch_s`` between batches costs the selector 50 ms and saves a commit per answer. ``sender``: the
    gateway's id with its store's nonce (the answer ids count within that store)."""
    while not stop.is_set():
        rows = store.unsent()
        for r in rows:
            publisher.publish(LabelAnswer(  # (the store's column keeps its name: stored databases have it)
                question_id=r["question_id"], labeller_id=r["annotator_id"], seq=r["id"], answer=r["answer"],
                left_is_a=r["left_is_a"], goal=r["goal"], state_a=r["state_a"], state_b=r["state_b"],
                sender=sender))
        store.mark_sent([r["id"] for r in rows])
        if rows:
            stop.wait(batch_s)
        else:
            wake.wait(0.5)
            wake.clear()


def open_store(g: GatewayConfig, out: Path) -> LabelStore:
    """The gateway's database, with the configured invites (a generated one if it has none)."""
    store = LabelStore(g.db or out / "labels.sqlite", g.question_timeout_s, g.lease_grace_s)
    for token in g.invite_tokens:
        store.add_invite(token, note="config")
    if not store.invites():
        store.add_invite(note="generated")
    return store


class GatewayNode(Node):
    """The label gateway's process: the web app (a thread), the outbox (a thread), and a main loop that
    stores the label requests heard as questions, exports the gauges, publishes the audit entries not on
    the bus yet and checkpoints the database. Ends when stopped or when the web server stops."""

    role = "gateway"

    def __init__(self, cfg: TrainConfig, stop_event: threading.Event | None = None):
        from fewhug.builder import env_info, make_env
        from fewhug.bus.spec import run_spec

        g = cfg.gateway
        self.out = Path(cfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.store = open_store(g, self.out)
        admin_token = choose_admin_token(self.store, g.admin_token, self.out / "gateway.json")
        env = make_env(cfg)
        task = env.unwrapped
        info = env_info(env, cfg.seed)
        self.intake = QuestionIntake(self.store, g.image_px, g.gold_fraction, np.random.default_rng(cfg.seed + 11))
        gateway_id = f"{GATEWAY_PREFIX}{g.port or 'auto'}"  # its answers' key: the router lets only the gateway use it
        super().__init__(cfg, gateway_id, spec=run_spec(cfg, info, weights=False), stop_event=stop_event)  # no torch
        self.links = GatewayBus(self, task, info.goal, self.store, gateway_id)
        self.requests: collections.deque[LabelRequest] = collections.deque()
        """Label requests heard and not stored yet."""
        self.intake_wake, self.outbox_wake = threading.Event(), threading.Event()
        self.listen("label_requests", self._on_request)
        self.answers = self.reliable_publisher("label_answers", labeller=gateway_id)
        self.app = self._app(task, admin_token)
        sock = self._bind_and_write_urls(admin_token)
        self.server = self._server()
        self.web = threading.Thread(target=self.server.run, kwargs={"sockets": [sock]}, name="http", daemon=True)
        self.outbox = self._outbox(gateway_id)
        self.last_gauges = self.last_checkpoint = 0.0

    def _on_request(self, key, req: LabelRequest) -> None:
        self.requests.append(req)
        self.intake_wake.set()

    def _app(self, task, admin_token: str):
        code_secret = self.store.meta("completion_secret", lambda: secrets.token_hex(16))
        gateway_json = self.out / "gateway.json"
        return create_app(self.cfg.gateway, self.store, self.intake, None, task.label_instructions, links=self.links,
                          oracle=task.oracle_distance, code_secret=code_secret, on_answer=self.outbox_wake.set,
                          on_admin_token=lambda token: write_admin_url(gateway_json, token))

    def _bind_and_write_urls(self, admin_token: str) -> socket.socket:
        """Bind the web port and write OUT/gateway.json (0600: the admin URL carries the token); the socket."""
        g, store = self.cfg.gateway, self.store
        sock = _bind(g.host, g.port)
        base = f"http://{g.host}:{sock.getsockname()[1]}"
        urls = {"url": base, "invite_url": f"{base}/?invite={store.invites()[0]}", "invite": store.invites()[0],
                "admin_url": f"{base}/admin#token={admin_token}", "db": str(store.path), "pid": os.getpid()}
        atomic.write_json(self.out / "gateway.json", urls, mode=0o600)
        log.warning("label gateway at %s\n  share: %s\n  admin: %s\n  answers: %s", base, urls["invite_url"],
                    urls["admin_url"], store.path)
        return sock

    def _server(self) -> uvicorn.Server:
        # uvicorn (>= 0.29) takes signals only when it runs in the main thread; here it runs in "http", so the
        # CLI's signal thread keeps SIGTERM/SIGINT
        return uvicorn.Server(uvicorn.Config(self.app, log_level="warning", access_log=False, lifespan="off",
                                             timeout_graceful_shutdown=2))

    def _outbox(self, gateway_id: str) -> threading.Thread:
        # the seqs are the store's answer ids: a restart resends them as the same sender (deduplicated), a new
        # store starts again from 1 as another
        sender = f"{gateway_id}@{self.store.meta('bus_sender', lambda: secrets.token_hex(8))}"
        return threading.Thread(target=run_outbox, args=(self.store, self.answers, self.outbox_wake, self.stop_event),
                                kwargs={"sender": sender}, name="outbox", daemon=True)

    def announce(self) -> None:
        """Announced, then serving: the web server and the outbox start."""
        super().announce()
        self.web.start()
        self.outbox.start()

    def tick(self) -> bool | None:
        if not self.web.is_alive():
            return False
        if self.store_requests():
            self.app.state.wakeups.notify_hungry()
        if time.monotonic() - self.last_gauges > 1.0:
            c = self.store.counts()
            metrics.GATEWAY_QUEUE.set(c["queue_depth"])
            metrics.GATEWAY_OUTBOX.set(c["outbox_pending"])
            metrics.GATEWAY_ANNOTATORS.set(c["active_annotators"])
            publish_pending_audit(self.store, self.links)
            self.last_gauges = time.monotonic()
        if time.monotonic() - self.last_checkpoint > 1.0:  # often, so each one is small
            self.store.checkpoint()
            self.last_checkpoint = time.monotonic()
        self.intake_wake.wait(0.2)
        self.intake_wake.clear()
        return None

    def store_requests(self) -> int:
        """Store the requests heard since the last turn as questions; how many were new."""
        batch = [self.requests.popleft() for _ in range(len(self.requests))]
        try:
            return self.intake.add_many(batch)  # one commit for the batch
        except Exception:  # a request for an env or kwargs this gateway cannot draw: try one by one
            added = 0
            for req in batch:
                try:
                    added += self.intake.add(req)
                except Exception:
                    log.exception("dropped label request %s", req.question_id)
            return added

    def close(self) -> None:
        """Stop the web server, then the outbox, then the bus session and the database."""
        self.server.should_exit = True
        if self.web.is_alive():
            self.web.join(timeout=5)
        self.stop_event.set()
        self.outbox_wake.set()
        if self.outbox.is_alive():
            self.outbox.join(timeout=5)
        super().close()
        self.store.close()


def run_gateway(cfg: TrainConfig, stop_event: threading.Event | None = None) -> None:
    GatewayNode(cfg, stop_event).run()
