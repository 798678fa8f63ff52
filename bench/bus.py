"""The bus's costs, measured with FewHug's own router, codec and services (issue 3's benchmark).

    python -m bench.bus --out bench/results/bus.json          # all sections, ~15 minutes
    python -m bench.bus --sections breadcrumb weights --out /tmp/bus.json

Sections (each process has one torch thread; the router is ``fewhug router`` on a free loopback port):

- ``trajectory``: an actor's episodes in four rooms with the policy (``ExplorationActor``, as the actor
  service steps them) against publishing each trajectory on the bus (``trajectory_to_msg``, encode,
  the reliable publisher the actors use, a live subscriber): publish time as a percent of episode time.
  The episodes' own rate is the one actor's rate with no learner running.
- ``breadcrumb``: a real selector service (``fewhug selector serve``) fed 200 recorded-like trajectories;
  round trips of ``BreadcrumbRequest`` from a client, p50 / p99, at the default candidates (the recent
  tail, 400 states here) and at 1000 (``--selector.candidates all``).
- ``weights``: ``PolicyWeights`` of the 256-256 and the paper's 400-600-600-300 net, one every 50 ms,
  to 1, 2 and 4 subscriber processes that decode each (as an actor does): latency from before encoding
  to after decoding, p50 / p99 over every (message, subscriber), after 5 warm-up messages (a new
  subscriber's first two take 20-60 ms).
- breadcrumbs and weights are measured on the code as it is: f is remembered per served version and
  arrays travel as views of one blob (``fewhug.bus.codec``).
- ``env_steps``: ``fewhug run --actors K --bus.envs-per-actor E`` for ``--run-s`` seconds each, held and
  decoupled collection (with and without the ratio floor, with the learner at niceness 0 and 10), and
  ``fewhug train`` beside it: env steps/s and the learner's gradient samples/s between the first and the
  last evaluation row (startup excluded); ``--cases`` picks some (``ENV_STEP_CASES``). Right before each
  ``fewhug run`` case the actor-alone rate is measured again (150 episodes, as ``trajectory``): this VM's
  speed drifts by a third within minutes, so each row's ratio is against its own neighbour in time.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.distributed import free_endpoint

ENV = "four_rooms"
RUN_ID = "benchbus"
NETS = {"256-256": ["256", "256"], "400-600-600-300": ["400", "600", "600", "300"]}


def pct(values, q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def summary_ms(seconds: list[float]) -> dict:
    ms = [1000 * s for s in seconds]
    return {"n": len(ms), "p50_ms": round(pct(ms, 50), 3), "p99_ms": round(pct(ms, 99), 3),
            "max_ms": round(max(ms), 3)}


def config(endpoint: str, *flags: str):
    from fewhug.cli import parse_train_args

    return parse_train_args(["--env", ENV, "--bus.connect", endpoint, "--bus.run-id", RUN_ID, *flags])


class Processes:
    """Child processes that are stopped (SIGINT, then SIGKILL) however the benchmark ends."""

    def __init__(self):
        self.procs: list[subprocess.Popen] = []

    def start(self, args: list[str], log: Path | None = None, **kw) -> subprocess.Popen:
        out = open(log, "w") if log is not None else subprocess.DEVNULL
        p = subprocess.Popen([sys.executable, *args], stdout=kw.pop("stdout", out), stderr=subprocess.STDOUT,
                             env=dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1"), **kw)
        self.procs.append(p)
        return p

    def stop(self, p: subprocess.Popen, grace_s: float = 30.0) -> None:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            try:
                p.wait(grace_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def close(self) -> None:
        for p in reversed(self.procs):
            self.stop(p)


def start_router(procs: Processes, endpoint: str, tmp: Path):
    from fewhug.bus.session import bus_from_config

    procs.start(["-m", "fewhug.cli", "router", "--listen", endpoint, "--bus.connect", endpoint,
                 "--bus.run-id", RUN_ID], tmp / "router.log")
    bus = bus_from_config(config(endpoint).bus)  # waits until the router answers
    return bus


def random_walks(n: int, rng: np.random.Generator):
    """Four-rooms trajectories of a random walk from the start (what the first episodes of a run look like)."""
    from fewhug import envs
    from fewhug.types import Trajectory

    env = envs.make(ENV)
    out = []
    for i in range(n):
        obs, _ = env.reset(seed=i)
        states, actions = [obs["achieved_goal"]], []
        for _ in range(70):
            a = int(rng.integers(9))
            obs, *_ = env.step(a)
            states.append(obs["achieved_goal"])
            actions.append(a)
        s = np.asarray(states, np.float32)
        out.append(Trajectory(observations=s, achieved_goals=s.copy(), actions=np.asarray(actions),
                              commanded_goal=np.float32(env.unwrapped._goal), env_steps=70))
    return out


# -- trajectory ------------------------------------------------------------------------------

def bench_trajectory(tmp: Path, episodes: int) -> dict:
    import torch

    from fewhug.actors.robot import make_actor_env
    from fewhug.actors.rollout import ExplorationActor, run_lockstep
    from fewhug.builder import env_info, make_env, make_policy
    from fewhug.bus.codec import trajectory_to_msg

    torch.set_num_threads(1)
    procs, endpoint = Processes(), free_endpoint()
    try:
        bus = start_router(procs, endpoint, tmp)
        cfg = config(endpoint)
        got = []
        bus.subscribe(bus.keys.all_trajectories, lambda k, m: got.append(m), reliable=True)
        pub = bus.reliable_publisher(bus.keys.trajectory("actor-0"))
        info = env_info(make_env(cfg), 0)
        policy = make_policy(cfg, info)
        rng = np.random.default_rng(0)
        actor = ExplorationActor(make_actor_env(cfg), cfg.exploration, rng, seed=0)
        rollout_s, publish_s, steps = [], [], 0
        for i in range(episodes):
            t0 = time.perf_counter()
            (traj,) = run_lockstep([actor], lambda o, g: policy.act(o, g), [None], 70)
            t1 = time.perf_counter()
            pub.publish(trajectory_to_msg(traj, "actor-0@1", i))
            t2 = time.perf_counter()
            rollout_s.append(t1 - t0)
            publish_s.append(t2 - t1)
            steps += traj.env_steps
        deadline = time.monotonic() + 30
        while len(got) < episodes and time.monotonic() < deadline:
            time.sleep(0.05)
        bus.close()
    finally:
        procs.close()
    return {"episodes": episodes, "env_steps": steps, "received": len(got),
            "episode_ms_mean": round(1000 * statistics.mean(rollout_s), 3),
            "publish_ms_mean": round(1000 * statistics.mean(publish_s), 3),
            "publish": summary_ms(publish_s),
            "publish_percent_of_episode": round(100 * sum(publish_s) / sum(rollout_s), 3),
            "actor_env_steps_per_s_no_learner": round(steps / sum(rollout_s), 1)}


# -- breadcrumb -----------------------------------------------------------------------------

def bench_breadcrumb(tmp: Path, requests: int) -> list[dict]:
    from fewhug.builder import env_info, make_env
    from fewhug.bus.codec import BreadcrumbReply, BreadcrumbRequest, trajectory_to_msg
    from fewhug.learner.replay import TrajectoryBuffer
    from fewhug.selector.breadcrumbs import breadcrumb_candidates
    from fewhug.selector.loop import candidate_buffer

    rows = []
    for name, flags in (("default (recent)", []),
                        ("1000 (all)", ["--selector.candidates", "all", "--selector.num-candidates", "1000"])):
        procs, endpoint = Processes(), free_endpoint()
        try:
            bus = start_router(procs, endpoint, tmp)
            cfg = config(endpoint, *flags)
            info = env_info(make_env(cfg), 0)
            procs.start(["-m", "fewhug.cli", "selector", "serve", "--env", ENV, "--bus.connect", endpoint,
                         "--bus.run-id", RUN_ID, "--out", str(tmp / f"selector{len(rows)}"), *flags],
                        tmp / f"selector{len(rows)}.log")
            trajs = random_walks(200, np.random.default_rng(1))
            pub = bus.reliable_publisher(bus.keys.trajectory("actor-0"))
            for i, t in enumerate(trajs):
                pub.publish(trajectory_to_msg(t, "actor-0@1", i))
            # the same candidates the selector draws from, counted here from the same trajectories
            mirror: TrajectoryBuffer = candidate_buffer(cfg)
            for t in trajs:
                mirror.add(t)
            n_candidates = len(breadcrumb_candidates(mirror, cfg.selector, np.random.default_rng(0)))
            request = BreadcrumbRequest(actor_id="actor-0", goal=info.goal)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:  # until the selector holds every trajectory
                reply = bus.query(bus.keys.breadcrumb, request, timeout=2.0)
                if isinstance(reply, BreadcrumbReply) and reply.breadcrumb is not None and \
                        _selector_has(bus, len(trajs)):
                    break
                time.sleep(0.1)
            for _ in range(50):  # warm-up
                bus.query(bus.keys.breadcrumb, request, timeout=2.0)
            times, failures = [], 0
            for _ in range(requests):
                t = time.perf_counter()
                reply = bus.query(bus.keys.breadcrumb, request, timeout=2.0)
                times.append(time.perf_counter() - t)
                failures += not isinstance(reply, BreadcrumbReply) or reply.breadcrumb is None
            bus.close()
        finally:
            procs.close()
        rows.append({"candidates": name, "num_candidates": n_candidates, "failures": failures, **summary_ms(times)})
        print(f"  breadcrumb {name}: {n_candidates} candidates, p50 {rows[-1]['p50_ms']} ms, "
              f"p99 {rows[-1]['p99_ms']} ms", flush=True)
    return rows


def _selector_has(bus, n: int) -> bool:
    """Whether the selector has taken in ``n`` trajectories (its own counter, read off its metrics port)."""
    import urllib.request

    for role, _ident, port in bus.alive():
        if role == "selector" and port:
            text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=2).read().decode()
            for line in text.splitlines():
                if line.startswith('fewhug_bus_messages_in_total{type="trajectory"}'):
                    return float(line.split()[-1]) >= n
    return False


# -- weights --------------------------------------------------------------------------------

SUBSCRIBER = r'''
import json, sys, time, threading
import torch
torch.set_num_threads(1)
from fewhug.cli import parse_train_args
from fewhug.bus.session import bus_from_config
from fewhug.bus.codec import PolicyWeights, numpy_to_state_dict
endpoint, run_id, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
cfg = parse_train_args(["--bus.connect", endpoint, "--bus.run-id", run_id])
bus = bus_from_config(cfg.bus)
got, done = [], threading.Event()
def on(key, msg):
    if isinstance(msg, PolicyWeights) and msg.version >= 0:  # (negative: the warm-up)
        got.append((msg.version, time.time()))
        numpy_to_state_dict(msg.weights)  # what an actor does before loading them
        if len(got) >= n:
            done.set()
bus.subscribe(bus.keys.policy, on)
print("ready", flush=True)
done.wait(120)
bus.close()
print(json.dumps(got), flush=True)
'''


WARMUP_MESSAGES = 5


def bench_weights(tmp: Path, messages: int) -> list[dict]:
    from fewhug.builder import env_info, make_env, make_policy
    from fewhug.bus.codec import PolicyWeights, encode, state_dict_to_numpy

    rows = []
    for net, hidden in NETS.items():
        for subscribers in (1, 2, 4):
            procs, endpoint = Processes(), free_endpoint()
            try:
                bus = start_router(procs, endpoint, tmp)
                cfg = config(endpoint, "--policy.net.hidden-sizes", *hidden)
                policy = make_policy(cfg, env_info(make_env(cfg), 0))
                weights = state_dict_to_numpy(policy.state_dict())
                size = len(encode(PolicyWeights(version=0, weights=weights, samples_trained=0, incarnation="x")))
                subs = [procs.start(["-c", SUBSCRIBER, endpoint, RUN_ID, str(messages)], stdout=subprocess.PIPE,
                                    text=True) for _ in range(subscribers)]
                for s in subs:
                    assert s.stdout.readline().strip() == "ready"
                # until every subscriber's subscription is live; then the warm-up (negative versions, not counted:
                # a subscriber's first two messages take 20-60 ms, its buffers and code paths being set up)
                time.sleep(2.0)
                for v in range(-WARMUP_MESSAGES, 0):
                    bus.publish(bus.keys.policy, PolicyWeights(version=v, weights=weights, incarnation="bench"))
                    time.sleep(0.05)
                sent = {}
                for v in range(messages):
                    sent[v] = time.time()
                    bus.publish(bus.keys.policy, PolicyWeights(version=v, weights=weights, samples_trained=v,
                                                               incarnation="bench"))
                    time.sleep(0.05)
                latencies, received = [], 0
                for s in subs:
                    out, _ = s.communicate(timeout=180)
                    for version, t in json.loads(out.strip().splitlines()[-1]):
                        latencies.append(t - sent[version])
                        received += 1
                bus.close()
            finally:
                procs.close()
            rows.append({"net": net, "bytes": size, "subscribers": subscribers, "warmup": WARMUP_MESSAGES,
                         "sent": messages, "received": received, **summary_ms(latencies)})
            print(f"  weights {net} ({size / 1e6:.2f} MB) to {subscribers}: p50 {rows[-1]['p50_ms']} ms, "
                  f"p99 {rows[-1]['p99_ms']} ms, {received}/{messages * subscribers} received", flush=True)
    return rows


# -- env steps ----------------------------------------------------------------------------------

def rates_from_metrics(path: Path, *fields: str) -> dict[str, tuple[float | None, int]]:
    """Each field's rate between the first and the last evaluation row, and its last value (the file read once)."""
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
    if len(rows) < 2:
        return {f: (None, rows[-1][f] if rows else 0) for f in fields}
    a, b = rows[0], rows[-1]
    return {f: ((b[f] - a[f]) / max(b["wall_s"] - a["wall_s"], 1e-9), b[f]) for f in fields}


