"""Fault benchmark: kill -9 one role of ``fewhug run`` mid-run and check that the run still learns.

    python -m bench.faults --out bench/results/faults.json                  # every role, seeds 0 1 2
    python -m bench.faults --roles actor-0 router --seeds 0 --out /tmp/f.json

For each (role, seed): ``fewhug run --env four_rooms --actors 2`` (defaults otherwise), and at a
random moment between its first evaluation and the target (uniform over the next
``--kill-window-s`` seconds after the first evaluation row, seeded; skipped if the run reached
the target before) the role gets SIGKILL; the launcher's supervisor restarts it. Measured:

- whether the run reached ``--target`` success (``env_steps_to_target``) and its status;
- trajectories: sent (each actor incarnation's sequence numbers 0..max, from the recording),
  recorded (distinct (sender, seq) in ``OUT/mcap``), doubled in the recording, missing (gaps),
  received by the learner (distinct, ``trajectories_received``: taken in or still queued at its
  stop) and taken in (its ``episodes``);
- ``labels_used`` never decreasing over the metrics rows;
- seconds from the kill until the role is serving again (its liveliness token is back on the
  bus); for the router, until every role's token is back, and the same measured from the
  moment the restarted router's port accepts connections (the "reconnects within 2 s" figure).

Writes ``--out`` (JSON) and a plot beside it (recovery seconds per role).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from bench.gateway_load import port_open
from bench.run import machine_info
from fewhug.bus.access import read_credentials

ROLES = ("actor-0", "learner", "selector", "labeller", "recorder", "router")
TOKEN_ROLE = {"actor-0": ("actor", "actor-0"), "learner": ("learner", "learner"), "selector": ("selector", "selector"),
              "labeller": ("labeller", "synthetic-0"), "recorder": ("recorder", "recorder"), "router": (None, None)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rows(out: Path) -> list[dict]:
    path = out / "metrics.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()] if path.exists() else []


def _pids(out: Path) -> dict:
    try:
        return json.loads((out / "pids.json").read_text())
    except (OSError, ValueError):
        return {}


def recording_counts(out: Path) -> dict:
    """Trajectories in the recording by (sender, seq): distinct, doubled, and gaps per sender."""
    from fewhug.bus.codec import CodecError, TrajectoryMsg, decode
    from fewhug.replay import _payloads

    seen: Counter = Counter()
    for path in sorted((out / "mcap").glob("*.mcap")):
        for data in _payloads(path):
            try:
                msg = decode(data)
            except CodecError:
                continue
            if isinstance(msg, TrajectoryMsg):
                seen[(msg.actor_id, msg.seq)] += 1
    by_sender: dict[str, set[int]] = {}
    for sender, seq in seen:
        by_sender.setdefault(sender, set()).add(seq)
    sent = sum(max(s) + 1 for s in by_sender.values())
    return {"sent": sent, "recorded": len(seen), "doubled_in_recording": sum(n - 1 for n in seen.values()),
            "missing": sent - len(seen), "actor_incarnations": len(by_sender)}


def one_run(role: str, seed: int, runs_dir: Path, target: float, kill_window_s: float, timeout_s: float,
            extra: list[str]) -> dict:
    from fewhug.bus.keys import KeySpace
    from fewhug.bus.session import Bus, zenoh_config

    out = runs_dir / role / f"seed{seed}"
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "2", "--seed", str(seed),
           "--out", str(out), "--bus.connect", endpoint, "--bus.run-id", "faults", "--target-success", str(target),
           "--no-progress", *extra]
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("metrics.jsonl", "summary.json", "checkpoint.pt", "checkpoint.prev.pt", "selector.sqlite",
                  "pids.json"):
        (out / stale).unlink(missing_ok=True)
    for old in (out / "mcap").glob("*"):
        old.unlink()
    rng = np.random.default_rng(1000 * seed + ROLES.index(role))
    log = open(out / "bench_log.txt", "w")
    launcher = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    t0 = time.monotonic()
    result = {"role": role, "seed": seed, "killed": False}
    observer = None
    try:
        while not _rows(out) and launcher.poll() is None and time.monotonic() - t0 < timeout_s:
            time.sleep(0.2)
        kill_at = time.monotonic() + float(rng.uniform(0, kill_window_s))
        while time.monotonic() < kill_at and launcher.poll() is None:
            time.sleep(0.1)
        rows = _rows(out)
        if launcher.poll() is None and not (rows and rows[-1]["success_rate"] >= target):
            creds = read_credentials(out / "credentials.json")  # the run's bus admits only its users
            observer = Bus(KeySpace("faults"), zenoh_config("client", connect=endpoint,
                                                            user=creds.login("observer")))
            pid = _pids(out)[role]
            before = rows[-1] if rows else {}
            os.kill(pid, signal.SIGKILL)
            killed_at = time.monotonic()
            result.update(killed=True, killed_at_s=round(killed_at - t0, 1), env_steps_at_kill=before.get("env_steps"))
            want_role, want_id = TOKEN_ROLE[role]

            def tokens() -> set:
                try:
                    return {(r, i) for r, i, _ in observer.alive(timeout=0.3)}
                except Exception:  # the router is down: nothing answers
                    return set()

            if role == "router":
                while port_open(port) and time.monotonic() - killed_at < 10:
                    time.sleep(0.01)  # the old listener is gone (a connect to it can still succeed for a moment)
                while not port_open(port) and time.monotonic() - killed_at < 120:
                    time.sleep(0.01)
                back = time.monotonic()
                wanted = {("learner", "learner"), ("selector", "selector"), ("actor", "actor-0"),
                          ("actor", "actor-1"), ("labeller", "synthetic-0"), ("recorder", "recorder")}
                while not wanted <= tokens() and time.monotonic() - killed_at < 120:
                    time.sleep(0.02)
                result.update(router_back_after_s=round(back - killed_at, 2),
                              roles_back_after_router_s=round(time.monotonic() - back, 2))
            else:
                # the old token goes with the old process; serving again = a new process's token
                while _pids(out).get(role) == pid and time.monotonic() - killed_at < 120:
                    time.sleep(0.05)
                while time.monotonic() - killed_at < 120:
                    have = tokens()
                    if (want_role, want_id) in have:
                        break
                    time.sleep(0.05)
            result["serving_again_after_s"] = round(time.monotonic() - killed_at, 2)
            observer.close()
            observer = None
        launcher.wait(timeout=max(timeout_s - (time.monotonic() - t0), 1))
    except subprocess.TimeoutExpired:
        launcher.send_signal(signal.SIGTERM)
        launcher.wait(timeout=60)
        result["timed_out"] = True
    finally:
        if observer is not None:
            observer.close()
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
        log.close()
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    rows = _rows(out)
    labels = [r["labels_used"] for r in rows]
    result.update(
        exit_code=launcher.returncode, status=summary.get("status"), restarts=summary.get("restarts"),
        reached_target=summary.get("env_steps_to_target") is not None,
        env_steps_to_target=summary.get("env_steps_to_target"), labels_to_target=summary.get("labels_to_target"),
        wall_s=round(time.monotonic() - t0, 1), learner_episodes=summary.get("episodes"),
        received=summary.get("trajectories_received"),
        labels_never_decreased=labels == sorted(labels), **recording_counts(out))
    return result


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    for i, role in enumerate(ROLES):
        ys = [r["serving_again_after_s"] for r in results if r["role"] == role and r.get("serving_again_after_s")]
        ok = [r["reached_target"] for r in results if r["role"] == role and r.get("serving_again_after_s")]
        ax.scatter([i] * len(ys), ys, c=["tab:green" if o else "tab:red" for o in ok], s=40, zorder=3)
    ax.set_xticks(range(len(ROLES)), ROLES)
    ax.set_ylabel("seconds from kill -9 to serving again")
    ax.set_title("fewhug run, four rooms, 2 actors: one role killed per run (green: reached the target)")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.faults", description=__doc__.split("\n\n")[0])
    p.add_argument("--roles", nargs="+", default=list(ROLES), choices=ROLES)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--out", type=Path, default=Path("bench/results/faults.json"))
    p.add_argument("--runs-dir", type=Path, default=Path("runs/bench_faults"))
    p.add_argument("--target", type=float, default=0.9)
    p.add_argument("--kill-window-s", type=float, default=60.0, help="kill uniformly within this after the 1st eval")
    p.add_argument("--timeout-s", type=float, default=1800.0, help="per run")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="flags passed to every fewhug run")
    args = p.parse_args(argv)
    results = json.loads(args.out.read_text())["runs"] if args.out.exists() else []
    done = {(r["role"], r["seed"]) for r in results}
    load_before = os.getloadavg()
    for role in args.roles:
        for seed in args.seeds:
            if (role, seed) in done:
                continue
            r = one_run(role, seed, args.runs_dir, args.target, args.kill_window_s, args.timeout_s, args.extra)
            print(json.dumps(r), flush=True)
            results.append(r)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps({"runs": results, "machine": machine_info(),
                                            "load_avg_before": load_before, "load_avg_after": os.getloadavg(),
                                            "command": " ".join(["python -m bench.faults", *(argv or sys.argv[1:])])},
                                           indent=2) + "\n")
    plot(results, args.out.with_suffix(".png"))
    ok = all(r["reached_target"] and r["missing"] == 0 and r["doubled_in_recording"] == 0
             and r["labels_never_decreased"] for r in results)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
