"""The tabletop suction machinery shared by the PyBullet envs (``block_stacking``, ``bandu``).

A static table (top at z = 0, half-side ``TABLE_HALF``), rigid objects on it and a kinematic
suction tool (no arm) that hovers at a fixed height and is teleported to a commanded table point.
Each env step is one primitive at ``(x, y) = workspace_half * clip(action, -1, 1)``:

* empty-handed, a *pick*: of the objects whose centre lies within their own pick reach of (x, y)
  on both axes, the one whose top is highest is sucked up: taken out of the dynamics (every link's
  mass set to 0), turned upright (identity orientation) and carried centred under the cup, its
  centre at ``carry_z``. Nothing in reach: the tool just moves there;
* holding an object, a *place*: the object is lowered until its bottom is ``DROP_GAP`` above the
  highest thing under its footprint (the table or the other objects' bounding boxes) and released
  (masses and inertias restored, velocity zero).

Then the physics runs a fixed number of 1/240 s steps, so released objects fall the last
millimetres, settle, topple and rest on each other. ``SuctionEnv`` implements that and the
gymnasium plumbing (reset, step, spaces' action mapping, per-thread render clients, close); a
subclass builds its objects (``_make_objects``), validates goals and starts and supplies the task
functions. State layout: ``[tool x, y, object 0 x, y, z, ..., object n-1 x, y, z, holding]``.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
import pybullet

from .base import GoalEnv, check_reset_options, done_in_order

TABLE_HALF = 0.40
TIMESTEP = 1.0 / 240.0
DROP_GAP = 0.002
FRICTION = 0.6

TABLE_RGBA = (0.86, 0.80, 0.70, 1.0)
TOOL_RGBA = (0.45, 0.45, 0.50, 1.0)
SPOT_RGBA = (0.30, 0.30, 0.34, 1.0)

# the oblique camera in front of the table that both envs render from
VIEW = pybullet.computeViewMatrix((0.0, -0.62, 0.70), (0.0, 0.0, 0.08), (0.0, 0.0, 1.0))
PROJ = pybullet.computeProjectionMatrixFOV(34.0, 1.0, 0.05, 3.0)
VIEW_PROJ = np.array(PROJ).reshape(4, 4).T @ np.array(VIEW).reshape(4, 4).T


@dataclass(frozen=True)
class ObjectSpec:
    """What the primitives need to know of one object (upright, yaw 0)."""

    name: str
    rgb: tuple[int, int, int]
    half: tuple[float, float]    # footprint half-extents on x and y
    bottom: float                # centre height above the object's lowest point (its z resting on the table)
    reach: tuple[float, float]   # pick reach on x and y around its centre


def project(points: np.ndarray, size: int, view_proj: np.ndarray = VIEW_PROJ) -> np.ndarray:
    """Pixel coordinates (..., 2) (column, row) of world points (..., 3) in a size x size render."""
    p = np.asarray(points, np.float64)
    h = np.concatenate([p, np.ones(p.shape[:-1] + (1,))], axis=-1) @ view_proj.T
    ndc = h[..., :2] / h[..., 3:4]
    return np.stack([(ndc[..., 0] + 1.0) * 0.5 * size, (1.0 - ndc[..., 1]) * 0.5 * size], axis=-1)


def action_to_xy(action, workspace_half: float) -> np.ndarray:
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise ValueError(f"action must be 2 finite numbers in [-1, 1], got {action!r}")
    return np.clip(a, -1.0, 1.0) * workspace_half


def xy_to_action(xy, workspace_half: float) -> np.ndarray:
    return np.clip(np.asarray(xy, dtype=np.float64) / workspace_half, -1.0, 1.0).astype(np.float32)


def flat_mesh(polygons: list[np.ndarray]) -> tuple[list, list, list]:
    """A flat-shaded closed triangle mesh (vertices, indices, normals) for ``createVisualShape``.

    ``polygons`` are convex faces (k, 3), counter-clockwise seen from outside; each face gets its
    own vertices so that its normal is its own (TinyRenderer shades per vertex).
    """
    verts, idx, normals = [], [], []
    for poly in polygons:
        poly = np.asarray(poly, np.float64)
        n = np.cross(poly[1] - poly[0], poly[2] - poly[0])
        n = n / np.linalg.norm(n)
        base = len(verts)
        verts += poly.tolist()
        normals += [n.tolist()] * len(poly)
        for k in range(1, len(poly) - 1):
            idx += [base, base + k, base + k + 1]
    return verts, idx, normals


def extrude(polygon: np.ndarray, z0: float, z1: float) -> list[np.ndarray]:
    """Faces of a vertical prism over a polygon (k, 2), from z0 to z1. The polygon is counter-clockwise
    and star-shaped about its vertices' mean (a star is): the caps are fanned from that point."""
    poly = np.asarray(polygon, np.float64)
    c = poly.mean(0)
    k = len(poly)
    faces = []
    for i in range(k):
        a, b = poly[i], poly[(i + 1) % k]
        faces.append(np.array([[*c, z1], [*a, z1], [*b, z1]]))            # top (fan)
        faces.append(np.array([[*c, z0], [*b, z0], [*a, z0]]))            # bottom
        faces.append(np.array([[*a, z0], [*b, z0], [*b, z1], [*a, z1]]))  # side
    return faces


