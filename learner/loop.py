"""The learner's part of Algorithm 1, once, with no bus code.

``fewhug train``, ``fewhug replay`` and the learner node (``learner/service.py``) all drive a ``LearnerLoop``
by calling ``step`` (``resume`` and ``pretrain`` before):

    pretrain on demos (optional) -> step: take in trajectories -> train at the replay ratio
    -> evaluate and checkpoint every ``eval_every_steps`` env steps -> ... -> summary.

``step`` holds the whole schedule: held or decoupled collection, the training slices, a data-parallel group's
agreement and when to evaluate. What differs between the drivers is only where trajectories come from (the
same process's actor, the recording, or the bus), where the selector's counters come from, and what they do
around a step (``StepHooks``).
"""

from __future__ import annotations

import collections
import copy
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable, Protocol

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

if TYPE_CHECKING:
    from fewhug.learner.group import LearnerGroup
    from fewhug.replay import RecordingDamage

log = logging.getLogger("fewhug.learner")
STALENESS_WINDOW = 200  # trajectories the staleness means in a metrics row are taken over
GOOD_STATE_EVERY = 500
"""Gradient steps between the copies of the last good state a non-finite training slice is undone to (a copy
costs about what one gradient step of the default net does: every 500 steps it is ~0.2 % of training)."""
SLICE_STEPS = 25
"""Gradient steps a node's learner trains in one step: between two slices it serves the bus (a status every 10 ms,
its weights on time), and slices of the credit train what one call on all of it would, step for step."""


class SelectorCounts(Protocol):
    """What the learner knows of the goal selector: its newest version and the labels used (a ``SelectorLoop``
    in one process; in a node, the newest snapshot heard)."""

    @property
    def version(self) -> int: ...

    @property
    def labels_used(self) -> int: ...


@dataclass(frozen=True)
class NoSelector:
    """No selector heard of (``fewhug replay``'s policy part)."""

    version: int = 0
    labels_used: int = 0


@dataclass
class StepHooks:
    """What a driver does around a step (each one optional)."""

    taken_in: Callable[[Trajectory], None] | None = None
    """Told each trajectory as it is taken in, before the training: ``fewhug train``'s selector takes its turn
    there (so an evaluation counts its labels, as the node's counts the snapshots heard meanwhile); the node
    counts it in its metrics."""
    trained: Callable[[], None] | None = None
    """After each step's training, before an evaluation: the node publishes its weights and status there (an
    evaluation takes seconds, and the actors go on with the newest)."""
    row: Callable[[], dict] | None = None
    """More columns for a metrics row (``fewhug train``: how good its breadcrumbs were)."""
    checkpoint: Callable[[], dict] | None = None
    """More state for a checkpoint (``fewhug train``: its selector's)."""


@dataclass(frozen=True)
class StepResult:
    """What one ``LearnerLoop.step`` did."""

    trained: int = 0
    """Gradient steps taken."""
    evaluated: bool = False
    """A metrics row and a checkpoint were written."""
    done: bool = False
    """The schedule is over (the target reached, the budget spent, or asked to stop): step no more."""


@dataclass(frozen=True)
class Resumed:
    """What ``LearnerLoop.resume`` found."""

    selector_version: int
    """The selector counters the former learner last reported (a row may be newer than its checkpoint)."""
    labels_used: int
    taken: int
    """How many of the recording's trajectories (the first ones) were taken in: the rest lie past the budget."""


