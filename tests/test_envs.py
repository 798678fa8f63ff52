"""Tests of the 2-D goal envs (four rooms, maze): geometry, oracle, seeding, demos, rendering."""

from __future__ import annotations

import itertools
import math
import re

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from fewhug import envs
from fewhug.envs.four_rooms import FourRooms
from fewhug.envs.maze import ADJ, GOAL_CELL, MAZE_H, MAZE_W, Maze
from fewhug.envs.planar import ACTION_DIRECTIONS, NOOP_ACTION, action_index

LEFT, RIGHT, DOWN, UP = action_index(-1, 0), action_index(1, 0), action_index(0, -1), action_index(0, 1)
ENV_CLASSES = {"four_rooms": FourRooms, "maze": Maze}


@pytest.fixture(params=["four_rooms", "maze"])
def name(request):
    return request.param


def red_pixels(img):
    return int(((img[..., 0] > 180) & (img[..., 1] < 90) & (img[..., 2] < 90)).sum())


def blue_pixels(img):
    return int(((img[..., 2] > 180) & (img[..., 0] < 90) & (img[..., 1] < 140)).sum())


# -- actions ---------------------------------------------------------------------------------
def test_action_mapping():
    assert ACTION_DIRECTIONS.shape == (9, 2)
    assert tuple(ACTION_DIRECTIONS[NOOP_ACTION]) == (0, 0)
    for a, (dx, dy) in enumerate(ACTION_DIRECTIONS):
        assert action_index(int(dx), int(dy)) == a
    assert len({tuple(d) for d in ACTION_DIRECTIONS}) == 9


# -- four rooms: oracle --------------------------------------------------------------------------
def test_four_rooms_oracle_hand_checked():
    env = FourRooms()
    # start -> bottom door -> left door -> top door -> goal, legs by hand
    legs = math.sqrt(0.4**2 + 0.1**2) + math.sqrt(0.3**2 + 0.3**2) * 2 + math.sqrt(0.25**2 + 0.05**2)
    d = float(env.oracle_distance(env.start, env.goal))
    assert d == pytest.approx(legs, abs=1e-9)
    assert d == pytest.approx(1.516, abs=0.01)
    # same room: L2
    rng = np.random.default_rng(0)
    a = rng.uniform([0.05, -0.55], [0.55, -0.05], size=(50, 2))
    b = rng.uniform([0.05, -0.55], [0.55, -0.05], size=(50, 2))
    np.testing.assert_allclose(env.oracle_distance(a, b), np.linalg.norm(a - b, axis=-1))
    # neighbouring rooms through one door: bottom-left -> top-left via the left door (-0.3, 0)
    assert float(env.oracle_distance([-0.4, -0.4], [-0.4, 0.4])) == pytest.approx(2 * math.sqrt(0.01 + 0.16))
    # the right rooms touch along a closed wall: close in L2, far in the oracle
    assert float(env.oracle_distance([0.3, -0.05], [0.3, 0.05])) > 1.3
    # a point inside a door gap is in both rooms
    door = np.array([-0.3, 0.0])
    assert float(env.oracle_distance(door, [-0.3, -0.2])) == pytest.approx(0.2)
    assert float(env.oracle_distance(door, [-0.3, 0.2])) == pytest.approx(0.2)


def test_four_rooms_oracle_batched_and_symmetric():
    env = FourRooms()
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.6, 0.6, size=(400, 2))
    pts = pts[env.free_space_mask(pts)]
    d = env.oracle_distance(pts, env.goal)
    assert d.shape == (len(pts),) and np.all(d >= np.linalg.norm(pts - env.goal, axis=-1) - 1e-12)
    np.testing.assert_allclose(env.oracle_distance(pts[:100], pts[100:200]),
                               env.oracle_distance(pts[100:200], pts[:100]))
    grid = pts[:60].reshape(3, 20, 2)
    assert env.oracle_distance(grid, env.goal).shape == (3, 20)
    assert env.oracle_distance(grid, grid[::-1]).shape == (3, 20)