class Scene:
    """One PyBullet DIRECT client: the table and, for rendering (``visual_only``), the tool.

    Objects are added with ``add``; each is one multibody (its base and any fixed links).
    """

    def __init__(self, visual_only: bool):
        self.client = pybullet.connect(pybullet.DIRECT)
        self.visual_only = visual_only
        self._build()

    def rebuild(self, make_objects) -> None:
        """Empty the world (``resetSimulation``) and build it again as new: the table, then the
        objects ``make_objects(scene)`` adds. What follows replays exactly as in a new client."""
        pybullet.resetSimulation(physicsClientId=self.client)
        self._build()
        make_objects(self)

    def _build(self) -> None:
        c = self.client
        pybullet.setGravity(0, 0, -9.81, physicsClientId=c)
        pybullet.setTimeStep(TIMESTEP, physicsClientId=c)
        self.objects: list[int] = []
        self.links: list[list[int]] = []       # per object: -1 (base) and its link indices
        self.masses: list[list[float]] = []    # per object, per link
        self.inertia: list[list[tuple]] = []   # per object, per link (local inertia diagonals)
        self.table = self.box((TABLE_HALF, TABLE_HALF, 0.02), TABLE_RGBA, (0, 0, -0.02))
        if self.visual_only:
            self.tool = self.cylinder(0.015, 0.03, TOOL_RGBA, (0, 0, 0), collide=False)
            self.rod = self.cylinder(0.006, 0.10, TOOL_RGBA, (0, 0, 0), collide=False)
            self.spot = self.cylinder(0.010, 0.001, SPOT_RGBA, (0, 0, 0), collide=False)
            self.plumb = self.cylinder(0.0015, 1.0, SPOT_RGBA, (0, 0, 0), collide=False)
        else:
            pybullet.changeDynamics(self.table, -1, lateralFriction=FRICTION, restitution=0.0, physicsClientId=c)

    # -- bodies (collision shapes only outside visual-only scenes) ---------------------------------
    def body(self, vis: int, col: int, pos, mass: float = 0.0, **links) -> int:
        return pybullet.createMultiBody(mass if col >= 0 else 0.0, col, vis, pos, physicsClientId=self.client,
                                        **links)

    def box(self, half, rgba, pos, mass: float = 0.0, collide: bool = True) -> int:
        c = self.client
        vis = pybullet.createVisualShape(pybullet.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=c)
        col = (pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half, physicsClientId=c)
               if collide and not self.visual_only else -1)
        return self.body(vis, col, pos, mass)

    def cylinder(self, radius, length, rgba, pos, mass: float = 0.0, collide: bool = True) -> int:
        c = self.client
        vis = pybullet.createVisualShape(pybullet.GEOM_CYLINDER, radius=radius, length=length, rgbaColor=rgba,
                                         physicsClientId=c)
        col = (pybullet.createCollisionShape(pybullet.GEOM_CYLINDER, radius=radius, height=length,
                                             physicsClientId=c)
               if collide and not self.visual_only else -1)
        return self.body(vis, col, pos, mass)

    def mesh_visual(self, faces: list[np.ndarray], rgba) -> int:
        verts, idx, normals = flat_mesh(faces)
        return pybullet.createVisualShape(pybullet.GEOM_MESH, vertices=verts, indices=idx, normals=normals,
                                          rgbaColor=rgba, physicsClientId=self.client)

    def convex(self, points: np.ndarray) -> int:
        """A convex-hull collision shape of the points (n, 3)."""
        return pybullet.createCollisionShape(pybullet.GEOM_MESH, vertices=np.asarray(points).tolist(),
                                             physicsClientId=self.client)

    def add(self, body: int) -> int:
        """Register a body as the next object: friction, and its masses/inertias for the primitives."""
        c = self.client
        links = [-1] + list(range(pybullet.getNumJoints(body, physicsClientId=c)))
        self.objects.append(body)
        self.links.append(links)
        if not self.visual_only:
            for link in links:
                pybullet.changeDynamics(body, link, lateralFriction=FRICTION, restitution=0.0, physicsClientId=c)
            info = [pybullet.getDynamicsInfo(body, link, physicsClientId=c) for link in links]
            self.masses.append([i[0] for i in info])
            self.inertia.append([i[2] for i in info])
        return body

    # -- queries and changes of one object -------------------------------------------------------
    def pos(self, i: int) -> np.ndarray:
        return np.array(pybullet.getBasePositionAndOrientation(self.objects[i], physicsClientId=self.client)[0])

    def aabb(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """The bounding box of object i, all its links."""
        boxes = [pybullet.getAABB(self.objects[i], link, physicsClientId=self.client) for link in self.links[i]]
        return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)

    def set_pose(self, i: int, pos) -> None:
        c = self.client
        pybullet.resetBasePositionAndOrientation(self.objects[i], pos, (0, 0, 0, 1), physicsClientId=c)
        pybullet.resetBaseVelocity(self.objects[i], (0, 0, 0), (0, 0, 0), physicsClientId=c)

    def freeze(self, i: int) -> None:
        """Take object i out of the dynamics (static while carried)."""
        for link in self.links[i]:
            pybullet.changeDynamics(self.objects[i], link, mass=0.0, physicsClientId=self.client)

    def unfreeze(self, i: int) -> None:
        for link, m, inertia in zip(self.links[i], self.masses[i], self.inertia[i]):
            pybullet.changeDynamics(self.objects[i], link, mass=m, localInertiaDiagonal=inertia,
                                    physicsClientId=self.client)

    def pose_tool(self, tx: float, ty: float, cup_z: float) -> None:
        """The grey cup on its rod at (tx, ty, cup_z), a plumb line down to a dark dot on the table."""
        c = self.client
        pybullet.resetBasePositionAndOrientation(self.tool, (tx, ty, cup_z), (0, 0, 0, 1), physicsClientId=c)
        pybullet.resetBasePositionAndOrientation(self.rod, (tx, ty, cup_z + 0.065), (0, 0, 0, 1), physicsClientId=c)
        pybullet.resetBasePositionAndOrientation(self.spot, (tx, ty, 0.001), (0, 0, 0, 1), physicsClientId=c)
        pybullet.resetBasePositionAndOrientation(self.plumb, (tx, ty, cup_z - 0.5), (0, 0, 0, 1), physicsClientId=c)

    def image(self, size: int) -> np.ndarray:
        _, _, rgba, _, _ = pybullet.getCameraImage(size, size, VIEW, PROJ, shadow=0,
                                                   renderer=pybullet.ER_TINY_RENDERER, physicsClientId=self.client)
        return np.ascontiguousarray(np.asarray(rgba, np.uint8).reshape(size, size, 4)[..., :3])

    def close(self) -> None:
        if self.client is not None and pybullet.isConnected(self.client):
            pybullet.disconnect(self.client)
        self.client = None


