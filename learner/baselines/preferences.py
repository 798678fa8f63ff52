"""The ``human_preferences`` baseline's reward (Christiano et al. 2017): a reward model learned from the same binary
comparisons fewhug asks ("which of these two visited states is closer to the goal?", the same labeller, schedule and
label accounting: ``queries.*``, ``selector.*``), with the same Bradley-Terry loss. PPO climbs it
(``learner/baselines/ppo.py``): minus f(s', g) at every step, scaled to zero mean and unit std over visited states
after each round as Christiano et al. do (``preferences.normalise_reward``). The task's goal is fixed, so f(., g) is
a reward of the state alone (goal-agnostic, as in the paper's baseline); what it lacks against fewhug is GCSL's
relabelling and the breadcrumbs: the learned reward is the only guidance.
"""

from __future__ import annotations

import numpy as np
import torch

from fewhug.config import TrainConfig
from fewhug.labeller_gateway.synthetic import SyntheticLabeller
from fewhug.selector.loop import SelectorLoop, candidate_buffer
from fewhug.types import Trajectory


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
