"""Block stacking behind a divider: the three cubes of ``block_stacking``, moved by a tool that steps.

``block_stacking`` teleports the tool to any table point in one primitive, so random primitives
and hindsight relabelling teach single-cube moves that compose into the tower: there gcsl is as
fast as the oracle (bench/results/README.md). This variant gives the task the structure under which
unguided exploration fails in four rooms, a long horizon through a bottleneck:

* the tool moves 0.05 per step (9 moves, the 3x3 grid of ``envs/planar.py``) and picks or places
  where it is (action 9, ``TOGGLE``): a pick takes the highest cube under it, a place lowers the held
  cube onto whatever is under it, as in ``envs/suction.py``;
* a divider along x = 0 (half-thickness ``WALL_HALF``) that the tool cannot cross, except through a
  gap at the back (y > ``GAP_LO``). The cubes start on the right, the target spot is on the left,
  so each cube goes up to the gap and back down, and the tool goes back for the next.

Top view (metres, y away from the camera)::

     y=+0.20 +----------------+  +----------------+
             |              gap                   |   T: the target spot (-0.10, -0.10)
             |                |  b                |   r, g, b: the cubes' starts
             |                |                   |      red (0.10, -0.10), green (0.15, 0.00),
             |                |       g           |      blue (0.05, 0.10)
             |                |                   |   o: the tool's start (0.15, -0.15)
             |       T        |    r              |
             |                |       o           |
     y=-0.20 +----------------+-------------------+
          x=-0.20           x=0               x=+0.20

A move is axis-separated (x, then y); a component is cancelled (the coordinate stays exactly as it
was) if its segment touches the divider or leaves the workspace, so the tool stays on the 0.05
lattice of its (jittered) start, on which the cubes and the target lie. The shortest solution is
50 steps (``scripted_demo`` plans it by breadth-first search on that lattice); T = 70.

State, goal, success and the staged oracle are ``block_stacking``'s, with the distances measured
around the divider (through the gap's centre when two points are on opposite sides, as four rooms
goes through its doors) and ``stage_bonus`` 2.5 (a stage's distance is at most ~1.7 here).
Physics runs only after a place (a released cube falls, settles or topples): moving and picking
change nothing else, so most steps cost no physics.
"""

from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np

from .base import check_image_obs, check_jitter
from .block_stacking import (
    BLOCK_NAMES,
    CARRY_Z,
    CUBE_HALF,
    TABLE_HALF,
    TOOL,
    WORKSPACE_HALF,
    BlockStacking,
    block_slice,
    start_state,
    tower_state,
)
from .planar import ACTION_DIRECTIONS
from .suction import Scene

STEP = 0.05
TOGGLE = 9                 # pick (empty-handed) or place (holding) where the tool is
N_ACTIONS = 10
WALL_HALF = 0.02           # more than the start jitter: the lattice column nearest x = 0 lies inside it
GAP_LO = 0.125             # the gap: the divider ends at y = 0.125; the lattice rows 0.15 and 0.20 pass
GAP_CENTRE = np.array([0.0, (GAP_LO + WORKSPACE_HALF) / 2])
BONUS = 2.5

TARGET_XY = (-0.10, -0.10)
START_TOOL = (0.15, -0.15)
START_BLOCKS = ((0.10, -0.10), (0.15, 0.00), (0.05, 0.10))
DEFAULT_GOAL = tuple(tower_state(TARGET_XY).tolist())
DEFAULT_START = tuple(start_state(START_TOOL, START_BLOCKS).tolist())

_DIVIDER_RGBA = (0.35, 0.35, 0.40, 1.0)
_DIVIDER_HEIGHT = 0.06


def in_divider(xy: np.ndarray) -> np.ndarray:
    """(...) booleans: the points (..., 2) inside the divider (the band |x| < WALL_HALF below the gap)."""
    p = np.asarray(xy, np.float64)
    return (np.abs(p[..., 0]) < WALL_HALF) & (p[..., 1] < GAP_LO)


