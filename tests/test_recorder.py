"""MCAP recording: crash recovery keeps every complete record; the writer never blocks the bus callback."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from fewhug.bus.codec import SelectorControl, decode, encode
from fewhug.recorder import is_complete, recover


def write_torn_file(path, n: int) -> None:
    """What a kill -9 leaves: records flushed to disk, no summary, no footer."""
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False, compression=CompressionType.NONE)
        w.start(profile="fewhug", library="test")
        ch = w.register_channel("fewhug/r/control/selector", "msgpack", 0)
        for i in range(n):
            w.add_message(ch, i, encode(SelectorControl("pin", i)), i)
        f.flush()
        data = open(path, "rb").read()
    with open(path, "wb") as f:
        f.write(data[:-7])  # tear the last record


def test_recover_a_footerless_file(tmp_path):
    torn = tmp_path / "crashed.mcap"
    write_torn_file(torn, 50)
    assert not is_complete(torn)
    fixed = recover(torn)
    assert is_complete(fixed)
    with open(fixed, "rb") as f:
        versions = [decode(m.data).version for _, _, m in make_reader(f).iter_messages()]
    assert versions == list(range(49))  # every complete record; the torn one is gone
    assert (tmp_path / "crashed.crashed").exists()


def test_kill_minus_9_mid_recording_then_restart_recovers(tmp_path):
    """A real writer process killed with SIGKILL; the next Recorder start repairs its file."""
    script = textwrap.dedent(f"""
        import time, sys
        from mcap.writer import Writer, CompressionType
        sys.path.insert(0, {str(os.getcwd())!r})
        from fewhug.bus.codec import encode, SelectorControl
        f = open({str(tmp_path / 'live.mcap')!r}, "wb")
        w = Writer(f, use_chunking=False, compression=CompressionType.NONE)
        w.start(profile="fewhug", library="test")
        ch = w.register_channel("fewhug/r/control/selector", "msgpack", 0)
        i = 0
        while True:
            w.add_message(ch, i, encode(SelectorControl("pin", i)), i)
            i += 1
            if i % 100 == 0:
                f.flush()
                print(i, flush=True)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    for line in proc.stdout:
        if int(line) >= 1000:
            break
    proc.send_signal(signal.SIGKILL)
    proc.wait()

    from fewhug.bus.keys import KeySpace
    from fewhug.recorder import Recorder

    class NoBus:  # the recovery runs in the constructor; no bus is needed for it
        keys = KeySpace("r")

    Recorder(NoBus(), tmp_path)
    recovered = list(tmp_path.glob("*.recovered.mcap"))
    assert len(recovered) == 1
    with open(recovered[0], "rb") as f:
        n = sum(1 for _ in make_reader(f).iter_messages())
    assert n >= 1000


def test_a_restarted_recorder_catches_up_from_the_publishers_caches(tmp_path):
    """Trajectories published while the recorder was down are in the recording after its restart,
    and nothing it had already written is written twice."""
    import numpy as np
    from helpers import free_endpoint, subscribed, wait_until

    from fewhug.bus.codec import TrajectoryMsg
    from fewhug.bus.keys import KeySpace
    from fewhug.bus.session import Bus, zenoh_config
    from fewhug.recorder import RECORDED, Recorder

    endpoint = free_endpoint()
    keys = KeySpace("catchup")
    router = Bus(keys, zenoh_config("router", connect=None, listen=endpoint))
    actor = Bus(keys, zenoh_config("client", connect=endpoint))
    xs = np.zeros((3, 2), np.float32)
    pub = actor.reliable_publisher(keys.trajectory("a0"))

    def send(seqs):
        for seq in seqs:
            pub.publish(TrajectoryMsg("a0@1", seq, xs, xs, np.zeros(2, np.int64), xs[0], None, 2, False, 0, 0))

    def one_life(caught_up: int, seqs):
        """A recorder's life: first what it catches up from the cache, then ``seqs`` published live
        (only once it is subscribed and caught up: a live sample must not overtake earlier ones)."""
        bus = Bus(keys, zenoh_config("client", connect=endpoint))
        rec = Recorder(bus, tmp_path)
        before = RECORDED._value.get()
        rec.start()
        try:
            assert subscribed(actor, keys.trajectory("a0"))  # (the recorder declares its reliable ones first)
            assert wait_until(lambda: RECORDED._value.get() - before >= caught_up, 60)
            send(seqs)
            assert wait_until(lambda: RECORDED._value.get() - before >= caught_up + len(seqs), 60)
        finally:
            rec.close()
            bus.close()

    def recorded_seqs() -> list[int]:
        seqs = []
        for path in sorted(tmp_path.glob("*.mcap")):
            with open(path, "rb") as f:
                seqs += [decode(m.data).seq for _, ch, m in make_reader(f).iter_messages()
                         if ch.topic.endswith("/traj")]
        return sorted(seqs)

    try:
        one_life(0, range(0, 5))
        send(range(5, 10))  # published while no recorder runs
        one_life(5, range(10, 15))  # the 5 it missed, from the publisher's cache, then 5 new
        assert recorded_seqs() == list(range(15))  # each once across both files: none missing, none doubled
    finally:
        actor.close()
        router.close()


