"""The on-policy baselines of the paper's comparison (Fig. C.3), with Stable-Baselines3's PPO.

``fewhug train --method ppo_sparse | ppo_dense | human_preferences`` trains a goal-conditioned PPO agent
(SB3's defaults, its ``MultiInputPolicy`` on the observation and the goal) on the same env, budget,
evaluation and metrics rows as every other method.

- ``ppo_sparse``: the env's own reward, 1 at the goal, 0 elsewhere (what fewhug is given, less the people).
- ``ppo_dense``: minus the env's oracle distance to the goal at every step: the shaped reward a person
  would have to write, and what fewhug's comparisons stand in for.
- ``human_preferences`` (Christiano et al. 2017): a reward model learned from the same binary comparisons
  fewhug asks ("which of these two visited states is closer to the goal?", the same labeller, schedule
  and label accounting: ``queries.*``, ``selector.*``), with the same Bradley-Terry loss, and PPO on its
  reward, minus f(s', g) at every step, scaled to zero mean and unit std over visited states after each
  round as Christiano et al. do (``preferences.normalise_reward``). The task's goal is fixed, so f(., g)
  is a reward of the state alone (goal-agnostic, as in the paper's baseline); what it lacks against fewhug
  is GCSL's relabelling and the breadcrumbs: the learned reward is the only guidance.

- ``ddl`` (Hartikainen et al. 2020, ``learner/ddl.py``): PPO on minus a dynamical distance (learned from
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
from fewhug.labeller_gateway.synthetic import SyntheticLabeller
from fewhug.learner.ddl import DynamicalDistance
from fewhug.reporting import RunReport
from fewhug.selector.loop import SelectorLoop, candidate_buffer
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


class Preferences:
    """human_preferences' reward model: fewhug's selector loop (labels, schedule, Bradley-Terry rounds) on the
    PPO agent's own episodes, asked of the run's synthetic labeller."""

    def __init__(self, cfg: TrainConfig, info, task, device: torch.device):
        self.info, self.task, self.prefs = info, task, cfg.preferences
        self.rng = np.random.default_rng(cfg.seed)
        self.selecting = SelectorLoop(cfg, info, task, device, candidates=candidate_buffer(cfg))
        self.labeller = SyntheticLabeller(cfg.labeller, cfg.labeller_params, task.oracle_distance, self.rng,
                                          default_wrong_goal=info.start)
        # the Bradley-Terry loss fixes f only up to an offset and its scale grows with training: the reward's
        # mean and std over visited states, taken after each round (own generator: the labeller's draws stay)
        self._scale_rng = np.random.default_rng([cfg.seed, 1])
        self._scaled_version, self._mean, self._std = -1, 0.0, 1.0

    @property
    def version(self) -> int:
        """What the metrics rows call the selector version."""
        return self.selecting.version

    def reward(self, achieved: np.ndarray, goal: np.ndarray) -> float:
        f = float(self.selecting.selector.distance(np.asarray(achieved, np.float32)[None], goal)[0])
        if not self.prefs.normalise_reward:
            return -f
        if self._scaled_version != self.selecting.version:
            self._rescale(goal)
        return -(f - self._mean) / self._std

    def _rescale(self, goal: np.ndarray) -> None:
        """The mean and std of f(., goal) over up to ``normalise_states`` visited states (none yet: 0, 1)."""
        self._scaled_version = self.selecting.version
        if self.selecting.candidates.num_states < 2:
            return
        states = self.selecting.candidates.sample_states(self.prefs.normalise_states, self._scale_rng)
        f = self.selecting.selector.distance(states, goal)
        self._mean, self._std = float(np.mean(f)), max(float(np.std(f)), 1e-6)

    def heatmap_distance(self, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The learned reward's distance, for the heatmap."""
        return self.selecting.selector.distance(states, goal)

    def episode(self, traj: Trajectory) -> None:
        """Store the episode; every ``queries.every_episodes`` ask, take the answers and train a round."""
        self.selecting.observe(traj)
        if self.selecting.questions_due():
            self.selecting.ask(self.labeller, self.rng)


class DDL(Preferences):
    """ddl's reward: minus the dynamical distance to the labeller's pick, over the horizon (0 before a pick).
    The same selector loop asks the questions; for ddl it keeps the pick (``SelectorLoop.closest``), no model."""

    def __init__(self, cfg: TrainConfig, info, task, device: torch.device):
        super().__init__(cfg, info, task, device)
        self.cfg = cfg
        self.distance = DynamicalDistance(info.net_goal, cfg.ddl, cfg.selector.net, device, seed=cfg.seed)
        self.episodes = 0

    @property
    def version(self) -> int:
        return self.distance.rounds

    @property
    def pick(self) -> np.ndarray | None:
        return self.selecting.closest.state

    def reward(self, achieved: np.ndarray, goal: np.ndarray) -> float:
        if self.pick is None:
            return 0.0
        d = self.distance(np.asarray(achieved, np.float32)[None], self.pick)[0]
        return -float(d) / self.info.horizon

    def heatmap_distance(self, states: np.ndarray, _goal: np.ndarray) -> np.ndarray:
        """d(s, pick) (the goal the policy is rewarded for reaching)."""
        return self.distance(states, self.pick if self.pick is not None else self.info.goal)

    def episode(self, traj: Trajectory) -> None:
        """Train the distance every ``ddl.train_every_episodes``; store and ask as human_preferences does."""
        self.distance.add(traj.achieved_goals)
        self.episodes += 1
        if self.episodes % self.cfg.ddl.train_every_episodes == 0:
            self.distance.train_round()
        super().episode(traj)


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
