"""Tests of the suction envs behind a divider (envs/divider.py): block_stacking_divider and bandu_divider.
The stepping tool, the divider, the oracle around it, the scripted demo, the castle on the lattice."""

from __future__ import annotations

import numpy as np
import pytest

from fewhug import envs
from fewhug.envs import action_index
from fewhug.envs.bandu_divider import STEP as BANDU_STEP
from fewhug.envs.block_stacking_divider import GAP_CENTRE, around_divider
from fewhug.envs.divider import N_ACTIONS, TOGGLE

LEFT, UP, DOWN = action_index(-1, 0), action_index(0, 1), action_index(0, -1)
# per env: T, the scripted demo's length, the info key of objects in place, the env without the divider
CASES = {"block_stacking_divider": (70, 50, "blocks_placed", "block_stacking"),
         "bandu_divider": (90, 67, "objects_placed", "bandu")}


@pytest.fixture(params=sorted(CASES))
def env(request):
    e = envs.make(request.param)
    e.name = request.param
    yield e
    e.close()


def test_registration_spaces_and_bad_actions(env):
    name = env.name
    horizon, _, placed_key, _ = CASES[name]
    assert env.spec.max_episode_steps == horizon == env.unwrapped.max_episode_steps
    assert env.action_space.n == N_ACTIONS == 10
    obs, info = env.reset(seed=0)
    assert info == {"is_success": False, placed_key: 0}
    for bad in (10, -1, 2.5, np.array([1, 2])):
        with pytest.raises(ValueError, match="action must be an integer"):
            env.unwrapped.step(bad)
    with pytest.raises(ValueError, match="inside the divider"):
        envs.make(name, start=[0.0, -0.1] + list(obs["observation"][2:]))
    start = obs["observation"].astype(np.float64)
    start[env.unwrapped.object_slice(0)][:2] = (0.0, -0.1)
    with pytest.raises(ValueError, match="overlaps the divider"):
        envs.make(name, start=start, start_jitter=0.0)
    with pytest.raises(ValueError, match="start_jitter"):
        envs.make(name, start_jitter=0.02)


def test_the_tool_steps_and_never_crosses_the_divider_below_the_gap(env):
    task = env.unwrapped
    divider, step = task.divider, task.step_size
    obs, _ = env.reset(seed=1)
    s0 = obs["observation"].astype(np.float64)
    s = env.step(LEFT)[0]["observation"]
    np.testing.assert_allclose(s[:2], s0[:2] + (-step, 0), atol=1e-4)  # one step
    for _ in range(20):  # down to the front row, then left: stopped at the divider, on the right
        s = env.step(DOWN)[0]["observation"]
    for _ in range(20):
        s = env.step(LEFT)[0]["observation"]
    assert 0 < s[0] - divider.wall_half < step and s[1] < divider.gap_lo
    for _ in range(20):  # up to the gap: now it goes through
        s = env.step(UP)[0]["observation"]
    assert s[1] > divider.gap_lo
    for _ in range(20):
        s = env.step(LEFT)[0]["observation"]
    assert s[0] < -divider.wall_half
    rng = np.random.default_rng(0)
    side_changes_below_gap = 0
    for _ in range(2000):  # random moves: a change of side only ever happens through the gap
        before = task._tool.copy()
        env.step(int(rng.integers(9)))
        after = task._tool
        assert not divider.contains(after)
        if ((before[0] > 0) != (after[0] > 0) and abs(before[0]) > divider.wall_half
                and abs(after[0]) > divider.wall_half):
            side_changes_below_gap += 1
        assert np.all(np.abs(after) <= divider.workspace_half + 1e-9)
    assert side_changes_below_gap == 0


def test_a_picked_object_travels_with_the_tool_and_lands_where_it_is_placed(env):
    obs, _ = env.reset(seed=2)
    task = env.unwrapped
    first = obs["observation"][task.object_slice(0)].copy()
    for a in task._path(task._tool, first[:2])[0]:
        env.step(a)
    s, *_, info = env.step(TOGGLE)
    assert info["primitive"] == "pick" and info["holding"] and s["observation"][-1] == 1.0
    s = env.step(DOWN)[0]["observation"]
    np.testing.assert_allclose(s[task.object_slice(0)], (*s[:2], task.carry_z), atol=1e-4)  # under the tool
    s, *_, info = env.step(TOGGLE)
    assert info["primitive"] == "place" and not info["holding"]
    np.testing.assert_allclose(s["observation"][task.object_slice(0)],
                               (*s["observation"][:2], task.OBJECTS[0].bottom), atol=2e-3)  # on the table


