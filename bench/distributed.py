"""Distributed vs single process on the same machine, one run at a time.

    python -m bench.distributed --env four_rooms --seeds 0 1 2 --actors 2
    python -m bench.distributed --name distributed_no_loops --extra --exploration.no-cut-loops
    python -m bench.distributed --seeds 0 1 2 3 4 --hogs 2 --name distributed_loaded   # two CPU hogs beside

For each seed: ``fewhug train`` alone, then ``fewhug run --actors K`` alone (never
both at once, so wall clocks compare). Writes ``NAME.json``, ``.md`` and
``.png`` (success vs env steps and vs wall clock) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from bench.run import fmt, machine_info, median_or_none  # noqa: E402


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def run(cmd: list[str], out: Path, rerun: bool) -> dict:
    if (out / "summary.json").exists() and not rerun:
        return json.loads((out / "summary.json").read_text())
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "bench_log.txt", "w") as log:
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT)
    if proc.returncode != 0:
        raise RuntimeError(f"failed ({proc.returncode}): {' '.join(cmd)}; see {out / 'bench_log.txt'}")
    return json.loads((out / "summary.json").read_text())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.distributed", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="four_rooms")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--budget", type=int, default=100_000)
    p.add_argument("--out", type=Path, default=Path("bench/results"))
    p.add_argument("--runs-dir", type=Path, default=Path("runs/bench_distributed"))
    p.add_argument("--rerun", action="store_true")
    p.add_argument("--name", default="distributed", help="results file name and runs sub-folder")
    p.add_argument("--hogs", type=int, default=0, help="CPU hogs (busy processes) running beside every run")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="flags passed to both runs of every seed")
    args = p.parse_args(argv)
    runs_dir = args.runs_dir / args.name if args.name != "distributed" else args.runs_dir

    rows = []
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.hogs)]
    load_before = os.getloadavg()
    try:
        for seed in args.seeds:
            rows.append(_one_seed(args, runs_dir, seed))
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    load_after = os.getloadavg()
    return _report(args, argv, runs_dir, rows, load_before, load_after)


def _one_seed(args, runs_dir: Path, seed: int) -> dict:
    common = ["--env", args.env, "--method", "fewhug", "--seed", str(seed), "--budget-steps", str(args.budget),
              "--no-progress", *args.extra]
    single_out = runs_dir / args.env / "single" / f"seed{seed}"
    dist_out = runs_dir / args.env / f"distributed-{args.actors}" / f"seed{seed}"
    t = time.perf_counter()
    single = run([sys.executable, "-m", "fewhug.cli", "train", *common, "--out", str(single_out)], single_out,
                 args.rerun)
    dist = run([sys.executable, "-m", "fewhug.cli", "run", *common, "--actors", str(args.actors),
                "--bus.connect", free_endpoint(), "--out", str(dist_out)], dist_out, args.rerun)
    print(f"seed {seed} ({time.perf_counter() - t:.0f}s, load {os.getloadavg()[0]:.1f}): single "
          f"{fmt(single['env_steps_to_target'])} steps {fmt(single['wall_s_to_target'])}s, distributed "
          f"{fmt(dist['env_steps_to_target'])} steps {fmt(dist['wall_s_to_target'])}s", flush=True)
    return {"seed": seed, "single": single, "distributed": dist}


def _report(args, argv, runs_dir: Path, rows: list[dict], load_before, load_after) -> int:

    def med(kind, key):
        return median_or_none([r[kind][key] for r in rows])

    agg = {kind: {"reached": sum(r[kind]["env_steps_to_target"] is not None for r in rows),
                  "median_env_steps_to_target": med(kind, "env_steps_to_target"),
                  "median_labels_to_target": med(kind, "labels_to_target"),
                  "median_wall_s_to_target": med(kind, "wall_s_to_target"),
                  "median_steps_per_s": statistics.median(r[kind]["steps_per_s"] for r in rows)}
           for kind in ("single", "distributed")}
    s_labels, d_labels = agg["single"]["median_labels_to_target"], agg["distributed"]["median_labels_to_target"]
    agg["labels_ratio"] = None if not (s_labels and d_labels) else d_labels / s_labels
    s_steps, d_steps = agg["single"]["median_env_steps_to_target"], agg["distributed"]["median_env_steps_to_target"]
    agg["steps_ratio"] = None if not (s_steps and d_steps) else d_steps / s_steps
    s_wall, d_wall = agg["single"]["median_wall_s_to_target"], agg["distributed"]["median_wall_s_to_target"]
    agg["wall_ratio"] = None if not (s_wall and d_wall) else d_wall / s_wall
    machine = machine_info()
    payload = {"env": args.env, "actors": args.actors, "machine": machine, "hogs": args.hogs,
               "load_avg_before": load_before, "load_avg_after": load_after, "aggregate": agg, "rows": rows,
               "command": " ".join(["python -m bench.distributed", *(argv if argv is not None else sys.argv[1:])])}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.name}.json").write_text(json.dumps(payload, indent=2))

    lines = [f"# Distributed (`fewhug run --actors {args.actors}`) vs single process (`fewhug train`): {args.env}", "",
             f"Machine: {machine['cpu']}, {machine['cores']} cores. One run at a time"
             + (f", with {args.hogs} CPU hogs (busy Python processes) beside every run" if args.hogs else
                ", nothing else running") + f"; load average {load_before[0]:.1f} before, {load_after[0]:.1f} after. "
             "fewhug method, perfect synthetic labeller, target success 0.9."
             + (f" Extra flags on both: `{' '.join(args.extra)}`." if args.extra else ""), "",
             "| seed | single: steps to 0.9 | labels | wall s to 0.9 | distributed: steps to 0.9 | labels "
             "| wall s to 0.9 | mean policy lag (grad steps) | mean selector lag (versions) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s, d = r["single"], r["distributed"]
        where = runs_dir / args.env / f"distributed-{args.actors}" / f"seed{r['seed']}"
        lag, selector_lag = _last_metric(where, "mean_policy_lag"), _last_metric(where, "mean_selector_lag")
        lines.append(f"| {r['seed']} | {fmt(s['env_steps_to_target'])} | {fmt(s['labels_to_target'])} | "
                     f"{fmt(s['wall_s_to_target'])} | {fmt(d['env_steps_to_target'])} | {fmt(d['labels_to_target'])} | "
                     f"{fmt(d['wall_s_to_target'])} | {fmt(lag, '{:.1f}')} | {fmt(selector_lag, '{:.2f}')} |")
    lines += ["", f"Medians: single {fmt(s_steps)} steps / {fmt(s_wall)} s; distributed {fmt(d_steps)} steps / "
              f"{fmt(d_wall)} s; steps ratio {fmt(agg['steps_ratio'], '{:.2f}')}, labels ratio "
              f"{fmt(agg['labels_ratio'], '{:.2f}')}, wall ratio {fmt(agg['wall_ratio'], '{:.2f}')}."]
    (args.out / f"{args.name}.md").write_text("\n".join(lines) + "\n")

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for kind, color in (("single", "tab:blue"), ("distributed", "tab:orange")):
        for j, r in enumerate(rows):
            d = runs_dir / args.env / (kind if kind == "single" else f"distributed-{args.actors}") / f"seed{r['seed']}"
            data = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
            kw = {"color": color, "alpha": 0.8, "label": kind if j == 0 else None}
            axes[0].plot([x["env_steps"] for x in data], [x["success_rate"] for x in data], **kw)
            axes[1].plot([x["wall_s"] for x in data], [x["success_rate"] for x in data], **kw)
    for ax, xl in ((axes[0], "env steps"), (axes[1], "wall clock s")):
        ax.axhline(0.9, color="grey", ls="--", lw=1)
        ax.set_xlabel(xl)
        ax.set_ylabel("success rate")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"{args.env}: fewhug, single process vs {args.actors} actors on the bus (one line per seed)")
    fig.tight_layout()
    fig.savefig(args.out / f"{args.name}.png", dpi=110)
    print((args.out / f"{args.name}.md").read_text())
    return 0


def _last_metric(run_dir: Path, key: str):
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return json.loads(lines[-1]).get(key) if lines else None


if __name__ == "__main__":
    sys.exit(main())
