"""Trajectory replay buffer with hindsight relabelling (GCSL, paper Eq. 2.2)."""

from __future__ import annotations

from collections import deque

import numpy as np

from fewhug.types import Trajectory


class TrajectoryBuffer:
    """Keeps the last ``capacity`` trajectories; samples relabelled (s, g, a) tuples."""

    def __init__(self, capacity: int):
        self.trajectories: deque[Trajectory] = deque(maxlen=capacity)
        self._lengths = np.zeros(0, dtype=np.int64)  # transitions per stored trajectory
        self.total_added = 0

    def add(self, traj: Trajectory) -> None:
        if len(traj) == 0:
            return  # nothing moved: no transition to learn from
        self.trajectories.append(traj)
        self._lengths = np.array([len(t) for t in self.trajectories], dtype=np.int64)
        self.total_added += 1

    def __len__(self) -> int:
        return len(self.trajectories)

    @property
    def num_states(self) -> int:
        return int((self._lengths + 1).sum())

    def sample_relabelled(self, batch_size: int, rng: np.random.Generator):
        """Uniform trajectory, uniform t1, uniform t2 in (t1, len]: goal = achieved goal at t2.

        Returns (observations, goals, actions) arrays; every goal is a state the
        trajectory reached strictly after the action's state.
        """
        idx = rng.integers(len(self.trajectories), size=batch_size)
        lengths = self._lengths[idx]
        t1 = (rng.random(batch_size) * lengths).astype(np.int64)
        t2 = t1 + 1 + (rng.random(batch_size) * (lengths - t1)).astype(np.int64)
        trajs = self.trajectories
        obs = np.stack([trajs[i].observations[t] for i, t in zip(idx, t1)])
        goals = np.stack([trajs[i].achieved_goals[t] for i, t in zip(idx, t2)])
        actions = np.stack([trajs[i].actions[t] for i, t in zip(idx, t1)])
        return obs, goals, actions

    def sample_states(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Up to ``n`` visited achieved goals, uniformly over all stored states (breadcrumb candidates)."""
        sizes = self._lengths + 1
        total = int(sizes.sum())
        flat = rng.choice(total, size=min(n, total), replace=False)
        ends = np.cumsum(sizes)
        traj_idx = np.searchsorted(ends, flat, side="right")
        t = flat - (ends[traj_idx] - sizes[traj_idx])
        return np.stack([self.trajectories[i].achieved_goals[j] for i, j in zip(traj_idx, t)])

    def recent_states(self, last_trajectories: int, last_steps: int) -> np.ndarray:
        """The last ``last_steps`` states of each of the last ``last_trajectories`` trajectories."""
        recent = list(self.trajectories)[-last_trajectories:]
        return np.concatenate([t.achieved_goals[-last_steps:] for t in recent]) if recent else np.zeros((0, 0))
