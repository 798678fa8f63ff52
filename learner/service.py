"""The learner process: GCSL on trajectories from the bus; publishes weights; evaluates.

``LearnerNode`` drives the same ``LearnerLoop`` as ``fewhug train`` (``learner/loop.py``, whose ``step`` is the
whole schedule: what to take in, how much to train, when to evaluate): this file only adapts it to the bus.
It trains at the configured replay ratio on the env steps it *received*, and publishes its backlog so actors
pause rather than outrun it (which would silently lower the ratio). Started by torchrun, it is one member of a
data-parallel group (``learner/group.py``): every member takes in and trains, rank 0 alone evaluates,
checkpoints and publishes.
"""

from __future__ import annotations

import collections
import logging
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fewhug.builder import env_info, make_env, plot_inputs
from fewhug.bus import metrics
from fewhug.bus.codec import (
    LearnerStatus,
    PolicyWeights,
    SelectorSnapshot,
    TrajectoryMsg,
    numpy_to_state_dict,
    state_dict_to_numpy,
)
from fewhug.bus.session import Deduplicator
from fewhug.bus.spec import MAX_COUNT, run_spec
from fewhug.config import TrainConfig
from fewhug.demos import demo_trajectories
from fewhug.learner.group import LearnerGroup
from fewhug.learner.loop import SLICE_STEPS, LearnerLoop, Resumed, StepHooks
from fewhug.nets import pick_device
from fewhug.node import Node
from fewhug.replay import read_recording
from fewhug.reporting import RunReport
from fewhug.selector.model import GoalSelectorNet, net_distance
from fewhug.types import Trajectory

log = logging.getLogger("fewhug.learner")
STATUS_EVERY_S = 0.01
"""A learner status at most this often: small, and actors pause on its backlog, so it must be fresh."""


@dataclass
class SelectorSeen:
    """The newest goal selector the learner has heard of (a resume: what the former learner last reported)."""

    version: int = 0
    labels_used: int = 0
    weights: dict[str, np.ndarray] | None = None
    """Its net's weights, for the summary's heatmap (None: no snapshot heard)."""

    def hear(self, snapshot: SelectorSnapshot) -> None:
        """A snapshot replaces what was seen unless it counts fewer versions or labels (an older one, late)."""
        if snapshot.version >= self.version and snapshot.labels_used >= self.labels_used:
            self.version, self.labels_used, self.weights = snapshot.version, snapshot.labels_used, snapshot.weights


def resume_from_recording(learning: LearnerLoop, first_time, spec=None) -> Resumed:
    """Resume ``learning`` from OUT/checkpoint.pt and the recording in OUT/mcap (``LearnerLoop.resume``): the
    recorded trajectories that fit the run (``spec``: its ``RunSpec``), each one taken in marked seen
    (``first_time(sender, seq)``), so a resend from an actor's cache is not counted again."""
    paths = sorted((Path(learning.cfg.out) / "mcap").glob("*.mcap"))
    recorded: dict = {}
    trajectories, _answers, skipped = read_recording(paths, spec, recorded)
    if skipped:
        log.warning("bus.resume: skipped %d recorded messages that are malformed or do not fit this run", skipped)
        metrics.BUS_MALFORMED.labels("recorded").inc(skipped)
    resumed = learning.resume(trajectories, recorded["max_policy_version"], recorded["damage"] if paths else None)
    for msg in trajectories[:resumed.taken]:
        first_time(msg.actor_id, msg.seq)
    return resumed


