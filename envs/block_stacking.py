"""Block stacking (paper, Appendix A): a suction tool stacks three cubes, in PyBullet.

Top view of the table (y away from the camera, metres; the tool reaches the workspace
[-0.20, 0.20]^2, the table is [-0.40, 0.40]^2)::

     y=+0.20 +---------------------------------+
             |                                 |     T: the target spot (-0.12, +0.12): the goal is
             |    T                      b     |        the tower red (bottom), green, blue there
             |                                 |     r, g, b: the cubes' starts
             |                                 |        red (+0.10, -0.08), green (-0.12, -0.10),
             |                o                |        blue (+0.12, +0.12)
             |                                 |     o: the tool's start (0, 0)
             |                         r       |
             |     g                           |
             |                                 |
     y=-0.20 +---------------------------------+
          x=-0.20                           x=+0.20

Cubes have side 0.05 (mass 0.1 kg, friction 0.6) and rest on a static table whose top is z = 0,
so a cube on the table has its centre at z = 0.025, the second of a tower at 0.075, the third at
0.125.

The end effector is a kinematic suction tool (no arm): a small body that hovers at a fixed height
and is teleported to the commanded x, y. Each env step is one primitive at the table point
``(x, y) = WORKSPACE_HALF * clip(action, -1, 1)``:

* empty-handed, a *pick*: the tool moves above (x, y); the highest cube whose centre lies within
  ``PICK_REACH`` = 0.04 of (x, y) on both axes (the cup, radius 0.015, overlaps its top face,
  half-side 0.025) is sucked up. It is taken out of the dynamics (made static), turned upright and
  carried centred under the cup, its centre at ``CARRY_Z`` = 0.20 (above any tower). Nothing under
  the cup: the tool just moves there.
* holding a cube, a *place*: the tool moves above (x, y), the cube is lowered until its bottom is
  2 mm above the highest thing under its footprint (the table or other cubes' bounding boxes) and
  released (its dynamics restored, velocity zero).

Then the physics runs a fixed ``n_substeps`` = 80 steps of 1/240 s (1/3 s): a released cube falls
the last 2 mm and settles, a cube put half over an edge topples, cubes collide and rest on each
other; nothing is faked. Positions are rounded to 1e-4 m so a settled state reads the same from
step to step. T = 10 (the reference code; the paper's table says 8): the solution needs 6
primitives, 10 leaves room for a missed pick or a put-aside.

State (float32, (12,)), also the goal space::

    [tool x, tool y,  red x, y, z,  green x, y, z,  blue x, y, z,  holding]

``holding`` is 1.0 while a cube is held (the held cube is the one at ``CARRY_Z``). The goal is a
full state of the same layout, so hindsight relabelling, breadcrumbs and the selector work in one
space. The default goal is the tower at T with the tool above it, empty-handed; ``goal=`` takes 12
numbers or just (x, y) of the target spot.

Which parts the task functions use: only the cubes' positions of the goal.

* ``blocks_placed(state, goal)``: how many cubes are in place *in order*: red within
  ``IN_PLACE_TOL`` = 0.02 (3-D) of the goal's red, then green of the goal's green, then blue;
* ``is_success``: all three in place (the tower is built);
* ``oracle_distance`` (paper Eq. A.2 with the sign flipped so smaller is closer, and >= 0): with
  k = ``blocks_placed`` and b the next cube (red, green, blue for k = 0, 1, 2)::

      d = |arm - b| + |b - goal b| + BONUS * (2 - k)      (k < 3),     d = 0  (k = 3)

  distances in 3-D, the arm point being the tool's x, y at ``CARRY_Z`` (where a held cube's
  centre is). ``BONUS`` = 1.5 exceeds any single stage's distance, so a state with more cubes in
  place is always closer; picking the next cube never increases d (triangle inequality), placing
  it drops a stage.

Rendering: PyBullet DIRECT with TinyRenderer (no GL needed, shadows off) from an oblique camera
in front of the table, in a separate PyBullet client per thread that holds visual-only copies of
the table, cubes and tool, so that drawing a state never disturbs the simulation (~2.5-3 ms per
128x128 image on the 2-core dev machine). The tool is a grey cup on a rod with a thin plumb line
down to a dark dot on the table under it (where it is, whatever the perspective). The goal is a
yellow square on the table under the goal's red cube and the goal's cubes drawn on top with
OpenCV as coloured outlines (a wireframe tower at the target spot).

Image observations (``image_obs=True``; registered as ``block_stacking_image``): ``observation``,
``achieved_goal`` and ``desired_goal`` are (64, 64, 3) uint8 images, the goal image being the goal
state drawn the same way (no goal marker: states and goals are one image space). They are a
*synthetic rendering* drawn with numpy from the state, like an instance-segmented depth image, not a
camera picture: a camera would hide the cubes of a tower behind each other. Each cube has its own
colour channel (red cube: R, green: G, blue: B), so nothing ever hides anything; the background is
black. Four panels::

                 columns 0-39                 columns 40-63
         +--------------------------------+-------------------------+
    rows | PLAN (top view)                | SIDE view               |
    0-39 | x to the right, y up           | z to the right,         |
         | the whole table [-0.4, 0.4]^2  | y up as in the plan     |
         | 0.02 m/px                      |                         |
         +--------------------------------+-------------------------+
   40-63 | FRONT view                     | TOOL panel: x, y in     |
         | x as in the plan, z up,        | [-0.22, 0.22] at 0.02   |
         | z in [-0.01, 0.23], 0.01 m/px  | m/px inside a 1-px frame|
         +--------------------------------+-------------------------+

A cube is drawn as the axis-aligned box of side 0.05 around its centre (the state has no
orientation): its square footprint in the plan, its silhouette in the front and side views, each
with exact area anti-aliasing (a pixel's value is 255 x the fraction of it the square covers), so a
sub-pixel move changes the picture. A held cube shows at z = 0.2, under the tool. The tool is a
white 0.04 m square at its x, y in the tool panel; the panel's frame is white while the tool holds a
cube (the holding bit), black otherwise. The views' columns and rows line up with the plan's.

``state_of(images)`` reads the state back from the pixels alone (batched): along an axis, a
cube's profile (the brightest row or column of its channel, where the other axis is fully covered)
has its first and last lit pixels at the square's edges, each known to 1/510 px (uint8 rounding),
which gives x and y from the plan, z from the front view and the tool from its panel within 4e-5 m;
rounded to the env's 1e-4 grid, every env state comes back exactly, so ``oracle_distance``,
``is_success``, ``placed`` and ``render_state`` give the same answers on images as on states (in
any process: the synthetic labeller, evaluation and the label gateway). States are drawn on that
grid, so a float32 and a float64 copy of one state give one picture. Drawing takes ~0.15 ms per
image, reading back ~0.06 ms per image in batches (0.2 ms alone), on the 2-core dev machine under
load. Reached-the-breadcrumb in image space (``exploration.reach_pixel_threshold`` 4e-4): one cube
moved 1 cm along any axis changes the mean |pixel difference| by >= 6.1e-4, the tool moved 1 cm
by ~4.9e-4, 1 mm by ~6e-5. The true state is also in ``info["state"]`` (for debugging; nothing
reads it). ``render_state`` (what people see) is the TinyRenderer picture above, from images too.

The table, the tool, the primitives, reset/step and the render plumbing are ``envs/suction.py``
(shared with ``bandu``); this module is the cubes, the goal and the task functions.

Speed: ~500-700 env steps/s (1.5-2 ms per primitive with 80 physics steps, more when cubes touch)
on the 2-core dev machine; the reference code's arm primitive took 0.15-0.18 s.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import gymnasium as gym
import numpy as np
import pybullet

from .base import OBS_IMAGE_PX, check_image_obs, check_jitter, check_positive_int, check_render_mode, image_space
from .suction import DROP_GAP, TABLE_HALF, TIMESTEP, ObjectSpec, Scene, SuctionEnv  # noqa: F401 (re-exported)

WORKSPACE_HALF = 0.20
CUBE_HALF = 0.025
CUBE_MASS = 0.1
PICK_REACH = 0.04
CARRY_Z = 0.20
IN_PLACE_TOL = 0.02
BONUS = 1.5

BLOCK_NAMES = ("red", "green", "blue")
BLOCK_RGB = ((220, 35, 35), (30, 170, 60), (35, 80, 230))
TOOL = slice(0, 2)
CUBES = slice(2, 11)  # the three cubes' x, y, z
HOLDING = 11
STATE_DIM = 12


def block_slice(i: int) -> slice:
    """Where cube i (0 red, 1 green, 2 blue) sits in the state vector: its x, y, z."""
    return slice(2 + 3 * i, 5 + 3 * i)


TARGET_XY = (-0.12, 0.12)
START_TOOL = (0.0, 0.0)
START_BLOCKS = ((0.10, -0.08), (-0.12, -0.10), (0.12, 0.12))


def tower_state(xy=TARGET_XY) -> np.ndarray:
    """The goal state: the tower red, green, blue at ``xy``, the tool above it, empty-handed."""
    x, y = float(xy[0]), float(xy[1])
    s = np.zeros(STATE_DIM)
    s[TOOL] = (x, y)
    for i in range(3):
        s[block_slice(i)] = (x, y, CUBE_HALF * (2 * i + 1))
    return s


def start_state(tool=START_TOOL, blocks=START_BLOCKS) -> np.ndarray:
    s = np.zeros(STATE_DIM)
    s[TOOL] = tool
    for i, (x, y) in enumerate(blocks):
        s[block_slice(i)] = (x, y, CUBE_HALF)
    return s


DEFAULT_GOAL = tuple(tower_state().tolist())
DEFAULT_START = tuple(start_state().tolist())

_MARK_RGBA = (0.98, 0.85, 0.20, 1.0)
_CUBE_EDGES = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
_CUBE_CORNERS = np.array([(sx, sy, sz) for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)], np.float64) * CUBE_HALF
_CUBES = tuple(ObjectSpec(name, rgb, half=(CUBE_HALF, CUBE_HALF), bottom=CUBE_HALF, reach=(PICK_REACH, PICK_REACH))
               for name, rgb in zip(BLOCK_NAMES, BLOCK_RGB))


# -- image observations (``image_obs=True``): the layout is in the module docstring ----------------
@dataclass(frozen=True)
class _Axis:
    """A world coordinate in [lo, hi] drawn along ``n`` pixels; ``flip``: it grows towards pixel 0
    (image rows, for y and z pointing up)."""

    lo: float
    hi: float
    n: int
    flip: bool = False

    @property
    def pitch(self) -> float:
        return (self.hi - self.lo) / self.n

    def _px(self, v):
        t = (np.asarray(v, np.float64) - self.lo) / self.pitch
        return self.n - t if self.flip else t

    def coverage(self, centre, half: float) -> np.ndarray:
        """(..., n): the fraction of each pixel covered by [centre - half, centre + half]."""
        c, h = self._px(centre)[..., None], half / self.pitch
        k = np.arange(self.n)
        return np.clip(np.minimum(c + h, k + 1) - np.maximum(c - h, k), 0.0, 1.0)

    def read(self, profile: np.ndarray, half: float) -> np.ndarray:
        """The centres (...) of intervals of half-width ``half`` from their coverage profiles (..., n)
        (values in [0, 1]); NaN where a profile is empty."""
        lit = profile > 0
        first = lit.argmax(-1)
        last = self.n - 1 - lit[..., ::-1].argmax(-1)
        lo_edge = first + 1 - np.take_along_axis(profile, first[..., None], -1)[..., 0]
        hi_edge = last + np.take_along_axis(profile, last[..., None], -1)[..., 0]
        w = 2 * half / self.pitch
        # an interval cut off by the view's border is read from its other edge (its width is known)
        c = np.where(first == 0, hi_edge - w / 2, np.where(last == self.n - 1, lo_edge + w / 2,
                                                            (lo_edge + hi_edge) / 2))
        c = np.where(lit.any(-1), c, np.nan)
        return self.lo + (self.n - c if self.flip else c) * self.pitch


VIEW_PX = 40                         # the plan's side: the front view's width, the side view's height
DEPTH_PX = OBS_IMAGE_PX - VIEW_PX    # 24: the front view's height, the side view's width, the tool panel
_PLAN_X = _Axis(-TABLE_HALF, TABLE_HALF, VIEW_PX)              # the whole table: a cube is never outside
_PLAN_Y = _Axis(-TABLE_HALF, TABLE_HALF, VIEW_PX, flip=True)
_FRONT_Z = _Axis(-0.01, 0.23, DEPTH_PX, flip=True)             # a held cube's top is at 0.225
_SIDE_Z = _Axis(-0.01, 0.23, DEPTH_PX)
TOOL_VIEW_HALF = WORKSPACE_HALF + 0.02                         # 22 px at the plan's 0.02 m/px
TOOL_MARK_HALF = 0.02                                          # 2 px: the read-back needs one full pixel
_TOOL_X = _Axis(-TOOL_VIEW_HALF, TOOL_VIEW_HALF, DEPTH_PX - 2)
_TOOL_Y = _Axis(-TOOL_VIEW_HALF, TOOL_VIEW_HALF, DEPTH_PX - 2, flip=True)


class BlockStacking(SuctionEnv):
    """Three cubes, a kinematic suction tool, one pick-or-place primitive per step.

    Kwargs: ``goal`` (12 numbers, or the target spot x, y), ``start`` (12 numbers; holding must be
    0), ``start_jitter`` (uniform +- on the tool's and cubes' x, y at reset), ``n_substeps`` (physics
    steps per primitive), ``render_mode``, ``image_obs`` (observations, achieved and desired goals
    become (64, 64, 3) uint8 images, see the module docstring; registered as ``block_stacking_image``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}
    label_instructions = (
        "A grey suction tool is building a tower of three cubes. The goal is drawn as coloured outlines "
        "above the yellow square: red at the bottom, then green, then blue on top. In which picture is "
        "the robot closer to finishing that tower? More cubes correctly in place (red first, then green "
        "on red, then blue on green) counts most; otherwise prefer the picture where the next cube is "
        "held or closer to its place.")

    max_episode_steps = 10
    goal_dim = STATE_DIM
    success_radius = None
    OBJECTS = _CUBES
    placed_info_key = "blocks_placed"
    workspace_half = WORKSPACE_HALF
    carry_z = CARRY_Z
    in_place_tol = IN_PLACE_TOL
    stage_bonus = BONUS
    cup_z = CARRY_Z + CUBE_HALF + 0.03

    def __init__(self, goal=DEFAULT_GOAL, start=DEFAULT_START, start_jitter: float = 0.01,
                 n_substeps: int = 80, render_mode: str | None = None, image_obs: bool = False):
        self.render_mode = check_render_mode(render_mode)
        self.image_obs = check_image_obs(image_obs)
        self.n_substeps = check_positive_int("n_substeps", n_substeps)
        self.start_jitter = start_jitter = check_jitter(start_jitter, at_most=0.02)
        self._goal = self._validate_goal(goal)
        self.start = self._validate_start(start, start_jitter)

        lo = np.array([-WORKSPACE_HALF] * 2 + [-TABLE_HALF, -TABLE_HALF, -0.1] * 3 + [0.0], np.float32)
        hi = np.array([WORKSPACE_HALF] * 2 + [TABLE_HALF, TABLE_HALF, CARRY_Z + 0.05] * 3 + [1.0], np.float32)
        box = image_space() if self.image_obs else gym.spaces.Box(lo, hi, dtype=np.float32)
        self.observation_space = gym.spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._init_sim()

    def _make_objects(self, scene: Scene) -> None:
        for rgb in BLOCK_RGB:
            scene.add(scene.box((CUBE_HALF,) * 3, tuple(v / 255 for v in rgb) + (1.0,), (0, 0, CUBE_HALF), CUBE_MASS))
        if scene.visual_only:
            scene.mark = scene.box((CUBE_HALF + 0.006, CUBE_HALF + 0.006, 0.0005), _MARK_RGBA, (0, 0, 0.0005),
                                   collide=False)

    # -- validation -----------------------------------------------------------------------
    @staticmethod
    def _as_state(name: str, value, sizes=(STATE_DIM,)) -> np.ndarray:
        try:
            s = np.asarray(value, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            s = None
        if s is None or s.shape[0] not in sizes or not np.all(np.isfinite(s)):
            raise ValueError(f"{name} must be {' or '.join(map(str, sizes))} finite numbers "
                             "(tool x, y, red x, y, z, green x, y, z, blue x, y, z, holding), got {value!r}")
        return s

    @classmethod
    def _validate_goal(cls, value) -> np.ndarray:
        s = cls._as_state("goal", value, sizes=(STATE_DIM, 2))
        if s.shape[0] == 2:
            if np.any(np.abs(s) > WORKSPACE_HALF):
                raise ValueError(f"goal: the target spot {tuple(s.tolist())} is outside the workspace "
                                 f"[-{WORKSPACE_HALF}, {WORKSPACE_HALF}]^2")
            return tower_state(s)
        if np.any(np.abs(s[TOOL]) > WORKSPACE_HALF):
            raise ValueError(f"goal: the tool at {tuple(s[TOOL].tolist())} is outside the workspace "
                             f"[-{WORKSPACE_HALF}, {WORKSPACE_HALF}]^2")
        for i in range(3):
            b = s[block_slice(i)]
            if np.any(np.abs(b[:2]) > WORKSPACE_HALF + PICK_REACH) or not (0.0 <= b[2] <= CARRY_Z):
                raise ValueError(f"goal: the {BLOCK_NAMES[i]} cube at {tuple(b.tolist())} is out of reach")
        return s

    @classmethod
    def _validate_start(cls, value, jitter: float) -> np.ndarray:
        s = cls._as_state("start", value)
        if np.any(np.abs(s[TOOL]) > WORKSPACE_HALF - jitter):
            raise ValueError(f"start: the tool at {tuple(s[TOOL].tolist())} (with start_jitter={jitter}) is "
                             f"outside the workspace [-{WORKSPACE_HALF}, {WORKSPACE_HALF}]^2")
        if s[HOLDING] != 0.0:
            raise ValueError("start: the tool must start empty-handed (holding = 0)")
        blocks = np.stack([s[block_slice(i)] for i in range(3)])
        if np.any(np.abs(blocks[:, :2]) > WORKSPACE_HALF - jitter):
            raise ValueError(f"start: every cube must lie in the workspace [-{WORKSPACE_HALF}, {WORKSPACE_HALF}]^2 "
                             f"(with start_jitter={jitter})")
        if np.any(blocks[:, 2] < CUBE_HALF - 1e-3) or np.any(blocks[:, 2] > 5 * CUBE_HALF + 1e-3):
            raise ValueError("start: cube heights must be 0.025 (on the table), 0.075 or 0.125 (stacked)")
        for i in range(3):
            for j in range(i + 1, 3):
                gap = np.max(np.abs(blocks[i] - blocks[j]))
                if gap < 2 * CUBE_HALF + 2 * jitter - 1e-9 and abs(blocks[i, 2] - blocks[j, 2]) < 2 * CUBE_HALF - 1e-3:
                    raise ValueError(f"start: the {BLOCK_NAMES[i]} and {BLOCK_NAMES[j]} cubes overlap "
                                     f"(with start_jitter={jitter})")
        return s

    def blocks_placed(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """How many cubes are in place in order (red, then green on it, then blue): 0..3, batched."""
        return self.placed(achieved, goal)

    # -- rendering -----------------------------------------------------------------------------
    def render_state(self, achieved: np.ndarray, goal: np.ndarray, size: int = 128) -> np.ndarray:
        """The state (cubes, tool) rendered by TinyRenderer; the goal's cubes drawn as outlines.
        ``achieved`` and ``goal`` are states or image observations (read back with ``state_of``)."""
        g = self.as_state(goal).reshape(-1)
        scene = self._render_objects(self.as_state(achieved))  # cubes and tool (a plumb line marks where it is)
        gx, gy, _ = g[block_slice(0)]
        pybullet.resetBasePositionAndOrientation(scene.mark, (gx, gy, 0.0005), (0, 0, 0, 1),
                                                 physicsClientId=scene.client)
        img = scene.image(size)
        corners = np.stack([g[block_slice(i)] + _CUBE_CORNERS for i in range(3)])  # (3, 8, 3)
        px = np.round(self.project(corners, size) * 4).astype(np.int32)  # 2 fractional bits
        width = 1 if size <= 160 else 2
        for i in range(3):
            for u, v in _CUBE_EDGES:
                cv2.line(img, tuple(px[i, u]), tuple(px[i, v]), BLOCK_RGB[i], width, cv2.LINE_AA, 2)
        return img

    # -- image observations (``image_obs=True``; the layout is in the module docstring) ---------------
    def render_observation(self, states) -> np.ndarray:
        """The image observations (..., 64, 64, 3) uint8 of states (..., 12); batched.

        States are drawn on the env's 1e-4 grid, so that a state's float32 and float64 copies give
        one picture (on the grid a pixel's coverage is often an exact tie between two uint8 levels)."""
        s = np.round(np.asarray(states, dtype=np.float64), 4)
        flat = s.reshape(-1, STATE_DIM)
        out = np.empty((len(flat), OBS_IMAGE_PX, OBS_IMAGE_PX, 3), np.uint8)
        for start in range(0, len(flat), 256):  # chunks: the float images of a big batch would not fit in cache
            out[start:start + 256] = self._draw(flat[start:start + 256])
        return out.reshape(*s.shape[:-1], OBS_IMAGE_PX, OBS_IMAGE_PX, 3)

    @staticmethod
    def _draw(states: np.ndarray) -> np.ndarray:
        cubes = states[:, CUBES].reshape(-1, 3, 3)  # (N, cube, xyz)
        x = _PLAN_X.coverage(cubes[..., 0], CUBE_HALF)  # (N, cube, pixels)
        y = _PLAN_Y.coverage(cubes[..., 1], CUBE_HALF)
        img = np.zeros((len(states), OBS_IMAGE_PX, OBS_IMAGE_PX, 3), np.float32)
        v = VIEW_PX
        outer = "ncr,ncq->nrqc"  # per cube: rows x columns, into the cube's channel
        img[:, :v, :v] = np.einsum(outer, y, x)
        img[:, v:, :v] = np.einsum(outer, _FRONT_Z.coverage(cubes[..., 2], CUBE_HALF), x)
        img[:, :v, v:] = np.einsum(outer, y, _SIDE_Z.coverage(cubes[..., 2], CUBE_HALF))
        tool = img[:, v:, v:]
        tool[:] = (states[:, HOLDING] >= 0.5)[:, None, None, None]  # the frame: the holding bit
        tool[:, 1:-1, 1:-1] = (_TOOL_Y.coverage(states[:, 1], TOOL_MARK_HALF)[:, :, None]
                               * _TOOL_X.coverage(states[:, 0], TOOL_MARK_HALF)[:, None, :])[..., None]
        return np.rint(img * 255)

    render_observations = render_observation  # the name the plots use for batches

    def state_of(self, images: np.ndarray) -> np.ndarray:
        """The states (..., 12) shown in image observations (..., 64, 64, 3), from the pixels alone.

        Every coordinate is read to within 4e-5 and rounded to the env's 1e-4 grid, which gives back
        exactly the (grid) state that was drawn, for any state whose cubes lie on the table. Raises
        ValueError for an image that is not an observation (a cube or the tool missing)."""
        imgs = np.asarray(images)
        if imgs.shape[-3:] != (OBS_IMAGE_PX, OBS_IMAGE_PX, 3):
            raise ValueError(f"state_of: expected (..., {OBS_IMAGE_PX}, {OBS_IMAGE_PX}, 3) images, got {imgs.shape}")
        flat = imgs.reshape(-1, OBS_IMAGE_PX, OBS_IMAGE_PX, 3)
        v = VIEW_PX
        # a profile along one axis is the brightest line across it (there the other axis covers a
        # whole pixel); channels last -> (N, cube, pixels)
        plan, front = flat[:, :v, :v], flat[:, v:, :v]
        x = _PLAN_X.read(plan.max(1).transpose(0, 2, 1) / 255.0, CUBE_HALF)
        y = _PLAN_Y.read(plan.max(2).transpose(0, 2, 1) / 255.0, CUBE_HALF)
        z = _FRONT_Z.read(front.max(2).transpose(0, 2, 1) / 255.0, CUBE_HALF)
        panel = flat[:, v:, v:, 0]
        mark = panel[:, 1:-1, 1:-1] / 255.0
        out = np.empty((len(flat), STATE_DIM))
        out[:, 0] = _TOOL_X.read(mark.max(1), TOOL_MARK_HALF)
        out[:, 1] = _TOOL_Y.read(mark.max(2), TOOL_MARK_HALF)
        out[:, CUBES] = np.stack([x, y, z], -1).reshape(len(flat), 9)
        frame = np.concatenate([panel[:, 0], panel[:, -1], panel[:, 1:-1, 0], panel[:, 1:-1, -1]], -1)
        out[:, HOLDING] = frame.mean(-1) > 127.5
        missing = np.isnan(out).any(0)
        if missing.any():
            what = ["the tool"] * 2 + [f"the {n} cube" for n in BLOCK_NAMES for _ in range(3)]
            raise ValueError(f"state_of: {what[int(np.argmax(missing))]} is not in the picture "
                             "(not an image observation?)")
        return np.round(out, 4).reshape(*imgs.shape[:-3], STATE_DIM) + 0.0  # + 0.0: -0.0 -> 0.0
