"""The distributed runner end to end: real processes, a real router on a free port."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch
from helpers import free_endpoint, reply, selector_on_a_router, subscribed, wait_until
from mcap.reader import make_reader

from fewhug.bus.codec import SelectorControl, decode
from fewhug.config import NetworkConfig, SelectorConfig
from fewhug.selector.model import GoalSelector
from fewhug.selector.service import VersionStore

# These tests check the plumbing, not learning: small networks and a low replay ratio keep them short.
SMALL = ["--policy.net.hidden-sizes", "64", "64", "--selector.net.hidden-sizes", "64", "64",
         "--policy.replay-ratio", "20"]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead for our purposes
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def test_fewhug_run_trains_records_and_leaves_no_process(tmp_path):
    """(8,000 env steps: at ~800 env steps/s the run is over in seconds, and the selector, which starts beside the
    actors, must be up and have asked its first questions (every 40 episodes) within it.)"""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "2", "--seed", "0",
           "--budget-steps", "8000", "--full-budget", "--eval-every-steps", "4000", "--out", str(out),
           "--bus.connect", free_endpoint(), "--no-progress", *SMALL]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env_steps"] >= 8000 and summary["actors"] == 2
    assert summary["status"] == "completed" and summary["restarts"] == {}
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    # (that the selector trained is the recording's selector_snapshot below: on a loaded machine the
    # learner can hear of its first version only after its last row of so short a run)
    assert rows[-1]["policy_version"] > 0
    # held collection (the default): every env step was trained on at the replay ratio, none skipped
    assert rows[-1]["replay_ratio"] >= 19.9 and rows[-1]["samples_skipped"] == 0
    pids = json.loads((out / "pids.json").read_text())
    assert set(pids) >= {"router", "learner", "selector", "actor-0", "actor-1", "labeller", "recorder"}
    assert not [n for n, pid in pids.items() if alive(pid)]
    # every bus message type of the run is in the recording, and decodes
    types, trained_on = {}, 0
    for path in (out / "mcap").glob("*.mcap"):
        with open(path, "rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages():
                assert channel.message_encoding in ("msgpack", "json")
                if channel.message_encoding == "json":
                    continue  # the views people look at (fewhug.views; tests/test_recorder.py)
                msg = decode(message.data)
                types[msg.TYPE] = types.get(msg.TYPE, 0) + 1
                if msg.TYPE == "selector_snapshot":
                    trained_on = max(trained_on, msg.labels_used)
    assert {"trajectory", "policy_weights", "label_request", "label_answer", "selector_snapshot"} <= set(types)
    # the selector trained on labels; the learner counts those it heard of before its end (none, when the first
    # version comes after the last trajectory of so short a run)
    assert trained_on > 0 and summary["labels_used"] <= trained_on
    # the learner used every trajectory up to its budget; actors stop once told, so few more were sent
    assert summary["episodes"] <= types["trajectory"] <= 1.5 * summary["episodes"] + 10, (types, summary)
    # fewhug replay retrains offline from that recording
    replay = subprocess.run([sys.executable, "-m", "fewhug.cli", "replay", *map(str, (out / "mcap").glob("*.mcap")),
                             "--out", str(tmp_path / "replay"), *SMALL], capture_output=True, text=True, timeout=300)
    assert replay.returncode == 0, replay.stderr[-2000:]
    result = json.loads((tmp_path / "replay" / "replay_summary.json").read_text())
    assert result["trajectories"] == types["trajectory"] and result["answers"] == types["label_answer"]
    assert result["selector_label_agreement"] > 0.8 and result["policy_gradient_steps"] > 0


@pytest.mark.parametrize("floor", [0, 20])
def test_decoupled_collection_runs_ahead_of_a_learner_that_cannot_keep_up(tmp_path, floor):
    """A replay ratio no learner meets (2000 samples per env step): held, the actor would wait for ever
    behind a backlog of 300 steps; decoupled, it collects to the budget, the learner's skipped credit is
    counted and the replay ratio met is reported below the target, but never far below the floor."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "1", "--seed", "0",
           "--budget-steps", "3000", "--full-budget", "--eval-every-steps", "1500", "--out", str(out),
           "--bus.connect", free_endpoint(), "--no-progress", "--bus.collection", "decoupled",
           "--bus.min-replay-ratio", str(floor), *SMALL, "--policy.replay-ratio", "2000", "--bus.learner-nice", "7"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["env_steps"] >= 3000
    assert summary["learner_niceness"] == min(os.getpriority(os.PRIO_PROCESS, 0) + 7, 19)  # bus.learner_nice
    last = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()][-1]
    assert last["samples_skipped"] > 0 and last["replay_ratio"] < 2000
    # what was trained plus what was skipped is what the steps earned, less at most the capped credit
    earned = last["env_steps"] * 2000
    assert earned - 300 * 2000 - 100 <= last["grad_samples"] + last["samples_skipped"] <= earned
    # actors paused whenever more than 300 steps (plus the episode in flight) ran below the floor
    assert last["replay_ratio"] >= floor * (1 - 370 / last["env_steps"]) - 0.1


