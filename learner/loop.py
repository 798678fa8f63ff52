"""The learner's part of Algorithm 1, once, with no bus code.

``fewhug train`` and the learner service (``learner/service.py``) both drive a ``LearnerLoop``:

    pretrain on demos (optional) -> take in trajectories -> train at the replay ratio
    -> evaluate and checkpoint every ``eval_every_steps`` env steps -> summary.

What differs between the runners is only where trajectories come from (the same process's actor,
or the bus) and where the selector's counters come from (passed in at each evaluation).
"""

from __future__ import annotations

import collections
import copy
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from fewhug import checkpoint
from fewhug.builder import EnvInfo, make_policy
from fewhug.bus import metrics
from fewhug.config import TrainConfig
from fewhug.demos import behaviour_cloning
from fewhug.learner.gcsl import GCSLLearner
from fewhug.learner.replay import TrajectoryBuffer
from fewhug.reporting import RunReport
from fewhug.types import Trajectory

log = logging.getLogger("fewhug.learner")
STALENESS_WINDOW = 200  # trajectories the staleness means in a metrics row are taken over
GOOD_STATE_EVERY = 500
"""Gradient steps between the copies of the last good state a non-finite training slice is undone to (a copy
costs about what one gradient step of the default net does: every 500 steps it is ~0.2 % of training)."""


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
        self._last_good: dict = {}  # a copy of the policy and optimiser state, finite (_keep_finite)
        self._last_good_version = 0
        self.nonfinite_refused = 0  # training slices undone for non-finite weights (_keep_finite)
        self._last_nonfinite_log = -float("inf")
        self._keep_finite(remember=True)

    @property
    def at_budget(self) -> bool:
        return self.env_steps >= self.cfg.budget_steps

    # -- 1. demonstrations ---------------------------------------------------------------
    def pretrain(self, demos: list[Trajectory]) -> None:
        """Paper D.1: the demos go in the buffer and the policy is cloned from them."""
        self.demo_steps = behaviour_cloning(self.learner, self.buffer, demos, self.cfg, self.rng)
        self._keep_finite(remember=True)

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
        credit); returns the steps taken. A slice that leaves a weight or optimiser moment not finite is undone
        (``_keep_finite``), so what is published, evaluated or checkpointed next is always finite."""
        steps = self.learner.train(self.buffer, max_steps, exactly)
        if steps:
            self._keep_finite()
        return steps

    def _keep_finite(self, remember: bool = False) -> None:
        """If a weight or optimiser moment is not finite, put the last good state back, count it
        (``fewhug_learner_nonfinite_refused_total``) and say so (at most every 10 s); otherwise copy the state
        as the last good one every ``GOOD_STATE_EVERY`` steps (or now, ``remember``). The version and samples
        trained go on counting: a version number never names two nets. A data-parallel group's members hold the
        same nets step for step (same versions): each undoes the same slice, to the same state."""
        state = {"policy": self.policy.state_dict(), "optimizer": self.learner.optimizer.state_dict()}
        bad = [] if _sums_finite(state) else checkpoint.not_finite(state)  # (exact, only when the sums are not)
        if not bad:
            if remember or self.learner.version >= self._last_good_version + GOOD_STATE_EVERY:
                self._last_good, self._last_good_version = copy.deepcopy(state), self.learner.version
            return
        self.policy.load_state_dict(self._last_good["policy"])
        self.learner.optimizer.load_state_dict(self._last_good["optimizer"])
        self.nonfinite_refused += 1
        metrics.NONFINITE_REFUSED.inc()
        if time.monotonic() - self._last_nonfinite_log >= 10.0:
            log.warning("training made %s not finite: undone, the weights and optimiser state of step %d put back "
                        "(%d times so far)", ", ".join(bad[:3]), self._last_good_version, self.nonfinite_refused)
            self._last_nonfinite_log = time.monotonic()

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

        A checkpoint whose digest fails, or that holds a tensor that is not finite, is refused (one warning, and
        ``fewhug_learner_checkpoints_refused_total``) and the previous one (checkpoint.prev.pt) used, or none
        (a fresh policy: the recording alone). What the recording could not give back (a file cut short, a
        damaged chunk, trajectories the former learner had taken in that it lacks) is said in one warning and
        counted in ``fewhug_learner_resume_unread_*``; the launcher says both on its stderr.

        The counters come from the recording, not the checkpoint: every distinct trajectory recorded
        (by sender and sequence number) counts once, including those that arrived after the last
        checkpoint, and ``first_time(sender, seq)`` marks it seen, so a resend from an actor's cache
        is not counted again. The replay-ratio credit is what those env steps earned minus what the
        checkpoint had trained.
        """
        from fewhug.bus.codec import trajectory_from_msg
        from fewhug.replay import read_recording

        cfg, out = self.cfg, Path(self.cfg.out)
        state = self._load_checkpoint(out)
        counters: dict = state.get("counters", {}) if state else {}
        recorded: dict = {}
        paths = sorted((out / "mcap").glob("*.mcap"))
        trajs, _answers, skipped = read_recording(paths, spec, recorded)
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
        last_row = _last_metrics_row(out)
        if paths:  # (none: bus.record off, or nothing recorded yet; the counters then come from the checkpoint)
            self._say_what_the_recording_lacks(recorded["damage"], counters, last_row)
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
        self.learner.version = max(self.learner.version, recorded["max_policy_version"] + 1,
                                   last_row.get("policy_version", -1) + 1)
        self.next_eval = (self.env_steps // cfg.eval_every_steps + 1) * cfg.eval_every_steps
        self._keep_finite(remember=True)
        # a row may be newer than the checkpoint (killed in between): a metrics row never shows fewer than before
        return {key: max(counters.get(key, 0), last_row.get(key, 0)) for key in ("selector_version", "labels_used")}

    def _load_checkpoint(self, out: Path) -> dict | None:
        """The newest good checkpoint's state, loaded into the learner (checkpoint.pt, else checkpoint.prev.pt);
        None when there is none (then the policy starts afresh)."""
        fresh = copy.deepcopy(self.learner.state_dict())
        refused: list[checkpoint.Refused] = []
        used, state = "recording", None
        for name, source in (("checkpoint.pt", "checkpoint"), (checkpoint.PREVIOUS, "previous")):
            path = out / name
            if not path.exists():
                continue
            try:
                state = checkpoint.load(path)
                try:
                    self.learner.load_state_dict(state["learner"])
                except (KeyError, TypeError, ValueError, RuntimeError) as e:  # another run's nets, say
                    self.learner.load_state_dict(fresh)
                    raise checkpoint.Refused(path, "does_not_fit", f"{type(e).__name__}: {e}") from e
            except checkpoint.Refused as e:
                refused.append(e)
                metrics.CHECKPOINTS_REFUSED.labels(name, e.reason).inc()
                state = None
                continue
            used = source
            break
        for source in metrics.RESUME_SOURCES:
            metrics.RESUMED_FROM.labels(source).set(source == used)
        if refused:
            log.warning("bus.resume: %s", checkpoint.refusal_line([(e.path.name, e.reason) for e in refused], used,
                                                                  [str(e) for e in refused]))
        elif state is None:  # died before its first evaluation: a fresh policy, but the data and counters are not lost
            log.warning("bus.resume: no checkpoint in %s yet; the policy starts afresh", out)
        return state

    def _say_what_the_recording_lacks(self, damage, counters: dict, last_row: dict) -> None:
        """Check the recording against what the former learner said it had taken in (its checkpoint, its last
        metrics row), and say and count what it could not give back."""
        for said in (counters, last_row):  # when they were said is not known: against all the recording holds
            damage.compare(said.get("episodes", 0), said.get("env_steps", 0), damage.trajectories, damage.env_steps)
        if not damage:
            return
        log.warning("bus.resume: %s", damage.line())
        metrics.RESUME_UNREAD_TRAJECTORIES.inc(damage.missing_trajectories)
        metrics.RESUME_UNREAD_ENV_STEPS.inc(damage.missing_env_steps)
        metrics.RESUME_DAMAGED_CHUNKS.inc(damage.damaged_chunks)
        metrics.RESUME_FILES_CUT_SHORT.inc(len(damage.cut_short))


def _sums_finite(state: dict) -> bool:
    """Whether every floating-point tensor of a policy and optimiser state sums to a finite number: a NaN or an
    infinity anywhere makes its sum so (and so would finite values near 1e38, a net that is lost anyway). One
    pass, no copy: ~10x cheaper than ``torch.isfinite`` element by element."""
    tensors = [t for t in state["policy"].values() if t.is_floating_point()]
    tensors += [v for moments in state["optimizer"]["state"].values() for v in moments.values()
                if torch.is_tensor(v) and v.is_floating_point()]
    sums: dict = {}  # by device (Adam keeps its step counts on the CPU): one wait for a GPU, not one per tensor
    for t in tensors:
        sums.setdefault(t.device, []).append(t.sum().float())
    return all(bool(torch.isfinite(torch.stack(each)).all()) for each in sums.values())


def _last_metrics_row(out: Path) -> dict:
    path = out / "metrics.jsonl"
    lines = [x for x in path.read_text().splitlines() if x.strip()] if path.exists() else []
    try:
        return json.loads(lines[-1]) if lines else {}
    except ValueError:  # a torn last line (killed mid-write): the one before
        return json.loads(lines[-2]) if len(lines) > 1 else {}