@pytest.fixture
def small_disk(tmp_path, request):
    """A 1 MiB tmpfs (``@pytest.mark.disk_size("256k")`` for another size; root only: `mount -t tmpfs`);
    unmounted afterwards."""
    marker = request.node.get_closest_marker("disk_size")
    size = marker.args[0] if marker else "1m"
    mount = tmp_path / "disk"
    mount.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mount)], capture_output=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({proc.stderr.decode().strip()})")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def _recorder_on_a_router(directory, **kw):
    from helpers import free_endpoint, subscribed

    from fewhug.bus.keys import KeySpace
    from fewhug.bus.session import Bus, zenoh_config
    from fewhug.recorder import Recorder

    endpoint = free_endpoint()
    keys = KeySpace("disk")
    router = Bus(keys, zenoh_config("router", connect=None, listen=endpoint))
    client = Bus(keys, zenoh_config("client", connect=endpoint))
    rec = Recorder(Bus(keys, zenoh_config("client", connect=endpoint)), directory, retry_s=0.2, **kw)
    rec.start()
    # what the tests publish on; the catch-all, declared last, is the only one on control
    assert subscribed(client, keys.trajectory("a0")) and subscribed(client, keys.selector_control)
    return router, client, rec


def _count(metric) -> float:
    return metric._value.get()


@pytest.mark.parametrize("fault", ["full", "read-only"])
def test_a_full_or_read_only_disk_is_counted_retried_and_nothing_waiting_is_lost(small_disk, fault):
    import numpy as np
    from helpers import wait_until

    from fewhug.bus.codec import TrajectoryMsg
    from fewhug.bus.metrics import RECORDED, RECORDER_WRITE_ERRORS

    errors_before = _count(RECORDER_WRITE_ERRORS)
    if fault == "read-only":  # before the recorder opens a file (a file open for writing blocks the remount)
        (small_disk / "mcap").mkdir()
        subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
    router, client, rec = _recorder_on_a_router(small_disk / "mcap")
    pub = client.reliable_publisher(client.keys.trajectory("a0"))
    rng = np.random.default_rng(0)  # new random states in every message: ~32 KB that zstd cannot shrink much
    try:
        sent = 0

        def send(n: int) -> None:
            nonlocal sent
            for _ in range(n):
                xs = rng.random((2000, 2)).astype(np.float32)
                pub.publish(TrajectoryMsg("a0@1", sent, xs, xs, np.zeros(1999, np.int64), xs[0], None, 1999, False,
                                          0, 0))
                sent += 1
                time.sleep(0.01)

        while _count(RECORDER_WRITE_ERRORS) == errors_before and sent < 200:
            send(1)
        # (the writer flushes once a second: on a busy machine the fault can show after the last send)
        assert wait_until(lambda: _count(RECORDER_WRITE_ERRORS) > errors_before, 60), "the fault never showed"
        send(10)  # while it lasts: these wait in the ring
        assert wait_until(lambda: len(rec.ring) >= 10, 60), len(rec.ring)
        errors = _count(RECORDER_WRITE_ERRORS)  # each retry (every 0.2 s here) fails again ...
        assert wait_until(lambda: _count(RECORDER_WRITE_ERRORS) >= errors + 5, 60)
        files = sorted((small_disk / "mcap").glob("*.mcap")) if (small_disk / "mcap").exists() else []
        # ... and leaves no file behind: at most the one cut by the fault (its chunks) and the one being tried
        assert len(files) <= 2 and all(p.stat().st_size > 0 for p in files[:-1]), [(p.name, p.stat().st_size)
                                                                                   for p in files]
        assert rec.thread.is_alive() and rec.failed is None  # warn: the recorder goes on
        assert ("No space" if fault == "full" else "Read-only") in (rec.error or "")
        recorded_before = _count(RECORDED)
        # room again: what waited in the ring is written
        subprocess.run(["mount", "-o", "remount,rw,size=64m", str(small_disk)], check=True)
        assert wait_until(lambda: not rec.ring and rec.error is None, 60), rec.error
        assert _count(RECORDED) > recorded_before
    finally:
        rec.close()
        rec.bus.close()  # an open Zenoh session would keep the test process alive at exit
        client.close()
        router.close()
    seqs = set()
    for path in sorted((small_disk / "mcap").glob("*.mcap")):
        if not is_complete(path):
            path = recover(path)  # a file abandoned at the fault: its complete records
        with open(path, "rb") as f:
            seqs |= {decode(m.data).seq for _, ch, m in make_reader(f).iter_messages()
                     if ch.topic.endswith("/traj")}
    assert seqs == set(range(sent)), f"missing {sorted(set(range(sent)) - seqs)[:10]}"


