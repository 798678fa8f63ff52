"""Block stacking seen through 64x64 synthetic views (``block_stacking_image``, paper Fig. 3.5).

The layout, reading the exact state back from the pixels (random states, towers that a camera
would hide, scripted demos), the task functions on images, the reached-the-breadcrumb threshold,
seeding, the preset's networks, the bus codec, and a short end-to-end ``train`` run.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from fewhug import envs
from fewhug.actors.rollout import ExplorationActor, image_distance
from fewhug.builder import env_info, make_env, make_policy
from fewhug.bus.codec import LabelRequest, decode, encode, trajectory_from_msg, trajectory_to_msg
from fewhug.cli import parse_train_args
from fewhug.config import defaults_for, validate
from fewhug.envs.block_stacking import (
    CARRY_Z,
    CUBE_HALF,
    DEFAULT_START,
    HOLDING,
    IN_PLACE_TOL,
    STATE_DIM,
    TOOL,
    VIEW_PX,
    block_slice,
    tower_state,
)
from fewhug.nets import ConvEncoder
from fewhug.selector.model import GoalSelector
from fewhug.train import train

SHAPE = (64, 64, 3)
RED, GREEN, BLUE = 0, 1, 2
RESTING_Z = (CUBE_HALF, 3 * CUBE_HALF, 5 * CUBE_HALF, CARRY_Z)  # on the table, 2nd, 3rd of a tower, held


@pytest.fixture(scope="module")
def env():
    e = envs.make("block_stacking_image")
    yield e
    e.close()


def random_states(n: int, seed: int) -> np.ndarray:
    """States on the env's 1e-4 grid: the tool in the workspace, cubes anywhere a primitive can leave
    them, at a resting height or anywhere between (a toppled cube), holding 0 or 1."""
    rng = np.random.default_rng(seed)
    s = np.zeros((n, STATE_DIM))
    s[:, TOOL] = rng.uniform(-0.2, 0.2, (n, 2))
    for i in range(3):
        z = np.where(rng.random(n) < 0.5, rng.choice(RESTING_Z, n), rng.uniform(0.024, CARRY_Z, n))
        s[:, block_slice(i)] = np.c_[rng.uniform(-0.3, 0.3, (n, 2)), z]
    s[:, HOLDING] = rng.integers(0, 2, n)
    return np.round(s, 4) + 0.0


def towers(n: int, seed: int) -> np.ndarray:
    """Full towers and two-cube stacks at random spots, each cube a little off the one below: exactly
    the states where a camera picture would hide cubes behind each other."""
    rng = np.random.default_rng(seed)
    s = np.stack([tower_state(xy) for xy in rng.uniform(-0.2, 0.2, (n, 2))])
    for i in range(3):
        s[:, block_slice(i)][:, :2] += rng.normal(0.0, 0.004, (n, 2))
    s[: n // 2, block_slice(BLUE)] = np.c_[rng.uniform(-0.2, 0.2, (n // 2, 2)), np.full(n // 2, CUBE_HALF)]
    return np.round(s, 4) + 0.0


def near_goal(goal: np.ndarray, n: int, seed: int) -> np.ndarray:
    """The goal's cubes each displaced by 0.5 to 1.5 times the in-place tolerance: is_success and
    placed take every value here, and many cubes sit close to the tolerance's edge."""
    rng = np.random.default_rng(seed)
    s = np.repeat(goal[None], n, 0)
    for i in range(3):
        d = rng.normal(size=(n, 3))
        d *= (IN_PLACE_TOL * rng.uniform(0.5, 1.5, n) / np.linalg.norm(d, axis=1))[:, None]
        s[:, block_slice(i)] += d
    return np.round(s, 4) + 0.0


def demo_episodes(seeds, noise: float):
    """(images, true states) of every step of scripted demos, as the env produced them."""
    e = envs.make("block_stacking_image")
    task = e.unwrapped
    images, states = [], []
    for seed in seeds:
        obs, info = e.reset(seed=seed)
        images.append(obs["observation"])
        states.append(info["state"])
        for a in task.scripted_demo(np.random.default_rng(seed), noise=noise):
            obs, _, _, _, info = e.step(a)
            images.append(obs["observation"])
            states.append(info["state"])
    e.close()
    return np.array(images), np.array(states)


