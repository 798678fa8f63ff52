"""Plain data that flows between the pieces (and over the bus: ``fewhug.bus.codec``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

Answer = Literal["left", "right", "dont_know"]
ANSWERS: tuple[str, ...] = ("left", "right", "dont_know")


@dataclass
class Trajectory:
    """One stored episode after no-change steps were cut.

    ``observations`` and ``achieved_goals`` have one more row than ``actions``:
    action t leads from state t to state t + 1. On the bus it is ``fewhug.bus.codec.TrajectoryMsg``, these
    fields after the sender's: a field added here travels too.
    """

    observations: np.ndarray
    achieved_goals: np.ndarray
    actions: np.ndarray
    commanded_goal: np.ndarray
    breadcrumb: np.ndarray | None = None
    env_steps: int = 0
    """Env steps actually taken, including the cut ones."""
    reached_breadcrumb: bool = False
    policy_version: int = 0
    selector_version: int = 0
    blocked_observations: np.ndarray | None = None
    """States where an action changed nothing (cut from the path), one row per distinct (state, action) ..."""
    blocked_actions: np.ndarray | None = None
    """... and that action: the learner may lower its probability there (``policy.blocked_weight``)."""

    def __len__(self) -> int:
        return len(self.actions)


@dataclass
class Comparison:
    """'Which of these two states is closer to the goal?' and its answer.

    ``left`` means ``state_left`` is closer. "don't know" answers are stored but
    not trained on.
    """

    state_left: np.ndarray
    state_right: np.ndarray
    goal: np.ndarray
    answer: Answer
    labeller_id: str = "synthetic"
    meta: dict = field(default_factory=dict)
