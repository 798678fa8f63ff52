"""Load (and crash) benchmark of the label gateway.

    python -m bench.gateway_load --annotators 100 --seconds 60 --out bench/results/gateway_load.json
    python -m bench.gateway_load --annotators 100 --seconds 60 --kill-at 20 --out .../gateway_crash.json

Starts a router and a gateway (real processes), feeds label requests on the bus faster than they
are answered, and runs N simulated annotators (the same HttpAnnotator the launcher uses: event
stream, POST with Idempotency-Key, resend with the same key on error). What reaches "the
selector" is measured with the selector's own AnswerInbox on a real subscription.
``--kill-at S`` SIGKILLs the gateway S seconds in and restarts it on the same database and port.

Reports: acked (2xx replies), stored_once (acked answers found in SQLite once, under the key
that was acked), lost, duplicated, reached_selector_once, p50/p99 of the answer POSTs (client
side, ms), answers/s, retries and reconnects, and the machine.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from bench.run import machine_info
from fewhug.bus.codec import LabelAnswer, LabelRequest
from fewhug.bus.session import bus_from_config, close_all
from fewhug.cli import parse_train_args
from fewhug.labeller_gateway.http_annotator import HttpAnnotator
from fewhug.labeller_gateway.synthetic import SyntheticLabeller
from fewhug.selector.service import AnswerInbox


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(cond, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise RuntimeError(f"timed out waiting for {what}")
        time.sleep(0.05)


def run(annotators: int, seconds: float, out: Path, kill_at: float | None, think: tuple[float, float],
        work: Path, after_restart_answers: int = 0, deadline_s: float = 180.0) -> dict:
    """``after_restart_answers``: with ``kill_at``, go on past ``seconds`` until every annotator has
    reconnected and this many answers were acknowledged after the restart (a condition, not a time,
    so a busy machine gets there later rather than failing); ``deadline_s`` bounds the whole run."""
    work.mkdir(parents=True, exist_ok=True)
    for name in ("labels.sqlite", "labels.sqlite-wal", "labels.sqlite-shm", "gateway.json"):
        (work / name).unlink(missing_ok=True)
    endpoint, port = f"tcp/127.0.0.1:{_free_port()}", _free_port()
    flags = ["--bus.connect", endpoint, "--bus.run-id", "load", "--out", str(work)]
    gateway_flags = [*flags, "--gateway.port", str(port), "--gateway.invite-tokens", "load-invite",
                     "--gateway.image-px", "128"]
    cfg = parse_train_args(flags)
    procs: dict[str, subprocess.Popen] = {}

    def start(name, args):
        log = open(work / f"{name}.log", "a")
        procs[name] = subprocess.Popen([sys.executable, "-m", "fewhug.cli", *args], stdout=log,
                                       stderr=subprocess.STDOUT)

    start("router", ["router", "--listen", endpoint, *flags])
    _wait(lambda: port_open(int(endpoint.rsplit(":", 1)[1])), 60, "the router")
    bus = bus_from_config(cfg.bus)
    inbox, raw, accepted = AnswerInbox(), Counter(), Counter()
    lock = threading.Lock()

    def on_answer(key, msg):
        if isinstance(msg, LabelAnswer):
            with lock:
                raw[msg.seq] += 1
                if inbox.offer(msg):  # what the selector would train on
                    accepted[msg.seq] += 1

    bus.subscribe(bus.keys.all_label_answers, on_answer, reliable=True)
    start("gateway", ["gateway", *gateway_flags])
    _wait(lambda: (work / "gateway.json").exists(), 60, "the gateway")
    db = work / "labels.sqlite"

    # Questions: keep a backlog of 3 per annotator, so nobody waits for one and the gateway
    # does not draw thousands nobody will answer.
    from fewhug import envs

    task = envs.make("four_rooms").unwrapped
    goal = np.array([0.25, 0.25], np.float32)
    stop_feed = threading.Event()
    backlog = 3 * annotators

    def open_questions() -> int:
        con = sqlite3.connect(db)
        try:
            return con.execute("SELECT COUNT(*) FROM questions WHERE done=0").fetchone()[0]
        finally:
            con.close()

    def feed():
        rng, i = np.random.default_rng(0), 0
        while not stop_feed.is_set():
            try:
                missing = backlog - open_questions()
            except sqlite3.Error:  # the gateway is restarting
                missing = 0
            for _ in range(max(0, missing)):
                a, b = rng.uniform(-0.5, 0.5, (2, 2)).astype(np.float32)
                bus.publish(bus.keys.label_request(f"q{i}"), LabelRequest(f"q{i}", "four_rooms", goal, a, b, 0))
                i += 1
            stop_feed.wait(0.25)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    _wait(lambda: sqlite3.connect(db).execute("SELECT COUNT(*) FROM questions").fetchone()[0] >= backlog, 60,
          "questions in the gateway")

    people = [HttpAnnotator(f"http://127.0.0.1:{port}", "load-invite", f"load-{i}",
                            SyntheticLabeller("perfect", cfg.labeller_params, task.oracle_distance,
                                              np.random.default_rng(i)), think, np.random.default_rng(1000 + i),
                            fetch_images=True)
              for i in range(annotators)]
    kill_info, started = {}, {}

    async def main():
        stop = asyncio.Event()
        tasks = [asyncio.ensure_future(p.run(stop)) for p in people]
        t0 = started["t0"] = time.monotonic()
        killed = False
        acked_at_restart = None

        def more_to_do() -> bool:
            elapsed = time.monotonic() - t0
            if elapsed < seconds:
                return True
            if kill_at is None or not after_restart_answers or elapsed > deadline_s:
                return False
            if acked_at_restart is None:
                return True  # not restarted yet
            acked_now = sum(len(p.log.acked) for p in people)
            return (acked_now - acked_at_restart < after_restart_answers
                    or any(p.log.reconnects == 0 for p in people))

        while more_to_do():
            await asyncio.sleep(0.25)
            if kill_at is not None and not killed and time.monotonic() - t0 >= kill_at:
                procs["gateway"].send_signal(signal.SIGKILL)
                procs["gateway"].wait()
                killed_at = time.monotonic()
                start("gateway", ["gateway", *gateway_flags])
                await asyncio.to_thread(_wait, lambda: port_open(port), 60, "the restarted gateway")
                kill_info.update(killed_at_s=round(killed_at - t0, 2),
                                 restarted_after_s=round(time.monotonic() - killed_at, 2))
                killed = True
                acked_at_restart = sum(len(p.log.acked) for p in people)
        stop.set()
        await asyncio.gather(*tasks)
        return time.monotonic() - t0

    elapsed = asyncio.run(main())
    server_hist = _server_histogram(bus)
    _plot(people, out.with_suffix(".png"), started["t0"], kill_info, annotators, think)
    stop_feed.set()
    feeder.join()

    def db_rows():
        con = sqlite3.connect(db)
        try:
            return con.execute("SELECT id, idempotency_key, annotator_id, question_id, answer, publish, sent_at "
                               "FROM answers").fetchall()
        finally:
            con.close()

    # Drained: every committed label marked sent, and the inbox has them all.
    _wait(lambda: all(r[6] is not None for r in db_rows() if r[5]), 60, "the outbox to drain")
    publishable = {r[0] for r in db_rows() if r[5]}
    end = time.monotonic() + 30
    while time.monotonic() < end and not publishable <= set(raw):
        time.sleep(0.1)

    rows = db_rows()
    by_id = {r[0]: r for r in rows}
    keys = Counter((r[2], r[1]) for r in rows)
    per_question = Counter(r[3] for r in rows if r[4] != "timeout")
    acked = {(p.name, answer_id, key) for p in people for answer_id, key in p.log.acked.items()}
    label_acked = {answer_id for p in people for answer_id in p.log.label_acked}
    stored_once = sum(1 for name, answer_id, key in acked
                      if answer_id in by_id and by_id[answer_id][1] == key and keys[(f"user-{name}", key)] == 1)
    latencies = np.array([x for p in people for x in p.log.latencies_ms])
    result = {
        "annotators": annotators, "seconds": round(elapsed, 1), "think_s": list(think),
        "acked": len(acked), "stored_once": stored_once, "lost": len(acked) - stored_once,
        "duplicated": (sum(n - 1 for n in keys.values() if n > 1) + sum(n - 1 for n in per_question.values() if n > 1)
                       + sum(n - 1 for n in accepted.values() if n > 1)),
        "label_answers_acked": len(label_acked),
        "reached_selector_once": sum(1 for i in label_acked if accepted[i] == 1),
        "not_reached_selector": sum(1 for i in label_acked if accepted[i] == 0),
        "selector_later_answers": inbox.later_answers,
        "bus_resends_dropped_by_selector": int(sum(raw.values()) - len(raw)),
        "p50_ms": round(float(np.percentile(latencies, 50)), 2) if len(latencies) else None,
        "p99_ms": round(float(np.percentile(latencies, 99)), 2) if len(latencies) else None,
        "answers_per_s": round(len(acked) / elapsed, 1),
        "server_answer_seconds_buckets": server_hist,
        "retries": sum(p.log.retries for p in people), "reconnects": sum(p.log.reconnects for p in people),
        "reconnect_reasons": dict(sum((Counter(p.log.reconnect_reasons) for p in people), Counter())),
        "rejected": dict(sum((Counter(p.log.rejected) for p in people), Counter())),
        "kill": kill_info or None,
        "machine": machine_info(),
    }
    bus.close()
    for name in ("gateway", "router"):
        procs[name].terminate()
        try:
            procs[name].wait(timeout=10)
        except subprocess.TimeoutExpired:
            procs[name].kill()
    close_all()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    return result


def _plot(people, path: Path, t0: float, kill_info: dict, annotators: int, think) -> None:
    """Answer POST latency per second of the run (p50, p99) and answers per second."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.concatenate([np.asarray(p.log.sent_at) for p in people] or [np.zeros(0)])
    lat = np.concatenate([np.asarray(p.log.latencies_ms) for p in people] or [np.zeros(0)])
    if len(t) == 0:
        return
    t = t - t0
    seconds = np.arange(int(t.max()) + 1)
    in_second = [lat[(t >= s) & (t < s + 1)] for s in seconds]
    p50 = [np.percentile(x, 50) if len(x) else np.nan for x in in_second]
    p99 = [np.percentile(x, 99) if len(x) else np.nan for x in in_second]
    rate = [int(((t >= s) & (t < s + 1)).sum()) for s in seconds]
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(seconds, p50, "o-", ms=3, label="p50")
    ax.plot(seconds, p99, "o-", ms=3, label="p99")
    ax.axhline(50, color="grey", ls=":", label="50 ms target (p99)")
    ax.set_yscale("log")
    ax.set_xlabel("second of the run")
    ax.set_ylabel("answer POST latency, ms (client side)")
    if kill_info:
        ax.axvline(kill_info["killed_at_s"], color="red", ls="--", label="gateway SIGKILLed")
    ax2 = ax.twinx()
    ax2.bar(seconds, rate, alpha=0.15, color="k", width=1.0, align="edge")
    ax2.set_ylabel("answers acknowledged per second")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"label gateway: {annotators} annotators, think {think[0]}-{think[1]} s")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _server_histogram(bus) -> dict | None:
    """The gateway's own timing of POST /api/answers (cumulative counts per upper bound, seconds)."""
    import urllib.request

    from prometheus_client.parser import text_string_to_metric_families

    for role, _, port in bus.alive(timeout=0.5):
        if role == "gateway" and port:
            text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
            for family in text_string_to_metric_families(text):
                if family.name == "fewhug_gateway_request_seconds":
                    return {s.labels["le"]: int(s.value) for s in family.samples
                            if s.name.endswith("_bucket") and s.labels.get("route") == "/api/answers"}
    return None


def port_open(port: int) -> bool:
    import socket

    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.gateway_load", description=__doc__.split("\n\n")[0])
    parser.add_argument("--annotators", type=int, default=100)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--kill-at", type=float, default=None, help="SIGKILL and restart the gateway at this second")
    # People take seconds per comparison; --think-min 0.5 --think-max 1.5 is a stress test.
    parser.add_argument("--think-min", type=float, default=2.0, help="shortest simulated think time, s")
    parser.add_argument("--think-max", type=float, default=6.0, help="longest simulated think time, s")
    parser.add_argument("--work", type=Path, default=Path("runs/gateway_load"), help="database and logs")
    args = parser.parse_args(argv)
    result = run(args.annotators, args.seconds, args.out, args.kill_at, (args.think_min, args.think_max), args.work)
    print(json.dumps(result, indent=2))
    ok = result["lost"] == 0 and result["duplicated"] == 0 and result["not_reached_selector"] == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
