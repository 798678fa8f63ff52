"""Tests of the PyBullet Bandu env: shapes, primitives, physics, oracle, seeding, demos, rendering."""

from __future__ import annotations

import numpy as np
import pybullet
import pytest
from gymnasium.utils.env_checker import check_env

from fewhug import envs
from fewhug.envs.bandu import (
    _BOTTOM,
    BLOCK,
    BONUS,
    CARRY_Z,
    CYL_H,
    CYLINDER,
    DEFAULT_GOAL,
    DEFAULT_START,
    HOLDING,
    PRISM,
    STAR,
    STATE_DIM,
    TOOL,
    Bandu,
    castle_state,
    object_slice,
)


@pytest.fixture(scope="module")
def env():
    e = envs.make("bandu", start_jitter=0.0)
    yield e
    e.close()


def obj(state, i):
    return np.asarray(state, np.float64)[object_slice(i)]


def go(env, xy):
    """One primitive at the table point xy; returns the observation's state."""
    return env.step(Bandu.xy_to_action(xy))[0]["observation"].astype(np.float64)


def test_registration_spaces_and_shapes(env):
    assert "bandu" in envs.ENVS
    assert env.spec.max_episode_steps == 12 == env.unwrapped.max_episode_steps
    assert env.action_space.shape == (2,) and np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    obs, info = env.reset(seed=0)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    for v in obs.values():
        assert v.dtype == np.float32 and v.shape == (STATE_DIM,)
    np.testing.assert_array_equal(obs["desired_goal"], np.float32(DEFAULT_GOAL))
    assert info == {"is_success": False, "objects_placed": 0}
    np.testing.assert_allclose(obs["observation"], DEFAULT_START, atol=2e-3)   # settled on the table
    # the collision shapes: a cylinder, a convex mesh, a box, and a star of three convex meshes
    sim = env.unwrapped._sim
    kinds = [[d[2] for link in sim.links[i] for d in pybullet.getCollisionShapeData(sim.objects[i], link,
                                                                                     physicsClientId=sim.client)]
             for i in range(4)]
    assert kinds == [[pybullet.GEOM_CYLINDER], [pybullet.GEOM_MESH], [pybullet.GEOM_BOX], [pybullet.GEOM_MESH] * 3]


def test_scripted_demo_success_and_oracle_descends():
    e = envs.make("bandu")                              # jittered starts
    task = e.unwrapped
    for seed in range(3):
        obs, info = e.reset(seed=seed)
        assert not info["is_success"] and not task.is_success(obs["achieved_goal"], task.goal)
        actions = task.scripted_demo(np.random.default_rng(seed))
        assert len(actions) == 8
        d, placed = [task.oracle_distance(obs["achieved_goal"], task.goal)], [0]
        for a in actions:
            obs, reward, terminated, truncated, info = e.step(a)
            assert not (terminated or truncated)
            d.append(task.oracle_distance(obs["achieved_goal"], task.goal))
            placed.append(info["objects_placed"])
        assert np.all(np.diff(d) < 0), d                # every primitive of the solution gets closer
        assert placed == [0, 0, 1, 1, 2, 2, 3, 3, 4]
        assert info["is_success"] and reward == 1.0 and d[-1] == 0.0
        assert task.objects_placed(obs["achieved_goal"], task.goal) == 4
        np.testing.assert_allclose(obs["achieved_goal"][2:HOLDING], castle_state()[2:HOLDING], atol=0.01)
    e.close()


def test_oracle_hand_checked_and_batched(env):
    task = env.unwrapped
    g, s = np.array(DEFAULT_GOAL), np.array(DEFAULT_START)
    arm = np.array([*s[TOOL], CARRY_Z])
    expected = np.linalg.norm(arm - obj(s, CYLINDER)) + np.linalg.norm(obj(s, CYLINDER) - obj(g, CYLINDER)) + 3 * BONUS
    assert task.oracle_distance(s, g) == pytest.approx(expected)
    # cylinder and prism in place, the block held above its start: stage 2
    h = s.copy()
    h[object_slice(CYLINDER)] = obj(g, CYLINDER)
    h[object_slice(PRISM)] = obj(g, PRISM)
    h[TOOL] = obj(s, BLOCK)[:2]
    h[object_slice(BLOCK)] = [*obj(s, BLOCK)[:2], CARRY_Z]
    h[HOLDING] = 1.0
    assert task.oracle_distance(h, g) == pytest.approx(np.linalg.norm(obj(h, BLOCK) - obj(g, BLOCK)) + BONUS)
    assert task.objects_placed(h, g) == 2 and not task.is_success(h, g)
    # the star in place without the rest does not count (order matters)
    o = s.copy()
    o[object_slice(STAR)] = obj(g, STAR)
    assert task.objects_placed(o, g) == 0
    # success and the oracle ignore the tool and the holding bit of the goal
    other = g.copy()
    other[TOOL] = (0.15, -0.15)
    other[HOLDING] = 1.0
    assert task.is_success(g, other) and task.oracle_distance(g, other) == 0.0
    near = g.copy()
    near[object_slice(STAR)] += (0.015, 0, 0)
    far = g.copy()
    far[object_slice(STAR)] += (0.025, 0, 0)
    assert task.is_success(near, g) and not task.is_success(far, g) and task.objects_placed(far, g) == 3
    batch = np.stack([s, h, g])
    assert task.oracle_distance(batch, g).shape == (3,)
    assert task.oracle_distance(batch[None].repeat(2, 0), g).shape == (2, 3)
    assert task.is_success(batch, g).tolist() == [False, False, True]
    assert task.objects_placed(batch, g).tolist() == [0, 2, 4]
    rand = np.random.default_rng(0).uniform(-0.3, 0.3, (500, STATE_DIM))
    d = task.oracle_distance(rand, g)
    assert np.all(d >= 0) and np.all(d < 4 * BONUS + 1.3)


