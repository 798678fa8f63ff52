"""The selector's process: learns f from labels on the bus, serves breadcrumbs, asks questions.

``SelectorNode`` drives the same ``SelectorLoop`` as ``fewhug train`` (``selector/loop.py``): each turn of
its main loop is one ``SelectorLoop.step``; this file only adapts it to the bus: answers arrive on it,
questions and versions go out on it. Training runs in the main loop; breadcrumbs are served from a separate
copy of the *active* version, so a training round never blocks an actor and a hot swap (promote / pin /
rollback) is one pointer change under a lock.
"""
from __future__ import annotations

import collections
import copy
import logging
import threading
import time
import uuid
from pathlib import Path
from typing import cast

import numpy as np
import torch

from fewhug.builder import env_info, make_env
from fewhug.bus import metrics
from fewhug.bus.codec import (
    BreadcrumbReply,
    BreadcrumbRequest,
    DistanceReply,
    DistanceRequest,
    LabelAnswer,
    LabelRequest,
    SelectorControl,
    SelectorSnapshot,
    SelectorVersions,
    TrajectoryMsg,
    state_dict_to_numpy,
    trajectory_from_msg,
)
from fewhug.bus.session import Deduplicator
from fewhug.bus.spec import run_spec
from fewhug.config import TrainConfig
from fewhug.demos import demo_trajectories
from fewhug.nets import pick_device
from fewhug.node import Node
from fewhug.selector.breadcrumbs import RememberedDistance
from fewhug.selector.loop import SelectorLoop, candidate_buffer
from fewhug.selector.model import GoalSelector, net_distance
from fewhug.selector.store import SelectorStore
from fewhug.types import Answer, Comparison

log = logging.getLogger("fewhug.selector")
KEEP_VERSIONS = 50


class VersionStore:
    """Immutable selector versions and which one actors are served (latest unless pinned).

    With a ``SelectorStore`` every version and the serving choice are kept durably; a restarted
    selector gets them back (``restore``), so a version number never names two nets."""

    def __init__(self, selector: GoalSelector, store: SelectorStore | None = None):
        self.template = selector.net
        self.store = store
        self.nets: dict[int, torch.nn.Module] = {}
        self.active: int = 0
        self.pinned = False
        self.history: list[int] = []
        self.lock = threading.Lock()
        if not self.restore(selector):
            self.add(selector.version, selector.net.state_dict())

    def restore(self, selector: GoalSelector) -> bool:
        """Load the held versions from the store; the selector continues from the newest. False if none."""
        saved = self.store.versions() if self.store else {}
        if not saved or self.store is None:
            return False
        active, pinned, history = self.store.serving()  # read first: adding the versions re-activates each
        for version, state in saved.items():
            self.add(version, state, persist=False)
        with self.lock:
            self.pinned, self.history = pinned, history
            self._activate(active if active in self.nets else max(self.nets), remember=False)
        selector.version = max(saved)
        selector.net.load_state_dict(saved[selector.version])
        return True

    def add(self, version: int, state_dict, labels_used: int = 0, persist: bool = True) -> None:
        net = copy.deepcopy(self.template)
        net.load_state_dict(state_dict)
        net.eval()
        if persist and self.store:
            self.store.add_version(version, state_dict, labels_used)
        with self.lock:
            self.nets[version] = net
            for old in sorted(self.nets)[:-KEEP_VERSIONS]:
                if old != self.active:
                    del self.nets[old]
            if not self.pinned:
                self._activate(version)

    def _activate(self, version: int, remember: bool = True) -> None:
        if version != self.active and remember:
            self.history.append(self.active)
        self.active = version
        metrics.SELECTOR_VERSION.set(version)
        if self.store:
            self.store.set_serving(self.active, self.pinned, self.history)

    def control(self, msg: SelectorControl) -> None:
        with self.lock:
            if msg.action in ("pin", "promote") and msg.version in self.nets:
                self.pinned = msg.action == "pin"
                self._activate(msg.version)
            elif msg.action == "rollback" and self.history:
                self.pinned = True
                self._activate(self.history.pop(), remember=False)
            elif msg.action == "latest":
                self.pinned = False
                self._activate(max(self.nets))
            else:
                log.warning("ignored selector control %s (versions held: %s)", msg, sorted(self.nets))

    def describe(self, _request=None) -> SelectorVersions:
        with self.lock:
            return SelectorVersions(versions=sorted(self.nets), active=self.active, pinned=self.pinned)

    def get(self, version: int) -> torch.nn.Module | None:
        with self.lock:
            return self.nets.get(version)

    def serving(self) -> tuple[int, torch.nn.Module]:
        with self.lock:
            return self.active, self.nets[self.active]


