"""The PPO baselines (learner/ppo.py): methods of fewhug train, same evaluation and label accounting."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from fewhug.learner.ppo import Preferences
from scipy import stats

from fewhug.builder import env_info, make_env
from fewhug.config import ConfigError, QueryConfig, TrainConfig, validate
from fewhug.types import Trajectory

GOAL = [0.15, -0.2]  # in the start's room: a budget a test can afford (the default goal is three rooms away)


@pytest.mark.parametrize("method", ["ppo_sparse", "ppo_dense", "human_preferences"])
def test_ppo_baseline_trains_through_fewhug_train_and_counts_its_labels(tmp_path, method):
    out = tmp_path / method
    proc = subprocess.run([sys.executable, "-m", "fewhug.cli", "train", "--env", "four_rooms", "--method", method,
                           "--env-kwargs", json.dumps({"goal": GOAL}),
                           "--seed", "0", "--budget-steps", "12000", "--full-budget", "--eval-every-steps", "4000",
                           "--out", str(out), "--no-progress"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert summary["method"] == method and summary["env_steps"] >= 12000
    # evaluated on fewhug's schedule, and once more where SB3 ends (its last rollout of 2048 steps, past the budget)
    assert [r["env_steps"] for r in rows] == [4000, 8000, 12000, 12288]
    assert rows[-1]["grad_samples"] > 0 and rows[-1]["frontier_distance"] is not None
    if method != "human_preferences":
        assert summary["labels_used"] == 0 and all(r["labels_used"] == 0 for r in rows)
        # the PPO rows learn: some evaluation's greedy policy ends within half the start's distance of the goal
        env = make_env(TrainConfig(env="four_rooms", env_kwargs={"goal": GOAL}))
        obs, _ = env.reset(seed=0)
        start = float(env.unwrapped.oracle_distance(obs["achieved_goal"][None], obs["desired_goal"][None])[0])
        assert min(r["mean_final_distance"] for r in rows) < 0.5 * start, (start, rows)
        return
    # human_preferences asks fewhug's questions on fewhug's schedule: pairs_per_round every 20 episodes
    q = TrainConfig().queries
    labels = [r["labels_used"] for r in rows]
    assert labels == sorted(labels) and 0 < labels[-1] == summary["labels_used"]
    assert labels[-1] <= q.pairs_per_round * (rows[-1]["episodes"] // q.every_episodes + 1)
    assert rows[-1]["selector_version"] > 0


def test_ppo_baselines_are_refused_where_they_do_not_belong(tmp_path):
    with pytest.raises(ConfigError, match="demonstrations"):
        validate(TrainConfig(method="ppo_dense", demos=TrainConfig().demos.__class__(num_demos=5)))
    proc = subprocess.run([sys.executable, "-m", "fewhug.cli", "run", "--method", "ppo_sparse", "--out",
                           str(tmp_path / "r")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "fewhug train only" in proc.stderr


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