# -- four rooms: walls and doors ---------------------------------------------------------------------
def test_four_rooms_walls_block_exactly():
    env = FourRooms()
    x, y = 0.03, 0.1                       # right of the x = 0 wall, away from any door
    assert env.move(x, y, LEFT) == (x, y)  # would cross the wall: unchanged exactly
    assert env.move(x, y, action_index(-1, 1)) == (x, y + 0.05)  # diagonal slides along the wall
    x, y = 0.3, 0.03                       # above the closed part of the y = 0 wall
    assert env.move(x, y, DOWN) == (x, y)
    assert env.move(0.58, 0.3, RIGHT) == (0.58, 0.3)   # arena edge
    assert env.move(0.3, -0.57, DOWN) == (0.3, -0.57)
    assert env.move(0.3, 0.3, NOOP_ACTION) == (0.3, 0.3)


def test_four_rooms_doors_pass():
    env = FourRooms()
    assert env.move(0.03, -0.3, LEFT) == pytest.approx((-0.02, -0.3))   # bottom door
    assert env.move(-0.3, -0.03, UP) == pytest.approx((-0.3, 0.02))     # left door
    assert env.move(-0.03, 0.3, RIGHT) == pytest.approx((0.02, 0.3))    # top door
    # and through the env's step
    env.reset(seed=0, options={"start": (0.03, -0.3)})
    obs, *_ = env.step(LEFT)
    assert obs["observation"][0] < 0


def _crossings_ok_four_rooms(p0, p1):
    """Axis-separated move p0 -> p1: x first (at p0's y), then y (at p1's x)."""
    (x0, y0), (x1, y1) = p0, p1
    if np.sign(x0) != np.sign(x1):         # crossed x = 0 at height y0
        assert abs(y0 - 0.3) < 0.08 or abs(y0 + 0.3) < 0.08, (p0, p1)
    if np.sign(y0) != np.sign(y1):         # crossed y = 0 at x1
        assert abs(x1 + 0.3) < 0.08, (p0, p1)


def test_four_rooms_random_walk_never_crosses_walls():
    env = FourRooms()
    rng = np.random.default_rng(2)
    crossings = 0
    for start in [(0.3, -0.3), (-0.3, -0.3), (-0.3, 0.3), (0.3, 0.3)]:
        obs, _ = env.reset(seed=int(rng.integers(1 << 30)), options={"start": start})
        p = obs["observation"].astype(np.float64)
        positions = [p]
        for a in rng.integers(0, 9, size=1000):
            obs, *_ = env.step(a)
            positions.append(obs["observation"].astype(np.float64))
        positions = np.array(positions)
        assert env.free_space_mask(positions).all()
        assert np.all(np.abs(positions) <= 0.6 + 1e-6)
        for p0, p1 in itertools.pairwise(positions):
            _crossings_ok_four_rooms(p0, p1)
        crossings += int((np.sign(positions[1:]) != np.sign(positions[:-1])).any(axis=1).sum())
    assert crossings > 0  # the walk did use doors


# -- maze -------------------------------------------------------------------------------------
def test_maze_layout_is_fixed_and_perfect():
    assert (MAZE_W, MAZE_H) == (10, 10)
    assert GOAL_CELL == (7, 2)
    openings = sum(len(v) for v in ADJ.values()) // 2
    assert openings == MAZE_W * MAZE_H - 1           # a tree: one path between any two cells
    env = Maze()
    assert tuple(env.start) == (0.25, 0.25) and tuple(env.goal) == (7.5, 2.5)
    assert int(env.cell_hops(env.start, env.goal)) == 45
    dead_ends = sum(1 for v in ADJ.values() if len(v) == 1)
    assert dead_ends >= 8


