"""Data-parallel learners (learner/group.py): K learner processes against one, same batch per process.

    python -m bench.learner_group --out bench/results/learner_group.json

Two parts, both for K = 1 and 2 (``--members``):

- ``samples``: gradient samples/s of the group, measured alone: ``torchrun --standalone
  --nproc-per-node K`` starts K processes, each with one torch thread and a replay buffer of 1000
  random four-rooms trajectories, and they take the same number of DDP steps (gloo) after a warm-up;
  the group's samples/s is K x batch x steps / time. Both nets; K = 1 and K alternate ``--reps`` times.
- ``four_rooms``: ``fewhug run --bus.learners K`` (held collection, everything else default), one
  seed, to 0.9: env steps, wall clock and labels to 0.9 and the gradient samples/s the learner group
  reported in its metrics rows (median).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.distributed import free_endpoint
from bench.learner_speed import NETS
from bench.run import machine_info

MEASURE = r'''
import json, os, sys, time
import numpy as np, torch
torch.set_num_threads(1)
from fewhug.cli import parse_train_args
from fewhug import builder
from fewhug.learner.gcsl import GCSLLearner
from fewhug.learner.group import LearnerGroup
from fewhug.learner.replay import TrajectoryBuffer
from fewhug.types import Trajectory
hidden, batch, steps = sys.argv[1].split(), int(sys.argv[2]), int(sys.argv[3])
cfg = parse_train_args(["--policy.net.hidden-sizes", *hidden, "--policy.batch-size", str(batch)])
group = LearnerGroup.join(torch.device("cpu"))
info = builder.env_info(builder.make_env(cfg), 0)
rng = np.random.default_rng(int(os.environ.get("RANK", "0")))
buf = TrajectoryBuffer(cfg.policy.buffer_trajectories)
for _ in range(1000):
    s = rng.uniform(-0.6, 0.6, (71, 2)).astype(np.float32)
    buf.add(Trajectory(observations=s, achieved_goals=s, actions=rng.integers(9, size=70), commanded_goal=s[-1]))
learner = GCSLLearner(builder.make_policy(cfg, info), cfg.policy, group=group)
learner.train(buf, exactly=20)  # warm-up
if group:
    group.agree(0, False)  # start together
t = time.perf_counter()
learner.train(buf, exactly=steps)
if group:
    group.agree(0, False)  # the slowest member is the group's time
dt = time.perf_counter() - t
if group is None or group.leads:
    print(json.dumps({"samples_per_s": learner.members * batch * steps / dt, "seconds": dt}), flush=True)
if group:
    group.close()
'''


def load() -> float:
    return round(os.getloadavg()[0], 2)


def measure_samples(members: int, hidden: list[str], batch: int, steps: int) -> dict:
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as f:
        f.write(MEASURE)
    try:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(members),
               f.name, " ".join(hidden), str(batch), str(steps)]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=900,
                             env=dict(os.environ, OMP_NUM_THREADS="1"))
        if out.returncode != 0:
            raise RuntimeError(out.stdout[-2000:] + out.stderr[-2000:])
        line = [x for x in out.stdout.splitlines() if x.startswith("{")][-1]
        return json.loads(line)
    finally:
        os.unlink(f.name)


def bench_samples(member_counts: list[int], reps: int, samples: int, batch: int) -> list[dict]:
    rows = []
    for net, hidden in NETS.items():
        got: dict[int, list[float]] = {k: [] for k in member_counts}
        loads = []
        for _ in range(reps):  # alternate, so every count sees the same machine
            for k in member_counts:
                loads.append(load())
                got[k].append(measure_samples(k, hidden, batch, samples // (k * batch))["samples_per_s"])
        for k in member_counts:
            rows.append({"net": net, "members": k, "batch_per_member": batch, "reps": reps,
                         "samples_per_s": [round(x) for x in got[k]], "median": round(statistics.median(got[k])),
                         "speedup": round(statistics.median(got[k]) / statistics.median(got[member_counts[0]]), 2),
                         "load": [min(loads), max(loads)]})
            print(f"  {net} x{k}: {rows[-1]['median']} samples/s ({rows[-1]['speedup']}x)", flush=True)
    return rows


def bench_four_rooms(member_counts: list[int], seed: int, budget: int, runs_dir: Path) -> list[dict]:
    rows = []
    for k in member_counts:
        out = runs_dir / f"learners{k}_seed{seed}"
        load_start, t = load(), time.time()
        cmd = [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--seed", str(seed), "--actors", "2",
               "--bus.learners", str(k), "--budget-steps", str(budget), "--out", str(out),
               "--bus.connect", free_endpoint(), "--no-progress"]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=3 * 3600)
        summary = json.loads((out / "summary.json").read_text())
        metrics = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines() if x.strip()]
        rates = [r["grad_samples_per_s"] for r in metrics if r.get("grad_samples_per_s")]
        rows.append({"members": k, "seed": seed, "exit": proc.returncode, "status": summary.get("status"),
                     "env_steps_to_0.9": summary.get("env_steps_to_target"),
                     "wall_s_to_0.9": summary.get("wall_s_to_target"),
                     "labels_to_0.9": summary.get("labels_to_target"),
                     "final_success_rate": summary.get("final_success_rate"),
                     "grad_samples_per_s_median": round(statistics.median(rates)) if rates else None,
                     "env_steps_per_s": summary.get("steps_per_s"), "wall_s": round(time.time() - t, 1),
                     "load": [load_start, load()], "command": " ".join(cmd[1:])})
        print(f"  four rooms, {k} learner(s): {rows[-1]}", flush=True)
    return rows


def plot(result: dict, path: Path) -> None:
    """Samples/s per net by group size and, when run, four rooms' wall clock and env steps to 0.9."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [k for k in ("samples", "four_rooms") if result.get(k)]
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4), squeeze=False)
    for ax, name in zip(axes[0], panels):
        if name == "samples":
            nets = sorted({r["net"] for r in result["samples"]})
            for i, net in enumerate(nets):
                rows = [r for r in result["samples"] if r["net"] == net]
                ax.bar([i + 0.4 * j for j in range(len(rows))], [r["median"] for r in rows], width=0.38,
                       color=["tab:blue", "tab:orange", "tab:green"][: len(rows)])
                for j, r in enumerate(rows):
                    ax.text(i + 0.4 * j, r["median"], f"x{r['members']}\n{r['speedup']}x", ha="center", va="bottom")
            ax.set_xticks([i + 0.2 for i in range(len(nets))], nets)
            ax.set_ylabel("gradient samples/s (group)")
            ax.set_title(f"batch {result['samples'][0]['batch_per_member']} per member")
        else:
            rows = result["four_rooms"]
            ax.bar([str(r["members"]) for r in rows], [r["wall_s_to_0.9"] or 0 for r in rows], color="tab:gray")
            for i, r in enumerate(rows):
                ax.text(i, r["wall_s_to_0.9"] or 0, f"{r['env_steps_to_0.9']} env steps\n"
                        f"{r['grad_samples_per_s_median']} samples/s", ha="center", va="bottom")
            ax.set_xlabel("learner processes")
            ax.set_ylabel("wall s to 0.9 (four rooms, seed %d)" % rows[0]["seed"])
    fig.suptitle(f"data-parallel learners, {result['machine']['cores']} cores")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.learner_group", description=__doc__.split("\n\n")[0])
    p.add_argument("--members", nargs="+", type=int, default=[1, 2])
    p.add_argument("--parts", nargs="+", default=["samples", "four_rooms"], choices=["samples", "four_rooms"])
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--samples", type=int, default=60_000, help="gradient samples per measurement")
    p.add_argument("--batch", type=int, default=100, help="batch per member (the default policy.batch_size)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget", type=int, default=150_000)
    p.add_argument("--runs-dir", type=Path, default=Path("runs/bench_learner_group"))
    p.add_argument("--out", type=Path, default=Path("bench/results/learner_group.json"))
    args = p.parse_args(argv)
    result: dict = {"machine": machine_info(),
                    "command": "python -m bench.learner_group " + " ".join(argv if argv is not None else sys.argv[1:])}
    if "samples" in args.parts:
        print("gradient samples/s", flush=True)
        result["samples"] = bench_samples(args.members, args.reps, args.samples, args.batch)
    if "four_rooms" in args.parts:
        print("four rooms to 0.9", flush=True)
        result["four_rooms"] = bench_four_rooms(args.members, args.seed, args.budget, args.runs_dir)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    previous = json.loads(args.out.read_text()) if args.out.exists() else {}
    result = previous | result  # a part run alone keeps the other
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    plot(result, args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
