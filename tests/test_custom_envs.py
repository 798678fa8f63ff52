"""A user's own env, defined outside FewHug, resolved by name in every process: ``module:Class``,
``module:registered_id`` and installed packages' ``fewhug.envs`` entry points."""

import importlib
import sys
import textwrap

import pytest

from fewhug import envs
from fewhug.envs import registry

LINE = textwrap.dedent('''
    """A point on [0, 1] that must reach x = 0.9 (envs/README.md's example, defined outside FewHug)."""
    import cv2
    import gymnasium as gym
    import numpy as np

    from fewhug import envs
    from fewhug.envs.base import GoalEnv, discrete_action


    class Line(GoalEnv):
        max_episode_steps, goal_dim, success_radius = 30, 1, 0.05

        def __init__(self, goal=0.9, render_mode=None):
            box = gym.spaces.Box(0.0, 1.0, (1,), np.float32)
            self.observation_space = gym.spaces.Dict(observation=box, achieved_goal=box, desired_goal=box)
            self.action_space = gym.spaces.Discrete(3)
            self.render_mode = render_mode
            self._goal, self._x = np.array([goal]), 0.1

        def _achieved(self):
            return np.array([self._x])

        def _obs(self):
            x = np.float32([self._x])
            return dict(observation=x, achieved_goal=x.copy(), desired_goal=np.float32(self._goal))

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self._x = 0.1
            return self._obs(), {}

        def step(self, a):
            self._x = float(np.clip(self._x + 0.05 * (discrete_action(a, 3) - 1), 0.0, 1.0))
            return self._obs(), 0.0, False, False, {}

        def oracle_distance(self, a, g):
            return np.abs(np.asarray(a, dtype=np.float64) - g)[..., 0]

        def is_success(self, a, g):
            return self.oracle_distance(a, g) < self.success_radius

        def render_state(self, a, g, size=128):
            img = np.full((size, size, 3), 245, np.uint8)
            cv2.circle(img, (int(np.ravel(g)[0] * size), size // 2), 5, (220, 30, 30), -1)
            cv2.circle(img, (int(np.ravel(a)[0] * size), size // 2), 4, (25, 80, 225), -1)
            return img


    envs.register_env("user_line", Line, max_episode_steps=30)
''')


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    """``user_line_env.py`` in a folder of its own on sys.path (as PYTHONPATH would put it)."""
    (tmp_path / "user_line_env.py").write_text(LINE)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "user_line_env"
    sys.modules.pop("user_line_env", None)
    for name in [n for n in registry.ENVS if "user_line" in n or n.startswith("user_line_env")]:
        registry.ENVS.pop(name)


def test_module_and_class_resolve_in_a_fresh_lookup(user_module):
    env = envs.make(f"{user_module}:Line", goal=0.8)
    obs, _ = env.reset(seed=0)
    assert obs["desired_goal"] == pytest.approx([0.8]) and env.spec.max_episode_steps == 30
    assert envs.make(f"{user_module}:user_line").unwrapped.__class__.__name__ == "Line"  # module:registered_id
    assert envs.known(f"{user_module}:Line") and not envs.known(f"{user_module}:Nope")


@pytest.mark.parametrize("name, says", [
    ("no_such_module_xyz:Env", "cannot import"),
    ("json:dumps", "max_episode_steps"),
    ("json:NoSuchThing", "has no"),
    ("no_such_env", "unknown env"),
])
def test_a_name_that_resolves_to_no_env_says_why(name, says):
    with pytest.raises(ValueError, match=says):
        envs.make(name)


def test_fewhug_train_takes_a_module_class_env_and_learns(user_module, tmp_path):
    from fewhug.cli import parse_train_args
    from fewhug.train import train

    summary = train(parse_train_args([
        "--env", f"{user_module}:Line", "--out", str(tmp_path / "run"), "--budget-steps", "3000",
        "--eval-every-steps", "500", "--no-progress", "--policy.net.hidden-sizes", "64", "64",
        "--selector.net.hidden-sizes", "64", "64"]))
    assert summary["env_steps_to_target"] is not None, summary


def test_an_installed_packages_entry_point_registers_its_env(user_module, tmp_path, monkeypatch):
    """A distribution's ``[project.entry-points."fewhug.envs"]`` (its dist-info on sys.path, as pip leaves it)."""
    dist = tmp_path / "user_line_pkg-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: user-line-pkg\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(f"[fewhug.envs]\nuser_line_ep = {user_module}:Line\n")
    monkeypatch.setattr(registry, "_entry_points_loaded", False)
    importlib.invalidate_caches()
    assert envs.make("user_line_ep").spec.max_episode_steps == 30
    registry.ENVS.pop("user_line_ep")


