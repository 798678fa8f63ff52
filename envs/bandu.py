"""Bandu (paper, Appendix A): a suction tool builds a small castle of four differently shaped objects.

The sibling of ``block_stacking``: the same table, kinematic suction tool and pick-or-place
primitive (``envs/suction.py``), with four objects instead of three cubes (sizes in metres, masses
in kg, friction 0.6; every shape is a PyBullet collision shape built here, no asset files):

* red **cylinder** (``GEOM_CYLINDER``): radius 0.07, height 0.03, 0.15 kg: the castle's base;
* blue **triangular prism** (``GEOM_MESH``, the convex hull of its 6 corners): lying on a
  rectangular face, its triangular cross-section (base 0.055, height 0.045) in the x-z plane and
  its ridge along y (length 0.05), 0.06 kg; its centre is the triangle's centroid, 0.015 above
  its bottom;
* green **block** (``GEOM_BOX``): a cube of side 0.05, 0.1 kg;
* yellow **star** (five points, outer radius 0.032, inner radius 0.014, thickness 0.024, 0.04 kg):
  a star is not convex, so it is one multibody of three overlapping convex pieces (``GEOM_MESH``)
  joined by fixed joints: the inner pentagon with the points {0, 2}, with {1, 3} and with {4} (a
  convex piece can hold two points that are not neighbours, never more: three is the fewest);
  point 0 faces +y. (Six pieces, the pentagon and each point apart, made the star's contacts cost
  twice as much.)

The target, the castle at the spot T = (-0.10, +0.09) (the default; ``goal=(x, y)`` moves it)::

             side view (camera's)                      top view
                    *                            +-------------------+  y = T + 0.07
                  [ G ]                          |    /\\     [G*]    |
             /\\    [ G ]                          |   /B \\    [G ]    |  (red: the disc
            /B \\   [ G ]                          |                   |   of radius 0.07)
      ===========R===========                    +-------------------+
      x: T-0.036  T  T+0.032

* red cylinder on the table centred at T: centre (-0.100, 0.090, 0.015);
* blue prism standing on the cylinder's left half: (-0.136, 0.090, 0.045);
* green block on the cylinder's right half: (-0.068, 0.090, 0.055), 1 cm of air between it and the
  prism's foot;
* yellow star flat on top of the green block: (-0.068, 0.090, 0.092).

Each piece rests with its centre of mass well inside its support (the prism and the block on the
wide base, the star centred on the block), so the castle stands under the physics, and each piece
is put in place by one pick and one place (8 primitives; T = 12 leaves room for a miss).

Starts: tool (0, 0); cylinder (0.11, -0.09), prism (-0.12, -0.11), block (0.12, 0.12), star (0.02,
0.13), all on the table, jitter +- 0.01 on every x, y.

Primitives (as ``block_stacking``): a pick at (x, y) takes, of the objects whose centre lies within
their reach of (x, y) on both axes (reach = the footprint's half-extent + the cup's radius 0.015:
cylinder 0.085, prism 0.0425 x 0.04, block 0.04, star 0.046 x 0.047), the one whose top is highest,
turns it upright (yaw 0) and carries its centre at ``CARRY_Z`` = 0.20; a place lowers the held
object to 2 mm above whatever its footprint covers and releases it. Then 80 physics steps of
1/240 s: objects fall, settle, collide, rest on each other and topple off edges. Positions are
rounded to 1e-4.

State (float32, (15,)), also the goal space (yaw and tilt are not in it: a pick turns an object
upright, and ``render_state`` draws every object upright)::

    [tool x, tool y,  cylinder x, y, z,  prism x, y, z,  block x, y, z,  star x, y, z,  holding]

Task functions (only the objects' positions of the goal are read):

* ``objects_placed(state, goal)`` (also ``info["objects_placed"]``): how many objects are in place
  *in order* (cylinder, prism, block, star), each within ``IN_PLACE_TOL`` = 0.02 (3-D) of the
  goal's;
* ``is_success``: all four within 0.02 of the goal's;
* ``oracle_distance`` (paper Eq. A.3, staged like A.2, the sign flipped so smaller is closer, >= 0):
  with k = ``objects_placed`` and o the next object (cylinder, prism, block, star)::

      d = |arm - o| + |o - goal o| + BONUS * (3 - k)      (k < 4),     d = 0  (k = 4)

  3-D distances, the arm point being the tool's x, y at ``CARRY_Z``; ``BONUS`` = 1.5 exceeds any
  one stage's distance. (The paper's A.3 prints "- 3 - bonus" for the first stage; by A.2 and the
  other stages it is 3 bonuses.) From the default start d is about 5.01.

Rendering: TinyRenderer in a visual-only PyBullet client per thread (as ``block_stacking``: the
grey cup, a plumb line and a dot under it), the goal as a pale disc on the table under the goal's
base and the goal's four objects drawn on top with OpenCV as coloured wireframes (~2.9 ms per
128x128 image, median of 100, on the 2-core dev machine while a benchmark ran on both cores).

Reset rebuilds the world (``resetSimulation``, ~11 ms with the settling) rather than restoring a
saved state: PyBullet's ``restoreState`` does not restore a multibody's contact caches, and the
star is one, so episodes would depend on earlier ones in the last 1e-4. Speed: ~160 env steps/s
with random actions, ~120 along the scripted solution (the castle's contacts, the star's above
all), against ~420 for ``block_stacking`` measured alongside (same loaded machine).
"""