def test_maze_bfs_hand_checked():
    env = Maze()

    def c(i, j):
        return (i + 0.5, j + 0.5)

    # (0,0) and (0,1) share a wall; the way round is 9 cells
    assert int(env.cell_hops(c(0, 0), c(0, 1))) == 9
    assert float(env.oracle_distance(c(0, 0), c(0, 1))) > 5.0
    # (0,0) opens onto (1,0): one cell, oracle = L2 through the shared edge midpoint
    assert int(env.cell_hops(c(0, 0), c(1, 0))) == 1
    assert float(env.oracle_distance(c(0, 0), c(1, 0))) == pytest.approx(1.0)
    # (6,1) | (7,1) is a wall: the way round is (6,0) (7,0) (8,0) (9,0) (9,1) (8,1) (7,1)
    assert int(env.cell_hops(c(6, 1), c(7, 1))) == 7
    # (7,1) opens onto the goal cell (7,2)
    assert int(env.cell_hops(c(7, 1), c(7, 2))) == 1
    # in the goal cell the oracle is L2
    assert float(env.oracle_distance([7.2, 2.8], env.goal)) == pytest.approx(math.hypot(0.3, 0.3))
    # a corner: (0,0) -> (1,0) -> (1,1): centre, edge midpoint (1, 0.5), midpoint (1.5, 1), centre
    assert float(env.oracle_distance(c(0, 0), c(1, 1))) == pytest.approx(0.5 + math.sqrt(0.5) + 0.5)


def test_maze_oracle_continuous_along_path_and_batched():
    env = Maze()
    # at every edge midpoint the two cells agree
    for (i, j), nbrs in ADJ.items():
        for (k, kj) in nbrs:
            m = np.array([(i + k + 1) / 2, (j + kj + 1) / 2])
            inside_a = m + 1e-9 * (np.array([i + 0.5, j + 0.5]) - m)
            inside_b = m + 1e-9 * (np.array([k + 0.5, kj + 0.5]) - m)
            assert float(env.oracle_distance(inside_a, env.goal)) == pytest.approx(
                float(env.oracle_distance(inside_b, env.goal)), abs=1e-6)
    pts = np.random.default_rng(3).uniform(0, 10, size=(4, 25, 2))
    assert env.oracle_distance(pts, env.goal).shape == (4, 25)
    goals = np.random.default_rng(4).uniform(0, 10, size=(4, 25, 2))
    d = env.oracle_distance(pts, goals)
    assert d.shape == (4, 25) and np.all(d >= np.linalg.norm(pts - goals, axis=-1) - 1e-9)
    # start (0.25, 0.25) -> first edge midpoint (1, 0.5) is hypot(0.75, 0.25), then the chain
    assert float(env.oracle_distance(env.start, env.goal)) == pytest.approx(35.625, abs=0.001)


def test_maze_moves_match_the_layout():
    env = Maze()
    for (i, j) in ADJ:
        for a, (di, dj) in [(RIGHT, (1, 0)), (LEFT, (-1, 0)), (UP, (0, 1)), (DOWN, (0, -1))]:
            x, y = i + 0.5, j + 0.5
            for _ in range(2):
                x, y = env.move(x, y, a)
            open_ = (i + di, j + dj) in ADJ[(i, j)]
            assert (x, y) == ((i + di + 0.5, j + dj + 0.5) if open_ else (i + 0.5, j + 0.5))


