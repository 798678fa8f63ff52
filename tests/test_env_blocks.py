"""Tests of the PyBullet block stacking env: primitives, physics, oracle, seeding, demos, rendering."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from fewhug import envs
from fewhug.envs.block_stacking import (
    BONUS,
    CARRY_Z,
    CUBE_HALF,
    DEFAULT_GOAL,
    DEFAULT_START,
    HOLDING,
    STATE_DIM,
    TOOL,
    BlockStacking,
    block_slice,
    tower_state,
)

RED, GREEN, BLUE = 0, 1, 2


@pytest.fixture(scope="module")
def env():
    e = envs.make("block_stacking", start_jitter=0.0)
    yield e
    e.close()


def cube(state, i):
    return np.asarray(state, np.float64)[block_slice(i)]


def go(env, xy):
    """One primitive at the table point xy; returns the observation's state."""
    return env.step(BlockStacking.xy_to_action(xy))[0]["observation"].astype(np.float64)


def test_registration_and_spaces(env):
    assert "block_stacking" in envs.ENVS
    assert env.spec.max_episode_steps == 10 == env.unwrapped.max_episode_steps
    assert env.action_space.shape == (2,) and np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    obs, info = env.reset(seed=0)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    for v in obs.values():
        assert v.dtype == np.float32 and v.shape == (STATE_DIM,)
    np.testing.assert_array_equal(obs["observation"], obs["achieved_goal"])
    np.testing.assert_array_equal(obs["desired_goal"], np.float32(DEFAULT_GOAL))
    assert info == {"is_success": False, "blocks_placed": 0}
    np.testing.assert_allclose(obs["observation"], DEFAULT_START, atol=2e-3)   # settled on the table
    assert env.unwrapped.goal_dim == STATE_DIM


def test_observation_space_contains_observations():
    e = envs.make("block_stacking")                     # jittered start
    rng = np.random.default_rng(3)
    space = e.observation_space
    for seed in range(3):
        obs, _ = e.reset(seed=seed)
        assert space.contains(obs)
        for a in rng.uniform(-1, 1, (10, 2)).astype(np.float32):
            obs, *_ = e.step(a)
            assert space.contains(obs), obs
        e.reset(seed=seed)
        for a in e.unwrapped.scripted_demo(rng):
            obs, *_ = e.step(a)
            assert space.contains(obs), obs
    e.close()


def test_scripted_demo_success_and_oracle_descends():
    e = envs.make("block_stacking")
    task = e.unwrapped
    for seed in range(4):
        obs, info = e.reset(seed=seed)
        assert not info["is_success"] and not task.is_success(obs["achieved_goal"], obs["desired_goal"])
        actions = task.scripted_demo(np.random.default_rng(seed))
        assert len(actions) == 6
        d, placed = [task.oracle_distance(obs["achieved_goal"], task.goal)], [0]
        for a in actions:
            obs, reward, terminated, truncated, info = e.step(a)
            assert not (terminated or truncated)
            d.append(task.oracle_distance(obs["achieved_goal"], task.goal))
            placed.append(info["blocks_placed"])
        assert np.all(np.diff(d) < 0), d                # every primitive of the solution gets closer
        assert placed == [0, 0, 1, 1, 2, 2, 3]
        assert info["is_success"] and reward == 1.0 and d[-1] == 0.0
        assert task.blocks_placed(obs["achieved_goal"], task.goal) == 3
        s = obs["achieved_goal"]
        for i, z in zip((RED, GREEN, BLUE), (0.025, 0.075, 0.125)):
            assert abs(cube(s, i)[2] - z) < 2e-3       # a real tower, red at the bottom
    e.close()


def test_oracle_hand_checked_and_batched(env):
    task = env.unwrapped
    g, s = np.array(DEFAULT_GOAL), np.array(DEFAULT_START)
    arm = np.array([*s[TOOL], CARRY_Z])
    expected = np.linalg.norm(arm - cube(s, RED)) + np.linalg.norm(cube(s, RED) - cube(g, RED)) + 2 * BONUS
    assert task.oracle_distance(s, g) == pytest.approx(expected)
    # red in place, green held above its start: stage 1
    h = s.copy()
    h[block_slice(RED)] = cube(g, RED)
    h[TOOL] = cube(s, GREEN)[:2]
    h[block_slice(GREEN)] = [*cube(s, GREEN)[:2], CARRY_Z]
    h[HOLDING] = 1.0
    assert task.oracle_distance(h, g) == pytest.approx(np.linalg.norm(cube(h, GREEN) - cube(g, GREEN)) + BONUS)
    assert task.blocks_placed(h, g) == 1 and not task.is_success(h, g)
    # green in place without red does not count (order matters)
    o = s.copy()
    o[block_slice(GREEN)] = cube(g, GREEN)
    assert task.blocks_placed(o, g) == 0
    # success and the oracle ignore the tool and the holding bit of the goal
    other_goal = g.copy()
    other_goal[TOOL] = (0.15, -0.15)
    other_goal[HOLDING] = 1.0
    assert task.is_success(g, other_goal) and task.oracle_distance(g, other_goal) == 0.0
    assert task.is_success(g + np.r_[0, 0, 0.015, 0, 0, [0] * 7], g)
    assert not task.is_success(g + np.r_[0, 0, 0.025, 0, 0, [0] * 7], g)
    batch = np.stack([s, h, g])
    assert task.oracle_distance(batch, g).shape == (3,)
    assert task.oracle_distance(batch[None].repeat(2, 0), g).shape == (2, 3)
    assert task.is_success(batch, g).tolist() == [False, False, True]
    assert task.blocks_placed(batch, g).tolist() == [0, 1, 3]
    rand = np.random.default_rng(0).uniform(-0.25, 0.25, (500, STATE_DIM))
    assert np.all(task.oracle_distance(rand, g) >= 0)


