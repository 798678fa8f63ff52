"""Synthetic labellers: answer "which state is closer to the goal?" from an oracle distance.

They stand in for people in benchmarks and tests; each profile models one way
real answers go wrong (paper 3.3, D.3). An answer is "left" (the left state is
closer), "right", "dont_know", or None (no answer: the labeller is silent). The bus labeller and the
synthetic annotators of ``fewhug annotate`` answer with one (see the package's docstring).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from fewhug.config import LABELLER_PROFILES, LabellerConfig


class SyntheticLabeller:
    """One synthetic labeller with a profile:

    perfect      true answer
    noisy        N(0, sigma) added to each distance before comparing
    dont_know    "don't know" when |d1 - d2| < dont_know_margin
    flip         wrong answer with probability flip_prob
    left_bias    "left" with probability left_prob, otherwise true answer
    adversarial  true answer for ``wrong_goal`` instead of the asked goal
    silent       true answer for the first ``silent_after`` questions, then none
    """

    def __init__(self, profile: str, params: LabellerConfig,
                 oracle_distance: Callable[[np.ndarray, np.ndarray], np.ndarray],
                 rng: np.random.Generator, default_wrong_goal: np.ndarray | None = None,
                 labeller_id: str = "synthetic"):
        if profile not in LABELLER_PROFILES:
            raise ValueError(f"labeller: unknown profile {profile!r}; choose from {', '.join(LABELLER_PROFILES)}")
        self.profile = profile
        self.params = params
        self.oracle_distance = oracle_distance
        self.rng = rng
        self.labeller_id = labeller_id
        self.answered = 0
        wrong = params.wrong_goal if params.wrong_goal is not None else default_wrong_goal
        self.wrong_goal = None if wrong is None else np.asarray(wrong, dtype=np.float32)
        if profile == "adversarial" and self.wrong_goal is None:
            raise ValueError("labeller_params.wrong_goal: the adversarial profile needs a wrong goal")

    def answer(self, left: np.ndarray, right: np.ndarray, goal: np.ndarray) -> str | None:
        p, prof = self.params, self.profile
        if prof == "silent" and self.answered >= p.silent_after:
            return None
        if prof == "adversarial":
            goal = self.wrong_goal
        d_left, d_right = self.oracle_distance(np.stack([left, right]), goal)
        if prof == "noisy":
            d_left, d_right = np.array([d_left, d_right]) + self.rng.normal(0.0, p.sigma, size=2)
        self.answered += 1
        if prof == "dont_know" and abs(d_left - d_right) < p.dont_know_margin:
            return "dont_know"
        if prof == "left_bias" and self.rng.random() < p.left_prob:
            return "left"
        truth = "left" if d_left < d_right else "right"
        if d_left == d_right:
            truth = "left" if self.rng.random() < 0.5 else "right"
        if prof == "flip" and self.rng.random() < p.flip_prob:
            return "right" if truth == "left" else "left"
        return truth
