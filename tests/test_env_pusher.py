"""Tests of the MuJoCo pusher with two walls: physics, oracle, seeding, demos, rendering."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from helpers import run_actions

from fewhug import envs
from fewhug.envs.planar import NOOP_ACTION, action_index
from fewhug.envs.pusher_walls import (
    DEFAULT_GOAL,
    DEFAULT_START,
    FINGER_RADIUS,
    PUCK_RADIUS,
    WALL_A,
    WALL_B,
    WALL_HALF,
    WAYPOINT_A,
    WAYPOINT_B,
    PusherWalls,
    disc_is_free,
)

LEFT, RIGHT, DOWN, UP = action_index(-1, 0), action_index(1, 0), action_index(0, -1), action_index(0, 1)


@pytest.fixture(scope="module")
def env():
    e = envs.make("pusher_walls")
    yield e
    e.close()


def test_registration_and_spaces(env):
    assert "pusher_walls" in envs.ENVS
    assert env.spec.max_episode_steps == 150 == env.unwrapped.max_episode_steps
    assert env.action_space.n == 9
    obs, info = env.reset(seed=0)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    for v in obs.values():
        assert v.dtype == np.float32 and v.shape == (4,)
    np.testing.assert_array_equal(obs["observation"], obs["achieved_goal"])
    np.testing.assert_array_equal(obs["desired_goal"], np.float32(DEFAULT_GOAL))
    assert info["is_success"] is False
    task = env.unwrapped
    assert task.goal_dim == 4 and task.success_radius == 0.03
    assert np.all(np.abs(obs["observation"] - np.float32(DEFAULT_START)) <= task.start_jitter + 1e-4)


def test_success_and_oracle_look_at_the_puck(env):
    task = env.unwrapped
    g = np.array(DEFAULT_GOAL)
    at_goal = np.array([0.0, -0.15, g[2] + 0.02, g[3]])    # puck 0.02 from its goal, finger far away
    assert task.is_success(at_goal, g) and not task.is_success(at_goal + [0, 0, 0.02, 0], g)
    # the goal's finger part does not matter
    assert task.is_success(at_goal, g + [0.1, 0.1, 0, 0])
    # batched: (..., 4) -> (...)
    batch = np.stack([at_goal, np.array(DEFAULT_START)])
    assert task.is_success(batch, g).tolist() == [True, False]
    assert task.oracle_distance(batch[None].repeat(3, 0), g).shape == (3, 2)
    # the finger term: max(|puck - finger|, 0.05)
    p = np.array([0.2, -0.1])
    near = np.concatenate([p + [0.0, -0.03], p])
    far = np.concatenate([p + [0.0, -0.2], p])
    assert task.oracle_distance(near, g) == pytest.approx(np.linalg.norm(p - g[2:]) + 0.05)
    assert task.oracle_distance(far, g) == pytest.approx(np.linalg.norm(p - g[2:]) + 0.2)
    # hand-checked start distance: puck path through both waypoints + finger term
    s = np.array(DEFAULT_START)
    path = (np.linalg.norm(s[2:] - WAYPOINT_A) + np.linalg.norm(WAYPOINT_A - WAYPOINT_B)
            + np.linalg.norm(WAYPOINT_B - g[2:]))
    assert task.oracle_distance(s, g) == pytest.approx(path + max(np.linalg.norm(s[:2] - s[2:]), 0.05))
    # going round the walls counts: straight across wall A is far, past its end is near
    behind_a = np.array([-0.2, -0.17, -0.16, -0.1])
    past_a = np.array([-0.05, 0.05, -0.05, 0.11])
    assert task.oracle_distance(past_a, g) < task.oracle_distance(behind_a, g) - 0.2


def test_scripted_demo_solves_the_task_and_descends_the_oracle():
    env = envs.make("pusher_walls")
    task = env.unwrapped
    rng = np.random.default_rng(3)
    for seed, noise in ((0, 0.0), (1, 0.0), (2, 0.1)):
        env.reset(seed=seed)
        start = task._achieved()
        assert not task.is_success(start, task.goal)
        actions = task.scripted_demo(rng, noise=noise)
        np.testing.assert_array_equal(task._achieved(), start)  # planning does not move the env
        assert 0 < len(actions) <= task.max_episode_steps
        states = run_actions(env, actions)
        d = task.oracle_distance(states, task.goal)
        success = task.is_success(states, task.goal)
        assert success[-1] and not success[:-1].any()          # success at the end, and only there
        assert d[-1] < 0.1 < 0.8 < d[0]
        every10 = d[::10]
        assert np.all(np.diff(every10) < 0.01), every10        # descends (up to repositioning wiggles)
        assert np.all(d <= np.minimum.accumulate(d) + 0.05)    # never far above the best so far


def test_the_puck_cannot_pass_a_wall_and_the_finger_pushes_it():
    env = envs.make("pusher_walls", start_jitter=0.0)
    task = env.unwrapped
    env.reset(seed=0, options={"start": (-0.283, -0.10, -0.225, -0.10)})  # finger just left of the puck
    states = run_actions(env, [RIGHT] * 40)
    fx, px = states[:, 0], states[:, 2]
    assert px[3] > px[0] + 0.04                                 # pushed
    wall_face = WALL_A[0] - WALL_HALF
    assert px.max() < wall_face - PUCK_RADIUS + 0.005           # stopped by wall A
    assert fx.max() < px.max()                                  # the finger stays on its side
    assert np.all(np.abs(states[:, 3] - states[0, 3]) < 0.01)   # a straight push stays straight
    # the finger alone cannot cross a wall either (straight at wall B from the middle corridor)
    env.reset(seed=0, options={"start": (0.0, 0.1, -0.2, -0.1)})
    states = run_actions(env, [RIGHT] * 20)
    assert states[:, 0].max() < WALL_B[0] - WALL_HALF - FINGER_RADIUS + 0.005
    np.testing.assert_array_equal(states[:, 2:], states[:1, 2:].repeat(len(states), 0))  # puck untouched
    # not pushed, the puck stays where it is; a settled state reads exactly the same
    env.reset(seed=0, options={"start": DEFAULT_START})
    states = run_actions(env, [LEFT] * 2 + [NOOP_ACTION] * 10)   # the finger moves away from the puck
    np.testing.assert_array_equal(states[-1], states[-2])
    np.testing.assert_array_equal(states[:, 2:], states[:1, 2:].repeat(len(states), 0))
    # the border holds the finger
    env.reset(seed=0)
    states = run_actions(env, [LEFT] * 10 + [DOWN] * 10)
    assert states[:, 0].min() >= -0.3 + FINGER_RADIUS - 0.005 and states[:, 1].min() >= -0.2 + FINGER_RADIUS - 0.005
    task.reset(seed=0, options={"start": DEFAULT_START})


def test_seeding_reproduces_an_episode_exactly():
    e1, e2 = envs.make("pusher_walls"), envs.make("pusher_walls")
    actions = np.random.default_rng(6).integers(0, 9, size=150)
    o1, _ = e1.reset(seed=123)
    o2, _ = e2.reset(seed=123)
    t1, t2 = [o1["observation"]], [o2["observation"]]
    for a in actions:
        t1.append(e1.step(a)[0]["observation"])
        t2.append(e2.step(a)[0]["observation"])
    np.testing.assert_array_equal(np.array(t1), np.array(t2))
    assert np.ptp(np.array(t1)[:, 0]) > 0.05                   # it did move
    o3, _ = e1.reset(seed=124)
    assert not np.array_equal(o3["observation"], t1[0])
    o4, _ = e1.reset(seed=123)                                  # the same env again, same start
    np.testing.assert_array_equal(o4["observation"], t1[0])


def test_start_jitter_and_options():
    env = envs.make("pusher_walls", start_jitter=0.0).unwrapped
    obs, _ = env.reset(seed=5)
    np.testing.assert_array_equal(obs["observation"], np.float32(DEFAULT_START))
    goal = (0.2, -0.06, 0.2, -0.12)
    obs, info = env.reset(options={"goal": goal})
    np.testing.assert_array_equal(obs["desired_goal"], np.float32(goal))
    assert envs.make("pusher_walls", goal=goal).unwrapped.goal.tolist() == list(goal)
    for bad in ({"goal": (0.2, 0.1)}, {"goal": (-0.1, 0.0, 0.2, 0.1)}, {"goal": (0.2, 0.1, 0.2, 0.1)},
                {"start": (0.0, 0.0, 0.5, 0.0)}, {"start_jitter": -1}, {"n_substeps": 0},
                {"render_backend": "vulkan"}):
        with pytest.raises(ValueError):
            envs.make("pusher_walls", **bad)
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"goals": goal})
    assert disc_is_free((0.0, 0.0), PUCK_RADIUS) and not disc_is_free((WALL_A[0], 0.0), FINGER_RADIUS)


def blue(img):
    return int(((img[..., 2] > 170) & (img[..., 0] < 90)).sum())


def red(img):
    return int(((img[..., 0] > 170) & (img[..., 1] < 110) & (img[..., 2] < 110)).sum())


@pytest.mark.parametrize("backend", ["auto", "cv2"])
def test_render_state_draws_state_and_goal(backend):
    env = envs.make("pusher_walls", render_backend=backend, render_mode="rgb_array")
    task = env.unwrapped
    g = task.goal
    a, b = np.array(DEFAULT_START), np.array([0.0, 0.15, 0.0, 0.05])
    img_a, img_b = task.render_state(a, g), task.render_state(b, g)
    for img in (img_a, img_b):
        assert img.shape == (128, 128, 3) and img.dtype == np.uint8
        assert img.std() > 20                                   # not blank
        assert (img.mean(axis=-1) < 80).sum() > 500             # walls drawn
        assert blue(img) > 40 and red(img) > 40                 # puck and goal visible
    assert not np.array_equal(img_a, img_b)
    assert np.abs(img_a.astype(int) - img_b.astype(int)).sum() > 1000
    # the puck's pixels move with the state: more blue on the right half in b
    assert blue(img_b[:, 64:]) > blue(img_a[:, 64:])
    assert task.render_state(a, g, size=64).shape == (64, 64, 3)
    env.reset(seed=0)
    assert env.render().shape == (128, 128, 3)
    env.close()


def test_render_state_from_other_threads():
    """The label gateway renders from request threads: each thread gets its own GL context."""
    from concurrent.futures import ThreadPoolExecutor

    task = envs.make("pusher_walls").unwrapped
    ref = task.render_state(task.start, task.goal, 96)
    with ThreadPoolExecutor(2) as ex:
        imgs = list(ex.map(lambda _: task.render_state(task.start, task.goal, 96), range(4)))
    assert all(np.array_equal(img, ref) for img in imgs)
    task.close()


def test_env_checker():
    check_env(envs.make("pusher_walls").unwrapped, skip_render_check=True)


def test_class_is_the_registered_entry_point():
    assert isinstance(envs.make("pusher_walls").unwrapped, PusherWalls)