# name -> (runner, actors, envs per actor, collection, extra flags)
ENV_STEP_CASES = {
    "train": ("train", 0, 1, "held", []),
    "held-1x1": ("run", 1, 1, "held", []), "held-2x1": ("run", 2, 1, "held", []),
    "held-4x1": ("run", 4, 1, "held", []), "held-1x4": ("run", 1, 4, "held", []),
    "decoupled-1x1": ("run", 1, 1, "decoupled", []), "decoupled-2x1": ("run", 2, 1, "decoupled", []),
    # no ratio floor: the learner trains flat out and never holds the actor back (issue 21's 0.8x check)
    "decoupled-nofloor-1x1": ("run", 1, 1, "decoupled", ["--bus.min-replay-ratio", "0"]),
    "decoupled-nofloor-2x1": ("run", 2, 1, "decoupled", ["--bus.min-replay-ratio", "0"]),
    "decoupled-nofloor-nice10-1x1": ("run", 1, 1, "decoupled", ["--bus.min-replay-ratio", "0",
                                                                "--bus.learner-nice", "10"]),
}


def role_cpu_seconds(out: Path, main_pid: int) -> dict[str, float]:
    """CPU seconds so far of each role of a ``fewhug run`` (its ``pids.json``) and of the command itself."""
    pids = json.loads((out / "pids.json").read_text()) if (out / "pids.json").exists() else {}
    pids["command"] = main_pid
    got = {}
    for role, pid in pids.items():
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # not running (yet, or any more)
        got[role] = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime
    return got


