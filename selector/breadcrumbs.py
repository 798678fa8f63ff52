"""Breadcrumb samplers: which visited state to command next, one per method.

Each takes candidate visited states (achieved goals, shape (N, goal_dim)) and the
true goal and returns the index of the chosen candidate, or None for "command the
true goal".
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

import numpy as np
from scipy.stats import rankdata

if TYPE_CHECKING:
    from fewhug.config import SelectorConfig, TrainConfig
    from fewhug.learner.replay import TrajectoryBuffer


class BreadcrumbSampler(Protocol):
    def choose(self, candidates: np.ndarray, goal: np.ndarray, rng: np.random.Generator) -> int | None: ...


def softmax_probs(distances: np.ndarray, temperature: float, scale: str = "zscore") -> np.ndarray:
    """p_i proportional to exp(-z_i / T) with z the z-scored distances (paper Eq. 2.4).

    z-scoring makes the temperature mean the same thing whatever scale the
    selector's unnormalised outputs have drifted to. ``scale="rank"`` z-scores the distances' ranks
    instead (``selector.score_scale``): a few candidates scored far out (a selector extrapolating to
    states it has no labels for) then cannot squeeze the others' z-scores together into a near-uniform draw.
    """
    if scale == "rank":
        distances = rankdata(distances)
    elif scale != "zscore":
        raise ValueError(f"score scale must be zscore or rank, got {scale!r}")
    z = (distances - distances.mean()) / (distances.std() + 1e-8)
    logits = -z / temperature
    logits -= logits.max()
    p = np.exp(logits)
    return p / p.sum()


class RememberedDistance:
    """f(s, g) of one immutable selector version, each (state, goal) row scored once.

    Breadcrumb candidates are the recent visited states, nearly the same from one request to the
    next: remembering their scores leaves one small forward pass per request (for the states that
    arrived since) instead of one over every candidate. Safe from several threads at once (a race
    only scores a row twice). Holds at most ``capacity`` rows, then starts again.
    """

    def __init__(self, distance_fn: Callable[[np.ndarray, np.ndarray], np.ndarray], capacity: int = 100_000):
        self.distance_fn = distance_fn
        self.capacity = capacity
        self._scores: dict[bytes, dict[bytes, float]] = {}  # goal -> state row -> f
        self._rows = 0

    @staticmethod
    def _keys(states: np.ndarray) -> list[bytes]:
        if states[0].nbytes <= 64:  # vector states: the row's own bytes
            return states.view(np.dtype((np.void, states[0].nbytes))).ravel().tolist()
        return [hashlib.blake2b(r.tobytes(), digest_size=16).digest() for r in states]  # images: a digest

    def __call__(self, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        states, goal = np.ascontiguousarray(states), np.ascontiguousarray(goal)
        if len(states) == 0 or goal.shape != states.shape[1:]:  # no rows, or a goal per row: not remembered
            return self.distance_fn(states, goal)
        keys = self._keys(states)
        if self._rows + len(keys) > self.capacity:
            self._scores, self._rows = {}, 0
        scores = self._scores.setdefault(self._keys(goal[None])[0], {})
        known = [scores.get(k) for k in keys]
        missing = [i for i, v in enumerate(known) if v is None]
        if missing:
            fresh = self.distance_fn(states[missing], goal)
            for i, v in zip(missing, fresh.tolist()):
                known[i] = scores[keys[i]] = v
            self._rows += len(missing)
        return np.asarray(known, dtype=np.float32)


class SelectorSampler:
    """fewhug: sample by softmax over the learned selector's distances."""

    def __init__(self, distance_fn: Callable[[np.ndarray, np.ndarray], np.ndarray], temperature: float = 1.0,
                 scale: str = "zscore"):
        softmax_probs(np.zeros(1), temperature, scale)  # an unknown scale fails here, not at the first draw
        self.distance_fn = distance_fn
        self.temperature = temperature
        self.scale = scale

    @classmethod
    def from_config(cls, distance_fn: Callable[[np.ndarray, np.ndarray], np.ndarray], cfg) -> SelectorSampler:
        """The softmax of ``cfg`` (a SelectorConfig): breadcrumbs and breadcrumb-focused questions draw alike."""
        return cls(distance_fn, cfg.temperature, cfg.score_scale)

    def probs(self, candidates: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Each candidate's probability of being the breadcrumb."""
        return softmax_probs(self.distance_fn(candidates, goal), self.temperature, self.scale)

    def choose(self, candidates, goal, rng):
        return int(rng.choice(len(candidates), p=self.probs(candidates, goal)))


class OracleSampler:
    """oracle: the candidate closest to the goal by the env's true distance."""

    def __init__(self, oracle_distance: Callable[[np.ndarray, np.ndarray], np.ndarray]):
        self.oracle_distance = oracle_distance

    def choose(self, candidates, goal, rng):
        return int(np.argmin(self.oracle_distance(candidates, goal)))


class TrueGoalSampler:
    """gcsl: always command the true goal."""

    def choose(self, candidates, goal, rng):
        return None


class SometimesTrueGoal:
    """Commands the true goal with probability ``p``, else asks ``inner`` (the paper, section 3: "a small
    probability of sampling the final goal"): the policy then also gathers data where it is evaluated."""

    def __init__(self, inner: BreadcrumbSampler, p: float):
        self.inner, self.p = inner, p

    def choose(self, candidates, goal, rng):
        if rng.random() < self.p:
            return None
        return self.inner.choose(candidates, goal, rng)


class LowDensitySampler:
    """uniform (Go-Explore/LEXA-like): the candidate in the least-visited region.

    Density is estimated by the distance to the k-th nearest other candidate; the
    sparsest candidate wins (ties broken at random).
    """

    def __init__(self, k: int = 10):
        self.k = k

    def choose(self, candidates, goal, rng):
        n = len(candidates)
        if n <= self.k:
            return int(rng.integers(n))
        if np.ndim(candidates) > 2:  # images: density in pixel space
            candidates = np.asarray(candidates, dtype=np.float32).reshape(n, -1)
        sq = (candidates * candidates).sum(-1)
        d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * candidates @ candidates.T, 0.0)
        kth = np.partition(d2, self.k, axis=1)[:, self.k]  # column 0 is the point itself
        best = np.flatnonzero(kth >= kth.max() - 1e-12)
        return int(rng.choice(best))


