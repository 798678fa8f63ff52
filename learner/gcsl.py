"""GCSL learner: maximum likelihood on hindsight-relabelled data (paper Eq. 2.1)."""

from __future__ import annotations

import numpy as np
import torch

from fewhug.config import PolicyConfig
from fewhug.nets import as_tensor
from learner.policy import GoalConditionedPolicy
from learner.replay import TrajectoryBuffer


class GCSLLearner:
    """Owns the policy's optimiser; ``step`` is one gradient step, ``version`` counts them.

    The replay ratio is kept as a budget: each collected env step earns
    ``replay_ratio`` relabelled samples, spent ``batch_size`` at a time.
    """

    def __init__(self, policy: GoalConditionedPolicy, cfg: PolicyConfig, seed: int = 0):
        self.policy = policy
        self.cfg = cfg
        self.device = next(policy.parameters()).device
        # fused Adam is ~15% faster on CPU for these small nets
        self.optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.lr, fused=True)
        self.rng = np.random.default_rng(seed)
        self.version = 0
        self.sample_credit = 0.0
        self.samples_trained = 0

    def step(self, obs: np.ndarray, goals: np.ndarray, actions: np.ndarray) -> float:
        """One Adam step on a batch of relabelled tuples; returns the NLL loss."""
        d = self.device
        act = torch.as_tensor(actions, device=d) if self.policy.discrete else as_tensor(actions, d)
        loss = -self.policy.log_prob(as_tensor(obs, d), as_tensor(goals, d), act).mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.cfg.max_grad_norm)
        self.optimizer.step()
        self.version += 1
        self.samples_trained += len(obs)
        return float(loss.detach())

    def earn(self, env_steps: int) -> None:
        """Credit newly collected env steps towards gradient samples."""
        self.sample_credit += env_steps * self.cfg.replay_ratio

    def train(self, buffer: TrajectoryBuffer, max_steps: int | None = None) -> int:
        """Spend the earned credit on gradient steps; returns how many were taken."""
        steps = int(self.sample_credit // self.cfg.batch_size)
        if max_steps is not None:
            steps = min(steps, max_steps)
        if len(buffer) == 0:
            return 0
        for _ in range(steps):
            self.step(*buffer.sample_relabelled(self.cfg.batch_size, self.rng))
        self.sample_credit -= steps * self.cfg.batch_size
        return steps

    def state_dict(self) -> dict:
        return {"policy": self.policy.state_dict(), "optimizer": self.optimizer.state_dict(),
                "version": self.version, "samples_trained": self.samples_trained}

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.version = state["version"]
        self.samples_trained = state["samples_trained"]
