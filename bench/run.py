"""Benchmarks: methods x envs x seeds with ``fewhug train``, then a table and plots.

    python -m bench.run --suite main --envs four_rooms --seeds 0 1 2
    python -m bench.run --suite robustness --seeds 0 1 2
    python -m bench.run --suite demos --envs four_rooms maze --seeds 0 1 2
    python -m bench.run --suite query_period --seeds 0 1 2   # Fig. 3.6 top-left: asking every 15, 100, 500 episodes
    python -m bench.run --runner run --jobs 1 --envs examples.three_rooms:ThreeRooms \
        --methods fewhug oracle uniform --name three_rooms     # your own env, through `fewhug run`

Each run is its own ``fewhug train`` process (one torch thread each, ``--jobs`` at
a time), or with ``--runner run`` its own ``fewhug run --actors K`` (a router and a process per
role: run those one at a time). Results go to ``--out``: ``<suite>.json`` (every run's summary and
learning curve plus the medians), ``<suite>.md`` (the table) and ``<suite>_<env>.png`` (learning curves).
Finished runs are reused unless ``--rerun``; the runs folder itself is not committed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from fewhug.config import BASELINES, defaults_for  # (baselines: asked for by name, --methods)

METHODS = ("fewhug", "oracle", "gcsl", "uniform")
DEMOS = {"kitchen": 50}
"""Scripted demonstrations per run in the ``demos`` suite, per env (``DEFAULT_DEMOS`` elsewhere): BC on 20
kitchen demos reached 0.7 success even with 40000 pretraining steps, on 50 it reached 1.0
(bench/results/README.md)."""
DEFAULT_DEMOS = 20


@dataclass
class Row:
    """One line of a results table: an env, a method, a labeller and any extra flags."""

    env: str
    method: str
    labeller: str = "perfect"
    flags: list[str] = field(default_factory=list)
    name: str = ""
    budget: int | None = None
    """Env steps per run; None: the env's default budget (or --budget)."""

    def __post_init__(self):
        self.name = self.name or f"{self.method}" + ("" if self.labeller == "perfect" else f"-{self.labeller}")


QUERY_PERIODS = (15, 100, 500)  # episodes between rounds of questions (paper Fig. 3.6 top-left)


def suite_rows(suite: str, envs: list[str], methods: list[str] | None,
               periods: tuple[int, ...] = QUERY_PERIODS) -> list[Row]:
    if suite == "main":
        return [Row(env, m) for env in envs for m in methods or METHODS]
    if suite == "robustness":
        return [
            Row("four_rooms", "fewhug", "noisy", ["--labeller-params.sigma", "0.5"], "fewhug-noisy-sigma0.5"),
            Row("four_rooms", "fewhug", "noisy", ["--labeller-params.sigma", "1.0"], "fewhug-noisy-sigma1.0"),
            Row("four_rooms", "fewhug", "dont_know", ["--labeller-params.dont-know-margin", "0.25"],
                "fewhug-dont-know-0.25"),
            # Expected never to reach the target: a smaller budget keeps the suite affordable.
            Row("four_rooms", "fewhug", "adversarial", [], "fewhug-adversarial", budget=30_000),
            Row("four_rooms", "fewhug", "perfect", ["--selector.freeze-after-labels", "30"], "fewhug-frozen-after-30",
                budget=60_000),
        ]
    if suite == "demos":
        # paper D.1: behaviour cloning on scripted demos alone (pretrain, evaluate at 0 env steps), beside
        # the same demos followed by each method of --methods, fewhug if none are named (BC pretraining,
        # selector warm start, then exploration)
        rows = []
        for env in envs:
            demos = ["--demos.num-demos", str(DEMOS.get(env, DEFAULT_DEMOS))]
            rows.append(Row(env, "gcsl", flags=demos, name="bc", budget=0))
            rows += [Row(env, m, flags=demos, name=f"bc+{m}") for m in methods or ["fewhug"]]
        return rows
    if suite == "query_period":
        # paper Fig. 3.6 top-left: labels to the target with a learned selector (fewhug) against the labeller's
        # pick used as it is (closest_pick: the breadcrumb; ddl: PPO's reward goal), asking every P episodes
        rows = []
        for env in envs:
            for period in periods:
                every = ["--queries.every-episodes", str(period)]
                rows += [Row(env, "fewhug", flags=every, name=f"fewhug-every{period}"),
                         Row(env, "fewhug", flags=[*every, "--selector.goal-choice", "closest_pick"],
                             name=f"closest_pick-every{period}"),
                         Row(env, "ddl", flags=every, name=f"ddl-every{period}")]
        return [r for r in rows if methods is None or r.name.split("-")[0] in methods]
    raise SystemExit(f"unknown suite {suite!r} (main, robustness, demos, query_period)")


