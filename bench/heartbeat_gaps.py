"""How long a healthy role's main loop goes between heartbeats: the evidence for ``bus.watchdog_s``.

    python -m bench.heartbeat_gaps --envs four_rooms_image block_stacking --seconds 300

Starts one ``fewhug run`` per env at once (2 actors each, every other option at its default, an open-ended
budget), so the runs load the machine together, stops each with SIGINT after ``--seconds``, and reads the
longest gap between two heartbeats of every role that the launcher measured (``longest_heartbeat_gap_s`` in
``summary.json``, from the heartbeat files' times, polled every 0.1 s; beats are written at most once a second,
so a loop beating all the time reads ~1 s). Writes ``--out`` (JSON) with the machine and its load.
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

from bench.run import machine_info
from fewhug.atomic import write_json


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["four_rooms_image", "block_stacking"])
    p.add_argument("--seconds", type=float, default=300.0, help="each run's time, start to SIGINT")
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("bench/results/heartbeat_gaps.json"))
    p.add_argument("--runs-dir", type=Path, default=Path("/tmp/fewhug_bench_heartbeat"))
    args = p.parse_args()

    runs, failures = {}, []
    args.runs_dir.mkdir(parents=True, exist_ok=True)
    for env in args.envs:
        out = args.runs_dir / env
        cmd = [sys.executable, "-m", "fewhug.cli", "run", "--env", env, "--actors", str(args.actors),
               "--budget-steps", "100000000", "--out", str(out), "--no-progress"]
        with open(args.runs_dir / f"{env}.stderr", "w") as err:
            runs[env] = (subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err), out)
    start, loads = time.monotonic(), []
    while time.monotonic() - start < args.seconds:
        loads.append(os.getloadavg()[0])
        time.sleep(5.0)
    for proc, _ in runs.values():
        proc.send_signal(signal.SIGINT)
    result = {}
    for env, (proc, out) in runs.items():
        proc.wait()
        try:
            summary = json.loads((out / "summary.json").read_text())
        except (OSError, ValueError) as e:
            failures.append(f"{env}: no summary ({e})")
            continue
        restarts = summary.get("restarts") or {}
        if restarts:
            failures.append(f"{env}: restarts {restarts} (a healthy run restarts nothing)")
        result[env] = {"longest_heartbeat_gap_s": summary.get("longest_heartbeat_gap_s"),
                       "env_steps": summary.get("env_steps"), "status": summary.get("status"), "restarts": restarts}
    gaps = [g for r in result.values() for g in (r["longest_heartbeat_gap_s"] or {}).values()]
    report = {"command": " ".join(["python -m bench.heartbeat_gaps", *sys.argv[1:]]), "runs": result,
              "longest_gap_s": max(gaps) if gaps else None, "failures": failures,
              "load_1m": {"mean": round(sum(loads) / len(loads), 2), "max": round(max(loads), 2)} if loads else None,
              "machine": machine_info(), "when": time.strftime("%Y-%m-%d %H:%M:%S")}
    write_json(args.out, report)
    print(json.dumps({"longest_gap_s": report["longest_gap_s"], "failures": failures, "load_1m": report["load_1m"]}))


if __name__ == "__main__":
    main()