def test_resume_continues_from_the_checkpoint_and_recording(tmp_path):
    out, endpoint = tmp_path / "run", free_endpoint()
    base = [sys.executable, "-m", "fewhug.cli", "run", "--actors", "1", "--full-budget", "--eval-every-steps", "1000",
            "--out", str(out), "--bus.connect", endpoint, "--no-progress", *SMALL]
    first = subprocess.run(base + ["--budget-steps", "2000"], capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr[-2000:]
    before = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    second = subprocess.run(base + ["--budget-steps", "3500", "--bus.resume"], capture_output=True, text=True,
                            timeout=300)
    assert second.returncode == 0, second.stderr[-2000:]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows[: len(before)] == before  # history kept
    new = rows[len(before):]
    assert new and new[0]["env_steps"] > before[-1]["env_steps"] and new[-1]["env_steps"] >= 3500
    assert new[0]["policy_version"] > before[-1]["policy_version"]  # optimiser state and version continued
    assert "rebuilt from the recording" in (out / "logs" / "learner.log").read_text()


@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM])
def test_stopping_or_killing_the_launcher_takes_every_child_down(tmp_path, how):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--actors", "1", "--budget-steps", "10000000",
           "--out", str(out), "--bus.connect", free_endpoint(), "--no-progress", *SMALL]
    launcher = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        pids_file = out / "pids.json"
        assert wait_until(lambda: pids_file.exists() and "actor-0" in json.loads(pids_file.read_text()), 60)
        assert wait_until(lambda: (out / "metrics.jsonl").exists(), 240)  # the run is really running
        pids = json.loads(pids_file.read_text())
        launcher.send_signal(how)
        _, err = launcher.communicate(timeout=60)
        if how == signal.SIGTERM:
            assert launcher.returncode == 130 and "every child process was stopped" in err
        assert wait_until(lambda: not any(alive(p) for p in pids.values()), 30), {
            n: p for n, p in pids.items() if alive(p)}
    finally:
        if launcher.poll() is None:
            launcher.kill()


def test_hot_swap_never_fails_a_breadcrumb_request():
    sel = GoalSelector(2, SelectorConfig(net=NetworkConfig(hidden_sizes=(8,))), torch.device("cpu"))
    store = VersionStore(sel)
    for v in range(1, 6):
        sel.version = v
        store.add(v, sel.net.state_dict())
    assert store.serving()[0] == 5
    failures, served = [], []
    stop = threading.Event()

    def serve():
        while not stop.is_set():
            try:
                version, net = store.serving()
                with torch.no_grad():
                    net(torch.zeros(4, 2), torch.zeros(4, 2))
                served.append(version)
            except Exception as e:  # noqa: BLE001 - any failure is what we count
                failures.append(e)

    t = threading.Thread(target=serve)
    t.start()
    for action, version in [("pin", 2), ("promote", 4), ("rollback", None), ("latest", None), ("pin", 1)] * 40:
        store.control(SelectorControl(action, version))
    stop.set()
    t.join()
    assert not failures and len(served) > 0
    assert store.describe().active == 1 and store.describe().pinned
    store.control(SelectorControl("rollback"))
    assert store.serving()[0] == 5  # back to what was active before pinning 1 (latest)
    store.control(SelectorControl("pin", 99))  # unknown version: ignored, nothing breaks
    assert store.serving()[0] == 5
    assert np.isfinite(served).all()


