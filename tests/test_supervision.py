"""Runs that survive: fewhug run restarts a role that dies; state that matters comes back with it."""

import json
import os
import signal
import sqlite3
import subprocess
import sys

import numpy as np
import pytest
from helpers import free_endpoint, metrics_rows, run_pids, wait_until

from fewhug.bus.codec import LabelAnswer, SelectorControl, decode

SMALL = ["--policy.net.hidden-sizes", "64", "64", "--selector.net.hidden-sizes", "64", "64",
         "--policy.replay-ratio", "20"]


def _log(out, name):
    path = out / "logs" / f"{name}.log"
    return path.read_text(errors="replace") if path.exists() else ""


def _senders(out):
    """Who (labeller incarnation) the selector has stored answers from."""
    db = sqlite3.connect(out / "selector.sqlite")
    try:
        return {s for (s,) in db.execute("SELECT DISTINCT sender FROM answers")}
    finally:
        db.close()


def _kill_and_wait_for_restart(out, name, ready, timeout=180):
    """kill -9 ``name``; wait until the supervisor started a new process and ``ready()`` holds."""
    old = run_pids(out)[name]
    os.kill(old, signal.SIGKILL)
    assert wait_until(lambda: run_pids(out).get(name) not in (None, old), timeout), f"{name} was not restarted"
    assert wait_until(ready, timeout), f"{name} did not come back: {_log(out, name)[-2000:]}"


def test_every_role_killed_in_turn_is_restarted_and_nothing_counted_goes_down(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "2", "--seed", "0",
           "--budget-steps", "10000000", "--eval-every-steps", "600", "--out", str(out),
           "--bus.connect", free_endpoint(), "--bus.restart-backoff-s", "0.2", "--no-progress",
           "--queries.every-episodes", "2", *SMALL]
    launcher = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_until(lambda: len(metrics_rows(out)) >= 1 and metrics_rows(out)[-1]["labels_used"] > 0, 300), \
            _log(out, "learner")[-2000:]
        # the learner: back from its checkpoint and the recording, counting what it had received
        before = metrics_rows(out)[-1]
        _kill_and_wait_for_restart(out, "learner", lambda: "resumed at env steps" in _log(out, "learner"))
        resumed = int(_log(out, "learner").split("resumed at env steps ")[1].split(",")[0])
        assert resumed >= before["env_steps"]
        # the selector: every label and version back from OUT/selector.sqlite
        _kill_and_wait_for_restart(out, "selector", lambda: "[selector] restored" in _log(out, "selector"))
        for name in ("actor-0", "labeller", "recorder", "router"):
            _kill_and_wait_for_restart(out, name, lambda: True)
        # after all that, learning goes on: two more evaluations, and the labeller's second life is heard
        n = len(metrics_rows(out))
        assert wait_until(lambda: len(metrics_rows(out)) >= n + 2, 300), _log(out, "learner")[-2000:]
        assert wait_until(lambda: len(_senders(out)) == 2, 300), _senders(out)
        launcher.send_signal(signal.SIGTERM)
        _, err = launcher.communicate(timeout=120)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    assert launcher.returncode == 130, err[-2000:]
    for name in ("learner", "selector", "actor-0", "labeller", "recorder", "router"):
        assert f"fewhug run: {name} died (signal 9 (SIGKILL)), log " in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "stopped"
    assert summary["restarts"] == {n: 1 for n in ("learner", "selector", "actor-0", "labeller", "recorder",
                                                  "router")}
    rows = metrics_rows(out)
    for key in ("env_steps", "labels_used", "selector_version", "policy_version"):
        values = [r[key] for r in rows]
        assert values == sorted(values), (key, values)  # never went down across the restarts
    assert rows[-1]["labels_used"] > before["labels_used"] and rows[-1]["env_steps"] > before["env_steps"]
    # every answer the selector holds is stored once, whoever (which incarnation) sent it
    db = sqlite3.connect(out / "selector.sqlite")
    senders = _senders(out)
    assert len(senders) == 2 and all(s.startswith("synthetic-0@") for s in senders)  # two labeller lives
    questions = [q for (q,) in db.execute("SELECT question_id FROM answers WHERE used = 1")]
    assert len(questions) == len(set(questions)) >= rows[-1]["labels_used"]
    answers = [decode(m) for (m,) in db.execute("SELECT message FROM answers")]
    assert all(isinstance(a, LabelAnswer) for a in answers)


def test_a_role_past_its_restart_limit_fails_the_run_with_one_line(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--actors", "1", "--budget-steps", "10000000",
           "--out", str(out), "--bus.connect", free_endpoint(), "--bus.restart-limit", "0", "--no-progress",
           "--method", "gcsl", *SMALL]
    launcher = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_until(lambda: "actor-0" in run_pids(out), 120)
        os.kill(run_pids(out)["actor-0"], signal.SIGKILL)
        _, err = launcher.communicate(timeout=120)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    assert launcher.returncode == 1
    lines = [x for x in err.splitlines() if x.startswith("fewhug run: failed:")]
    assert len(lines) == 1 and "actor-0 died (signal 9 (SIGKILL))" in lines[0] and "restart_limit 0" in lines[0]
    assert "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and "actor-0" in summary["reason"]


