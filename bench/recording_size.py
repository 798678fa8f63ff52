"""How big a recording gets: ``fewhug run`` at its defaults for a while, then the MCAP size per stream.

    python -m bench.recording_size --minutes 5 --out bench/results/recording_size.json

Runs ``fewhug run --env four_rooms --actors 2`` (every other option at its default, so weights are
recorded every 10 s and the JSON views are on), stops it with SIGINT after ``--minutes``, and reads
the recording: bytes on disk (chunked, zstd) and message bytes per channel, per hour of wall clock
and per thousand env steps (the second does not depend on how fast this machine is).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

from mcap.reader import make_reader

from bench.run import machine_info


def measure(out: Path, minutes: float, extra: list[str]) -> dict:
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "2", "--budget-steps",
           "10000000", "--out", str(out), "--no-progress", *extra]
    load_before = os.getloadavg()
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(out.parent / "recording_size.log", "w"))
    try:
        while time.monotonic() - t0 < minutes * 60 and proc.poll() is None:
            time.sleep(1)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120)
    wall = time.monotonic() - t0
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines() if x.strip()]
    env_steps = rows[-1]["env_steps"] if rows else 0
    files = sorted((out / "mcap").glob("*.mcap"))
    on_disk = sum(p.stat().st_size for p in files)
    by_channel: Counter = Counter()
    counts: Counter = Counter()
    for path in files:
        with open(path, "rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages():
                topic = channel.topic.split("/", 2)[2]  # without fewhug/<run>/
                by_channel[topic] += len(message.data)
                counts[topic] += 1
    per_hour = 3600 / wall
    return {
        "command": " ".join(cmd), "wall_s": round(wall, 1), "env_steps": env_steps,
        "files": len(files), "mb_on_disk": round(on_disk / 1e6, 2),
        "mb_on_disk_per_hour": round(on_disk / 1e6 * per_hour, 1),
        "mb_on_disk_per_1k_env_steps": round(on_disk / 1e6 / max(env_steps, 1) * 1000, 3),
        "message_mb_per_hour_by_channel": {k: round(v / 1e6 * per_hour, 2) for k, v in by_channel.most_common()},
        "messages_by_channel": dict(counts.most_common()),
        "load_avg_before": load_before, "load_avg_after": os.getloadavg(), "machine": machine_info(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.recording_size", description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=5.0)
    p.add_argument("--out", type=Path, default=Path("bench/results/recording_size.json"))
    p.add_argument("--runs-dir", type=Path, default=Path("runs/bench_recording_size"))
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="flags passed to fewhug run")
    args = p.parse_args(argv)
    args.runs_dir.mkdir(parents=True, exist_ok=True)
    result = measure(args.runs_dir / "run", args.minutes, args.extra)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"# Recording size at defaults ({result['wall_s']:.0f} s, {result['env_steps']} env steps)", "",
             f"- on disk: {result['mb_on_disk']} MB, **{result['mb_on_disk_per_hour']} MB per hour**, "
             f"{result['mb_on_disk_per_1k_env_steps']} MB per 1000 env steps", "",
             "| channel | messages | message MB per hour (before compression) |", "|---|---|---|"]
    lines += [f"| {k} | {result['messages_by_channel'][k]} | {v} |"
              for k, v in result["message_mb_per_hour_by_channel"].items()]
    lines += ["", f"Machine: {result['machine']}; load average before {result['load_avg_before']}, "
                  f"after {result['load_avg_after']}.", ""]
    args.out.with_suffix(".md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