def test_the_oracle_goes_round_through_the_gap():
    a, b = np.array([0.1, -0.1, 0.0]), np.array([-0.1, -0.1, 0.0])
    assert around_divider(a, b) == pytest.approx(2 * np.linalg.norm(a[:2] - GAP_CENTRE))  # not 0.2 straight
    c = np.array([0.1, 0.1, 0.05])
    assert around_divider(a, c) == pytest.approx(np.hypot(0.2, 0.05))  # one side: straight
    batch = around_divider(np.stack([a, a]), np.stack([b, c]))
    assert batch.shape == (2,) and batch[0] > batch[1]


def test_scripted_demo_solves_it_within_T_and_the_oracle_never_rises(env):
    task = env.unwrapped
    _, demo_length, _, _ = CASES[env.name]
    for seed in range(4):  # jittered starts
        obs, _ = env.reset(seed=seed)
        actions = task.scripted_demo(np.random.default_rng(seed))
        assert len(actions) == demo_length <= task.max_episode_steps
        d = [task.oracle_distance(obs["achieved_goal"], task.goal)]
        for a in actions:
            obs, reward, terminated, truncated, info = env.step(a)
            d.append(task.oracle_distance(obs["achieved_goal"], task.goal))
        assert info["is_success"] and reward == 1.0 and d[-1] == 0.0
        assert np.all(np.diff(d) <= 1e-9), d


def test_a_stage_never_costs_more_than_its_bonus(env):
    """Along random walks, the oracle lies in stage k's band [bonus * (n - 1 - k), bonus * (n - k)): an object
    placed always brings the distance down, however far the next one is."""
    task = env.unwrapped
    n, bonus = len(task.OBJECTS), task.stage_bonus
    rng = np.random.default_rng(3)
    ks = set()
    for seed in range(4):  # episodes half along the demo, half random
        env.reset(seed=seed)
        plan: list = []  # the demo from the last state it was planned in (planning costs ~0.1 s)
        for _ in range(task.max_episode_steps):
            if rng.random() < 0.6:
                plan = plan or list(task.scripted_demo())
                a = plan.pop(0) if plan else int(rng.integers(N_ACTIONS))
            else:
                a, plan = int(rng.integers(N_ACTIONS)), []  # off the plan: plan again from where it leads
            s = env.step(a)[0]["achieved_goal"]
            k, d = int(task.placed(s, task.goal)), float(task.oracle_distance(s, task.goal))
            ks.add(k)
            if k < n:
                assert bonus * (n - 1 - k) <= d < bonus * (n - k), (k, d)
    assert len(ks) >= 2  # more than one stage was seen


def test_the_castle_lies_on_the_tool_lattice():
    """bandu_divider's step: every castle position is within 3 mm of a lattice point of the default start."""
    e = envs.make("bandu_divider", start_jitter=0.0)
    task = e.unwrapped
    e.reset(seed=0)
    origin = task._tool.copy()
    for i in range(len(task.OBJECTS)):
        xy = task.goal[task.object_slice(i)][:2]
        cells = (xy - origin) / BANDU_STEP
        assert np.all(np.abs(cells - np.round(cells)) * BANDU_STEP <= 0.003), (i, xy)
    e.close()


def test_render_shows_the_divider(env):
    name = env.name
    plain, divided = envs.make(CASES[name][3], render_mode="rgb_array"), envs.make(name, render_mode="rgb_array")
    obs, _ = divided.reset(seed=0)
    img = divided.unwrapped.render_state(obs["achieved_goal"], obs["desired_goal"])
    other = plain.unwrapped.render_state(obs["achieved_goal"], obs["desired_goal"])
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8
    assert np.abs(img.astype(int) - other.astype(int)).sum(-1).astype(bool).mean() > 0.005  # the divider's pixels
    plain.close()
    divided.close()
