"""Pusher with two walls (paper, Appendix A): a finger pushes a puck around two walls, in MuJoCo.

Top view of the table (y up, metres; one character is 0.02 across and 0.04 up; the arena is the
inside of the border walls)::

     y=+0.20 +-------------------------------+
             |                    B          |    A: wall at x = -0.10, y in [-0.20, +0.04]
             |                    B          |    B: wall at x = +0.10, y in [-0.04, +0.20]
             |          1         B    G     |       (both 0.03 thick: half-thickness 0.015)
             |                    B          |    1: W1 = (-0.10, +0.11), 2: W2 = (+0.10, -0.11),
             |          A         B          |       the oracle's waypoints just past each
             |          A         B          |       wall's free end
             |          A                    |    P: puck start, f: finger start, G: puck goal
             |     P    A         2          |
             |          A                    |
             |  f       A                    |
     y=-0.20 +-------------------------------+
          x=-0.30     x=-0.10   x=+0.10    x=+0.30

The puck P (radius 0.04) starts at (-0.20, -0.10) in the left chamber with the finger f
(radius 0.015) at (-0.25, -0.17) below-left of it; the puck's goal G is (+0.20, +0.10) in the
right chamber. The puck has to go up past A's free end, down the middle corridor, under B's free
end and up to G: an S-shaped path that no straight push follows (as in the paper's figure).

Physics. The finger and the puck each move on two slide joints (x, y) at a fixed height, so the
model is planar. The finger is driven by two position actuators; an action sets their targets to
the finger's current position plus the move, and ``n_substeps`` physics steps follow (0.004 s
each, 0.04 s per env step). The puck has joint damping (table friction), so it stops soon after
it is no longer pushed. Finger, puck and walls really collide (sphere collision geoms at one
height, so they behave as discs; the cylinders one sees are visual only): the puck cannot pass a
wall, and only the finger moves it. Observations are rounded to 1e-4 m so that a settled state
reads exactly the same from step to step (the rollout's "unchanged" test needs that).

Actions: 9, the 3x3 grid of finger moves of ``step_size`` = 0.02 per axis, ``index = 3 * (dy + 1)
+ (dx + 1)`` as in :mod:`envs.planar` (4 is the no-op). T = 150.

Goal space. ``observation``, ``achieved_goal`` and ``desired_goal`` are all the full state
``(finger x, finger y, puck x, puck y)`` (float32, (4,)), so hindsight relabelling, breadcrumbs
and the goal selector all work on one space, the space of states. The default goal's finger part
is (+0.20, +0.035), just below the puck's goal, where the finger ends after pushing it up there.
``is_success`` and ``oracle_distance`` look only at the puck part of the goal:

* success: |puck - goal puck| < ``success_radius`` = 0.03;
* oracle: the puck's path to the goal puck through the waypoints (left of A: |p - W1| + |W1 - W2|
  + |W2 - g|; between A and B: |p - W2| + |W2 - g|; right of B: |p - g|) plus
  max(|puck - finger|, 0.05): the paper's shaping, which also asks the finger to stay at the puck.

Because success ignores the finger, reaching a *breadcrumb* by the env's success test would count
a state whose puck has not moved as reached at once; the env's preset (``fewhug/config.py``) sets
``exploration.reach_epsilon`` so that a breadcrumb is reached by L2 in the full state instead.

Rendering. ``render_state`` draws a state and the goal with MuJoCo's offscreen renderer from an
orthographic top camera (shadows off, ``offsamples=0``): table, walls (dark), puck (blue),
finger (orange) and the puck's goal as a translucent red disc the size of the puck. The backend
is ``MUJOCO_GL`` (set before mujoco is imported if unset: ``egl`` where libEGL is found, else
``osmesa`` where libOSMesa is, else ``disable``); if the backend does not load or no GL context
can be made, the same picture is drawn with OpenCV instead, with one warning
(``render_backend="cv2"`` forces that, ``"mujoco"`` makes it an error).
Renderers are created lazily, one per image size and thread, and reused. The backend choice and
the renderer cache live in :mod:`envs.mujoco_render`, shared with the kitchen env.
"""

from __future__ import annotations

import copy
import math
import warnings

import cv2
import gymnasium as gym
import numpy as np