from __future__ import annotations

import math

import cv2
import gymnasium as gym
import numpy as np
import pybullet

from .base import check_jitter, check_positive_int, check_render_mode
from .suction import TABLE_HALF, ObjectSpec, Scene, SuctionEnv, extrude

WORKSPACE_HALF = 0.20
CARRY_Z = 0.20
CUP_RADIUS = 0.015
IN_PLACE_TOL = 0.02
BONUS = 1.5

CYL_R, CYL_H, CYL_MASS = 0.07, 0.03, 0.15
PRISM_W, PRISM_H, PRISM_L, PRISM_MASS = 0.055, 0.045, 0.05, 0.06
BLOCK_HALF, BLOCK_MASS = 0.025, 0.1
STAR_R, STAR_r, STAR_T, STAR_MASS = 0.032, 0.014, 0.024, 0.04

OBJECT_NAMES = ("cylinder", "prism", "block", "star")
OBJECT_RGB = ((220, 35, 35), (35, 80, 230), (30, 170, 60), (240, 200, 20))
CYLINDER, PRISM, BLOCK, STAR = range(4)
N_OBJECTS = 4
TOOL = slice(0, 2)
HOLDING = 14
STATE_DIM = 15


def object_slice(i: int) -> slice:
    """Where object i (0 cylinder, 1 prism, 2 block, 3 star) sits in the state vector: its x, y, z."""
    return slice(2 + 3 * i, 5 + 3 * i)


# -- shapes (local coordinates: the body's origin is its centre of mass, upright, yaw 0) ------------
def _prism_corners() -> np.ndarray:
    """The 6 corners of the lying triangular prism, its centroid at the origin (6, 3)."""
    tri = np.array([(-PRISM_W / 2, -PRISM_H / 3), (PRISM_W / 2, -PRISM_H / 3), (0.0, 2 * PRISM_H / 3)])
    return np.array([(x, y, z) for y in (-PRISM_L / 2, PRISM_L / 2) for x, z in tri])


def _star_polygon() -> np.ndarray:
    """The star's outline (10, 2), counter-clockwise, tips at even indices, one tip on +y."""
    ang = math.pi / 2 + np.arange(10) * math.pi / 5
    rad = np.where(np.arange(10) % 2 == 0, STAR_R, STAR_r)
    return np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=-1)


PRISM_CORNERS = _prism_corners()
STAR_POLYGON = _star_polygon()
_STAR_ZS = (-STAR_T / 2, STAR_T / 2)
_STAR_PENTAGON = STAR_POLYGON[1::2]
_STAR_POINTS = [np.array([STAR_POLYGON[(2 * k - 1) % 10], STAR_POLYGON[2 * k], STAR_POLYGON[2 * k + 1]])
                for k in range(5)]
# the star's convex pieces: the inner pentagon with tips {0, 2}, {1, 3} and {4} (tips 0..4 counter-clockwise
# from +y; the pentagon plus two tips that are not neighbours is convex: inner angle 108 + base angle < 180)
_STAR_PIECES = [np.concatenate([_STAR_PENTAGON] + [_STAR_POINTS[k] for k in tips]) for tips in ((0, 2), (1, 3), (4,))]

# footprint half-extents (x, y), height of the centre above the bottom, full height
_HALF = ((CYL_R, CYL_R), (PRISM_W / 2, PRISM_L / 2), (BLOCK_HALF, BLOCK_HALF),
         (float(np.abs(STAR_POLYGON[:, 0]).max()), float(np.abs(STAR_POLYGON[:, 1]).max())))