class LearnerLoop:
    """Replay buffer, GCSL learner, counters and the evaluation schedule of one run."""

    def __init__(self, cfg: TrainConfig, info: EnvInfo, task, report: RunReport | None, device,
                 rng: np.random.Generator, group: LearnerGroup | None = None, ratio_floor: float | None = None,
                 slice_steps: int | None = None):
        """``report``: None where nothing is evaluated (a data-parallel member that does not lead, ``fewhug
        replay``); ``group``: the data-parallel group this learner is one member of (``learner.group``);
        ``ratio_floor``: decoupled collection (``bus.collection``: actors collect on without waiting for the
        learner, the replay ratio a ceiling) keeps the replay ratio met above this floor (``bus.min_replay_ratio``);
        None: held collection (actors pause on the learner's backlog, or wait for it in one process);
        ``slice_steps``: the most gradient steps a ``step`` trains (None: all the credit, where nothing waits to
        be served meanwhile)."""
        self.cfg, self.info, self.task, self.report, self.rng = cfg, info, task, report, rng
        self.group, self.slice_steps = group, slice_steps
        self.decoupled, self.ratio_floor = ratio_floor is not None, ratio_floor or 0.0
        self.leads = group is None or group.leads
        """Its credit sets the steps the group trains (rank 0 of a group, or a learner alone)."""
        self._ending = False  # an evaluation said the run is over (a group hears it at the next agreement)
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
        self.next_eval = 0  # the next step evaluates what behaviour cloning alone achieves, at 0 env steps

    # -- the schedule: one step, every driver's ---------------------------------------------
    def step(self, incoming: collections.deque[Trajectory], selector: SelectorCounts, stop: bool = False,
             hooks: StepHooks | None = None) -> StepResult:
        """One turn of the learner's schedule, the same for ``fewhug train`` (after each episode), ``fewhug
        replay`` (once, on the whole recording) and the learner node (each turn of its main loop):

        1. take in what ``incoming`` holds, from the left (what is left waits for a later step), up to the
           budget: held collection nothing past an evaluation that is due (it evaluates what was taken in,
           trained on); decoupled collection, or a learner that does not evaluate, everything at once;
        2. decoupled: keep at most ``bus.max_backlog_steps`` env steps' worth of untrained credit;
        3. train at the replay ratio, at most ``slice_steps`` gradient steps; a data-parallel group agrees on
           the steps (its leader's credit: a member that missed a trajectory must not hold the group back) and
           on whether to stop (any member asks), so the collective calls pair up;
        4. evaluate (a metrics row, a checkpoint) every ``eval_every_steps`` env steps taken in, at the budget
           and after behaviour cloning: held, once what was taken in is trained on; decoupled, on schedule.

        ``stop``: the driver stops (a signal); a group hears it at this step's agreement, as it hears an
        evaluation's end of the run at the step after it."""
        hooks = hooks or StepHooks()
        stop = stop or self._ending
        if not stop:
            self._take_in_from(incoming, selector, hooks.taken_in)
        if self.decoupled:
            metrics.LEARNER_SKIPPED_SAMPLES.inc(self.cap_credit(self.cfg.bus.max_backlog_steps))
        steps = self._slice()
        if self.group is not None:
            steps, stop = self.group.agree(steps, stop)
        if stop:
            return StepResult(done=True)
        trained = self.train(max_steps=steps) if self.leads else self.train(exactly=steps)
        if hooks.trained is not None:
            hooks.trained()
        if self.report is None or not self.evaluation_due(trained_first=not self.decoupled):
            return StepResult(trained)
        self._ending = self.evaluate(selector.labels_used, selector.version, hooks.row() if hooks.row else None,
                                     hooks.checkpoint() if hooks.checkpoint else None)
        return StepResult(trained, evaluated=True, done=self._ending and self.group is None)

    def _take_in_from(self, incoming: collections.deque[Trajectory], selector: SelectorCounts,
                      taken_in: Callable[[Trajectory], None] | None) -> None:
        """Step 1: held collection stops at an evaluation that is due; decoupled, or not evaluating, does not."""
        while incoming and not self.at_budget and (
                self.decoupled or self.report is None or self.env_steps < self.next_eval):
            traj = incoming.popleft()
            self.take_in(traj, selector.version)
            if taken_in is not None:
                taken_in(traj)

    def _slice(self) -> int:
        """Step 3's gradient steps: what the credit pays for, at most ``slice_steps``; a member of a group that
        does not lead offers a whole slice once it holds data (the group takes the fewest any member offers)."""
        most = self.slice_steps
        if self.leads:
            available = self.learner.steps_available()
            return available if most is None else min(available, most)
        return (SLICE_STEPS if most is None else most) * (len(self.buffer) > 0)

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

    def backlog(self, waiting_steps: int) -> int:
        """What actors pause on (a learner status's ``backlog_steps``): the env steps received and not trained
        on yet, ``waiting_steps`` of them not taken in yet; held collection: every one counts; decoupled: only
        those below the replay-ratio floor (``bus.min_replay_ratio``)."""
        untrained = self.steps_below_ratio(self.ratio_floor) if self.decoupled else self.backlog_steps
        return untrained + waiting_steps

    def headroom(self, waiting_steps: int, most: int) -> int:
        """Decoupled collection: the env steps actors may still send before the replay ratio met falls to its
        floor (at most ``most``). What they sent meanwhile, ``waiting_steps``, eats it first: a late status, say
        during an evaluation, must not pause actors while the learner is far above its floor. Held: 0."""
        if not self.decoupled:
            return 0
        return max(self.steps_above_ratio(self.ratio_floor, most) - waiting_steps, 0)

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
    def resume(self, trajectories: Iterable[Trajectory], max_policy_version: int = -1,
               damage: RecordingDamage | None = None) -> Resumed:
        """Load OUT/checkpoint.pt (if there is one yet) and rebuild the buffer and counters from the recorded
        ``trajectories`` (decoded, deduplicated, in the order recorded: ``learner.service.resume_from_recording``
        reads them). ``max_policy_version``: the highest version the recording shows published or reported;
        ``damage``: what the recording could not give back (``fewhug.replay.RecordingDamage``; None: no
        recording at all).

        A checkpoint whose digest fails, or that holds a tensor that is not finite, is refused (one warning, and
        ``fewhug_learner_checkpoints_refused_total``) and the previous one (checkpoint.prev.pt) used, or none
        (a fresh policy: the recording alone). What the recording could not give back (a file cut short, a
        damaged chunk, trajectories the former learner had taken in that it lacks) is said in one warning and
        counted in ``fewhug_learner_resume_unread_*``; the launcher says both on its stderr.

        The counters come from the recording, not the checkpoint: every distinct trajectory recorded counts
        once, including those that arrived after the last checkpoint, up to the budget (``Resumed.taken``: the
        caller marks those seen, so a resend from an actor's cache is not counted again). The replay-ratio
        credit is what those env steps earned minus what the checkpoint had trained.
        """
        cfg, out = self.cfg, Path(self.cfg.out)
        state = self._load_checkpoint(out)
        counters: dict = state.get("counters", {}) if state else {}
        kept: collections.deque[Trajectory] = collections.deque(maxlen=cfg.policy.buffer_trajectories)
        taken = 0
        for traj in trajectories:
            if self.env_steps >= cfg.budget_steps:
                break  # the live learner stops taking in at the budget too
            self.env_steps += traj.env_steps
            self.episodes += 1
            self.frontier = min(self.frontier, float(self.task.oracle_distance(traj.achieved_goals,
                                                                               self.info.goal).min()))
            kept.append(traj)
            taken += 1
        for traj in kept:
            self.buffer.add(traj)
        last_row = _last_metrics_row(out)
        if damage is not None:  # (None: bus.record off, or nothing recorded yet: the checkpoint's counters count)
            self._say_what_the_recording_lacks(damage, counters, last_row)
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
        self.learner.version = max(self.learner.version, max_policy_version + 1,
                                   last_row.get("policy_version", -1) + 1)
        self.next_eval = (self.env_steps // cfg.eval_every_steps + 1) * cfg.eval_every_steps
        self._keep_finite(remember=True)
        # a row may be newer than the checkpoint (killed in between): a metrics row never shows fewer than before
        seen = {key: max(counters.get(key, 0), last_row.get(key, 0)) for key in ("selector_version", "labels_used")}
        return Resumed(seen["selector_version"], seen["labels_used"], taken)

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