from .base import GoalEnv, check_jitter, check_positive_int, check_render_mode, check_reset_options, discrete_action
from .mujoco_render import RendererCache, mujoco
from .planar import ACTION_DIRECTIONS, NOOP_ACTION

# -- geometry (metres) -------------------------------------------------------------------------
ARENA_X, ARENA_Y = 0.30, 0.20          # inner half-extents of the arena (inside the border walls)
BORDER_HALF = 0.02                     # half-thickness of the border walls
WALL_HALF = 0.015                      # half-thickness of the two walls
#: the two walls as (x centre, y low, y high)
WALL_A = (-0.10, -ARENA_Y, 0.04)
WALL_B = (0.10, -0.04, ARENA_Y)
PUCK_RADIUS = 0.04
FINGER_RADIUS = 0.015
HEIGHT = 0.03                          # z of the finger's and puck's centres (walls are 0.06 tall)

#: oracle waypoints of the puck's path, just past each wall's free end
WAYPOINT_A = np.array([-0.10, 0.11])
WAYPOINT_B = np.array([0.10, -0.11])

DEFAULT_START = (-0.25, -0.17, -0.20, -0.10)   # finger xy, puck xy
DEFAULT_GOAL = (0.20, 0.035, 0.20, 0.10)

TIMESTEP = 0.004


def _mjcf() -> str:
    """The model: table, border, walls A and B, finger and puck, the goal marker, a top camera."""
    wt = 0.03  # wall half-height
    ax, a0, a1 = WALL_A
    bx, b0, b1 = WALL_B
    bw = ARENA_X + 2 * BORDER_HALF
    return f"""
<mujoco model="pusher_walls">
  <compiler angle="radian"/>
  <option timestep="{TIMESTEP}" gravity="0 0 0" integrator="implicitfast"/>
  <visual>
    <global offwidth="512" offheight="512"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.55 0.55 0.55" diffuse="0.45 0.45 0.45" specular="0 0 0"/>
  </visual>
  <default>
    <geom friction="0.2 0.005 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001"/>
    <default class="wall"><geom type="box" rgba="0.2 0.2 0.23 1"/></default>
    <default class="visual"><geom contype="0" conaffinity="0" group="0" mass="0"/></default>
    <default class="collide"><geom group="3" rgba="0 0 0 0"/></default>
  </default>
  <worldbody>
    <camera name="top" pos="0 0 1" xyaxes="1 0 0 0 1 0" projection="orthographic" fovy="{2 * bw:.4f}"/>
    <geom name="table" class="visual" type="box" pos="0 0 -0.005" size="{bw} {bw} 0.005"
          rgba="0.93 0.91 0.86 1"/>
    <geom name="border_w" class="wall" pos="{-ARENA_X - BORDER_HALF} 0 {wt}"
          size="{BORDER_HALF} {ARENA_Y + 2 * BORDER_HALF} {wt}"/>
    <geom name="border_e" class="wall" pos="{ARENA_X + BORDER_HALF} 0 {wt}"
          size="{BORDER_HALF} {ARENA_Y + 2 * BORDER_HALF} {wt}"/>
    <geom name="border_s" class="wall" pos="0 {-ARENA_Y - BORDER_HALF} {wt}"
          size="{ARENA_X + 2 * BORDER_HALF} {BORDER_HALF} {wt}"/>
    <geom name="border_n" class="wall" pos="0 {ARENA_Y + BORDER_HALF} {wt}"
          size="{ARENA_X + 2 * BORDER_HALF} {BORDER_HALF} {wt}"/>
    <geom name="wall_a" class="wall" pos="{ax} {(a0 + a1) / 2} {wt}" size="{WALL_HALF} {(a1 - a0) / 2} {wt}"/>
    <geom name="wall_b" class="wall" pos="{bx} {(b0 + b1) / 2} {wt}" size="{WALL_HALF} {(b1 - b0) / 2} {wt}"/>
    <site name="goal" type="cylinder" pos="0 0 0.001" size="{PUCK_RADIUS} 0.0005" rgba="0.9 0.08 0.08 0.6"/>
    <body name="finger" pos="0 0 {HEIGHT}">
      <joint name="finger_x" type="slide" axis="1 0 0"/>
      <joint name="finger_y" type="slide" axis="0 1 0"/>
      <geom name="finger" class="collide" type="sphere" size="{FINGER_RADIUS}" mass="0.2"/>
      <geom name="finger_visual" class="visual" type="cylinder" size="{FINGER_RADIUS} 0.03"
            pos="0 0 0.01" rgba="0.95 0.55 0.05 1"/>
    </body>
    <body name="puck" pos="0 0 {HEIGHT}">
      <joint name="puck_x" type="slide" axis="1 0 0" damping="6"/>
      <joint name="puck_y" type="slide" axis="0 1 0" damping="6"/>
      <geom name="puck" class="collide" type="sphere" size="{PUCK_RADIUS}" mass="0.1"/>
      <geom name="puck_visual" class="visual" type="cylinder" size="{PUCK_RADIUS} 0.015"
            rgba="0.1 0.3 0.9 1"/>
    </body>
  </worldbody>
  <actuator>
    <position name="finger_x" joint="finger_x" kp="2000" kv="40" ctrlrange="{-ARENA_X} {ARENA_X}"
              forcerange="-15 15"/>
    <position name="finger_y" joint="finger_y" kp="2000" kv="40" ctrlrange="{-ARENA_Y} {ARENA_Y}"
              forcerange="-15 15"/>
  </actuator>
</mujoco>
"""


