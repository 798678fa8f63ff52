"""Demonstrations (paper D.1): BC pretraining fills the buffer and helps at 0 env steps."""

import json

import numpy as np

from fewhug import envs
from fewhug.cli import parse_train_args
from fewhug.demos import demo_trajectories
from fewhug.train import train


def test_scripted_demos_reach_the_goal_and_are_cut():
    cfg = parse_train_args(["--demos.num-demos", "3"])
    demos = demo_trajectories(cfg, np.random.default_rng(0))
    task = envs.make("four_rooms").unwrapped
    assert len(demos) == 3
    for d in demos:
        assert task.is_success(d.achieved_goals[-1], d.commanded_goal)
        assert np.all(np.any(d.observations[1:] != d.observations[:-1], axis=1))  # no no-change steps


def test_bc_pretraining_and_selector_warm_start(tmp_path):
    cfg = parse_train_args(["--demos.num-demos", "5", "--demos.pretrain-steps", "1500", "--budget-steps", "300",
                            "--full-budget", "--out", str(tmp_path), "--no-progress",
                            "--policy.net.hidden-sizes", "64", "64", "--selector.net.hidden-sizes", "64", "64"])
    summary = train(cfg)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    bc = rows[0]
    assert bc["env_steps"] == 0 and bc["labels_used"] == 0
    assert bc["success_rate"] > 0.0  # a random policy never crosses four rooms in 70 steps
    assert bc["selector_version"] == 1  # warm-started from later-is-closer demo pairs
    assert summary["demo_env_steps"] > 0 and summary["labels_used"] <= summary["episodes"]


def test_fewhug_run_clones_the_same_demos_as_fewhug_train(tmp_path):
    """The distributed learner loads demos and pretrains before any actor acts (it used to ignore them):
    with --budget-steps 0 both runners report behaviour cloning alone, on the same seeded demos."""
    import subprocess
    import sys

    from helpers import free_endpoint

    flags = ["--demos.num-demos", "5", "--demos.pretrain-steps", "1500", "--budget-steps", "0", "--no-progress",
             "--policy.net.hidden-sizes", "64", "64", "--selector.net.hidden-sizes", "64", "64"]
    single = train(parse_train_args([*flags, "--out", str(tmp_path / "train")]))
    proc = subprocess.run([sys.executable, "-m", "fewhug.cli", "run", "--actors", "1", "--out", str(tmp_path / "run"),
                           "--bus.connect", free_endpoint(), *flags], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 1 and rows[0]["env_steps"] == 0 and rows[0]["policy_version"] == 1500
    distributed = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert distributed["demo_env_steps"] == single["demo_env_steps"] > 0  # the same demos
    # same demos, same pretraining steps, same seed: the same greedy success of the cloned policy
    assert distributed["final_success_rate"] == single["final_success_rate"] > 0.0
