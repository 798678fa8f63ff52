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

Optional extras (2-D envs implement them; others may raise ``NotImplementedError``):

* ``scripted_demo(rng)``: actions of one demonstration from the current state;
* ``explore_action(rng)``: one random action for the exploration phase drawn the env's own way
  (``exploration.random_actions env``; the suction envs aim random primitives at the objects);
* ``heatmap_grid(n)`` / ``free_space_mask(points)``: a grid over the map for plots.
"""

from __future__ import annotations

import math
from typing import ClassVar

import gymnasium as gym
import numpy as np

# -- checks of constructor and reset arguments, shared by the envs (errors name the argument) ----

def done_in_order(done: np.ndarray) -> np.ndarray:
    """How many leading stages are done, (..., n) booleans to (...) counts: a stage counts only after all before it."""
    return np.cumprod(done, axis=-1).sum(-1)


def check_render_mode(render_mode: str | None) -> str | None:
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
    return render_mode


def discrete_action(action, n: int) -> int:
    """The move in [0, n) that ``action`` holds: an integer (Python, numpy, or a size-1 array) or a float
    with an integer value; anything else (2.5, True, two numbers, out of range) is a ValueError, not truncated."""
    flat = np.asarray(action).reshape(-1)
    kind = flat.dtype.kind
    whole = flat.size == 1 and (kind in "iu" or (kind == "f" and float(flat[0]).is_integer()))
    if not whole or not 0 <= flat[0] < n:
        raise ValueError(f"action must be an integer in [0, {n - 1}], got {action!r}")
    return int(flat[0])


def check_positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def check_jitter(value, at_most: float = math.inf) -> float:
    """A start jitter: a finite number in [0, at_most]."""
    why = f"start_jitter must be a number in [0, {at_most}]" if math.isfinite(at_most) else \
        "start_jitter must be a number >= 0"
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{why}, got {value!r}") from None
    if not (math.isfinite(value) and 0.0 <= value <= at_most):
        raise ValueError(f"{why}, got {value!r}")
    return value


def check_image_obs(value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"image_obs must be true or false, got {value!r}")
    return bool(value)


#: Side of the image observations of the envs' ``image_obs=True`` (four_rooms_image, block_stacking_image).
OBS_IMAGE_PX = 64


def image_space(size: int = OBS_IMAGE_PX) -> gym.spaces.Box:
    """The space of one (size, size, 3) uint8 image observation."""
    return gym.spaces.Box(0, 255, (size, size, 3), dtype=np.uint8)


def check_reset_options(options: dict | None) -> dict:
    """``reset(options=...)`` may set ``goal`` and/or ``start``; anything else is an error."""
    options = options or {}
    unknown = set(options) - {"goal", "start"}
    if unknown:
        raise ValueError(f"unknown reset options {sorted(unknown)}; known: ['goal', 'start']")
    return options


class GoalEnv(gym.Env):
    """Base class: subclasses set the spaces and implement the abstract methods."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}

    #: Episode length T used by the registration's TimeLimit.
    max_episode_steps: int = 100
    #: Dimension of achieved_goal / desired_goal vectors.
    goal_dim: int = 2
    #: ``is_success`` radius (L2 in achieved-goal space) where the test is a radius; else None.
    success_radius: float | None = None
    #: What a person labelling comparisons is told (the gateway's page shows it above the images).
    label_instructions: str = "Which picture shows the robot closer to reaching the goal?"

    def oracle_distance(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def is_success(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def subtask_fraction(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray | None:
        """Fraction of the task's stages done in order (blocks placed, doors opened), batched;
        None for a task without stages. Reported beside success, which needs every stage."""
        return None

    def render_state(self, achieved: np.ndarray, goal: np.ndarray, size: int = 128) -> np.ndarray:
        """Return a (size, size, 3) uint8 image of one state with the goal drawn on it."""
        raise NotImplementedError

    def scripted_demo(self, rng: np.random.Generator) -> list[int]:
        """Actions of one scripted demonstration from the current state to the goal (optional)."""
        raise NotImplementedError(f"{type(self).__name__} has no scripted demonstrations")

    def explore_action(self, rng: np.random.Generator):
        """One random exploration action from the current state, drawn the env's own way (optional)."""
        raise NotImplementedError(f"{type(self).__name__} has no explore_action "
                                  "(use exploration.random_actions uniform)")

    def _demo_or_noise_free(self, attempt, noise: float, max_steps: int | None) -> list[int]:
        """The scripted demos' retry rule: ``attempt(eps, budget) -> (actions, succeeded)`` runs once
        with a random action at probability ``noise`` per step; if that misses the step budget
        (default T), once more noise-free. Raises RuntimeError if even that fails (a bug in the
        env or its controller, never a reason to hand out a failed demo)."""
        budget = self.max_episode_steps if max_steps is None else int(max_steps)
        for eps in ((noise, 0.0) if noise > 0 else (0.0,)):
            actions, succeeded = attempt(eps, budget)
            if succeeded:
                return actions
        raise RuntimeError(f"{type(self).__name__}: scripted demo did not reach the goal in {budget} steps")

    def heatmap_grid(self, n: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A regular grid over a 2-D map, for heatmaps (optional, 2-D envs only).

        Returns ``(xs, ys, points)``: ``xs`` (n,) and ``ys`` (n,) are the cell-centre coordinates
        and ``points`` (n*n, 2) lists them row by row (y-major), so that
        ``values(points).reshape(len(ys), len(xs))`` is an image with row i at ``ys[i]``
        (``pcolormesh(xs, ys, values)`` / ``imshow(..., origin="lower")``).
        """
        raise NotImplementedError(f"{type(self).__name__} is not a 2-D map env")

    def free_space_mask(self, points: np.ndarray) -> np.ndarray:
        """Boolean (...) mask of the points (..., 2) that lie in free space (optional, 2-D envs)."""
        raise NotImplementedError(f"{type(self).__name__} is not a 2-D map env")

    def compute_reward(self, achieved: np.ndarray, goal: np.ndarray, info=None) -> np.ndarray:
        """Sparse reward, 1 on success else 0 (the algorithm does not use rewards)."""
        return np.asarray(self.is_success(achieved, goal), dtype=np.float64)

    # -- shared helpers -------------------------------------------------------------
    @property
    def goal(self) -> np.ndarray:
        """The commanded (true) goal of the current episode."""
        return self._goal.copy()

    def render(self):
        """The current state with the goal drawn (``render_mode="rgb_array"``); None without a render mode,
        as Gymnasium's API says."""
        if getattr(self, "render_mode", None) is None:
            gym.logger.warn(f"{type(self).__name__}.render() without a render_mode: make it with "
                            "render_mode='rgb_array' to get images")
            return None
        return self.render_state(self._achieved(), self._goal)

    # gymnasium-robotics' GoalEnv API: FewHug episodes never end early (the TimeLimit truncates at T),
    # whether or not the goal is reached, so relabelled hindsight goals see the whole episode.
    def compute_terminated(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info=None) -> np.ndarray:
        """Whether an episode ends at these goals: never (batched like the task functions)."""
        return np.zeros(np.shape(self.is_success(achieved_goal, desired_goal)), dtype=bool)

    def compute_truncated(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info=None) -> np.ndarray:
        """Whether an episode is cut at these goals: never here (the registration's TimeLimit does it at T)."""
        return np.zeros(np.shape(self.is_success(achieved_goal, desired_goal)), dtype=bool)

    def _achieved(self) -> np.ndarray:
        raise NotImplementedError

    def _obs(self) -> dict[str, np.ndarray]:
        """The goal-env dict of an env whose goals live in its state space (all but the image envs)."""
        return self._state_obs(self._achieved())

    def _state_obs(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """``observation`` and ``achieved_goal`` are the state, ``desired_goal`` the goal (float32);
        with ``image_obs`` all three are images of states (the goal image: the goal state drawn)."""
        if self.image_obs:
            img = self.render_observation(state)
            return {"observation": img, "achieved_goal": img.copy(), "desired_goal": self.goal_image()}
        s = np.asarray(state, dtype=np.float32)
        return {"observation": s, "achieved_goal": s.copy(), "desired_goal": self._goal.astype(np.float32)}

    # -- image observations (``image_obs=True``) ----------------------------------------------------
    #
    # An env that offers them implements ``render_observation`` (a state -> one uint8 image, no goal
    # marker, so states and goals are one image space) and ``state_of`` (images -> the states they
    # show, read from the pixels alone). The task functions call ``as_state`` on their inputs, so
    # they take images as well as states, in any process; the learner only ever sees the images.

    image_obs: bool = False

    def render_observation(self, state) -> np.ndarray:
        """The (H, W, 3) uint8 image observation of one state."""
        raise NotImplementedError(f"{type(self).__name__} has no image observations")

    def state_of(self, images: np.ndarray) -> np.ndarray:
        """The states (..., goal_dim) shown in image observations (..., H, W, 3)."""
        raise NotImplementedError(f"{type(self).__name__} has no image observations")

    def goal_image(self) -> np.ndarray:
        """The current goal as an image observation (cached until the goal changes)."""
        key = np.asarray(self._goal, dtype=np.float64).tobytes()
        cached = getattr(self, "_goal_image_cache", None)
        if cached is None or cached[0] != key:
            cached = self._goal_image_cache = (key, self.render_observation(self._goal))
        return cached[1].copy()

    @staticmethod
    def is_image(x) -> bool:
        """Whether ``x`` is an image observation or a batch of them (..., H, W, 3)."""
        shape = np.shape(x)
        return len(shape) >= 3 and shape[-1] == 3 and shape[-2] == shape[-3] and shape[-2] >= 16

    def as_state(self, x) -> np.ndarray:
        """States as float64 (..., goal_dim): image observations are read back with ``state_of``."""
        return self.state_of(x) if self.is_image(x) else np.asarray(x, dtype=np.float64)
