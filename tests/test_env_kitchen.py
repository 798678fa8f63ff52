"""Tests of the MuJoCo Franka kitchen (slide cabinet, microwave, hinge cabinet in order): spaces,
door kinematics, oracle, demos, contacts, seeding, argument checks, rendering."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from helpers import run_actions

from fewhug import envs
from fewhug.envs.kitchen import (
    CLOSE,
    DEFAULT_GOAL,
    DOOR_JOINTS,
    DOOR_TARGETS,
    HANDLE_SITES,
    N_ACTIONS,
    NOOP,
    ORIGIN,
    SUBTASK_TOL,
    Kitchen,
    move_index,
    mujoco,
)

FORWARD = move_index(0, 1, 0)


@pytest.fixture(scope="module")
def env():
    e = envs.make("kitchen")
    yield e
    e.close()


def drive_to(env, point, max_steps=60):
    """Greedy moves of the hand to a kitchen-frame point (until no move gets closer)."""
    task = env.unwrapped
    for _ in range(max_steps):
        a = task._toward(task._achieved()[:3], np.asarray(point, dtype=np.float64))
        if a == NOOP:
            break
        env.step(a)


def state(hand=(0.0, 0.0, 0.0), yaw=0.0, grip=1.0, doors=(0.0, 0.0, 0.0)):
    return np.array([*hand, yaw, grip, *doors], dtype=np.float64)


def test_registration_and_spaces(env):
    assert "kitchen" in envs.ENVS
    assert env.spec.max_episode_steps == 200 == env.unwrapped.max_episode_steps
    assert env.action_space.n == N_ACTIONS == 31
    obs, info = env.reset(seed=0)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    for v in obs.values():
        assert v.dtype == np.float32 and v.shape == (8,)
        assert env.observation_space["observation"].contains(v)
    np.testing.assert_array_equal(obs["observation"], obs["achieved_goal"])
    np.testing.assert_array_equal(obs["desired_goal"], np.float32(DEFAULT_GOAL))
    assert DEFAULT_GOAL[5:] == DOOR_TARGETS == (0.37, -0.75, 1.45)
    assert info == {"is_success": False, "subtasks_done": 0, "subtask_fraction": 0.0}
    task = env.unwrapped
    assert task.goal_dim == 8
    np.testing.assert_array_equal(obs["observation"][5:], 0.0)            # doors closed
    assert obs["observation"][4] > 0.95                                   # gripper open
    assert np.all(np.abs(obs["observation"][:3] - task.start[:3]) <= task.start_jitter + 2e-3)
    assert move_index(0, 0, 0) == NOOP == 13 and move_index(-1, -1, -1) == 0 and move_index(1, 1, 1) == 26


def test_handle_positions_follow_the_model_kinematics(env):
    task = env.unwrapped
    m = task.model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    lo, hi = np.array([m.joint(n).range for n in DOOR_JOINTS]).T
    for q in rng.uniform(lo, hi, size=(5, 3)):
        mujoco.mj_resetDataKeyframe(m, d, 0)
        for name, v in zip(DOOR_JOINTS, q):
            d.qpos[m.joint(name).qposadr[0]] = v
        mujoco.mj_kinematics(m, d)
        want = np.array([d.site_xpos[m.site(s).id] for s in HANDLE_SITES]) - ORIGIN
        np.testing.assert_allclose(task.handle_positions(state(doors=q)), want, atol=1e-9)
    assert task.handle_positions(np.zeros((4, 2, 8))).shape == (4, 2, 3, 3)


def test_oracle_stages_success_and_subtask_count(env):
    task = env.unwrapped
    g = np.array(DEFAULT_GOAL)
    b = task.stage_bonus
    closed = np.zeros(3)
    h = task.handle_positions(state(doors=closed))
    # stage 0: hand at the slide handle, everything closed: |slide goal - slide| + 2 bonus
    s0 = state(hand=h[0], doors=closed)
    assert task.oracle_distance(s0, g) == pytest.approx(0.37 + 2 * b)
    # stage 1: slide done; the hand at the (closed) microwave's handle
    s1 = state(hand=h[1], doors=(0.37, 0.0, 0.0))
    assert task.oracle_distance(s1, g) == pytest.approx(0.75 + b)
    # stage 2: slide and microwave done; 0.3 m from the hinge handle, door half open
    hh = task.handle_positions(state(doors=(0.37, -0.75, 0.7)))[2]
    s2 = state(hand=hh + [0.3, 0.0, 0.0], doors=(0.37, -0.75, 0.7))
    assert task.oracle_distance(s2, g) == pytest.approx(0.3 + 0.75)
    # finishing a stage always lowers the distance, from anywhere in the stage before
    far = state(hand=(0.7, -0.4, -0.5), doors=(0.37, 0.0, 0.0))
    assert task.oracle_distance(far, g) < task.oracle_distance(s0, g) - 0.3
    # the sub-tasks count in order; success needs all three within tolerance; the arm is ignored
    out_of_order = state(doors=(0.0, -0.75, 1.45))
    assert task.subtasks_done(out_of_order, g) == 0 and not task.is_success(out_of_order, g)
    done = state(hand=(0.5, -0.3, 0.0), doors=np.array(DOOR_TARGETS) - 0.9 * SUBTASK_TOL)
    assert task.is_success(done, g) and task.subtasks_done(done, g) == 3 and task.subtask_fraction(done, g) == 1.0
    nearly = state(doors=(0.37, -0.75, 1.45 - 1.1 * SUBTASK_TOL[2]))
    assert not task.is_success(nearly, g) and task.subtasks_done(nearly, g) == 2
    # batched: (..., 8) -> (...)
    batch = np.stack([s0, s1, s2, done])
    assert task.subtasks_done(batch, g).tolist() == [0, 1, 2, 3]
    assert task.is_success(batch, g).tolist() == [False, False, False, True]
    assert task.oracle_distance(batch[None].repeat(3, 0), g).shape == (3, 4)


def test_scripted_demo_opens_the_three_doors_and_descends_the_oracle():
    env = envs.make("kitchen")
    task = env.unwrapped
    for seed, noise in ((0, 0.0), (1, 0.05)):
        env.reset(seed=seed)
        start = task._achieved()
        actions = task.scripted_demo(np.random.default_rng(seed), noise=noise)
        np.testing.assert_array_equal(task._achieved(), start)      # planning does not move the env
        assert 0 < len(actions) <= task.max_episode_steps
        states = run_actions(env, actions)
        d = task.oracle_distance(states, task.goal)
        success = task.is_success(states, task.goal)
        assert success[-1] and not success[:-1].any()                # success at the end, and only there
        stage = task.subtasks_done(states, task.goal)
        assert stage[0] == 0 and stage[-1] == 3 and np.all(np.diff(stage) >= 0)   # never goes back
        assert d[0] > 7.0 and d[-1] < 0.3
        assert np.all(np.diff(d[::10]) < 0.05), d[::10]              # descends (up to hand wiggles)
        assert np.all(d <= np.minimum.accumulate(d) + 0.15)          # never far above the best so far
        # the arm really moved the doors there (the joints are physics, not set)
        np.testing.assert_array_less(np.abs(states[-1, 5:] - np.array(DOOR_TARGETS)), SUBTASK_TOL)
        if noise == 0.0:
            # no no-op (letting a door coast, say): the state has no velocities, so a policy cloned
            # from the demo would take it where nothing moves and repeat it to the end
            assert NOOP not in actions
    env.close()


def test_closed_doors_hold_against_the_hand_and_a_settled_state_reads_the_same():
    env = envs.make("kitchen", start_jitter=0.0)
    task = env.unwrapped
    m, d = task.model, task.data
    # press forward into the closed right hinge door (away from its handle) and into the microwave door
    for point, door, face in (((-0.10, 0.10, 0.30), 2, "hingerightdoor"), ((-0.55, -0.05, -0.40), 1, "microdoorroot")):
        env.reset(seed=0)
        env.step(CLOSE)
        drive_to(env, point)
        states = run_actions(env, [FORWARD] * 25)
        assert abs(states[-1, 5 + door]) < 0.03                       # the door stayed closed
        touching = [d.contact[i].dist for i in range(d.ncon)
                    if face in (m.body(m.geom_bodyid[d.contact[i].geom[0]]).name,
                                m.body(m.geom_bodyid[d.contact[i].geom[1]]).name)]
        assert touching and min(touching) > -0.005                    # touching it, not inside it
        assert np.ptp(states[-10:, 1]) < 0.01                         # and stopped there
    # untouched doors stay exactly closed; the hand comes to rest, and then reads exactly the same
    env.reset(seed=0)
    states = run_actions(env, [move_index(1, 0, 0)] * 3 + [NOOP] * 12)
    np.testing.assert_array_equal(states[-1], states[-2])
    np.testing.assert_array_equal(states[:, 5:], 0.0)
    env.close()


def test_seeding_reproduces_an_episode_exactly():
    e1, e2 = envs.make("kitchen"), envs.make("kitchen")
    actions = np.random.default_rng(6).integers(0, N_ACTIONS, size=80)
    o1, _ = e1.reset(seed=123)
    o2, _ = e2.reset(seed=123)
    t1, t2 = [o1["observation"]], [o2["observation"]]
    for a in actions:
        t1.append(e1.step(a)[0]["observation"])
        t2.append(e2.step(a)[0]["observation"])
    np.testing.assert_array_equal(np.array(t1), np.array(t2))
    assert np.ptp(np.array(t1)[:, :3], axis=0).max() > 0.05           # it did move
    o3, _ = e1.reset(seed=124)
    assert not np.array_equal(o3["observation"], t1[0])
    o4, _ = e1.reset(seed=123)                                         # the same env again, same start
    np.testing.assert_array_equal(o4["observation"], t1[0])


def test_start_jitter_goal_and_invalid_arguments():
    env = envs.make("kitchen", start_jitter=0.0).unwrapped
    o1, _ = env.reset(seed=5)
    o2, _ = env.reset(seed=6)
    np.testing.assert_array_equal(o1["observation"], o2["observation"])
    goal = (0.2, -0.6, 1.0)                                              # the door values only
    obs, _ = env.reset(options={"goal": goal})
    np.testing.assert_array_equal(obs["desired_goal"][5:], np.float32(goal))
    np.testing.assert_array_equal(obs["desired_goal"][:5], np.float32(DEFAULT_GOAL[:5]))
    assert envs.make("kitchen", goal=DEFAULT_GOAL[:5] + goal).unwrapped.goal.tolist() == list(DEFAULT_GOAL[:5] + goal)
    for bad, name in (({"goal": (0.2, 0.1)}, "goal"), ({"goal": (0.5, -0.75, 1.45)}, "slide cabinet"),
                      ({"goal": (0.37, 0.3, 1.45)}, "microwave"), ({"goal": (2.0,) + DEFAULT_GOAL[1:]}, "workspace"),
                      ({"start": (0.0,) * 4 + (1.0, 0.0, 0.0, 5.0)}, "hinge cabinet"),
                      ({"start_jitter": -1}, "start_jitter"), ({"n_substeps": 0}, "n_substeps"),
                      ({"step_size": 1.0}, "step_size"), ({"rot_step": "x"}, "rot_step"),
                      ({"render_backend": "vulkan"}, "render_backend")):
        with pytest.raises(ValueError, match=name):
            envs.make("kitchen", **bad)
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"goals": goal})
    with pytest.raises(ValueError, match="action"):
        env.step(31)


def yellow(img):
    return int(((img[..., 0] > 200) & (img[..., 1] > 160) & (img[..., 2] < 90)).sum())


@pytest.mark.parametrize("backend", ["auto", "cv2"])
def test_render_state_draws_state_and_goal(backend):
    env = envs.make("kitchen", render_backend=backend, render_mode="rgb_array")
    task = env.unwrapped
    g = task.goal
    a = task.start.copy()
    b = np.array(DEFAULT_GOAL)                                           # all three open, the hand at the hinge
    img_a, img_b = task.render_state(a, g), task.render_state(b, g)
    for img in (img_a, img_b):
        assert img.shape == (128, 128, 3) and img.dtype == np.uint8
        assert img.std() > 20                                            # not blank
        assert yellow(img) > 20                                          # the goal's handles and ticks
    assert np.abs(img_a.astype(int) - img_b.astype(int)).sum() > 50_000
    # the strip at the bottom (19 rows at 128 px): one bar per door, empty at the start, green when done
    def green(img):
        return int(((img[-19:, :, 1] > 150) & (img[-19:, :, 0] < 120) & (img[-19:, :, 2] < 120)).sum())
    assert green(img_a) == 0 and green(img_b) > 800
    assert task.render_state(a, g, size=64).shape == (64, 64, 3)
    np.testing.assert_array_equal(task.render_state(a, g), img_a)         # one state, one picture
    env.reset(seed=0)
    assert env.render().shape == (128, 128, 3)
    env.close()


def test_render_state_from_other_threads():
    """The label gateway renders from request threads: each gets its own GL context, same picture."""
    from concurrent.futures import ThreadPoolExecutor

    task = envs.make("kitchen").unwrapped
    s = np.array(DEFAULT_GOAL)
    ref = task.render_state(s, task.goal, 96)
    with ThreadPoolExecutor(2) as ex:
        imgs = list(ex.map(lambda _: task.render_state(s, task.goal, 96), range(4)))
    assert all(np.array_equal(img, ref) for img in imgs)
    task.close()


def test_env_checker_and_entry_point():
    e = envs.make("kitchen")
    assert isinstance(e.unwrapped, Kitchen)
    check_env(e.unwrapped, skip_render_check=True)
