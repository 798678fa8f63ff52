"""Networks shared by the policy and the goal selector (paper B.0.1).

Input is concat(state, goal), optionally rescaled to [-1, 1] (``NetworkConfig.input_range``: the
Fourier layer's initial frequencies are per unit of input, so an arena 10 units wide needs it);
a learned Fourier layer maps it to 40 x input-dim features sin(pi (W x + b)); an MLP trunk
follows; a head gives the output.

Image inputs ((H, W, C) uint8, e.g. the 64x64 observations of ``four_rooms_image``) first go
through a small conv encoder (``ConvEncoder``: strided convs -> flat -> linear -> LayerNorm);
state and goal images share one encoder inside a network (they live in one image space), and the
features of both are concatenated and fed to the same trunk as above. The policy and the
selector each build their own encoder of this class (same architecture, separate weights).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from fewhug.config import ConfigError, NetworkConfig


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
        # float32 even under bfloat16 autocast: bfloat16's 8-bit mantissa would blur sin's argument by ~1 %
        with torch.autocast(x.device.type, enabled=False):
            return torch.sin(math.pi * self.linear(x.float()))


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


class CoordinateScale(nn.Module):
    """Fixed per-coordinate multipliers, the same for the state half and the goal half of the input.

    Kept out of ``state_dict`` (a non-persistent buffer), like ``InputRange``: checkpoints do not change.
    """

    def __init__(self, scale: tuple[float, ...]):
        super().__init__()
        self.register_buffer("scale", torch.tensor(list(scale) * 2, dtype=torch.float32), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale

    def extra_repr(self) -> str:
        return f"scale={self.scale[: len(self.scale) // 2].tolist()}"


def trunk(in_dim: int, cfg: NetworkConfig) -> tuple[nn.Sequential, int]:
    """Input rescaling and per-coordinate scale (optional, see ``check_coordinate_scale``), Fourier layer
    (optional), then ReLU MLP; returns the module and its output width. ``in_dim`` is the state's and the
    goal's widths together."""
    layers: list[nn.Module] = []
    width = in_dim
    if cfg.input_range is not None:
        layers.append(InputRange(*cfg.input_range))
    if cfg.coordinate_scale is not None:
        layers.append(CoordinateScale(cfg.coordinate_scale))
    if cfg.fourier_features:
        layers.append(FourierFeatures(in_dim, cfg.fourier_scale))
        width = 40 * in_dim
    for h in cfg.hidden_sizes:
        layers += [nn.Linear(width, h), nn.ReLU()]
        width = h
    return nn.Sequential(*layers), width


def input_shape(dim: int | tuple[int, ...]) -> tuple[int, ...]:
    """A network input's shape: an int (or a 1-tuple) is a vector, (H, W, C) an image."""
    return (int(dim),) if isinstance(dim, (int, np.integer)) else tuple(int(d) for d in dim)


def is_image_shape(shape: tuple[int, ...]) -> bool:
    return len(shape) == 3


class ConvEncoder(nn.Module):
    """uint8 images (B, H, W, C) -> features (B, out_dim).

    Converted to float in [0, 1] per batch (the replay keeps uint8). A first conv with stride 4
    (a 4x4 patchify) and then stride-2 3x3 convs, ReLU, flatten, linear, LayerNorm. On 64x64
    inputs with ``channels=(16, 32, 32)``: 16x16 -> 8x8 -> 4x4, 512 flat, ~40k parameters.
    """

    def __init__(self, shape: tuple[int, int, int], channels: tuple[int, ...] = (16, 32, 32), out_dim: int = 64):
        super().__init__()
        h, w, c = shape
        layers: list[nn.Module] = []
        for i, ch in enumerate(channels):
            layers += [nn.Conv2d(c, ch, 4, 4) if i == 0 else nn.Conv2d(c, ch, 3, 2, 1), nn.ReLU()]
            c = ch
        self.convs = nn.Sequential(*layers, nn.Flatten())
        with torch.no_grad():
            flat = self.convs(torch.zeros(1, shape[2], h, w)).shape[-1]
        self.out = nn.Sequential(nn.Linear(flat, out_dim), nn.LayerNorm(out_dim))
        self.out_dim = out_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """uint8 input is scaled to [0, 1]; a float input is taken as already scaled."""
        x = x.permute(0, 3, 1, 2)
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        return self.out(self.convs(x))


def check_coordinate_scale(cfg: NetworkConfig, state_shape: tuple[int, ...], goal_shape: tuple[int, ...],
                           field: str) -> None:
    """``coordinate_scale`` multiplies the state's and the goal's same coordinates: it needs vector inputs,
    goals as wide as states and one number per coordinate. ``field`` names the config (``policy.net``)."""
    scale = cfg.coordinate_scale
    if scale is None:
        return
    if is_image_shape(state_shape) or is_image_shape(goal_shape):
        raise ConfigError(f"{field}.coordinate_scale: scales state coordinates; this network's inputs are images")
    if state_shape != goal_shape:
        raise ConfigError(f"{field}.coordinate_scale: scales the state's and the goal's same coordinates; "
                          f"states {state_shape} and goals {goal_shape} differ")
    if len(scale) != state_shape[-1]:
        raise ConfigError(f"{field}.coordinate_scale has {len(scale)} numbers; this network's states have "
                          f"{state_shape[-1]}: it needs one per state coordinate")


def make_encoder(shape: tuple[int, ...], cfg: NetworkConfig) -> ConvEncoder | None:
    """The conv encoder for image inputs, None for vectors."""
    return ConvEncoder(shape, tuple(cfg.conv_channels), cfg.image_features) if is_image_shape(shape) else None


def encode_pair(encoder: nn.Module, a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Both inputs through one encoder in one batched call; a single ``b`` is broadcast over ``a``."""
    if len(b) == 1 and len(a) > 1:
        f = encoder(torch.cat([a, b]))
        return f[:-1], f[-1:].expand(len(a), -1)
    f = encoder(torch.cat([a, b]))
    return f[:len(a)], f[len(a):]


def as_tensor(x: np.ndarray, device: torch.device) -> torch.Tensor:
    """float32 tensor on ``device``; uint8 arrays (images) stay uint8 until a network converts them."""
    arr = np.asarray(x)
    if arr.dtype != np.uint8:
        arr = arr.astype(np.float32, copy=False)
    if not arr.flags.writeable:  # arrays decoded from the bus are read-only views
        arr = arr.copy()
    return torch.as_tensor(arr, device=device)