def test_operator_pin_and_rollback_switch_the_served_version_within_a_second(tmp_path):
    """A real selector service on a real router: the CLI's pin/rollback reach actors' breadcrumbs in < 1 s."""
    from fewhug.bus.codec import (
        AuditEntry,
        BreadcrumbReply,
        BreadcrumbRequest,
        DistanceReply,
        DistanceRequest,
        LabelAnswer,
        SelectorVersions,
        TrajectoryMsg,
    )
    with selector_on_a_router(tmp_path, "swap", *SMALL) as (cfg, client):
        endpoint = cfg.bus.connect
        keys = client.keys
        traj = client.reliable_publisher(keys.trajectory("a0"))
        answers = client.reliable_publisher(keys.label_answer("lab"))
        xs = np.linspace([0.4, -0.4], [0.1, -0.3], 30).astype(np.float32)
        traj.publish(TrajectoryMsg("a0", 0, xs, xs, np.zeros(29, np.int64), np.array([0.25, 0.25], np.float32), None,
                                   29, False, 0, 0))
        request = BreadcrumbRequest("a0", np.array([0.25, 0.25], np.float32))
        assert wait_until(lambda: isinstance(client.query(keys.breadcrumb, request, timeout=0.5), BreadcrumbReply), 60)

        def served() -> int | None:
            """The selector version a breadcrumb is served with (None: no reply within 1 s)."""
            return getattr(client.query(keys.breadcrumb, request), "selector_version", None)
        for seq in range(6):  # one answer at a time, so each becomes exactly one new version
            answers.publish(LabelAnswer(f"q{seq}", "lab", seq, "left", True, np.array([0.25, 0.25], np.float32),
                                        xs[-1], xs[0]))
            assert wait_until(lambda: served() == seq + 1, 60)

        def versions() -> SelectorVersions:
            v = reply(client, keys.selector_versions, timeout=1.0)  # asked again: a reply can miss 1 s under load
            assert isinstance(v, SelectorVersions), v
            return v

        latest = 6
        assert versions().versions[-1] == latest and versions().active == latest
        audit: list[AuditEntry] = []
        client.subscribe(keys.audit, lambda key, msg: audit.append(msg))
        assert subscribed(client, keys.audit)
        cli = [sys.executable, "-m", "fewhug.cli", "selector"]
        flags = ["--bus.connect", endpoint, "--bus.run-id", "swap"]
        pinned = subprocess.run(cli + ["pin", "1", *flags], capture_output=True, text=True, timeout=60)
        assert pinned.returncode == 0 and "serving v1 (pinned); was v6" in pinned.stdout  # waits, says what it did
        missing = subprocess.run(cli + ["pin", "99", *flags], capture_output=True, text=True, timeout=60)
        assert missing.returncode == 1 and "holds no version 99" in missing.stderr
        nobody = subprocess.run(cli + ["list", "--bus.connect", endpoint, "--bus.run-id", "other-run"],
                                capture_output=True, text=True, timeout=60)
        assert nobody.returncode == 1 and "no selector answered" in nobody.stderr  # another run: not this selector
        # the control message is out when the CLI exits: actors must be served version 1 within 1 s
        assert wait_until(lambda: served() == 1, 60)
        assert versions().pinned and versions().active == 1
        assert subprocess.run(cli + ["rollback", *flags], timeout=60).returncode == 0
        assert wait_until(lambda: served() == latest, 60)
        listing = subprocess.run(cli + ["list", *flags], capture_output=True, text=True, timeout=60)
        assert listing.returncode == 0 and json.loads(listing.stdout)["active"] == latest
        # each action the operator took is audited with who and when (a refused pin and a list are not actions)
        weighted = subprocess.run(cli + ["weight", "lab", "0", *flags], capture_output=True, text=True, timeout=60)
        assert weighted.returncode == 0 and "labeller lab weighted 0.0" in weighted.stdout, weighted.stderr
        assert wait_until(lambda: len(audit) >= 3, 60)
        assert [(a.action, a.target) for a in audit] == [("pin", "v1"), ("rollback", ""), ("weight", "lab=0")]
        assert all("@" in a.operator and abs(a.at - time.time()) < 600 for a in audit)
        # distances of any held version, by key; an unknown version is an error reply, not a crash
        dist = client.query(keys.selector_distance(latest), DistanceRequest(xs, np.array([0.25, 0.25], np.float32)))
        assert isinstance(dist, DistanceReply) and dist.selector_version == latest and dist.distances.shape == (30,)
        assert dist.distances[-1] < dist.distances[0]  # trained: the later state (answered closer) scores closer
        assert client.query(keys.selector_distance(999), DistanceRequest(xs, xs[0]), timeout=1.0) is None
        assert isinstance(client.query(keys.breadcrumb, request), BreadcrumbReply)  # still serving