@pytest.mark.disk_size("128k")
def test_with_record_errors_stop_the_recorder_ends_the_run_in_one_line(small_disk, tmp_path):
    from helpers import free_endpoint

    out = tmp_path / "run"
    out.mkdir()
    (out / "mcap").symlink_to(small_disk)  # the recording on the small disk, everything else where it was
    proc = subprocess.run(
        [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "1", "--out", str(out),
         "--bus.connect", free_endpoint(), "--no-progress", "--budget-steps", "100000", "--bus.record-errors", "stop",
         "--bus.record-weights-every-s", "0",  # every weights message: the 1 MiB disk fills in seconds
         "--policy.net.hidden-sizes", "64", "64", "--selector.net.hidden-sizes", "64", "64"],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "recorder stopped the run" in proc.stderr.strip().splitlines()[-1]


def test_a_long_runs_recording_is_indexed_and_its_channels_stay_few(tmp_path):
    """1000 label requests and 50 selector versions through a real recorder: a handful of channels, and
    the indexed reader returns exactly a time range's messages from the chunk index (no full scan)."""
    import numpy as np
    from helpers import wait_until
    from mcap.reader import SeekingReader

    from fewhug.bus.codec import LabelRequest, SelectorSnapshot
    from fewhug.bus.metrics import RECORDED

    router, client, rec = _recorder_on_a_router(tmp_path / "mcap")
    before = _count(RECORDED)
    goal = np.zeros(2, np.float32)
    weights = {"w": np.arange(64, dtype=np.float32)}
    try:
        for i in range(1000):
            qid = f"q{i}"
            client.publish(client.keys.label_request(qid), LabelRequest(qid, "four_rooms", goal, goal, goal, i // 20),
                           block=True)
            if i % 20 == 0:
                client.publish(client.keys.selector_snapshot(i // 20), SelectorSnapshot(i // 20, weights, i),
                               block=True)
        assert wait_until(lambda: _count(RECORDED) - before >= 1050, 120), _count(RECORDED) - before
    finally:
        rec.close()
        rec.bus.close()
        client.close()
        router.close()
    (path,) = sorted((tmp_path / "mcap").glob("*.mcap"))
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert isinstance(reader, SeekingReader)  # seekable and finished: reads by the summary's index
        summary = reader.get_summary()
        assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
        topics = sorted(c.topic for c in summary.channels.values())
        assert topics == ["fewhug/disk/labels/request", "fewhug/disk/labels/request/view",
                          "fewhug/disk/selector/snapshot"], topics
        every = [m.log_time for _, _, m in reader.iter_messages(log_time_order=True)]
        assert len(every) >= 1050
        t0, t1 = every[len(every) // 3], every[2 * len(every) // 3]
        window = [m.log_time for _, _, m in reader.iter_messages(starting_at=t0, ending_before=t1,
                                                                 log_time_order=True)]
        assert window == [t for t in every if t0 <= t < t1]


def test_what_people_look_at_decodes_with_only_its_declared_schema(tmp_path):
    """Trajectories, questions, answers, learner statuses, operator controls and audit entries are also recorded as JSON
    with a JSON Schema (fewhug.views): a third-party reader needs only the file (jsonschema validates
    each message against the schema the file declares), and fewhug replay still reads the msgpack only."""
    import json

    import jsonschema
    from helpers import wait_until
    from test_bus_spec import good_messages

    from fewhug.builder import env_info, make_env
    from fewhug.bus.codec import (
        ActorControl,
        AuditEntry,
        LabelAnswer,
        LabelRequest,
        LearnerStatus,
        SelectorControl,
        TrajectoryMsg,
    )
    from fewhug.bus.metrics import RECORDED
    from fewhug.cli import parse_train_args
    from fewhug.replay import _payloads

    cfg = parse_train_args(["--policy.net.hidden-sizes", "16", "--selector.net.hidden-sizes", "16"])
    sent = [m for m in good_messages(cfg, env_info(make_env(cfg), 0))
            if isinstance(m, (TrajectoryMsg, LabelRequest, LabelAnswer, LearnerStatus, SelectorControl, ActorControl,
                              AuditEntry))]
    router, client, rec = _recorder_on_a_router(tmp_path / "mcap")
    keys = client.keys
    where = {TrajectoryMsg: keys.trajectory("a0"), LabelRequest: keys.label_request("q1"),
             LabelAnswer: keys.label_answer("user-a"), LearnerStatus: keys.learner_status,
             SelectorControl: keys.selector_control, ActorControl: keys.actor_control, AuditEntry: keys.audit}
    before = _count(RECORDED)
    try:
        for m in sent:
            client.publish(where[type(m)], m, block=True)
        assert wait_until(lambda: _count(RECORDED) - before >= len(sent), 60)
    finally:
        rec.close()
        rec.bus.close()
        client.close()
        router.close()
    (path,) = sorted((tmp_path / "mcap").glob("*.mcap"))
    views: dict = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "json":
                assert channel.topic.endswith("/view") and schema.encoding == "jsonschema"
                body = json.loads(message.data)
                jsonschema.Draft202012Validator(json.loads(schema.data)).validate(body)
                views.setdefault(schema.name, []).append(body)
    assert sorted(views) == ["fewhug.ActorControl", "fewhug.AuditEntry", "fewhug.LabelAnswer", "fewhug.LabelRequest",
                             "fewhug.LearnerStatus", "fewhug.SelectorControl", "fewhug.Trajectory"]
    (traj,) = views["fewhug.Trajectory"]
    original = next(m for m in sent if isinstance(m, TrajectoryMsg))
    assert traj["achieved_goals"] == original.achieved_goals.tolist() and traj["seq"] == original.seq
    assert len(views["fewhug.SelectorControl"]) == 2 and views["fewhug.LabelAnswer"][0]["answer"] == "left"
    # the audit of operator actions: who did what, when, readable in the recording
    assert views["fewhug.AuditEntry"] == [{"action": "estop", "operator": "admin@127.0.0.1", "at": 1.77e9,
                                           "target": "*", "sender": "gateway-8700@0a1b2c"}]
    # replay reads exactly what was sent, none of the views
    assert sorted(decode(d).TYPE for d in _payloads(path)) == sorted(m.TYPE for m in sent)


def test_the_write_once_window_is_bounded_and_keeps_the_newest():
    """A long run's recorder remembers the last N payload digests (what publishers can still resend), not all."""
    from fewhug.recorder import RecentDigests

    seen = RecentDigests(capacity=3)
    assert [seen.add(d) for d in (b"a", b"b", b"a", b"c", b"d")] == [True, True, False, True, True]
    assert len(seen) == 3 and b"a" not in seen and b"d" in seen  # the oldest went first
    assert not seen.add(b"b") and seen.add(b"a")  # a recent resend is caught; an old one is written again


def test_the_launcher_repeats_the_recordings_errors_once_a_minute_while_they_grow_and_says_when_they_stop(
        tmp_path, monkeypatch, capsys):
    """A disk full for minutes: the first error is said at once, growing counts at most once a minute (not once,
    as before, nor every 2 s), and a minute without new errors is said once."""
    from fewhug import launcher as launcher_module
    from fewhug.cli import parse_train_args

    clock = [1000.0]
    monkeypatch.setattr(launcher_module.time, "monotonic", lambda: clock[0])
    launcher = launcher_module.Launcher(parse_train_args(["--out", str(tmp_path)]))
    said = []
    before = ""
    for t, problems in [(0, ""), (2, "1 write errors"), (4, "2 write errors"), (30, "9 write errors"),
                        (62, "20 write errors"), (64, "21 write errors"), (100, "21 write errors"),
                        (124, "21 write errors"), (126, "21 write errors"), (200, "22 write errors")]:
        clock[0] = 1000.0 + t
        launcher._say_recording(problems, before)
        before = problems
        said += [(t, line) for line in capsys.readouterr().err.splitlines()]
    assert [t for t, _ in said] == [2, 62, 124, 200], said
    assert said[0][1].startswith("fewhug run: the recording has 1 write errors; see ")
    assert said[1][1].startswith("fewhug run: the recording has 20 write errors; see ")
    assert said[2][1] == "fewhug run: the recording has had no new errors for a minute (21 write errors in all)"
    assert said[3][1].startswith("fewhug run: the recording has 22 write errors")
