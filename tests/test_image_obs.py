"""Image observations (paper Fig. 3.5): four rooms seen through 64x64 pictures.

The env side (shapes, the goal image, reading states back for the oracle), the conv encoder in
the policy and the selector, the reached-the-breadcrumb test in image space, the uint8 replay,
and a tiny end-to-end ``train`` run.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from fewhug import envs
from fewhug.actors.rollout import ExplorationActor, cut_unchanged, image_distance
from fewhug.builder import env_info, make_env, make_policy
from fewhug.cli import parse_train_args
from fewhug.config import ConfigError, ExplorationConfig, NetworkConfig, SelectorConfig, defaults_for, validate
from fewhug.learner.replay import TrajectoryBuffer
from fewhug.nets import ConvEncoder, as_tensor
from fewhug.selector.model import GoalSelector, GoalSelectorNet
from fewhug.train import train
from fewhug.types import Comparison, Trajectory

SHAPE = (64, 64, 3)
RIGHT, UP = 5, 7


def red_pixels(img):
    return int(((img[..., 0] > 180) & (img[..., 1] < 90) & (img[..., 2] < 90)).sum())


def free_points(task, n, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.6, 0.6, size=(4 * n, 2))
    return p[task.free_space_mask(p)][:n]


# -- the env ----------------------------------------------------------------------------------
def test_observations_are_uint8_images_that_differ_between_states():
    env = envs.make("four_rooms_image")
    obs, info = env.reset(seed=0)
    for key in ("observation", "achieved_goal", "desired_goal"):
        assert obs[key].shape == SHAPE and obs[key].dtype == np.uint8, key
        assert env.observation_space[key].contains(obs[key])
    np.testing.assert_array_equal(obs["observation"], obs["achieved_goal"])
    assert info["state"].shape == (2,)  # the true state is kept for evaluation only
    first = obs["observation"]
    obs2, _, _, _, info2 = env.step(UP)
    assert not np.array_equal(obs2["observation"], first)
    assert info2["state"][1] == pytest.approx(info["state"][1] + 0.05, abs=1e-6)
    np.testing.assert_array_equal(obs2["desired_goal"], obs["desired_goal"])  # the goal image is fixed
    # the same as four_rooms with the kwarg; and a valid gymnasium env
    other = envs.make("four_rooms", image_obs=True)
    np.testing.assert_array_equal(other.reset(seed=0)[0]["observation"], first)
    check_env(envs.make("four_rooms_image").unwrapped, skip_render_check=True)


def test_goal_image_is_the_goal_state_drawn_like_a_state():
    """No goal marker in any observation: a goal image and a state image live in one space."""
    task = envs.make("four_rooms_image").unwrapped
    obs, _ = task.reset(seed=0)
    goal_img = obs["desired_goal"]
    np.testing.assert_array_equal(goal_img, task.render_observation(task.goal))
    assert red_pixels(goal_img) == 0 and red_pixels(obs["observation"]) == 0
    # changing the goal changes the goal image
    obs, _ = task.reset(options={"goal": [-0.3, 0.4]})
    np.testing.assert_array_equal(obs["desired_goal"], task.render_observation([-0.3, 0.4]))


def test_state_of_reads_positions_back_and_task_functions_take_images():
    task = envs.make("four_rooms_image").unwrapped
    pts = free_points(task, 400)
    imgs = task.render_observations(pts)
    assert imgs.shape == (len(pts), *SHAPE) and imgs.dtype == np.uint8
    err = np.abs(task.state_of(imgs) - pts)
    assert err.max() < 0.003, err.max()
    # oracle_distance / is_success accept images (batched) as well as states
    goal = task.goal
    goal_img = task.render_observation(goal)
    gap = np.abs(task.oracle_distance(imgs, goal_img) - task.oracle_distance(pts, goal))
    # equal up to the read-back error, except where it moves a point across a door gap's edge (the
    # oracle jumps there by up to a few hundredths)
    assert np.mean(gap < 0.005) > 0.98 and gap.max() < 0.05, gap.max()
    near = goal + np.array([[0.02, 0.0], [0.0, -0.03], [0.08, 0.0], [0.0, 0.3]])
    np.testing.assert_array_equal(task.is_success(task.render_observations(near), goal_img), [True, True, False, False])
    # the people's picture (state and goal marker) can be drawn from images: the same picture
    # up to the read-back error (a tenth of a pixel)
    diff = np.abs(task.render_state(imgs[0], goal_img).astype(int) - task.render_state(pts[0], goal).astype(int))
    assert diff.mean() < 1.0
    with pytest.raises(ValueError, match="without the agent"):
        task.state_of(task.render_observation([5.0, 5.0]))  # the empty map: the disc is off the picture


def test_bad_image_obs_kwarg_is_a_config_error():
    cfg = parse_train_args(["--env", "four_rooms", "--env-kwargs", '{"image_obs": "yes"}'])
    with pytest.raises(ConfigError, match="image_obs"):
        make_env(cfg)


# -- the reached-the-breadcrumb test in image space --------------------------------------------
def test_breadcrumb_reached_in_image_space():
    """Same state: reached (distance exactly 0). One move (0.05) or more away: not reached.
    A displacement well inside the success radius (0.02): reached."""
    env = envs.make("four_rooms_image")
    task = env.unwrapped
    actor = ExplorationActor(env, ExplorationConfig(), np.random.default_rng(0))
    base = np.array([0.3, -0.3])
    img = task.render_observation(base)
    assert image_distance(img, img.copy()) == 0.0
    assert actor.reached(img, img.copy())
    assert actor.reached(task.render_observation(base + [0.02, 0.0]), img)
    for offset in ([0.05, 0.0], [0.0, 0.05], [0.05, 0.05], [0.1, 0.0], [0.15, 0.1], [0.0, -0.25]):
        assert not actor.reached(task.render_observation(base + offset), img), offset
    # along a real trajectory: the start image is reached from itself, not a few steps later
    obs, _ = env.reset(seed=1)
    start = obs["achieved_goal"].copy()
    assert actor.reached(obs["achieved_goal"], start)
    for _ in range(3):
        obs, *_ = env.step(RIGHT if _ % 2 else UP)
        assert not actor.reached(obs["achieved_goal"], start)


def test_rollout_to_an_image_breadcrumb_stores_uint8_images():
    env = envs.make("four_rooms_image", start_jitter=0.0)
    actor = ExplorationActor(env, ExplorationConfig(explore_steps=5), np.random.default_rng(0), seed=0)
    target = env.unwrapped.render_observation([0.4, -0.3])  # two moves up from the start
    traj = actor.run_episode(lambda o, g: np.array([UP] * len(o)), target, go_steps=10)
    assert traj.reached_breadcrumb and traj.env_steps == 2 + 5  # go phase stopped on reaching it
    assert traj.observations.dtype == np.uint8 and traj.observations.shape[1:] == SHAPE
    assert len(traj.observations) == len(traj.actions) + 1


# -- networks ----------------------------------------------------------------------------------
def test_conv_encoder_forward_on_a_batch():
    enc = ConvEncoder(SHAPE, (16, 32, 32), 64)
    x = torch.randint(0, 256, (5, *SHAPE), dtype=torch.uint8)
    f = enc(x)
    assert f.shape == (5, 64) and torch.isfinite(f).all()
    # uint8 is scaled to [0, 1]: the same as a float input already scaled
    torch.testing.assert_close(enc(x.float() / 255.0), f)
    assert sum(p.numel() for p in enc.parameters()) < 60_000


def test_policy_and_selector_use_the_conv_encoder_on_images():
    cfg = defaults_for("four_rooms_image")
    env = make_env(cfg)
    info = env_info(env, 0)
    assert info.images and info.obs_shape == SHAPE and info.goal_shape == SHAPE
    policy = make_policy(cfg, info)
    assert isinstance(policy.encoder, ConvEncoder)
    task = env.unwrapped
    obs = task.render_observations(free_points(task, 8))
    goals = task.render_observations(free_points(task, 8, seed=1))
    a = policy.act(obs, goals)
    assert a.shape == (8,) and ((0 <= a) & (a < 9)).all()
    lp = policy.log_prob(as_tensor(obs, "cpu"), as_tensor(goals, "cpu"), torch.as_tensor(a))
    assert lp.shape == (8,) and torch.isfinite(lp).all()
    selector = GoalSelector(info.net_goal, cfg.selector, torch.device("cpu"))
    assert isinstance(selector.net.encoder, ConvEncoder)
    assert selector.net.encoder is not policy.encoder  # same architecture, own weights
    one_goal = selector.distance(obs, info.goal)  # one goal image: encoded once, broadcast
    every = selector.distance(obs, np.broadcast_to(info.goal, obs.shape).copy())
    np.testing.assert_allclose(one_goal, every, rtol=1e-5, atol=1e-5)
    # vector envs keep the old networks (no encoder, same parameter names)
    vec = GoalSelectorNet(2, NetworkConfig(hidden_sizes=(8,)))
    assert vec.encoder is None and all(not k.startswith("encoder") for k in vec.state_dict())


def test_selector_learns_from_image_comparisons():
    """Bradley-Terry on images: closer-to-the-goal (by the oracle) images get smaller f."""
    task = envs.make("four_rooms_image").unwrapped
    goal = task.render_observation(task.goal)
    rng = np.random.default_rng(0)
    pts = free_points(task, 300)
    pts = pts[(pts[:, 0] > 0.02) & (pts[:, 1] > 0.02)]  # the goal's room: oracle = L2
    imgs = task.render_observations(pts)
    sel = GoalSelector(SHAPE, SelectorConfig(net=NetworkConfig(hidden_sizes=(64,), fourier_features=False),
                                             steps_per_round=150), torch.device("cpu"), seed=0)
    d = task.oracle_distance(pts, task.goal)
    for _ in range(200):
        i, j = rng.choice(len(pts), 2, replace=False)
        sel.labels.add(Comparison(imgs[i], imgs[j], goal, "left" if d[i] < d[j] else "right"))
    torch.manual_seed(0)
    sel.train_round()
    f = sel.distance(imgs, goal)
    assert np.corrcoef(f, d)[0, 1] > 0.6


# -- replay -------------------------------------------------------------------------------------
def test_replay_keeps_uint8_and_relabels_with_images():
    env = envs.make("four_rooms_image")
    obs, _ = env.reset(seed=0)
    observations, achieved, actions = [obs["observation"]], [obs["achieved_goal"]], []
    for a in [UP, UP, RIGHT, 4, UP]:
        obs, *_ = env.step(a)
        observations.append(obs["observation"])
        achieved.append(obs["achieved_goal"])
        actions.append(a)
    o, ag, act = cut_unchanged(np.asarray(observations), np.asarray(achieved), np.asarray(actions))
    assert len(act) == 4  # the no-op step is cut (the image did not change)
    buf = TrajectoryBuffer(10)
    buf.add(Trajectory(o, ag, act, commanded_goal=obs["desired_goal"]))
    t = buf.trajectories[0]
    assert t.achieved_goals is t.observations  # pixels stored once
    s, g, a = buf.sample_relabelled(32, np.random.default_rng(0))
    assert s.dtype == np.uint8 and g.dtype == np.uint8 and s.shape == (32, *SHAPE) and a.shape == (32,)
    # every relabelled goal is a later state of the trajectory than its observation
    rows = {o[i].tobytes(): i for i in range(len(o))}
    for si, gi in zip(s, g):
        assert rows[gi.tobytes()] > rows[si.tobytes()]
    states = buf.sample_states(100, np.random.default_rng(0))
    assert states.shape == (len(o), *SHAPE)


# -- config and end to end ---------------------------------------------------------------------
def test_preset_uses_a_cpu_sized_network_and_validates():
    cfg = validate(defaults_for("four_rooms_image"))
    assert not cfg.policy.net.fourier_features and cfg.policy.replay_ratio < 150
    assert cfg.exploration.reach_pixel_threshold == pytest.approx(0.003)
    with pytest.raises(ConfigError, match="reach_pixel_threshold"):
        validate(parse_train_args(["--env", "four_rooms_image", "--exploration.reach-pixel-threshold", "0"]))


@pytest.mark.parametrize("method", ["fewhug", "oracle", "uniform"])
def test_train_smoke_on_image_four_rooms(tmp_path, method):
    """A few hundred steps of the whole loop on images (labels and selector rounds included)."""
    cfg = parse_train_args(["--env", "four_rooms_image", "--method", method, "--seed", "0",
                            "--budget-steps", "400", "--eval-every-steps", "200", "--eval-episodes", "2",
                            "--exploration.random-episodes", "2", "--queries.every-episodes", "2",
                            "--selector.steps-per-round", "5", "--policy.replay-ratio", "20",
                            "--out", str(tmp_path), "--no-progress"])
    summary = train(cfg)
    assert summary["env_steps"] >= 400 and summary["env"] == "four_rooms_image"
    assert 0.0 <= summary["final_success_rate"] <= 1.0 and summary["frontier_distance"] is not None
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["policy_version"] > 0
    if method == "fewhug":
        assert summary["labels_used"] > 0 and rows[-1]["selector_version"] > 0
        assert (tmp_path / "plots" / "selector_heatmap.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "plots" / "oracle_heatmap.png").exists()