# -- the env ----------------------------------------------------------------------------------
def test_observations_are_images_of_the_state(env):
    task = env.unwrapped
    obs, info = env.reset(seed=0)
    for key in ("observation", "achieved_goal", "desired_goal"):
        assert obs[key].shape == SHAPE and obs[key].dtype == np.uint8, key
        assert env.observation_space[key].contains(obs[key])
    np.testing.assert_array_equal(obs["observation"], obs["achieved_goal"])
    assert set(info) == {"is_success", "blocks_placed", "state"} and info["state"].shape == (STATE_DIM,)
    np.testing.assert_array_equal(obs["observation"], task.render_observation(info["state"]))
    np.testing.assert_array_equal(task.state_of(obs["observation"]).astype(np.float32), info["state"])
    # the goal image is the goal state drawn like any state; the start looks different
    np.testing.assert_array_equal(obs["desired_goal"], task.render_observation(task.goal))
    np.testing.assert_allclose(task.state_of(obs["desired_goal"]), task.goal, rtol=0, atol=1e-12)
    assert image_distance(obs["observation"], obs["desired_goal"]) > 0.01
    # a pick changes the picture; the goal image stays
    red = info["state"][block_slice(RED)][:2]
    obs2, _, _, _, info2 = env.step(task.xy_to_action(red))
    assert info2["holding"] and info2["state"][block_slice(RED)][2] == pytest.approx(CARRY_Z)
    assert not np.array_equal(obs2["observation"], obs["observation"])
    np.testing.assert_array_equal(obs2["desired_goal"], obs["desired_goal"])
    # the same env as block_stacking with the kwarg; a valid gymnasium env; the vector env is unchanged
    other = envs.make("block_stacking", image_obs=True)
    np.testing.assert_array_equal(other.reset(seed=0)[0]["observation"], obs["observation"])
    other.close()
    check_env(envs.make("block_stacking_image").unwrapped, skip_render_check=True)
    vec = envs.make("block_stacking")
    assert vec.reset(seed=0)[0]["observation"].shape == (STATE_DIM,) and "state" not in vec.reset(seed=0)[1]
    vec.close()
    with pytest.raises(ValueError, match="image_obs"):
        envs.make("block_stacking", image_obs="yes")
    with pytest.raises(ValueError, match="tool"):  # a goal image could not show it
        envs.make("block_stacking_image", goal=np.r_[0.3, 0.0, tower_state()[2:]])


def test_layout_one_channel_per_cube_and_nothing_hidden(env):
    """A tower: one spot in the plan lit in all three channels (white), three bands in the front and
    side views, stacked; the tool's mark in its panel; the frame lit only while holding."""
    task = env.unwrapped
    s = tower_state((0.1, -0.1))
    img = task.render_observation(s).astype(int)
    v = VIEW_PX
    plan, front, side, panel = img[:v, :v], img[v:, :v], img[:v, v:], img[v:, v:]
    lit = plan.max(-1) > 0
    assert (plan[lit] > 0).all()                       # every lit plan pixel in all three channels
    for c in range(3):                                  # each cube only in its own channel of the views
        rows = np.flatnonzero(front[..., c].max(1))
        assert len(rows) >= 5 and not front[rows][..., [k for k in range(3) if k != c]].any()
    heights = [np.flatnonzero(front[..., c].max(1)).mean() for c in range(3)]
    assert heights[0] > heights[1] > heights[2]        # red lowest (rows grow downwards)
    cols = [np.flatnonzero(side[..., c].max(0)).mean() for c in range(3)]
    assert cols[0] < cols[1] < cols[2]                  # the side view: z to the right
    assert (panel[1:-1, 1:-1] > 0).sum() >= 4 and not panel[0].any()
    held = s.copy()
    held[block_slice(BLUE)] = (*held[TOOL], CARRY_Z)
    held[HOLDING] = 1.0
    panel_h = task.render_observation(held)[v:, v:]
    assert (panel_h[0] == 255).all() and (panel_h[:, -1] == 255).all()


