"""bench.selector_probe: a finished run's selector, scored against the oracle."""

import json

import numpy as np
import torch

from bench.selector_probe import probe
from fewhug import checkpoint
from fewhug.builder import env_info, make_env
from fewhug.config import SelectorConfig, TrainConfig, to_dict
from fewhug.selector.model import GoalSelector
from fewhug.types import Comparison


def _run_dir(tmp_path, name, selector):
    run = tmp_path / name
    run.mkdir()
    (run / "config.json").write_text(json.dumps(to_dict(TrainConfig(env="four_rooms"))))
    checkpoint.save(run / "checkpoint.pt", {"selector": selector.state_dict()})
    return run


def test_the_probe_tells_a_selector_trained_on_oracle_answers_from_an_untrained_one(tmp_path):
    env = make_env(TrainConfig(env="four_rooms"))
    info, task = env_info(env, 0), env.unwrapped
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    untrained = GoalSelector(2, SelectorConfig(), torch.device("cpu"))
    trained = GoalSelector(2, SelectorConfig(), torch.device("cpu"))
    for _ in range(400):  # oracle answers on uniform pairs of the room's square
        a, b = rng.uniform(-0.6, 0.6, (2, 2)).astype(np.float32)
        left = task.oracle_distance(a, info.goal) < task.oracle_distance(b, info.goal)
        trained.labels.add(Comparison(a, b, info.goal.astype(np.float32), "left" if left else "right"))
    trained.train_round(600)
    good = probe(_run_dir(tmp_path, "trained", trained), states=1000, pools=5, pool_size=200)
    bad = probe(_run_dir(tmp_path, "untrained", untrained), states=1000, pools=5, pool_size=200)
    assert good["spearman"] > 0.8 > abs(bad["spearman"])
    assert set(good["spearman_per_room"]) == {0, 1, 2, 3}
    for scale in ("zscore", "rank"):
        assert good[f"breadcrumb_oracle_rank_{scale}"] < 0.35  # 0 = always the closest state
        assert 0.42 < bad[f"breadcrumb_oracle_rank_{scale}"] < 0.8  # 0.5 = chance
