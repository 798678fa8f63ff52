"""Trajectory replay buffer with hindsight relabelling (GCSL, paper Eq. 2.2)."""

from __future__ import annotations

from collections import deque

import numpy as np

from fewhug.types import Trajectory


class TrajectoryBuffer:
    """Keeps the last ``capacity`` trajectories; samples relabelled (s, g, a) tuples.

    Vector states are sampled from one flat array rebuilt once per add. Image states (uint8,
    12 KB each at 64x64x3) are kept as they came, per trajectory, and a batch is gathered row by
    row, so nothing big is ever copied or converted to float here (the network converts each
    batch); a trajectory whose achieved goals equal its observations keeps one array for both.
    """

    def __init__(self, capacity: int):
        self.trajectories: deque[Trajectory] = deque(maxlen=capacity)
        self._lengths = np.zeros(0, dtype=np.int64)  # transitions per stored trajectory
        self.total_added = 0
        self._flat = None
        # (states, actions) of the actions that changed nothing, one entry per episode that had any (the last
        # ``capacity`` of them)
        self.blocked: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=capacity)
        self._blocked_flat = None

    def add(self, traj: Trajectory) -> None:
        if traj.blocked_actions is not None and len(traj.blocked_actions):
            self.blocked.append((traj.blocked_observations, np.asarray(traj.blocked_actions)))
            self._blocked_flat = None
        if len(traj) == 0:
            return  # nothing moved: no transition to learn from
        if (traj.observations.ndim > 2 and traj.achieved_goals is not traj.observations
                and np.array_equal(traj.achieved_goals, traj.observations)):
            traj.achieved_goals = traj.observations  # image obs == achieved goal: store the pixels once
        self.trajectories.append(traj)
        self._lengths = np.array([len(t) for t in self.trajectories], dtype=np.int64)
        self._flat = None  # rebuilt lazily, once per add, so sampling is vectorised
        self.total_added += 1

    def _flatten(self):
        """All stored states in one array; ``starts[i]`` is trajectory i's first row.

        Actions are padded with one dummy row per trajectory so that action t sits
        on the same row as state t.
        """
        if self._flat is None:
            trajs = self.trajectories
            obs = np.concatenate([t.observations for t in trajs])
            ag = np.concatenate([t.achieved_goals for t in trajs])
            acts = np.concatenate([np.concatenate([t.actions, t.actions[-1:]]) for t in trajs])
            starts = np.concatenate([[0], np.cumsum(self._lengths + 1)[:-1]])
            self._flat = (obs, ag, acts, starts)
        return self._flat

    def __len__(self) -> int:
        return len(self.trajectories)

    @property
    def images(self) -> bool:
        """Whether the stored states are images (kept per trajectory, gathered row by row)."""
        return bool(self.trajectories) and self.trajectories[0].observations.ndim > 2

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
        if self.images:
            trajs = self.trajectories
            return (np.stack([trajs[i].observations[t] for i, t in zip(idx, t1)]),
                    np.stack([trajs[i].achieved_goals[t] for i, t in zip(idx, t2)]),
                    np.stack([trajs[i].actions[t] for i, t in zip(idx, t1)]))
        obs, ag, acts, starts = self._flatten()
        row1, row2 = starts[idx] + t1, starts[idx] + t2
        return obs[row1], ag[row2], acts[row1]

    def sample_states(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Up to ``n`` visited achieved goals, uniformly over all stored states (breadcrumb candidates)."""
        if self.images:
            rows = rng.choice(self.num_states, size=min(n, self.num_states), replace=False)
            starts = np.concatenate([[0], np.cumsum(self._lengths + 1)])
            traj = np.searchsorted(starts, rows, side="right") - 1
            trajs = self.trajectories
            return np.stack([trajs[i].achieved_goals[r - starts[i]] for i, r in zip(traj, rows)])
        ag = self._flatten()[1]
        return ag[rng.choice(len(ag), size=min(n, len(ag)), replace=False)]

    def sample_blocked(self, n: int, rng: np.random.Generator):
        """Up to ``n`` (state, goal, action) triples of actions that changed nothing, each goal a stored
        state drawn uniformly (a blocked action leads to no other state); None when there are none."""
        if not self.blocked or not self.trajectories:
            return None
        if self._blocked_flat is None:
            self._blocked_flat = (np.concatenate([o for o, _ in self.blocked]),
                                  np.concatenate([a for _, a in self.blocked]))
        obs, actions = self._blocked_flat
        goals = self.sample_states(n, rng)
        rows = rng.integers(len(obs), size=len(goals))
        return obs[rows], goals, actions[rows]

    def recent_states(self, last_trajectories: int, last_steps: int) -> np.ndarray:
        """The last ``last_steps`` states of each of the last ``last_trajectories`` trajectories."""
        recent = list(self.trajectories)[-last_trajectories:]
        return np.concatenate([t.achieved_goals[-last_steps:] for t in recent]) if recent else np.zeros((0, 0))