def test_state_of_reads_back_exact_states():
    task = envs.make("block_stacking_image").unwrapped
    states = np.concatenate([random_states(3000, 0), towers(500, 1), near_goal(task.goal, 500, 2)])
    imgs = task.render_observation(states)
    assert imgs.shape == (len(states), *SHAPE) and imgs.dtype == np.uint8
    np.testing.assert_array_equal(task.state_of(imgs), states)  # exact on the env's 1e-4 grid
    # batched over any leading shape, one image alone too
    assert task.state_of(imgs[:6].reshape(2, 3, *SHAPE)).shape == (2, 3, STATE_DIM)
    np.testing.assert_array_equal(task.state_of(imgs[7]), states[7])
    # off the grid: drawn at the nearest grid state (float32 and float64 copies give one picture)
    rng = np.random.default_rng(3)
    off = states[:500] + rng.uniform(-4.9e-5, 4.9e-5, (500, STATE_DIM)) * (np.arange(STATE_DIM) != HOLDING)
    np.testing.assert_array_equal(task.render_observation(off), imgs[:500])
    np.testing.assert_array_equal(task.render_observation(states[:500].astype(np.float32)), imgs[:500])
    # the states a real episode produces, as the env drew them
    demo_imgs, demo_states = demo_episodes(range(6), noise=0.003)
    np.testing.assert_array_equal(task.state_of(demo_imgs).astype(np.float32), demo_states)


def test_state_of_rejects_what_is_not_an_observation():
    task = envs.make("block_stacking_image").unwrapped
    with pytest.raises(ValueError, match="not in the picture"):
        task.state_of(np.zeros(SHAPE, np.uint8))
    with pytest.raises(ValueError, match="64, 64, 3"):
        task.state_of(np.zeros((32, 32, 3), np.uint8))


def test_task_functions_give_the_same_answers_on_images():
    task = envs.make("block_stacking_image").unwrapped
    demo_imgs, demo_states = demo_episodes(range(4), noise=0.01)
    # the env's states lie on its 1e-4 grid (the float32 of the vector observation is only its dtype)
    demo_states = np.round(demo_states.astype(np.float64), 4) + 0.0
    states = np.concatenate([random_states(1000, 4), towers(300, 5), near_goal(task.goal, 600, 6), demo_states])
    imgs = task.render_observation(states)
    np.testing.assert_array_equal(imgs[-len(demo_imgs):], demo_imgs)  # as the env drew them
    goals = [task.goal, tower_state((0.1, 0.05)), towers(1, 7)[0]]
    for goal in goals:
        goal_img = task.render_observation(goal)
        for g in (goal, goal_img):  # a goal image or a goal state
            for fn in (task.is_success, task.placed, task.subtask_fraction):
                np.testing.assert_array_equal(fn(imgs, g), fn(states, goal), err_msg=fn.__name__)
            # equal but for float round-off (0.075 read back vs 3 * 0.025 = 0.07500000000000001)
            np.testing.assert_allclose(task.oracle_distance(imgs, g), task.oracle_distance(states, goal),
                                       rtol=0, atol=1e-12)
    # the near-goal states make every answer occur, including cubes near the tolerance's edge
    placed = task.placed(imgs, task.render_observation(task.goal))
    assert set(placed.tolist()) == {0, 1, 2, 3}
    # one goal image per state (the evaluation's batched call), and the people's picture from images
    goal_imgs = np.broadcast_to(task.render_observation(task.goal), imgs.shape)
    np.testing.assert_allclose(task.oracle_distance(imgs, goal_imgs), task.oracle_distance(states, task.goal),
                               rtol=0, atol=1e-12)
    for i in (0, 1500, len(states) - 1):
        np.testing.assert_array_equal(task.render_state(imgs[i], goal_imgs[i]), task.render_state(states[i], task.goal))


def test_different_states_give_different_images():
    task = envs.make("block_stacking_image").unwrapped
    base = np.concatenate([random_states(40, 8), towers(10, 9)])
    imgs = task.render_observation(base)
    for k in range(STATE_DIM):  # the smallest change the env can make, one coordinate at a time
        moved = base.copy()
        moved[:, k] = 1.0 - moved[:, k] if k == HOLDING else moved[:, k] + 1e-4
        changed = task.render_observation(moved)
        assert (image_distance(changed, imgs) > 0).all(), k
    pairs = random_states(2000, 10)
    pi = task.render_observation(pairs)
    assert (image_distance(pi[1:], pi[:-1]) > 0).all()


