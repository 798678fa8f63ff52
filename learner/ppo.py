"""The PPO baselines of the paper's comparison (Fig. C.3), with Stable-Baselines3's PPO.

``fewhug train --method ppo_sparse`` or ``ppo_dense`` trains an on-policy, goal-conditioned PPO agent
(SB3's defaults, its ``MultiInputPolicy`` on the observation and the goal) on the same env, budget,
evaluation and metrics rows as every other method; it asks no labels (labels_used stays 0).

- ``ppo_sparse``: the env's own reward, 1 at the goal, 0 elsewhere (what fewhug is given, less the people).
- ``ppo_dense``: minus the env's oracle distance to the goal at every step: the shaped reward a person
  would have to write, and what fewhug's comparisons stand in for.

Either way an episode ends at the goal, as an evaluation episode does.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from fewhug.builder import env_info, make_env, plot_inputs
from fewhug.config import TrainConfig
from fewhug.reporting import RunReport

KEYS = ("observation", "desired_goal")  # what the policy sees, as fewhug's does


class GoalReward(gym.Wrapper):
    """The baseline's reward; an episode ends at the goal. Keeps the closest the agent got (the frontier)."""

    def __init__(self, env: gym.Env, dense: bool):
        super().__init__(env)
        self.dense = dense
        self.frontier = float("inf")
        self.observation_space = gym.spaces.Dict({k: env.observation_space[k] for k in KEYS})

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        return {k: obs[k] for k in KEYS}, info

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        task = self.env.unwrapped
        distance = float(task.oracle_distance(obs["achieved_goal"][None], obs["desired_goal"][None])[0])
        self.frontier = min(self.frontier, distance)
        success = bool(task.is_success(obs["achieved_goal"], obs["desired_goal"]))
        reward = -distance if self.dense else float(success)
        return {k: obs[k] for k in KEYS}, reward, terminated or success, truncated, info


class GreedyPPO:
    """The ``act(observations, goals, greedy)`` fewhug's evaluation asks of a policy."""

    def __init__(self, model):
        self.model = model

    def act(self, observations: np.ndarray, goals: np.ndarray, greedy: bool = True) -> np.ndarray:
        actions, _ = self.model.predict({"observation": observations, "desired_goal": goals}, deterministic=greedy)
        return actions


def train_ppo(cfg: TrainConfig, report: RunReport, device: torch.device) -> dict:
    """PPO to the budget (or the target), evaluated every ``eval_every_steps`` env steps like fewhug."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    env = GoalReward(make_env(cfg), dense=cfg.method == "ppo_dense")
    model = PPO("MultiInputPolicy", env, seed=cfg.seed, device=device, verbose=0)
    state = {"next_eval": cfg.eval_every_steps, "stop": False, "episodes": 0, "rollouts": 0, "trained": 0}

    def counters() -> dict:
        # each trained rollout is n_epochs passes over its n_steps samples
        return {"env_steps": model.num_timesteps, "episodes": state["episodes"], "labels_used": 0,
                "frontier_distance": env.frontier, "policy_version": state["trained"], "selector_version": 0,
                "grad_samples": state["trained"] * model.n_epochs * model.n_steps * model.n_envs}

    class Evaluate(BaseCallback):
        def _on_rollout_start(self) -> None:
            state["trained"], state["rollouts"] = state["rollouts"], state["rollouts"] + 1  # an update came before

        def _on_step(self) -> bool:
            state["episodes"] += int(np.sum(self.locals["dones"]))
            if model.num_timesteps >= state["next_eval"]:
                state["next_eval"] += cfg.eval_every_steps
                state["stop"] = report.evaluate(GreedyPPO(model), counters())
                if cfg.progress:
                    print(f"[{cfg.method}] env steps {model.num_timesteps} {report.progress_text()}", flush=True)
            return not state["stop"]

    model.learn(total_timesteps=cfg.budget_steps, callback=Evaluate())
    if not report.rows or report.rows[-1]["env_steps"] < model.num_timesteps:
        report.evaluate(GreedyPPO(model), counters())
    info = env_info(make_env(cfg), cfg.seed)
    goal, visited, _ = plot_inputs(env.unwrapped, info, info.goal, None)
    return report.finish(counters(), env.unwrapped, goal, visited, None, 0,
                         extra={"demo_env_steps": 0, "status": "completed"})