def machine_info() -> dict:
    cpu = "unknown"
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()}


def env_folder(env: str) -> str:
    """A folder / file name for an env name (``package.module:Class`` has characters a name should not)."""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in env)


def run_dir(row: Row, seed: int, runs_dir: Path) -> Path:
    return runs_dir / env_folder(row.env) / row.name / f"seed{seed}"


def run_one(row: Row, seed: int, budget: int, runs_dir: Path, rerun: bool, extra: list[str],
            runner: list[str] = ("train",)) -> dict:
    """One ``fewhug train`` (or, with ``runner=["run", "--actors", K]``, one ``fewhug run``) to its end."""
    out = run_dir(row, seed, runs_dir)
    summary_path = out / "summary.json"
    if summary_path.exists() and not rerun:
        return {**json.loads(summary_path.read_text()), "curve": learning_curve(out)}
    cmd = [sys.executable, "-m", "fewhug.cli", *runner, "--env", row.env, "--method", row.method,
           "--seed", str(seed), "--budget-steps", str(budget), "--labeller", row.labeller,
           "--out", str(out), "--no-progress", *row.flags, *extra]
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "log.txt", "w") as log:
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT)
    if proc.returncode != 0:
        raise RuntimeError(f"run failed ({proc.returncode}): {' '.join(cmd)}; see {out / 'log.txt'}")
    return {**json.loads(summary_path.read_text()), "curve": learning_curve(out)}


def learning_curve(out: Path) -> list[list[float]]:
    """[env steps, success rate, labels used] at each evaluation of the run in ``out``: kept in the results
    JSON, so that its plots (and a merge's) need no runs folder."""
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return [[r["env_steps"], r["success_rate"], r["labels_used"]] for r in rows]


def run_budget(row: Row, cli_budget: int | None) -> int:
    """Env steps per run: the row's own budget, else ``--budget``, else the env preset's ``budget_steps``."""
    if row.budget is not None:
        return row.budget
    return cli_budget or defaults_for(row.env).budget_steps


def median_or_none(values: list) -> float | None:
    """Median over seeds; a seed that never reached the target counts as infinitely slow."""
    vals = [np.inf if v is None else v for v in values]
    m = statistics.median(vals) if vals else None
    return None if m is None or m == np.inf else float(m)


def aggregate(row: Row, runs: list[dict], budget: int) -> dict:
    dist = [r["final_distance"] for r in runs if r["final_distance"] is not None]
    stages = [r.get("final_subtask_fraction") for r in runs]  # staged envs only (blocks placed, doors open)
    return {
        "env": row.env, "method": row.method, "labeller": row.labeller, "name": row.name, "flags": row.flags,
        "budget_steps": budget, "seeds": [r["seed"] for r in runs],
        "reached": sum(r["env_steps_to_target"] is not None for r in runs),
        "median_env_steps_to_target": median_or_none([r["env_steps_to_target"] for r in runs]),
        "median_labels_to_target": median_or_none([r["labels_to_target"] for r in runs]),
        "median_wall_s_to_target": median_or_none([r["wall_s_to_target"] for r in runs]),
        "median_final_success": statistics.median(r["final_success_rate"] for r in runs),
        "median_final_subtask_fraction": (statistics.median(stages) if stages and None not in stages else None),
        "final_distance_mean": float(np.mean(dist)) if dist else None,
        "final_distance_std": float(np.std(dist)) if dist else None,
        "median_wall_s": statistics.median(r["wall_s"] for r in runs),
        "runs": runs,
    }


def fmt(v, spec="{:.0f}") -> str:
    return "never" if v is None else spec.format(v)


