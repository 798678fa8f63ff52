"""The selector's part of Algorithm 1, once, with no bus code.

``fewhug train`` and the selector service (``selector/service.py``) both drive a ``SelectorLoop``:

    warm start on demos (optional) -> count episodes -> every N episodes choose M pairs to ask
    -> take in answers (until the freeze) -> train a round (a new version) -> draw breadcrumbs.

In ``fewhug train`` the candidates buffer is the learner's replay buffer and answers come back at
once; in the service it is a copy built from the bus and answers arrive whenever people give them.
"""

from __future__ import annotations

import numpy as np

from fewhug.builder import EnvInfo
from fewhug.config import TrainConfig
from fewhug.demos import warm_start_comparisons
from fewhug.learner.replay import TrajectoryBuffer
from fewhug.selector.breadcrumbs import SelectorSampler, breadcrumb_candidates, make_sampler
from fewhug.selector.model import GoalSelector
from fewhug.selector.pick import ClosestPick
from fewhug.selector.queries import choose_pairs
from fewhug.types import Comparison, Trajectory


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

    def observe(self, traj: Trajectory, store: bool = True) -> None:
        """One more episode; ``store``: keep it as a candidate (False where the buffer is the learner's, which
        has it already)."""
        if store:
            self.candidates.add(traj)
        if self._watch_goal and not self.goal_reached and not self.info.images:
            self.goal_reached = bool(np.any(self.task.is_success(traj.achieved_goals, self.info.goal)))
        self.episodes += 1

    def questions_due(self) -> bool:
        """fewhug, human_preferences and ddl only (the others use no labels), every ``queries.every_episodes``
        episodes (with ``queries.stop_at_goal``, until exploration has reached the goal)."""
        stopped = self.goal_reached and self.cfg.queries.stop_at_goal
        return (self.cfg.method in ("fewhug", "human_preferences", "ddl") and not self.frozen and not stopped
                and self.episodes - self._asked_at >= self.cfg.queries.every_episodes)

    def questions(self, rng: np.random.Generator, distance_fn) -> list[tuple[np.ndarray, np.ndarray]]:
        """The next M pairs to ask; ``distance_fn`` is the f breadcrumbs are drawn with (pair_choice=breadcrumb)."""
        self._asked_at = self.episodes
        focus = SelectorSampler.from_config(distance_fn, self.cfg.selector)
        return choose_pairs(self.candidates, self.cfg.queries, rng, lambda pool: focus.probs(pool, self.info.goal))

    def ask(self, labeller, rng: np.random.Generator) -> int:
        """Ask a synthetic ``labeller`` the next questions (drawn with the current f), store the answers and
        train a round if any came; returns the labels added."""
        goal, new = self.info.goal, 0
        if self.closest is not None:  # no model to train: each answer keeps the pick or replaces it
            self._asked_at, q = self.episodes, self.cfg.queries
            pool = self.candidates.recent_states(q.last_trajectories, q.last_steps)
            return sum(self.add_label(c) for c in self.closest.ask(pool, q.pairs_per_round, labeller, goal, rng))
        for left, right in self.questions(rng, self.selector.distance):
            answer = labeller.answer(left, right, goal)
            if answer is None:
                continue  # the annotator is silent: nothing to store, nothing counted
            new += self.add_label(Comparison(left, right, goal, answer, labeller.labeller_id))
        if new:
            self.train_round()
        return new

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
        return breadcrumb_candidates(self.candidates, self.cfg.selector, rng)

    def sampler(self, distance_fn):
        """The breadcrumb sampler of ``cfg.method`` over f = ``distance_fn`` (the served version's)."""
        return make_sampler(self.cfg, distance_fn, self.task)
