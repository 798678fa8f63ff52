"""Trajectory replay buffer with hindsight relabelling (GCSL, paper Eq. 2.2)."""

from __future__ import annotations

import itertools
from collections import deque

import numpy as np

from fewhug.types import Trajectory


class TrajectoryBuffer:
    """Keeps the last ``capacity`` trajectories; samples relabelled (s, g, a) tuples.

    Vector states are also written, as they arrive, into flat arrays (a trajectory's rows one after
    another, in arrival order): sampling is vectorised and an add copies only the new trajectory
    (amortised: the live rows move to the front, or to a larger array, when the end is reached). Image
    states (uint8, 12 KB each at 64x64x3) are kept as they came, per trajectory, and a batch is gathered
    row by row, so nothing big is ever copied or converted to float here (the network converts each
    batch); a trajectory whose achieved goals equal its observations keeps one array for both.
    """

    def __init__(self, capacity: int):
        self.trajectories: deque[Trajectory] = deque(maxlen=capacity)
        self.capacity = capacity
        # per stored trajectory, by slot (the oldest at slot self._first): transitions, first flat row
        self._slot_lengths = np.zeros(capacity, dtype=np.int64)
        self._slot_starts = np.zeros(capacity, dtype=np.int64)
        self._first = 0
        self._rows: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (obs, ag, actions), vectors only
        self._end = 0  # rows written
        self.total_added = 0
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
        if len(self.trajectories) == self.capacity:
            self._first = (self._first + 1) % self.capacity  # the deque drops the oldest
        self.trajectories.append(traj)
        slot = (self._first + len(self.trajectories) - 1) % self.capacity
        self._slot_lengths[slot] = len(traj)
        if traj.observations.ndim <= 2:
            self._slot_starts[slot] = self._write(traj)
        self.total_added += 1

    def _write(self, traj: Trajectory) -> int:
        """Copy a vector trajectory's rows after the last ones (actions padded with one row, so that action
        t sits on state t's row); returns its first row."""
        n = len(traj.observations)
        actions = np.asarray(traj.actions)
        if self._rows is None or self._end + n > len(self._rows[0]):
            self._make_room(n, traj, actions)
        obs, ag, acts = self._rows
        row = self._end
        obs[row:row + n] = traj.observations
        ag[row:row + n] = traj.achieved_goals
        acts[row:row + n - 1] = actions
        acts[row + n - 1] = actions[-1]
        self._end = row + n
        return row

    def _make_room(self, n: int, traj: Trajectory, actions: np.ndarray) -> None:
        """Move the live rows (the oldest stored trajectory's first row to the end; the new one's slot is
        already taken, not yet written) to the front of arrays with room for twice them and ``n`` more."""
        live_from = self._live_from(exclude_newest=True)
        live = self._end - live_from
        size = max(2 * (live + n), 1024)
        if self._rows is None:
            fresh = tuple(np.zeros((size, *a.shape[1:]), dtype=a.dtype)
                          for a in (traj.observations, traj.achieved_goals, actions))
        elif size <= len(self._rows[0]):
            fresh = self._rows  # room enough once the dead rows are gone: move the live ones down
        else:
            fresh = tuple(np.zeros((size, *a.shape[1:]), dtype=a.dtype) for a in self._rows)
        for old, new in zip(self._rows or (), fresh):
            new[:live] = old[live_from:self._end]  # a move to the front (numpy copies overlapping ranges safely)
        self._rows = fresh  # type: ignore[assignment]
        self._slot_starts -= live_from
        self._end = live

    def _slots(self) -> np.ndarray:
        """Slot of each stored trajectory, oldest first."""
        return (self._first + np.arange(len(self.trajectories))) % self.capacity

    def _live_from(self, exclude_newest: bool = False) -> int:
        """First flat row still in use (the oldest stored trajectory's)."""
        if len(self.trajectories) - exclude_newest <= 0:
            return self._end
        return int(self._slot_starts[self._first])

    @property
    def _lengths(self) -> np.ndarray:
        """Transitions per stored trajectory, oldest first."""
        return self._slot_lengths[self._slots()]

    def _flatten(self):
        """The stored vector states as views: (observations, achieved goals, actions, starts), where
        ``starts[i]`` is trajectory i's first row (i counted from the oldest)."""
        if self._rows is None:
            raise ValueError("no vector trajectories stored")
        live_from = self._live_from()
        obs, ag, acts = (a[live_from:self._end] for a in self._rows)
        return obs, ag, acts, self._slot_starts[self._slots()] - live_from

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
        slots = (self._first + idx) % self.capacity
        lengths = self._slot_lengths[slots]
        t1 = (rng.random(batch_size) * lengths).astype(np.int64)
        t2 = t1 + 1 + (rng.random(batch_size) * (lengths - t1)).astype(np.int64)
        if self.images:
            trajs = self.trajectories
            return (np.stack([trajs[i].observations[t] for i, t in zip(idx, t1)]),
                    np.stack([trajs[i].achieved_goals[t] for i, t in zip(idx, t2)]),
                    np.stack([trajs[i].actions[t] for i, t in zip(idx, t1)]))
        obs, ag, acts = self._rows
        starts = self._slot_starts[slots]
        row1, row2 = starts + t1, starts + t2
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
        recent = list(itertools.islice(reversed(self.trajectories), last_trajectories))[::-1]
        return np.concatenate([t.achieved_goals[-last_steps:] for t in recent]) if recent else np.zeros((0, 0))
