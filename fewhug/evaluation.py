"""Greedy evaluation commanding the true goal, in lockstep over several envs."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from fewhug import watchdog


@dataclass
class EvalResult:
    success_rate: float
    """Fraction of episodes that touched the goal region (the episode ends at first contact)."""
    mean_final_distance: float
    """Mean oracle distance to the goal when each episode ended."""
    env_steps: int
    """Env steps spent evaluating (never counted as training steps)."""
    final_states: np.ndarray
    mean_subtask_fraction: float | None = None
    """Staged tasks: mean fraction of the stages done at the end of each episode (None otherwise)."""


def evaluate(policy, envs: list[gym.Env], seed: int) -> EvalResult:
    """One greedy episode per env; env i is reset with ``seed + i`` so evaluations are comparable."""
    n = len(envs)
    obs = [env.reset(seed=seed + i)[0] for i, env in enumerate(envs)]
    active = np.ones(n, dtype=bool)
    success = np.zeros(n, dtype=bool)
    steps = 0
    while active.any():
        watchdog.beat()  # a long evaluation is the main loop working (image envs on a loaded machine: minutes)
        idx = np.flatnonzero(active)
        actions = policy.act(np.stack([obs[i]["observation"] for i in idx]),
                             np.stack([obs[i]["desired_goal"] for i in idx]), greedy=True)
        for i, a in zip(idx, actions):
            obs[i], _, terminated, truncated, _ = envs[i].step(a)
            steps += 1
            task = envs[i].unwrapped
            if task.is_success(obs[i]["achieved_goal"], obs[i]["desired_goal"]):
                success[i] = True
                active[i] = False
            elif terminated or truncated:
                active[i] = False
    task = envs[0].unwrapped
    final = np.stack([o["achieved_goal"] for o in obs])
    goals = np.stack([o["desired_goal"] for o in obs])
    dist = task.oracle_distance(final, goals)
    stages = task.subtask_fraction(final, goals)
    return EvalResult(float(success.mean()), float(np.mean(dist)), steps, final,
                      None if stages is None else float(np.mean(stages)))