def test_maze_quarter_lattice_keeps_clear_of_wall_lines():
    """From the default (jittered) start every reachable position is i + 0.25 or i + 0.75 per axis
    (+- the jitter), so no position is ever within 0.15 of a wall line, and a move in x or y either
    enters the neighbour cell through an opening or is blocked as a whole, as the layout says."""
    env = Maze()
    rng = np.random.default_rng(6)
    for episode in range(5):
        obs, _ = env.reset(seed=episode)
        p0 = obs["observation"].astype(np.float64)
        jitter = p0 - env.start
        for a in rng.integers(0, 9, size=400):
            x, y = map(float, obs["observation"])
            obs, *_ = env.step(a)
            p = obs["observation"].astype(np.float64)
            # on the lattice: start + multiples of 0.5
            k = (p - env.start - jitter) / 0.5
            np.testing.assert_allclose(k, np.round(k), atol=1e-4)
            frac = p - np.floor(p)
            assert np.all((frac > 0.15 - 1e-6) & (frac < 0.85 + 1e-6)), p
            # each axis component either moved a full step or was cancelled, exactly as ADJ says
            dx, dy = ACTION_DIRECTIONS[a]
            i, j = int(np.floor(x)), int(np.floor(y))
            if dx:
                nx = x + 0.5 * dx
                ni = int(np.floor(nx))
                allowed = 0 <= ni < MAZE_W and (ni == i or (ni, j) in ADJ[(i, j)])
                assert (float(p[0]) == pytest.approx(nx, abs=1e-5)) == allowed
                x, i = (nx, ni) if allowed else (x, i)
            if dy:
                ny = y + 0.5 * dy
                nj = int(np.floor(ny))
                allowed = 0 <= nj < MAZE_H and (nj == j or (i, nj) in ADJ[(i, j)])
                assert (float(p[1]) == pytest.approx(ny, abs=1e-5)) == allowed


def test_maze_random_walk_never_crosses_walls():
    env = Maze()
    rng = np.random.default_rng(5)
    obs, _ = env.reset(seed=5, options={"start": (4.5, 4.5)})
    positions = [obs["observation"].astype(np.float64)]
    for a in rng.integers(0, 9, size=1000):
        obs, *_ = env.step(a)
        positions.append(obs["observation"].astype(np.float64))
    positions = np.array(positions)
    assert env.free_space_mask(positions).all()
    cells = np.floor(positions).astype(int)
    changed = 0
    for (c0, c1) in itertools.pairwise(cells):
        if (c0 != c1).any():
            changed += 1
            # a diagonal step changes both coordinates: the x-then-y path must pass openings
            mid = (c1[0], c0[1])
            path = [tuple(c0), mid, tuple(c1)] if (c0 != c1).all() else [tuple(c0), tuple(c1)]
            for u, v in itertools.pairwise(path):
                assert u == v or v in ADJ[u], (c0, c1)
    assert changed > 20


# -- both envs ---------------------------------------------------------------------------------
def test_seeding_reproduces_episode(name):
    e1, e2 = envs.make(name), envs.make(name)
    actions = np.random.default_rng(6).integers(0, 9, size=60)
    o1, _ = e1.reset(seed=123)
    o2, _ = e2.reset(seed=123)
    traj1, traj2 = [o1["observation"]], [o2["observation"]]
    for a in actions:
        traj1.append(e1.step(a)[0]["observation"])
        traj2.append(e2.step(a)[0]["observation"])
    np.testing.assert_array_equal(np.array(traj1), np.array(traj2))
    o3, _ = e1.reset(seed=124)
    assert not np.array_equal(o3["observation"], traj1[0])


def test_start_jitter_bounds_and_zero_jitter(name):
    env = envs.make(name).unwrapped
    j = env.start_jitter
    starts = np.array([env.reset(seed=s)[0]["observation"] for s in range(200)], dtype=np.float64)
    assert np.all(np.abs(starts - env.start) <= j + 1e-6)
    assert np.ptp(starts, axis=0).min() > j  # actually jittered
    fixed = envs.make(name, start_jitter=0.0).unwrapped
    for s in range(5):
        obs, info = fixed.reset(seed=s)
        np.testing.assert_array_equal(obs["observation"], fixed.start.astype(np.float32))
        assert info["is_success"] is False
        assert not fixed.is_success(obs["achieved_goal"], obs["desired_goal"])


