"""The selector's part of Algorithm 1, once, with no bus code.

``fewhug train`` and the selector node (``selector/service.py``) both drive a ``SelectorLoop``:

    warm start on demos (optional) -> count episodes (``observe``) -> ``step``: every N episodes choose
    M pairs to ask, take in answers (until the freeze), train a round (a new version)
    -> draw breadcrumbs (``choose_breadcrumb``).

In ``fewhug train`` the candidates buffer is the learner's replay buffer and answers come back at
once; in the node it is a copy built from the bus and answers arrive whenever people give them.
"""

from __future__ import annotations

import collections
import threading
from typing import NamedTuple, Protocol

import numpy as np

from fewhug.builder import EnvInfo
from fewhug.config import TrainConfig
from fewhug.demos import warm_start_comparisons
from fewhug.learner.replay import TrajectoryBuffer
from fewhug.selector.breadcrumbs import SelectorSampler, breadcrumb_candidates, make_sampler
from fewhug.selector.model import GoalSelector
from fewhug.selector.pick import ClosestPick
from fewhug.selector.queries import choose_pairs
from fewhug.types import Answer, Comparison, Trajectory


class Labeller(Protocol):
    """Who ``SelectorLoop.step`` asks: a synthetic labeller answers at once; the selector node's asks over the
    bus, so its answers come later (``step``'s ``answers``)."""

    labeller_id: str

    def answer(self, left: np.ndarray, right: np.ndarray, goal: np.ndarray) -> Answer | None:
        """Which is closer to ``goal`` (or dont_know); None: no answer now (a silent one, or not yet)."""
        ...


class SelectorStep(NamedTuple):
    """What one ``SelectorLoop.step`` did."""

    labels: int
    """Answers taken in (new labels)."""
    trained: bool
    """Whether a training round ran (a new version of f)."""


def candidate_buffer(cfg: TrainConfig) -> TrajectoryBuffer:
    """What a selector without the learner's buffer keeps of the trajectories it sees: as much as the
    replay buffer for ``selector.candidates=all``, else the recent tail candidates and questions use."""
    if cfg.selector.candidates == "all":
        return TrajectoryBuffer(cfg.policy.buffer_trajectories)
    return TrajectoryBuffer(max(cfg.selector.candidate_trajectories, cfg.queries.last_trajectories))