def test_pick_and_place_primitives(env):
    task = env.unwrapped
    env.reset(seed=0)
    s0 = task._achieved()
    s = go(env, (0.0, 0.18))                            # pick where there is nothing: only the tool moves
    assert s[HOLDING] == 0 and np.allclose(s[TOOL], (0.0, 0.18), atol=1e-4)
    np.testing.assert_allclose(s[2:11], s0[2:11], atol=2e-4)
    s = go(env, cube(s0, RED)[:2] + (0.03, -0.03))       # the cup overlaps red's top face: picked
    assert s[HOLDING] == 1
    np.testing.assert_allclose(cube(s, RED), [*s[TOOL], CARRY_Z], atol=1e-4)
    s = go(env, (0.05, 0.05))                           # a place on the free table
    assert s[HOLDING] == 0


def test_cubes_collide_and_rest_on_each_other(env):
    task = env.unwrapped
    env.reset(seed=0)
    s0 = task._achieved()
    green_xy = cube(s0, GREEN)[:2]
    go(env, cube(s0, RED)[:2])
    s = go(env, green_xy)                               # red dropped onto green
    assert s[HOLDING] == 0
    assert abs(cube(s, RED)[2] - 3 * CUBE_HALF) < 2e-3  # resting on top, not inside
    np.testing.assert_allclose(cube(s, RED)[:2], green_xy, atol=2e-3)
    np.testing.assert_allclose(cube(s, GREEN), cube(s0, GREEN), atol=2e-3)
    s = go(env, green_xy)                               # a pick over the tower takes the top cube (red)
    assert s[HOLDING] == 1 and cube(s, RED)[2] == pytest.approx(CARRY_Z)
    s = go(env, (0.05, 0.17))                           # red dropped in free space lands on the table
    assert abs(cube(s, RED)[2] - CUBE_HALF) < 2e-3
    np.testing.assert_allclose(cube(s, RED)[:2], (0.05, 0.17), atol=2e-3)
    # blue put mostly over green's edge topples off it onto the table
    go(env, cube(s, BLUE)[:2])
    s = go(env, green_xy + (0.04, 0.0))
    assert abs(cube(s, BLUE)[2] - CUBE_HALF) < 3e-3
    assert cube(s, BLUE)[0] - green_xy[0] > 2 * CUBE_HALF - 3e-3     # beside green, not inside it


def test_seeding_reproduces_episode():
    e1, e2 = envs.make("block_stacking"), envs.make("block_stacking")
    rng = np.random.default_rng(6)
    e2.reset(seed=1)
    for a in rng.uniform(-1, 1, (7, 2)).astype(np.float32):   # a different history first
        e2.step(a)
    actions = rng.uniform(-1, 1, (10, 2)).astype(np.float32)
    task = e1.unwrapped
    e1.reset(seed=123)
    actions[:2] = [task.xy_to_action(task._achieved()[block_slice(RED)][:2]), actions[5]]  # move a cube for sure
    trajs = []
    for e in (e1, e2):
        obs, _ = e.reset(seed=123)
        trajs.append([obs["observation"]] + [e.step(a)[0]["observation"] for a in actions])
    np.testing.assert_array_equal(np.array(trajs[0]), np.array(trajs[1]))
    o3, _ = e1.reset(seed=124)
    assert not np.array_equal(o3["observation"], trajs[0][0])
    e1.close()
    e2.close()


def red_pixels(img):
    return int(((img[..., 0] > 170) & (img[..., 1] < 90) & (img[..., 2] < 90)).sum())


