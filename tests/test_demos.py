"""Demonstrations (paper D.1): BC pretraining fills the buffer and helps at 0 env steps."""

import json

import numpy as np

import envs
from fewhug.cli import parse_train_args
from fewhug.train import demo_trajectories, train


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