# a convex-mesh shape rests MESH_MARGIN higher than its geometry (Bullet's collision margin)
MESH_MARGIN = 0.001
_BOTTOM = (CYL_H / 2, PRISM_H / 3 + MESH_MARGIN, BLOCK_HALF, STAR_T / 2 + MESH_MARGIN)
HEIGHT = (CYL_H, PRISM_H + 2 * MESH_MARGIN, 2 * BLOCK_HALF, STAR_T + 2 * MESH_MARGIN)
OBJECTS = tuple(ObjectSpec(n, rgb, half=h, bottom=b, reach=(h[0] + CUP_RADIUS, h[1] + CUP_RADIUS))
                for n, rgb, h, b in zip(OBJECT_NAMES, OBJECT_RGB, _HALF, _BOTTOM))

TARGET_XY = (-0.10, 0.09)
PRISM_OFFSET, BLOCK_OFFSET = -0.036, 0.032   # x offsets from T of the prism and the block (and star)
START_TOOL = (0.0, 0.0)
START_OBJECTS = ((0.11, -0.09), (-0.12, -0.11), (0.12, 0.12), (0.02, 0.13))


def castle_state(xy=TARGET_XY) -> np.ndarray:
    """The goal state: the castle at the spot ``xy``, the tool above the star, empty-handed."""
    x, y = float(xy[0]), float(xy[1])
    s = np.zeros(STATE_DIM)
    s[object_slice(CYLINDER)] = (x, y, _BOTTOM[CYLINDER])
    s[object_slice(PRISM)] = (x + PRISM_OFFSET, y, CYL_H + _BOTTOM[PRISM])
    s[object_slice(BLOCK)] = (x + BLOCK_OFFSET, y, CYL_H + _BOTTOM[BLOCK])
    s[object_slice(STAR)] = (x + BLOCK_OFFSET, y, CYL_H + HEIGHT[BLOCK] + _BOTTOM[STAR])
    s[TOOL] = (x + BLOCK_OFFSET, y)
    return s


def start_state(tool=START_TOOL, objects=START_OBJECTS) -> np.ndarray:
    s = np.zeros(STATE_DIM)
    s[TOOL] = tool
    for i, (x, y) in enumerate(objects):
        s[object_slice(i)] = (x, y, _BOTTOM[i])
    return s


DEFAULT_GOAL = tuple(castle_state().tolist())
DEFAULT_START = tuple(start_state().tolist())

_MARK_RGBA = (0.97, 0.96, 0.90, 1.0)


def _wireframes() -> list[np.ndarray]:
    """Per object, the local segments (m, 2, 3) of its outline drawn for the goal."""
    circle = [(CYL_R * math.cos(a), CYL_R * math.sin(a)) for a in np.linspace(0, 2 * math.pi, 25)[:-1]]
    out = []

    def loops(poly, zs):
        segs = []
        for z in zs:
            segs += [((*poly[i], z), (*poly[(i + 1) % len(poly)], z)) for i in range(len(poly))]
        return segs

    cyl = loops(circle, (-CYL_H / 2, CYL_H / 2)) + [((s * CYL_R, 0, -CYL_H / 2), (s * CYL_R, 0, CYL_H / 2))
                                                    for s in (-1, 1)]
    out.append(cyl)
    pc = PRISM_CORNERS
    prism = [(pc[i], pc[(i + 1) % 3]) for i in range(3)] + [(pc[3 + i], pc[3 + (i + 1) % 3]) for i in range(3)]
    prism += [(pc[i], pc[i + 3]) for i in range(3)]
    out.append(prism)
    sq = [(-BLOCK_HALF, -BLOCK_HALF), (BLOCK_HALF, -BLOCK_HALF), (BLOCK_HALF, BLOCK_HALF), (-BLOCK_HALF, BLOCK_HALF)]
    out.append(loops(sq, (-BLOCK_HALF, BLOCK_HALF)) + [((*p, -BLOCK_HALF), (*p, BLOCK_HALF)) for p in sq])
    star = loops(STAR_POLYGON, _STAR_ZS) + [((*STAR_POLYGON[i], _STAR_ZS[0]), (*STAR_POLYGON[i], _STAR_ZS[1]))
                                            for i in range(0, 10, 2)]
    out.append(star)
    return [np.array(o, np.float64) for o in out]


_WIREFRAMES = _wireframes()


