"""Goal selector f(s, g): an unnormalised distance learned from binary comparisons.

Convention: smaller f means closer. The Bradley-Terry / Luce-Shepard model of
paper Eq. 2.3 then reads P(s1 closer than s2 | g) = sigmoid(f(s2, g) - f(s1, g)).
"""

from __future__ import annotations

import copy
from collections import deque

import numpy as np
import torch
from torch import nn

from fewhug import watchdog
from fewhug.config import NetworkConfig, SelectorConfig
from fewhug.nets import as_tensor, check_coordinate_scale, encode_pair, input_shape, make_encoder, trunk
from fewhug.types import Comparison


class GoalSelectorNet(nn.Module):
    """f(s, g). ``goal_dim``: an int for vector states, an (H, W, C) shape for images (then both go
    through one conv encoder of the policy's class, with the selector's own weights)."""

    def __init__(self, goal_dim: int | tuple[int, ...], cfg: NetworkConfig):
        super().__init__()
        shape = input_shape(goal_dim)
        check_coordinate_scale(cfg, shape, shape, "selector.net")
        self.encoder = make_encoder(shape, cfg)
        in_dim = 2 * (self.encoder.out_dim if self.encoder is not None else shape[-1])
        self.body, width = trunk(in_dim, cfg)
        self.head = nn.Linear(width, 1)

    def forward(self, states: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        if self.encoder is not None:
            states, goals = encode_pair(self.encoder, states, goals)
        return self.head(self.body(torch.cat([states, goals], dim=-1))).squeeze(-1)


def bradley_terry_loss(f_left: torch.Tensor, f_right: torch.Tensor, left_closer: torch.Tensor,
                       weight: torch.Tensor | None = None) -> torch.Tensor:
    """Negative log-likelihood of Eq. 2.3 with f as a distance (``left_closer`` is 1.0 or 0.0),
    optionally weighted per comparison (an operator's trust in its annotator)."""
    losses = nn.functional.binary_cross_entropy_with_logits(f_right - f_left, left_closer, reduction="none")
    return losses.mean() if weight is None else (losses * weight).sum() / weight.sum().clamp_min(1e-8)


@torch.inference_mode()
def net_distance(net: nn.Module, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """f(s, g) of a selector net for a batch of states and one goal (or a batch of goals)."""
    device = next(net.parameters()).device
    s = as_tensor(states, device)
    if getattr(net, "encoder", None) is not None and np.shape(goal) == np.shape(states)[1:]:
        g = as_tensor(np.asarray(goal)[None], device)  # one goal image: encoded once, broadcast
    else:
        g = as_tensor(np.ascontiguousarray(np.broadcast_to(goal, np.shape(states))), device)
    return net(s, g).cpu().numpy()


class LabelBuffer:
    """FIFO of comparisons. "don't know" answers are kept (and counted) but never trained on;
    labellers weighted 0 by an operator are kept but not trained on either."""

    def __init__(self, capacity: int):
        self.items: deque[Comparison] = deque(maxlen=capacity)
        self.labeller_weights: dict[str, float] = {}

    def add(self, c: Comparison) -> None:
        self.items.append(c)

    def __len__(self) -> int:
        return len(self.items)

    def trainable(self) -> list[Comparison]:
        return [c for c in self.items if c.answer != "dont_know" and self.weight(c.labeller_id) > 0]

    def weight(self, labeller_id: str) -> float:
        return self.labeller_weights.get(labeller_id, 1.0)


class GoalSelector:
    """Trains f on a label buffer in rounds; each round is a new immutable version."""

    def __init__(self, goal_dim: int | tuple[int, ...], cfg: SelectorConfig, device: torch.device, seed: int = 0):
        self.cfg = cfg
        self.device = device
        self.net = GoalSelectorNet(goal_dim, cfg.net).to(device)
        # fused Adam: one kernel for every parameter (the step is overhead-bound at these sizes)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.lr, fused=True)
        self.labels = LabelBuffer(cfg.label_buffer_size)
        self.rng = np.random.default_rng(seed)
        self.version = 0
        self.last_loss = float("nan")

    def train_round(self, steps: int | None = None) -> bool:
        """Gradient steps on the trainable labels; bumps the version. False if nothing to train on."""
        data = self.labels.trainable()
        if not data:
            return False
        d = self.device
        left = as_tensor(np.stack([c.state_left for c in data]), d)
        right = as_tensor(np.stack([c.state_right for c in data]), d)
        goal = as_tensor(np.stack([c.goal for c in data]), d)
        target = torch.tensor([1.0 if c.answer == "left" else 0.0 for c in data], device=d)
        weights = [self.labels.weight(c.labeller_id) for c in data]
        weight = None if all(w == 1.0 for w in weights) else torch.tensor(weights, device=d)
        b = self.cfg.batch_size
        for _ in range(self.cfg.steps_per_round if steps is None else steps):
            watchdog.beat()  # a round is the selector's main loop working (a conv net on a loaded CPU: minutes)
            i = torch.as_tensor(self.rng.integers(len(data), size=b), device=d)
            # left and right states in one forward pass (half the per-call overhead of two)
            f = self.net(torch.cat([left[i], right[i]]), goal[i].repeat(2, *([1] * (goal.dim() - 1))))
            loss = bradley_terry_loss(f[:b], f[b:], target[i], None if weight is None else weight[i])
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            self.last_loss = float(loss.detach())
        self.version += 1
        return True

    def distance(self, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """f(s, g) for a batch of states and one goal (or a batch of goals)."""
        return net_distance(self.net, states, goal)

    def snapshot(self) -> dict:
        """An immutable copy of the current version's weights (for serving or checkpoints)."""
        return {"version": self.version, "state_dict": copy.deepcopy(self.net.state_dict())}

    def state_dict(self) -> dict:
        return {"net": self.net.state_dict(), "optimizer": self.optimizer.state_dict(), "version": self.version}
