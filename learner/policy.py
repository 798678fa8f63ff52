"""Goal-conditioned policy pi(a | s, g) with a categorical or a tanh-Gaussian head."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.distributions import Categorical, Normal

from fewhug.config import NetworkConfig
from fewhug.nets import as_tensor, encode_pair, input_shape, make_encoder, trunk


class GoalConditionedPolicy(nn.Module):
    """Maps (observation, goal) to an action distribution.

    Discrete action spaces get a categorical head; Box spaces a tanh-squashed
    Gaussian rescaled to the space's bounds. ``obs_dim`` / ``goal_dim`` are ints for vectors or
    (H, W, C) shapes for images: images go through one conv encoder (``fewhug.nets.ConvEncoder``,
    shared by observation and goal) and the trunk sees the two feature vectors.
    """

    def __init__(self, obs_dim: int | tuple[int, ...], goal_dim: int | tuple[int, ...], action_space: gym.Space,
                 cfg: NetworkConfig):
        super().__init__()
        self.discrete = isinstance(action_space, gym.spaces.Discrete)
        obs_shape, goal_shape = input_shape(obs_dim), input_shape(goal_dim)
        self.encoder = make_encoder(obs_shape, cfg)
        if self.encoder is not None:
            if goal_shape != obs_shape:
                raise ValueError(f"image observations {obs_shape} and goals {goal_shape} must have one shape")
            self.body, width = trunk(2 * self.encoder.out_dim, cfg)
        else:
            self.body, width = trunk(obs_shape[-1] + goal_shape[-1], cfg)
        if self.discrete:
            self.head = nn.Linear(width, int(action_space.n))
        else:
            dim = int(np.prod(action_space.shape))
            self.head = nn.Linear(width, 2 * dim)
            self.register_buffer("low", torch.as_tensor(action_space.low, dtype=torch.float32))
            self.register_buffer("high", torch.as_tensor(action_space.high, dtype=torch.float32))

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        if self.encoder is not None:
            obs, goal = encode_pair(self.encoder, obs, goal)
        return self.head(self.body(torch.cat([obs, goal], dim=-1)))

    # -- continuous head helpers ------------------------------------------------------
    def _gaussian(self, out: torch.Tensor) -> Normal:
        mean, log_std = out.chunk(2, dim=-1)
        return Normal(mean, log_std.clamp(-5.0, 2.0).exp())

    def _to_env(self, u: torch.Tensor) -> torch.Tensor:
        return self.low + (torch.tanh(u) + 1.0) * 0.5 * (self.high - self.low)

    def _from_env(self, a: torch.Tensor) -> torch.Tensor:
        y = 2.0 * (a - self.low) / (self.high - self.low) - 1.0
        return torch.atanh(y.clamp(-0.999, 0.999))

    # -- the two things learners and actors need ---------------------------------------
    def log_prob(self, obs: torch.Tensor, goal: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log pi(action | obs, goal) for a batch; actions in env units."""
        out = self(obs, goal)
        if self.discrete:
            return Categorical(logits=out).log_prob(action.long())
        u = self._from_env(action)
        # Change of variables for the tanh squash (constant rescale terms dropped).
        return (self._gaussian(out).log_prob(u) - 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))).sum(-1)

    @torch.no_grad()
    def act(self, obs: np.ndarray, goal: np.ndarray, greedy: bool = False) -> np.ndarray:
        """Actions for a batch of (obs, goal) numpy arrays."""
        device = next(self.parameters()).device
        out = self(as_tensor(obs, device), as_tensor(goal, device))
        if self.discrete:
            a = out.argmax(-1) if greedy else Categorical(logits=out).sample()
            return a.cpu().numpy()
        dist = self._gaussian(out)
        u = dist.mean if greedy else dist.sample()
        return self._to_env(u).cpu().numpy()
