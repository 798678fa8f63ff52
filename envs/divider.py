"""A stepping suction tool and a divider with a gap: what makes a suction env separate guided exploration
from unguided (``block_stacking_divider``, ``bandu_divider``).

The suction envs (``envs/suction.py``) teleport the tool to any table point in one primitive, so random
primitives and hindsight relabelling teach single-object moves that compose into the goal. Mixed in
front of a ``SuctionEnv`` subclass, ``DividerTool`` gives the task the structure under which unguided
exploration fails in four rooms, a long horizon through a bottleneck:

* the tool moves ``step_size`` per step (9 moves, the 3x3 grid of ``envs/planar.py``) and picks or
  places where it is (action 9, ``TOGGLE``): a pick takes the highest object under it, a place lowers
  the held object onto whatever is under it, as in ``envs/suction.py``;
* a divider along x = 0 (``Divider``) that the tool cannot cross, except through a gap at the back
  (y > ``gap_lo``). The objects start on the right and the goal is on the left, so each object goes up
  to the gap and back down, and the tool goes back for the next.

A move is axis-separated (x, then y); a component is cancelled (the coordinate stays exactly as it
was) if its segment touches the divider or leaves the workspace, so the tool stays on the lattice of
its (jittered) start, on which the objects and the goal lie. The staged oracle measures its distances
around the divider (``Divider.around``). Physics runs only after a place (a released object falls,
settles or topples): moving and picking change nothing else, so most steps cost no physics.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from .base import check_jitter, discrete_action
from .planar import ACTION_DIRECTIONS
from .suction import TABLE_HALF, Scene, SuctionEnv

TOGGLE = 9                 # pick (empty-handed) or place (holding) where the tool is
N_ACTIONS = 10

_DIVIDER_RGBA = (0.35, 0.35, 0.40, 1.0)
_DIVIDER_HEIGHT = 0.06


@dataclass(frozen=True)
class Divider:
    """The band |x| < ``wall_half`` below y = ``gap_lo``, in a square workspace of half-side ``workspace_half``."""

    wall_half: float
    gap_lo: float
    workspace_half: float

    @property
    def gap_centre(self) -> np.ndarray:
        return np.array([0.0, (self.gap_lo + self.workspace_half) / 2])

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """(...) booleans: the points (..., 2) inside the divider."""
        p = np.asarray(xy, np.float64)
        return (np.abs(p[..., 0]) < self.wall_half) & (p[..., 1] < self.gap_lo)

    def around(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Distance (...) between 3-D points (..., 3) going around the divider: straight when they are on
        one side (or either is in the gap's column), else through the gap's centre (as four rooms goes
        through its doors); heights add in quadrature."""
        a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
        gap = self.gap_centre
        straight = np.linalg.norm(a[..., :2] - b[..., :2], axis=-1)
        via = np.linalg.norm(a[..., :2] - gap, axis=-1) + np.linalg.norm(gap - b[..., :2], axis=-1)
        one_side = (((a[..., 0] > 0) == (b[..., 0] > 0)) | (np.abs(a[..., 0]) < self.wall_half)
                    | (np.abs(b[..., 0]) < self.wall_half))
        return np.hypot(np.where(one_side, straight, via), a[..., 2] - b[..., 2])

    def blocks(self, p: np.ndarray, q: np.ndarray) -> bool:
        """Whether the straight move p -> q (along one axis) leaves the workspace or touches the divider."""
        if np.any(np.abs(q) > self.workspace_half + 1e-9):
            return True
        x0, x1 = sorted((p[0], q[0]))
        return bool(x0 < self.wall_half and x1 > -self.wall_half and min(p[1], q[1]) < self.gap_lo)

    def overlaps(self, xy: np.ndarray, half: tuple[float, float]) -> bool:
        """Whether a footprint of half-extents ``half`` centred at ``xy`` overlaps the divider."""
        return bool(abs(xy[0]) < self.wall_half + half[0] and xy[1] < self.gap_lo + half[1])