def test_observation_layout(name):
    env = envs.make(name)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    for v in obs.values():
        assert v.dtype == np.float32 and v.shape == (2,)
    np.testing.assert_array_equal(obs["observation"], obs["achieved_goal"])
    np.testing.assert_array_equal(obs["desired_goal"], env.unwrapped.goal.astype(np.float32))
    assert env.spec.max_episode_steps == env.unwrapped.max_episode_steps


def test_blocked_step_leaves_observation_unchanged(name):
    env = envs.make(name, start_jitter=0.0)
    obs, _ = env.reset(seed=0)
    before = obs["observation"].copy()
    obs, *_ = env.step(action_index(1, -1) if name == "four_rooms" else DOWN)
    if name == "four_rooms":   # (0.4, -0.4) moves right/down freely, then push into the bottom edge
        for _ in range(10):
            obs, *_ = env.step(DOWN)
        before = obs["observation"].copy()
        obs, *_ = env.step(DOWN)
    np.testing.assert_array_equal(obs["observation"], before)
    obs, *_ = env.step(NOOP_ACTION)
    np.testing.assert_array_equal(obs["observation"], before)


def test_scripted_demo_reaches_goal_and_descends_oracle(name):
    env = envs.make(name).unwrapped
    rng = np.random.default_rng(7)
    strict_frac = []
    for seed in range(12):
        env.reset(seed=seed)
        x, y = env._x, env._y
        assert not env.is_success([x, y], env.goal)
        for noise in (0.0, 0.1):
            actions = env.scripted_demo(rng, noise=noise)
            assert 0 < len(actions) <= env.max_episode_steps
            pos = [(x, y)]
            for a in actions:
                pos.append(env.move(*pos[-1], a))
            d = env.oracle_distance(np.array(pos), env.goal)
            assert env.is_success(pos[-1], env.goal)
            assert not env.is_success(np.array(pos[:-1]), env.goal).any()  # stops at first success
            if noise == 0.0:
                steps = np.diff(d)
                assert np.all(steps <= 1e-12)
                strict_frac.append(np.mean(steps < -1e-9))
    assert np.mean(strict_frac) > 0.9
    # and the demo replays through the gymnasium API to success
    wrapped = envs.make(name)
    wrapped.reset(seed=99)
    actions = wrapped.unwrapped.scripted_demo(np.random.default_rng(0))
    for a in actions:
        _, reward, _, truncated, info = wrapped.step(a)
        assert not truncated
    assert info["is_success"] and reward == 1.0


def test_render_state(name):
    env = envs.make(name).unwrapped
    g = env.goal
    a = env.start
    b = np.array([-0.3, 0.3]) if name == "four_rooms" else np.array([5.5, 8.5])
    img_a, img_b = env.render_state(a, g), env.render_state(b, g)
    for img in (img_a, img_b):
        assert img.shape == (128, 128, 3) and img.dtype == np.uint8
        assert img.std() > 10                           # not blank
        assert (img.mean(axis=-1) < 80).sum() > 200     # walls drawn
        assert red_pixels(img) >= 20                    # goal visible
        assert blue_pixels(img) >= 20                   # state visible
    assert not np.array_equal(img_a, img_b)
    assert env.render_state(a, g, size=64).shape == (64, 64, 3)
    rgb = envs.make(name, render_mode="rgb_array")
    rgb.reset(seed=0)
    assert rgb.render().shape == (128, 128, 3)


def test_heatmap_grid(name):
    env = envs.make(name).unwrapped
    xs, ys, pts = env.heatmap_grid(20)
    assert xs.shape == (20,) and ys.shape == (20,) and pts.shape == (400, 2)
    np.testing.assert_array_equal(pts.reshape(20, 20, 2)[3, 5], [xs[5], ys[3]])
    mask = env.free_space_mask(env.heatmap_grid(61)[2])
    assert mask.dtype == bool and 0.8 < mask.mean() < 1.0
    wall, free = ([0.0, 0.1], [0.1, 0.1]) if name == "four_rooms" else ([2.0, 0.5], [1.0, 0.5])
    assert env.free_space_mask(np.array([wall, free])).tolist() == [False, True]
    assert env.oracle_distance(pts, env.goal).shape == (400,)