class SuctionEnv(GoalEnv):
    """Pick-or-place primitives with a kinematic suction tool over objects on a table.

    A subclass sets ``OBJECTS`` (one ``ObjectSpec`` per object, in state order), ``workspace_half``,
    ``carry_z``, ``cup_z``, implements ``_make_objects(scene)`` (add the bodies to a ``Scene``, visual-only or
    not) and calls ``_init_sim()`` at the end of its ``__init__`` (after ``n_substeps``,
    ``start``, ``start_jitter``, ``_goal`` are set); it validates goals/starts with
    ``_validate_goal`` / ``_validate_start`` (used by ``reset(options=...)``).
    """

    OBJECTS: tuple[ObjectSpec, ...] = ()
    #: the ``info`` key of ``placed`` (how many objects are in place in order)
    placed_info_key: str = "placed"
    workspace_half: float = 0.20
    carry_z: float = 0.20
    cup_z: float = 0.255          # the rendered cup's centre: above the top of any carried object
    #: reset by rebuilding the world instead of ``restoreState`` (which does not restore the contact
    #: caches of multibodies, so an episode with a multibody object would depend on the ones before)
    rebuild_on_reset: bool = False
    in_place_tol: float = 0.02    # an object is in place within this of its goal position (3-D)
    stage_bonus: float = 1.5      # per object still to place: more than any one stage's distance

    # -- layout ----------------------------------------------------------------------------------
    @classmethod
    def state_dim(cls) -> int:
        return 3 + 3 * len(cls.OBJECTS)

    @staticmethod
    def object_slice(i: int) -> slice:
        return slice(2 + 3 * i, 5 + 3 * i)

    # -- to implement ----------------------------------------------------------------------------
    def _make_objects(self, scene: Scene) -> None:
        raise NotImplementedError

    def _validate_goal(self, value) -> np.ndarray:
        raise NotImplementedError

    def _validate_start(self, value, jitter: float) -> np.ndarray:
        raise NotImplementedError

    def _info(self, state: np.ndarray, **extra) -> dict:
        """From the true state (never read back from an image observation)."""
        info = {"is_success": bool(self.is_success(state, self._goal)),
                self.placed_info_key: int(self.placed(state, self._goal)), **extra}
        if self.image_obs:  # the true state, for evaluation and debugging only (never for learning)
            info["state"] = np.asarray(state, dtype=np.float32)
        return info

    # -- demonstrations ------------------------------------------------------------------------
    def scripted_demo(self, rng: np.random.Generator, noise: float = 0.003) -> list[np.ndarray]:
        """Pick each object in state order and place it at its goal (block stacking: red, green, blue;
        Bandu: cylinder, prism, block, star).

        Planned open-loop from the current state: an object already in place (in order) is skipped, a
        held object is first put down (at its goal if it is next, else aside). ``noise`` is the std
        (metres) of Gaussian noise on each commanded point; the default 0.003 is well inside the pick
        reach, the in-place tolerance and Bandu's 1 cm gap in the castle.
        """
        s, g, n = self._achieved(), self._goal, len(self.OBJECTS)
        k = int(self.placed(s, g))
        pos = [s[self.object_slice(i)][:2].copy() for i in range(n)]
        actions = []

        def go(xy):
            xy = np.asarray(xy, np.float64) + (rng.normal(0.0, noise, 2) if noise > 0 else 0.0)
            actions.append(self.xy_to_action(xy))

        if self._held is not None:
            if self._held == k:
                go(g[self.object_slice(k)][:2])
                k += 1
            else:  # put it aside at the free workspace corner farthest from the goal and the objects
                corners = [np.array(c) * (self.workspace_half - 0.03) for c in ((1, 1), (1, -1), (-1, 1), (-1, -1))]
                others = [pos[i] for i in range(n) if i != self._held] + [g[self.object_slice(0)][:2]]
                aside = max(corners, key=lambda c: min(np.linalg.norm(c - o) for o in others))
                go(aside)
                pos[self._held] = aside
        for i in range(k, n):
            go(pos[i])
            go(g[self.object_slice(i)][:2])
        return actions

    # -- batched task functions (the paper's staged distance, Eq. A.2 / A.3) ----------------------
    def _in_place(self, a: np.ndarray, g: np.ndarray) -> np.ndarray:
        """(..., n) booleans: object i within ``in_place_tol`` of the goal's object i (3-D)."""
        return np.stack([np.linalg.norm(a[..., self.object_slice(i)] - g[..., self.object_slice(i)], axis=-1)
                         < self.in_place_tol for i in range(len(self.OBJECTS))], axis=-1)

    # Each takes states or (``image_obs``) image observations, read back with ``state_of``.
    def placed(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """How many objects are in place in state order (each on the ones before): 0..n, batched."""
        a, g = self.as_state(achieved), self.as_state(goal)
        return done_in_order(self._in_place(a, g))

    def subtask_fraction(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """``placed`` / the number of objects."""
        return self.placed(achieved, goal) / len(self.OBJECTS)

    def is_success(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """All objects within ``in_place_tol`` of the goal's (the tool and holding parts are ignored)."""
        a, g = self.as_state(achieved), self.as_state(goal)
        return self._in_place(a, g).all(-1)

    @staticmethod
    def path_distance(p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """How far the tool carries a point from p to q (..., 3): straight here (an env with obstacles overrides)."""
        return np.linalg.norm(np.asarray(p, np.float64) - q, axis=-1)

    def oracle_distance(self, achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """|arm - next| + |next - its goal| + stage_bonus * (objects still to place - 1); 0 when all are placed."""
        a, g = np.broadcast_arrays(self.as_state(achieved), self.as_state(goal))
        n = len(self.OBJECTS)
        k = done_in_order(self._in_place(a, g))
        arm = np.concatenate([a[..., :2], np.full(a.shape[:-1] + (1,), self.carry_z)], axis=-1)
        d = np.zeros(a.shape[:-1])
        for i in range(n):
            o = self.object_slice(i)
            stage = (self.path_distance(arm, a[..., o]) + self.path_distance(a[..., o], g[..., o])
                     + self.stage_bonus * (n - 1 - i))
            d = np.where(k == i, stage, d)
        return d

    # -- simulation ------------------------------------------------------------------------------
    def _init_sim(self) -> None:
        self._sim = Scene(visual_only=False)
        self._make_objects(self._sim)
        self._held: int | None = None
        self._tool = np.array(self.start[:2], np.float64)
        self._render_local = threading.local()
        self._render_scenes: list[Scene] = []
        self._render_lock = threading.Lock()
        self._set_objects(self.start)
        self._settle()
        if not self.rebuild_on_reset:
            self._initial_state = pybullet.saveState(physicsClientId=self._sim.client)

    def _set_objects(self, s: np.ndarray) -> None:
        for i in range(len(self.OBJECTS)):
            x, y, z = s[self.object_slice(i)]
            self._sim.set_pose(i, (x, y, z + 5e-4))

    def _settle(self) -> None:
        for _ in range(self.n_substeps):
            pybullet.stepSimulation(physicsClientId=self._sim.client)

    def _pick(self, x: float, y: float) -> int | None:
        best, best_top = None, -math.inf
        for i, spec in enumerate(self.OBJECTS):
            p = self._sim.pos(i)
            if abs(p[0] - x) < spec.reach[0] and abs(p[1] - y) < spec.reach[1]:
                top = self._sim.aabb(i)[1][2]
                if top > best_top:
                    best, best_top = i, top
        if best is not None:
            self._sim.freeze(best)
            self._sim.set_pose(best, (x, y, self.carry_z))
        return best

    def support_height(self, x: float, y: float, half, skip: int | None = None) -> float:
        """The highest top (0: the table) of the objects whose boxes overlap the footprint ``half``
        (x, y half-extents) centred at (x, y)."""
        support = 0.0
        for i in range(len(self.OBJECTS)):
            if i == skip:
                continue
            (x0, y0, _), (x1, y1, z1) = self._sim.aabb(i)
            if x0 < x + half[0] - 1e-3 and x1 > x - half[0] + 1e-3 and y0 < y + half[1] - 1e-3 \
                    and y1 > y - half[1] + 1e-3:
                support = max(support, z1)
        return support

    def _place(self, x: float, y: float) -> None:
        k = self._held
        spec = self.OBJECTS[k]
        support = self.support_height(x, y, spec.half, skip=k)
        self._sim.set_pose(k, (x, y, support + DROP_GAP + spec.bottom))
        self._sim.unfreeze(k)
        pybullet.resetBaseVelocity(self._sim.objects[k], (0, 0, 0), (0, 0, 0), physicsClientId=self._sim.client)

    def _pick_or_place(self, x: float, y: float) -> str:
        """The primitive at (x, y): a pick empty-handed, else a place; returns which."""
        if self._held is None:
            self._held = self._pick(x, y)
            return "pick"
        self._place(x, y)
        self._held = None
        return "place"

    def _achieved(self) -> np.ndarray:
        n = len(self.OBJECTS)
        s = np.zeros(self.state_dim())
        s[:2] = self._tool
        for i in range(n):
            s[self.object_slice(i)] = self._sim.pos(i)
        s[-1] = 0.0 if self._held is None else 1.0
        return np.round(s, 4) + 0.0  # + 0.0 turns -0.0 into 0.0

    def explore_action(self, rng: np.random.Generator) -> np.ndarray:
        """A random primitive aimed at the objects (``exploration.random_actions env``).

        Uniform table points almost never touch an object (a pick must land within ~4 cm of one: ~4 %
        per cube, and a place on another object within 2 cm: ~1 %), so uniform exploration after a
        breadcrumb hardly ever stacks anything. Here, empty-handed: a pick at a random object, within
        half its pick reach (it always succeeds while the object is in the workspace); holding: a place
        on a random other object (within 1 cm of its centre) or, as often as on any one object, at a
        uniform table point (a put-aside). Read from the simulation, as a robot's object detector would.
        """
        n = len(self.OBJECTS)
        if self._held is None:
            i = int(rng.integers(n))
            xy = self._sim.pos(i)[:2] + rng.uniform(-0.5, 0.5, 2) * np.asarray(self.OBJECTS[i].reach)
        else:
            others = [i for i in range(n) if i != self._held]
            k = int(rng.integers(len(others) + 1))
            if k == len(others):
                xy = rng.uniform(-self.workspace_half, self.workspace_half, 2)
            else:
                xy = self._sim.pos(others[k])[:2] + rng.uniform(-0.01, 0.01, 2)
        return np.clip(self.xy_to_action(xy), -1.0, 1.0).astype(np.float32)

    # -- gymnasium API ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset to the (jittered) start. ``options`` may set ``goal`` and/or ``start`` for this and
        later episodes (validated like the constructor kwargs)."""
        super().reset(seed=seed)
        options = check_reset_options(options)
        if options:
            if "goal" in options:
                self._goal = self._validate_goal(options["goal"])
            if "start" in options:
                self.start = self._validate_start(options["start"], self.start_jitter)
        if self.rebuild_on_reset:
            self._sim.rebuild(self._make_objects)
            self._held = None
        else:
            # the saved state restores bodies, velocities and contact caches: the same start replays exactly
            pybullet.restoreState(self._initial_state, physicsClientId=self._sim.client)
            if self._held is not None:
                self._sim.unfreeze(self._held)
                self._held = None
        n = len(self.OBJECTS)
        s = self.start.copy()
        if self.start_jitter > 0:
            j = self.np_random.uniform(-self.start_jitter, self.start_jitter, size=(n + 1, 2))
            s[:2] += j[0]
            for i in range(n):
                s[self.object_slice(i)][:2] += j[1 + i]
        self._tool = s[:2].copy()
        self._set_objects(s)
        self._settle()
        state = self._achieved().astype(np.float32)  # as observed
        return self._state_obs(state), self._info(state)

    def action_to_xy(self, action) -> np.ndarray:
        """The table point (x, y) an action in [-1, 1]^2 commands."""
        return action_to_xy(action, self.workspace_half)

    @classmethod
    def xy_to_action(cls, xy) -> np.ndarray:
        """The action that commands the table point ``xy`` (inverse of ``action_to_xy``)."""
        return xy_to_action(xy, cls.workspace_half)

    def step(self, action):
        x, y = self.action_to_xy(action)
        self._tool = np.array([x, y])
        primitive = self._pick_or_place(x, y)
        self._settle()
        return self._step_result(primitive)

    def _step_result(self, primitive: str):
        """``step``'s return after ``primitive`` ran: the observation, reward, flags and info, from the state."""
        state = self._achieved().astype(np.float32)  # as observed
        info = self._info(state, primitive=primitive, holding=self._held is not None)
        return self._state_obs(state), float(info["is_success"]), False, False, info

    def close(self):
        if getattr(self, "_sim", None) is not None:
            self._sim.close()
        lock = getattr(self, "_render_lock", None)
        if lock is not None:
            with lock:
                for scene in self._render_scenes:
                    scene.close()
                self._render_scenes.clear()
        super().close()

    # -- copies (pickle, deepcopy: vector envs, checkpoints) --------------------------------------
    # A PyBullet client, its saved states and the render scenes belong to this process: a copy makes
    # its own client and poses every object as it is here (pose, velocities), holding what is held.
    _NOT_COPIED = ("_sim", "_render_local", "_render_scenes", "_render_lock", "_initial_state")

    def __getstate__(self) -> dict:
        state = {k: v for k, v in self.__dict__.items() if k not in self._NOT_COPIED}
        c = self._sim.client
        state["_bodies"] = [(*pybullet.getBasePositionAndOrientation(b, physicsClientId=c),
                             *pybullet.getBaseVelocity(b, physicsClientId=c)) for b in self._sim.objects]
        return state

    def __setstate__(self, state: dict) -> None:
        state = dict(state)
        bodies = state.pop("_bodies")
        self.__dict__.update(state)
        held, tool = self._held, self._tool
        self._init_sim()  # a new client at the start, with the same saved start state for reset
        c = self._sim.client
        for body, (pos, orn, linear, angular) in zip(self._sim.objects, bodies):
            pybullet.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=c)
            pybullet.resetBaseVelocity(body, linear, angular, physicsClientId=c)
        self._held, self._tool = held, tool
        if held is not None:
            self._sim.freeze(held)

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    # -- rendering -------------------------------------------------------------------------------
    @classmethod
    def project(cls, points: np.ndarray, size: int) -> np.ndarray:
        """Pixel coordinates (..., 2) (column, row) of world points (..., 3) in a size x size render."""
        return project(points, size)

    def _render_scene(self) -> Scene:
        """This thread's visual-only copy of the scene (drawing never disturbs the simulation)."""
        scene = getattr(self._render_local, "scene", None)
        if scene is None:
            scene = Scene(visual_only=True)
            self._make_objects(scene)
            self._render_local.scene = scene
            with self._render_lock:
                self._render_scenes.append(scene)
        return scene

    def _render_objects(self, achieved: np.ndarray) -> Scene:
        """This thread's render scene with its objects and the tool posed at ``achieved``."""
        s = np.asarray(achieved, dtype=np.float64).reshape(-1)
        scene = self._render_scene()
        c = scene.client
        for i, b in enumerate(scene.objects):
            pybullet.resetBasePositionAndOrientation(b, s[self.object_slice(i)], (0, 0, 0, 1), physicsClientId=c)
        scene.pose_tool(s[0], s[1], self.cup_z)
        return scene