class SelectorLoop:
    """Labels, the query schedule, the freeze rule, training rounds and breadcrumb draws of one run."""

    def __init__(self, cfg: TrainConfig, info: EnvInfo, task, device, candidates: TrajectoryBuffer):
        self.cfg, self.info, self.task = cfg, info, task
        self.selector = GoalSelector(info.net_goal, cfg.selector, device, seed=cfg.seed)
        self.candidates = candidates
        # held while the candidates change or are drawn from: the selector node observes trajectories and serves
        # breadcrumbs on the bus's threads
        self.lock = threading.Lock()
        # selector.goal_choice closest_pick (the breadcrumb) and ddl (its reward's goal): the labeller's pick,
        # f is never trained
        self.closest = ClosestPick() if cfg.selector.goal_choice == "closest_pick" or cfg.method == "ddl" else None
        self.labels_used = 0
        # by an explored trajectory (queries.stop_at_goal: then no more questions; selector.true_goal_once_reached:
        # then no more breadcrumbs)
        self.goal_reached = False
        self._watch_goal = any((cfg.queries.stop_at_goal, cfg.selector.true_goal_once_reached))
        self.episodes = 0  # seen, for the query schedule
        self._asked_at = 0

    @property
    def version(self) -> int:
        """The selector's version (closest_pick: how often the pick changed)."""
        return self.selector.version if self.closest is None else self.closest.changes

    @property
    def frozen(self) -> bool:
        """``selector.freeze_after_labels`` reached: no more questions, no more training."""
        n = self.cfg.selector.freeze_after_labels
        return n is not None and self.labels_used >= n

    def warm_start(self, demos: list[Trajectory], rng: np.random.Generator, train: bool = True) -> bool:
        """Paper D.1: later-is-closer pairs from the demos (not labels: nobody was asked), then one round
        (``train=False``: a restarted selector, whose versions already include it). True if a round ran."""
        for c in warm_start_comparisons(demos, self.info.goal, self.cfg, rng):
            self.selector.labels.add(c)
        return train and self.selector.train_round()

    def observe(self, traj: Trajectory, store: bool = True) -> bool:
        """One more episode; ``store``: keep it as a candidate (False where the buffer is the learner's, which
        has it already). True if it is the first seen to reach the goal (when that is watched)."""
        with self.lock:
            if store:
                self.candidates.add(traj)
            reached = (self._watch_goal and not self.goal_reached and not self.info.images
                       and bool(np.any(self.task.is_success(traj.achieved_goals, self.info.goal))))
            self.goal_reached = self.goal_reached or reached
            self.episodes += 1
        return reached

    def questions_due(self) -> bool:
        """fewhug, human_preferences and ddl only (the others use no labels), every ``queries.every_episodes``
        episodes (with ``queries.stop_at_goal``, until exploration has reached the goal)."""
        stopped = self.goal_reached and self.cfg.queries.stop_at_goal
        return (self.cfg.method in ("fewhug", "human_preferences", "ddl") and not self.frozen and not stopped
                and self.episodes - self._asked_at >= self.cfg.queries.every_episodes)

    def questions(self, rng: np.random.Generator, distance_fn) -> list[tuple[np.ndarray, np.ndarray]]:
        """The next M pairs to ask; ``distance_fn`` is the f breadcrumbs are drawn with (pair_choice=breadcrumb)."""
        focus = SelectorSampler.from_config(distance_fn, self.cfg.selector)
        with self.lock:
            self._asked_at = self.episodes
            return choose_pairs(self.candidates, self.cfg.queries, rng,
                                lambda pool: focus.probs(pool, self.info.goal))

    def step(self, rng: np.random.Generator, labeller: Labeller,
             answers: collections.deque[Comparison] | None = None, distance_fn=None,
             round_due: bool = True) -> SelectorStep:
        """One turn of the selector's schedule, the same in ``fewhug train`` (after each episode) and in the
        selector node (each turn of its main loop):

        1. questions due (``questions_due``): M pairs, drawn with ``distance_fn`` (the f breadcrumbs are
           served with; default the selector's own), put to ``labeller``; what it answers at once joins
           ``answers`` (fewhug train's synthetic labeller; the node's answers come later, off the bus);
        2. while ``round_due`` (the node's pace: ``selector.min_round_interval_s``), the waiting answers are
           taken in, until the freeze;
        3. a training round if any was new (none for closest_pick: it has no model)."""
        answers = collections.deque() if answers is None else answers
        if self.questions_due():
            answers.extend(self._ask(labeller, rng, distance_fn or self.selector.distance))
        new = 0
        while round_due and answers and self.add_label(answers.popleft()):
            new += 1
        return SelectorStep(new, bool(new) and self.closest is None and self.train_round())

    def _ask(self, labeller: Labeller, rng: np.random.Generator, distance_fn) -> list[Comparison]:
        """The questions due, put to ``labeller``; the comparisons it answered at once."""
        goal, q = self.info.goal, self.cfg.queries
        if self.closest is not None:  # no model to train: each answer keeps the pick or replaces it
            self._asked_at = self.episodes
            pool = self.candidates.recent_states(q.last_trajectories, q.last_steps)
            return self.closest.ask(pool, q.pairs_per_round, labeller, goal, rng)
        answered = []
        for left, right in self.questions(rng, distance_fn):
            answer = labeller.answer(left, right, goal)
            if answer is not None:  # a silent annotator, or one asked over the bus: nothing to store now
                answered.append(Comparison(left, right, goal, answer, labeller.labeller_id))
        return answered

    def ask(self, labeller: Labeller, rng: np.random.Generator) -> int:
        """``step`` with a ``labeller`` in this process (the PPO baselines'): the labels it added."""
        return self.step(rng, labeller).labels

    def add_label(self, c: Comparison) -> bool:
        """Take in one answered comparison; False once frozen (it is not used)."""
        if self.frozen:
            return False
        self.selector.labels.add(c)
        self.labels_used += 1
        return True

    def restore_label(self, c: Comparison) -> None:
        """A label used before a restart: back in the buffer and counted, never asked again."""
        self.selector.labels.add(c)
        self.labels_used += 1

    def train_round(self) -> bool:
        """One round on every trainable label; a new version. False if there is nothing to train on."""
        return self.selector.train_round()

    def draw_candidates(self, rng: np.random.Generator) -> np.ndarray:
        """Visited states a breadcrumb is drawn from (``selector.candidates``; closest_pick: the pick alone,
        none before the first answer, so the true goal is commanded; none once the goal has been reached with
        ``selector.true_goal_once_reached``)."""
        if self.goal_reached and self.cfg.selector.true_goal_once_reached:
            return np.zeros((0, *self.info.goal.shape), np.float32)
        if self.closest is not None:
            pick = self.closest.state
            return np.zeros((0, *self.info.goal.shape), np.float32) if pick is None else pick[None]
        with self.lock:
            return breadcrumb_candidates(self.candidates, self.cfg.selector, rng)

    def choose_breadcrumb(self, sampler, goal: np.ndarray, rng: np.random.Generator,
                          ) -> tuple[np.ndarray, int | None]:
        """The candidates (``draw_candidates``) and the index of the one ``sampler`` commands; None: the true
        goal (also when there are no candidates)."""
        candidates = self.draw_candidates(rng)
        return candidates, sampler.choose(candidates, goal, rng) if len(candidates) else None

    def sampler(self, distance_fn):
        """The breadcrumb sampler of ``cfg.method`` over f = ``distance_fn`` (the served version's)."""
        return make_sampler(self.cfg, distance_fn, self.task)