def bench_env_steps(tmp: Path, spec: tuple[float, list[str], int]) -> list[dict]:
    """``spec``: seconds per configuration, the ``ENV_STEP_CASES`` to run and how often (the list in turn)."""
    run_s, names, repeats = spec
    cases = [(rep, name, *ENV_STEP_CASES[name]) for rep in range(repeats) for name in names]
    rows = []
    for rep, name, runner, actors, envs_per_actor, collection, extra in cases:
        out = tmp / f"{name}-{rep}"
        cmd = ["-m", "fewhug.cli", runner, "--env", ENV, "--seed", "0", "--budget-steps", "10000000",
               "--full-budget", "--eval-every-steps", "1000", "--eval-episodes", "2", "--out", str(out),
               "--no-progress"]
        if runner == "run":
            cmd += ["--actors", str(actors), "--bus.envs-per-actor", str(envs_per_actor),
                    "--bus.collection", collection, "--bus.connect", free_endpoint(), *extra]
        # the reference, measured next to the case (one actor, no learner, no other role)
        alone = bench_trajectory(tmp, 150)["actor_env_steps_per_s_no_learner"] if runner == "run" else None
        procs = Processes()
        try:
            main = procs.start(cmd, tmp / f"{out.name}.log")
            window = min(20.0, run_s / 2)  # where the CPU goes: each role's share over the run's last seconds
            time.sleep(run_s - window)
            before = role_cpu_seconds(out, main.pid)
            time.sleep(window)
            after = role_cpu_seconds(out, main.pid)
            cpu_percent = {role: round(100 * (after[role] - before[role]) / window)
                           for role in before if role in after}
        finally:
            procs.close()
        rates = rates_from_metrics(out / "metrics.jsonl", "env_steps", "grad_samples")
        rate, steps = rates["env_steps"]
        summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
        rows.append({"case": name, "repeat": rep, "runner": runner, "actors": actors, "envs_per_actor": envs_per_actor,
                     "flags": extra,
                     "collection": collection if runner == "run" else "alternating (one process)",
                     "env_steps": steps, "env_steps_per_s": None if rate is None else round(rate, 1),
                     # the whole run's, startup included (what is left when fewer than two evaluations ran)
                     "env_steps_per_s_with_startup": summary.get("steps_per_s"),
                     "load_average": round(os.getloadavg()[0], 2)})
        grad_rate, _ = rates["grad_samples"]
        rows[-1]["grad_samples_per_s"] = None if grad_rate is None else round(grad_rate, 1)
        rows[-1]["cpu_percent_by_role"] = cpu_percent
        rows[-1]["actor_alone_env_steps_per_s"] = alone
        # each actor's rate against one actor alone, measured just before
        rows[-1]["per_actor_ratio_to_alone"] = (None if alone is None or rate is None else
                                                round(rate / actors / alone, 3))
        print(f"  {name}: {rows[-1]['env_steps_per_s']} env steps/s ({rows[-1]['per_actor_ratio_to_alone']} x one "
              f"actor alone per actor, {alone}), {rows[-1]['grad_samples_per_s']} gradient samples/s", flush=True)
    return rows


