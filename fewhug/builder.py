"""Builders: the one place a config becomes envs, networks and samplers.

``fewhug train`` and every service assemble their pieces from here, so the
single-process loop and the distributed processes are built the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

import envs
from fewhug.config import ConfigError, TrainConfig
from learner.policy import GoalConditionedPolicy
from learner.replay import TrajectoryBuffer
from selector.breadcrumbs import LowDensitySampler, OracleSampler, SelectorSampler, TrueGoalSampler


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
    goal_dim: int
    goal: np.ndarray
    """The task's (true) goal."""
    start: np.ndarray
    """The achieved goal at reset (the adversarial labeller's default wrong goal)."""
    action_space: gym.Space
    horizon: int
    """T, the episode length."""


def env_info(env: gym.Env, seed: int) -> EnvInfo:
    obs, _ = env.reset(seed=seed)
    T = env.spec.max_episode_steps if env.spec and env.spec.max_episode_steps else env.unwrapped.max_episode_steps
    return EnvInfo(obs["observation"].shape[-1], obs["achieved_goal"].shape[-1], obs["desired_goal"].copy(),
                   obs["achieved_goal"].copy(), env.action_space, T)


def make_policy(cfg: TrainConfig, info: EnvInfo, device: torch.device | str = "cpu") -> GoalConditionedPolicy:
    return GoalConditionedPolicy(info.obs_dim, info.goal_dim, info.action_space, cfg.policy.net).to(device)


def make_sampler(cfg: TrainConfig, distance_fn, task):
    """The breadcrumb sampler of ``cfg.method``; ``distance_fn`` is the learned selector's f."""
    if cfg.method == "fewhug":
        return SelectorSampler(distance_fn, cfg.selector.temperature)
    if cfg.method == "oracle":
        return OracleSampler(task.oracle_distance)
    if cfg.method == "gcsl":
        return TrueGoalSampler()
    return LowDensitySampler()


def breadcrumb_candidates(buffer: TrajectoryBuffer, cfg, rng: np.random.Generator) -> np.ndarray:
    """Visited states the sampler chooses a breadcrumb from (``cfg`` is the SelectorConfig)."""
    if len(buffer) == 0:
        return np.zeros((0, 0), np.float32)
    if cfg.candidates == "recent":
        pool = buffer.recent_states(cfg.candidate_trajectories, cfg.candidate_steps)
        if len(pool) > cfg.num_candidates:
            pool = pool[rng.choice(len(pool), cfg.num_candidates, replace=False)]
        return pool
    return buffer.sample_states(cfg.num_candidates, rng)


def go_steps(cfg: TrainConfig, episodes: int, horizon: int) -> int:
    """The growing go-phase cap after ``episodes`` episodes (the episode frontier)."""
    e = cfg.exploration
    return min(horizon, e.horizon_start + e.horizon_growth * (episodes // e.horizon_every))