def markdown(suite: str, rows: list[dict], machine: dict, target: float, runner: list[str] | None = None) -> str:
    how = f"`fewhug {' '.join(runner or ['train'])}`"
    lines = [f"# Benchmark `{suite}`", "",
             f"Machine: {machine['cpu']}, {machine['cores']} cores, one torch thread per process; runs by {how}. "
             f"Target: success >= {target} (fraction of 10 greedy episodes commanding the true goal). "
             "Medians over seeds; a seed that never reached the target counts as never. "
             "Env steps are true training steps (evaluation steps are not counted).", "",
             "| env | row | seeds at target | seeds at target at the end | median env steps to target | steps per seed "
             "| median labels to target "
             "| labels per seed | final success (median) | final sub-tasks done (median) | final distance (mean ± std) "
             "| median wall s to target | median wall s | budget |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for a in rows:
        per_seed = ", ".join(fmt(r["env_steps_to_target"]) for r in a["runs"])
        labels = ", ".join(fmt(r["labels_to_target"]) for r in a["runs"])
        stages = "-" if a.get("median_final_subtask_fraction") is None else f"{a['median_final_subtask_fraction']:.2f}"
        dist = ("n/a" if a["final_distance_mean"] is None
                else f"{a['final_distance_mean']:.3f} ± {a['final_distance_std']:.3f}")
        # "at target" counts a seed once any evaluation reached it; "at the end" only if its last one still does
        held = sum(r["final_success_rate"] >= target for r in a["runs"])
        lines.append(f"| {a['env']} | {a['name']} | {a['reached']}/{len(a['runs'])} | {held}/{len(a['runs'])} | "
                     f"{fmt(a['median_env_steps_to_target'])} | {per_seed} | {fmt(a['median_labels_to_target'])} | "
                     f"{labels} | {a['median_final_success']:.2f} | {stages} | {dist} | "
                     f"{fmt(a['median_wall_s_to_target'])} | "
                     f"{a['median_wall_s']:.0f} | {a['budget_steps']} |")
    means = [r["load_1m_mean"] for a in rows for r in a["runs"] if r.get("load_1m_mean") is not None]
    if means:
        runs = sum(len(a["runs"]) for a in rows)
        lines += ["", f"Load beside the runs (the 1-minute load average at each evaluation, averaged per run): "
                      f"{min(means):.1f}-{max(means):.1f} over {len(means)} of {runs} runs."]
    return "\n".join(lines) + "\n"


def plot_curves(rows: list[dict], runs_dir: Path | None, path: Path, env: str, target: float) -> None:
    """Success against env steps and labels, one line per seed: each run's ``curve`` (results written before
    runs kept theirs: read from ``runs_dir`` where it still holds the run; a run found in neither is left out)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, a in enumerate(r for r in rows if r["env"] == env):
        for j, run in enumerate(a["runs"]):
            curve = run.get("curve")
            folder = None if runs_dir is None else runs_dir / env_folder(env) / a["name"] / f"seed{run['seed']}"
            if curve is None and folder is not None and (folder / "metrics.jsonl").exists():
                curve = learning_curve(folder)
            if not curve:
                continue
            steps, success, labels = zip(*curve)
            kw = {"color": colors[k % len(colors)], "alpha": 0.8, "lw": 1.2, "label": a["name"] if j == 0 else None}
            axes[0].plot(steps, success, **kw)
            if a["method"] == "fewhug":
                axes[1].plot(labels, success, **kw)
    for ax, xl in ((axes[0], "env steps"), (axes[1], "labels used (fewhug rows)")):
        ax.axhline(target, color="grey", ls="--", lw=1)
        ax.set_xlabel(xl)
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=7)
    fig.suptitle(f"{env}: success vs env steps and labels, one line per seed")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_query_periods(rows: list[dict], path: Path, env: str) -> None:
    """Paper Fig. 3.6 top-left: labels to the target against the query period, one marker per seed (a seed
    that never got there: a cross at the labels it used), the median as a bar, per goal choice."""
    fig, ax = plt.subplots(figsize=(7, 4))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    kinds = sorted({r["name"].split("-every")[0] for r in rows if r["env"] == env})
    periods = sorted({int(r["name"].split("-every")[1]) for r in rows if r["env"] == env})  # the ones run
    for k, kind in enumerate(kinds):
        for p, period in enumerate(periods):
            row = next((r for r in rows if r["env"] == env and r["name"] == f"{kind}-every{period}"), None)
            if row is None:
                continue
            x = p + (k - (len(kinds) - 1) / 2) * 0.25
            hits = [r["labels_to_target"] for r in row["runs"] if r["labels_to_target"] is not None]
            misses = [r["labels_used"] for r in row["runs"] if r["labels_to_target"] is None]
            if row["median_labels_to_target"] is not None:
                ax.bar(x, row["median_labels_to_target"], width=0.22, color=colors[k], alpha=0.35)
            ax.scatter([x] * len(hits), hits, color=colors[k], s=18, zorder=3, label=kind)
            ax.scatter([x] * len(misses), misses, color=colors[k], marker="x", s=30, zorder=3)
            ax.text(x, 2, f"{row['reached']}/{len(row['runs'])}", ha="center", fontsize=7)
    ax.set_xticks(range(len(periods)), [f"every {p} episodes" for p in periods])
    ax.set_ylabel("labels to success >= 0.9 (x: never; labels used)")
    handles, labels = ax.get_legend_handles_labels()
    first = dict(zip(labels[::-1], handles[::-1]))  # one entry per goal choice
    ax.legend(list(first.values()), list(first.keys()), fontsize=8)
    ax.set_title(f"{env}: labels to 0.9 by query period (n/N: seeds at 0.9)")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_results(out: Path, name: str, payload: dict) -> None:
    """A results JSON, its markdown table and, for query_period, the labels plot per env; prints the table."""
    suite, rows = payload["suite"], payload["rows"]
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(payload, indent=2))
    (out / f"{name}.md").write_text(markdown(suite, rows, payload["machine"], 0.9, payload["runner"]))
    if suite == "query_period":
        for env in sorted({r["env"] for r in rows}):
            plot_query_periods(rows, out / f"{name}_{env_folder(env)}_labels.png", env)
    print((out / f"{name}.md").read_text())


def extra_flags(command: str) -> str:
    """What a results JSON's command passed to every run with ``--extra`` ('' for none)."""
    return command.split("--extra", 1)[1].strip() if "--extra" in command else ""


def merge(paths: list[Path], out: Path, name: str, argv: list[str] | None) -> int:
    """Rows of the same (env, name) in several results JSONs, their runs pooled and aggregated again (a seed
    that appears twice is an error); the table, the learning curves of the runs whose JSONs keep them, and,
    for query_period, the labels plot."""
    parts = [json.loads(p.read_text()) for p in paths]
    suites = {d["suite"] for d in parts}
    if len(suites) != 1:
        raise SystemExit(f"--merge: the JSONs are of different suites {sorted(suites)}")
    extras = {extra_flags(d.get("command", "")) for d in parts}
    if len(extras) != 1:  # seeds of one configuration only
        raise SystemExit(f"--merge: the JSONs' runs had different --extra flags {sorted(extras)}")
    pooled: dict[tuple[str, str], tuple[dict, list[dict]]] = {}
    for d in parts:
        for r in d["rows"]:
            _, runs = pooled.setdefault((r["env"], r["name"]), (r, []))
            if {x["seed"] for x in runs} & {x["seed"] for x in r["runs"]}:
                raise SystemExit(f"--merge: {r['env']} {r['name']} has a seed twice")
            runs.extend(r["runs"])
    rows = [aggregate(Row(r["env"], r["method"], r["labeller"], r["flags"], r["name"]),
                      sorted(runs, key=lambda x: x["seed"]), r["budget_steps"]) for r, runs in pooled.values()]
    for env in sorted({r["env"] for r in rows if any(run.get("curve") for run in r["runs"])}):
        plot_curves(rows, None, out / f"{name}_{env_folder(env)}.png", env, 0.9)
    write_results(out, name, {
        "suite": suites.pop(), "runner": parts[0].get("runner"), "machine": parts[0]["machine"], "target_success": 0.9,
        "rows": rows, "merged_from": [str(p) for p in paths], "merged_commands": [d.get("command", "") for d in parts],
        "load_average_at_run_ends": [x for d in parts for x in d.get("load_average_at_run_ends", [])],
        "command": " ".join(["python -m bench.run", *(argv if argv is not None else sys.argv[1:])])})
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.run", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="main", choices=["main", "robustness", "demos", "query_period"])
    parser.add_argument("--envs", nargs="+", default=["four_rooms"])
    parser.add_argument("--methods", nargs="+", default=None, choices=METHODS + BASELINES + ("closest_pick",),
                        help="main suite: the rows (default: all); demos suite: the bc+ rows (default: fewhug); "
                             "query_period suite: some of fewhug, closest_pick, ddl (default: all three)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--query-periods", nargs="+", type=int, default=list(QUERY_PERIODS),
                        help="query_period suite: the periods run, in episodes (default: the paper's 15 100 500)")
    parser.add_argument("--budget", type=int, default=None,
                        help="env steps per run (default: the env preset's budget_steps)")
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel (one core each)")
    parser.add_argument("--runner", default="train", choices=["train", "run"],
                        help="train: `fewhug train` (one process); run: `fewhug run --actors K` (distributed)")
    parser.add_argument("--actors", type=int, default=2, help="actor processes per run with --runner run")
    parser.add_argument("--out", type=Path, default=Path("bench/results"))
    parser.add_argument("--runs-dir", type=Path, default=Path("runs/bench"))
    parser.add_argument("--rerun", action="store_true", help="ignore finished runs in --runs-dir")
    parser.add_argument("--only-finished", action="store_true",
                        help="start nothing: table the finished runs of --runs-dir (rows with none are left out)")
    parser.add_argument("--name", default=None, help="results file name (default: the suite's name)")
    parser.add_argument("--render", nargs="+", type=Path, metavar="JSON",
                        help="only rewrite each results JSON's markdown table (after a table format change)")
    parser.add_argument("--merge", nargs="+", type=Path, metavar="JSON",
                        help="one table over the seeds of several results JSONs of one suite (rows matched by env "
                             "and name; --name names it), e.g. a seed run later beside the first ones")
    parser.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="flags passed to every run")
    args = parser.parse_args(argv)
    if args.render:
        for path in args.render:
            d = json.loads(path.read_text())
            path.with_suffix(".md").write_text(markdown(d["suite"], d["rows"], d["machine"], d["target_success"],
                                                           d.get("runner")))
        return 0

    if args.merge:
        return merge(args.merge, args.out, args.name or "merged", argv)

    rows = suite_rows(args.suite, args.envs, args.methods, tuple(args.query_periods))

    budgets = [run_budget(row, args.budget) for row in rows]  # once per row: it builds the env's config
    jobs = [(row, budget, seed) for row, budget in zip(rows, budgets) for seed in args.seeds]
    if args.only_finished:
        jobs = [j for j in jobs if (run_dir(j[0], j[2], args.runs_dir) / "summary.json").exists()]
        kept = [(r, b) for r, b in zip(rows, budgets) if any(j[0] is r for j in jobs)]
        rows, budgets = [r for r, _ in kept], [b for _, b in kept]
    runner = ["train"] if args.runner == "train" else ["run", "--actors", str(args.actors)]
    t0 = time.perf_counter()
    done = 0
    loads: list[float] = []  # the 1-minute load average as each run ended

    def task(job):
        nonlocal done
        row, budget, seed = job
        result = run_one(row, seed, budget, args.runs_dir, args.rerun, args.extra, runner)
        done += 1
        hit = result["env_steps_to_target"]
        # the load as the run ended, from its own summary: a run tabled later (--only-finished, a rerun of
        # the command) keeps the load it ran beside; runs from before summaries kept it: the load now
        load = result["load_1m_at_end"] if "load_1m_at_end" in result else os.getloadavg()[0]
        loads.append(load)
        print(f"[{done}/{len(jobs)} {time.perf_counter() - t0:6.0f}s] {row.env} {row.name} seed {seed}: "
              f"success {result['final_success_rate']:.2f}, steps to target {fmt(hit)}, "
              f"labels to target {fmt(result['labels_to_target'])} ({result['labels_used']} used), "
              f"{result['wall_s']:.0f}s, load {load:.1f}", flush=True)
        return result

    with ThreadPoolExecutor(args.jobs) as pool:
        results = list(pool.map(task, jobs))

    by_row = [aggregate(row, [r for (rw, _, _), r in zip(jobs, results) if rw is row], budget)
              for row, budget in zip(rows, budgets)]
    machine = machine_info()
    args.out.mkdir(parents=True, exist_ok=True)
    payload = {"suite": args.suite, "runner": runner, "machine": machine, "target_success": 0.9, "rows": by_row,
               "load_average_at_run_ends": [round(x, 2) for x in loads],
               "command": " ".join(["python -m bench.run", *(argv if argv is not None else sys.argv[1:])]),
               "total_wall_s": round(time.perf_counter() - t0, 1)}
    name = args.name or args.suite
    for env in sorted({r.env for r in rows}):
        plot_curves(by_row, args.runs_dir, args.out / f"{name}_{env_folder(env)}.png", env, 0.9)
    write_results(args.out, name, payload)
    return 0


if __name__ == "__main__":
    sys.exit(main())
