"""Which comparisons to ask people about (paper 2.2.1): M pairs from recent exploration."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from fewhug.config import QueryConfig
from fewhug.learner.replay import TrajectoryBuffer


def choose_pairs(buffer: TrajectoryBuffer, cfg: QueryConfig, rng: np.random.Generator,
                 breadcrumb_probs: Callable[[np.ndarray], np.ndarray] | None = None,
                 ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``pairs_per_round`` pairs of distinct states from the last k states of the last K trajectories.

    ``pair_choice='breadcrumb'`` (needs ``breadcrumb_probs``: pool -> the breadcrumb sampler's
    probabilities): one state of each pair is drawn as a breadcrumb would be, the other uniformly,
    in random order. The labels then test the selector's favourites against the field, which is
    where its mistakes send the explorer astray; a uniform pair mostly compares states it would
    never command.
    """
    pool = buffer.recent_states(cfg.last_trajectories, cfg.last_steps)
    if len(pool) < 2:
        return []
    focus = breadcrumb_probs(pool) if cfg.pair_choice == "breadcrumb" and breadcrumb_probs is not None else None
    pairs = []
    for _ in range(cfg.pairs_per_round):
        if focus is None:
            i, j = rng.choice(len(pool), size=2, replace=False)
        else:
            i = rng.choice(len(pool), p=focus)
            j = (i + 1 + rng.integers(len(pool) - 1)) % len(pool)  # uniform over the others
            if rng.random() < 0.5:
                i, j = j, i
        pairs.append((pool[i].copy(), pool[j].copy()))
    return pairs
