"""Plots people would rather look at than read: learning curves and selector heatmaps."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from fewhug import atomic


def _save(fig, path) -> None:
    """A file is written whole (fewhug.atomic); a buffer (the gateway's heatmap) directly."""
    if isinstance(path, (str, Path)):
        atomic.replace_whole(Path(path), lambda tmp: fig.savefig(tmp, dpi=110, format=Path(path).suffix[1:] or "png"))
    else:
        buf = path
        fig.savefig(buf, dpi=110, format="png")


def learning_curve(rows: list[dict], path: Path, title: str, target: float = 0.9) -> None:
    """Success vs env steps and vs labels used, from metrics.jsonl rows."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    steps = [r["env_steps"] for r in rows]
    labels = [r["labels_used"] for r in rows]
    success = [r["success_rate"] for r in rows]
    for ax, x, name in ((axes[0], steps, "env steps"), (axes[1], labels, "labels used")):
        ax.plot(x, success, marker="o", ms=3)
        ax.axhline(target, color="grey", ls="--", lw=1)
        ax.set_xlabel(name)
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def distance_heatmap(env, distance_fn: Callable[[np.ndarray, np.ndarray], np.ndarray], goal: np.ndarray,
                     path: Path | BinaryIO, title: str, visited: np.ndarray | None = None, n: int = 60,
                     units: str = "distance to goal") -> None:
    """A 2-D env's map coloured by a distance to ``goal`` (like the paper's Fig. D.5): walls in grey,
    visited states on top, the colour bar saying what the numbers are (``units``)."""
    xs, ys, points = env.heatmap_grid(n)
    values = distance_fn(points.astype(np.float32), goal).reshape(len(ys), len(xs)).astype(np.float64)
    try:  # grid cells inside walls carry no meaning: blanked
        inside = ~np.asarray(env.free_space_mask(points)).reshape(len(ys), len(xs))
    except NotImplementedError:
        inside = np.zeros_like(values, dtype=bool)
    fig, ax = plt.subplots(figsize=(5.2, 4.4))
    mesh = ax.pcolormesh(xs, ys, np.ma.masked_where(inside, values), cmap="coolwarm", shading="auto")
    # the walls themselves, drawn from the map's rectangles (x_lo, y_lo, x_hi, y_hi) over the colours
    for x0, y0, x1, y1 in np.asarray(getattr(env, "walls", np.zeros((0, 4)))).reshape(-1, 4):
        ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, color="0.15", zorder=2))
    fig.colorbar(mesh, ax=ax, label=f"{units} (blue = closer)")
    if visited is not None and len(visited):
        ax.scatter(visited[:, 0], visited[:, 1], s=1, c="k", alpha=0.25, label="visited")
    ax.scatter([goal[0]], [goal[1]], marker="*", s=200, c="gold", edgecolors="k", label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title(title)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
