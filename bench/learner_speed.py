"""GCSL learner speed: gradient samples per second on one core, this tree against an older commit.

    python -m bench.learner_speed --baseline-rev 9023903 --out bench/results/learner_speed.json
    python -m bench.learner_speed --baseline-rev 9023903 --device cuda --batches 100 400 1000 \
        --out bench/results/learner_speed_gpu.json                        # on a GPU machine

Each measurement is its own process with one torch thread (samples/s per core): a replay buffer of
1000 random four-rooms trajectories (70 steps), then ``GCSLLearner.train`` timed over a fixed number
of gradient steps after a warm-up. The baseline's code is a ``git worktree`` of ``--baseline-rev``
put first on ``sys.path``; baseline and current measurements alternate, ``--reps`` times each, so both
see the same machine and the same load. Nets: the default 256-256 and the paper's 400-600-600-300.
This tree is measured at each ``--precisions`` value of ``policy.precision`` (bfloat16: autocast matrix
products, float32 weights); the baseline at float32. A bar plot goes beside ``--out`` (``.png``).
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

ROOT = Path(__file__).resolve().parents[1]
# folder in the repository -> the package it is installed as (pyproject's package-dir)
PACKAGES = {"envs": "envs", "actors": "actors", "learner": "learner", "selector": "selector",
            "labeller_gateway": "labeller_gateway"}
NETS = {"256-256": ["256", "256"], "400-600-600-300": ["400", "600", "600", "300"]}

MEASURE = r'''
import json, sys, time
import numpy as np, torch
torch.set_num_threads(1)
import fewhug
from fewhug.cli import parse_train_args
from fewhug import builder
from fewhug.learner.gcsl import GCSLLearner
from fewhug.learner.replay import TrajectoryBuffer
from fewhug.types import Trajectory
hidden, batch, steps, device = sys.argv[1].split(), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
precision = ["--policy.precision", sys.argv[5]] if sys.argv[5] != "float32" else []  # the baseline has no flag
cfg = parse_train_args(["--policy.net.hidden-sizes", *hidden, "--policy.batch-size", str(batch), *precision])
device = torch.device(device)
sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
info = builder.env_info(builder.make_env(cfg), 0)
rng = np.random.default_rng(0)
buf = TrajectoryBuffer(cfg.policy.buffer_trajectories)
for _ in range(1000):
    s = rng.uniform(-0.6, 0.6, (71, 2)).astype(np.float32)
    buf.add(Trajectory(observations=s, achieved_goals=s, actions=rng.integers(9, size=70), commanded_goal=s[-1]))
learner = GCSLLearner(builder.make_policy(cfg, info, device), cfg.policy)
learner.sample_credit = 20 * batch
learner.train(buf)  # warm-up
sync()
learner.sample_credit = steps * batch
t = time.perf_counter()
learner.train(buf)
sync()
dt = time.perf_counter() - t
print(json.dumps({"samples_per_s": steps * batch / dt, "fewhug": fewhug.__file__}))
'''


def package_farm(tree: Path, farm: Path) -> Path:
    """A folder that imports as FewHug from ``tree``: ``fewhug/`` with the mapped packages linked inside."""
    pkg = farm / "fewhug"
    pkg.mkdir(parents=True)
    for item in (tree / "fewhug").iterdir():
        (pkg / item.name).symlink_to(item)
    for folder, name in PACKAGES.items():
        (pkg / name).symlink_to(tree / folder)
    return farm


def measure(pythonpath: Path | None, hidden: list[str], batch: int, steps: int, device: str,
            precision: str = "float32") -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    if pythonpath is not None:  # ahead of the editable install's finder
        env["PYTHONPATH"] = str(pythonpath)
    out = subprocess.run([sys.executable, "-c", MEASURE, " ".join(hidden), str(batch), str(steps), device,
                          precision], env=env,
                         capture_output=True, text=True, check=True, cwd=tempfile.gettempdir())
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.learner_speed", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline-rev", required=True, help="the commit to compare against (git rev)")
    p.add_argument("--batches", nargs="+", type=int, default=[100, 400, 1000])
    p.add_argument("--precisions", nargs="+", default=["float32", "bfloat16"], choices=["float32", "bfloat16"],
                   help="this tree's policy.precision values (the baseline: float32)")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--device", default="cpu", help="cpu, or cuda on a GPU machine (both trees on it)")
    p.add_argument("--samples", type=int, default=60_000, help="gradient samples per measurement")
    p.add_argument("--out", type=Path, default=Path("bench/results/learner_speed.json"))
    args = p.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "baseline"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), args.baseline_rev],
                       check=True, capture_output=True)
        try:
            farm = package_farm(tree, Path(tmp) / "farm")
            rows = []
            for net, hidden in NETS.items():
                for batch in args.batches:
                    steps = max(20, args.samples // batch)
                    runs = [("baseline", farm, "float32")] + [(f"current_{p}", None, p) for p in args.precisions]
                    got: dict[str, list[float]] = {name: [] for name, _, _ in runs}
                    for _ in range(args.reps):  # alternating, so every variant sees the same load
                        for name, path, precision in runs:
                            r = measure(path, hidden, batch, steps, args.device, precision)
                            expected = str(farm) if path is not None else str(ROOT)
                            if not r["fewhug"].startswith(expected):
                                raise RuntimeError(f"{name} imported FewHug from {r['fewhug']}, not {expected}")
                            got[name].append(r["samples_per_s"])
                    row = {"net": net, "batch_size": batch, "load_average": round(os.getloadavg()[0], 2),
                           **{f"{k}_samples_per_s": [round(v) for v in vs] for k, vs in got.items()},
                           **{f"{k}_median": round(statistics.median(vs)) for k, vs in got.items()}}
                    for name, _, _ in runs[1:]:
                        row[f"{name}_speedup"] = round(row[f"{name}_median"] / row["baseline_median"], 2)
                    print(f"{net} batch {batch}: " + ", ".join(f"{k} {row[f'{k}_median']}" for k in got)
                          + f" samples/s, load {row['load_average']}", flush=True)
                    rows.append(row)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], capture_output=True)
    from bench.run import machine_info

    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    payload = {"machine": machine_info(), "device": args.device, "baseline_rev": args.baseline_rev,
               "current": head.stdout.strip(),
               "current_has_uncommitted_changes": bool(subprocess.run(
                   ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                   capture_output=True, text=True).stdout.strip()),
               "rows": rows, "when": time.strftime("%Y-%m-%d %H:%M:%S")}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(payload, indent=2))
    plot(payload, args.out.with_suffix(".png"))
    return 0


def plot(payload: dict, path: Path) -> None:
    """Median samples/s per core by batch size, one panel per net, the baseline beside each precision."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nets = list(dict.fromkeys(r["net"] for r in payload["rows"]))
    fig, axes = plt.subplots(1, len(nets), figsize=(5 * len(nets), 3.6), squeeze=False)
    for ax, net in zip(axes[0], nets):
        rows = [r for r in payload["rows"] if r["net"] == net]
        names = [k[:-len("_median")] for k in rows[0] if k.endswith("_median")]
        width = 0.8 / len(names)
        for i, name in enumerate(names):
            xs = [j + i * width for j in range(len(rows))]
            ax.bar(xs, [r[f"{name}_median"] / 1000 for r in rows], width, label=name.replace("_", " "))
        ax.set_xticks([j + 0.4 - width / 2 for j in range(len(rows))], [str(r["batch_size"]) for r in rows])
        ax.set_xlabel("batch size")
        ax.set_ylabel("gradient samples/s per core (k)")
        ax.set_title(f"{net} ({payload['device']}, baseline {payload['baseline_rev']})")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
