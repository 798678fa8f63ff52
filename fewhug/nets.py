"""Networks shared by the policy and the goal selector (paper B.0.1).

Input is concat(state, goal), optionally rescaled to [-1, 1] (``NetworkConfig.input_range``: the
Fourier layer's initial frequencies are per unit of input, so an arena 10 units wide needs it);
a learned Fourier layer maps it to 40 x input-dim features sin(pi (W x + b)); an MLP trunk
follows; a head gives the output.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from fewhug.config import NetworkConfig


def pick_device(name: str = "auto") -> torch.device:
    """'auto' means the GPU when one is present."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class FourierFeatures(nn.Module):
    """Learned Fourier layer: x -> sin(pi (W x + b)), W ~ N(0, scale / d), b ~ U(-1, 1)."""

    def __init__(self, in_dim: int, scale: float = 0.5, multiplier: int = 40):
        super().__init__()
        self.linear = nn.Linear(in_dim, multiplier * in_dim)
        nn.init.normal_(self.linear.weight, std=math.sqrt(scale / in_dim))
        nn.init.uniform_(self.linear.bias, -1.0, 1.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sin(math.pi * self.linear(x))


class InputRange(nn.Module):
    """Fixed affine map of every input coordinate from [lo, hi] to [-1, 1] (no parameters, no state)."""

    def __init__(self, lo: float, hi: float):
        super().__init__()
        self.lo, self.hi = float(lo), float(hi)
        self.centre, self.half = (self.lo + self.hi) / 2, (self.hi - self.lo) / 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.centre) / self.half

    def extra_repr(self) -> str:
        return f"lo={self.lo}, hi={self.hi}"


def trunk(in_dim: int, cfg: NetworkConfig) -> tuple[nn.Sequential, int]:
    """Input rescaling (optional), Fourier layer (optional), then ReLU MLP; returns the module and
    its output width."""
    layers: list[nn.Module] = []
    width = in_dim
    if cfg.input_range is not None:
        layers.append(InputRange(*cfg.input_range))
    if cfg.fourier_features:
        layers.append(FourierFeatures(in_dim, cfg.fourier_scale))
        width = 40 * in_dim
    for h in cfg.hidden_sizes:
        layers += [nn.Linear(width, h), nn.ReLU()]
        width = h
    return nn.Sequential(*layers), width


def as_tensor(x: np.ndarray, device: torch.device) -> torch.Tensor:
    arr = np.asarray(x, dtype=np.float32)
    if not arr.flags.writeable:  # arrays decoded from the bus are read-only views
        arr = arr.copy()
    return torch.as_tensor(arr, device=device)
