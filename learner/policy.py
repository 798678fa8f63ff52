"""Goal-conditioned policy pi(a | s, g) with a categorical, a tanh-Gaussian or a mixture head."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.distributions import Categorical, Normal

from fewhug.config import NetworkConfig
from fewhug.nets import as_tensor, check_coordinate_scale, encode_pair, input_shape, make_encoder, trunk


def _sample(logits: torch.Tensor) -> torch.Tensor:
    """One draw per row, the same draws as ``Categorical(logits=logits).sample()`` at a quarter of its
    cost: the distribution's construction and argument checks were ~20 % of an actor's step."""
    probs = torch.softmax(logits.reshape(-1, logits.shape[-1]), -1)
    return torch.multinomial(probs, 1, True).reshape(logits.shape[:-1])


class GoalConditionedPolicy(nn.Module):
    """Maps (observation, goal) to an action distribution.

    Discrete action spaces get a categorical head; Box spaces a tanh-squashed
    Gaussian rescaled to the space's bounds, or with ``action_bins`` = N > 0 a categorical over the
    N^d cells of a grid over the box (``policy.action_bins``): a Gaussian fitted to two modes (pick
    this cube or that one) puts its mean between them, where there is nothing; the argmax of a
    categorical picks one. Log-probabilities are of the cell an action falls in; sampled actions are
    uniform within their cell, greedy ones its centre. With ``mixture_components`` = K > 1 the head
    is a mixture of K tanh-Gaussians (``policy.mixture_components``): greedy actions are the likeliest
    component's mean, one mode again, at full precision and with 1 + 2d outputs per component instead
    of N^d. ``obs_dim`` / ``goal_dim`` are ints for vectors or (H, W, C) shapes for images: images go
    through one conv encoder (``fewhug.nets.ConvEncoder``, shared by observation and goal) and the
    trunk sees the two feature vectors.
    """

    def __init__(self, obs_dim: int | tuple[int, ...], goal_dim: int | tuple[int, ...], action_space: gym.Space,
                 cfg: NetworkConfig, action_bins: int = 0, mixture_components: int = 1):
        super().__init__()
        self.discrete = isinstance(action_space, gym.spaces.Discrete)
        self.bins = 0 if self.discrete else int(action_bins)
        self.components = 1 if self.discrete or self.bins else int(mixture_components)
        if self.components < 1:
            raise ValueError(f"policy.mixture_components must be >= 1, got {mixture_components}")
        obs_shape, goal_shape = input_shape(obs_dim), input_shape(goal_dim)
        check_coordinate_scale(cfg, obs_shape, goal_shape, "policy.net")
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
            if self.bins and dim > 2:
                raise ValueError(f"policy.action_bins: a grid head needs at most 2 action dimensions, got {dim}")
            if self.bins:
                self.head = nn.Linear(width, self.bins ** dim)
            elif self.components > 1:  # per component: a weight logit, a mean and a log-std per dimension
                self.head = nn.Linear(width, self.components * (1 + 2 * dim))
            else:
                self.head = nn.Linear(width, 2 * dim)
            self.register_buffer("low", torch.as_tensor(action_space.low, dtype=torch.float32))
            self.register_buffer("high", torch.as_tensor(action_space.high, dtype=torch.float32))

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        if self.encoder is not None:
            obs, goal = encode_pair(self.encoder, obs, goal)
        return self.head(self.body(torch.cat([obs, goal], dim=-1)))

    # -- continuous head helpers ------------------------------------------------------
    @staticmethod
    def _mean_std(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = out.chunk(2, dim=-1)
        return mean, log_std.clamp(-5.0, 2.0).exp()

    def _mixture(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Component log-weights (batch, K), means and standard deviations (batch, K, d) of a mixture head."""
        k = self.components
        logits, rest = out[..., :k], out[..., k:]
        mean, std = self._mean_std(rest.reshape(*rest.shape[:-1], k, -1))
        return torch.log_softmax(logits, -1), mean, std

    def _to_env(self, u: torch.Tensor) -> torch.Tensor:
        return self.low + (torch.tanh(u) + 1.0) * 0.5 * (self.high - self.low)

    # -- grid head helpers -------------------------------------------------------------
    def _cell(self, a: torch.Tensor) -> torch.Tensor:
        """Flat index of the grid cell each action (batch, d) falls in."""
        per_dim = ((a - self.low) / (self.high - self.low) * self.bins).long().clamp(0, self.bins - 1)
        flat = torch.zeros(per_dim.shape[:-1], dtype=torch.long, device=a.device)
        for i in range(per_dim.shape[-1]):
            flat = flat * self.bins + per_dim[..., i]
        return flat

    def _cell_action(self, flat: torch.Tensor, jitter: bool) -> torch.Tensor:
        """Actions in cells ``flat``: the centres, or uniform within each cell when ``jitter``."""
        d = self.low.shape[0]
        idx = torch.stack([(flat // self.bins ** (d - 1 - i)) % self.bins for i in range(d)], dim=-1).float()
        frac = torch.rand_like(idx) if jitter else torch.full_like(idx, 0.5)
        return self.low + (idx + frac) / self.bins * (self.high - self.low)

    def _from_env(self, a: torch.Tensor) -> torch.Tensor:
        y = 2.0 * (a - self.low) / (self.high - self.low) - 1.0
        return torch.atanh(y.clamp(-0.999, 0.999))

    # -- the two things learners and actors need ---------------------------------------
    def log_prob(self, obs: torch.Tensor, goal: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log pi(action | obs, goal) for a batch; actions in env units."""
        out = self(obs, goal)
        if self.discrete:  # = Categorical(logits=out).log_prob(action), without the distribution's checks
            return -nn.functional.cross_entropy(out, action.long(), reduction="none")
        if self.bins:
            return Categorical(logits=out).log_prob(self._cell(action))
        u = self._from_env(action)
        # Change of variables for the tanh squash (constant rescale terms dropped).
        squash = 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u)).sum(-1)
        if self.components > 1:
            log_w, mean, std = self._mixture(out)
            return torch.logsumexp(log_w + Normal(mean, std).log_prob(u.unsqueeze(-2)).sum(-1), -1) - squash
        return Normal(*self._mean_std(out)).log_prob(u).sum(-1) - squash

    @torch.no_grad()
    def act(self, obs: np.ndarray, goal: np.ndarray, greedy: bool = False) -> np.ndarray:
        """Actions for a batch of (obs, goal) numpy arrays."""
        device = next(self.parameters()).device
        out = self(as_tensor(obs, device), as_tensor(goal, device))
        if self.discrete:
            a = out.argmax(-1) if greedy else _sample(out)
            return a.cpu().numpy()
        if self.bins:
            cell = out.argmax(-1) if greedy else _sample(out)
            return self._cell_action(cell, jitter=not greedy).cpu().numpy()
        if self.components > 1:
            log_w, mean, std = self._mixture(out)
            # greedy: the mean of the most likely component (not the mixture's mean, which may lie between modes)
            k = log_w.argmax(-1) if greedy else _sample(log_w)
            pick = k[..., None, None].expand(*k.shape, 1, mean.shape[-1])
            u = (mean if greedy else torch.normal(mean, std)).gather(-2, pick).squeeze(-2)
            return self._to_env(u).cpu().numpy()
        # torch.normal: Normal(mean, std).sample()'s own draws, without building the distribution (5x cheaper)
        mean, std = self._mean_std(out)
        u = mean if greedy else torch.normal(mean, std)
        return self._to_env(u).cpu().numpy()