def comparison_of(m: LabelAnswer) -> Comparison:
    """The comparison a label answer gives (left and right as the person saw them)."""
    left, right = (m.state_a, m.state_b) if m.left_is_a else (m.state_b, m.state_a)
    return Comparison(left, right, m.goal, cast(Answer, m.answer), m.labeller_id)  # the spec checked it


class AnswerInbox:
    """Label answers as they come off the bus: a repeat of (sender incarnation, seq) (a resend after
    a reconnect or a gateway restart) is dropped; the first answer to a question is the one used.
    With a ``SelectorStore`` every answer is kept before it is queued, and ``restore`` gives back
    the used ones after a restart (their (sender, seq) marked seen)."""

    def __init__(self, store: SelectorStore | None = None):
        self.store = store
        self.dedup = Deduplicator("label_answer")
        self.answered: set[str] = set()
        self.queue: collections.deque[Comparison] = collections.deque()
        self.later_answers = 0

    def restore(self) -> list[LabelAnswer]:
        used = []
        for sender, msg, was_used in self.store.answers() if self.store else []:
            self.dedup.first_time(sender, msg.seq)
            self.answered.add(msg.question_id)
            if was_used:
                used.append(msg)
            else:
                self.later_answers += 1
        return used

    def offer(self, msg: LabelAnswer) -> bool:
        """True if ``msg`` is a new label to train on (then queued, as a comparison)."""
        sender = msg.sender or msg.labeller_id
        if not self.dedup.first_time(sender, msg.seq):
            return False
        metrics.LABELS_RECEIVED.labels(msg.labeller_id).inc()
        used = msg.question_id not in self.answered
        if self.store:
            self.store.add_answer(sender, msg, used)
        if not used:
            self.later_answers += 1
            return False
        self.answered.add(msg.question_id)
        self.queue.append(comparison_of(msg))
        return True


class RoundPacer:
    """At least ``interval_s`` between training rounds (``selector.min_round_interval_s``): with decoupled
    collection or an instant labeller, answers come so fast that the selector would train back to back and
    take a core from the actors; what arrives meanwhile goes into the next round."""

    def __init__(self, interval_s: float):
        self.interval_s = interval_s
        self.last: float | None = None

    def due(self) -> bool:
        return self.last is None or time.monotonic() - self.last >= self.interval_s

    def trained(self) -> None:
        self.last = time.monotonic()


class LabelRequests:
    """The run's labellers as the selector's loop asks them (``SelectorLoop.step``): each question goes out as a
    label request; its answer comes back later, off the bus (``AnswerInbox``), so none is given now."""

    labeller_id = "bus"

    def __init__(self, node: Node, selector: GoalSelector):
        self.node, self.selector = node, selector

    def answer(self, left: np.ndarray, right: np.ndarray, goal: np.ndarray) -> None:
        cfg, question = self.node.cfg, uuid.uuid4().hex[:12]
        self.node.publish("label_requests", LabelRequest(
            question_id=question, env=cfg.env, goal=goal, state_a=left, state_b=right,
            selector_version=self.selector.version, env_kwargs=cfg.env_kwargs), block=True, question=question)
        return None


