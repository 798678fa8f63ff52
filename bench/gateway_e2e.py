"""Four rooms trained with labels that come only through the gateway's HTTP API.

    python -m bench.gateway_e2e --seeds 0 1 2

Each seed: ``fewhug run --gateway.enabled --gateway.synthetic-annotators N`` (no bus labeller:
the synthetic annotators join by invite, take questions from the event stream and POST answers,
like a browser). Writes ``gateway_e2e.json``, ``.md`` and ``.png`` (success vs env steps) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from bench.distributed import free_endpoint, run  # noqa: E402
from bench.run import fmt, machine_info, median_or_none  # noqa: E402


def label_stats(db: Path) -> dict:
    con = sqlite3.connect(db)
    try:
        by = dict(con.execute("SELECT annotator_id, COUNT(*) FROM answers GROUP BY annotator_id"))
        sent = con.execute("SELECT COUNT(*) FROM answers WHERE publish=1 AND sent_at IS NOT NULL").fetchone()[0]
        return {"answers_by_annotator": by, "answers_published": sent}
    finally:
        con.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.gateway_e2e", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--annotators", type=int, default=2)
    p.add_argument("--budget", type=int, default=100_000)
    p.add_argument("--out", type=Path, default=Path("bench/results"))
    p.add_argument("--runs-dir", type=Path, default=Path("runs/bench_gateway_e2e"))
    p.add_argument("--rerun", action="store_true")
    args = p.parse_args(argv)

    rows = []
    for seed in args.seeds:
        out = args.runs_dir / f"seed{seed}"
        t = time.perf_counter()
        summary = run([sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--seed", str(seed),
                       "--actors", str(args.actors), "--budget-steps", str(args.budget), "--no-progress",
                       "--bus.connect", free_endpoint(), "--gateway.enabled", "--gateway.port", "0",
                       "--gateway.synthetic-annotators", str(args.annotators), "--out", str(out)], out, args.rerun)
        rows.append({"seed": seed, "summary": summary, "labels": label_stats(out / "labels.sqlite")})
        print(f"seed {seed} ({time.perf_counter() - t:.0f}s): {fmt(summary['env_steps_to_target'])} steps, "
              f"{fmt(summary['labels_to_target'])} labels, {fmt(summary['wall_s_to_target'])} s to 0.9", flush=True)

    def med(key):
        return median_or_none([r["summary"][key] for r in rows])

    agg = {"reached": sum(r["summary"]["env_steps_to_target"] is not None for r in rows), "seeds": len(rows),
           "median_env_steps_to_target": med("env_steps_to_target"),
           "median_labels_to_target": med("labels_to_target"), "median_wall_s_to_target": med("wall_s_to_target")}
    machine = machine_info()
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "gateway_e2e.json").write_text(json.dumps(
        {"env": "four_rooms", "actors": args.actors, "annotators": args.annotators, "machine": machine,
         "aggregate": agg, "rows": rows,
         "command": " ".join(["python -m bench.gateway_e2e", *(argv if argv is not None else sys.argv[1:])])},
        indent=2))
    lines = ["# Four rooms with labels only through the gateway's HTTP API", "",
             f"Machine: {machine['cpu']}, {machine['cores']} cores. `fewhug run --actors {args.actors} "
             f"--gateway.enabled --gateway.synthetic-annotators {args.annotators}`, perfect synthetic annotators "
             "answering like a browser (invite link, event stream, POST with Idempotency-Key).", "",
             "| seed | steps to 0.9 | labels to 0.9 | wall s to 0.9 | final success | answers through HTTP | "
             "published to the bus |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        s, lab = r["summary"], r["labels"]
        lines.append(f"| {r['seed']} | {fmt(s['env_steps_to_target'])} | {fmt(s['labels_to_target'])} | "
                     f"{fmt(s['wall_s_to_target'])} | {s['final_success_rate']:.2f} | "
                     f"{sum(lab['answers_by_annotator'].values())} | {lab['answers_published']} |")
    lines += ["", f"{agg['reached']}/{agg['seeds']} seeds reached 0.9; medians: "
              f"{fmt(agg['median_env_steps_to_target'])} steps, {fmt(agg['median_labels_to_target'])} labels, "
              f"{fmt(agg['median_wall_s_to_target'])} s."]
    (args.out / "gateway_e2e.md").write_text("\n".join(lines) + "\n")

    fig, ax = plt.subplots(figsize=(6, 4))
    for r in rows:
        data = [json.loads(x) for x in (args.runs_dir / f"seed{r['seed']}" / "metrics.jsonl").read_text().splitlines()]
        ax.plot([x["env_steps"] for x in data], [x["success_rate"] for x in data], label=f"seed {r['seed']}")
    ax.axhline(0.9, color="grey", ls="--", lw=1)
    ax.set_xlabel("env steps")
    ax.set_ylabel("success rate")
    ax.set_title("four rooms, labels through the gateway's HTTP API")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(args.out / "gateway_e2e.png", dpi=110)
    print((args.out / "gateway_e2e.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