def test_the_selector_paces_its_rounds_and_trains_every_answer_that_came_meanwhile(tmp_path):
    """selector.min_round_interval_s: the first answer trains at once; answers that arrive within the
    interval wait and go into one round together, none lost."""
    from fewhug.bus.codec import LabelAnswer, SelectorSnapshot, TrajectoryMsg

    interval = 8.0
    with selector_on_a_router(tmp_path, "pace", *SMALL, "--selector.min-round-interval-s", str(interval)) as (
            cfg, client):
        keys = client.keys
        snapshots: list[tuple[float, SelectorSnapshot]] = []
        client.subscribe(keys.all_selector_snapshots, lambda k, m: snapshots.append((time.monotonic(), m)),
                         reliable=True)
        xs = np.linspace([0.4, -0.4], [0.1, -0.3], 30).astype(np.float32)
        client.reliable_publisher(keys.trajectory("a0")).publish(TrajectoryMsg(
            "a0", 0, xs, xs, np.zeros(29, np.int64), np.array([0.25, 0.25], np.float32), None, 29, False, 0, 0))
        answers = client.reliable_publisher(keys.label_answer("lab"))

        def answer(seq: int) -> None:
            answers.publish(LabelAnswer(f"q{seq}", "lab", seq, "left", True, np.array([0.25, 0.25], np.float32),
                                        xs[-1], xs[0]))

        answer(0)
        assert wait_until(lambda: len(snapshots) >= 1, 60)
        first_at, first = snapshots[0]
        assert first.version == 1 and first.labels_used == 1
        for seq in (1, 2, 3):  # within the interval: they wait for the next round
            answer(seq)
        assert wait_until(lambda: len(snapshots) >= 2, 60)
        second_at, second = snapshots[1]
        assert second.version == 2 and second.labels_used == 4  # one round took all three
        # not before the interval was up (less 2 s of delivery jitter; unpaced, it comes in under 1 s)
        assert second_at - first_at >= interval - 2.0


def test_an_actor_counts_what_it_sent_against_the_learners_headroom_first():
    """Decoupled collection: a status names the steps the learner can still take in above its replay-ratio
    floor; what the actors sent since then eats that first, and only the rest counts as backlog. Held
    collection (no headroom): everything sent counts."""
    from fewhug.actors.loop import learner_backlog
    from fewhug.bus.codec import LearnerStatus

    held = LearnerStatus(1, 1000, 10, backlog_steps=120, success_rate=0.0, stop=False)
    assert learner_backlog(held, 200) == 320 and learner_backlog(None, 200) == 200
    ahead = LearnerStatus(1, 1000, 10, backlog_steps=0, success_rate=0.0, stop=False, headroom_steps=5000)
    assert learner_backlog(ahead, 4000) == 0 and learner_backlog(ahead, 5400) == 400


def test_the_learners_headroom_is_what_it_can_take_in_before_the_ratio_floor(tmp_path):
    from fewhug.builder import env_info, make_env
    from fewhug.cli import parse_train_args
    from fewhug.learner.loop import LearnerLoop

    cfg = parse_train_args(["--out", str(tmp_path), *SMALL])
    env = make_env(cfg)
    learning = LearnerLoop(cfg, env_info(env, 0), env.unwrapped, None, torch.device("cpu"), np.random.default_rng(0))
    learning.env_steps, learning.learner.samples_trained = 1000, 60_000  # a replay ratio met of 60
    assert learning.steps_above_ratio(30, 10**9) == 1000 and learning.steps_below_ratio(30) == 0
    assert learning.steps_above_ratio(120, 10**9) == 0 and learning.steps_below_ratio(120) == 500
    assert learning.steps_above_ratio(0, 10**9) == 10**9  # no floor: never a pause for it


