"""Robot time: does a run on hardware-like envs keep its control rate while the learner trains, and learn?

    python -m bench.robot_time --seeds 0 --out bench/results/robot_time.json

``fewhug run --env four_rooms --actors 2 --robot.simulate-step-s 0.05`` (every env step returns at the
next tick of a 20 Hz clock, as a robot's driver does; everything else at its defaults) until the run
reaches its target success or ``--timeout-s``. Every 5 s the actors' own reports are read off the bus
(achieved steps/s within episodes, late steps): the control rate while the learner trains, against the
20 Hz target.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.run import machine_info


def one_run(seed: int, runs_dir: Path, step_s: float, timeout_s: float, extra: list[str]) -> dict:
    from fewhug.bus.access import read_credentials
    from fewhug.bus.keys import KeySpace
    from fewhug.bus.session import Bus, zenoh_config

    out = runs_dir / f"seed{seed}"
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "2", "--seed", str(seed),
           "--out", str(out), "--no-progress", "--bus.run-id", f"robot{seed}", "--robot.simulate-step-s", str(step_s),
           *extra]
    load_before = os.getloadavg()
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(runs_dir / f"seed{seed}.log", "w"))
    samples: list[dict] = []
    bus = None
    try:
        while proc.poll() is None and time.monotonic() - t0 < timeout_s:
            time.sleep(5)
            if bus is None and (out / "credentials.json").exists() and (out / "run_config.json").exists():
                connect = json.loads((out / "run_config.json").read_text())["bus"]["connect"]
                creds = read_credentials(out / "credentials.json")
                bus = Bus(KeySpace(f"robot{seed}"), zenoh_config("client", connect=connect, connect_timeout_s=10,
                                                                 user=creds.login("observer")))
            if bus is not None:
                for s in bus.query_all(bus.keys.all_actor_states, timeout=1.0):
                    samples.append({"t": round(time.monotonic() - t0, 1), **s.__dict__})
    finally:
        if bus is not None:
            bus.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=120)
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    rates = [s["control_hz"] for s in samples if s["control_hz"] > 0 and s["state"] == "running"]
    target = 1.0 / step_s
    return {
        "seed": seed, "command": " ".join(cmd), "status": summary.get("status"),
        "env_steps": summary.get("env_steps"), "env_steps_to_target": summary.get("env_steps_to_target"),
        "labels_to_target": summary.get("labels_to_target"), "final_success_rate": summary.get("final_success_rate"),
        "wall_s": round(time.monotonic() - t0, 1), "target_hz": target, "rate_samples": len(rates),
        "control_hz_median": round(float(np.median(rates)), 2) if rates else None,
        "control_hz_min": round(float(np.min(rates)), 2) if rates else None,
        "within_5_percent": float(np.mean([abs(r - target) <= 0.05 * target for r in rates])) if rates else None,
        "late_steps": {s["actor_id"]: s["late_steps"] for s in samples},
        "load_avg_before": load_before, "load_avg_after": os.getloadavg(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.robot_time", description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--step-s", type=float, default=0.05)
    p.add_argument("--timeout-s", type=float, default=3600.0)
    p.add_argument("--out", type=Path, default=Path("bench/results/robot_time.json"))
    p.add_argument("--runs-dir", type=Path, default=Path("runs/bench_robot_time"))
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="flags passed to fewhug run")
    args = p.parse_args(argv)
    args.runs_dir.mkdir(parents=True, exist_ok=True)
    results = json.loads(args.out.read_text())["runs"] if args.out.exists() else []
    for seed in args.seeds:
        if any(r["seed"] == seed for r in results):
            continue
        r = one_run(seed, args.runs_dir, args.step_s, args.timeout_s, args.extra)
        print(json.dumps(r), flush=True)
        results.append(r)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"runs": results, "machine": machine_info()}, indent=2) + "\n")
    lines = ["# Robot time: four rooms, 2 actors, every step on a 20 Hz clock", "",
             "| seed | status | env steps to 0.9 | labels to 0.9 | wall s | steps/s median (min) "
             "| samples within 5 % |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['seed']} | {r['status']} | {r['env_steps_to_target']} | {r['labels_to_target']} | {r['wall_s']} | "
              f"{r['control_hz_median']} ({r['control_hz_min']}) of {r['target_hz']:.0f} | {r['within_5_percent']} |"
              for r in results]
    lines += ["", f"Machine: {machine_info()}.", ""]
    args.out.with_suffix(".md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
