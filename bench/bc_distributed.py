"""Behaviour cloning in both runners: ``fewhug run`` must clone the demos as ``fewhug train`` does.

    python -m bench.bc_distributed --env block_stacking --demos 20 --seeds 0 1 2 \\
        --out bench/results/bc_distributed.json

For each seed, ``fewhug train`` and then ``fewhug run --actors 1``, both with ``--demos.num-demos N
--budget-steps 0`` (behaviour cloning alone, evaluated at 0 env steps). Writes the JSON (per seed: both
success rates, their difference, demo env steps) and a Markdown table beside it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bench.distributed import free_endpoint, run
from bench.run import machine_info


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bc_distributed", description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="block_stacking")
    p.add_argument("--demos", type=int, default=20)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--out", type=Path, default=Path("bench/results/bc_distributed.json"))
    p.add_argument("--runs-dir", type=Path, default=Path("runs/bench_bc_distributed"))
    args = p.parse_args(argv)
    flags = ["--env", args.env, "--demos.num-demos", str(args.demos), "--budget-steps", "0", "--no-progress"]
    rows = []
    for seed in args.seeds:
        base = args.runs_dir / args.env / f"seed{seed}"
        single = run([sys.executable, "-m", "fewhug.cli", "train", *flags, "--seed", str(seed),
                      "--out", str(base / "train")], base / "train", rerun=True)
        dist = run([sys.executable, "-m", "fewhug.cli", "run", *flags, "--seed", str(seed), "--actors", "1",
                    "--bus.connect", free_endpoint(), "--out", str(base / "run")], base / "run", rerun=True)
        rows.append({"seed": seed, "train_success": single["final_success_rate"],
                     "run_success": dist["final_success_rate"],
                     "difference": round(abs(single["final_success_rate"] - dist["final_success_rate"]), 4),
                     "demo_env_steps": [single.get("demo_env_steps"), dist.get("demo_env_steps")],
                     "run_status": dist.get("status")})
        print(json.dumps(rows[-1]), flush=True)
    command = " ".join(["python -m bench.bc_distributed", *(argv or sys.argv[1:])])
    result = {"env": args.env, "demos": args.demos, "rows": rows, "max_difference": max(r["difference"] for r in rows),
              "machine": machine_info(), "command": command}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"# Behaviour cloning, {args.env}, {args.demos} demos: fewhug train vs fewhug run (0 env steps)", "",
             "| seed | train success | run success | difference |", "|---|---|---|---|"]
    lines += [f"| {r['seed']} | {r['train_success']:.2f} | {r['run_success']:.2f} | {r['difference']:.2f} |"
              for r in rows]
    args.out.with_suffix(".md").write_text("\n".join(lines) + f"\n\n`{result['command']}`\n")
    return 0 if result["max_difference"] <= 0.1 else 1


if __name__ == "__main__":
    sys.exit(main())
