"""The goal-reaching env interface every FewHug env implements.

An env is a Gymnasium env with the goal-env dict observation convention
(``observation``, ``achieved_goal``, ``desired_goal``) plus three things the
algorithm and the people need:

* ``oracle_distance(achieved, goal)``: the shaped ground-truth distance (paper,
  Appendix A) used by synthetic labellers and the ``oracle`` method;
* ``is_success(achieved, goal)``: the task's success test;
* ``render_state(achieved, goal)``: an RGB image of a state *and* the goal that a
  person can judge at a glance (the label gateway shows these).

All three take batches: arrays of shape (..., goal_dim) give results of shape (...).
A goal lives in the ``achieved_goal`` space; breadcrumbs are visited achieved goals.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class GoalEnv(gym.Env):
    """Base class: subclasses set the spaces and implement the abstract methods."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    #: Episode length T used by the registration's TimeLimit.
    max_episode_steps: int = 100
    #: Dimension of achieved_goal / desired_goal vectors.
    goal_dim: int = 2

    def oracle_distance(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def is_success(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def render_state(self, achieved: np.ndarray, goal: np.ndarray, size: int = 128) -> np.ndarray:
        """Return a (size, size, 3) uint8 image of one state with the goal drawn on it."""
        raise NotImplementedError

    def scripted_demo(self, rng: np.random.Generator) -> list[int]:
        """Actions of one scripted demonstration from the current state to the goal (optional)."""
        raise NotImplementedError(f"{type(self).__name__} has no scripted demonstrations")

    # -- shared helpers -------------------------------------------------------------
    @property
    def goal(self) -> np.ndarray:
        """The commanded (true) goal of the current episode."""
        return self._goal.copy()

    def render(self):
        return self.render_state(self._achieved(), self._goal)

    def _achieved(self) -> np.ndarray:
        raise NotImplementedError
