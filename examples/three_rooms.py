"""Three rooms in a row: a user's own layout, defined outside FewHug (envs/README.md, "Add your own env").

Layout (y up), a point in [-0.6, 0.6]^2::

    +-------+-------+-------+
    |       |       |     g |     two walls, at x = -0.2 and x = +0.2, with one door each:
    |   L   A   M   |   R   |       A: at y = +0.15 in the left wall   (left <-> middle)
    |       |       B       |       B: at y = -0.15 in the right wall  (middle <-> right)
    | s     |       |       |     so the start s (-0.4, -0.3) reaches the goal g (0.4, 0.3)
    +-------+-------+-------+     only by zig-zagging: up, down across the middle, up again.

The geodesic from the start to the goal is about 1.48 (four rooms: 1.52), T = 70 per episode.
Everything else (moves, rendering, heatmaps, demos) comes from ``PlanarWallEnv``; this file gives
the walls, the rooms and the oracle distance.

    fewhug train --env examples.three_rooms:ThreeRooms
    fewhug run --env examples.three_rooms:ThreeRooms --actors 2     # from the repository's root
"""

from __future__ import annotations

import numpy as np

from fewhug.envs.planar import PlanarWallEnv

ARENA, WALL_HALF, DOOR_HALF = 0.6, 0.01, 0.08
WALLS_X = (-0.2, 0.2)
DOORS = np.array([(-0.2, 0.15), (0.2, -0.15)])  # door k joins room k and room k + 1


def walls() -> list[tuple[float, float, float, float]]:
    """Wall rectangles (x_lo, y_lo, x_hi, y_hi): each wall at x = WALLS_X[k] with a gap at its door."""
    rects = []
    for x, (_, door_y) in zip(WALLS_X, DOORS):
        rects.append((x - WALL_HALF, -ARENA, x + WALL_HALF, door_y - DOOR_HALF))
        rects.append((x - WALL_HALF, door_y + DOOR_HALF, x + WALL_HALF, ARENA))
    return rects


class ThreeRooms(PlanarWallEnv):
    """Kwargs: ``goal``, ``start``, ``start_jitter``, ``render_mode``."""

    max_episode_steps = 70
    goal_dim = 2

    def __init__(self, goal=(0.4, 0.3), start=(-0.4, -0.3), start_jitter: float = 0.03,
                 render_mode: str | None = None):
        super().__init__(bounds=(-ARENA, -ARENA, ARENA, ARENA), walls=walls(), goal=goal, start=start,
                         start_jitter=start_jitter, render_mode=render_mode, bucket_size=0.3)

    @staticmethod
    def room(points) -> np.ndarray:
        """0, 1 or 2 (left, middle, right) for each point (..., 2); a point in a door gap counts as
        the room on the wall's left (the oracle's door legs make that exact either way)."""
        x = np.asarray(points, dtype=np.float64)[..., 0]
        return (x > WALLS_X[0]).astype(np.int64) + (x > WALLS_X[1])

    def _same_side(self, achieved, goal) -> np.ndarray:
        return self.room(self.as_state(achieved)) == self.room(self.as_state(goal))

    def oracle_distance(self, achieved, goal) -> np.ndarray:
        """Geodesic through the door centres: L2 in the same room, else |a - first door| + the door
        legs between + |last door - g|. Rooms form a chain, so the doors crossed are those between."""
        a, g = np.broadcast_arrays(self.as_state(achieved), self.as_state(goal))
        ra, rg = self.room(a), self.room(g)
        lo, hi = np.minimum(ra, rg), np.maximum(ra, rg)          # doors lo .. hi-1 are crossed
        first = np.where(ra < rg, lo, hi - 1).clip(0, len(DOORS) - 1)
        last = np.where(ra < rg, hi - 1, lo).clip(0, len(DOORS) - 1)
        between = np.linalg.norm(DOORS[1] - DOORS[0]) * (hi - lo == 2)
        via = (np.linalg.norm(a - DOORS[first], axis=-1) + between
               + np.linalg.norm(DOORS[last] - g, axis=-1))
        return np.where(ra == rg, np.linalg.norm(a - g, axis=-1), via)