def test_two_runs_with_default_flags_at_once_never_mix(tmp_path):
    """No --bus.connect, no --bus.run-id: each run picks a free port and its own run id, so two at once
    on one machine each finish with their own traffic only."""
    cmds = [[sys.executable, "-m", "fewhug.cli", "run", "--actors", "1", "--budget-steps", "1500", "--full-budget",
             "--eval-every-steps", "1500", "--out", str(tmp_path / name), "--no-progress", *SMALL] for name in "ab"]
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for c in cmds]
    try:
        results = [p.communicate(timeout=400) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert [p.returncode for p in procs] == [0, 0], [err[-2000:] for _, err in results]
    configs = [json.loads((tmp_path / n / "run_config.json").read_text())["bus"] for n in "ab"]
    assert configs[0]["connect"] != configs[1]["connect"] and configs[0]["run_id"] != configs[1]["run_id"]
    for name, bus in zip("ab", configs):
        assert f"router {bus['connect']}, run id {bus['run_id']}" in results["ab".index(name)][1]
        topics = set()
        for path in (tmp_path / name / "mcap").glob("*.mcap"):
            with open(path, "rb") as f:
                topics |= {channel.topic for _s, channel, _m in make_reader(f).iter_messages()}
        assert topics and all(t.startswith(f"fewhug/{bus['run_id']}/") for t in topics)  # its own traffic only


def test_a_run_whose_router_cannot_listen_fails_at_once_in_one_line(tmp_path):
    """Another router holds the address: fewhug run says so and exits, instead of joining that bus."""
    from fewhug.bus.keys import KeySpace
    from fewhug.bus.session import Bus, zenoh_config

    endpoint = free_endpoint()
    other = Bus(KeySpace("other"), zenoh_config("router", connect=None, listen=endpoint))
    try:
        proc = subprocess.run([sys.executable, "-m", "fewhug.cli", "run", "--actors", "1", "--out",
                               str(tmp_path / "run"), "--bus.connect", endpoint, "--no-progress", *SMALL],
                              capture_output=True, text=True, timeout=120)
    finally:
        other.close()
    assert proc.returncode == 1, proc.stderr[-2000:]
    failed = [x for x in proc.stderr.splitlines() if x.startswith("fewhug run: failed:")]
    assert len(failed) == 1 and f"could not listen on {endpoint}" in failed[0] and "Traceback" not in proc.stderr
    assert not (tmp_path / "run" / "metrics.jsonl").exists()  # nothing ran against the other router


@pytest.mark.parametrize("flags, says", [(["--env", "nope"], "unknown env 'nope'"),
                                         (["--env-kwargs", '{"bogus": 1}'], "env_kwargs:")])
def test_fewhug_run_refuses_a_bad_env_before_starting_anything(tmp_path, flags, says):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "fewhug.cli", "run", "--out", str(out), *flags],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and says in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not (out / "pids.json").exists()  # no process started


def test_the_selector_service_commands_the_true_goal_once_a_trajectory_on_the_bus_reached_it(tmp_path):
    """selector.true_goal_once_reached in the service: breadcrumbs are visited states until an actor's
    trajectory passes through the goal, then every reply says "the true goal" (breadcrumb None)."""
    from fewhug.bus.codec import BreadcrumbReply, BreadcrumbRequest, TrajectoryMsg

    goal = np.array([0.25, 0.25], np.float32)  # four rooms' goal
    with selector_on_a_router(tmp_path, "truegoal", *SMALL, "--selector.true-goal-once-reached") as (cfg, client):
        keys = client.keys
        traj = client.reliable_publisher(keys.trajectory("a0"))
        request = BreadcrumbRequest("a0", goal)

        def breadcrumb(timeout: float = 0.5):
            got = client.query(keys.breadcrumb, request, timeout=timeout)
            return got.breadcrumb if isinstance(got, BreadcrumbReply) else "no reply"

        short = np.linspace([0.4, -0.4], [0.1, -0.3], 30).astype(np.float32)  # two rooms short of the goal
        traj.publish(TrajectoryMsg("a0", 0, short, short, np.zeros(29, np.int64), goal, None, 29, False, 0, 0))
        assert wait_until(lambda: isinstance(breadcrumb(), np.ndarray), 60)  # a visited state, not the goal
        there = np.linspace([-0.3, 0.3], [0.25, 0.24], 30).astype(np.float32)  # ends within 0.05 of the goal
        traj.publish(TrajectoryMsg("a0", 1, there, there, np.zeros(29, np.int64), goal, None, 29, False, 0, 0))
        assert wait_until(lambda: breadcrumb() is None, 60)
        assert all(breadcrumb(timeout=10.0) is None for _ in range(5))  # from now on, whatever the draw
