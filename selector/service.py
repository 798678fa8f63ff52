"""The selector process: learns f from labels on the bus, serves breadcrumbs, asks questions.

Drives the same ``SelectorLoop`` as ``fewhug train`` (``selector/loop.py``); this file only adapts
it to the bus: answers arrive on it, questions and versions go out on it. Training runs in this
process's main loop; breadcrumbs are served from a separate copy of the *active* version, so a
training round never blocks an actor and a hot swap (promote / pin / rollback) is one pointer change under a lock.
"""

from __future__ import annotations

import collections
import copy
import logging
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import torch

from fewhug.builder import env_info, make_env, run_spec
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
from fewhug.config import TrainConfig
from fewhug.demos import demo_trajectories
from fewhug.nets import pick_device
from fewhug.selector.breadcrumbs import RememberedDistance
from fewhug.selector.loop import SelectorLoop, candidate_buffer
from fewhug.selector.model import GoalSelector, net_distance
from fewhug.selector.store import SelectorStore
from fewhug.service import Service
from fewhug.types import Comparison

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
        if not saved:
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


class AnswerInbox:
    """Label answers as they come off the bus: a repeat of (sender incarnation, seq) (a resend after
    a reconnect or a gateway restart) is dropped; the first answer to a question is the one used.
    With a ``SelectorStore`` every answer is kept before it is queued, and ``restore`` gives back
    the used ones after a restart (their (sender, seq) marked seen)."""

    def __init__(self, store: SelectorStore | None = None):
        self.store = store
        self.dedup = Deduplicator("label_answer")
        self.answered: set[str] = set()
        self.queue: collections.deque[LabelAnswer] = collections.deque()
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

    def offer(self, msg) -> bool:
        """True if ``msg`` is a new label to train on."""
        if not isinstance(msg, LabelAnswer):
            return False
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
        self.queue.append(msg)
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


