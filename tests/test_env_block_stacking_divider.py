"""Tests of block stacking behind a divider: the stepping tool, the divider, the oracle around it, the demo."""

from __future__ import annotations

import numpy as np
import pytest
from fewhug.envs import action_index
from fewhug.envs.block_stacking import CARRY_Z, TOOL, block_slice
from fewhug.envs.block_stacking_divider import (
    GAP_CENTRE,
    GAP_LO,
    N_ACTIONS,
    STEP,
    TOGGLE,
    WALL_HALF,
    around_divider,
    in_divider,
)

from fewhug import envs

LEFT, UP = action_index(-1, 0), action_index(0, 1)


@pytest.fixture()
def env():
    e = envs.make("block_stacking_divider")
    yield e
    e.close()


def test_registration_spaces_and_bad_actions(env):
    assert "block_stacking_divider" in envs.ENVS
    assert env.spec.max_episode_steps == 70 == env.unwrapped.max_episode_steps
    assert env.action_space.n == N_ACTIONS == 10
    obs, info = env.reset(seed=0)
    assert info == {"is_success": False, "blocks_placed": 0}
    for bad in (10, -1, 2.5, np.array([1, 2])):
        with pytest.raises(ValueError, match="action must be an integer"):
            env.unwrapped.step(bad)
    with pytest.raises(ValueError, match="inside the divider"):
        envs.make("block_stacking_divider", start=[0.0, -0.1] + list(obs["observation"][2:]))
    with pytest.raises(ValueError, match="no image observations"):
        envs.make("block_stacking_divider", image_obs=True)


def test_the_tool_steps_and_never_crosses_the_divider_below_the_gap(env):
    obs, _ = env.reset(seed=1)
    s0 = obs["observation"].astype(np.float64)
    s = env.step(UP)[0]["observation"]
    np.testing.assert_allclose(s[TOOL], s0[TOOL] + (0, STEP), atol=1e-4)  # one step of 0.05
    for _ in range(10):  # walk left: stopped at the divider, on the right
        s = env.step(LEFT)[0]["observation"]
    assert 0 < s[0] - WALL_HALF < STEP and s[1] < GAP_LO
    for _ in range(8):  # up to the gap: now it goes through
        s = env.step(UP)[0]["observation"]
    assert s[1] > GAP_LO
    for _ in range(10):
        s = env.step(LEFT)[0]["observation"]
    assert s[0] < -WALL_HALF
    rng = np.random.default_rng(0)
    side_changes_below_gap = 0
    for _ in range(2000):  # random moves: a change of side only ever happens through the gap
        before = env.unwrapped._tool.copy()
        env.step(int(rng.integers(9)))
        after = env.unwrapped._tool
        assert not in_divider(after)
        if (before[0] > 0) != (after[0] > 0) and abs(before[0]) > WALL_HALF and abs(after[0]) > WALL_HALF:
            side_changes_below_gap += 1
        assert np.all(np.abs(after) <= 0.2 + 1e-9)
    assert side_changes_below_gap == 0


def test_a_picked_cube_travels_with_the_tool_and_lands_where_it_is_placed(env):
    obs, _ = env.reset(seed=2)
    task = env.unwrapped
    red = obs["observation"][block_slice(0)].copy()
    for a in task._path(task._tool, red[:2])[0]:
        env.step(a)
    s, *_, info = env.step(TOGGLE)
    assert info["primitive"] == "pick" and info["holding"] and s["observation"][-1] == 1.0
    s = env.step(UP)[0]["observation"]
    np.testing.assert_allclose(s[block_slice(0)], (*s[TOOL], CARRY_Z), atol=1e-4)  # carried under the tool
    s, *_, info = env.step(TOGGLE)
    assert info["primitive"] == "place" and not info["holding"]
    np.testing.assert_allclose(s["observation"][block_slice(0)], (*s["observation"][TOOL], 0.025), atol=2e-3)


def test_the_oracle_goes_round_through_the_gap():
    a, b = np.array([0.1, -0.1, 0.0]), np.array([-0.1, -0.1, 0.0])
    assert around_divider(a, b) == pytest.approx(2 * np.linalg.norm(a[:2] - GAP_CENTRE))  # not 0.2 straight
    c = np.array([0.1, 0.1, 0.05])
    assert around_divider(a, c) == pytest.approx(np.hypot(0.2, 0.05))  # one side: straight
    batch = around_divider(np.stack([a, a]), np.stack([b, c]))
    assert batch.shape == (2,) and batch[0] > batch[1]


def test_scripted_demo_solves_it_within_T_and_the_oracle_never_rises():
    e = envs.make("block_stacking_divider")
    task = e.unwrapped
    for seed in range(4):  # jittered starts
        obs, _ = e.reset(seed=seed)
        actions = task.scripted_demo(np.random.default_rng(seed))
        assert 40 <= len(actions) <= task.max_episode_steps
        d = [task.oracle_distance(obs["achieved_goal"], task.goal)]
        for a in actions:
            obs, reward, terminated, truncated, info = e.step(a)
            d.append(task.oracle_distance(obs["achieved_goal"], task.goal))
        assert info["is_success"] and reward == 1.0 and d[-1] == 0.0
        assert np.all(np.diff(d) <= 1e-9), d
    e.close()


def test_render_shows_the_divider():
    plain, divided = envs.make("block_stacking", render_mode="rgb_array"), envs.make(
        "block_stacking_divider", render_mode="rgb_array")
    obs, _ = divided.reset(seed=0)
    img = divided.unwrapped.render_state(obs["achieved_goal"], obs["desired_goal"])
    other = plain.unwrapped.render_state(obs["achieved_goal"], obs["desired_goal"])
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8
    assert np.abs(img.astype(int) - other.astype(int)).sum(-1).astype(bool).mean() > 0.005  # the divider's pixels
    plain.close()
    divided.close()