def around_divider(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (...) between 3-D points (..., 3) going around the divider: straight when they are on
    one side (or either is in the gap's column), else through the gap's centre; heights add in quadrature."""
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    straight = np.linalg.norm(a[..., :2] - b[..., :2], axis=-1)
    via = np.linalg.norm(a[..., :2] - GAP_CENTRE, axis=-1) + np.linalg.norm(GAP_CENTRE - b[..., :2], axis=-1)
    one_side = ((a[..., 0] > 0) == (b[..., 0] > 0)) | (np.abs(a[..., 0]) < WALL_HALF) | (np.abs(b[..., 0]) < WALL_HALF)
    horizontal = np.where(one_side, straight, via)
    return np.hypot(horizontal, a[..., 2] - b[..., 2])


class BlockStackingDivider(BlockStacking):
    """Three cubes, a tool that steps 0.05 at a time, a divider with a gap (module docstring).

    Kwargs as ``BlockStacking`` (``goal``: 12 numbers or the target spot x, y; ``start``;
    ``start_jitter`` at most 0.01, so the lattice column nearest the divider stays inside it;
    ``n_substeps``: physics steps after a place; ``render_mode``). No image observations.
    """

    label_instructions = (
        "A grey suction tool is building a tower of three cubes. The goal is drawn as coloured outlines "
        "above the yellow square: red at the bottom, then green, then blue on top. The tool cannot cross the "
        "dark divider in the middle of the table, only the gap at its far end. In which picture is the robot "
        "closer to finishing that tower? More cubes correctly in place (red first, then green on red, then blue "
        "on green) counts most; otherwise prefer the picture where the next cube is held or closer to its place, "
        "going round through the gap.")

    max_episode_steps = 70
    stage_bonus = BONUS

    def __init__(self, goal=DEFAULT_GOAL, start=DEFAULT_START, start_jitter: float = 0.01,
                 n_substeps: int = 80, render_mode: str | None = None, image_obs: bool = False):
        if check_image_obs(image_obs):
            raise ValueError("block_stacking_divider has no image observations")
        check_jitter(start_jitter, at_most=0.01)
        super().__init__(goal, start, start_jitter, n_substeps, render_mode)
        self.action_space = gym.spaces.Discrete(N_ACTIONS)

    def _make_objects(self, scene: Scene) -> None:
        super()._make_objects(scene)
        if scene.visual_only:  # the tool is kinematic: the divider only has to be seen
            half_len = (GAP_LO + TABLE_HALF) / 2
            scene.divider = scene.box((WALL_HALF, half_len, _DIVIDER_HEIGHT / 2), _DIVIDER_RGBA,
                                      (0.0, GAP_LO - half_len, _DIVIDER_HEIGHT / 2), collide=False)

    # -- validation: as block stacking, and nothing inside the divider ------------------------
    @classmethod
    def _validate_goal(cls, value) -> np.ndarray:
        s = super()._validate_goal(value)
        cls._check_clear("goal", s)
        return s

    @classmethod
    def _validate_start(cls, value, jitter: float) -> np.ndarray:
        s = super()._validate_start(value, jitter)
        cls._check_clear("start", s)
        return s

    @staticmethod
    def _check_clear(name: str, s: np.ndarray) -> None:
        if in_divider(s[TOOL]):
            raise ValueError(f"{name}: the tool at {tuple(s[TOOL].tolist())} is inside the divider "
                             f"(|x| < {WALL_HALF}, y < {GAP_LO})")
        for i in range(3):
            xy = s[block_slice(i)][:2]
            if abs(xy[0]) < WALL_HALF + CUBE_HALF and xy[1] < GAP_LO + CUBE_HALF:
                raise ValueError(f"{name}: the {BLOCK_NAMES[i]} cube at {tuple(xy.tolist())} overlaps the divider")

    # -- motion ----------------------------------------------------------------------------
    @staticmethod
    def _segment_blocked(p: np.ndarray, q: np.ndarray) -> bool:
        """Whether the straight move p -> q (along one axis) leaves the workspace or touches the divider."""
        if np.any(np.abs(q) > WORKSPACE_HALF + 1e-9):
            return True
        x0, x1 = sorted((p[0], q[0]))
        y0 = min(p[1], q[1])
        return bool(x0 < WALL_HALF and x1 > -WALL_HALF and y0 < GAP_LO)

    def move(self, xy: np.ndarray, action: int) -> np.ndarray:
        """Where the tool at ``xy`` ends after move ``action`` (0-8): x first, then y; a blocked component
        is cancelled."""
        dx, dy = ACTION_DIRECTIONS[action] * STEP
        p = np.array(xy, np.float64)
        for axis, d in ((0, dx), (1, dy)):
            q = p.copy()
            q[axis] += d
            if d != 0 and not self._segment_blocked(p, q):
                p = q
        return p

    def step(self, action):
        flat = np.asarray(action).reshape(-1)
        if flat.size != 1 or not np.issubdtype(flat.dtype, np.integer) or not 0 <= flat[0] < N_ACTIONS:
            raise ValueError(f"action must be an integer in [0, {N_ACTIONS}), got {action!r}")
        a = int(flat[0])
        if a == TOGGLE:
            primitive = self._pick_or_place(*self._tool)
            if primitive == "place":
                self._settle()  # only a release moves the other bodies
        else:
            self._tool = self.move(self._tool, a)
            if self._held is not None:
                self._sim.set_pose(self._held, (*self._tool, CARRY_Z))
            primitive = "move"
        return self._step_result(primitive)

    def explore_action(self, rng: np.random.Generator) -> int:
        """Uniform over the 10 actions (there is nothing to aim: a pick is where the tool is)."""
        return int(rng.integers(N_ACTIONS))

    # -- task functions: block stacking's, with every distance measured around the divider -----------
    path_distance = staticmethod(around_divider)

    # -- demonstrations ------------------------------------------------------------------------
    def _path(self, start: np.ndarray, target: np.ndarray) -> tuple[list[int], np.ndarray]:
        """The fewest moves from ``start`` to the lattice point nearest ``target`` (breadth-first search),
        and that point."""
        def key(p):
            return tuple(np.round(p, 6))

        end, best = start, np.inf
        came_from = {key(start): None}
        queue = deque([start])
        while queue:
            p = queue.popleft()
            d = np.max(np.abs(p - target))
            if d < best - 1e-9:
                best, end = d, p
            for a in range(9):
                q = self.move(p, a)
                if key(q) not in came_from:
                    came_from[key(q)] = (p, a)
                    queue.append(q)
        actions, p = [], end
        while came_from[key(p)] is not None:
            p, a = came_from[key(p)]
            actions.append(a)
        return actions[::-1], end

    def scripted_demo(self, rng: np.random.Generator | None = None) -> list[int]:
        """The shortest plan from the current state: each cube not yet in place, in order, picked where it
        is and placed on the tower (a held cube that is not next is first put down where it is)."""
        s, g = self._achieved(), self._goal
        k = int(self.placed(s, g))
        tool = s[TOOL].astype(np.float64)
        actions: list[int] = []
        if self._held is not None and self._held != k:
            actions.append(TOGGLE)
        elif self._held == k:
            moves, tool = self._path(tool, g[block_slice(k)][:2])
            actions += moves + [TOGGLE]
            k += 1
        for i in range(k, 3):
            for target in (s[block_slice(i)][:2], g[block_slice(i)][:2]):  # to the cube, then to its place
                moves, tool = self._path(tool, target)
                actions += moves + [TOGGLE]
        return actions

