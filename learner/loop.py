"""The learner's part of Algorithm 1, once, with no bus code.

``fewhug train`` and the learner service (``learner/service.py``) both drive a ``LearnerLoop``:

    pretrain on demos (optional) -> take in trajectories -> train at the replay ratio
    -> evaluate and checkpoint every ``eval_every_steps`` env steps -> summary.

What differs between the runners is only where trajectories come from (the same process's actor,
or the bus) and where the selector's counters come from (passed in at each evaluation).
"""

from __future__ import annotations

import collections
import json
import logging
from pathlib import Path

import numpy as np
import torch
from fewhug.learner.gcsl import GCSLLearner
from fewhug.learner.replay import TrajectoryBuffer

from fewhug.builder import EnvInfo, make_policy
from fewhug.config import TrainConfig
from fewhug.demos import behaviour_cloning
from fewhug.reporting import RunReport
from fewhug.types import Trajectory

log = logging.getLogger("fewhug.learner")
STALENESS_WINDOW = 200  # trajectories the staleness means in a metrics row are taken over


class LearnerLoop:
    """Replay buffer, GCSL learner, counters and the evaluation schedule of one run."""

    def __init__(self, cfg: TrainConfig, info: EnvInfo, task, report: RunReport | None, device,
                 rng: np.random.Generator, group=None):
        """``report``: None in a data-parallel member that does not evaluate (``group``: ``learner.group``)."""
        self.cfg, self.info, self.task, self.report, self.rng = cfg, info, task, report, rng
        self.policy = make_policy(cfg, info, device)
        self.learner = GCSLLearner(self.policy, cfg.policy, seed=cfg.seed, group=group)
        self.buffer = TrajectoryBuffer(cfg.policy.buffer_trajectories)
        self.env_steps = self.episodes = self.demo_steps = 0
        self.samples_skipped = 0  # replay-ratio credit given up in decoupled collection (cap_credit)
        self.frontier = float("inf")  # closest any visited state got to the goal (oracle units)
        self.next_eval = cfg.eval_every_steps
        # what each trajectory was collected with, relative to what the learner had when it took it in
        self.policy_lags: collections.deque[int] = collections.deque(maxlen=STALENESS_WINDOW)
        self.selector_lags: collections.deque[int] = collections.deque(maxlen=STALENESS_WINDOW)
        self.fallbacks: collections.deque[bool] = collections.deque(maxlen=STALENESS_WINDOW)
        self.reached: list[bool] = []  # whether each commanded breadcrumb was reached, since the last evaluation

    @property
    def at_budget(self) -> bool:
        return self.env_steps >= self.cfg.budget_steps

    # -- 1. demonstrations ---------------------------------------------------------------
    def pretrain(self, demos: list[Trajectory]) -> None:
        """Paper D.1: the demos go in the buffer and the policy is cloned from them."""
        self.demo_steps = behaviour_cloning(self.learner, self.buffer, demos, self.cfg, self.rng)

    # -- 2. taking in and training ---------------------------------------------------------
    def take_in(self, traj: Trajectory, selector_version: int) -> None:
        """Store one trajectory and earn its replay-ratio credit. ``selector_version``: the newest the
        learner knows of (a trajectory's ``selector_version`` of -1 means its actor fell back)."""
        self.buffer.add(traj)
        self.learner.earn(traj.env_steps)
        self.env_steps += traj.env_steps
        self.episodes += 1
        self.policy_lags.append(self.learner.version - traj.policy_version)
        if traj.selector_version >= 0:
            self.selector_lags.append(selector_version - traj.selector_version)
        self.fallbacks.append(traj.selector_version < 0)
        if traj.breadcrumb is not None:
            self.reached.append(bool(traj.reached_breadcrumb))
        self.frontier = min(self.frontier, float(self.task.oracle_distance(traj.achieved_goals, self.info.goal).min()))

    def train(self, max_steps: int | None = None, exactly: int | None = None) -> int:
        """Spend the earned credit (at most ``max_steps`` gradient steps; ``exactly``: that many, whatever the
        credit); returns the steps taken."""
        return self.learner.train(self.buffer, max_steps, exactly)

    def cap_credit(self, max_steps_behind: int) -> int:
        """Decoupled collection: keep at most ``max_steps_behind`` env steps' worth of untrained credit (the
        newest: the buffer holds the freshest data), skip the rest; returns the samples skipped now."""
        members = self.learner.members  # credit is each member's share of the samples (learner.group)
        cap = max_steps_behind * self.cfg.policy.replay_ratio / members
        skipped = int(max(self.learner.sample_credit - cap, 0.0))
        self.learner.sample_credit -= skipped
        self.samples_skipped += skipped * members
        return skipped * members

    @property
    def backlog_steps(self) -> int:
        """Env steps taken in whose gradient samples are not trained yet."""
        return int(self.learner.sample_credit * self.learner.members / max(self.cfg.policy.replay_ratio, 1e-9))

    @property
    def replay_ratio_met(self) -> float:
        """Gradient samples trained per env step taken in (demo steps included), so far."""
        return self.learner.samples_trained / max(self.env_steps + self.demo_steps, 1)

    def steps_below_ratio(self, min_ratio: float) -> int:
        """Env steps taken in beyond what the samples trained so far cover at ``min_ratio`` per step (decoupled
        collection's backlog: 0 while the replay ratio met is at least ``min_ratio``)."""
        if min_ratio <= 0:
            return 0
        return max(int(self.env_steps - self.learner.samples_trained / min_ratio), 0)

    def steps_above_ratio(self, min_ratio: float, most: int) -> int:
        """Env steps that may still be taken in before the replay ratio met falls to ``min_ratio`` (at most
        ``most``; no floor: ``most``)."""
        if min_ratio <= 0:
            return most
        return min(max(int(self.learner.samples_trained / min_ratio - self.env_steps), 0), most)

    # -- 3. evaluation and checkpoints -------------------------------------------------------
    def evaluation_due(self, trained_first: bool = True) -> bool:
        """Every ``eval_every_steps`` env steps taken in, and at the budget; with ``trained_first`` only once
        what was taken in is trained on (as ``fewhug train`` does), so both runners evaluate the same policy
        (decoupled collection evaluates on schedule, however far training is behind)."""
        due = self.env_steps >= self.next_eval or self.at_budget
        return due and (not trained_first or self.learner.sample_credit < self.cfg.policy.batch_size)

    def evaluate(self, labels_used: int, selector_version: int, extra: dict | None = None,
                 checkpoint_extra: dict | None = None) -> bool:
        """Evaluate, write a metrics row (``extra``: more columns) and a checkpoint (``checkpoint_extra``:
        more state, e.g. the selector's in one process); True when it is time to stop."""
        assert self.report is not None, "only the member that reports evaluates"
        self.next_eval = (self.env_steps // self.cfg.eval_every_steps + 1) * self.cfg.eval_every_steps

        def mean(xs, digits):
            return round(float(np.mean(xs)), digits) if xs else None

        done = self.report.evaluate(self.policy, {
            "env_steps": self.env_steps, "episodes": self.episodes, "labels_used": labels_used,
            "frontier_distance": self.frontier, "policy_version": self.learner.version,
            "selector_version": selector_version, "grad_samples": self.learner.samples_trained,
            "mean_policy_lag": mean(self.policy_lags, 1), "mean_selector_lag": mean(self.selector_lags, 2),
            "breadcrumb_fallback_fraction": mean(self.fallbacks, 4),
            "breadcrumb_reached_fraction": mean(self.reached, 4),
            "blocked_action_prob": self.learner.blocked_probability(self.buffer),
            # gradient samples per env step actually trained (the replay ratio met), and what was skipped
            "replay_ratio": round(self.replay_ratio_met, 1),
            "samples_skipped": self.samples_skipped, **(extra or {})})
        self.reached.clear()
        self.report.checkpoint({"learner": self.learner.state_dict(), "counters": {
            "env_steps": self.env_steps, "episodes": self.episodes, "frontier_distance": self.frontier,
            "selector_version": selector_version, "labels_used": labels_used,
            "samples_skipped": self.samples_skipped}, **(checkpoint_extra or {})})
        return done or self.at_budget

    def counters(self, labels_used: int) -> dict:
        return {"env_steps": self.env_steps, "episodes": self.episodes, "labels_used": labels_used}

    def visited_states(self, n: int = 3000) -> np.ndarray | None:
        """States for the heatmaps' scatter."""
        return self.buffer.sample_states(n, self.rng) if len(self.buffer) else None

    # -- a restart ----------------------------------------------------------------------------
    def resume(self, first_time, spec=None) -> dict:
        """Load OUT/checkpoint.pt (if there is one yet) and rebuild the buffer and counters from the
        recording. Returns the selector counters the former learner last reported.

        The counters come from the recording, not the checkpoint: every distinct trajectory recorded
        (by sender and sequence number) counts once, including those that arrived after the last
        checkpoint, and ``first_time(sender, seq)`` marks it seen, so a resend from an actor's cache
        is not counted again. The replay-ratio credit is what those env steps earned minus what the
        checkpoint had trained.
        """
        from fewhug.bus import metrics
        from fewhug.bus.codec import trajectory_from_msg
        from fewhug.replay import read_recording

        cfg, out = self.cfg, Path(self.cfg.out)
        path = out / "checkpoint.pt"
        counters: dict = {}
        if path.exists():
            state = torch.load(path, weights_only=False)
            self.learner.load_state_dict(state["learner"])
            counters = state.get("counters", {})
        else:  # died before its first evaluation: a fresh policy, but the data and counters are not lost
            log.warning("bus.resume: no checkpoint at %s yet; the policy starts afresh", path)
        recorded: dict = {}
        trajs, _answers, skipped = read_recording(sorted((out / "mcap").glob("*.mcap")), spec, recorded)
        if skipped:
            log.warning("bus.resume: skipped %d recorded messages that are malformed or do not fit this run", skipped)
            metrics.BUS_MALFORMED.labels("recorded").inc(skipped)
        taken = []
        for msg in trajs:
            if self.env_steps >= cfg.budget_steps:
                break  # the live learner stops taking in at the budget too
            first_time(msg.actor_id, msg.seq)
            self.env_steps += msg.env_steps
            self.episodes += 1
            distance = self.task.oracle_distance(msg.achieved_goals, self.info.goal)
            self.frontier = min(self.frontier, float(distance.min()))
            taken.append(msg)
        for msg in taken[-cfg.policy.buffer_trajectories:]:
            self.buffer.add(trajectory_from_msg(msg))
        if counters.get("env_steps", 0) > self.env_steps:  # no recording (bus.record off) or one cut short
            log.warning("bus.resume: the recording holds %d env steps, the checkpoint %d; counting from the "
                        "checkpoint (exact only with the recorder on)", self.env_steps, counters["env_steps"])
            self.env_steps, self.episodes = counters["env_steps"], counters["episodes"]
            self.frontier = min(self.frontier, counters.get("frontier_distance", float("inf")))
        # credit skipped by decoupled collection before the checkpoint stays skipped (and counted once)
        self.samples_skipped = counters.get("samples_skipped", 0)
        self.learner.sample_credit = max(self.env_steps * cfg.policy.replay_ratio - self.learner.samples_trained
                                         - self.samples_skipped, 0.0) / self.learner.members
        # The former learner may have published (and reported) versions past its last checkpoint: continue
        # above all of them, so a version number never names two nets.
        last_row = _last_metrics_row(out)
        self.learner.version = max(self.learner.version, recorded["max_policy_version"] + 1,
                                   last_row.get("policy_version", -1) + 1)
        self.next_eval = (self.env_steps // cfg.eval_every_steps + 1) * cfg.eval_every_steps
        # a row may be newer than the checkpoint (killed in between): a metrics row never shows fewer than before
        return {key: max(counters.get(key, 0), last_row.get(key, 0)) for key in ("selector_version", "labels_used")}


def _last_metrics_row(out: Path) -> dict:
    path = out / "metrics.jsonl"
    lines = [x for x in path.read_text().splitlines() if x.strip()] if path.exists() else []
    try:
        return json.loads(lines[-1]) if lines else {}
    except ValueError:  # a torn last line (killed mid-write): the one before
        return json.loads(lines[-2]) if len(lines) > 1 else {}
