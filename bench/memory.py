"""How much memory a ``fewhug run`` holds: resident memory per role at steady state, and the total.

    python -m bench.memory --label before --seconds 150

Starts ``fewhug run --env four_rooms --actors 2 --seed 0`` (every other option at its default; a large
budget and ``--full-budget`` so it trains until this script stops it with SIGINT after ``--seconds``),
waits until every role has been up ``--settle`` seconds, then samples every process of the run (the
launcher and all its descendants, found in /proc) every ``--interval`` seconds: RSS (VmRSS) and PSS
(smaps_rollup; pages shared between processes, such as a library's code, counted once across them, so
the PSS sum is the honest total). Each role's figure is its median over the samples; the total is the
sum of those medians. It also notes which processes have torch's library mapped. The result is merged
into ``--out`` under ``--label`` (so "before" and "after" sit side by side), with the commit and machine.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

from bench.run import machine_info

ROLES_AT_DEFAULTS = {"launcher", "router", "recorder", "learner", "selector", "labeller", "actor-0", "actor-1"}


def children_of() -> dict[int, list[int]]:
    """Every process's children, from /proc/<pid>/stat (field 4 is the parent)."""
    tree: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])  # after the command name, which may hold spaces
        tree.setdefault(ppid, []).append(int(entry))
    return tree


def descendants(pid: int) -> list[int]:
    tree, found, todo = children_of(), [], [pid]
    while todo:
        p = todo.pop()
        found.append(p)
        todo.extend(tree.get(p, []))
    return found


def memory_of(pid: int) -> dict | None:
    """RSS and PSS in MB, and whether torch's shared library is mapped; None if the process is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        rss_kb = int(next(x for x in status.splitlines() if x.startswith("VmRSS:")).split()[1])
        pss_kb = None
        try:
            rollup = Path(f"/proc/{pid}/smaps_rollup").read_text()
            pss_kb = int(next(x for x in rollup.splitlines() if x.startswith("Pss:")).split()[1])
        except (OSError, StopIteration):
            pass
        torch = "libtorch" in Path(f"/proc/{pid}/maps").read_text()
    except (OSError, StopIteration):
        return None
    return {"rss_mb": rss_kb / 1024, "pss_mb": None if pss_kb is None else pss_kb / 1024, "torch": torch}


def role_names(launcher_pid: int, out: Path) -> dict[int, str]:
    """pid -> role, from the launcher's pids.json (a process not in it: its command line)."""
    names = {launcher_pid: "launcher"}
    try:
        names.update({pid: name for name, pid in json.loads((out / "pids.json").read_text()).items()})
    except (OSError, ValueError):
        pass
    return names


def sample(launcher_pid: int, out: Path) -> dict[str, dict]:
    names, got = role_names(launcher_pid, out), {}
    for pid in descendants(launcher_pid):
        mem = memory_of(pid)
        if mem is None:
            continue
        if pid not in names:  # a grandchild (torchrun's worker) or a helper
            try:
                names[pid] = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:80].strip()
            except OSError:
                continue
        got[names[pid]] = {"pid": pid, **mem}
    return got


def git_commit() -> str:
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], capture_output=True, text=True, check=False).stdout.strip()

    dirty = git("status", "--porcelain", "--untracked-files=no")
    return git("rev-parse", "--short", "HEAD") + (" (+ uncommitted changes in the tree)" if dirty else "")


def summarise(samples: list[dict[str, dict]]) -> dict:
    roles = sorted({name for s in samples for name in s})
    per_role = {}
    for name in roles:
        rows = [s[name] for s in samples if name in s]
        pss = [r["pss_mb"] for r in rows if r["pss_mb"] is not None]
        per_role[name] = {"rss_mb": round(statistics.median(r["rss_mb"] for r in rows), 1),
                          "pss_mb": round(statistics.median(pss), 1) if pss else None,
                          "rss_mb_max": round(max(r["rss_mb"] for r in rows), 1),
                          "torch_loaded": any(r["torch"] for r in rows), "samples": len(rows)}
    totals = {"rss_mb": round(sum(r["rss_mb"] for r in per_role.values()), 1),
              "pss_mb": round(sum(r["pss_mb"] or 0.0 for r in per_role.values()), 1),
              "rss_mb_max_sample": round(max(sum(r["rss_mb"] for r in s.values()) for s in samples), 1),
              "processes": len(per_role)}
    return {"per_process": per_role, "total": totals}


def measure(out: Path, seconds: float, settle: float, interval: float, extra: list[str]) -> dict:
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "2", "--seed", "0",
           "--budget-steps", "10000000", "--full-budget", "--out", str(out), "--no-progress", *extra]
    out.mkdir(parents=True, exist_ok=True)
    t0, samples, all_up_at = time.monotonic(), [], None
    with open(out.parent / f"{out.name}.log", "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    try:
        while time.monotonic() - t0 < seconds and proc.poll() is None:
            now = sample(proc.pid, out)
            if all_up_at is None and ROLES_AT_DEFAULTS <= set(now):
                all_up_at = time.monotonic()
            if all_up_at is not None and time.monotonic() - all_up_at >= settle:
                samples.append(now)
            time.sleep(interval)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120)
    if not samples:
        raise SystemExit(f"no steady-state sample: the roles were never all up for {settle:.0f} s "
                         f"(see {out.parent / (out.name + '.log')})")
    try:  # the launcher writes the learner's summary when stopped
        env_steps = json.loads((out / "summary.json").read_text()).get("env_steps")
    except (OSError, ValueError):
        env_steps = None
    return {"command": " ".join(cmd[1:]), "commit": git_commit(), "wall_s": round(time.monotonic() - t0, 1),
            "sampled_from_s": round(all_up_at + settle - t0, 1) if all_up_at else None,
            "env_steps_at_end": env_steps, "load_avg_at_end": os.getloadavg(), **summarise(samples),
            "machine": machine_info(), "when": time.strftime("%Y-%m-%d %H:%M:%S")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.memory", description=__doc__.split("\n\n")[0])
    p.add_argument("--label", required=True, help="the name this measurement is kept under (before, after)")
    p.add_argument("--seconds", type=float, default=150.0, help="how long the run goes, start to SIGINT")
    p.add_argument("--settle", type=float, default=45.0, help="seconds after every role is up before sampling")
    p.add_argument("--interval", type=float, default=3.0)
    p.add_argument("--out", type=Path, default=Path("bench/results/memory.json"))
    p.add_argument("--runs-dir", type=Path, default=Path("/tmp/fewhug_bench_memory"))
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="flags passed to fewhug run")
    args = p.parse_args(argv)
    result = measure(args.runs_dir / args.label, args.seconds, args.settle, args.interval, args.extra)
    kept = json.loads(args.out.read_text()) if args.out.exists() else {}
    kept[args.label] = result
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(kept, indent=2) + "\n")
    print(f"{args.label} at {result['commit']}: total RSS {result['total']['rss_mb']:.0f} MB, "
          f"PSS {result['total']['pss_mb']:.0f} MB in {result['total']['processes']} processes")
    for name, row in result["per_process"].items():
        print(f"  {name:10s} RSS {row['rss_mb']:6.0f} MB  PSS {row['pss_mb'] or 0:6.0f} MB"
              f"{'  torch' if row['torch_loaded'] else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