def test_render_state(env):
    task = env.unwrapped
    g, s = task.goal, np.array(DEFAULT_START)
    h = s.copy()                                        # red held high over the tool's spot
    h[TOOL] = (0.1, 0.1)
    h[block_slice(RED)] = (0.1, 0.1, CARRY_Z)
    h[HOLDING] = 1.0
    img_s, img_h, img_g = task.render_state(s, g), task.render_state(h, g), task.render_state(g, g)
    for img in (img_s, img_h, img_g):
        assert img.shape == (128, 128, 3) and img.dtype == np.uint8
        assert img.std() > 10                           # not blank
        assert red_pixels(img) >= 15                    # the red cube and the goal's red outline
    assert not np.array_equal(img_s, img_h) and not np.array_equal(img_s, img_g)
    assert np.abs(img_s.astype(int) - img_h).sum(-1).astype(bool).sum() > 100
    # the goal is drawn: another goal changes the picture of the same state
    assert not np.array_equal(img_s, task.render_state(s, tower_state((0.15, -0.15))))
    assert task.render_state(s, g, size=64).shape == (64, 64, 3)
    rgb = envs.make("block_stacking", render_mode="rgb_array")
    rgb.reset(seed=0)
    assert rgb.render().shape == (128, 128, 3)
    rgb.close()


def test_goal_and_start_kwargs_and_errors():
    e = envs.make("block_stacking", goal=(0.1, 0.1))
    np.testing.assert_allclose(e.unwrapped.goal, tower_state((0.1, 0.1)))
    obs, _ = e.reset(seed=0, options={"goal": (-0.1, -0.15)})
    np.testing.assert_allclose(obs["desired_goal"], tower_state((-0.1, -0.15)), atol=1e-6)
    e.close()
    for kwargs in ({"goal": (0.5, 0.0)}, {"goal": [0.0] * 5}, {"start_jitter": 0.1}, {"n_substeps": 0},
                   {"start": np.r_[DEFAULT_START[:11], 1.0]},
                   {"start": np.r_[DEFAULT_START[:5], DEFAULT_START[2:5], DEFAULT_START[8:]]}):  # cubes overlap
        with pytest.raises(ValueError):
            envs.make("block_stacking", **kwargs)
    with pytest.raises(ValueError):
        envs.make("block_stacking").reset(options={"nope": 1})


def test_env_checker_and_continuous_rollout():
    e = envs.make("block_stacking")
    check_env(e.unwrapped, skip_render_check=True)
    # the actor stack runs a continuous-action episode with a tanh-Gaussian policy
    from fewhug.actors.rollout import ExplorationActor
    from fewhug.builder import env_info, make_policy
    from fewhug.config import defaults_for

    cfg = defaults_for("block_stacking")
    info = env_info(e, 0)
    policy = make_policy(cfg, info)
    assert not policy.discrete
    actor = ExplorationActor(e, cfg.exploration, np.random.default_rng(0), seed=0)
    traj = actor.run_episode(policy.act, None, go_steps=10)
    assert traj.env_steps == 10 and traj.actions.shape[1:] == (2,) and traj.actions.dtype == np.float32
    assert np.all(np.abs(traj.actions) <= 1.0)
    e.close()


def test_explore_action_aims_random_primitives_at_the_cubes():
    """exploration.random_actions env: every random pick takes a cube; a random place lands on another
    cube (within 1 cm) or at a table point, about as often as on each cube; uniform actions rarely pick."""
    e = envs.make("block_stacking")
    t = e.unwrapped
    rng = np.random.default_rng(0)
    picks = on_cube = aside = 0
    for ep in range(40):
        e.reset(seed=ep)
        for _ in range(10):
            holding, before = t._held, t._achieved()
            a = t.explore_action(rng)
            assert e.action_space.contains(a)
            obs, *_, info = e.step(a)
            s = obs["observation"].astype(np.float64)
            if holding is None:
                picks += 1
                assert info["holding"]  # never a miss
            else:
                xy = t.action_to_xy(a)
                others = [cube(before, i) for i in range(3) if i != holding]
                if any(np.all(np.abs(c[:2] - xy) <= 0.01 + 1e-6) for c in others):
                    on_cube += 1
                    assert cube(s, holding)[2] > CUBE_HALF + 0.02  # it rests on that cube, not on the table
                else:
                    aside += 1
    assert picks >= 150 and on_cube > 0 and aside > 0
    assert 1.2 < on_cube / aside < 2.8  # two other cubes, each as likely as a table point
    misses = 0
    e.action_space.seed(0)
    for ep in range(20):
        e.reset(seed=ep)
        misses += not e.step(e.action_space.sample())[-1]["holding"]
    assert misses >= 15
    e.close()


def test_random_actions_env_needs_an_env_that_draws_them():
    import re

    from fewhug.actors.rollout import ExplorationActor
    from fewhug.config import ConfigError, ExplorationConfig

    with pytest.raises(ConfigError, match=re.escape("exploration.random_actions")):
        ExplorationActor(envs.make("four_rooms"), ExplorationConfig(random_actions="env"), np.random.default_rng(0))
    actor = ExplorationActor(envs.make("block_stacking"), ExplorationConfig(random_actions="env", sticky_prob=0.0),
                             np.random.default_rng(0))
    traj = actor.run_episode(None, None, 10)  # warm-up episode: random actions only
    assert traj.env_steps == 10 and traj.observations[:, 2:11].std(axis=0).max() > 0.01  # cubes moved