def test_env_checker(name):
    check_env(envs.make(name).unwrapped, skip_render_check=True)
    check_env(envs.make(name, render_mode="rgb_array").unwrapped)


@pytest.mark.parametrize("kwargs, field", [
    ({"goal": (0.7, 0.0)}, "goal"),
    ({"goal": (0.0, 0.1)}, "goal"),          # inside the x = 0 wall (four rooms)
    ({"goal": (1.0,)}, "goal"),
    ({"start": (0.3, 0.0)}, "start"),        # inside the y = 0 wall
    ({"start": "nowhere"}, "start"),
    ({"start_jitter": -0.1}, "start_jitter"),
    ({"start_jitter": 0.25}, "start_jitter"),  # start (0.4, -0.4) +- 0.25 leaves the arena
    ({"render_mode": "ansi"}, "render_mode"),
])
def test_four_rooms_invalid_kwargs(kwargs, field):
    with pytest.raises(ValueError, match=field):
        FourRooms(**kwargs)
    if field != "render_mode":  # gym.make itself turns render_mode="human" into a wrapper
        with pytest.raises(ValueError, match=field):
            envs.make("four_rooms", **kwargs)


@pytest.mark.parametrize("kwargs, field", [
    ({"goal": (10.5, 2.5)}, "goal"),
    ({"goal": (2.0, 0.5)}, "goal"),          # inside the wall between cells (1,0) and (2,0)
    ({"start": (0.5, 1.0)}, "start"),        # inside the wall between cells (0,0) and (0,1)
    ({"start": (1.0, 1.0)}, "start"),        # a wall corner
    ({"start_jitter": 0.5}, "start_jitter"),
    ({"start_jitter": float("nan")}, "start_jitter"),
])
def test_maze_invalid_kwargs(kwargs, field):
    with pytest.raises(ValueError, match=field):
        envs.make("maze", **kwargs)


def test_success_needs_the_goal_side_of_walls():
    fr = FourRooms(goal=(0.03, 0.45))
    assert fr.is_success([0.06, 0.45], fr.goal)
    assert not fr.is_success([-0.015, 0.45], fr.goal)   # 0.045 away but behind the x = 0 wall
    mz = Maze()
    assert mz.is_success([7.5, 1.6], mz.goal)            # (7,1) opens onto the goal cell
    assert not mz.is_success([6.6, 2.5], mz.goal)        # (6,2) is behind a wall, 0.9 away
    assert mz.is_success([7.5, 3.45], mz.goal) == (int(mz.cell_hops([7.5, 3.5], mz.goal)) <= 1)


def test_registry():
    assert {"four_rooms", "maze"} <= set(envs.ENVS)
    assert isinstance(gym.make("fewhug/four_rooms-v0").unwrapped, FourRooms)
    env = envs.make("four_rooms", goal=[-0.3, 0.4])
    np.testing.assert_array_equal(env.unwrapped.goal, [-0.3, 0.4])
    assert env.spec.max_episode_steps == 70 and envs.make("maze").spec.max_episode_steps == 250
    with pytest.raises(ValueError, match=re.escape("four_rooms")):
        envs.make("three_rooms")
    gid = envs.register_env("four_rooms_fixed", "fewhug.envs.four_rooms:FourRooms", max_episode_steps=40,
                            start_jitter=0.0)
    assert gid == "fewhug/four_rooms_fixed-v0"
    env = envs.make("four_rooms_fixed")
    assert env.spec.max_episode_steps == 40 and env.unwrapped.start_jitter == 0.0
    del gym.registry[gid]
    del envs.ENVS["four_rooms_fixed"]
