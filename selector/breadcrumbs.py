"""Breadcrumb samplers: which visited state to command next, one per method.

Each takes candidate visited states (achieved goals, shape (N, goal_dim)) and the
true goal and returns the index of the chosen candidate, or None for "command the
true goal".
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np


class BreadcrumbSampler(Protocol):
    def choose(self, candidates: np.ndarray, goal: np.ndarray, rng: np.random.Generator) -> int | None: ...


def softmax_probs(distances: np.ndarray, temperature: float) -> np.ndarray:
    """p_i proportional to exp(-z_i / T) with z the z-scored distances (paper Eq. 2.4).

    z-scoring makes the temperature mean the same thing whatever scale the
    selector's unnormalised outputs have drifted to.
    """
    z = (distances - distances.mean()) / (distances.std() + 1e-8)
    logits = -z / temperature
    logits -= logits.max()
    p = np.exp(logits)
    return p / p.sum()


class SelectorSampler:
    """fewhug: sample by softmax over the learned selector's distances."""

    def __init__(self, distance_fn: Callable[[np.ndarray, np.ndarray], np.ndarray], temperature: float = 1.0):
        self.distance_fn = distance_fn
        self.temperature = temperature

    def probs(self, candidates: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Each candidate's probability of being the breadcrumb."""
        return softmax_probs(self.distance_fn(candidates, goal), self.temperature)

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
