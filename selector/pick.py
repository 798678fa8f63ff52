"""A goal selector with no model: the visited state the labeller judged closest to the goal so far.

The paper's non-parametric comparison (DDL's goal choice, Fig. 3.6 top-left): each question pits the
current pick against a state from the pool fewhug asks about (the last k states of the last K episodes)
and the closer one stays, one binary comparison per question, so labels count as fewhug's do. Nothing
generalises from an answer: it moves the pick or it does not. Used by the ``ddl`` baseline (its reward's
goal) and by ``selector.goal_choice closest_pick`` (the breadcrumb itself).
"""

from __future__ import annotations

import numpy as np

from fewhug.types import Comparison


class ClosestPick:
    """The state the labeller judged closest to the goal so far, found one binary comparison at a time."""

    def __init__(self):
        self.state: np.ndarray | None = None
        self.changes = 0  # how often a challenger won (or the first pick was made)

    def ask(self, pool: np.ndarray, questions: int, labeller, goal: np.ndarray,
            rng: np.random.Generator) -> list[Comparison]:
        """``questions`` comparisons of the pick against states of ``pool`` (the first, with no pick yet, of
        two pool states); returns the answered ones (a silent labeller's questions are not counted)."""
        asked: list[Comparison] = []
        if len(pool) < 2:
            return asked
        for _ in range(questions):
            if self.state is None:
                i, j = rng.choice(len(pool), size=2, replace=False)
                left, right = pool[i].copy(), pool[j].copy()
            else:
                left, right = self.state, pool[rng.integers(len(pool))].copy()
            answer = labeller.answer(left, right, goal)
            if answer is None:
                continue
            asked.append(Comparison(left, right, goal, answer, labeller.labeller_id))
            if self.state is None or answer == "right":  # "don't know" keeps the pick it has
                self.state = right if answer == "right" else left
                self.changes += 1
        return asked
