"""The env contract, over every registered env: Gymnasium's checker, gymnasium-robotics' GoalEnv API
(``compute_reward`` / ``compute_terminated`` / ``compute_truncated`` agree with ``step``), and
``render()`` following ``render_mode``."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from fewhug import envs

# and the outside example envs/README.md points to (a module of the repository, not of the package)
ALL = sorted(envs.ENVS) + ["examples.three_rooms:ThreeRooms"]


@pytest.mark.parametrize("name", ALL)
def test_every_registered_env_keeps_the_goal_env_contract(name):
    env = envs.make(name)
    task = env.unwrapped
    check_env(task, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        ag, g = obs["achieved_goal"], obs["desired_goal"]
        assert bool(task.compute_terminated(ag, g, info)) == terminated
        assert float(task.compute_reward(ag, g, info)) == reward
        if not truncated:  # the TimeLimit wrapper truncates at T; the env itself never does
            assert bool(task.compute_truncated(ag, g, info)) is False
    # batched like the task functions: (n, ...) goals in, (n,) out
    batch = np.stack([obs["achieved_goal"]] * 4)
    assert task.compute_terminated(batch, np.stack([obs["desired_goal"]] * 4)).shape == (4,)
    assert task.render() is None  # no render_mode: Gymnasium's API returns None
    env.close()


def test_every_discrete_env_takes_whole_moves_and_refuses_the_rest():
    """One rule for every registered discrete env (envs/base.py: discrete_action): an integer in any of the
    forms the actors and Stable-Baselines3 pass is taken; a fraction, a bool, two numbers or an out-of-range
    move is refused with the same message, never truncated to a move."""
    checked = []
    for name in sorted(envs.ENVS):
        env = envs.make(name)
        if isinstance(env.action_space, gym.spaces.Discrete):
            task, n = env.unwrapped, int(env.action_space.n)
            for good in (0, n - 1, np.int64(1), np.array(1), np.array([1]), 2.0):
                env.reset(seed=0)
                task.step(good)
            for bad in (n, -1, 2.5, True, np.array([1, 2]), np.array([]), "3"):
                env.reset(seed=0)
                with pytest.raises(ValueError, match=rf"action must be an integer in \[0, {n - 1}\]"):
                    task.step(bad)
            checked.append(name)
        env.close()
    assert {"four_rooms", "maze", "pusher_walls", "kitchen", "block_stacking_divider", "bandu_divider"} <= set(checked)


@pytest.mark.parametrize("name", ALL)
def test_every_registered_env_pickles_and_deep_copies_mid_episode(name):
    """A copy (vector envs, checkpoints, multiprocessing) is at the same state and steps the same way;
    simulator clients and GL contexts are made anew in the copy."""
    import copy
    import pickle

    env = envs.make(name)
    env.reset(seed=0)
    env.action_space.seed(0)  # the same actions every run: a copy's physics agree closely, not bit for bit
    for _ in range(2):
        env.step(env.action_space.sample())
    for make_twin in (lambda e: pickle.loads(pickle.dumps(e)), copy.deepcopy):
        twin = make_twin(env)  # of the env as it is now (it steps on below)
        np.testing.assert_array_equal(twin.unwrapped._achieved(), env.unwrapped._achieved())
        action = env.action_space.sample()
        ours, theirs = env.step(action)[0]["achieved_goal"], twin.step(action)[0]["achieved_goal"]
        # a simulator's contact caches are not copied: the next state agrees to the observation rounding
        tol = 1.0 if ours.dtype == np.uint8 else 2e-4
        np.testing.assert_allclose(np.asarray(theirs, float), np.asarray(ours, float), atol=tol)
        twin.close()
    env.close()


@pytest.mark.parametrize("first", ["import mujoco", "import gymnasium_robotics"])
def test_importing_mujoco_before_fewhug_never_aborts_rendering(first):
    """MuJoCo imported first (MUJOCO_GL unset, no display) cannot render offscreen: every MuJoCo env
    then draws with OpenCV, and making a second renderer never aborts the interpreter."""
    import os
    import subprocess
    import sys

    code = (f"{first}\nfrom fewhug import envs\n"
            "for name in ('pusher_walls', 'pusher_walls', 'kitchen'):\n"
            "    e = envs.make(name, render_mode='rgb_array'); e.reset(seed=0)\n"
            "    assert e.render().shape == (128, 128, 3)\n"
            "print('rendered')\n")
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}
    proc = subprocess.run([sys.executable, "-W", "ignore", "-c", code], env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0 and "rendered" in proc.stdout, proc.stderr[-2000:]