def test_objects_collide_and_rest_on_each_other(env):
    task = env.unwrapped
    env.reset(seed=0)
    s0 = task._achieved()
    cyl_xy = obj(s0, CYLINDER)[:2]
    s = go(env, (0.0, 0.19))                            # a pick where there is nothing: only the tool moves
    assert s[HOLDING] == 0 and np.allclose(s[TOOL], (0.0, 0.19), atol=1e-4)
    np.testing.assert_allclose(s[2:HOLDING], s0[2:HOLDING], atol=2e-4)
    s = go(env, obj(s0, BLOCK)[:2] + (0.03, -0.03))      # the cup overlaps the block's top face: picked
    assert s[HOLDING] == 1
    np.testing.assert_allclose(obj(s, BLOCK), [*s[TOOL], CARRY_Z], atol=1e-4)
    s = go(env, cyl_xy)                                 # the block dropped onto the cylinder rests on it
    assert s[HOLDING] == 0
    assert abs(obj(s, BLOCK)[2] - (CYL_H + _BOTTOM[BLOCK])) < 2e-3
    np.testing.assert_allclose(obj(s, BLOCK)[:2], cyl_xy, atol=2e-3)
    np.testing.assert_allclose(obj(s, CYLINDER), obj(s0, CYLINDER), atol=2e-3)
    go(env, obj(s0, STAR)[:2])                          # the star onto the block: a tower of three
    s = go(env, cyl_xy)
    assert abs(obj(s, STAR)[2] - (CYL_H + 2 * _BOTTOM[BLOCK] + _BOTTOM[STAR])) < 2e-3
    s = go(env, cyl_xy)                                 # a pick over the tower takes the top (the star)
    assert s[HOLDING] == 1 and obj(s, STAR)[2] == pytest.approx(CARRY_Z)
    s = go(env, (-0.05, 0.18))                          # the star dropped in free space lands on the table
    assert abs(obj(s, STAR)[2] - _BOTTOM[STAR]) < 2e-3
    np.testing.assert_allclose(obj(s, STAR)[:2], (-0.05, 0.18), atol=2e-3)
    # the prism put mostly past the block's edge topples off it onto the cylinder
    go(env, obj(s0, PRISM)[:2])
    s = go(env, cyl_xy + (0.05, 0.0))
    assert obj(s, PRISM)[2] < CYL_H + 2 * _BOTTOM[BLOCK]
    assert obj(s, PRISM)[0] - cyl_xy[0] > 0.04                       # beside the block, not inside it


def test_seeding_reproduces_episode():
    e1, e2 = envs.make("bandu"), envs.make("bandu")
    rng = np.random.default_rng(6)
    e2.reset(seed=1)
    for a in rng.uniform(-1, 1, (7, 2)).astype(np.float32):   # a different history first
        e2.step(a)
    actions = rng.uniform(-1, 1, (12, 2)).astype(np.float32)
    task = e1.unwrapped
    e1.reset(seed=123)
    start = task._achieved()
    actions[:4] = [task.xy_to_action(obj(start, STAR)[:2]), task.xy_to_action(obj(start, CYLINDER)[:2]),
                   task.xy_to_action(obj(start, PRISM)[:2]), actions[5]]        # move objects for sure
    trajs = []
    for e in (e1, e2):
        obs, _ = e.reset(seed=123)
        trajs.append([obs["observation"]] + [e.step(a)[0]["observation"] for a in actions])
    trajs = np.array(trajs)
    np.testing.assert_array_equal(trajs[0], trajs[1])
    assert not np.array_equal(trajs[0][1:3], trajs[0][0:2])
    o3, _ = e1.reset(seed=124)
    assert not np.array_equal(o3["observation"], trajs[0][0])
    e1.close()
    e2.close()


