"""The PPO baselines (learner/ppo.py): methods of fewhug train, same evaluation and label accounting."""

import json
import subprocess
import sys

import pytest

from fewhug.builder import make_env
from fewhug.config import ConfigError, TrainConfig, validate

GOAL = [0.15, -0.2]  # in the start's room: a budget a test can afford (the default goal is three rooms away)


@pytest.mark.parametrize("method", ["ppo_sparse", "ppo_dense"])
def test_ppo_baseline_trains_through_fewhug_train_and_asks_no_labels(tmp_path, method):
    out = tmp_path / method
    proc = subprocess.run([sys.executable, "-m", "fewhug.cli", "train", "--env", "four_rooms", "--method", method,
                           "--env-kwargs", json.dumps({"goal": GOAL}),
                           "--seed", "0", "--budget-steps", "12000", "--full-budget", "--eval-every-steps", "4000",
                           "--out", str(out), "--no-progress"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert summary["method"] == method and summary["labels_used"] == 0 and summary["env_steps"] >= 12000
    # evaluated on fewhug's schedule, and once more where SB3 ends (its last rollout of 2048 steps, past the budget)
    assert [r["env_steps"] for r in rows] == [4000, 8000, 12000, 12288]
    assert all(r["labels_used"] == 0 for r in rows) and rows[-1]["grad_samples"] > 0
    assert rows[-1]["frontier_distance"] is not None
    # it learns: some evaluation's greedy policy ends within half the start's distance of the goal
    env = make_env(TrainConfig(env="four_rooms", env_kwargs={"goal": GOAL}))
    obs, _ = env.reset(seed=0)
    start = float(env.unwrapped.oracle_distance(obs["achieved_goal"][None], obs["desired_goal"][None])[0])
    assert min(r["mean_final_distance"] for r in rows) < 0.5 * start, (start, rows)


def test_ppo_baselines_are_refused_where_they_do_not_belong(tmp_path):
    with pytest.raises(ConfigError, match="demonstrations"):
        validate(TrainConfig(method="ppo_dense", demos=TrainConfig().demos.__class__(num_demos=5)))
    proc = subprocess.run([sys.executable, "-m", "fewhug.cli", "run", "--method", "ppo_sparse", "--out",
                           str(tmp_path / "r")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "fewhug train only" in proc.stderr
