"""The PPO baselines (learner/baselines/): methods of fewhug train, same evaluation and label accounting."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from scipy import stats

from fewhug.builder import env_info, make_env
from fewhug.cli import parse_train_args
from fewhug.config import ConfigError, DDLConfig, NetworkConfig, QueryConfig, TrainConfig, validate
from fewhug.learner.baselines.ddl import DDL, DynamicalDistance
from fewhug.learner.baselines.preferences import Preferences
from fewhug.selector.pick import ClosestPick
from fewhug.types import Trajectory

GOAL = [0.15, -0.2]  # in the start's room: a budget a test can afford (the default goal is three rooms away)


@pytest.mark.parametrize("method", ["ppo_sparse", "ppo_dense", "human_preferences", "ddl"])
def test_ppo_baseline_trains_through_fewhug_train_and_counts_its_labels(tmp_path, method):
    out = tmp_path / method
    proc = subprocess.run([sys.executable, "-m", "fewhug.cli", "train", "--env", "four_rooms", "--method", method,
                           "--env-kwargs", json.dumps({"goal": GOAL}),
                           "--seed", "0", "--budget-steps", "12000", "--full-budget", "--eval-every-steps", "4000",
                           "--out", str(out), "--no-progress",
                           # four rooms' preset stops asking once exploration reaches the goal: here in the
                           # start's room, so soon that no question would be asked
                           "--queries.no-stop-at-goal"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert summary["method"] == method and summary["env_steps"] >= 12000
    # evaluated on fewhug's schedule, and once more where SB3 ends (its last rollout of 2048 steps, past the budget)
    assert [r["env_steps"] for r in rows] == [4000, 8000, 12000, 12288]
    assert rows[-1]["grad_samples"] > 0 and rows[-1]["frontier_distance"] is not None
    if method not in ("human_preferences", "ddl"):
        assert summary["labels_used"] == 0 and all(r["labels_used"] == 0 for r in rows)
        # the PPO rows learn: some evaluation's greedy policy ends within half the start's distance of the goal
        env = make_env(TrainConfig(env="four_rooms", env_kwargs={"goal": GOAL}))
        obs, _ = env.reset(seed=0)
        start = float(env.unwrapped.oracle_distance(obs["achieved_goal"][None], obs["desired_goal"][None])[0])
        assert min(r["mean_final_distance"] for r in rows) < 0.5 * start, (start, rows)
        return
    # human_preferences and ddl ask fewhug's questions on fewhug's schedule: pairs_per_round every 40 episodes
    q = parse_train_args(["--env", "four_rooms"]).queries
    labels = [r["labels_used"] for r in rows]
    assert labels == sorted(labels) and 0 < labels[-1] == summary["labels_used"]
    assert labels[-1] <= q.pairs_per_round * (rows[-1]["episodes"] // q.every_episodes + 1)
    assert rows[-1]["selector_version"] > 0  # selector rounds; ddl: dynamical-distance rounds


@pytest.mark.parametrize("flags", [["--method", "ppo_sparse"], ["--method", "ddl"],
                                   ["--selector.goal-choice", "closest_pick"]])
def test_baselines_and_ablations_of_fewhug_train_are_refused_by_fewhug_run(tmp_path, flags):
    proc = subprocess.run([sys.executable, "-m", "fewhug.cli", "run", *flags, "--out", str(tmp_path / "r")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "fewhug train only" in proc.stderr, proc.stderr[-2000:]
    assert not (tmp_path / "r").exists() or not any((tmp_path / "r").iterdir())  # refused before anything ran


def test_ppo_baselines_take_no_demonstrations():
    with pytest.raises(ConfigError, match="demonstrations"):
        validate(TrainConfig(method="ppo_dense", demos=TrainConfig().demos.__class__(num_demos=5)))


def test_human_preferences_reward_model_learns_the_distance_from_comparisons():
    """Its reward, minus f(s, g), ranks the visited states as the oracle distance does after 100 labels on
    random-walk episodes (what PPO then climbs)."""
    cfg = TrainConfig(env="four_rooms", queries=QueryConfig(every_episodes=1, pairs_per_round=10))  # labels sooner
    env, rng = make_env(cfg), np.random.default_rng(0)
    prefs = Preferences(cfg, env_info(env, cfg.seed), env.unwrapped, torch.device("cpu"))
    visited = []
    while prefs.selecting.labels_used < 100:
        obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
        states, actions = [obs["achieved_goal"]], []
        for _ in range(70):
            actions.append(int(rng.integers(9)))
            obs, *_ = env.step(actions[-1])
            states.append(obs["achieved_goal"])
        s = np.asarray(states, np.float32)
        visited.append(s)
        prefs.episode(Trajectory(observations=s, achieved_goals=s, actions=np.asarray(actions),
                                 commanded_goal=prefs.info.goal, env_steps=70))
    # over the states it was asked about (elsewhere its reward is an extrapolation)
    grid = np.concatenate(visited)[rng.choice(sum(map(len, visited)), 400, replace=False)]
    rewards = [prefs.reward(x, prefs.info.goal) for x in grid]
    oracle = prefs.task.oracle_distance(grid, np.broadcast_to(prefs.info.goal, grid.shape))
    rho = stats.spearmanr(rewards, -oracle).statistic
    assert rho > 0.5, rho
    # scaled as Christiano et al. scale it: zero mean, unit std over the visited states it keeps
    kept = prefs.selecting.candidates.sample_states(3000, rng)
    scaled = np.array([prefs.reward(x, prefs.info.goal) for x in kept])
    assert abs(scaled.mean()) < 0.2 and 0.8 < scaled.std() < 1.2, (scaled.mean(), scaled.std())
    raw = prefs.selecting.selector.distance(kept, prefs.info.goal)
    assert stats.spearmanr(scaled, -raw).statistic > 0.999  # the same order as minus f
    prefs.prefs = dataclasses.replace(prefs.prefs, normalise_reward=False)
    assert prefs.reward(kept[0], prefs.info.goal) == pytest.approx(-float(raw[0]), rel=1e-5)


def random_walks(env, rng, episodes: int, steps: int = 70) -> list[Trajectory]:
    walks = []
    for _ in range(episodes):
        obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
        states, actions = [obs["achieved_goal"]], []
        for _ in range(steps):
            actions.append(int(rng.integers(9)))
            obs, *_ = env.step(actions[-1])
            states.append(obs["achieved_goal"])
        s = np.asarray(states, np.float32)
        walks.append(Trajectory(observations=s, achieved_goals=s, actions=np.asarray(actions),
                                commanded_goal=obs["desired_goal"], env_steps=steps))
    return walks


def test_dynamical_distance_learns_steps_between_states_of_one_episode():
    """On episodes that walk straight along a line at 0.01 a step, d(s, s') regressed on the steps between
    two states of one episode orders pairs by their gap and gets its size right (DDL's distance evaluation)."""
    line = np.stack([np.linspace(-0.4, 0.4, 81), np.zeros(81)], axis=1).astype(np.float32)  # 80 steps end to end
    dd = DynamicalDistance(2, DDLConfig(lr=1e-3), NetworkConfig(), torch.device("cpu"), seed=0)
    rng = np.random.default_rng(0)
    for _ in range(40):  # episodes of 30 steps starting anywhere on the line, always moving right
        start = int(rng.integers(0, 51))
        dd.add(line[start:start + 31])
    for _ in range(6):
        dd.train_round(200)
    i, j = rng.integers(0, 51, 300), rng.integers(0, 31, 300)
    predicted = dd(line[i], line[i + j])
    assert stats.spearmanr(predicted, j).statistic > 0.9
    assert np.median(np.abs(predicted - j)) < 3.0, np.median(np.abs(predicted - j))  # in steps, gaps 0-30
    assert dd.rounds == 6 and dd.states == 40 * 31


def test_dynamical_distance_keeps_only_the_recent_episodes():
    dd = DynamicalDistance(2, DDLConfig(buffer_states=100), NetworkConfig(), torch.device("cpu"))
    for k in range(10):
        dd.add(np.full((31, 2), k, np.float32))
    assert dd.states <= 100 and len(dd.episodes) == 3 and dd.episodes[-1][0, 0] == 9


def test_ddl_pick_is_the_closest_state_asked_about_and_its_labels_are_counted():
    """The pick only moves closer (a perfect labeller); each answered comparison is one label; a silent
    labeller's are not counted; the pick ends among the closest states of the pool."""
    cfg = TrainConfig(env="four_rooms", method="ddl")
    env, rng = make_env(cfg), np.random.default_rng(1)
    ddl = DDL(cfg, env_info(env, cfg.seed), env.unwrapped, torch.device("cpu"))
    goal, oracle = ddl.info.goal, ddl.task.oracle_distance
    pool = np.concatenate([t.achieved_goals for t in random_walks(env, rng, 10)])
    pick, picked = ClosestPick(), []
    for _ in range(25):
        asked = pick.ask(pool, 4, ddl.labeller, goal, rng)
        assert len(asked) == 4
        picked.append(float(oracle(pick.state[None], goal[None])[0]))
    assert picked == sorted(picked, reverse=True)  # never further
    assert np.mean(oracle(pool, np.broadcast_to(goal, pool.shape)) < picked[-1]) < 0.05  # top 5 % of 100 asked

    class Silent:
        labeller_id = "silent"

        def answer(self, *_):
            return None

    assert ClosestPick().ask(pool, 4, Silent(), goal, rng) == []
    # the run's schedule: pairs_per_round per every_episodes episodes, rewards towards the pick once there is one
    assert ddl.reward(pool[0], goal) == 0.0
    for t in random_walks(env, rng, 40):
        ddl.episode(t)
    q = cfg.queries
    assert ddl.selecting.labels_used == q.pairs_per_round * (40 // q.every_episodes)
    assert ddl.distance.rounds == 40 // cfg.ddl.train_every_episodes and ddl.pick is not None
    assert ddl.reward(ddl.pick, goal) > ddl.reward(pool[0], goal)  # d(pick, pick) < d(start, pick)


def test_closest_pick_commands_the_labellers_pick_and_counts_its_labels(tmp_path):
    """selector.goal_choice closest_pick (Fig. 3.6's DDL): the true goal until the first answer, then the pick
    as the only breadcrumb candidate; M comparisons every N episodes, each one label; f is never trained."""
    from fewhug.labeller_gateway.synthetic import SyntheticLabeller
    from fewhug.learner.replay import TrajectoryBuffer
    from fewhug.selector.loop import SelectorLoop

    cfg = TrainConfig(env="four_rooms")
    cfg.selector.goal_choice = "closest_pick"
    env, rng = make_env(cfg), np.random.default_rng(2)
    info = env_info(env, cfg.seed)
    loop = SelectorLoop(cfg, info, env.unwrapped, torch.device("cpu"), candidates=TrajectoryBuffer(100))
    labeller = SyntheticLabeller("perfect", cfg.labeller_params, env.unwrapped.oracle_distance, rng)
    assert loop.draw_candidates(rng).shape == (0, 2)  # no pick yet: command the true goal
    picks = []
    for t in random_walks(env, rng, 60):
        loop.observe(t)
        if loop.questions_due():
            assert loop.ask(labeller, rng) == cfg.queries.pairs_per_round
            (pick,) = loop.draw_candidates(rng)
            picks.append(float(env.unwrapped.oracle_distance(pick[None], info.goal[None])[0]))
    assert loop.labels_used == cfg.queries.pairs_per_round * 3 and len(picks) == 3
    assert picks == sorted(picks, reverse=True) and loop.version >= 1 and loop.selector.version == 0
    # end to end: fewhug train with it, labels in its metrics on the same schedule
    out = tmp_path / "pick"
    proc = subprocess.run([sys.executable, "-m", "fewhug.cli", "train", "--selector.goal-choice", "closest_pick",
                           "--env-kwargs", json.dumps({"goal": GOAL}), "--budget-steps", "3000",
                           "--eval-every-steps", "1500", "--full-budget", "--out", str(out), "--no-progress",
                           # cfg's schedule (the global defaults), not four rooms' preset (every 40 episodes,
                           # until exploration reaches this near goal)
                           "--queries.every-episodes", str(cfg.queries.every_episodes), "--queries.no-stop-at-goal"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    q = cfg.queries
    assert 0 < rows[-1]["labels_used"] <= q.pairs_per_round * (rows[-1]["episodes"] // q.every_episodes)
    assert rows[-1]["selector_version"] >= 1