class DividerTool(SuctionEnv):
    """The stepping tool and the divider, mixed in front of a ``SuctionEnv`` subclass (module docstring):
    ``class BanduDivider(DividerTool, Bandu)``.

    The subclass sets ``divider`` and ``step_size``; its ``__init__`` passes its default goal and start here.
    """

    divider: Divider
    step_size: float

    def __init__(self, goal, start, start_jitter: float = 0.01, n_substeps: int = 80,
                 render_mode: str | None = None):
        # at most 0.01: the lattice column nearest the divider stays inside it
        check_jitter(start_jitter, at_most=0.01)
        super().__init__(goal, start, start_jitter, n_substeps, render_mode)
        self.action_space = gym.spaces.Discrete(N_ACTIONS)

    def _make_objects(self, scene: Scene) -> None:
        super()._make_objects(scene)
        if scene.visual_only:  # the tool is kinematic: the divider only has to be seen
            half_len = (self.divider.gap_lo + TABLE_HALF) / 2
            scene.divider = scene.box((self.divider.wall_half, half_len, _DIVIDER_HEIGHT / 2), _DIVIDER_RGBA,
                                      (0.0, self.divider.gap_lo - half_len, _DIVIDER_HEIGHT / 2), collide=False)

    # -- validation: as the base env, and nothing inside the divider -------------------------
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

    @classmethod
    def _check_clear(cls, name: str, s: np.ndarray) -> None:
        d = cls.divider
        if d.contains(s[:2]):
            raise ValueError(f"{name}: the tool at {tuple(s[:2].tolist())} is inside the divider "
                             f"(|x| < {d.wall_half}, y < {d.gap_lo})")
        for i, spec in enumerate(cls.OBJECTS):
            xy = s[cls.object_slice(i)][:2]
            if d.overlaps(xy, spec.half):
                raise ValueError(f"{name}: {spec.name} at {tuple(xy.tolist())} overlaps the divider")

    # -- motion ----------------------------------------------------------------------------
    def move(self, xy: np.ndarray, action: int) -> np.ndarray:
        """Where the tool at ``xy`` ends after move ``action`` (0-8): x first, then y; a blocked component
        is cancelled."""
        dx, dy = ACTION_DIRECTIONS[action] * self.step_size
        p = np.array(xy, np.float64)
        for axis, d in ((0, dx), (1, dy)):
            q = p.copy()
            q[axis] += d
            if d != 0 and not self.divider.blocks(p, q):
                p = q
        return p

    def step(self, action):
        a = discrete_action(action, N_ACTIONS)
        if a == TOGGLE:
            primitive = self._pick_or_place(*self._tool)
            if primitive == "place":
                self._settle()  # only a release moves the other bodies
        else:
            self._tool = self.move(self._tool, a)
            if self._held is not None:
                self._sim.set_pose(self._held, (*self._tool, self.carry_z))
            primitive = "move"
        return self._step_result(primitive)

    def explore_action(self, rng: np.random.Generator) -> int:
        """Uniform over the 10 actions (there is nothing to aim: a pick is where the tool is)."""
        return int(rng.integers(N_ACTIONS))

    # -- task functions: the base env's, with every distance measured around the divider ----------
    def path_distance(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        return self.divider.around(p, q)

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
        """The shortest plan from the current state: each object not yet in place, in order, picked where it
        is and placed at its goal (a held object that is not next is first put down where it is)."""
        s, g = self._achieved(), self._goal
        k = int(self.placed(s, g))
        where = self.object_slice
        tool = s[:2].astype(np.float64)
        held = self._held
        actions: list[int] = []
        if held is not None and held != k:
            actions.append(TOGGLE)
        elif held == k:
            moves, tool = self._path(tool, g[where(k)][:2])
            actions += moves + [TOGGLE]
            k += 1
        for i in range(k, len(self.OBJECTS)):
            for target in (s[where(i)][:2], g[where(i)][:2]):  # to the object, then to its place
                moves, tool = self._path(tool, target)
                actions += moves + [TOGGLE]
        return actions
