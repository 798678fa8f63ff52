"""Sequential kitchen manipulation (paper, Appendix A.1): a Franka opens three doors in order, in MuJoCo.

The scene is the Franka kitchen of ``gymnasium-robotics`` (its MJCF and meshes are loaded from the
installed package, ``kitchen_model_path``, not copied here): a Franka Panda on a pedestal in front
of a counter with a slide cabinet (top right), a hinge cabinet with two doors (top left), a
microwave (on the counter, left), an oven, a kettle and a light switch. The task is the paper's
sequence: **slide the slide cabinet open, then open the microwave, then open the hinge cabinet's
right door**, each to its target joint value (the gymnasium-robotics kitchen's: slide 0.37 m,
microwave -0.75 rad, right hinge door 1.45 rad).

End-effector control. The kitchen model drives the arm with joint position actuators; here the
model is edited in code (``mujoco.MjSpec``, ``_build_model``) so that a *mocap* body is welded to
the hand's ``end_effector`` site (a site-to-site weld, ``solref`` 0.01, ``torquescale`` 5 so the
hand keeps its orientation): moving the mocap target drags the hand, the arm follows through its
joints (gravity compensated, joint damping lowered from 100 to 10) and every link still collides
with the kitchen. The arm's position actuators stay, with tiny gains (2 / 1 N m/rad) towards the
start posture, only to hold the redundant elbow still, so that a settled state reads exactly the
same from step to step. An action moves the target, then ``n_substeps`` physics steps of 0.002 s
follow (20: 0.04 s per env step). The target is kept within ``LAG`` = 0.03 m (per axis) of the
hand and inside the box ``WORKSPACE``, so pushing into a door presses on it with a bounded force
instead of driving the hand through it. More edits make contacts honest at that force: the
arm's and fingers' contacts are stiffer (priority 1, ``solref`` 0.005, ``solimp`` 0.95 0.99), and
so are the door joints' limits (``solref`` 0.004; with the model's own limits a hand pressing on a
closed door pushed it ~0.7 rad the wrong way); a hand pressing on a closed door now stops at its
surface (< 1 mm inside) and the door gives way by < 0.02 rad. The fingers' joint damping and
armature are lowered (100 -> 10, 5 -> 0.1) so one gripper action opens or closes them within its
0.04 s, and their contacts have no torsional friction (``condim`` 3). The skybox texture is
dropped, and shadows and multisampling are off.

Actions, ``Discrete(31)`` (the paper: "the end effector position in 3D, discretized so the
dimension is 27, and the control of the gripper and rotation of the arm"):

* 0..26: translate the target by ``step_size`` (0.03 m) on each axis: ``index = 9 * (dz + 1) +
  3 * (dy + 1) + (dx + 1)`` with dx, dy, dz in {-1, 0, 1} (``move_index``; 13 is the no-op);
* 27 (``CLOSE``): close the gripper, 28 (``OPEN``): open it;
* 29 (``ROT_CCW``): turn the hand by +``rot_step`` (0.2 rad) about the vertical (counter-clockwise
  seen from above), 30 (``ROT_CW``): by -``rot_step``; the commanded yaw stays in [-pi/2, pi/2].

State (``observation``, ``achieved_goal`` and ``desired_goal``; float32 (8,), rounded to 1e-4)::

    0..2  hand (end_effector site) x, y, z in the kitchen frame: world minus ORIGIN = (-0.3, 0.4, 2.2),
          metres (x to the right, y towards the kitchen, z up; coordinates in about [-0.7, 0.7])
    3     hand yaw: its heading about the vertical from the start orientation, rad (+ = counter-clockwise)
    4     gripper opening: finger gap / 0.08 (1 open, 0 closed; ~0.6 closed on a handle bar)
    5     slide cabinet joint, m         (0 closed, 0.44 fully open; target 0.37)
    6     microwave door joint, rad      (0 closed, -2.094 fully open; target -0.75)
    7     hinge cabinet right door, rad  (0 closed, 1.57 fully open; target 1.45)

(The hinge cabinet's left door, the kettle, knobs and light are simulated but not in the state.)
Goals live in the same space (as in ``pusher_walls``), so hindsight relabelling, breadcrumbs and
the selector all work on states. ``DEFAULT_GOAL`` has the three doors at their targets and the
arm part where the scripted demo ends (holding the hinge door's handle). ``goal=`` takes 8 numbers
or just the 3 door values (then the arm part is the default's); ``start=`` takes 8 numbers (the
doors are set, the hand is driven there in a straight line from the start pose before the
episode begins). ``start_jitter`` (default 0.01 m, 0 = fixed) shifts the hand's start uniformly
on each axis, from the env's seeded generator: one seed, one episode. Success, the sub-task count
and the oracle read only the door part of the goal:

* a door is *done* when its joint is within ``SUBTASK_TOL`` = (0.05 m, 0.15 rad, 0.15 rad) of the
  goal's; ``subtasks_done(state, goal)`` (also ``info["subtasks_done"]``) counts the doors done in
  order (slide, then microwave, then hinge: a later door opened before an earlier one does not
  count), as ``blocks_placed`` / ``objects_placed`` do for the stacking envs, and
  ``subtask_fraction`` (also ``info["subtask_fraction"]``) is that count / 3;
* success: all three done;
* oracle (paper Eq. A.1 as a distance, k = ``subtasks_done``, stage = min(k, 2))::

      stage 2 (slide and microwave done): |hand - hinge handle| + |hinge goal - hinge|
      stage 1 (slide done):               |hand - microwave handle| + |microwave goal - microwave| + bonus
      stage 0:                            |hand - slide handle| + |slide goal - slide| + 2 bonus

  with bonus = ``stage_bonus`` = 3.0, more than any one stage's terms can be (at most ~2.7 here),
  so finishing a stage always lowers the distance (~7.2 at the start). Metres and radians are
  added as the paper does.

Handle positions are exact functions of the state, not an approximation: each handle (the model's
``slide_site``, ``microhandle_site`` and ``hinge_site2``, at the handle bars' centres) is carried by
one joint of a door whose frame is fixed to the world, so it is its position with the door closed,
moved along the slide axis by the slide joint or turned about the hinge axis (through the hinge
anchor) by the hinge angle. The closed positions, axes and anchors are read from the compiled model
(``handle_positions``); a test checks them against MuJoCo's kinematics at random joint values.

T = 200 (the reference code's), not the 100 of the paper's Table B.1: with moves of 0.03 m (with
coarser ones the fingers miss the 4 cm handle bars too often) the three doors take the scripted
controller ~155-170 steps (~160-185 with 5% random actions), so 100 could not be solved at all.

Scripted demonstrations (``scripted_demo``, for behaviour cloning): a closed-loop controller. For
the first door (in task order) not yet near its goal it goes to a point 0.11 m in front of the
handle, turns the hand to face the door (turned up to 0.35 rad further outwards: the hinge
cabinet's handle is at the arm's reach), opens the gripper, comes in until the bar is between the
fingers, closes them and carries the bar along the door's path (the arc about the hinge, turning
the hand loosely with the door; a line for the slide cabinet) to the goal value; then lets go,
backs out along the hand's axis and up, and goes to the next door. It runs on a copy of the
simulation, so the actions replay exactly. It does not no-op to let a door coast to its goal
(it did until session 7): the state has no velocities, so a policy cloned from the demos took the
no-op where nothing moved and repeated it to the end of the episode; the one no-op left waits for
opening fingers, which the state shows (none in the 60 noise-free demos below). Over 60 seeds
(default start jitter) the noise-free controller succeeded 60/60 in 154-168 steps; with 5% random
actions 20 of 20 noisy demos succeeded within T, in 160-186 steps (``scripted_demo`` falls back to
a noise-free one if a noisy one misses).

Rendering. ``render_state`` draws the state with MuJoCo's offscreen renderer (backend chosen as in
``pusher_walls``, see :mod:`envs.mujoco_render`) from behind the robot's right shoulder. The state
has no joint angles, so the arm's pose is solved from the hand's pose by damped least squares,
from the nearest of five fixed postures (so one state always gets the same picture). To stay
fast in software GL the picture shows the kitchen's collision geometry in flat colours (the visual
meshes have ~140k triangles): slide cabinet blue, microwave red, hinge cabinet green, counter and
walls grey, the arm white. The goal is drawn twice: a translucent yellow bar at each of the goal's
handle positions, and a strip along the bottom with one bar per door in task order (blue, red,
green), filled as far as the door is open over its range (green once done), the goal's value as a
yellow tick. If no GL context can be made, a schematic front view (doors as rectangles, handles
as bars, the hand as a dot, the same strip) is drawn with OpenCV instead (``render_backend`` as
in ``pusher_walls``).

Speed, measured on this machine (2 CPU cores shared with other jobs; software EGL): ~850 env
steps/s (random actions and scripted demos alike), ~7 ms per reset, ~3-4.5 ms per 128x128
``render_state`` image (arm solve ~0.5 ms of it), ~0.5 s to build the env.
"""

