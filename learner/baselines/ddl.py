"""DDL, the paper's baseline (Hartikainen et al. 2020, "Dynamical Distance Learning", its version with a person
in the loop): a distance learned from time, a goal chosen by the person, no goal selector.

- **Dynamical distance** d(s, s'): how many env steps the recent policy takes from s to s', regressed on
  ``j - i`` for states i <= j of the same episode (DDL's distance evaluation; paper Table B.2: 256-256 net,
  batch 256, lr 5e-4, 2e4 states). It needs no labels.
- **The person's pick** (``selector/pick.py: ClosestPick``): the visited state they judge closest to the
  goal, kept as it is (non-parametric: nothing generalises from it), found one binary comparison at a time
  on fewhug's schedule (``queries.*``) of the same labeller, counted as fewhug counts labels.
- **The policy** climbs minus d(s', pick) / T with PPO (``learner/baselines/ppo.py``), as the paper's DDL climbs its
  learned reward to the selected state.

What it lacks against fewhug: the comparisons are not generalised by a model (each one moves the pick or
not), and there is no relabelling: a policy on a reward, not GCSL.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from fewhug.config import DDLConfig, NetworkConfig, TrainConfig
from fewhug.learner.baselines.preferences import Preferences
from fewhug.nets import as_tensor
from fewhug.selector.model import GoalSelectorNet, net_distance
from fewhug.types import Trajectory


class DynamicalDistance:
    """d(s, s') regressed on the steps between two states of one recent episode (same net class as f(s, g))."""

    def __init__(self, goal_dim: int | tuple[int, ...], cfg: DDLConfig, net: NetworkConfig, device: torch.device,
                 seed: int = 0):
        self.cfg, self.device = cfg, device
        torch.manual_seed(seed)
        self.net = GoalSelectorNet(goal_dim, net).to(device)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.lr)
        self.rng = np.random.default_rng(seed)
        self.episodes: deque[np.ndarray] = deque()  # achieved goals of each recent episode
        self.states = 0
        self.rounds = 0
        self.last_loss = float("nan")

    def add(self, achieved_goals: np.ndarray) -> None:
        """Keep one episode's states; the oldest episodes go once more than ``buffer_states`` are kept."""
        self.episodes.append(np.asarray(achieved_goals, np.float32))
        self.states += len(achieved_goals)
        while self.states > self.cfg.buffer_states and len(self.episodes) > 1:
            self.states -= len(self.episodes.popleft())

    def sample(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """n pairs (s_i, s_j, j - i), i uniform over the kept states and j uniform over i's episode from i on."""
        lengths = np.array([len(e) for e in self.episodes])
        which = self.rng.choice(len(lengths), size=n, p=lengths / lengths.sum())
        i = (self.rng.random(n) * lengths[which]).astype(np.int64)
        j = i + (self.rng.random(n) * (lengths[which] - i)).astype(np.int64)
        first = np.stack([self.episodes[e][k] for e, k in zip(which, i)])
        second = np.stack([self.episodes[e][k] for e, k in zip(which, j)])
        return first, second, (j - i).astype(np.float32)

    def train_round(self, steps: int | None = None) -> bool:
        """Regression steps on the kept episodes; False if there is nothing to learn from yet."""
        if not self.episodes:
            return False
        for _ in range(self.cfg.steps_per_round if steps is None else steps):
            first, second, gap = (as_tensor(x, self.device) for x in self.sample(self.cfg.batch_size))
            loss = torch.nn.functional.mse_loss(self.net(first, second), gap)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            self.last_loss = float(loss.detach())
        self.rounds += 1
        return True

    def __call__(self, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """d(s, goal) for a batch of states and one goal (or one goal per state)."""
        return net_distance(self.net, states, goal)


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
