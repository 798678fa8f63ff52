"""Shared machinery of the 2-D point envs (four rooms, maze): walls, moves, rendering, demos.

The agent is a point. Walls are closed axis-aligned rectangles ``(x0, y0, x1, y1)``; free
space is the arena minus the walls. There are 9 discrete actions, a 3x3 grid of moves:

    index:   0        1        2        3       4       5       6       7       8
    (dx,dy): (-1,-1)  (0,-1)   (1,-1)   (-1,0)  (0,0)   (1,0)   (-1,1)  (0,1)   (1,1)

i.e. ``index = 3 * (dy + 1) + (dx + 1)``, each component times ``step_size``; 4 is the no-op.
A move is axis-separated: first x, then y. A component is cancelled (that coordinate stays
*exactly* as it was) if the straight segment it sweeps touches a wall or leaves the arena, so
a move can never jump a wall however thin, and a diagonal move slides along a wall.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import gymnasium as gym
import numpy as np

from .base import (
    OBS_IMAGE_PX,
    GoalEnv,
    check_image_obs,
    check_jitter,
    check_render_mode,
    check_reset_options,
    discrete_action,
    image_space,
)

#: (dx, dy) of each action index, see the module docstring.
ACTION_DIRECTIONS = np.array([(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], dtype=np.int64)
NOOP_ACTION = 4

BACKGROUND_RGB = (246, 244, 238)
WALL_RGB = (45, 45, 50)
GOAL_RGB = (220, 30, 30)
STATE_RGB = (25, 80, 225)

#: Blank border (px) around the arena in image observations, so the agent's disc is never clipped.
OBS_IMAGE_MARGIN = 5


def action_index(dx: int, dy: int) -> int:
    """The action index of the move direction (dx, dy), each in {-1, 0, 1}."""
    if dx not in (-1, 0, 1) or dy not in (-1, 0, 1):
        raise ValueError(f"dx, dy must be in {{-1, 0, 1}}, got ({dx}, {dy})")
    return 3 * (dy + 1) + (dx + 1)


class PlanarWallEnv(GoalEnv):
    """A point moving on a 2-D map with rectangular walls. Subclasses give the layout and oracle."""

    label_instructions = ("The blue dot is the agent, the red disc is the goal, dark lines are walls. "
                          "In which picture is the blue dot closer to the goal, walking around the walls "
                          "(through the openings), not through them?")

    step_size: float = 0.05
    success_radius: float = 0.05

    def __init__(self, *, bounds: tuple[float, float, float, float], walls: Sequence[Sequence[float]],
                 goal, start, start_jitter: float, render_mode: str | None, bucket_size: float,
                 image_obs: bool = False):
        self.image_obs = check_image_obs(image_obs)
        self.bounds = tuple(float(b) for b in bounds)  # (x_lo, y_lo, x_hi, y_hi)
        self.walls = np.asarray(walls, dtype=np.float64).reshape(-1, 4)
        self._build_buckets(bucket_size)
        self.render_mode = check_render_mode(render_mode)
        self._goal = self._validate_point("goal", goal)
        self.start = self._validate_point("start", start)
        start_jitter = check_jitter(start_jitter)
        if start_jitter > 0 and not self._box_free(self.start, start_jitter):
            raise ValueError(f"start_jitter={start_jitter} lets the start {tuple(self.start)} land in a wall "
                             "or outside the arena; use a smaller jitter or move the start")
        self.start_jitter = start_jitter

        lo = np.array(self.bounds[:2], dtype=np.float32)
        hi = np.array(self.bounds[2:], dtype=np.float32)
        box = gym.spaces.Box(lo, hi, dtype=np.float32)
        if self.image_obs:
            box = image_space()
        self.observation_space = gym.spaces.Dict(
            {"observation": box, "achieved_goal": box, "desired_goal": box})
        self.action_space = gym.spaces.Discrete(9)
        self._dirs = [(int(dx), int(dy)) for dx, dy in ACTION_DIRECTIONS]
        self._x, self._y = float(self.start[0]), float(self.start[1])
        self._render_cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, float]] = {}

    # -- validation -----------------------------------------------------------------
    def _validate_point(self, name: str, value) -> np.ndarray:
        try:
            p = np.asarray(value, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be 2 finite numbers, got {value!r}") from None
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise ValueError(f"{name} must be 2 finite numbers, got {value!r}")
        x_lo, y_lo, x_hi, y_hi = self.bounds
        if not (x_lo <= p[0] <= x_hi and y_lo <= p[1] <= y_hi):
            raise ValueError(f"{name}={tuple(p.tolist())} is outside the arena "
                             f"[{x_lo}, {x_hi}] x [{y_lo}, {y_hi}]")
        if not self.free_space_mask(p):
            raise ValueError(f"{name}={tuple(p.tolist())} lies inside a wall")
        return p

    def _box_free(self, centre: np.ndarray, half: float) -> bool:
        x0, y0, x1, y1 = centre[0] - half, centre[1] - half, centre[0] + half, centre[1] + half
        bx0, by0, bx1, by1 = self.bounds
        if x0 < bx0 or y0 < by0 or x1 > bx1 or y1 > by1:
            return False
        w = self.walls
        hit = (w[:, 0] <= x1) & (w[:, 2] >= x0) & (w[:, 1] <= y1) & (w[:, 3] >= y0)
        return not bool(hit.any())

    # -- collision ------------------------------------------------------------------
    def _build_buckets(self, size: float) -> None:
        x_lo, y_lo, x_hi, y_hi = self.bounds
        self._bsize = float(size)
        self._nbx = max(1, math.ceil((x_hi - x_lo) / size))
        self._nby = max(1, math.ceil((y_hi - y_lo) / size))
        self._buckets: list[list[list[tuple[float, float, float, float]]]] = [
            [[] for _ in range(self._nbx)] for _ in range(self._nby)]
        for x0, y0, x1, y1 in self.walls.tolist():
            for iy in range(self._bix(y0, y_lo, self._nby), self._bix(y1, y_lo, self._nby) + 1):
                for ix in range(self._bix(x0, x_lo, self._nbx), self._bix(x1, x_lo, self._nbx) + 1):
                    self._buckets[iy][ix].append((x0, y0, x1, y1))

    def _bix(self, v: float, lo: float, n: int) -> int:
        return min(n - 1, max(0, math.floor((v - lo) / self._bsize)))

    def _blocked_x(self, x0: float, x1: float, y: float) -> bool:
        x_lo, y_lo, x_hi, _ = self.bounds
        if x1 < x_lo or x1 > x_hi:
            return True
        a, b = (x0, x1) if x0 <= x1 else (x1, x0)
        row = self._buckets[self._bix(y, y_lo, self._nby)]
        for ix in range(self._bix(a, x_lo, self._nbx), self._bix(b, x_lo, self._nbx) + 1):
            for rx0, ry0, rx1, ry1 in row[ix]:
                if ry0 <= y <= ry1 and a <= rx1 and b >= rx0:
                    return True
        return False

    def _blocked_y(self, y0: float, y1: float, x: float) -> bool:
        x_lo, y_lo, _, y_hi = self.bounds
        if y1 < y_lo or y1 > y_hi:
            return True
        a, b = (y0, y1) if y0 <= y1 else (y1, y0)
        ix = self._bix(x, x_lo, self._nbx)
        for iy in range(self._bix(a, y_lo, self._nby), self._bix(b, y_lo, self._nby) + 1):
            for rx0, ry0, rx1, ry1 in self._buckets[iy][ix]:
                if rx0 <= x <= rx1 and a <= ry1 and b >= ry0:
                    return True
        return False

    def move(self, x: float, y: float, action: int) -> tuple[float, float]:
        """Where ``action`` takes the point (x, y): axis-separated, blocked components cancelled."""
        dx, dy = self._dirs[action]
        if dx:
            nx = x + dx * self.step_size
            if not self._blocked_x(x, nx, y):
                x = nx
        if dy:
            ny = y + dy * self.step_size
            if not self._blocked_y(y, ny, x):
                y = ny
        return x, y

    def free_space_mask(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        x, y = p[..., 0, None], p[..., 1, None]
        w = self.walls
        in_wall = ((w[:, 0] <= x) & (x <= w[:, 2]) & (w[:, 1] <= y) & (y <= w[:, 3])).any(axis=-1)
        x_lo, y_lo, x_hi, y_hi = self.bounds
        inside = (x_lo <= p[..., 0]) & (p[..., 0] <= x_hi) & (y_lo <= p[..., 1]) & (p[..., 1] <= y_hi)
        return inside & ~in_wall

    # -- gymnasium API ----------------------------------------------------------------
    def _achieved(self) -> np.ndarray:
        return np.array((self._x, self._y), dtype=np.float64)

    def _info(self, success: bool) -> dict:
        info = {"is_success": success}
        if self.image_obs:  # the true state, for evaluation and debugging only (never for learning)
            info["state"] = np.array((self._x, self._y), dtype=np.float32)
        return info

    def _success_xy(self, x: float, y: float) -> bool:
        if math.hypot(x - self._goal[0], y - self._goal[1]) >= self.success_radius:
            return False
        return bool(self._same_side(np.array((x, y)), self._goal))

    def _same_side(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Whether no wall separates nearby points (subclasses refine; used by ``is_success``)."""
        return np.ones(np.broadcast_shapes(np.shape(achieved), np.shape(goal))[:-1], dtype=bool)

    def _success_region_px(self, size: int, goal: np.ndarray) -> np.ndarray | None:
        """Optional (size, size) bool mask of the pixels on the goal's side of the walls."""
        return None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset to the (jittered) start. ``options`` may set ``goal`` and/or ``start`` for this
        and later episodes (validated like the constructor kwargs)."""
        super().reset(seed=seed)
        options = check_reset_options(options)
        if options:
            if "goal" in options:
                self._goal = self._validate_point("goal", options["goal"])
            if "start" in options:
                start = self._validate_point("start", options["start"])
                if self.start_jitter > 0 and not self._box_free(start, self.start_jitter):
                    raise ValueError(f"start={tuple(start)} with start_jitter={self.start_jitter} can land in a wall")
                self.start = start
        x, y = float(self.start[0]), float(self.start[1])
        if self.start_jitter > 0:
            jx, jy = self.np_random.uniform(-self.start_jitter, self.start_jitter, size=2)
            x, y = x + float(jx), y + float(jy)
        self._x, self._y = x, y
        return self._obs(), self._info(self._success_xy(x, y))

    def step(self, action):
        a = discrete_action(action, int(self.action_space.n))
        self._x, self._y = self.move(self._x, self._y, a)
        success = self._success_xy(self._x, self._y)
        return self._obs(), float(success), False, False, self._info(success)

    # -- batched task functions ----------------------------------------------------------
    def is_success(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """L2 < ``success_radius`` and no wall between (a state behind a thin wall is not there)."""
        a, g = self.as_state(achieved), self.as_state(goal)
        return (np.linalg.norm(a - g, axis=-1) < self.success_radius) & self._same_side(a, g)

    def heatmap_grid(self, n: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x_lo, y_lo, x_hi, y_hi = self.bounds
        xs = x_lo + (np.arange(n) + 0.5) * (x_hi - x_lo) / n
        ys = y_lo + (np.arange(n) + 0.5) * (y_hi - y_lo) / n
        gx, gy = np.meshgrid(xs, ys)
        return xs, ys, np.stack([gx.ravel(), gy.ravel()], axis=-1)

    # -- scripted demonstrations -------------------------------------------------------
    def scripted_demo(self, rng: np.random.Generator, noise: float = 0.1,
                      max_steps: int | None = None) -> list[int]:
        """Greedy descent of ``oracle_distance`` from the current state until success.

        Each step takes the action whose (wall-blocked) result has the smallest oracle distance;
        with probability ``noise`` a random action instead (a perturbation). If a noisy demo
        misses the step budget (default ``max_episode_steps``) a noise-free one is returned.
        Raises RuntimeError if even that fails (a bug in the layout or the oracle).
        """
        goal = self._goal

        def attempt(eps: float, budget: int) -> tuple[list[int], bool]:
            x, y = self._x, self._y
            actions: list[int] = []
            d_now = float(self.oracle_distance(np.array([x, y]), goal))
            while not self._success_xy(x, y) and len(actions) < budget:
                cands = [self.move(x, y, a) for a in range(9)]
                d = self.oracle_distance(np.array(cands), goal)
                a = int(np.argmin(d))
                if eps > 0 and rng.random() < eps or d[a] >= d_now:
                    moving = [i for i, c in enumerate(cands) if c != (x, y)]
                    a = int(moving[rng.integers(len(moving))])
                actions.append(a)
                x, y = cands[a]
                d_now = float(d[a])
            return actions, self._success_xy(x, y)

        return self._demo_or_noise_free(attempt, noise, max_steps)

    # -- rendering ----------------------------------------------------------------------
    def _to_px(self, scale: float, x: float, y: float, margin: int = 0) -> tuple[float, float]:
        x_lo, _, _, y_hi = self.bounds
        return (x - x_lo) * scale + margin, (y_hi - y) * scale + margin

    def _background(self, size: int, margin: int = 0) -> tuple[np.ndarray, np.ndarray, float]:
        """The map without agent or goal, the wall mask and the px-per-unit scale (cached per size,
        margin). ``margin`` px of blank border are left around the arena."""
        cached = self._render_cache.get((size, margin))
        if cached is not None:
            return cached
        x_lo, y_lo, x_hi, y_hi = self.bounds
        scale = (size - 2 * margin) / max(x_hi - x_lo, y_hi - y_lo)
        img = np.empty((size, size, 3), dtype=np.uint8)
        img[:] = BACKGROUND_RGB
        frame = max(1, round(size / 128))
        wall_mask = np.zeros((size, size), dtype=np.uint8)
        for x0, y0, x1, y1 in self.walls.tolist():
            u0, v1 = self._to_px(scale, x0, y0, margin)
            u1, v0 = self._to_px(scale, x1, y1, margin)
            # at least 2 px thick so thin walls stay visible
            cu, cv = (u0 + u1) / 2, (v0 + v1) / 2
            hu, hv = max((u1 - u0) / 2, 1.0), max((v1 - v0) / 2, 1.0)
            p0 = (math.floor(cu - hu), math.floor(cv - hv))
            p1 = (math.ceil(cu + hu) - 1, math.ceil(cv + hv) - 1)
            cv2.rectangle(wall_mask, p0, p1, 255, -1)
        # arena border
        w_px = round((x_hi - x_lo) * scale)
        h_px = round((y_hi - y_lo) * scale)
        cv2.rectangle(wall_mask, (margin, margin), (margin + w_px - 1, margin + h_px - 1), 255, frame)
        mask = wall_mask > 0
        img[mask] = WALL_RGB
        img.flags.writeable = False  # shared by every render: copy before drawing on it
        self._render_cache[(size, margin)] = (img, mask, scale)
        return img, mask, scale

    def render_state(self, achieved: np.ndarray, goal: np.ndarray, size: int = 128) -> np.ndarray:
        """One state (blue disc) and the goal (red disc of the success radius) on the map.

        ``achieved`` and ``goal`` are states, or (with ``image_obs``) image observations, read
        back with ``state_of``."""
        bg, wall_mask, scale = self._background(int(size))
        img = bg.copy()
        a = self.as_state(achieved).reshape(-1)
        g = self.as_state(goal).reshape(-1)
        shift = 4
        k = 1 << shift
        gu, gv = self._to_px(scale, g[0], g[1])
        g_px = (round(gu * k), round(gv * k))
        r_success = self.success_radius * scale
        if r_success <= 8.0:
            cv2.circle(img, g_px, round(max(3.0, r_success) * k), GOAL_RGB, -1, cv2.LINE_AA, shift)
        else:
            # a large success region: translucent disc, clipped to the goal's side of the walls,
            # with a solid core at the goal itself
            disc = np.zeros((size, size), dtype=np.uint8)
            cv2.circle(disc, g_px, round(r_success * k), 255, -1, cv2.LINE_8, shift)
            m = (disc > 0) & ~wall_mask
            region = self._success_region_px(size, g)
            if region is not None:
                m &= region
            img[m] = (img[m] * 0.65 + np.array(GOAL_RGB) * 0.35).astype(np.uint8)
            cv2.circle(img, g_px, round(max(3.0, size / 40) * k), GOAL_RGB, -1, cv2.LINE_AA, shift)
        au, av = self._to_px(scale, a[0], a[1])
        r_state = max(3.0, size / 36)
        cv2.circle(img, (round(au * k), round(av * k)), round(r_state * k), STATE_RGB, -1,
                   cv2.LINE_AA, shift)
        return img

    # -- image observations (``image_obs=True``) ----------------------------------------------
    #
    # ``observation``, ``achieved_goal`` and ``desired_goal`` are (64, 64, 3) uint8 pictures of the
    # map with the agent's blue disc and *no goal marker*; the goal image is the goal state drawn
    # the same way, so states and goals live in one image space (a breadcrumb is a visited image).
    # The learner, the selector and the rollout see only these images. The task functions
    # (``oracle_distance``, ``is_success``, ``render_state``) accept images as well as states: they
    # read the agent's position back from the picture (``state_of``), the way a person looking at
    # it would, so evaluation and synthetic labels work on images in any process. The exact state
    # is also in ``info["state"]``.

    def render_observation(self, state, size: int = OBS_IMAGE_PX) -> np.ndarray:
        """A (size, size, 3) uint8 image of the map with the agent's disc at ``state`` (x, y), no goal."""
        bg, _, scale = self._background(int(size), OBS_IMAGE_MARGIN)
        img = bg.copy()
        s = np.asarray(state, dtype=np.float64).reshape(-1)
        k = 1 << 4
        u, v = self._to_px(scale, s[0], s[1], OBS_IMAGE_MARGIN)
        cv2.circle(img, (round(u * k), round(v * k)), round(self._obs_radius_px(size) * k), STATE_RGB, -1,
                   cv2.LINE_AA, 4)
        return img

    def render_observations(self, states: np.ndarray, size: int = OBS_IMAGE_PX) -> np.ndarray:
        """``render_observation`` of a batch of states (..., 2): images (..., size, size, 3)."""
        s = np.asarray(states, dtype=np.float64)
        flat = s.reshape(-1, 2)
        out = np.stack([self.render_observation(p, size) for p in flat]) if len(flat) else \
            np.zeros((0, size, size, 3), np.uint8)
        return out.reshape(*s.shape[:-1], size, size, 3)

    @staticmethod
    def _obs_radius_px(size: int) -> float:
        return max(3.0, size / 36)

    def state_of(self, images: np.ndarray) -> np.ndarray:
        """The agent position (..., 2) shown in image observations (..., H, W, 3).

        Each pixel's share of the agent colour is measured against the known empty map
        (``alpha`` in [0, 1], anti-aliased edges included) and the position is the
        alpha-weighted centroid; accurate to ~1e-3 (a twentieth of a pixel; tested).
        Raises ValueError for an image with no agent in it.
        """
        imgs = np.asarray(images)
        size = imgs.shape[-2]
        bg, _, scale = self._background(size, OBS_IMAGE_MARGIN)
        bg = bg.astype(np.float32)
        direction = np.asarray(STATE_RGB, np.float32) - bg  # (H, W, 3)
        norm2 = (direction * direction).sum(-1)
        flat = imgs.reshape(-1, size, size, 3)
        out = np.empty((len(flat), 2), np.float64)
        cols = np.arange(size, dtype=np.float64)
        for start in range(0, len(flat), 256):
            chunk = flat[start:start + 256].astype(np.float32) - bg
            alpha = np.clip((chunk * direction).sum(-1) / norm2, 0.0, 1.0)
            alpha[alpha < 0.02] = 0.0  # uint8 rounding noise
            mass = alpha.sum((1, 2))
            if np.any(mass < 1.0):
                raise ValueError("state_of: an image without the agent in it (not an image observation?)")
            u = (alpha.sum(1) * cols).sum(-1) / mass
            v = (alpha.sum(2) * cols).sum(-1) / mass
            x_lo, _, _, y_hi = self.bounds
            out[start:start + len(chunk), 0] = (u - OBS_IMAGE_MARGIN) / scale + x_lo
            out[start:start + len(chunk), 1] = y_hi - (v - OBS_IMAGE_MARGIN) / scale
        return out.reshape(*imgs.shape[:-3], 2)
