"""How well a finished run's selector orders states, and what the breadcrumb softmax makes of it.

    python -m bench.selector_probe runs/bench_lb_tg/four_rooms/fewhug/seed303 [more run dirs]

For each run: the checkpoint's selector f scored on uniform states of the achieved-goal space (vector
goals), its Spearman correlation with the env's oracle distance (all states, and per room where the env
has rooms), f's spread, and the expected oracle rank (0 = the closest state, 0.5 = chance) of a
breadcrumb drawn from pools of such states (``--pool-rooms``: from those rooms only) with
``selector.score_scale`` zscore and rank. Uniform states are not the run's own candidates (those are not
kept): the numbers say how f orders the space.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from fewhug import checkpoint
from fewhug.builder import env_info, make_env
from fewhug.config import from_dict
from fewhug.selector.breadcrumbs import softmax_probs
from fewhug.selector.model import GoalSelectorNet, net_distance
from fewhug.train import oracle_rank


def probe(run_dir: Path, states: int = 4000, pools: int = 20, pool_size: int = 400, seed: int = 0,
          pool_rooms: tuple[int, ...] = ()) -> dict:
    """``pool_rooms``: draw the breadcrumb pools from these rooms only (say, the ones the run explored)."""
    cfg = from_dict(json.loads((run_dir / "config.json").read_text()))
    env = make_env(cfg)
    info = env_info(env, cfg.seed)
    task = env.unwrapped
    net = GoalSelectorNet(info.net_goal, cfg.selector.net)
    net.load_state_dict(checkpoint.load(run_dir / "checkpoint.pt")["selector"]["net"])
    space = env.observation_space["achieved_goal"]
    rng = np.random.default_rng(seed)
    pts = rng.uniform(space.low, space.high, (states, info.goal_dim)).astype(np.float32)
    f, oracle = net_distance(net, pts, info.goal), task.oracle_distance(pts, info.goal)
    out = {"run": str(run_dir), "spearman": round(float(spearmanr(f, oracle)[0]), 3),
           "f_percentiles_0_50_100": [round(float(v), 1) for v in np.percentile(f, [0, 50, 100])]}
    eligible = np.arange(states)
    if hasattr(task, "rooms"):
        room = task.rooms(pts)[0]
        out["spearman_per_room"] = {int(r): round(float(spearmanr(f[room == r], oracle[room == r])[0]), 3)
                                    for r in np.unique(room)}
        if pool_rooms:
            eligible = np.flatnonzero(np.isin(room, pool_rooms))
            out["pool_rooms"] = list(pool_rooms)
    elif pool_rooms:
        raise SystemExit(f"{cfg.env} has no rooms: --pool-rooms does not apply")
    for scale in ("zscore", "rank"):
        ranks = []
        for _ in range(pools):
            i = rng.choice(eligible, min(pool_size, len(eligible)), replace=False)
            # each candidate's oracle rank as the runs' breadcrumb_oracle_rank measures it (fewhug.train.oracle_rank)
            each = np.array([oracle_rank(oracle[i], c) for c in range(len(i))])
            ranks.append(float(softmax_probs(f[i], cfg.selector.temperature, scale) @ each))
        out[f"breadcrumb_oracle_rank_{scale}"] = round(float(np.mean(ranks)), 3)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--pool-rooms", type=int, nargs="*", default=[],
                        help="breadcrumb pools from these rooms only (four rooms: 0 bottom-left, 1 bottom-right, "
                             "2 top-left, 3 top-right)")
    args = parser.parse_args()
    for run in args.runs:
        print(json.dumps(probe(run, pool_rooms=tuple(args.pool_rooms))))


if __name__ == "__main__":
    main()
