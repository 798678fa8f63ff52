"""Which comparisons to ask people about (paper 2.2.1): M pairs from recent exploration."""

from __future__ import annotations

import numpy as np

from fewhug.config import QueryConfig
from learner.replay import TrajectoryBuffer


def choose_pairs(buffer: TrajectoryBuffer, cfg: QueryConfig, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """``pairs_per_round`` pairs of distinct states from the last k states of the last K trajectories."""
    pool = buffer.recent_states(cfg.last_trajectories, cfg.last_steps)
    if len(pool) < 2:
        return []
    pairs = []
    for _ in range(cfg.pairs_per_round):
        i, j = rng.choice(len(pool), size=2, replace=False)
        pairs.append((pool[i].copy(), pool[j].copy()))
    return pairs