from __future__ import annotations

import copy
import importlib.util
import math
import os
import warnings

import cv2
import gymnasium as gym
import numpy as np

from .base import (
    GoalEnv,
    check_jitter,
    check_positive_int,
    check_render_mode,
    check_reset_options,
    discrete_action,
    done_in_order,
)
from .mujoco_render import RendererCache, mujoco


def kitchen_model_path() -> str:
    """The Franka kitchen MJCF of the installed ``gymnasium-robotics`` (the package is not imported:
    its ``__init__`` registers every gymnasium-robotics env)."""
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("the kitchen env needs the gymnasium-robotics package "
                          "(pip install 'gymnasium-robotics>=1.4')")
    path = os.path.join(list(spec.submodule_search_locations)[0], "envs", "assets", "kitchen_franka",
                        "kitchen_assets", "kitchen_env_model.xml")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"gymnasium-robotics has no Franka kitchen model at {path}")
    return path


# -- layout ----------------------------------------------------------------------------------------
#: the kitchen frame's origin in world coordinates (states hold hand positions relative to it)
ORIGIN = np.array([-0.3, 0.4, 2.2])
#: where the mocap target may go, world coordinates (x, y, z) low and high
WORKSPACE = np.array([[-0.95, -0.05, 1.65], [0.45, 0.80, 2.85]])
LAG = 0.03                    # the target stays within this of the hand, per axis
POSTURE_KP = (2, 2, 2, 2, 1, 1, 1)     # N m/rad: the arm's weak hold of its start posture
TORQUESCALE = 5.0             # the weld's weight of orientation against position errors
YAW_MAX = math.pi / 2
TIMESTEP = 0.002

TASKS = ("slide cabinet", "microwave", "hinge cabinet")
DOOR_JOINTS = ("slide_cabinet", "microwave", "right_hinge_cabinet")
HANDLE_SITES = ("slide_site", "microhandle_site", "hinge_site2")
#: the gymnasium-robotics kitchen's targets for the three doors
DOOR_TARGETS = (0.37, -0.75, 1.45)
SUBTASK_TOL = np.array([0.05, 0.15, 0.15])
#: where each door's joint may be (the model's ranges)
DOOR_RANGES = np.array([[0.0, 0.44], [-2.094, 0.0], [0.0, 1.57]])

HAND, YAW, GRIP, DOORS = slice(0, 3), 3, 4, slice(5, 8)
STATE_DIM = 8

#: the start: the keyframe's arm, gripper open, doors closed (the hand part is read from the model)
_START_TAIL = (0.0, 1.0, 0.0, 0.0, 0.0)
#: the goal: doors at their targets; the arm where the scripted demo ends, holding the hinge door's handle
DEFAULT_GOAL = (0.134, -0.010, 0.399, 0.67, 0.59) + DOOR_TARGETS