def test_resume_counts_each_recorded_trajectory_once_whatever_the_checkpoint_says(tmp_path):
    """The learner's counters after a restart come from the recording (deduplicated by sender and seq):
    trajectories that arrived after its last checkpoint are counted, a resend is not."""
    import time

    from mcap.writer import Writer

    from fewhug import checkpoint
    from fewhug.builder import env_info, make_env, make_policy
    from fewhug.bus.codec import TrajectoryMsg, encode
    from fewhug.bus.session import Deduplicator
    from fewhug.cli import parse_train_args
    from fewhug.learner.gcsl import GCSLLearner
    from fewhug.learner.loop import LearnerLoop
    from fewhug.learner.service import resume_from_recording

    cfg = parse_train_args(["--out", str(tmp_path), *SMALL])
    env = make_env(cfg)
    info = env_info(env, 0)
    learner = GCSLLearner(make_policy(cfg, info), cfg.policy)
    checkpoint.save(tmp_path / "checkpoint.pt", {"learner": learner.state_dict(), "counters": {
        "env_steps": 5, "episodes": 1, "frontier_distance": 1.0}})
    (tmp_path / "mcap").mkdir()
    xs = np.linspace([0.4, -0.4], [0.1, -0.3], 11).astype(np.float32)
    msgs = [TrajectoryMsg(f"actor-{a}@1", seq, xs, xs, np.zeros(10, np.int64), info.goal, None, 10 + seq, False, 0, 0)
            for a in range(2) for seq in range(3)]
    with open(tmp_path / "mcap" / "a.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel("fewhug/default/traj/a", "msgpack", 0)
        for m in msgs + msgs[:2]:  # two resends recorded too
            w.add_message(ch, time.time_ns(), encode(m), time.time_ns())
        w.finish()
    dedup = Deduplicator("trajectory")
    loop = LearnerLoop(cfg, info, env.unwrapped, report=None, device="cpu", rng=np.random.default_rng(0))
    resume_from_recording(loop, dedup.first_time)
    assert (loop.env_steps, loop.episodes, len(loop.buffer)) == (2 * (10 + 11 + 12), 6, 6)
    assert not dedup.first_time("actor-0@1", 2) and dedup.first_time("actor-0@1", 3)
    assert loop.learner.sample_credit == pytest.approx(loop.env_steps * cfg.policy.replay_ratio)


def test_a_new_run_in_an_old_out_dir_sets_the_old_state_aside(tmp_path):
    """Otherwise a restarted learner or selector of the new run would resume the old run's recording,
    labels and versions. Nothing is deleted."""
    from fewhug.cli import parse_train_args
    from fewhug.launcher import Launcher

    (tmp_path / "mcap").mkdir()
    (tmp_path / "mcap" / "old.mcap").write_bytes(b"old")
    for name in ("selector.sqlite", "selector.sqlite-wal", "checkpoint.pt"):
        (tmp_path / name).write_bytes(b"old")
    Launcher(parse_train_args(["--out", str(tmp_path)]))._set_aside_previous_state()
    assert not list((tmp_path / "mcap").glob("*.mcap")) and not (tmp_path / "selector.sqlite").exists()
    assert not (tmp_path / "checkpoint.pt").exists()
    assert [p.read_bytes() for p in (tmp_path / "mcap").glob("previous-*/old.mcap")] == [b"old"]
    assert len(list(tmp_path.glob("selector.sqlite*.previous-*"))) == 2
    assert len(list(tmp_path.glob("checkpoint.pt.previous-*"))) == 1


def test_the_selector_state_comes_back_from_its_store(tmp_path):
    """Answers (with who sent them), annotator weights, held versions and the serving choice survive a
    restart: labels_used and the version number never go down, a resend is still a resend."""
    import torch

    from fewhug.config import NetworkConfig, SelectorConfig
    from fewhug.selector.model import GoalSelector
    from fewhug.selector.service import KEEP_VERSIONS, AnswerInbox, VersionStore
    from fewhug.selector.store import SelectorStore

    def life():
        store = SelectorStore(tmp_path / "selector.sqlite", KEEP_VERSIONS)
        sel = GoalSelector(2, SelectorConfig(net=NetworkConfig(hidden_sizes=(8,))), torch.device("cpu"))
        return store, sel, VersionStore(sel, store), AnswerInbox(store)

    g, a, b = (np.array(v, np.float32) for v in ([0.25, 0.25], [0.1, 0.1], [-0.3, 0.2]))
    store, sel, versions, inbox = life()
    for seq in range(3):
        assert inbox.offer(LabelAnswer(f"q{seq}", "ann", seq, "left", True, g, a, b, "ann@1"))
    assert not inbox.offer(LabelAnswer("q0", "other", 0, "right", True, g, a, b, "other@1"))  # later answer
    for v in (1, 2, 3):
        sel.version = v
        versions.add(v, sel.net.state_dict(), labels_used=v)
    versions.control(SelectorControl("pin", 2))
    store.set_weight("ann", 0.5)
    net2 = {k: t.clone() for k, t in versions.get(2).state_dict().items()}
    store.close()

    store, sel, versions, inbox = life()  # the restart
    assert [m.question_id for m in inbox.restore()] == ["q0", "q1", "q2"] and inbox.later_answers == 1
    assert not inbox.offer(LabelAnswer("q1", "ann", 1, "left", True, g, a, b, "ann@1"))  # a resend: dropped
    assert inbox.offer(LabelAnswer("q9", "ann", 0, "left", True, g, a, b, "ann@2"))  # a new incarnation's seq 0
    assert sel.version == 3 and versions.describe().__dict__ == {"versions": [0, 1, 2, 3], "active": 2,
                                                                   "pinned": True}
    assert all(torch.equal(t, net2[k]) for k, t in versions.get(2).state_dict().items())  # v2 is the same net
    assert store.weights() == {"ann": 0.5}
    store.close()
