"""End to end on four rooms: fewhug from synthetic comparisons beats random actions.

Not a timing test: every run is seeded and single-threaded, so the outcome is
the same on any machine; the assertions leave wide margins over random.
"""

import json

import numpy as np
import pytest

from fewhug import envs
from fewhug.actors.rollout import RandomActions
from fewhug.cli import parse_train_args
from fewhug.train import oracle_rank, train

BUDGET = 10_000


def random_action_baseline(steps: int, seed: int) -> tuple[float, float]:
    """Sticky random 70-step episodes for ``steps`` env steps: (closest visited, mean final) oracle distance."""
    env = envs.make("four_rooms")
    task = env.unwrapped
    rng = np.random.default_rng(seed)
    actions = RandomActions(env.action_space, 0.25, rng)
    closest, finals, taken = np.inf, [], 0
    obs, _ = env.reset(seed=seed)
    while taken < steps:
        actions.reset()
        for _ in range(70):
            obs, _, _, truncated, _ = env.step(actions())
            taken += 1
            closest = min(closest, float(task.oracle_distance(obs["achieved_goal"], obs["desired_goal"])))
            if truncated:
                break
        finals.append(float(task.oracle_distance(obs["achieved_goal"], obs["desired_goal"])))
        obs, _ = env.reset()
    return closest, float(np.mean(finals))


@pytest.fixture(scope="module")
def fewhug_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fewhug_run")
    # Small networks keep the test under a minute; the benchmark runs the default ones.
    cfg = parse_train_args(["--env", "four_rooms", "--method", "fewhug", "--seed", "0", "--budget-steps", str(BUDGET),
                            "--full-budget", "--eval-every-steps", "5000", "--out", str(out), "--no-progress",
                            "--policy.net.hidden-sizes", "64", "64", "--selector.net.hidden-sizes", "64", "64"])
    return out, train(cfg)


def test_fewhug_explores_beyond_random_actions(fewhug_run):
    """Same env steps: random walks get no further than the left door (0.68 from the goal);
    breadcrumbs from the learned selector take exploration into the top-left room and beyond
    (measured: 0.03, 0.25 and 0.40 for seeds 0, 1, 2 at 10k steps)."""
    out, summary = fewhug_run
    random_closest, _ = random_action_baseline(summary["env_steps"], seed=0)
    assert random_closest > 0.6
    assert summary["frontier_distance"] < 0.5, summary
    assert summary["frontier_distance"] < random_closest - 0.15, (summary, random_closest)
    assert 0 < summary["labels_used"] <= 100


def test_oracle_rank_is_the_fraction_of_candidates_closer_than_the_chosen_one():
    d = np.array([3.0, 1.0, 2.0, 1.0])
    assert oracle_rank(d, 1) == 0.0
    assert oracle_rank(d, 2) == 0.5
    assert oracle_rank(d, 0) == 0.75


def test_run_writes_metrics_summary_checkpoint_and_plots(fewhug_run):
    out, summary = fewhug_run
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in rows] == sorted(r["env_steps"] for r in rows)
    last = rows[-1]
    assert last["env_steps"] == summary["env_steps"] >= BUDGET
    assert last["eval_env_steps"] > 0 and last["labels_used"] == summary["labels_used"]
    assert 0.0 <= last["success_rate"] <= 1.0 and last["policy_version"] > 0 and last["selector_version"] > 0
    # the load each evaluation's wall clock was measured beside, and its mean and max over the run
    assert all(r["load_1m"] >= 0.0 for r in rows)
    loads = [r["load_1m"] for r in rows]
    assert summary["load_1m_mean"] == round(sum(loads) / len(loads), 2) and summary["load_1m_max"] == max(loads)
    assert summary["load_1m_at_end"] >= 0.0
    # the learned selector's breadcrumbs, ranked by the oracle among their candidates: better than chance (0.5)
    assert all(0.0 <= r["breadcrumb_oracle_rank"] < 0.5 for r in rows), [r["breadcrumb_oracle_rank"] for r in rows]
    for key in ("env", "method", "seed", "env_steps", "labels_used", "final_success_rate", "best_success_rate",
                "env_steps_to_target", "labels_to_target", "wall_s"):
        assert key in summary
    assert (out / "checkpoint.pt").stat().st_size > 0
    for plot in ("learning_curve.png", "selector_heatmap.png", "oracle_heatmap.png"):
        assert (out / "plots" / plot).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_ctrl_c_still_writes_the_summary_and_the_plots(tmp_path):
    import signal
    import subprocess
    import sys

    from helpers import wait_until

    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "fewhug.cli", "train", "--out", str(out), "--no-progress",
                             "--eval-every-steps", "300", "--eval-episodes", "2", "--policy.net.hidden-sizes", "32",
                             "--selector.net.hidden-sizes", "32"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert wait_until(lambda: (out / "metrics.jsonl").exists() and (out / "metrics.jsonl").read_text(), 120)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "stopped" and summary["env_steps"] >= 300
    assert (out / "plots" / "learning_curve.png").exists() and (out / "plots" / "selector_heatmap.png").exists()