def make_sampler(cfg: TrainConfig, distance_fn, task):
    """The breadcrumb sampler of ``cfg.method``; ``distance_fn`` is the learned selector's f."""
    if cfg.method == "gcsl":
        return TrueGoalSampler()
    if cfg.method == "fewhug":
        sampler = SelectorSampler.from_config(distance_fn, cfg.selector)
    elif cfg.method == "oracle":
        sampler = OracleSampler(task.oracle_distance)
    else:
        sampler = LowDensitySampler()
    # p = 0 draws nothing, so runs without it stay as they were
    return SometimesTrueGoal(sampler, cfg.selector.true_goal_prob) if cfg.selector.true_goal_prob else sampler


def breadcrumb_candidates(buffer: TrajectoryBuffer, cfg: SelectorConfig, rng: np.random.Generator) -> np.ndarray:
    """Visited states the sampler chooses a breadcrumb from (``selector.candidates``)."""
    if len(buffer) == 0:
        return np.zeros((0, 0), np.float32)
    if cfg.candidates == "recent":
        pool = buffer.recent_states(cfg.candidate_trajectories, cfg.candidate_steps)
        if len(pool) > cfg.num_candidates:
            pool = pool[rng.choice(len(pool), cfg.num_candidates, replace=False)]
        return pool
    return buffer.sample_states(cfg.num_candidates, rng)