class Bandu(SuctionEnv):
    """Four shaped objects, a kinematic suction tool, one pick-or-place primitive per step.

    Kwargs: ``goal`` (15 numbers, or the castle's spot x, y), ``start`` (15 numbers; holding must
    be 0, objects on the table, apart), ``start_jitter`` (uniform +- on the tool's and objects' x,
    y at reset), ``n_substeps`` (physics steps per primitive), ``render_mode``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}
    label_instructions = (
        "A grey suction tool is building a small castle. The goal is drawn as coloured outlines over the "
        "pale disc: the red cylinder is the base, the blue triangle lies on its left half, the green block "
        "stands on its right half and the yellow star lies on top of the green block. In which picture is "
        "the robot closer to finishing that castle? More pieces correctly in place, in the order red, blue, "
        "green, yellow, counts most; otherwise prefer the picture where the next piece is held or closer "
        "to its place.")

    max_episode_steps = 12
    goal_dim = STATE_DIM
    success_radius = None
    OBJECTS = OBJECTS
    placed_info_key = "objects_placed"
    workspace_half = WORKSPACE_HALF
    carry_z = CARRY_Z
    in_place_tol = IN_PLACE_TOL
    stage_bonus = BONUS
    cup_z = CARRY_Z + max(HEIGHT) + 0.02
    rebuild_on_reset = True   # the star is a multibody: restoreState would not make episodes replay exactly

    def __init__(self, goal=DEFAULT_GOAL, start=DEFAULT_START, start_jitter: float = 0.01,
                 n_substeps: int = 80, render_mode: str | None = None):
        self.render_mode = check_render_mode(render_mode)
        self.n_substeps = check_positive_int("n_substeps", n_substeps)
        self.start_jitter = start_jitter = check_jitter(start_jitter, at_most=0.02)
        self._goal = self._validate_goal(goal)
        self.start = self._validate_start(start, start_jitter)

        lo = np.array([-WORKSPACE_HALF] * 2 + [-TABLE_HALF, -TABLE_HALF, -0.1] * N_OBJECTS + [0.0], np.float32)
        hi = np.array([WORKSPACE_HALF] * 2 + [TABLE_HALF, TABLE_HALF, CARRY_Z + 0.05] * N_OBJECTS + [1.0],
                      np.float32)
        box = gym.spaces.Box(lo, hi, dtype=np.float32)
        self.observation_space = gym.spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._init_sim()

    def _make_objects(self, scene: Scene) -> None:
        c = scene.client
        rgba = [tuple(v / 255 for v in rgb) + (1.0,) for rgb in OBJECT_RGB]
        collide = not scene.visual_only
        scene.add(scene.cylinder(CYL_R, CYL_H, rgba[CYLINDER], (0, 0, 0), CYL_MASS))
        pc = PRISM_CORNERS
        prism_faces = [pc[[0, 1, 2]], pc[[3, 5, 4]], pc[[0, 3, 4, 1]], pc[[1, 4, 5, 2]], pc[[2, 5, 3, 0]]]
        scene.add(scene.body(scene.mesh_visual(prism_faces, rgba[PRISM]), scene.convex(pc) if collide else -1,
                             (0, 0, 0), PRISM_MASS))
        scene.add(scene.box((BLOCK_HALF,) * 3, rgba[BLOCK], (0, 0, 0), BLOCK_MASS))
        star_vis = scene.mesh_visual(extrude(STAR_POLYGON, *_STAR_ZS), rgba[STAR])
        if scene.visual_only:
            scene.add(scene.body(star_vis, -1, (0, 0, 0)))
        else:
            # three overlapping convex pieces (the fewest a five-point star takes: a convex piece holds
            # at most two tips, not neighbours), one multibody: the base and two links on fixed joints,
            # every piece's centre of mass at the star's centre (where the star's is, by symmetry)
            shapes = [scene.convex([(x, y, z) for x, y in poly for z in _STAR_ZS]) for poly in _STAR_PIECES]
            n = len(shapes) - 1
            scene.add(pybullet.createMultiBody(
                STAR_MASS / len(shapes), shapes[0], star_vis, (0, 0, 0),
                linkMasses=[STAR_MASS / len(shapes)] * n, linkCollisionShapeIndices=shapes[1:],
                linkVisualShapeIndices=[-1] * n, linkPositions=[(0, 0, 0)] * n,
                linkOrientations=[(0, 0, 0, 1)] * n,
                linkInertialFramePositions=[(0, 0, 0)] * n,
                linkInertialFrameOrientations=[(0, 0, 0, 1)] * n, linkParentIndices=[0] * n,
                linkJointTypes=[pybullet.JOINT_FIXED] * n, linkJointAxis=[(0, 0, 1)] * n, physicsClientId=c))
        if scene.visual_only:
            scene.mark = scene.cylinder(CYL_R + 0.008, 0.001, _MARK_RGBA, (0, 0, 0.0005), collide=False)

    # -- validation -----------------------------------------------------------------------
    @staticmethod
    def _as_state(name: str, value, sizes=(STATE_DIM,)) -> np.ndarray:
        try:
            s = np.asarray(value, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            s = None
        if s is None or s.shape[0] not in sizes or not np.all(np.isfinite(s)):
            raise ValueError(f"{name} must be {' or '.join(map(str, sizes))} finite numbers (tool x, y, cylinder "
                             f"x, y, z, prism x, y, z, block x, y, z, star x, y, z, holding), got {value!r}")
        return s

    @classmethod
    def _validate_goal(cls, value) -> np.ndarray:
        s = cls._as_state("goal", value, sizes=(STATE_DIM, 2))
        if s.shape[0] == 2:
            s = castle_state(s)
        for i in range(N_OBJECTS):
            o = s[object_slice(i)]
            if np.any(np.abs(o[:2]) > WORKSPACE_HALF) or not (0.0 <= o[2] <= CARRY_Z):
                raise ValueError(f"goal: the {OBJECT_NAMES[i]} at {tuple(np.round(o, 4).tolist())} is out of reach "
                                 f"(centres must lie in the workspace [-{WORKSPACE_HALF}, {WORKSPACE_HALF}]^2)")
        return s

    @classmethod
    def _validate_start(cls, value, jitter: float) -> np.ndarray:
        s = cls._as_state("start", value)
        if np.any(np.abs(s[TOOL]) > WORKSPACE_HALF - jitter):
            raise ValueError(f"start: the tool at {tuple(s[TOOL].tolist())} (with start_jitter={jitter}) is "
                             f"outside the workspace [-{WORKSPACE_HALF}, {WORKSPACE_HALF}]^2")
        if s[HOLDING] != 0.0:
            raise ValueError("start: the tool must start empty-handed (holding = 0)")
        objs = np.stack([s[object_slice(i)] for i in range(N_OBJECTS)])
        if np.any(np.abs(objs[:, :2]) > WORKSPACE_HALF - jitter):
            raise ValueError(f"start: every object must lie in the workspace [-{WORKSPACE_HALF}, {WORKSPACE_HALF}]^2 "
                             f"(with start_jitter={jitter})")
        for i in range(N_OBJECTS):
            if abs(objs[i, 2] - _BOTTOM[i]) > 2e-3:
                raise ValueError(f"start: every object must rest on the table: the {OBJECT_NAMES[i]}'s z must be "
                                 f"{_BOTTOM[i]:.4f}, got {objs[i, 2]!r}")
        for i in range(N_OBJECTS):
            for j in range(i + 1, N_OBJECTS):
                gap = np.abs(objs[i, :2] - objs[j, :2]) - np.add(_HALF[i], _HALF[j]) - 2 * jitter
                if np.all(gap < 0):
                    raise ValueError(f"start: the {OBJECT_NAMES[i]} and the {OBJECT_NAMES[j]} overlap "
                                     f"(with start_jitter={jitter})")
        return s

    def objects_placed(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """How many objects are in place in order (cylinder, prism, block, star): 0..4, batched."""
        return self.placed(achieved, goal)

    # -- rendering -----------------------------------------------------------------------------
    def render_state(self, achieved: np.ndarray, goal: np.ndarray, size: int = 128) -> np.ndarray:
        """The state (objects upright, tool) rendered by TinyRenderer; the goal's objects drawn as
        wireframes over a pale disc under the goal's base."""
        g = np.asarray(goal, dtype=np.float64).reshape(-1)
        scene = self._render_objects(achieved)
        gx, gy, _ = g[object_slice(CYLINDER)]
        pybullet.resetBasePositionAndOrientation(scene.mark, (gx, gy, 0.0005), (0, 0, 0, 1),
                                                 physicsClientId=scene.client)
        img = scene.image(size)
        width = 1 if size <= 160 else 2
        for i in range(N_OBJECTS):
            segs = _WIREFRAMES[i] + g[object_slice(i)]
            px = np.round(self.project(segs, size) * 4).astype(np.int32)  # 2 fractional bits
            cv2.polylines(img, list(px), False, OBJECT_RGB[i], width, cv2.LINE_AA, 2)
        return img