class SelectorNode(Node):
    """The selector's process: a ``SelectorLoop`` fed from the bus, its versions kept and served.

    Trajectories and answers arrive on the bus's threads (``on_trajectory``, ``AnswerInbox.offer``); the main
    loop (``tick``) asks, takes answers in and trains; breadcrumbs and distances are served on the bus's
    threads from the active version (``serve_breadcrumb``, ``serve_distances``)."""

    role = "selector"

    def __init__(self, cfg: TrainConfig, stop_event: threading.Event | None = None):
        torch.set_num_threads(1)
        self.rng = np.random.default_rng(cfg.seed + 7)  # the main loop's (query pairs)
        self.ahead_rng = np.random.default_rng(cfg.seed + 13)  # candidates scored ahead of the actors' requests
        # breadcrumbs are served on Zenoh's callback threads, several at once: each thread draws from its own
        # generator (spawned in turn from one seed), so no lock is held while a request is scored
        self.breadcrumb_seeds, self.breadcrumb_rngs = np.random.SeedSequence(cfg.seed + 11), threading.local()
        env = make_env(cfg)
        self.task, self.info = env.unwrapped, env_info(env, cfg.seed)
        # the same loop as fewhug train's; its candidates are a copy of what the learner's buffer holds
        self.selecting = SelectorLoop(cfg, self.info, self.task, pick_device(cfg.device),
                                      candidates=candidate_buffer(cfg))
        self.selector = self.selecting.selector
        self.store = SelectorStore(Path(cfg.out) / "selector.sqlite", KEEP_VERSIONS)
        self.versions = VersionStore(self.selector, self.store)
        self.inbox = AnswerInbox(self.store)
        self.trajectories_seen = Deduplicator("trajectory")
        self.samplers: dict[int, tuple] = {}
        """The served version's (breadcrumb sampler, its remembered f): only that one is kept."""
        self.samplers_lock = threading.Lock()  # also for spawning breadcrumb generators (spawn is not thread-safe)
        self.pacer = RoundPacer(cfg.selector.min_round_interval_s)
        self.restore(cfg)
        super().__init__(cfg, "selector", spec=run_spec(cfg, self.info), stop_event=stop_event)
        self.questions = LabelRequests(self, self.selector)
        self.listen("trajectories", self.on_trajectory)
        self.listen("label_answers", self.on_answer)
        self.listen("selector_control", self.on_control)
        self.serve("breadcrumb", self.serve_breadcrumb)
        self.serve("selector_versions", self.versions.describe)
        self.serve("selector_distance", self.serve_distances)

    def restore(self, cfg: TrainConfig) -> None:
        """What the store kept (weights, the labels used, whether the goal was reached), the demos as candidates,
        and paper D.1's warm start: after a restart too, but without a new version."""
        selecting, selector = self.selecting, self.selector
        for labeller_id, weight in self.store.weights().items():
            selector.labels.labeller_weights[labeller_id] = weight
        demos = demo_trajectories(cfg, np.random.default_rng(cfg.seed)) if cfg.demos.num_demos else []
        for d in demos:
            selecting.candidates.add(d)  # breadcrumb candidates, as in fewhug train's buffer
        restored = self.inbox.restore()  # a restart: every label used so far is back in the buffer, none asked again
        for m in restored:
            selecting.restore_label(comparison_of(m))
        # stop_at_goal, true_goal_once_reached: the candidates that reached the goal are gone, the fact is not
        selecting.goal_reached = self.store.goal_reached()
        if demos and selecting.warm_start(demos, self.rng, train=not (restored or selector.version)):
            self.versions.add(selector.version, selector.net.state_dict(), selecting.labels_used)
        if selecting.labels_used or selector.version:
            print(f"[selector] restored {selecting.labels_used} labels, versions up to v{selector.version} "
                  f"(serving v{self.versions.active}) from {self.store.path}", flush=True)
        metrics.LABELS_USED.set(selecting.labels_used)

    # -- the main loop -------------------------------------------------------------------------------
    def announce(self) -> None:
        super().announce()
        if self.selecting.labels_used or self.selector.version:
            self.publish_snapshot()  # say at once what this selector holds (a restarted learner listens)

    def tick(self) -> None:
        """Ask the questions due (drawn with the served version, as breadcrumbs are), train on whatever answers
        arrived (until the freeze), a round at most every ``selector.min_round_interval_s``."""
        self.census()
        _, serving = self.versions.serving()
        step = self.selecting.step(self.rng, self.questions, self.inbox.queue,
                                   lambda s, g: net_distance(serving, s, g), round_due=self.pacer.due())
        if step.trained:
            self.new_version()
        elif not step.labels:
            time.sleep(0.01)

    def new_version(self) -> None:
        """A round was trained: keep the version (served unless pinned), publish it, score ahead with it."""
        self.pacer.trained()
        self.versions.add(self.selector.version, self.selector.net.state_dict(), self.selecting.labels_used)
        self.publish_snapshot()
        metrics.LABELS_USED.set(self.selecting.labels_used)
        if self.cfg.method == "fewhug":
            self.score_ahead()

    def publish_snapshot(self) -> None:
        self.publish("selector_snapshots", SelectorSnapshot(
            version=self.selector.version, weights=state_dict_to_numpy(self.selector.net.state_dict()),
            labels_used=self.selecting.labels_used), block=True, version=self.selector.version)

    def close(self) -> None:
        super().close()
        self.store.close()

    # -- breadcrumbs ---------------------------------------------------------------------------------
    def sampler_for(self, version: int, net: torch.nn.Module) -> tuple:
        """The served version's (sampler, remembered f), built once; only that one is kept."""
        with self.samplers_lock:
            if version not in self.samplers:
                self.samplers.clear()
                distance = RememberedDistance(lambda s, g: net_distance(net, s, g))
                self.samplers[version] = (self.selecting.sampler(distance), distance)
            return self.samplers[version]

    def score_ahead(self) -> None:
        """Score the candidates under a newly served version here, before an actor asks for a breadcrumb."""
        candidates = self.selecting.draw_candidates(self.ahead_rng)
        _, distance = self.sampler_for(*self.versions.serving())
        if len(candidates):
            distance(candidates, self.info.goal)

    def breadcrumb_rng(self) -> np.random.Generator:
        """This bus thread's own generator."""
        if not hasattr(self.breadcrumb_rngs, "rng"):
            with self.samplers_lock:
                self.breadcrumb_rngs.rng = np.random.default_rng(self.breadcrumb_seeds.spawn(1)[0])
        return self.breadcrumb_rngs.rng

    def serve_breadcrumb(self, request: BreadcrumbRequest | None) -> BreadcrumbReply:
        version, net = self.versions.serving()
        if request is None:
            raise ValueError("expected a breadcrumb_request")
        rng = self.breadcrumb_rng()
        sampler, _ = self.sampler_for(version, net)
        # one batched forward over every candidate
        candidates, idx = self.selecting.choose_breadcrumb(sampler, request.goal, rng)
        return BreadcrumbReply(breadcrumb=None if idx is None else candidates[idx], selector_version=version)

    def serve_distances(self, query_key: str, request: DistanceRequest | None) -> DistanceReply:
        """f(states, goal) of the version named in the key (``selector/<v>/distance``)."""
        version = int(query_key.split("/")[-2])
        net = self.versions.get(version)
        if net is None:
            raise ValueError(f"selector version {version} is not held (have {self.versions.describe().versions})")
        if request is None:
            raise ValueError("expected a distance_request")
        return DistanceReply(distances=net_distance(net, request.states, request.goal).astype(np.float32),
                             selector_version=version)

    # -- what arrives on the bus -----------------------------------------------------------------------
    def on_trajectory(self, key: str, msg: TrajectoryMsg) -> None:
        if not self.trajectories_seen.first_time(msg.actor_id, msg.seq):
            return
        if self.selecting.observe(trajectory_from_msg(msg)):  # the first to reach the goal
            self.store.mark_goal_reached()
            cfg = self.cfg
            log.warning("an explored trajectory reached the goal: %s",
                        ", ".join(what for what, on in (("no more questions", cfg.queries.stop_at_goal),
                                                        ("the true goal from now on",
                                                         cfg.selector.true_goal_once_reached)) if on))

    def on_answer(self, key: str, msg: LabelAnswer) -> None:
        self.inbox.offer(msg)

    def on_control(self, key: str, msg: SelectorControl) -> None:
        if msg.action == "weight" and msg.labeller_id is not None and msg.weight is not None and msg.weight >= 0:
            self.selector.labels.labeller_weights[msg.labeller_id] = float(msg.weight)  # applies from the next round
            self.store.set_weight(msg.labeller_id, float(msg.weight))
            log.warning("labeller %s weighted %.2f", msg.labeller_id, msg.weight)
        else:
            self.versions.control(msg)


def run_selector(cfg: TrainConfig, stop_event: threading.Event | None = None) -> None:
    return SelectorNode(cfg, stop_event).run()
