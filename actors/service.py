"""An actor process: K envs in lockstep, rolling out to breadcrumbs from the selector service.

``ActorNode`` wraps the same pieces as ``fewhug train`` (ExplorationActor, run_lockstep, the schedule of
``ActorLoop``). It takes newer policy weights between episodes; asks the selector for one breadcrumb per
env and episode and falls back (last good breadcrumb, else the true goal) if it does not answer in time;
publishes each trajectory with a sequence number. The next episode's breadcrumbs are asked while this
episode runs, so the envs never wait for the selector's round trip (a breadcrumb is then one episode
older: it is drawn from the states visited before). When the loop's rules hold it (the learner away or
behind, no weights yet, the selector silent), what it waits for is its state (``fewhug.actors.loop``).
"""

from __future__ import annotations

import concurrent.futures
import logging
import threading
import time
from collections.abc import Callable

import numpy as np
import torch

from fewhug.actors.loop import RECHECK_S, WAITING_FOR_LEARNER, WAITING_FOR_SELECTOR, ActorLoop, learner_backlog
from fewhug.actors.robot import RobotControls, make_actor_env
from fewhug.actors.rollout import EpisodeInterrupted, ExplorationActor, run_lockstep
from fewhug.builder import env_info, make_env, make_policy
from fewhug.bus import metrics
from fewhug.bus.codec import (
    ACTOR_STATES,
    ActorControl,
    ActorState,
    BreadcrumbReply,
    BreadcrumbRequest,
    LearnerStatus,
    PolicyWeights,
    numpy_to_state_dict,
    trajectory_to_msg,
)
from fewhug.bus.session import ReliablePublisher
from fewhug.bus.spec import run_spec
from fewhug.config import TrainConfig
from fewhug.node import Node
from fewhug.types import Trajectory

log = logging.getLogger("fewhug.actor")


class Breadcrumbs:
    """Each env's breadcrumb for an episode from the selector, asked one episode ahead on a thread of its own.

    A request the selector does not answer within ``timeout_s`` falls back to that env's last good
    breadcrumb, else the true goal (None), and is counted (``fewhug_breadcrumb_fallbacks_total``)."""

    def __init__(self, ask: Callable[..., BreadcrumbReply | None], request: BreadcrumbRequest, timeout_s: float,
                 envs: int, on_silent: Callable[[], None]):
        self._ask, self._request, self._timeout_s, self._on_silent = ask, request, timeout_s, on_silent
        self.last_good: list = [None] * envs
        self.answering = True
        """Whether the selector answered the last request."""
        self.silent = False
        """The actor had to wait for a request the selector did not answer; true until it answers one again
        (the actor's state is then ``waiting_for_selector``)."""
        self._asker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="breadcrumbs")  # one: last_good
        self._next: concurrent.futures.Future | None = None

    def one(self, i: int) -> tuple:
        """(breadcrumb, selector version) for env ``i``; version -1 for a fallback."""
        t = time.perf_counter()
        reply = self._ask("breadcrumb", self._request, timeout=self._timeout_s)
        metrics.BREADCRUMB_LATENCY.observe(time.perf_counter() - t)
        self.answering = reply is not None
        if reply is not None:
            self.silent = False
            self.last_good[i] = reply.breadcrumb
            return reply.breadcrumb, reply.selector_version
        metrics.BREADCRUMB_FALLBACKS.labels("last_good" if self.last_good[i] is not None else "true_goal").inc()
        return self.last_good[i], -1

    def every_env(self) -> list[tuple]:
        return [self.one(i) for i in range(len(self.last_good))]

    def take(self) -> tuple[tuple, tuple]:
        """This episode's breadcrumbs and their selector versions (asked during the last one); asks the next."""
        t = time.perf_counter()
        pending = self._next or self._asker.submit(self.every_env)
        if not pending.done() and not self.answering and not self.silent:
            self.silent = True
            self._on_silent()
        crumbs, versions = zip(*pending.result())
        metrics.BREADCRUMB_WAIT.observe(time.perf_counter() - t)
        self._next = self._asker.submit(self.every_env)
        return crumbs, versions

    def close(self) -> None:
        self._asker.shutdown(wait=True, cancel_futures=True)  # a query in flight ends within its timeout