# colours of the cv2 fallback drawing (RGB)
_TABLE_RGB = (237, 232, 219)
_WALL_RGB = (51, 51, 59)
_PUCK_RGB = (25, 76, 230)
_FINGER_RGB = (242, 140, 13)
_GOAL_RGB = (230, 20, 20)


class PusherWalls(GoalEnv):
    """Push the puck around two walls to its goal. Kwargs: ``goal``, ``start`` (4 numbers each:
    finger xy, puck xy), ``start_jitter``, ``n_substeps``, ``render_mode``, ``render_backend``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}
    label_instructions = ("The blue disc is the puck, the orange dot is the finger that pushes it, "
                          "dark bars are walls, the red disc is where the puck must go. In which picture "
                          "is the puck closer to the red disc, counting the way around the walls (the "
                          "puck cannot pass through them), with the finger close enough to keep pushing?")

    max_episode_steps = 150
    goal_dim = 4
    success_radius = 0.03
    step_size = 0.02

    def __init__(self, goal=DEFAULT_GOAL, start=DEFAULT_START, start_jitter: float = 0.01,
                 n_substeps: int = 10, render_mode: str | None = None, render_backend: str = "auto"):
        if render_backend not in ("auto", "mujoco", "cv2"):
            raise ValueError(f"render_backend must be 'auto', 'mujoco' or 'cv2', got {render_backend!r}")
        self.render_mode = check_render_mode(render_mode)
        self.render_backend = render_backend
        self.n_substeps = check_positive_int("n_substeps", n_substeps)
        self.start_jitter = start_jitter = check_jitter(start_jitter, at_most=0.02)
        self._goal = self._validate_state("goal", goal)
        self.start = self._validate_state("start", start, clearance=start_jitter)

        self.model = mujoco.MjModel.from_xml_string(_mjcf())
        self.data = mujoco.MjData(self.model)
        self._goal_site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "goal")
        self._camera = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, "top")
        self._finger_lo = np.array([-ARENA_X + FINGER_RADIUS, -ARENA_Y + FINGER_RADIUS])
        self._finger_hi = -self._finger_lo
        self._moves = ACTION_DIRECTIONS.astype(np.float64) * self.step_size

        lo = np.array([-ARENA_X, -ARENA_Y] * 2, dtype=np.float32)
        box = gym.spaces.Box(lo, -lo, dtype=np.float32)
        self.observation_space = gym.spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        self.action_space = gym.spaces.Discrete(9)

        self._render_cache = RendererCache(self.model, max_geom=64)
        self._render_data: mujoco.MjData | None = None
        self._scene_option: mujoco.MjvOption | None = None
        self._gl_failed: str | None = None
        self._set_state(self.data, self.start)

    # -- validation -----------------------------------------------------------------------
    @staticmethod
    def _validate_state(name: str, value, clearance: float = 0.0) -> np.ndarray:
        try:
            s = np.asarray(value, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be 4 finite numbers (finger x, y, puck x, y), got {value!r}") from None
        if s.shape != (4,) or not np.all(np.isfinite(s)):
            raise ValueError(f"{name} must be 4 finite numbers (finger x, y, puck x, y), got {value!r}")
        for what, p, r in (("finger", s[:2], FINGER_RADIUS), ("puck", s[2:], PUCK_RADIUS)):
            if not disc_is_free(p, r + clearance * math.sqrt(2)):
                raise ValueError(f"{name}: the {what} at {tuple(p.tolist())} overlaps a wall or leaves the "
                                 f"arena [-{ARENA_X}, {ARENA_X}] x [-{ARENA_Y}, {ARENA_Y}]"
                                 + (f" (with start_jitter={clearance})" if clearance else ""))
        if np.linalg.norm(s[:2] - s[2:]) < FINGER_RADIUS + PUCK_RADIUS + 2 * math.sqrt(2) * clearance:
            raise ValueError(f"{name}: the finger and the puck overlap")
        return s

    # -- simulation -----------------------------------------------------------------------
    def _set_state(self, data: mujoco.MjData, state: np.ndarray) -> None:
        mujoco.mj_resetData(self.model, data)
        data.qpos[:] = state
        data.ctrl[:] = state[:2]
        mujoco.mj_forward(self.model, data)

    def _advance(self, data: mujoco.MjData, action: int) -> None:
        """One env step on ``data``: move the finger's target, then ``n_substeps`` physics steps."""
        target = np.clip(data.qpos[:2] + self._moves[action], self._finger_lo, self._finger_hi)
        data.ctrl[:] = target
        mujoco.mj_step(self.model, data, nstep=self.n_substeps)

    @staticmethod
    def _read(data: mujoco.MjData) -> np.ndarray:
        return np.round(data.qpos[:4], 4)

    def _achieved(self) -> np.ndarray:
        return self._read(self.data)

    # -- gymnasium API --------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset to the (jittered) start. ``options`` may set ``goal`` and/or ``start`` for this and
        later episodes (validated like the constructor kwargs)."""
        super().reset(seed=seed)
        options = check_reset_options(options)
        if options:
            if "goal" in options:
                self._goal = self._validate_state("goal", options["goal"])
            if "start" in options:
                self.start = self._validate_state("start", options["start"], clearance=self.start_jitter)
        s = self.start.copy()
        if self.start_jitter > 0:
            s = s + self.np_random.uniform(-self.start_jitter, self.start_jitter, size=4)
        self._set_state(self.data, s)
        obs = self._obs()
        return obs, {"is_success": bool(self.is_success(obs["achieved_goal"], self._goal))}

    def step(self, action):
        a = discrete_action(action, int(self.action_space.n))
        self._advance(self.data, a)
        obs = self._obs()
        success = bool(self.is_success(obs["achieved_goal"], self._goal))
        return obs, float(success), False, False, {"is_success": success}

    # -- batched task functions ----------------------------------------------------------------------
    def is_success(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """|puck - goal puck| < 0.03 (the finger parts are ignored)."""
        a = np.asarray(achieved, dtype=np.float64)
        g = np.asarray(goal, dtype=np.float64)
        return np.linalg.norm(a[..., 2:4] - g[..., 2:4], axis=-1) < self.success_radius

    def oracle_distance(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Puck path length to the goal puck through the waypoints + max(|puck - finger|, 0.05).

        The region of the puck (left of wall A, between the walls, right of wall B, split at the
        walls' centre lines) decides which waypoints are still ahead; see the module docstring.
        """
        a = np.asarray(achieved, dtype=np.float64)
        g = np.asarray(goal, dtype=np.float64)
        a, g = np.broadcast_arrays(a, g)
        finger, puck, gp = a[..., 0:2], a[..., 2:4], g[..., 2:4]
        wa, wb = WAYPOINT_A, WAYPOINT_B
        to_goal = np.linalg.norm(puck - gp, axis=-1)
        b_to_goal = np.linalg.norm(wb - gp, axis=-1)
        mid = np.linalg.norm(puck - wb, axis=-1) + b_to_goal
        left = np.linalg.norm(puck - wa, axis=-1) + float(np.linalg.norm(wa - wb)) + b_to_goal
        x = puck[..., 0]
        path = np.where(x < WALL_A[0], left, np.where(x < WALL_B[0], mid, to_goal))
        return path + np.maximum(np.linalg.norm(puck - finger, axis=-1), 0.05)

    # -- scripted demonstrations -------------------------------------------------------------------
    #: the puck's route for the demo: straight pushes clear of the walls, then the goal
    DEMO_ROUTE = ((-0.21, 0.115), (0.01, 0.115), (0.01, -0.115), (0.21, -0.115))

    def _demo_action(self, s: np.ndarray, target: np.ndarray) -> int:
        """Finger action that pushes the puck from ``s`` towards ``target``: get behind the puck
        (orbiting it at a small clearance, the shorter way round), then push through its centre."""
        f, p = s[:2], s[2:]
        u = target - p
        u = u / max(float(np.linalg.norm(u)), 1e-9)
        contact = FINGER_RADIUS + PUCK_RADIUS
        behind = p - (contact + 0.008) * u
        cands = np.clip(f + self._moves, self._finger_lo, self._finger_hi)
        push = int(np.argmin(np.linalg.norm(cands - (p + 0.01 * u), axis=-1)))  # into the puck
        if np.linalg.norm(f - behind) < 0.02:     # in place (within one move): push
            return push
        # where to go next: behind the puck if the finger is already on that side, else 45 degrees
        # further round an orbit of radius contact + 0.01
        th_f = math.atan2(f[1] - p[1], f[0] - p[0])
        th_b = math.atan2(-u[1], -u[0])
        dth = (th_b - th_f + math.pi) % (2 * math.pi) - math.pi
        if abs(dth) <= math.pi / 4:
            via = behind
        else:
            th = th_f + math.copysign(math.pi / 4, dth)
            via = p + (contact + 0.01) * np.array([math.cos(th), math.sin(th)])
        clear = np.linalg.norm(cands - p, axis=-1) >= contact + 0.002
        free = np.array([disc_is_free(c, FINGER_RADIUS) for c in cands])
        d = np.linalg.norm(cands - via, axis=-1)
        d[~(clear & free)] = np.inf
        best = int(np.argmin(d))
        if best == NOOP_ACTION or not np.isfinite(d[best]):  # boxed in by a wall: push anyway
            return push
        return best

    def scripted_demo(self, rng: np.random.Generator, noise: float = 0.1,
                      max_steps: int | None = None) -> list[int]:
        """Actions of one demonstration from the current state: push the puck along ``DEMO_ROUTE``
        (up, right over wall A, down the corridor, right under wall B), then up to the goal.

        The controller runs closed loop on a copy of the simulation (so the env is not touched) and
        the actions replay exactly from the current state. With probability ``noise`` a step is a
        random action instead; if a noisy demo misses the step budget (default T) a noise-free one
        is returned. Raises RuntimeError if even that fails.
        """
        goal_puck = self._goal[2:]
        route = [np.array(w) for w in self.DEMO_ROUTE] + [goal_puck]

        def attempt(eps: float, budget: int) -> tuple[list[int], bool]:
            data = copy.copy(self.data)
            actions: list[int] = []
            k = 0
            s = self._read(data)
            while not self.is_success(s, self._goal) and len(actions) < budget:
                p = s[2:]
                # advance along the route once the puck is close to a waypoint or past it (by region)
                while k < len(route) - 1 and (np.linalg.norm(p - route[k]) < 0.025 or self._passed(k, p)):
                    k += 1
                a = self._demo_action(s, route[k])
                if eps > 0 and rng.random() < eps:
                    a = int(rng.integers(9))
                actions.append(a)
                self._advance(data, a)
                s = self._read(data)
            return actions, bool(self.is_success(s, self._goal))

        return self._demo_or_noise_free(attempt, noise, max_steps)

    @staticmethod
    def _passed(k: int, p: np.ndarray) -> bool:
        """Whether the puck is already beyond route leg ``k`` (so a perturbed demo does not go back)."""
        if k == 0:
            return p[0] > WALL_A[0]
        if k == 1:
            return p[0] > WALL_A[0] + 0.03 and p[1] < 0.0
        if k == 2:
            return p[0] > WALL_B[0]
        return False

    # -- rendering ------------------------------------------------------------------------------
    def render_state(self, achieved: np.ndarray, goal: np.ndarray, size: int = 128) -> np.ndarray:
        """A top view of one state (puck blue, finger orange) with the puck's goal as a red disc."""
        s = np.asarray(achieved, dtype=np.float64).reshape(-1)[:4]
        g = np.asarray(goal, dtype=np.float64).reshape(-1)[:4]
        size = int(size)
        if self.render_backend != "cv2" and self._gl_failed is None:
            try:
                return self._render_mujoco(s, g, size)
            except Exception as e:  # no GL context on this machine: draw it instead
                if self.render_backend == "mujoco":
                    raise
                self._gl_failed = f"{type(e).__name__}: {e}"
                warnings.warn(f"pusher_walls: MuJoCo offscreen rendering unavailable ({self._gl_failed}); "
                              "drawing with OpenCV instead", RuntimeWarning, stacklevel=2)
        return self._render_cv2(s, g, size)

    def _render_mujoco(self, s: np.ndarray, g: np.ndarray, size: int) -> np.ndarray:
        with self._render_cache.lock:
            renderer = self._render_cache.get(size)
            if self._render_data is None:
                self._render_data = mujoco.MjData(self.model)
                opt = mujoco.MjvOption()
                opt.geomgroup[3] = 0
                opt.sitegroup[:] = 0
                opt.sitegroup[0] = 1
                self._scene_option = opt
            d = self._render_data
            d.qpos[:] = s
            self.model.site_pos[self._goal_site, :2] = g[2:4]
            mujoco.mj_kinematics(self.model, d)
            mujoco.mj_camlight(self.model, d)  # the camera's pose (mj_kinematics leaves it out)
            renderer.update_scene(d, camera=self._camera, scene_option=self._scene_option)
            return renderer.render()

    def _render_cv2(self, s: np.ndarray, g: np.ndarray, size: int) -> np.ndarray:
        half = ARENA_X + 2 * BORDER_HALF          # the camera's half-extent, as in the MuJoCo view
        scale = size / (2 * half)
        k = 16

        def px(x, y):
            return round((x + half) * scale * k), round((half - y) * scale * k)

        def rect(x0, y0, x1, y1, rgb):
            (u0, v0), (u1, v1) = px(x0, y1), px(x1, y0)
            cv2.rectangle(img, (u0 // k, v0 // k), (max(u0 // k, u1 // k - 1), max(v0 // k, v1 // k - 1)), rgb, -1)

        img = np.full((size, size, 3), _TABLE_RGB, dtype=np.uint8)
        for x0, y0, x1, y1 in wall_rects():
            rect(x0, y0, x1, y1, _WALL_RGB)
        overlay = img.copy()
        cv2.circle(overlay, px(*g[2:4]), round(PUCK_RADIUS * scale * k), _GOAL_RGB, -1, cv2.LINE_AA, 4)
        img = cv2.addWeighted(overlay, 0.6, img, 0.4, 0)
        cv2.circle(img, px(*s[2:4]), round(PUCK_RADIUS * scale * k), _PUCK_RGB, -1, cv2.LINE_AA, 4)
        cv2.circle(img, px(*s[0:2]), round(max(FINGER_RADIUS * scale, 2.0) * k), _FINGER_RGB, -1, cv2.LINE_AA, 4)
        return img

    def close(self):
        """Free this thread's renderers (``RendererCache.close``)."""
        self._render_cache.close()
        super().close()


def wall_rects() -> list[tuple[float, float, float, float]]:
    """Every wall as an axis-aligned rectangle (x0, y0, x1, y1): the border, then walls A and B."""
    ox, oy = ARENA_X + 2 * BORDER_HALF, ARENA_Y + 2 * BORDER_HALF
    return [
        (-ox, -oy, -ARENA_X, oy), (ARENA_X, -oy, ox, oy), (-ox, -oy, ox, -ARENA_Y), (-ox, ARENA_Y, ox, oy),
        (WALL_A[0] - WALL_HALF, WALL_A[1], WALL_A[0] + WALL_HALF, WALL_A[2]),
        (WALL_B[0] - WALL_HALF, WALL_B[1], WALL_B[0] + WALL_HALF, WALL_B[2]),
    ]


def disc_is_free(centre, radius: float) -> bool:
    """Whether a disc lies inside the arena and touches neither wall A nor wall B."""
    x, y = float(centre[0]), float(centre[1])
    if not (-ARENA_X + radius <= x <= ARENA_X - radius and -ARENA_Y + radius <= y <= ARENA_Y - radius):
        return False
    for wx, y0, y1 in (WALL_A, WALL_B):
        dx = max(abs(x - wx) - WALL_HALF, 0.0)
        dy = max(y0 - y, 0.0, y - y1)
        if math.hypot(dx, dy) < radius:
            return False
    return True