def test_seeding_reproduces_an_episode_exactly():
    e1, e2 = envs.make("block_stacking_image"), envs.make("block_stacking_image")
    rng = np.random.default_rng(11)
    e2.reset(seed=2)
    for a in rng.uniform(-1, 1, (5, 2)).astype(np.float32):  # a different history first
        e2.step(a)
    actions = rng.uniform(-1, 1, (10, 2)).astype(np.float32)
    e1.reset(seed=123)
    actions[0] = e1.unwrapped.xy_to_action(e1.unwrapped._achieved()[block_slice(GREEN)][:2])  # a pick for sure
    episodes = []
    for e in (e1, e2):
        obs, _ = e.reset(seed=123)
        episodes.append([obs["observation"]] + [e.step(a)[0]["observation"] for a in actions])
    np.testing.assert_array_equal(np.array(episodes[0]), np.array(episodes[1]))
    assert not np.array_equal(e1.reset(seed=124)[0]["observation"], episodes[0][0])
    e1.close()
    e2.close()


def test_drawing_and_reading_are_fast():
    task = envs.make("block_stacking_image").unwrapped
    states = random_states(300, 12)
    task.render_observation(states[0])
    t = time.perf_counter()
    imgs = [task.render_observation(s) for s in states]
    per_image = (time.perf_counter() - t) / len(states)
    t = time.perf_counter()
    task.state_of(np.array(imgs))
    per_read = (time.perf_counter() - t) / len(states)
    assert per_image < 5e-3 and per_read < 5e-3, (per_image, per_read)  # ~0.15 ms and ~0.06 ms here


# -- the reached-the-breadcrumb test in image space --------------------------------------------
def test_breadcrumb_reached_in_image_space():
    """Identical: reached (distance 0), and so are settling jitters (1e-4) and 2 mm; a cube moved
    1 cm along any axis, the tool moved 1 cm, or the holding bit flipped: not reached."""
    cfg = validate(defaults_for("block_stacking_image"))
    env = envs.make("block_stacking_image")
    task = env.unwrapped
    actor = ExplorationActor(env, cfg.exploration, np.random.default_rng(0))
    base = np.concatenate([random_states(30, 13), towers(10, 14), [np.array(DEFAULT_START)]])
    imgs = task.render_observation(base)
    for s, img in zip(base, imgs):
        assert image_distance(img, img.copy()) == 0.0 and actor.reached(img, img.copy())
        for k in range(2, HOLDING):  # every coordinate of every cube
            for d, reached in ((1e-4, True), (0.002, True), (0.01, False), (-0.01, False)):
                moved = s.copy()
                moved[k] += d
                assert actor.reached(task.render_observation(moved), img) == reached, (k, d)
        for k in TOOL.start, TOOL.stop - 1:
            moved = s.copy()
            moved[k] += 0.01 if s[k] < 0 else -0.01  # stay in the workspace
            assert not actor.reached(task.render_observation(moved), img)
        flipped = s.copy()
        flipped[HOLDING] = 1.0 - flipped[HOLDING]
        assert not actor.reached(task.render_observation(flipped), img)
    # along a real episode: the start is reached from itself, not after a pick
    obs, info = env.reset(seed=1)
    start = obs["achieved_goal"].copy()
    assert actor.reached(obs["achieved_goal"], start)
    obs, *_ = env.step(task.xy_to_action(info["state"][block_slice(RED)][:2]))
    assert not actor.reached(obs["achieved_goal"], start)
    env.close()


def test_rollout_to_an_image_breadcrumb_stores_uint8_images():
    """The breadcrumb: red picked up, one primitive from the (unjittered) start; the go phase stops there."""
    env = envs.make("block_stacking_image", start_jitter=0.0)
    cfg = validate(defaults_for("block_stacking_image")).exploration
    actor = ExplorationActor(env, cfg, np.random.default_rng(0), seed=0)
    env.reset(seed=0)
    pick = env.unwrapped.xy_to_action(env.unwrapped._achieved()[block_slice(RED)][:2])
    target = env.step(pick)[0]["achieved_goal"]
    assert env.unwrapped.state_of(target)[HOLDING] == 1.0
    traj = actor.run_episode(lambda o, g: np.repeat(pick[None], len(o), 0), target, go_steps=10)
    assert traj.reached_breadcrumb
    np.testing.assert_array_equal(traj.observations[1], target)
    assert traj.observations.dtype == np.uint8 and traj.observations.shape[1:] == SHAPE
    env.close()