class ActorNode(Node):
    """One actor of the run: ``bus.envs_per_actor`` envs in robot time, the policy, and what the learner said.

    Trajectories are sent as ``self.sender`` (``<actor_id>@<nonce>``), so a restarted actor's sequence numbers
    never collide with its previous life's in the consumers' deduplication."""

    role = "actor"
    trajectories: ReliablePublisher
    """This actor's trajectories (sequence-numbered), declared once the node is announced."""

    def __init__(self, cfg: TrainConfig, actor_id: str, index: int = 0, stop_event: threading.Event | None = None):
        torch.set_num_threads(1)
        seed = cfg.seed * 1000 + 17 * (index + 1)
        rng = np.random.default_rng(seed)
        torch.manual_seed(seed)  # before the policy's init: the runs of one seed are the same
        self.stopping = threading.Event()
        """The node or the learner says stop: a wait for an operator (a pause, a reset) ends."""
        self.controls = RobotControls(should_stop=self.should_stop, on_wait=self.on_controls_wait)
        self.clocks = [make_actor_env(cfg, self.controls) for _ in range(cfg.bus.envs_per_actor)]
        self.actors = [ExplorationActor(clock, cfg.exploration, rng, seed=seed + i)
                       for i, clock in enumerate(self.clocks)]
        self.info = env_info(make_env(cfg), seed)
        self.policy = make_policy(cfg, self.info)
        super().__init__(cfg, actor_id, spec=run_spec(cfg, self.info), stop_event=stop_event)
        self.loop = ActorLoop(cfg, self.info.horizon, actors=cfg.bus.actors)
        self._lock = threading.Lock()  # the fields the bus callbacks set and the main loop reads
        self.weights: PolicyWeights | None = None
        """The newest weights heard (loaded into the policy between episodes)."""
        self.status: LearnerStatus | None = None
        self.status_at: float | None = None
        """When (monotonic) the latest learner status came: the learner is away once it is too old."""
        self.unseen_steps = 0
        """Env steps sent since the latest status (the learner's backlog in it does not count them yet)."""
        self.policy_version, self.policy_incarnation = -1, ""  # of the weights loaded ("": none yet)
        self.waiting: str | None = None
        """What the main loop waits for (a state of ``fewhug.actors.loop``); None while it collects."""
        self.seq = self.episodes = self.steps = 0
        self._reported_late = 0
        self._report_lock = threading.Lock()
        self.breadcrumbs = Breadcrumbs(self.ask, BreadcrumbRequest(actor_id=actor_id, goal=self.info.goal),
                                       cfg.bus.breadcrumb_timeout_s, len(self.actors), self.report_state)
        self.listen("policy", self.on_weights)
        self.listen("learner_status", self.on_status)
        self.listen("actor_control", self.on_control)
        self.serve("actor_state", lambda request: self.actor_state(), actor=actor_id)
        self.report_state()

    # -- what the bus brings ---------------------------------------------------------------------------
    def on_weights(self, key: str, msg: PolicyWeights) -> None:
        with self._lock:
            held = self.weights
            # newer within one learner incarnation; a restarted learner's versions start below
            if held is None or msg.incarnation != held.incarnation or msg.version > held.version:
                self.weights = msg

    def on_status(self, key: str, msg: LearnerStatus) -> None:
        with self._lock:
            self.status, self.status_at = msg, time.monotonic()
            self.unseen_steps = 0  # the learner's backlog now includes what we sent
        if msg.stop:
            self.stopping.set()

    def on_control(self, key: str, msg: ActorControl) -> None:
        if msg.actor_id in ("*", self.ident):
            self.controls.apply(msg.action)
            log.warning("operator %s: %s (now %s)", msg.operator or "?", msg.action, self.controls.state)
            self.report_state()

    # -- the state operators see -----------------------------------------------------------------------
    def actor_state(self) -> ActorState:
        """An operator's state first (paused, estopped, a reset awaited), else what the loop waits for, else a
        selector that does not answer (each episode waits for its requests to time out)."""
        state = self.controls.state
        if state == "running" and self.waiting is not None:
            state = self.waiting
        elif state == "running" and self.breadcrumbs.silent:
            state = WAITING_FOR_SELECTOR
        rates = [c.control_hz for c in self.clocks]
        return ActorState(self.ident, state, float(np.mean(rates)), self.clocks[0].target_hz,
                          sum(c.late_steps for c in self.clocks))

    def report_state(self) -> None:
        """The state's metrics: ``fewhug_actor_state``, the control rate, the late steps."""
        s = self.actor_state()
        with self._report_lock:
            for name in ACTOR_STATES:
                metrics.ACTOR_STATE.labels(name).set(float(name == s.state))
            metrics.ACTOR_CONTROL_HZ.set(s.control_hz)
            metrics.ACTOR_TARGET_HZ.set(s.target_hz)
            metrics.ACTOR_LATE_STEPS.inc(s.late_steps - self._reported_late)
            self._reported_late = s.late_steps

    def show(self, waiting: str | None) -> None:
        """What the main loop waits for now (None: it collects), reported as soon as it changes."""
        if waiting == self.waiting:
            return
        if waiting == WAITING_FOR_LEARNER:
            log.warning("no learner status for %.0f s: pausing", self.cfg.bus.learner_timeout_s)
        self.waiting = waiting
        self.report_state()

    def should_stop(self) -> bool:
        return self.stopping.is_set() or self.stop_event.is_set()

    def on_controls_wait(self) -> None:
        """While an operator's pause, stop or reset holds the envs: the node is healthy, and says what it does."""
        self.beat()
        self.report_state()

    # -- the main loop ---------------------------------------------------------------------------------
    def announce(self) -> None:
        """Alive on the bus; then the trajectories' publisher, and a late joiner takes the current weights."""
        super().announce()
        self.trajectories = self.reliable_publisher("trajectories", actor=self.ident)
        late = self.ask("policy_latest", timeout=2.0)
        if late is not None:
            self.on_weights(self.key("policy_latest"), late)

    def tick(self) -> bool:
        """Wait while the loop's rules say so (``ActorLoop.wait_reason``), else one episode in every env."""
        with self._lock:
            weights, status, unseen, status_at = self.weights, self.status, self.unseen_steps, self.status_at
        if status is not None and status.stop:
            return False
        warmup = self.loop.warming_up(self.episodes)
        silent_s = None if status_at is None else time.monotonic() - status_at
        waiting = self.loop.wait_reason(silent_s, learner_backlog(status, unseen * self.cfg.bus.actors),
                                        weights is not None, warmup)
        self.show(waiting)
        if waiting is not None:
            time.sleep(RECHECK_S[waiting])
            return True
        self.take_weights(weights, status)
        self.collect(warmup, status)
        return True

    def take_weights(self, weights: PolicyWeights | None, status: LearnerStatus | None) -> None:
        """Load newer weights into the policy (between episodes) and export how far behind the learner it is."""
        if weights is not None and (weights.version, weights.incarnation) != (self.policy_version,
                                                                              self.policy_incarnation):
            self.policy.load_state_dict(numpy_to_state_dict(weights.weights))
            self.policy_version, self.policy_incarnation = weights.version, weights.incarnation
            metrics.POLICY_VERSION.set(self.policy_version)
        if status is not None:
            metrics.POLICY_LAG.set(max(status.policy_version - max(self.policy_version, 0), 0))

    def collect(self, warmup: bool, status: LearnerStatus | None) -> None:
        """One episode in each env (random actions throughout while warming up), each trajectory published."""
        k = len(self.actors)
        crumbs, versions = self.breadcrumbs.take() if not warmup else ([None] * k, [0] * k)
        run_episodes = status.episodes if status is not None else self.episodes  # the run's frontier
        try:
            trajs = run_lockstep(self.actors, self.policy.act, list(crumbs), self.loop.go_steps(run_episodes),
                                 use_policy=not warmup)
        except EpisodeInterrupted:  # stopping while an operator's pause or a manual reset held the envs
            return
        self.report_state()
        for traj, selector_version in zip(trajs, versions):
            self.send(traj, selector_version)
        self.episodes += k

    def send(self, traj: Trajectory, selector_version: int) -> None:
        if traj.env_steps == 0:
            return  # halted before its first step: nothing to learn from
        traj.policy_version, traj.selector_version = max(self.policy_version, 0), selector_version
        if selector_version >= 0:
            metrics.SELECTOR_VERSION.set(selector_version)  # the version this actor's breadcrumbs came from
        self.trajectories.publish(trajectory_to_msg(traj, self.sender, self.seq))
        self.seq += 1
        self.steps += traj.env_steps
        with self._lock:
            self.unseen_steps += traj.env_steps
        metrics.ENV_STEPS.inc(traj.env_steps)
        metrics.EPISODES.inc()

    def finish(self) -> int:
        return self.steps

    def close(self) -> None:
        self.stopping.set()
        self.breadcrumbs.close()
        super().close()


def run_actor(cfg: TrainConfig, actor_id: str, index: int = 0, stop_event: threading.Event | None = None) -> int:
    """Run an actor until the learner says stop or ``stop_event`` is set; returns the env steps it collected."""
    return ActorNode(cfg, actor_id, index, stop_event).run()