def test_a_preset_registered_with_an_env_is_where_its_config_starts(user_module, tmp_path, monkeypatch):
    """``register_env(..., preset=)``: under a config file and the flags; registered again without one, gone; an
    installed package's env (entry point) gets its preset too. A ``module:Class`` name starts from the defaults."""
    from fewhug.config import defaults_for

    line = importlib.import_module(user_module).Line
    plain = defaults_for(f"{user_module}:Line")
    try:
        envs.register_env("user_line_preset", line, max_episode_steps=30,
                          preset={"budget_steps": 1234, "selector": {"temperature": 0.3}})
        cfg = defaults_for("user_line_preset")
        assert (cfg.budget_steps, cfg.selector.temperature, cfg.selector.lr) == (1234, 0.3, plain.selector.lr)
        assert defaults_for("user_line_preset", {"budget_steps": 99}).budget_steps == 99  # a file wins
        envs.register_env("user_line_preset", line, max_episode_steps=30)
        assert defaults_for("user_line_preset").budget_steps == plain.budget_steps

        (tmp_path / "user_line_plugin.py").write_text(
            f"from fewhug import envs\nfrom {user_module} import Line\n\n\ndef register():\n"
            "    envs.register_env('user_line_plugin', Line, max_episode_steps=30, preset={'budget_steps': 4321})\n")
        dist = tmp_path / "user_line_plugin-1.0.dist-info"
        dist.mkdir()
        (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: user-line-plugin\nVersion: 1.0\n")
        (dist / "entry_points.txt").write_text("[fewhug.envs]\nuser_line_plugin = user_line_plugin:register\n")
        monkeypatch.setattr(registry, "_entry_points_loaded", False)
        importlib.invalidate_caches()
        assert defaults_for("user_line_plugin").budget_steps == 4321
    finally:
        sys.modules.pop("user_line_plugin", None)
        for name in ("user_line_preset", "user_line_plugin"):
            registry.PRESETS.pop(name, None)


def test_fewhug_run_trains_an_outside_env_through_the_gateway(user_module, tmp_path):
    """Every role fewhug run starts (and the gateway drawing the questions, and the HTTP annotator)
    resolves the user's env from the run's config; it learns, with labels only from the web path."""
    import json
    import os
    import subprocess

    from helpers import free_endpoint

    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--env", f"{user_module}:Line", "--actors", "1",
           "--budget-steps", "6000", "--eval-every-steps", "500", "--out", str(out), "--bus.connect", free_endpoint(),
           "--no-progress", "--bus.no-record", "--gateway.enabled", "--gateway.port", "0",
           "--gateway.synthetic-annotators", "1", "--queries.every-episodes", "4",
           "--policy.net.hidden-sizes", "64", "64", "--selector.net.hidden-sizes", "64", "64"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path.parent)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env_steps_to_target"] is not None, summary  # learned to the target
    assert summary["labels_used"] > 0 and summary["status"] == "completed"
    assert "labeller" not in json.loads((out / "pids.json").read_text())  # labels came through the gateway


def test_the_readme_example_layout_has_a_consistent_oracle_and_solvable_demos():
    """examples/three_rooms.py: the oracle is 0 only at the goal, never grows along a greedy demo, and
    the greedy demo reaches the goal from every start; a point behind a wall is no success."""
    import numpy as np

    env = envs.make("examples.three_rooms:ThreeRooms")
    task = env.unwrapped
    rng = np.random.default_rng(0)
    for seed in range(5):
        env.reset(seed=seed)
        path = [task._achieved()]
        for a in task.scripted_demo(rng, noise=0.0):
            obs, _, _, _, info = env.step(a)
            path.append(task._achieved())
        assert info["is_success"]
        d = task.oracle_distance(np.array(path), task._goal)
        assert np.all(np.diff(d) <= 1e-9) and d[0] == pytest.approx(1.48, abs=0.05)
    # the same point on the two sides of the right wall: one step apart, not both at the goal's side
    left, right = np.array([0.19, 0.3]), np.array([0.21, 0.3])
    assert not task.is_success(left, right) and task.is_success(right, right)
    assert task.oracle_distance(left, task._goal) > task.oracle_distance(right, task._goal) + 0.3