# -- networks, config, bus ----------------------------------------------------------------------
def test_preset_and_networks_on_images():
    cfg = validate(defaults_for("block_stacking_image"))
    base = validate(defaults_for("block_stacking"))
    for net in (cfg.policy.net, cfg.selector.net):
        assert not net.fourier_features and net.input_range is None  # image features, not metres
    assert cfg.policy.replay_ratio < 150
    assert cfg.exploration.reach_pixel_threshold == pytest.approx(4e-4)
    assert cfg.exploration.sticky_prob == 0.0 and cfg.queries.last_steps == 8
    assert cfg.exploration.horizon_start == base.exploration.horizon_start
    assert cfg.eval_every_steps == base.eval_every_steps
    env = make_env(cfg)
    info = env_info(env, 0)
    assert info.images and info.obs_shape == SHAPE and info.goal_shape == SHAPE
    policy = make_policy(cfg, info)
    assert isinstance(policy.encoder, ConvEncoder) and not policy.discrete
    obs = env.unwrapped.render_observation(random_states(8, 15))
    a = policy.act(obs, np.broadcast_to(info.goal, obs.shape).copy())
    assert a.shape == (8, 2) and (np.abs(a) <= 1.0).all()
    import torch
    selector = GoalSelector(info.net_goal, cfg.selector, torch.device("cpu"))
    assert isinstance(selector.net.encoder, ConvEncoder) and selector.net.encoder is not policy.encoder
    assert selector.distance(obs, info.goal).shape == (8,)
    env.close()


def test_bus_codec_carries_image_trajectories_and_label_requests():
    """The distributed path needs nothing new: uint8 images cross the codec as they are, and a
    decoded (read-only) image is read back by the task functions of another env object."""
    env = envs.make("block_stacking_image")
    actor = ExplorationActor(env, defaults_for("block_stacking_image").exploration, np.random.default_rng(0), seed=0)
    rng = np.random.default_rng(0)
    traj = actor.run_episode(lambda o, g: rng.uniform(-1, 1, (len(o), 2)).astype(np.float32), None, go_steps=10)
    out = trajectory_from_msg(decode(encode(trajectory_to_msg(traj, "a0", 1))))
    assert out.observations.dtype == np.uint8 and np.array_equal(out.observations, traj.observations)
    req = decode(encode(LabelRequest("q1", "block_stacking_image", traj.commanded_goal, traj.observations[0],
                                     traj.observations[-1], 0)))
    other = envs.make(req.env).unwrapped  # as the gateway builds it
    assert other.render_state(req.state_a, req.goal, 64).shape == (64, 64, 3)
    np.testing.assert_array_equal(other.oracle_distance(req.state_b, req.goal),
                                  env.unwrapped.oracle_distance(env.unwrapped.state_of(traj.observations[-1]),
                                                                env.unwrapped.goal))
    env.close()


# -- end to end ---------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["oracle", "fewhug"])
def test_train_smoke_on_image_block_stacking(tmp_path, method):
    """A few hundred steps of the whole loop on images (for fewhug: synthetic labels on images and
    selector rounds)."""
    cfg = parse_train_args(["--env", "block_stacking_image", "--method", method, "--seed", "0",
                            "--budget-steps", "300", "--eval-every-steps", "100", "--eval-episodes", "2",
                            "--exploration.random-episodes", "2", "--queries.every-episodes", "2",
                            "--selector.steps-per-round", "5", "--out", str(tmp_path), "--no-progress"])
    summary = train(cfg)
    assert summary["env_steps"] >= 300 and summary["env"] == "block_stacking_image"
    assert 0.0 <= summary["final_success_rate"] <= 1.0 and summary["final_subtask_fraction"] is not None
    assert summary["frontier_distance"] is not None and summary["final_distance"] > 0
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) >= 3 and rows[-1]["policy_version"] > 0
    if method == "fewhug":
        assert summary["labels_used"] > 0 and rows[-1]["selector_version"] > 0