def run_selector(cfg: TrainConfig, stop_event: threading.Event | None = None) -> None:
    torch.set_num_threads(1)
    rng = np.random.default_rng(cfg.seed + 7)  # the main loop's (query pairs)
    ahead_rng = np.random.default_rng(cfg.seed + 13)  # candidates scored ahead of the actors' requests
    # breadcrumbs are served on Zenoh's callback threads, several at once: each thread draws from its own
    # generator (spawned in turn from one seed), so no lock is held while a request is scored
    breadcrumb_seeds, breadcrumb_rngs = np.random.SeedSequence(cfg.seed + 11), threading.local()
    device = pick_device(cfg.device)
    env = make_env(cfg)
    task = env.unwrapped
    info = env_info(env, cfg.seed)
    goal = info.goal
    # the same loop as fewhug train's; its candidates are a copy of what the learner's buffer holds
    selecting = SelectorLoop(cfg, info, task, device, candidates=candidate_buffer(cfg))
    selector = selecting.selector
    store = SelectorStore(Path(cfg.out) / "selector.sqlite", KEEP_VERSIONS)
    versions = VersionStore(selector, store)
    for labeller_id, weight in store.weights().items():
        selector.labels.labeller_weights[labeller_id] = weight
    candidates_lock = threading.Lock()
    inbox = AnswerInbox(store)
    demos = demo_trajectories(cfg, np.random.default_rng(cfg.seed)) if cfg.demos.num_demos else []
    for d in demos:
        selecting.candidates.add(d)  # breadcrumb candidates, as in fewhug train's buffer
    restored = inbox.restore()  # a restart: every label used so far is back in the buffer, none asked again
    for m in restored:
        selecting.restore_label(_comparison(m))
    # stop_at_goal, true_goal_once_reached: the candidates that reached the goal are gone, the fact is not
    selecting.goal_reached = store.goal_reached()
    # paper D.1's warm start; after a restart too, but without a new version
    if demos and selecting.warm_start(demos, rng, train=not (restored or selector.version)):
        versions.add(selector.version, selector.net.state_dict(), selecting.labels_used)
    if selecting.labels_used or selector.version:
        print(f"[selector] restored {selecting.labels_used} labels, versions up to v{selector.version} "
              f"(serving v{versions.active}) from {store.path}", flush=True)
    metrics.LABELS_USED.set(selecting.labels_used)
    traj_dedup = Deduplicator("trajectory")
    samplers: dict[int, tuple] = {}  # (breadcrumb sampler, its remembered f) of the served version

    def sampler_for(version: int, net) -> tuple:
        """The served version's sampler, built once (call with candidates_lock held); only that one is kept."""
        if version not in samplers:
            samplers.clear()
            distance = RememberedDistance(lambda s, g: net_distance(net, s, g))
            samplers[version] = (selecting.sampler(distance), distance)
        return samplers[version]

    def score_ahead() -> None:
        """Score the candidates under a newly served version here, before an actor asks for a breadcrumb."""
        with candidates_lock:
            candidates = selecting.draw_candidates(ahead_rng)
            _, distance = sampler_for(*versions.serving())
        if len(candidates):
            distance(candidates, goal)

    def on_trajectory(key, msg) -> None:
        if isinstance(msg, TrajectoryMsg) and traj_dedup.first_time(msg.actor_id, msg.seq):
            with candidates_lock:
                reached_before = selecting.goal_reached
                selecting.observe(trajectory_from_msg(msg))
            if selecting.goal_reached and not reached_before:
                store.mark_goal_reached()
                log.warning("an explored trajectory reached the goal: %s",
                            ", ".join(what for what, on in (("no more questions", cfg.queries.stop_at_goal),
                                                            ("the true goal from now on",
                                                             cfg.selector.true_goal_once_reached)) if on))

    def breadcrumb_rng() -> np.random.Generator:
        if not hasattr(breadcrumb_rngs, "rng"):
            with candidates_lock:  # spawn() is not thread-safe
                breadcrumb_rngs.rng = np.random.default_rng(breadcrumb_seeds.spawn(1)[0])
        return breadcrumb_rngs.rng

    def serve_breadcrumb(request) -> BreadcrumbReply:
        version, net = versions.serving()
        if not isinstance(request, BreadcrumbRequest):
            raise ValueError("expected a breadcrumb_request")
        rng = breadcrumb_rng()
        with candidates_lock:  # only while drawing: actors' trajectories change the pool
            candidates = selecting.draw_candidates(rng)
            sampler, _ = sampler_for(version, net)
        if len(candidates) == 0:
            return BreadcrumbReply(breadcrumb=None, selector_version=version)
        idx = sampler.choose(candidates, request.goal, rng)  # one batched forward over every candidate
        return BreadcrumbReply(breadcrumb=None if idx is None else candidates[idx], selector_version=version)

    def serve_distances(query_key: str, request) -> DistanceReply:
        """f(states, goal) of the version named in the key (``selector/<v>/distance``)."""
        version = int(query_key.split("/")[-2])
        net = versions.get(version)
        if net is None:
            raise ValueError(f"selector version {version} is not held (have {versions.describe().versions})")
        if not isinstance(request, DistanceRequest):
            raise ValueError("expected a distance_request")
        return DistanceReply(distances=net_distance(net, request.states, request.goal).astype(np.float32),
                             selector_version=version)

    def on_control(key, msg) -> None:
        if not isinstance(msg, SelectorControl):
            return
        if msg.action == "weight" and msg.labeller_id is not None and msg.weight is not None and msg.weight >= 0:
            selector.labels.labeller_weights[msg.labeller_id] = float(msg.weight)  # applies from the next round
            store.set_weight(msg.labeller_id, float(msg.weight))
            log.warning("labeller %s weighted %.2f", msg.labeller_id, msg.weight)
        else:
            versions.control(msg)

    service = Service(cfg, "selector", "selector", spec=run_spec(cfg, info), stop_event=stop_event)
    bus, keys = service.bus, service.keys
    bus.subscribe(keys.all_trajectories, on_trajectory, reliable=True)
    bus.subscribe(keys.all_label_answers, lambda key, msg: inbox.offer(msg), reliable=True)
    bus.subscribe(keys.selector_control, on_control)
    bus.queryable(keys.breadcrumb, serve_breadcrumb)
    bus.queryable(keys.selector_versions, versions.describe)
    bus.queryable(keys.all_selector_distances, serve_distances, with_key=True)
    service.announce()

    def publish_snapshot() -> None:
        bus.publish(keys.selector_snapshot(selector.version), SelectorSnapshot(
            version=selector.version, weights=state_dict_to_numpy(selector.net.state_dict()),
            labels_used=selecting.labels_used), block=True)

    if selecting.labels_used or selector.version:
        publish_snapshot()  # say at once what this selector holds (a restarted learner listens)
    pacer = RoundPacer(cfg.selector.min_round_interval_s)
    try:
        while service.running():
            service.census()
            # Ask questions every N episodes, drawn with the served version (as breadcrumbs are).
            with candidates_lock:
                due = selecting.questions_due()
                if due:
                    _, serving_net = versions.serving()
                    pairs = selecting.questions(rng, lambda s, g: net_distance(serving_net, s, g))
            for a, b in pairs if due else []:
                qid = uuid.uuid4().hex[:12]
                bus.publish(keys.label_request(qid), LabelRequest(
                    question_id=qid, env=cfg.env, goal=goal, state_a=a, state_b=b,
                    selector_version=selector.version, env_kwargs=cfg.env_kwargs), block=True)
            # Train on whatever answers arrived (until the freeze), a round at most every min_round_interval_s;
            # each round is a new version.
            new = 0
            while pacer.due() and inbox.queue and selecting.add_label(_comparison(inbox.queue.popleft())):
                new += 1
            if new and selecting.train_round():
                pacer.trained()
                versions.add(selector.version, selector.net.state_dict(), selecting.labels_used)
                publish_snapshot()
                metrics.LABELS_USED.set(selecting.labels_used)
                if cfg.method == "fewhug":
                    score_ahead()
            elif not new:
                time.sleep(0.01)
    finally:
        service.close()
        store.close()


def _comparison(m: LabelAnswer) -> Comparison:
    left, right = (m.state_a, m.state_b) if m.left_is_a else (m.state_b, m.state_a)
    return Comparison(left, right, m.goal, m.answer, m.labeller_id)
