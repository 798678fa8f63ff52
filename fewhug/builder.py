"""Builders: the one place a config becomes envs and networks (breadcrumb samplers: ``selector/breadcrumbs.py``).

``fewhug train`` and every service assemble their pieces from here, so the
single-process loop and the distributed processes are built the same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import gymnasium as gym
import numpy as np

from fewhug import envs
from fewhug.config import ConfigError, TrainConfig

if TYPE_CHECKING:  # torch only where a network is built: the roles that train nothing never import it
    import torch

    from fewhug.learner.policy import GoalConditionedPolicy


def make_env(cfg: TrainConfig) -> gym.Env:
    """The configured env; a bad env kwarg becomes a ConfigError naming it."""
    try:
        return envs.make(cfg.env, **cfg.env_kwargs)
    except TypeError as e:  # unexpected keyword from the env constructor
        raise ConfigError(f"env_kwargs: {e}") from None
    except ValueError as e:
        raise ConfigError(f"env_kwargs: {e}" if cfg.env in envs.ENVS else f"env: {e}") from None


@dataclass
class EnvInfo:
    """What the networks and loops need to know about an env, read off one reset."""

    obs_dim: int
    """Size of the observation's last axis (the width of a vector observation)."""
    goal_dim: int
    goal: np.ndarray
    """The task's (true) goal."""
    start: np.ndarray
    """The achieved goal at reset (the adversarial labeller's default wrong goal)."""
    action_space: gym.Space
    horizon: int
    """T, the episode length."""
    obs_shape: tuple[int, ...] = ()
    """Full shape of one observation: (d,) for vectors, (H, W, C) for image observations."""
    goal_shape: tuple[int, ...] = ()
    """Full shape of one (achieved or desired) goal."""

    @property
    def images(self) -> bool:
        """Whether states and goals are images (``obs_shape`` is (H, W, C))."""
        return len(self.obs_shape) == 3

    @property
    def net_obs(self) -> int | tuple[int, ...]:
        """What the network constructors take: the width of a vector, the shape of an image."""
        return self.obs_shape if self.images else self.obs_dim

    @property
    def net_goal(self) -> int | tuple[int, ...]:
        return self.goal_shape if len(self.goal_shape) == 3 else self.goal_dim


def env_info(env: gym.Env, seed: int) -> EnvInfo:
    obs, _ = env.reset(seed=seed)
    T = env.spec.max_episode_steps if env.spec and env.spec.max_episode_steps else env.unwrapped.max_episode_steps
    return EnvInfo(obs["observation"].shape[-1], obs["achieved_goal"].shape[-1], obs["desired_goal"].copy(),
                   obs["achieved_goal"].copy(), env.action_space, T, tuple(obs["observation"].shape),
                   tuple(obs["achieved_goal"].shape))


def make_policy(cfg: TrainConfig, info: EnvInfo, device: torch.device | str = "cpu") -> GoalConditionedPolicy:
    from fewhug.learner.policy import GoalConditionedPolicy  # torch

    return GoalConditionedPolicy(info.net_obs, info.net_goal, info.action_space, cfg.policy.net,
                                 cfg.policy.action_bins, cfg.policy.mixture_components).to(device)


def plot_inputs(task, info: EnvInfo, goal: np.ndarray, visited: np.ndarray | None, selector_distance=None):
    """What the 2-D heatmaps need: states. For image envs the visited images and the goal image are
    read back to states (``task.state_of``) and the selector is asked about each grid point's
    rendered image (``task.render_observations``) against the goal image.

    Returns ``(goal, visited, selector_distance)`` for ``RunReport.finish``."""
    if not info.images:
        return goal, visited, selector_distance
    goal_image = goal
    states = None if visited is None else task.state_of(visited)
    fn = None
    if selector_distance is not None:
        def fn(points, _goal):
            return selector_distance(task.render_observations(points), goal_image)
    return task.state_of(goal_image), states, fn