class LearnerNode(Node):
    """The learner's process: trajectories from the bus into its ``LearnerLoop``, a step each turn; the leader
    (rank 0, or the only learner) also publishes weights and statuses and evaluates."""

    role = "learner"

    def __init__(self, cfg: TrainConfig, stop_event: threading.Event | None, rng: np.random.Generator,
                 device: torch.device, group: LearnerGroup | None):
        self.group = group
        self.leads = group is None or group.leads
        """Evaluates, checkpoints and publishes (rank 0 of a group, or the only learner)."""
        env = make_env(cfg)
        self.task, self.info = env.unwrapped, env_info(env, cfg.seed)
        self.report = RunReport(cfg, [make_env(cfg) for _ in range(cfg.eval_episodes)], device,
                                resume=cfg.bus.resume) if self.leads else None
        decoupled, floor = cfg.bus.collection == "decoupled", cfg.bus.min_replay_ratio
        self.learning = LearnerLoop(cfg, self.info, self.task, self.report, device, rng, group,
                                    ratio_floor=floor if decoupled else None, slice_steps=SLICE_STEPS)
        self.inbox: collections.deque[Trajectory] = collections.deque()
        """Trajectories heard and not taken in yet, the oldest first (each one once: ``dedup``)."""
        self.dedup = Deduplicator("trajectory")
        self.selector = SelectorSeen()
        spec = run_spec(cfg, self.info)  # what a message must look like in this run (bus and recording alike)
        self._start(cfg, rng, spec)
        super().__init__(cfg, "learner" if group is None or self.leads else f"learner-rank{group.rank}",
                         spec=spec, stop_event=stop_event)
        self.published = self.weights_msg()
        """What a late joiner is served (``policy_latest``): one message, replaced whole."""
        self.last_publish = self.last_status = 0.0  # perf_counter times of the last weights and status
        self.done = False  # the schedule ended the run (not a signal)
        self.hooks = StepHooks(taken_in=self._count, trained=self._publish_due) if self.leads else StepHooks()
        self.listen("trajectories", self.on_trajectory)
        if self.leads:
            self.listen("selector_snapshots", lambda key, snapshot: self.selector.hear(snapshot))
            self.serve("policy_latest", lambda request: self.published)
        metrics.REPLAY_RATIO.set(cfg.policy.replay_ratio)

    def _start(self, cfg: TrainConfig, rng: np.random.Generator, spec) -> None:
        """Resume, or clone the demos, before the bus: the actors' caches replay their history to a new
        subscriber at once, and what the recording holds must already be known (deduplicated, counted) when it
        arrives; no weights are served before. A group's members then start from rank 0's state (its
        optimiser's moments too)."""
        learning = self.learning
        # the same seeded demos as the selector node's warm start (fewhug.demos), kept in the buffer
        demos = demo_trajectories(cfg, rng) if cfg.demos.num_demos else []
        if cfg.bus.resume:
            for d in demos:
                learning.buffer.add(d)  # the checkpoint's policy was cloned from them already
            resumed = resume_from_recording(learning, self.dedup.first_time, spec)
            self.selector.version, self.selector.labels_used = resumed.selector_version, resumed.labels_used
            print(f"[learner] resumed at env steps {learning.env_steps}, policy v{learning.learner.version}, "
                  f"{len(learning.buffer)} trajectories rebuilt from the recording", flush=True)
        elif demos:  # paper D.1: behaviour cloning before any actor acts with the policy (the first step evaluates it)
            learning.pretrain(demos)
            print(f"[learner] behaviour cloning: {len(demos)} demos ({learning.demo_steps} env steps), "
                  f"{cfg.demos.pretrain_steps} steps", flush=True)
        if self.group is not None:
            state = learning.learner.state_dict() if self.leads else None
            learning.learner.load_state_dict(self.group.share_state(state))
            print(f"[learner] rank {self.group.rank} of {self.group.size} data-parallel learners", flush=True)

    # -- the bus's callbacks (its threads) ----------------------------------------------------------------
    def on_trajectory(self, key: str, msg: TrajectoryMsg) -> None:
        if self.dedup.first_time(msg.actor_id, msg.seq):
            self.inbox.append(msg)

    # -- the main loop ----------------------------------------------------------------------------------
    def tick(self) -> bool:
        """One step of the schedule (``LearnerLoop.step``) on what the inbox holds."""
        result = self.learning.step(self.inbox, self.selector, hooks=self.hooks)
        self.done = result.done
        if result.evaluated:
            self._say_evaluation()
        if not result.trained and not self.inbox:
            time.sleep(0.002)
        return not result.done

    def finish(self) -> dict:
        """The last weights and a stop status (actors stop on it), the summary and plots."""
        stopped = not self.done  # by a signal before its target or budget
        if stopped:  # a group hears it at one last agreement
            self.learning.step(self.inbox, self.selector, stop=True)
        if not self.leads:
            return {"rank": self.group.rank if self.group else 0, "env_steps": self.learning.env_steps,
                    "grad_samples": self.learning.learner.samples_trained}
        self._publish_weights()
        self._publish_status(True)  # tells actors to stop
        return self._summary(stopped)

    def _count(self, traj: Trajectory) -> None:
        metrics.ENV_STEPS.inc(traj.env_steps)
        metrics.EPISODES.inc()

    def _publish_due(self) -> None:
        """After each training slice: the weights every ``bus.weights_every_s``, a status every 10 ms."""
        now = time.perf_counter()
        if now - self.last_publish >= self.cfg.bus.weights_every_s:
            self._publish_weights()
            self.last_publish, self.last_status = now, 0.0  # a status right after: it says the version published
        if now - self.last_status >= STATUS_EVERY_S:
            self._publish_status(self.learning.at_budget)  # at the budget, actors stop at once
            self.last_status = now

    def weights_msg(self) -> PolicyWeights:
        learner = self.learning.learner
        return PolicyWeights(version=learner.version, weights=state_dict_to_numpy(self.learning.policy.state_dict()),
                             samples_trained=learner.samples_trained, incarnation=self.incarnation)

    def _publish_weights(self) -> None:
        self.published = self.weights_msg()
        self.publish("policy", self.published)
        metrics.POLICY_VERSION.set(self.learning.learner.version)

    def _publish_status(self, stop: bool) -> None:
        """Small and frequent: actors pause on the backlog (``LearnerLoop.backlog``: every env step received and
        not trained on yet, in the inbox or as unspent credit; decoupled: those below the ratio floor)."""
        learning, rows = self.learning, self._report.rows
        waiting = sum(t.env_steps for t in list(self.inbox))
        backlog = learning.backlog(waiting)
        metrics.LEARNER_BACKLOG.set(backlog)
        metrics.REPLAY_RATIO_MET.set(learning.replay_ratio_met)
        self.publish("learner_status", LearnerStatus(
            policy_version=learning.learner.version, env_steps=learning.env_steps, episodes=learning.episodes,
            backlog_steps=backlog, success_rate=rows[-1]["success_rate"] if rows else 0.0, stop=stop,
            labels_used=self.selector.labels_used, selector_version=self.selector.version,
            headroom_steps=learning.headroom(waiting, MAX_COUNT)), block=stop)

    def _say_evaluation(self) -> None:
        """The latest metrics row, in the gauges and on stdout."""
        row = self._report.rows[-1]
        metrics.SUCCESS_RATE.set(row["success_rate"])
        metrics.STEPS_PER_SECOND.set(row["steps_per_s"])
        metrics.TRAIN_SAMPLES_PER_SECOND.set(row["grad_samples_per_s"])
        metrics.MEAN_POLICY_LAG.set(row["mean_policy_lag"] or 0.0)
        print(f"[learner] env steps {self.learning.env_steps} {self._report.progress_text()}", flush=True)

    @property
    def _report(self) -> RunReport:
        assert self.report is not None, "only the leader reports"
        return self.report

    def _summary(self, stopped: bool) -> dict:
        """Summary and plots, with the latest selector version heard for the heatmap."""
        learning, selector, cfg = self.learning, self.selector, self.cfg
        selector_distance = None
        if selector.weights is not None:
            net = GoalSelectorNet(self.info.net_goal, cfg.selector.net)
            net.load_state_dict(numpy_to_state_dict(selector.weights))

            def selector_distance(states, g):
                return net_distance(net, states, g)
        plot_goal, visited, selector_distance = plot_inputs(self.task, self.info, self.info.goal,
                                                            learning.visited_states(), selector_distance)
        extra = {"actors": cfg.bus.actors, "envs_per_actor": cfg.bus.envs_per_actor,
                 "labeller": None,  # another process's, not the learner's to know (fewhug run names the one it started)
                 "demo_env_steps": learning.demo_steps,
                 "learner_niceness": os.getpriority(os.PRIO_PROCESS, 0),  # read wall clocks with it
                 # distinct trajectories that reached the learner: taken in, or queued at its stop
                 "trajectories_received": learning.episodes + len(self.inbox),
                 "status": "stopped" if stopped else "completed"}
        return self._report.finish(learning.counters(selector.labels_used), self.task, plot_goal, visited,
                                   selector_distance, selector.version, extra=extra)

def run_learner(cfg: TrainConfig, stop_event: threading.Event | None = None) -> dict:
    """Train until the target, the budget or a stop; returns the summary (a member that does not lead: its counts)."""
    torch.set_num_threads(1)
    if cfg.bus.learner_nice:
        os.nice(cfg.bus.learner_nice)  # bus.learner_nice: collection first where the roles share cores
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    device = LearnerGroup.member_device(cfg.device, pick_device(cfg.device))
    group = LearnerGroup.join(device)  # None: the only learner
    try:
        return LearnerNode(cfg, stop_event, rng, device, group).run()
    finally:
        if group is not None:
            group.close()