NOOP = 13
CLOSE, OPEN, ROT_CCW, ROT_CW = 27, 28, 29, 30
N_ACTIONS = 31
MOVES = np.array([(dx, dy, dz) for dz in (-1, 0, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], dtype=np.float64)


def move_index(dx: int, dy: int, dz: int) -> int:
    """The action that moves the hand by (dx, dy, dz) steps, each in {-1, 0, 1}."""
    return 9 * (int(dz) + 1) + 3 * (int(dy) + 1) + (int(dx) + 1)


def _rotz_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _build_model() -> tuple:
    """The gymnasium-robotics kitchen edited for end-effector control (see the module docstring).

    Returns ``(model, home_qpos, hand_pos, hand_quat)``: the keyframe's full qpos and the hand
    site's pose there (world)."""
    spec = mujoco.MjSpec.from_file(kitchen_model_path())
    spec.nuserdata = 1                                   # userdata[0]: the commanded yaw
    arm_acts = [a for a in spec.actuators if a.target.startswith("robot:panda0_joint")]
    for a, kp in zip(arm_acts, POSTURE_KP):
        a.gainprm[0] = kp                                # weak posture hold (only steadies the elbow)
        a.biasprm[1] = -kp
    for i in range(1, 8):
        spec.body(f"panda0_link{i}").gravcomp = 1.0
    for j in spec.joints:
        if j.name.startswith("robot:panda0_joint"):
            j.damping = [10.0, 0.0, 0.0]
        elif j.name.startswith("robot:panda0_finger"):
            j.damping = [10.0, 0.0, 0.0]
            j.armature = 0.1
    for name in DOOR_JOINTS + ("left_hinge_cabinet",):
        j = spec.joint(name)
        j.solref_limit = [0.004, 1.0]
        j.solimp_limit = [0.95, 0.99, 0.001, 0.5, 2.0]
    for g in spec.geoms:
        if g.parent.name.startswith("panda0") and (g.contype or g.conaffinity):
            g.priority = 1
            g.solref = [0.005, 1.0]
            g.solimp = [0.95, 0.99, 0.001, 0.5, 2.0]
            if "finger" in g.parent.name:   # a handle bar held in the fingers turns freely about its axis
                g.condim = 3
                g.friction = [1.0, 0.005, 0.0001]
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.quality.numslices = 8
    spec.visual.quality.numstacks = 4
    spec.visual.global_.offwidth = spec.visual.global_.offheight = 512
    for t in spec.textures:                              # no skybox
        if t.type == mujoco.mjtTexture.mjTEXTURE_SKYBOX:
            spec.delete(t)
            break
    target = spec.worldbody.add_body(name="hand_target", mocap=True)
    target.add_site(name="hand_target", size=[0.005, 0, 0], group=5)
    # a site-to-site weld aligns the two sites' frames (the mocap pose is set at every reset)
    weld = spec.add_equality(name="hand_weld", type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_SITE,
                      name1="end_effector", name2="hand_target", solref=[0.01, 1.0])
    weld.data = [0.0] * 10 + [TORQUESCALE, 0.0]
    model = spec.compile()
    model.opt.timestep = TIMESTEP
    # the hand's pose at the keyframe: the mocap target's start
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    mujoco.mj_kinematics(model, d)
    ee = model.site("end_effector").id
    hand_pos = d.site_xpos[ee].copy()
    hand_quat = np.zeros(4)
    mujoco.mju_mat2Quat(hand_quat, d.site_xmat[ee])
    home = d.qpos.copy()
    return model, home, hand_pos, hand_quat


# colours of the rendered picture (RGBA; collision geometry in flat colours)
_RGBA = {"slidecabinet": (0.25, 0.45, 0.85, 1.0), "microwave": (0.85, 0.30, 0.25, 1.0),
         "hingecabinet": (0.25, 0.65, 0.35, 1.0), "panda": (0.93, 0.93, 0.90, 1.0),
         "counters1": (0.62, 0.58, 0.54, 1.0), "backwall": (0.80, 0.79, 0.76, 1.0),
         "oven": (0.50, 0.50, 0.52, 1.0), "kettle": (0.35, 0.35, 0.38, 1.0)}
_GOAL_RGBA = (1.0, 0.85, 0.1, 0.55)
_DOOR_RGB = [tuple(int(255 * c) for c in _RGBA[k][:3]) for k in ("slidecabinet", "microwave", "hingecabinet")]
_RENDER_GROUP = 2
#: the free camera of ``render_state``: behind the robot's right shoulder, looking at the kitchen
CAMERA = {"lookat": (-0.25, 0.50, 2.15), "distance": 2.3, "azimuth": 110.0, "elevation": -30.0}
IK_ITERATIONS = 40
#: start postures of the drawing's arm solve (arm joints at the slide, microwave and hinge handles, from
#: the scripted demo); the solve starts from the one (or the start posture) whose hand is nearest
IK_SEEDS = ((0.678, -0.228, -0.838, -1.776, 0.339, 1.636, -0.546), (-1.28, -1.569, 2.135, -1.379, -1.807, 1.04, 2.8),
            (-0.9, -1.36, 2.436, -1.473, -1.148, 0.596, 2.603), (-1.143, 0.53, 2.218, -1.713, -1.646, 1.033, 1.227))


class Kitchen(GoalEnv):
    """Open the slide cabinet, the microwave and the hinge cabinet in order. Kwargs: ``goal`` (8
    numbers, or the 3 door values), ``start`` (8 numbers), ``start_jitter`` (m, on the hand's start
    position), ``n_substeps``, ``step_size``, ``rot_step``, ``render_mode``, ``render_backend``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}
    label_instructions = (
        "A robot arm (white) must open three things in order: first slide the blue cabinet door at the "
        "top right sideways, then open the red microwave door (bottom left), then swing open the right "
        "door of the green cabinet (top left). Yellow bars show where the handles must end up; the bars "
        "at the bottom show how far each door is open (blue, red, green, in that order; the yellow tick "
        "is the goal). In which picture is the robot further along: more doors done in that order, then "
        "the next door opened further, then the hand closer to that door's handle?")

    max_episode_steps = 200
    goal_dim = STATE_DIM
    success_radius = None
    stage_bonus = 3.0

    def __init__(self, goal=DEFAULT_GOAL, start=None, start_jitter: float = 0.01, n_substeps: int = 20,
                 step_size: float = 0.03, rot_step: float = 0.2, render_mode: str | None = None,
                 render_backend: str = "auto"):
        if render_backend not in ("auto", "mujoco", "cv2"):
            raise ValueError(f"render_backend must be 'auto', 'mujoco' or 'cv2', got {render_backend!r}")
        self.render_mode = check_render_mode(render_mode)
        self.render_backend = render_backend
        self.n_substeps = check_positive_int("n_substeps", n_substeps)
        self.step_size = self._check_number("step_size", step_size, 0.005, 0.1)
        self.rot_step = self._check_number("rot_step", rot_step, 0.01, 1.0)
        self.start_jitter = check_jitter(start_jitter, at_most=0.05)

        self.model, self._home_qpos, self._hand_home, self._hand_quat = _build_model()
        m = self.model
        self.data = mujoco.MjData(m)
        self._ee = m.site("end_effector").id
        self._door_qadr = np.array([m.joint(n).qposadr[0] for n in DOOR_JOINTS])
        self._finger_qadr = np.array([m.joint(f"robot:panda0_finger_joint{i}").qposadr[0] for i in (1, 2)])
        self._arm_dofs = np.array([m.joint(f"robot:panda0_joint{i}").dofadr[0] for i in range(1, 8)])
        self._arm_qadr = np.array([m.joint(f"robot:panda0_joint{i}").qposadr[0] for i in range(1, 8)])
        self._arm_range = np.array([m.joint(f"robot:panda0_joint{i}").range for i in range(1, 8)])
        self._finger_act = np.array([i for i in range(m.nu) if "finger" in m.actuator(i).name])
        self._arm_act = np.array([i for i in range(m.nu) if "finger" not in m.actuator(i).name])
        self._hand_axis0 = self._approach_yaw(self._hand_quat)
        self._init_door_kinematics()
        self._ws_lo, self._ws_hi = WORKSPACE[0] - ORIGIN, WORKSPACE[1] - ORIGIN

        self.start_state = np.concatenate([np.round(self._hand_home - ORIGIN, 4), _START_TAIL])
        self._goal = self._validate_state("goal", goal, allow_doors_only=True)
        self.start = self.start_state.copy() if start is None else self._validate_state("start", start)
        self._check_start_jitter(self.start, self.start_jitter)

        lo = np.concatenate([self._ws_lo - 0.1, [-YAW_MAX - 0.5, -0.1], DOOR_RANGES[:, 0] - 0.2]).astype(np.float32)
        hi = np.concatenate([self._ws_hi + 0.1, [YAW_MAX + 0.5, 1.5], DOOR_RANGES[:, 1] + 0.2]).astype(np.float32)
        self._obs_lo, self._obs_hi = lo, hi
        box = gym.spaces.Box(lo, hi, dtype=np.float32)
        self.observation_space = gym.spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        self.action_space = gym.spaces.Discrete(N_ACTIONS)

        self._render_cache = RendererCache(m, max_geom=400)
        self._render_data: mujoco.MjData | None = None
        self._scene_option: mujoco.MjvOption | None = None
        self._camera: mujoco.MjvCamera | None = None
        self._gl_failed: str | None = None
        self._set_start(self.data, self.start)

    # -- validation ---------------------------------------------------------------------------
    @staticmethod
    def _check_number(name: str, value, lo: float, hi: float) -> float:
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a number in [{lo}, {hi}], got {value!r}") from None
        if not (math.isfinite(v) and lo <= v <= hi):
            raise ValueError(f"{name} must be a number in [{lo}, {hi}], got {value!r}")
        return v

    def _validate_state(self, name: str, value, allow_doors_only: bool = False) -> np.ndarray:
        what = "8 finite numbers (hand x, y, z, yaw, gripper, slide, microwave, hinge)" + \
            (" or 3 (slide, microwave, hinge)" if allow_doors_only else "")
        try:
            s = np.asarray(value, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be {what}, got {value!r}") from None
        if allow_doors_only and s.shape == (3,):
            s = np.concatenate([np.asarray(DEFAULT_GOAL[:5]), s])
        if s.shape != (STATE_DIM,) or not np.all(np.isfinite(s)):
            raise ValueError(f"{name} must be {what}, got {value!r}")
        if np.any(s[HAND] < self._ws_lo - 1e-9) or np.any(s[HAND] > self._ws_hi + 1e-9):
            raise ValueError(f"{name}: the hand at {tuple(s[HAND].round(4).tolist())} is outside the workspace "
                             f"{tuple(self._ws_lo.round(3).tolist())} .. {tuple(self._ws_hi.round(3).tolist())} "
                             "(kitchen frame)")
        if abs(s[YAW]) > YAW_MAX + 1e-9:
            raise ValueError(f"{name}: yaw must be in [-pi/2, pi/2], got {s[YAW]!r}")
        if not 0.0 <= s[GRIP] <= 1.2:
            raise ValueError(f"{name}: gripper opening must be in [0, 1.2], got {s[GRIP]!r}")
        for i, task in enumerate(TASKS):
            lo, hi = DOOR_RANGES[i]
            if not lo - 1e-9 <= s[5 + i] <= hi + 1e-9:
                raise ValueError(f"{name}: the {task} joint must be in [{lo}, {hi}], got {s[5 + i]!r}")
        return s

    def _check_start_jitter(self, start: np.ndarray, jitter: float) -> None:
        if np.any(start[HAND] - jitter < self._ws_lo - 1e-9) or np.any(start[HAND] + jitter > self._ws_hi + 1e-9):
            raise ValueError(f"start: the hand with start_jitter={jitter} leaves the workspace")

    # -- door kinematics (exact, from the model) ------------------------------------------------------
    def _init_door_kinematics(self) -> None:
        m = self.model
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        d.qpos[self._door_qadr] = 0.0
        mujoco.mj_kinematics(m, d)
        self._door_slide = np.zeros(3, dtype=bool)
        self._door_axis = np.zeros((3, 3))
        self._door_anchor = np.zeros((3, 3))
        self._handle0 = np.zeros((3, 3))
        self._door_yaw0 = np.zeros(3)
        self._base = d.xpos[m.body("panda0_link0").id].copy()    # the arm's base (world)
        for i, (jn, sn) in enumerate(zip(DOOR_JOINTS, HANDLE_SITES)):
            j = m.joint(jn).id
            self._door_slide[i] = m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE
            self._door_axis[i] = d.xaxis[j]
            self._door_anchor[i] = d.xanchor[j] - ORIGIN
            self._handle0[i] = d.site_xpos[m.site(sn).id] - ORIGIN
            b = m.jnt_bodyid[j]
            xmat = d.xmat[b].reshape(3, 3)
            self._door_yaw0[i] = math.atan2(xmat[1, 0], xmat[0, 0])   # the door's facing at q = 0

    def handle_positions(self, state: np.ndarray) -> np.ndarray:
        """(..., 3, 3): the three handles' centres (kitchen frame) in ``state`` (batched), from the
        door joints alone (rigid single-joint kinematics, see the module docstring)."""
        q = np.asarray(state, dtype=np.float64)[..., DOORS]
        out = np.empty(q.shape[:-1] + (3, 3))
        for i in range(3):
            qi = q[..., i:i + 1]
            if self._door_slide[i]:
                out[..., i, :] = self._handle0[i] + qi * self._door_axis[i]
            else:  # Rodrigues' rotation of (handle - anchor) about the axis by q
                k, r = self._door_axis[i], self._handle0[i] - self._door_anchor[i]
                c, s = np.cos(qi), np.sin(qi)
                out[..., i, :] = self._door_anchor[i] + r * c + np.cross(k, r) * s + k * np.dot(k, r) * (1 - c)
        return out

    def door_yaw(self, i: int, q: float) -> float:
        """The hand yaw (state convention) that faces door ``i`` at joint value ``q`` (hinged doors)."""
        return float(self._door_yaw0[i] + (0.0 if self._door_slide[i] else q) - self._hand_axis0)

    # -- simulation -----------------------------------------------------------------------------
    @staticmethod
    def _approach_yaw(quat: np.ndarray) -> float:
        """The yaw of a hand orientation: the heading of its approach (z) axis, 0 along +y."""
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, quat)
        z = mat.reshape(3, 3)[:, 2]
        return math.atan2(-z[0], z[1])

    def _set_target_yaw(self, data: mujoco.MjData, yaw: float) -> None:
        yaw = float(np.clip(yaw, -YAW_MAX, YAW_MAX))
        data.userdata[0] = yaw
        q = np.zeros(4)
        mujoco.mju_mulQuat(q, _rotz_quat(yaw), self._hand_quat)
        data.mocap_quat[0] = q

    def _set_grip(self, data: mujoco.MjData, opening: float) -> None:
        data.ctrl[self._finger_act] = 0.04 * float(np.clip(opening, 0.0, 1.0))

    def _set_start(self, data: mujoco.MjData, s: np.ndarray) -> None:
        """The keyframe, the doors at ``s``'s, then the hand driven to ``s``'s pose and settled."""
        m = self.model
        mujoco.mj_resetDataKeyframe(m, data, 0)
        data.qpos[self._door_qadr] = s[DOORS]
        data.ctrl[self._arm_act] = self._home_qpos[self._arm_qadr]
        data.mocap_pos[0] = self._hand_home
        self._set_target_yaw(data, 0.0)
        self._set_grip(data, 1.0 if s[GRIP] >= 0.5 else 0.0)
        mujoco.mj_forward(m, data)
        target = s[HAND] + ORIGIN
        n = max(1, int(math.ceil(np.max(np.abs(target - self._hand_home)) / self.step_size)))
        for k in range(1, n + 1):          # a straight line from the start pose, one step at a time
            data.mocap_pos[0] = self._hand_home + (target - self._hand_home) * k / n
            self._set_target_yaw(data, s[YAW] * k / n)
            mujoco.mj_step(m, data, nstep=self.n_substeps)
        mujoco.mj_step(m, data, nstep=120)  # settle (0.24 s)
        data.time = 0.0

    def _advance(self, data: mujoco.MjData, action: int) -> None:
        """One env step on ``data``: move the target (or the gripper, or the yaw), then the physics."""
        if action < 27:
            hand = data.site_xpos[self._ee]
            t = data.mocap_pos[0] + MOVES[action] * self.step_size
            t = np.clip(t, hand - LAG, hand + LAG)
            data.mocap_pos[0] = np.clip(t, WORKSPACE[0], WORKSPACE[1])
        elif action == CLOSE:
            self._set_grip(data, 0.0)
        elif action == OPEN:
            self._set_grip(data, 1.0)
        else:
            self._set_target_yaw(data, data.userdata[0] + (self.rot_step if action == ROT_CCW else -self.rot_step))
        mujoco.mj_step(self.model, data, nstep=self.n_substeps)

    def _read(self, data: mujoco.MjData) -> np.ndarray:
        s = np.empty(STATE_DIM)
        s[HAND] = data.site_xpos[self._ee] - ORIGIN
        z = data.site_xmat[self._ee].reshape(3, 3)[:, 2]
        s[YAW] = (math.atan2(-z[0], z[1]) - self._hand_axis0 + math.pi) % (2 * math.pi) - math.pi
        s[GRIP] = (data.qpos[self._finger_qadr[0]] + data.qpos[self._finger_qadr[1]]) / 0.08
        s[DOORS] = data.qpos[self._door_qadr]
        return np.round(s, 4) + 0.0  # + 0.0 turns -0.0 into 0.0

    def _achieved(self) -> np.ndarray:
        return self._read(self.data)

    def _obs(self) -> dict[str, np.ndarray]:
        return self._state_obs(np.clip(self._achieved().astype(np.float32), self._obs_lo, self._obs_hi))

    def _info(self, obs) -> dict:
        a = obs["achieved_goal"]
        k = int(self.subtasks_done(a, self._goal))
        return {"is_success": bool(self.is_success(a, self._goal)), "subtasks_done": k,
                "subtask_fraction": k / 3.0}

    # -- gymnasium API --------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset to the (jittered) start. ``options`` may set ``goal`` and/or ``start`` for this and
        later episodes (validated like the constructor kwargs)."""
        super().reset(seed=seed)
        options = check_reset_options(options)
        if "goal" in options:
            self._goal = self._validate_state("goal", options["goal"], allow_doors_only=True)
        if "start" in options:
            start = self._validate_state("start", options["start"])
            self._check_start_jitter(start, self.start_jitter)
            self.start = start
        s = self.start.copy()
        if self.start_jitter > 0:
            s[HAND] += self.np_random.uniform(-self.start_jitter, self.start_jitter, size=3)
        self._set_start(self.data, s)
        obs = self._obs()
        return obs, self._info(obs)

    def step(self, action):
        a = discrete_action(action, N_ACTIONS)
        self._advance(self.data, a)
        obs = self._obs()
        info = self._info(obs)
        return obs, float(info["is_success"]), False, False, info

    # -- batched task functions -----------------------------------------------------------------
    def _done(self, a: np.ndarray, g: np.ndarray) -> np.ndarray:
        """(..., 3): each door within its ``SUBTASK_TOL`` of the goal's."""
        return np.abs(a[..., DOORS] - g[..., DOORS]) < SUBTASK_TOL

    def subtasks_done(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """How many doors are done in order (slide, microwave, hinge): 0..3, batched."""
        a = np.asarray(achieved, dtype=np.float64)
        g = np.asarray(goal, dtype=np.float64)
        return done_in_order(self._done(a, g))

    def subtask_fraction(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """``subtasks_done`` / 3: the fraction of the sequence done, batched."""
        return self.subtasks_done(achieved, goal) / 3.0

    def is_success(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """All three doors within ``SUBTASK_TOL`` of the goal's (the arm part is ignored)."""
        a = np.asarray(achieved, dtype=np.float64)
        g = np.asarray(goal, dtype=np.float64)
        return self._done(a, g).all(-1)

    def oracle_distance(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The paper's staged kitchen reward (Eq. A.1) as a distance; see the module docstring."""
        a = np.asarray(achieved, dtype=np.float64)
        g = np.asarray(goal, dtype=np.float64)
        a, g = np.broadcast_arrays(a, g)
        stage = np.minimum(done_in_order(self._done(a, g)), 2)
        handles = self.handle_positions(a)
        d = np.zeros(a.shape[:-1])
        for i in range(3):
            term = (np.linalg.norm(a[..., HAND] - handles[..., i, :], axis=-1)
                    + np.abs(g[..., 5 + i] - a[..., 5 + i]) + self.stage_bonus * (2 - i))
            d = np.where(stage == i, term, d)
        return d

    # -- scripted demonstrations ------------------------------------------------------------------
    #: the controller moves on to the next door once this one is within this of its goal (the door's
    #: momentum carries it a little further)
    DEMO_TOL = 0.6 * SUBTASK_TOL
    STANDOFF = 0.11     # the approach point's distance in front of a handle, along the hand's axis
    #: the hand faces the door turned by up to this towards pointing away from the robot's base: the
    #: hinge cabinet's handle is at the arm's reach, and a hand pointing outwards reaches further
    YAW_REACH = 0.35

    def _back(self, yaw: float) -> np.ndarray:
        """The horizontal unit vector pointing back out of a hand with this yaw (minus its approach axis)."""
        a = yaw + self._hand_axis0
        return np.array([math.sin(a), -math.cos(a), 0.0])

    def _toward(self, hand: np.ndarray, target: np.ndarray) -> int:
        """The move (or the no-op) that brings the hand closest to ``target``."""
        return int(np.argmin(np.linalg.norm(hand + MOVES * self.step_size - target, axis=-1)))

    def _demo_action(self, data: mujoco.MjData, goal: np.ndarray, dirs: np.ndarray) -> int | None:
        """The controller's action in ``data`` (None once every door is at its goal). ``dirs``: the
        sign of each door's way to its goal when the demo began (a door carried a little past its
        goal by its momentum, but within ``SUBTASK_TOL``, is left there)."""
        s = self._read(data)
        hand, q = s[HAND], s[DOORS]
        err = goal[DOORS] - q
        finished = (np.abs(err) < self.DEMO_TOL) | ((err * dirs < 0) & (np.abs(err) < 0.9 * SUBTASK_TOL))
        todo = np.flatnonzero(~finished)
        if len(todo) == 0:
            return None
        i = int(todo[0])
        handles = self.handle_positions(s)
        closed = bool(data.ctrl[self._finger_act[0]] < 0.02)
        yaw_cmd = float(data.userdata[0])
        # first get clear of any other handle the hand is still at: let go, wait for the fingers to
        # open, back straight out along the hand's axis (the bar slides out between the fingers), then
        # also up
        for j in range(3):
            v = hand - handles[j]
            dist = float(np.linalg.norm(v))
            if j != i and dist < 0.15:
                n = self._back(float(s[YAW]))
                if dist < 0.07:
                    if closed:
                        return OPEN
                    if s[GRIP] < 0.8:
                        return NOOP
                    return self._toward(hand, handles[j] + (max(float(v @ n), 0.0) + self.step_size) * n)
                return self._toward(hand, hand + self.step_size * (n + np.array([0.0, 0.0, 1.0])))
        h = handles[i]
        # never a no-op to let a door coast: the state has no velocities, so a policy cloned from it
        # cannot tell coasting from settled and repeats the no-op forever (behaviour cloning measured
        # 0.0 success with one, bench/results/README.md)
        return self._demo_door(i, hand, h, q[i], float(err[i]), closed, float(s[YAW]), yaw_cmd)

    def _demo_rotate(self, yaw_cmd: float, want: float) -> int | None:
        if abs(want - yaw_cmd) > 0.75 * self.rot_step:
            return ROT_CCW if want > yaw_cmd else ROT_CW
        return None

    def _demo_door(self, i, hand, h, q, err, closed, yaw, yaw_cmd) -> int:
        """Grasp door i's handle bar and carry it along the door's path (an arc, or a line for the
        slide cabinet) to the goal value. ``yaw``: the hand's, ``yaw_cmd``: the commanded one."""
        face = self.door_yaw(i, q)
        out = h + ORIGIN - self._base
        outward = math.atan2(-out[0], out[1]) - self._hand_axis0
        want_yaw = face + float(np.clip(outward - face, -self.YAW_REACH, self.YAW_REACH))
        v = hand - h
        if closed and np.linalg.norm(v) < 0.06:       # holding the bar: pull along the path
            # the hand turns with the door, loosely and from the measured yaw (the held door resists
            # the turn, so the command must not wind up far ahead of the hand)
            if abs(want_yaw - yaw) > 0.3 and abs(yaw_cmd - yaw) < 0.5:
                return ROT_CCW if want_yaw > yaw else ROT_CW
            lead = math.copysign(min(abs(err), 0.25), err)
            s = np.zeros(STATE_DIM)
            s[5 + i] = q + lead
            return self._toward(hand, self.handle_positions(s)[i])
        if closed:                                    # closed but not on the bar: let go first
            return OPEN
        n = self._back(want_yaw)                      # the line the hand comes in along
        along = float(v @ n)
        lateral = v - along * n
        off = float(np.linalg.norm(lateral[:2]))
        in_corridor = off < 0.035 and abs(lateral[2]) < 0.03 and -0.02 < along < 0.16
        rot = self._demo_rotate(yaw_cmd, want_yaw)
        if in_corridor and rot is None:               # in front of the bar, facing it: go in
            a = self._toward(hand, h + max(along - self.step_size, 0.0) * n)
            if a == NOOP or np.linalg.norm(v) < 0.02:
                return CLOSE if np.linalg.norm(v) < 0.035 else self._toward(hand, h)
            return a
        standoff = h + self.STANDOFF * n
        if rot is not None and np.linalg.norm(hand - standoff) < 0.06:
            return rot
        if along < self.STANDOFF - 0.03 and np.linalg.norm(v) < 0.25:
            return self._toward(hand, hand + 0.05 * n)   # near the door but not lined up: back off first
        # off to the side (e.g. beside the door's edge): aim further out, so the way swings round it
        return self._toward(hand, h + (self.STANDOFF + (off if off > 0.04 else 0.0)) * n)

    def scripted_demo(self, rng: np.random.Generator, noise: float = 0.05,
                      max_steps: int | None = None) -> list[int]:
        """Actions of one demonstration from the current state: slide cabinet, microwave, hinge cabinet.

        The controller (see the module docstring) runs closed loop on a copy of the simulation (the
        env is not touched) and the actions replay exactly from the current state. With probability
        ``noise`` a step is a random action instead; if a noisy demo misses the step budget (default
        T) a noise-free one is returned. Raises RuntimeError if even that fails.
        """
        def attempt(eps: float, budget: int) -> tuple[list[int], bool]:
            data = copy.copy(self.data)
            actions: list[int] = []
            s = self._read(data)
            dirs = np.sign(self._goal[DOORS] - s[DOORS])
            while not self.is_success(s, self._goal) and len(actions) < budget:
                a = self._demo_action(data, self._goal, dirs)
                if a is None:          # every door within the controller's tolerance: success already
                    break
                if eps > 0 and rng.random() < eps:
                    a = int(rng.integers(N_ACTIONS))
                actions.append(a)
                self._advance(data, a)
                s = self._read(data)
            return actions, bool(self.is_success(s, self._goal))

        return self._demo_or_noise_free(attempt, noise, max_steps)

    # -- rendering --------------------------------------------------------------------------------
    def _prepare_render(self) -> None:
        """Show the collision geometry in flat colours (group 2), hide the rest; the render data."""
        m = self.model
        for g in range(m.ngeom):
            names = []
            b = int(m.geom_bodyid[g])
            while b:
                names.append(m.body(b).name)
                b = int(m.body_parentid[b])
            collide = bool(m.geom_contype[g] or m.geom_conaffinity[g])
            key = next((k for k in _RGBA if any(n.startswith(k) for n in names)), None)
            if key is None and names and collide:
                key = "pedestal"
            m.geom_group[g] = _RENDER_GROUP if (collide and key is not None) else 5
            if m.geom_group[g] == _RENDER_GROUP:
                m.geom_rgba[g] = _RGBA.get(key, (0.55, 0.55, 0.58, 1.0))
                m.geom_matid[g] = -1
        m.light_active[:] = 0
        m.light_active[0] = 1                    # one directional light and the headlight
        m.vis.headlight.ambient[:] = 0.45
        m.vis.headlight.diffuse[:] = 0.45
        m.vis.headlight.specular[:] = 0.0
        self._render_data = d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        seeds = [self._home_qpos[self._arm_qadr]] + [np.clip(q, self._arm_range[:, 0], self._arm_range[:, 1])
                                                     for q in np.array(IK_SEEDS)]
        self._ik_seeds, hands = np.array(seeds), []
        for q in seeds:
            d.qpos[self._arm_qadr] = q
            mujoco.mj_kinematics(m, d)
            hands.append(d.site_xpos[self._ee].copy())
        self._ik_seed_hands = np.array(hands)
        opt = mujoco.MjvOption()
        opt.geomgroup[:] = 0
        opt.geomgroup[_RENDER_GROUP] = 1
        opt.sitegroup[:] = 0
        self._scene_option = opt
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = CAMERA["lookat"]
        cam.distance, cam.azimuth, cam.elevation = CAMERA["distance"], CAMERA["azimuth"], CAMERA["elevation"]
        self._camera = cam

    def _pose_arm(self, d: mujoco.MjData, s: np.ndarray) -> None:
        """Joint angles that put the hand at the state's pose (damped least squares from the nearest of
        a few fixed postures, so a state always gets the same picture); fingers and doors from the state."""
        m = self.model
        target = s[HAND] + ORIGIN
        d.qpos[:] = self._home_qpos
        d.qpos[self._arm_qadr] = self._ik_seeds[np.argmin(np.linalg.norm(self._ik_seed_hands - target, axis=-1))]
        d.qpos[self._door_qadr] = s[DOORS]
        d.qpos[self._finger_qadr] = 0.04 * float(np.clip(s[GRIP], 0.0, 1.0))
        want = np.zeros(4)
        mujoco.mju_mulQuat(want, _rotz_quat(float(s[YAW])), self._hand_quat)
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        cur = np.zeros(4)
        lo, hi = self._arm_range[:, 0], self._arm_range[:, 1]
        for _ in range(IK_ITERATIONS):
            mujoco.mj_kinematics(m, d)
            err_p = target - d.site_xpos[self._ee]
            mujoco.mju_mat2Quat(cur, d.site_xmat[self._ee])
            err_r = np.zeros(3)
            mujoco.mju_subQuat(err_r, want, cur)                 # in the hand's frame
            err_r = d.site_xmat[self._ee].reshape(3, 3) @ err_r   # in the world's, as the Jacobian
            if err_p @ err_p < 1e-6 and err_r @ err_r < 1e-4:
                break
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, jacp, jacr, self._ee)
            J = np.vstack([jacp[:, self._arm_dofs], 0.3 * jacr[:, self._arm_dofs]])
            e = np.concatenate([err_p, 0.3 * err_r])
            dq = J.T @ np.linalg.solve(J @ J.T + 1e-3 * np.eye(6), e)
            dq *= min(1.0, 0.3 / max(float(np.abs(dq).max()), 1e-12))   # at most 0.3 rad a joint per iteration
            d.qpos[self._arm_qadr] = np.clip(d.qpos[self._arm_qadr] + dq, lo, hi)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)

    def render_state(self, achieved: np.ndarray, goal: np.ndarray, size: int = 128) -> np.ndarray:
        """The state (arm, doors) seen from behind the robot, the goal's handles as translucent yellow
        bars, and a strip of the three doors' openings with the goal's as ticks (module docstring)."""
        s = np.asarray(achieved, dtype=np.float64).reshape(-1)[:STATE_DIM]
        g = np.asarray(goal, dtype=np.float64).reshape(-1)[:STATE_DIM]
        size = int(size)
        if self.render_backend != "cv2" and self._gl_failed is None:
            try:
                img = self._render_mujoco(s, g, size)
            except Exception as e:  # no GL context on this machine: draw it instead
                if self.render_backend == "mujoco":
                    raise
                self._gl_failed = f"{type(e).__name__}: {e}"
                warnings.warn(f"kitchen: MuJoCo offscreen rendering unavailable ({self._gl_failed}); "
                              "drawing with OpenCV instead", RuntimeWarning, stacklevel=2)
                img = self._render_cv2(s, g, size)
        else:
            img = self._render_cv2(s, g, size)
        self._draw_strip(img, s, g)
        return img

    def _render_mujoco(self, s: np.ndarray, g: np.ndarray, size: int) -> np.ndarray:
        with self._render_cache.lock:
            renderer = self._render_cache.get(size)
            if self._render_data is None:
                self._prepare_render()
            d = self._render_data
            self._pose_arm(d, s)
            renderer.update_scene(d, camera=self._camera, scene_option=self._scene_option)
            scene = renderer.scene
            scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
            scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            handles = self.handle_positions(g) + ORIGIN
            for i in range(3):
                if scene.ngeom >= scene.maxgeom:
                    break
                mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_CAPSULE,
                                    np.array([0.03, 0.15, 0.0]), handles[i], np.eye(3).reshape(-1),
                                    np.array(_GOAL_RGBA, dtype=np.float32))
                scene.ngeom += 1
            return renderer.render().copy()

    def _draw_strip(self, img: np.ndarray, s: np.ndarray, g: np.ndarray) -> None:
        """Along the bottom: one bar per door (task order), filled to its opening, the goal's as a tick."""
        size = img.shape[0]
        h = max(2, size // 24)
        top = size - 3 * (h + 1) - 1
        img[top:, :] = (30, 30, 32)
        done = self._done(s, g)
        x0, x1 = 2, size - 3
        for i in range(3):
            lo, hi = DOOR_RANGES[i]
            frac = lambda v: float(np.clip((v - lo) / (hi - lo), 0.0, 1.0))   # noqa: E731
            if i == 1:   # the microwave opens towards negative angles
                frac = lambda v: float(np.clip((hi - v) / (hi - lo), 0.0, 1.0))  # noqa: E731
            y0 = top + 1 + i * (h + 1)
            img[y0:y0 + h, x0:x1] = (70, 70, 74)
            fill = x0 + round(frac(s[5 + i]) * (x1 - x0))
            img[y0:y0 + h, x0:fill] = (60, 200, 80) if done[i] else _DOOR_RGB[i]
            tick = x0 + round(frac(g[5 + i]) * (x1 - x0))
            img[y0:y0 + h, max(x0, tick - 1):min(x1, tick + 1)] = (255, 217, 26)

    def _render_cv2(self, s: np.ndarray, g: np.ndarray, size: int) -> np.ndarray:
        """Schematic front view (x across, z up) for machines without GL: the three doors as
        rectangles (their handles as bars, the goal's handles in yellow) and the hand as a dot."""
        img = np.full((size, size, 3), (205, 202, 195), dtype=np.uint8)
        lo, hi = np.array([-0.75, -0.65]), np.array([0.75, 0.75])   # kitchen-frame x, z shown

        def px(p):
            u = (p[0] - lo[0]) / (hi[0] - lo[0]) * size
            v = (hi[1] - p[2]) / (hi[1] - lo[1]) * size
            return round(u), round(v)

        handles = self.handle_positions(s)
        goal_handles = self.handle_positions(g)
        boxes = [((-0.15, 0.20), (0.75, 0.60)), ((-0.80, -0.60), (-0.20, -0.22)), ((-0.70, 0.20), (0.10, 0.60))]
        for i, ((bx0, bz0), (bx1, bz1)) in enumerate(boxes):
            cv2.rectangle(img, px((bx0, 0, bz1)), px((bx1, 0, bz0)), _DOOR_RGB[i], -1)
        for i in range(3):
            for hp, col in ((goal_handles[i], (255, 217, 26)), (handles[i], (60, 60, 64))):
                top, bot = px(hp + [0, 0, 0.13]), px(hp - [0, 0, 0.13])
                cv2.line(img, top, bot, col, max(1, size // 40))
        cv2.circle(img, px(s[HAND]), max(2, size // 25), (245, 245, 240), -1, cv2.LINE_AA)
        cv2.circle(img, px(s[HAND]), max(2, size // 25), (40, 40, 40), 1, cv2.LINE_AA)
        return img

    def close(self):
        """Free this thread's renderers (``RendererCache.close``)."""
        self._render_cache.close()
        super().close()
