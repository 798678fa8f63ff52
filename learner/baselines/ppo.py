"""The on-policy baselines of the paper's comparison (Fig. C.3), with Stable-Baselines3's PPO.

``fewhug train --method ppo_sparse | ppo_dense | human_preferences`` trains a goal-conditioned PPO agent
(SB3's defaults, its ``MultiInputPolicy`` on the observation and the goal) on the same env, budget,
evaluation and metrics rows as every other method.

- ``ppo_sparse``: the env's own reward, 1 at the goal, 0 elsewhere (what fewhug is given, less the people).
- ``ppo_dense``: minus the env's oracle distance to the goal at every step: the shaped reward a person
  would have to write, and what fewhug's comparisons stand in for.
- ``human_preferences`` (Christiano et al. 2017, ``learner/baselines/preferences.py``): PPO on a reward
  model learned from the same binary comparisons fewhug asks, with the same Bradley-Terry loss.
- ``ddl`` (Hartikainen et al. 2020, ``learner/baselines/ddl.py``): PPO on minus a dynamical distance (learned from
  the time between states of one episode) to the state the labeller picked as closest to the goal, by the
  same comparisons on the same schedule; no goal selector.

ppo_sparse and ppo_dense episodes end at the goal, as an evaluation episode does; human_preferences' and
ddl's only at the time limit (they are told nothing but the comparisons).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from fewhug.builder import env_info, make_env, plot_inputs
from fewhug.config import TrainConfig
from fewhug.learner.baselines.ddl import DDL
from fewhug.learner.baselines.preferences import Preferences
from fewhug.reporting import RunReport
from fewhug.types import Trajectory

KEYS = ("observation", "desired_goal")  # what the policy sees, as fewhug's does


class GoalReward(gym.Wrapper):
    """The baseline's reward: ``reward_fn(achieved goal, goal)`` if given, else minus the oracle distance
    (``dense``) or the env's success. Keeps the closest the agent got (the frontier) and, with
    ``on_episode``, hands it each finished episode (a Trajectory)."""

    def __init__(self, env: gym.Env, dense: bool = False, reward_fn=None, end_at_goal: bool = True,
                 on_episode=None):
        super().__init__(env)
        self.dense, self.reward_fn, self.end_at_goal, self.on_episode = dense, reward_fn, end_at_goal, on_episode
        self.frontier = float("inf")
        self.observation_space = gym.spaces.Dict({k: env.observation_space[k] for k in KEYS})
        self._episode: list = []  # (observation, achieved goal, action) rows, only for on_episode

    def _keep(self, obs, action=None) -> dict:
        if self.on_episode is not None:
            self._episode.append((obs["observation"], obs["achieved_goal"], action))
        return {k: obs[k] for k in KEYS}

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        self._episode = []
        return self._keep(obs), info

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        task = self.env.unwrapped
        achieved, goal = obs["achieved_goal"], obs["desired_goal"]
        distance = float(task.oracle_distance(achieved[None], goal[None])[0])
        self.frontier = min(self.frontier, distance)
        success = bool(task.is_success(achieved, goal))
        if self.reward_fn is not None:
            reward = float(self.reward_fn(achieved, goal))
        else:
            reward = -distance if self.dense else float(success)
        terminated = terminated or (self.end_at_goal and success)
        kept = self._keep(obs, action)
        if (terminated or truncated) and self.on_episode is not None:
            observations, achieved_goals, actions = zip(*self._episode)
            self.on_episode(Trajectory(observations=np.asarray(observations, np.float32),
                                       achieved_goals=np.asarray(achieved_goals, np.float32),
                                       actions=np.asarray(actions[1:]), commanded_goal=np.asarray(goal),
                                       env_steps=len(actions) - 1))
        return kept, reward, terminated, truncated, info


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

    base = make_env(cfg)
    info = env_info(base, cfg.seed)
    learned = {"human_preferences": Preferences, "ddl": DDL}.get(cfg.method)  # a reward learned from labels
    if learned is not None:
        learned = learned(cfg, info, base.unwrapped, device)
        env = GoalReward(base, reward_fn=learned.reward, end_at_goal=False, on_episode=learned.episode)
    else:
        env = GoalReward(base, dense=cfg.method == "ppo_dense")
    model = PPO("MultiInputPolicy", env, seed=cfg.seed, device=device, verbose=0)
    state = {"next_eval": cfg.eval_every_steps, "stop": False, "episodes": 0, "rollouts": 0, "trained": 0}

    def counters() -> dict:
        # each trained rollout is n_epochs passes over its n_steps samples
        labels = (learned.selecting.labels_used, learned.version) if learned else (0, 0)
        return {"env_steps": model.num_timesteps, "episodes": state["episodes"], "labels_used": labels[0],
                "frontier_distance": env.frontier, "policy_version": state["trained"], "selector_version": labels[1],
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
    goal, visited, distance = plot_inputs(env.unwrapped, info, info.goal, None,
                                          learned.heatmap_distance if learned else None)
    return report.finish(counters(), env.unwrapped, goal, visited, distance, counters()["selector_version"],
                         extra={"demo_env_steps": 0, "status": "completed"})
