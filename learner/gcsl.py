"""GCSL learner: maximum likelihood on hindsight-relabelled data (paper Eq. 2.1)."""

from __future__ import annotations

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel

from fewhug.config import ConfigError, PolicyConfig
from fewhug.learner.policy import GoalConditionedPolicy
from fewhug.learner.replay import TrajectoryBuffer
from fewhug.nets import as_tensor

SAMPLE_CHUNK = 25
"""Gradient steps whose batches are sampled together (vector states)."""


class _LogProb(torch.nn.Module):
    """The policy's log-likelihood as a module's forward: what DistributedDataParallel synchronises."""

    def __init__(self, policy: GoalConditionedPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, obs, goals, actions):
        return self.policy.log_prob(obs, goals, actions)


class GCSLLearner:
    """Owns the policy's optimiser; ``step`` is one gradient step, ``version`` counts them.

    The replay ratio is kept as a budget: each collected env step earns
    ``replay_ratio`` relabelled samples, spent ``batch_size`` at a time.
    """

    def __init__(self, policy: GoalConditionedPolicy, cfg: PolicyConfig, seed: int = 0, group=None):
        """``group``: a ``learner.group.LearnerGroup`` this learner is one member of (data-parallel: each
        step averages the members' gradients, so a step trains ``group.size`` batches and each env step
        earns each member ``replay_ratio / group.size`` samples)."""
        if cfg.blocked_weight > 0 and not policy.discrete:
            raise ConfigError("policy.blocked_weight: needs a discrete action space (it lowers the probability "
                              "of one action; a continuous action has a density, not a probability)")
        if cfg.blocked_weight > 0 and policy.encoder is not None:
            raise ConfigError("policy.blocked_weight: needs vector states (actors record no blocked steps for images)")
        self.policy = policy
        self.cfg = cfg
        self.device = next(policy.parameters()).device
        # fused Adam is ~15% faster on CPU for these small nets
        self.optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.lr, fused=True)
        self._params = list(policy.parameters())
        self.members = 1 if group is None else group.size
        self._log_prob = policy.log_prob
        if group is not None:  # DDP broadcasts rank 0's weights now and averages every step's gradients
            self._log_prob = DistributedDataParallel(_LogProb(policy))
        self.rng = np.random.default_rng(seed + (0 if group is None else 7919 * group.rank))  # own batches
        self.version = 0
        self.sample_credit = 0.0
        self.samples_trained = 0

    def step(self, obs: np.ndarray, goals: np.ndarray, actions: np.ndarray, blocked=None) -> float:
        """One Adam step on a batch of relabelled tuples; returns the loss.

        ``blocked``: (states, goals, actions) of actions that changed nothing; with
        ``blocked_weight`` > 0 the loss adds ``-log(1 - pi(a | s, g))`` for them (unlikelihood:
        the action is pushed down at that state, for any goal, and nothing else is asked)."""
        return float(self._step(*self._tensors(obs, goals, actions), blocked))

    def _tensors(self, obs: np.ndarray, goals: np.ndarray, actions: np.ndarray):
        """A batch on the learner's device: discrete actions stay integers, everything else float32."""
        d = self.device
        act = torch.as_tensor(actions, device=d) if self.policy.discrete else as_tensor(actions, d)
        return as_tensor(obs, d), as_tensor(goals, d), act

    def _step(self, obs: torch.Tensor, goals: torch.Tensor, actions: torch.Tensor, blocked=None) -> torch.Tensor:
        """``step`` on tensors already on the device; returns the loss without waiting for it (a GPU
        would otherwise stop at every step to hand one number back)."""
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.cfg.precision == "bfloat16"):
            log_prob = self._log_prob(obs, goals, actions)
        loss = -log_prob.float().mean()
        if blocked is not None and self.cfg.blocked_weight > 0:
            p = self._discrete_probability(*blocked)
            loss = loss - self.cfg.blocked_weight * torch.log1p(-p.clamp(max=1 - 1e-6)).mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self._params, self.cfg.max_grad_norm)
        self.optimizer.step()
        self.version += 1
        self.samples_trained += len(obs) * self.members
        return loss.detach()

    @torch.no_grad()
    def blocked_probability(self, buffer: TrajectoryBuffer, n: int = 256) -> float | None:
        """Mean pi(a | s, g) of stored blocked actions for random stored goals (a metric: the
        unlikelihood term drives it down); None for continuous actions or when none are stored."""
        batch = buffer.sample_blocked(n, np.random.default_rng(0)) if self.policy.discrete else None
        return None if batch is None else round(float(self._discrete_probability(*batch).mean()), 4)

    def _discrete_probability(self, obs: np.ndarray, goals: np.ndarray, actions: np.ndarray) -> torch.Tensor:
        """pi(a | s, g) for a batch of discrete actions."""
        return self.policy.log_prob(*self._tensors(obs, goals, actions)).exp()

    def earn(self, env_steps: int) -> None:
        """Credit newly collected env steps towards gradient samples."""
        self.sample_credit += env_steps * self.cfg.replay_ratio / self.members

    def steps_available(self) -> int:
        """Gradient steps the earned credit pays for."""
        return int(self.sample_credit // self.cfg.batch_size)

    def train(self, buffer: TrajectoryBuffer, max_steps: int | None = None, exactly: int | None = None) -> int:
        """Spend the earned credit on gradient steps (at most ``max_steps``); returns how many were taken.
        ``exactly``: that many, whatever the credit (a group member takes the steps its leader takes)."""
        steps = self.steps_available() if exactly is None else exactly
        if max_steps is not None:
            steps = min(steps, max_steps)
        if len(buffer) == 0:
            return 0
        bs = self.cfg.batch_size
        # Vector states: the batches of up to SAMPLE_CHUNK steps are drawn in one vectorised call and
        # moved to the device once (per-step sampling and conversion were a fifth of a step's time).
        chunk = 1 if buffer.images else SAMPLE_CHUNK
        done = 0
        while done < steps:
            n = min(chunk, steps - done)
            obs_t, goals_t, act_t = self._tensors(*buffer.sample_relabelled(n * bs, self.rng))
            for k in range(n):
                rows = slice(k * bs, (k + 1) * bs)
                blocked = None
                if self.cfg.blocked_weight > 0:  # a quarter batch: blocked pairs are few and the term is cheap
                    blocked = buffer.sample_blocked(max(1, bs // 4), self.rng)
                self._step(obs_t[rows], goals_t[rows], act_t[rows], blocked)
            done += n
        self.sample_credit = max(self.sample_credit - steps * bs, 0.0)
        return steps

    def state_dict(self) -> dict:
        return {"policy": self.policy.state_dict(), "optimizer": self.optimizer.state_dict(),
                "version": self.version, "samples_trained": self.samples_trained}

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.version = state["version"]
        self.samples_trained = state["samples_trained"]
