"""Four rooms (paper, Appendix A): a point in [-0.6, 0.6]^2 crossing all four rooms.

Layout (y up)::

    +-----------+-----------+
    |    TL     T    TR  g  |     walls along x = 0 and y = 0, three doors (gaps):
    |           |           |       L: in the y = 0 wall at x = -0.3   (BL <-> TL)
    +---L-------+-----------+       B: in the x = 0 wall at y = -0.3   (BR <-> BL)
    |           |           |       T: in the x = 0 wall at y = +0.3   (TL <-> TR)
    |    BL     B    BR  s  |     the y = 0 wall for x > 0 is closed, so the start s
    +-----------+-----------+     (0.4, -0.4) reaches the goal g (0.25, 0.25) only via BR-BL-TL-TR.

Walls are 0.02 thick (half-thickness ``WALL_HALF``), doors are ``2 * DOOR_HALF`` = 0.16 wide.
Actions: see :mod:`envs.planar` (9 moves of 0.05 per axis, index 4 = no-op). T = 70,
success: L2 < 0.05 and in the goal's room (or a door gap of it). The oracle is the geodesic through
the door centres (about 1.52 from the start to the goal).
"""

from __future__ import annotations

import numpy as np

from .planar import PlanarWallEnv

ARENA = 0.6
WALL_HALF = 0.01
DOOR_HALF = 0.08

# rooms: index = (x >= 0) + 2 * (y >= 0)
BL, BR, TL, TR = 0, 1, 2, 3
ROOM_NAMES = ("bottom-left", "bottom-right", "top-left", "top-right")

#: door name -> (centre, the two rooms it joins)
DOORS = {
    "bottom": ((0.0, -0.3), (BR, BL)),
    "left": ((-0.3, 0.0), (BL, TL)),
    "top": ((0.0, 0.3), (TL, TR)),
}
# The room graph is a chain BR - BL - TL - TR with the doors bottom, left, top between.
_CHAIN = (BR, BL, TL, TR)
_CHAIN_DOORS = np.array([DOORS["bottom"][0], DOORS["left"][0], DOORS["top"][0]], dtype=np.float64)


def _walls() -> list[tuple[float, float, float, float]]:
    t, h = WALL_HALF, DOOR_HALF
    lx = DOORS["left"][0][0]
    by, ty = DOORS["bottom"][0][1], DOORS["top"][0][1]
    return [
        # y = 0 wall: gap only at the left door
        (-ARENA, -t, lx - h, t),
        (lx + h, -t, ARENA, t),
        # x = 0 wall: gaps at the bottom and top doors
        (-t, -ARENA, t, by - h),
        (-t, by + h, t, ty - h),
        (-t, ty + h, t, ARENA),
    ]


def _room_tables():
    """For every (room a, room g): index of the first and last door on the chain, door-path length."""
    pos = {room: i for i, room in enumerate(_CHAIN)}
    legs = np.linalg.norm(np.diff(_CHAIN_DOORS, axis=0), axis=-1)
    cum = np.concatenate([[0.0], np.cumsum(legs)])  # path length from door 0 to door k
    first = np.zeros((4, 4), dtype=np.int64)
    last = np.zeros((4, 4), dtype=np.int64)
    chain = np.zeros((4, 4), dtype=np.float64)
    for ra in range(4):
        for rg in range(4):
            i, j = pos[ra], pos[rg]
            if i < j:
                first[ra, rg], last[ra, rg] = i, j - 1
            elif i > j:
                first[ra, rg], last[ra, rg] = i - 1, j
            chain[ra, rg] = abs(cum[last[ra, rg]] - cum[first[ra, rg]])
    return first, last, chain


_FIRST, _LAST, _CHAIN_LEN = _room_tables()


class FourRooms(PlanarWallEnv):
    """The four-rooms point env. Kwargs: ``goal``, ``start``, ``start_jitter``, ``render_mode``,
    ``image_obs`` (observations, achieved and desired goals become (64, 64, 3) uint8 images; see
    ``PlanarWallEnv.render_observation``; registered as ``four_rooms_image``)."""

    max_episode_steps = 70
    step_size = 0.05
    success_radius = 0.05
    goal_dim = 2

    def __init__(self, goal=(0.25, 0.25), start=(0.4, -0.4), start_jitter: float = 0.03,
                 render_mode: str | None = None, image_obs: bool = False):
        super().__init__(bounds=(-ARENA, -ARENA, ARENA, ARENA), walls=_walls(), goal=goal, start=start,
                         start_jitter=start_jitter, render_mode=render_mode, bucket_size=0.3, image_obs=image_obs)

    # -- rooms and the oracle -------------------------------------------------------------
    @staticmethod
    def rooms(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Room index of each point (..., 2), twice: a point inside a door gap is in both rooms
        of that door (first, second); any other point has first == second."""
        p = np.asarray(points, dtype=np.float64)
        x, y = p[..., 0], p[..., 1]
        r1 = (x >= 0).astype(np.int64) + 2 * (y >= 0).astype(np.int64)
        r2 = r1.copy()
        t, h = WALL_HALF, DOOR_HALF
        for (cx, cy), (ra, rb) in DOORS.values():
            if cy == 0.0:  # door in the horizontal wall
                in_door = (np.abs(y) <= t) & (np.abs(x - cx) < h)
            else:  # door in the vertical wall
                in_door = (np.abs(x) <= t) & (np.abs(y - cy) < h)
            r1 = np.where(in_door, ra, r1)
            r2 = np.where(in_door, rb, r2)
        return r1, r2

    def _same_side(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        achieved, goal = self.as_state(achieved), self.as_state(goal)
        ra1, ra2 = self.rooms(achieved)
        rg1, rg2 = self.rooms(goal)
        return (ra1 == rg1) | (ra1 == rg2) | (ra2 == rg1) | (ra2 == rg2)

    def oracle_distance(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Geodesic distance through the door centres, vectorised over (..., 2) batches.

        Same room: L2. Otherwise |a - first door| + door-to-door legs + |last door - g| along the
        (unique) room chain. A point in a door gap belongs to both rooms; the shorter is used.
        Image observations (``image_obs``) are read back to states first (``state_of``).
        """
        a = self.as_state(achieved)
        g = self.as_state(goal)
        a, g = np.broadcast_arrays(a, g)
        ra1, ra2 = self.rooms(a)
        rg1, rg2 = self.rooms(g)
        direct = np.linalg.norm(a - g, axis=-1)
        best = None
        for ra in (ra1, ra2):
            for rg in (rg1, rg2):
                d_first = _CHAIN_DOORS[_FIRST[ra, rg]]
                d_last = _CHAIN_DOORS[_LAST[ra, rg]]
                via = (np.linalg.norm(a - d_first, axis=-1) + _CHAIN_LEN[ra, rg]
                       + np.linalg.norm(d_last - g, axis=-1))
                d = np.where(ra == rg, direct, via)
                best = d if best is None else np.minimum(best, d)
        return best