def test_observation_space_contains_observations():
    e = envs.make("bandu")
    rng = np.random.default_rng(3)
    space = e.observation_space
    for seed in range(2):
        obs, _ = e.reset(seed=seed)
        assert space.contains(obs)
        for a in rng.uniform(-1, 1, (12, 2)).astype(np.float32):
            obs, *_ = e.step(a)
            assert space.contains(obs), obs
        e.reset(seed=seed)
        for a in e.unwrapped.scripted_demo(rng):
            obs, *_ = e.step(a)
            assert space.contains(obs), obs
    e.close()


def test_render_state(env):
    task = env.unwrapped
    g, s = task.goal, np.array(DEFAULT_START)
    h = s.copy()                                        # the star held high over the tool's spot
    h[TOOL] = (0.1, 0.1)
    h[object_slice(STAR)] = (0.1, 0.1, CARRY_Z)
    h[HOLDING] = 1.0
    img_s, img_h, img_g = task.render_state(s, g), task.render_state(h, g), task.render_state(g, g)
    for img in (img_s, img_h, img_g):
        assert img.shape == (128, 128, 3) and img.dtype == np.uint8
        assert img.std() > 10                           # not blank
    assert np.abs(img_s.astype(int) - img_h).sum(-1).astype(bool).sum() > 50
    assert np.abs(img_s.astype(int) - img_g).sum(-1).astype(bool).sum() > 100
    # the goal is drawn: another goal changes the picture of the same state
    assert not np.array_equal(img_s, task.render_state(s, castle_state((0.1, -0.05))))
    assert task.render_state(s, g, size=64).shape == (64, 64, 3)
    rgb = envs.make("bandu", render_mode="rgb_array")
    rgb.reset(seed=0)
    assert rgb.render().shape == (128, 128, 3)
    rgb.close()


def test_goal_and_start_kwargs_and_errors():
    e = envs.make("bandu", goal=(0.05, -0.05))
    np.testing.assert_allclose(e.unwrapped.goal, castle_state((0.05, -0.05)))
    obs, _ = e.reset(seed=0, options={"goal": (-0.05, 0.1)})
    np.testing.assert_allclose(obs["desired_goal"], castle_state((-0.05, 0.1)), atol=1e-6)
    e.close()
    overlap = np.array(DEFAULT_START)
    overlap[object_slice(BLOCK)][:2] = obj(overlap, CYLINDER)[:2] + 0.05
    stacked = np.array(DEFAULT_START)
    stacked[object_slice(BLOCK)][2] += 0.05
    for kwargs in ({"goal": (0.19, 0.0)}, {"goal": [0.0] * 5}, {"start_jitter": 0.1}, {"n_substeps": 0},
                   {"start": np.r_[DEFAULT_START[:HOLDING], 1.0]}, {"start": overlap}, {"start": stacked}):
        with pytest.raises(ValueError):
            envs.make("bandu", **kwargs)
    with pytest.raises(ValueError):
        envs.make("bandu").reset(options={"nope": 1})


def test_env_checker():
    e = envs.make("bandu")
    check_env(e.unwrapped, skip_render_check=True)
    e.close()


def test_preset_weighs_each_objects_height_and_nothing_else():
    # the castle and its wrong-order twins differ in the objects' z only: the preset weighs those 5x
    import torch

    from fewhug.builder import env_info, make_env, make_policy
    from fewhug.config import defaults_for
    from fewhug.nets import CoordinateScale

    cfg = defaults_for("bandu")
    heights = [object_slice(i).stop - 1 for i in (CYLINDER, PRISM, BLOCK, STAR)]
    for net in (cfg.policy.net, cfg.selector.net):
        scale = np.asarray(net.coordinate_scale)
        assert scale.shape == (STATE_DIM,)
        assert np.all(scale[heights] == 5.0)
        assert np.all(np.delete(scale, heights) == 1.0)
    env = make_env(cfg)
    try:
        policy = make_policy(cfg, env_info(env, 0))
    finally:
        env.close()
    layer = next(m for m in policy.body if isinstance(m, CoordinateScale))
    state = torch.as_tensor(np.asarray(DEFAULT_START, np.float32))[None]
    goal = torch.as_tensor(np.asarray(DEFAULT_GOAL, np.float32))[None]
    scaled = layer(policy.body[0](torch.cat([state, goal], dim=-1)))[0].numpy()
    np.testing.assert_allclose(scaled[heights], 5 * np.asarray(DEFAULT_START)[heights] / 0.25, rtol=1e-5)
    np.testing.assert_allclose(scaled[STATE_DIM + TOOL.start], DEFAULT_GOAL[TOOL.start] / 0.25, rtol=1e-5)