def plot(result: dict, path: Path) -> None:
    """One panel per section that ran: breadcrumb and weight latencies (p50 / p99), env steps/s."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [k for k in ("breadcrumb", "weights", "env_steps") if k in result]
    fig, axes = plt.subplots(1, max(len(panels), 1), figsize=(5 * max(len(panels), 1), 4), squeeze=False)
    for ax, name in zip(axes[0], panels):
        rows = result[name]
        if name == "breadcrumb":
            labels = [f"{r['num_candidates']} candidates" for r in rows]
            x = np.arange(len(rows))
            ax.bar(x - 0.2, [r["p50_ms"] for r in rows], 0.4, label="p50")
            ax.bar(x + 0.2, [r["p99_ms"] for r in rows], 0.4, label="p99")
            ax.axhline(5, color="grey", ls="--", lw=1, label="target p99 (1000)")
            ax.set_xticks(x, labels)
            ax.set_ylabel("round trip, ms")
        elif name == "weights":
            for net in NETS:
                mine = [r for r in rows if r["net"] == net]
                ax.plot([r["subscribers"] for r in mine], [r["p99_ms"] for r in mine], "o-", label=f"{net} p99")
                ax.plot([r["subscribers"] for r in mine], [r["p50_ms"] for r in mine], "o:", label=f"{net} p50")
            ax.axhline(20, color="grey", ls="--", lw=1, label="target p99 (paper net, 4)")
            ax.set_xlabel("subscribers")
            ax.set_ylabel("publish to decoded, ms")
        else:
            labels = [(r.get("case") or ("train" if r["runner"] == "train" else
                                         f"{r['actors']}x{r['envs_per_actor']} {r['collection']}"))
                      + (f" #{r['repeat']}" if r.get("repeat") else "") for r in rows]
            ax.barh(np.arange(len(rows)), [r["env_steps_per_s"] or 0 for r in rows])
            alone = [(i, r["actor_alone_env_steps_per_s"]) for i, r in enumerate(rows)
                     if r.get("actor_alone_env_steps_per_s")]
            if alone:
                ax.plot([a for _, a in alone], [i for i, _ in alone], "k|", ms=14, mew=2,
                        label="one actor alone, just before")
            if "trajectory" in result:
                ax.axvline(result["trajectory"]["actor_env_steps_per_s_no_learner"], color="grey", ls="--", lw=1,
                           label="one actor, no learner")
            ax.set_yticks(np.arange(len(rows)), labels, fontsize=8)
            ax.set_xlabel("env steps / s")
        ax.set_title(name)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"bench.bus on {result['machine']['cpu']} ({result['machine']['cores']} cores), "
                 f"load {result['load_average_start']} -> {result['load_average_end']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


SECTIONS = {"trajectory": bench_trajectory, "breadcrumb": bench_breadcrumb, "weights": bench_weights,
            "env_steps": bench_env_steps}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bus", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sections", nargs="+", default=list(SECTIONS), choices=list(SECTIONS))
    p.add_argument("--episodes", type=int, default=300, help="trajectory section: episodes")
    p.add_argument("--requests", type=int, default=1000, help="breadcrumb section: round trips per setting")
    p.add_argument("--messages", type=int, default=100, help="weights section: messages per setting")
    p.add_argument("--run-s", type=float, default=75.0, help="env_steps section: seconds per configuration")
    p.add_argument("--repeats", type=int, default=1, help="env_steps section: runs of each case (in turn)")
    p.add_argument("--cases", nargs="+", default=list(ENV_STEP_CASES), choices=list(ENV_STEP_CASES),
                   help="env_steps section: the configurations")
    p.add_argument("--out", type=Path, default=Path("bench/results/bus.json"))
    args = p.parse_args(argv)
    from bench.run import machine_info

    result: dict = {"machine": machine_info(), "load_average_start": round(os.getloadavg()[0], 2),
                    "command": " ".join(["python -m bench.bus", *(argv if argv is not None else sys.argv[1:])])}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.sections:
            print(f"{name} (load {os.getloadavg()[0]:.1f})", flush=True)
            t = time.perf_counter()
            arg = {"trajectory": args.episodes, "breadcrumb": args.requests, "weights": args.messages,
                   "env_steps": (args.run_s, args.cases, args.repeats)}[name]
            result[name] = SECTIONS[name](Path(tmp), arg)
            result[f"{name}_wall_s"] = round(time.perf_counter() - t, 1)
            if name == "trajectory":
                print(f"  publish {result[name]['publish_percent_of_episode']} % of episode time; one actor alone "
                      f"{result[name]['actor_env_steps_per_s_no_learner']} env steps/s", flush=True)
    result["load_average_end"] = round(os.getloadavg()[0], 2)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    plot(result, args.out.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
