"""State that cannot be silently corrupted: the checkpoint (digest, the previous one kept, every tensor finite),
the weights the learner publishes (never non-finite), and the recording a resume rebuilds from (what it could
not read is counted and said in one line)."""

import copy
import json
import logging
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch
from helpers import free_endpoint, stop_process, wait_until
from mcap.writer import CompressionType, Writer

from fewhug.builder import env_info, make_env
from fewhug.bus.codec import LearnerStatus, TrajectoryMsg, encode, trajectory_from_msg
from fewhug.bus.keys import KeySpace
from fewhug.bus.metrics import registry_for
from fewhug.bus.session import Deduplicator
from fewhug.cli import parse_train_args
from fewhug.learner.loop import LearnerLoop
from fewhug.learner.service import resume_from_recording
from fewhug.reporting import RunReport

SMALL = ["--method", "gcsl", "--policy.net.hidden-sizes", "64", "64", "--selector.net.hidden-sizes", "16",
         "--policy.replay-ratio", "4", "--eval-episodes", "1"]
PER_CHUNK = 4  # trajectories the test recording closes a chunk after (the recorder closes one every second)


def _run(out, *flags):
    cfg = parse_train_args(["--out", str(out), *SMALL, *flags])
    env = make_env(cfg)
    return cfg, env, env_info(env, cfg.seed)


def _trajectories(info, n: int, senders: int = 2) -> list[TrajectoryMsg]:
    """``n`` valid four-rooms trajectories of 5-11 steps, from ``senders`` actors taking turns."""
    rng = np.random.default_rng(0)
    msgs, seqs = [], [0] * senders
    for i in range(n):
        a, steps = i % senders, 5 + i % 7
        xs = rng.uniform(-0.5, 0.5, (steps + 1, 2)).astype(np.float32)
        msgs.append(TrajectoryMsg(f"actor-{a}@abc", seqs[a], xs, xs, rng.integers(0, 9, steps), info.goal, None,
                                  steps, False, 0, 0))
        seqs[a] += 1
    return msgs


def _record(path, msgs, finish: bool = True, run: str = "default") -> None:
    """An MCAP file laid out as the recorder writes one (zstd chunks closed as it flushes; the learner's statuses
    between the trajectories they count), finished with its summary (or, ``finish`` False, left as a recorder
    killed between two flushes leaves it)."""
    keys = KeySpace(run)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=64 << 20, compression=CompressionType.ZSTD)
        writer.start(profile="fewhug", library="fewhug-recorder")
        traj = writer.register_channel(keys.stream(keys.trajectory("actor-0")), "msgpack", 0)
        status = writer.register_channel(keys.stream(keys.learner_status), "msgpack", 0)
        episodes = env_steps = 0
        for i, m in enumerate(msgs):
            writer.add_message(traj, time.time_ns(), encode(m), time.time_ns())
            episodes, env_steps = episodes + 1, env_steps + m.env_steps
            if i % PER_CHUNK == PER_CHUNK - 1:
                report = LearnerStatus(i, env_steps, episodes, 0, 0.0, False)
                writer.add_message(status, time.time_ns(), encode(report), time.time_ns())
                writer.flush()  # a chunk
        if finish:
            writer.finish()


def _middle_chunk(path) -> tuple[int, int]:
    """(offset, length) of the middle chunk record of a finished file."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    middle = chunks[len(chunks) // 2]
    return middle.chunk_start_offset, middle.chunk_length


def _former_learner(cfg, env, info, msgs, checkpoint_after: list[int]) -> list[dict]:
    """A learner that took in ``msgs`` and checkpointed after each count in ``checkpoint_after`` (as the learner
    service does: an evaluation, a metrics row, a checkpoint); returns its policy's weights at each."""
    report = RunReport(cfg, [make_env(cfg)], "cpu")
    loop = LearnerLoop(cfg, info, env.unwrapped, report, "cpu", np.random.default_rng(0))
    weights = []
    for i, m in enumerate(msgs, 1):
        loop.take_in(trajectory_from_msg(m), 0)
        loop.train()
        if i in checkpoint_after:
            loop.evaluate(labels_used=0, selector_version=0)
            weights.append(copy.deepcopy(loop.policy.state_dict()))
    return weights


def _resume(cfg, env, info) -> LearnerLoop:
    loop = LearnerLoop(cfg, info, env.unwrapped, None, "cpu", np.random.default_rng(0))
    resume_from_recording(loop, Deduplicator("trajectory").first_time)
    return loop


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _all_finite(loop: LearnerLoop) -> bool:
    tensors = list(loop.policy.state_dict().values())
    for state in loop.learner.optimizer.state_dict()["state"].values():
        tensors += [v for v in state.values() if torch.is_tensor(v)]
    return all(bool(torch.isfinite(t).all()) for t in tensors if t.is_floating_point())


def _metric(name: str, **labels) -> float:
    """A learner metric's value as Prometheus would scrape it (0 when not exported)."""
    return registry_for("learner").get_sample_value(name, labels) or 0.0


def _damage(path, at: float | None = None, n: int = 4096, offset: int | None = None) -> None:
    """Random bytes written over ``n`` bytes at fraction ``at`` of the file, or at ``offset`` (a disk or a copy
    that went wrong)."""
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.seek(int(size * at) if offset is None else offset)
        f.write(np.random.default_rng(1).bytes(min(n, size // 4)))


# -- the checkpoint ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fault", ["random_bytes", "truncated"])
def test_a_damaged_checkpoint_is_refused_and_the_previous_one_used(tmp_path, fault, caplog):
    cfg, env, info = _run(tmp_path)
    msgs = _trajectories(info, 40)
    _record(tmp_path / "mcap" / "a.mcap", msgs)
    first, second = _former_learner(cfg, env, info, msgs, checkpoint_after=[20, 40])
    assert not _same(first, second)
    path = tmp_path / "checkpoint.pt"
    if fault == "random_bytes":
        _damage(path, 0.5)
    else:
        os.truncate(path, path.stat().st_size // 2)
    before = _metric("fewhug_learner_checkpoints_refused_total", file="checkpoint.pt", reason="digest")
    with caplog.at_level(logging.WARNING, "fewhug.learner"):
        loop = _resume(cfg, env, info)
    assert _same(loop.policy.state_dict(), first)  # the previous good checkpoint's policy, not the damaged one's
    assert _all_finite(loop)
    assert (loop.env_steps, loop.episodes) == (sum(m.env_steps for m in msgs), 40)  # the recording has them all
    assert _metric("fewhug_learner_checkpoints_refused_total", file="checkpoint.pt", reason="digest") == before + 1
    assert _metric("fewhug_learner_resumed_from", source="previous") == 1
    refusals = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
    assert len(refusals) == 1 and "checkpoint.pt" in refusals[0] and "checkpoint.prev.pt" in refusals[0]


def test_a_checkpoint_with_non_finite_optimiser_state_is_refused_and_the_recording_used_alone(tmp_path):
    """Adam's exp_avg_sq full of NaN (what 4 KiB of random bytes did to an unchecked checkpoint): never loaded.
    With no previous checkpoint the policy starts afresh, and the counters come from the recording."""
    cfg, env, info = _run(tmp_path)
    msgs = _trajectories(info, 12)
    _record(tmp_path / "mcap" / "a.mcap", msgs)
    report = RunReport(cfg, [], "cpu")
    former = LearnerLoop(cfg, info, env.unwrapped, report, "cpu", np.random.default_rng(0))
    for m in msgs:
        former.take_in(trajectory_from_msg(m), 0)
    former.train()
    state = former.learner.state_dict()
    for moments in state["optimizer"]["state"].values():
        moments["exp_avg_sq"].fill_(float("nan"))
    report.checkpoint({"learner": state, "counters": {"env_steps": former.env_steps, "episodes": former.episodes}})
    before = _metric("fewhug_learner_checkpoints_refused_total", file="checkpoint.pt", reason="not_finite")
    loop = _resume(cfg, env, info)
    assert _all_finite(loop)
    assert loop.learner.samples_trained == 0  # a fresh policy: nothing of the refused checkpoint was loaded
    assert (loop.env_steps, loop.episodes) == (former.env_steps, 12)
    assert _metric("fewhug_learner_checkpoints_refused_total", file="checkpoint.pt", reason="not_finite") == before + 1
    assert _metric("fewhug_learner_resumed_from", source="recording") == 1


def test_the_previous_checkpoint_is_kept_and_both_carry_their_digest(tmp_path):
    """Each checkpoint moves the last good one to checkpoint.prev.pt (a rename: atomic) before it is written."""
    from fewhug import checkpoint

    cfg, env, info = _run(tmp_path)
    msgs = _trajectories(info, 30)
    first, second, third = _former_learner(cfg, env, info, msgs, checkpoint_after=[10, 20, 30])
    assert _same(checkpoint.load(tmp_path / "checkpoint.pt")["learner"]["policy"], third)
    assert _same(checkpoint.load(tmp_path / "checkpoint.prev.pt")["learner"]["policy"], second)
    _damage(tmp_path / "checkpoint.pt", 0.5)  # a bad current one is not kept as the previous one
    RunReport(cfg, [], "cpu", resume=True).checkpoint({"learner": {"policy": first}})
    assert _same(checkpoint.load(tmp_path / "checkpoint.prev.pt")["learner"]["policy"], second)
    assert not list(tmp_path.glob(".*.tmp"))


# -- the weights it publishes -------------------------------------------------------------------------------
def test_the_learner_refuses_non_finite_weights_and_trains_on_from_its_last_good_state(tmp_path):
    """A training slice that makes the policy or Adam's moments non-finite is undone: the weights and optimiser
    go back to the last good state (what is published or checkpointed next is finite), it is counted, and
    training goes on."""
    from fewhug.learner.loop import GOOD_STATE_EVERY

    cfg, env, info = _run(tmp_path)
    loop = LearnerLoop(cfg, info, env.unwrapped, None, "cpu", np.random.default_rng(0))
    for m in _trajectories(info, 20):
        loop.take_in(trajectory_from_msg(m), 0)
    assert loop.train(exactly=GOOD_STATE_EVERY) == GOOD_STATE_EVERY  # (a copy of the good state is kept now)
    good_policy = copy.deepcopy(loop.policy.state_dict())
    good_optimiser = copy.deepcopy(loop.learner.optimizer.state_dict())
    before = _metric("fewhug_learner_nonfinite_refused_total")
    lr = loop.learner.optimizer.param_groups[0]["lr"]
    loop.learner.optimizer.param_groups[0]["lr"] = float("nan")  # the next steps make every weight NaN
    loop.train(exactly=5)
    assert _all_finite(loop)
    assert _same(loop.policy.state_dict(), good_policy)
    assert _same(loop.learner.optimizer.state_dict()["state"][0], good_optimiser["state"][0])
    assert _metric("fewhug_learner_nonfinite_refused_total") == before + 1
    loop.learner.optimizer.param_groups[0]["lr"] = lr
    assert loop.train(exactly=5) == 5 and not _same(loop.policy.state_dict(), good_policy) and _all_finite(loop)


# -- the recording -------------------------------------------------------------------------------------------
def _unread(**labels) -> tuple[float, float]:
    return (_metric("fewhug_learner_resume_unread_trajectories_total"),
            _metric("fewhug_learner_resume_unread_env_steps_total"))


def test_a_resume_from_a_recording_cut_in_half_says_what_it_could_not_read(tmp_path, caplog):
    """The newest file cut in half: every complete record before the cut is read; what the former learner had
    taken in (its checkpoint's counters) and the recording no longer holds is counted and said in one line."""
    cfg, env, info = _run(tmp_path)
    msgs = _trajectories(info, 80)
    _record(tmp_path / "mcap" / "a.mcap", msgs[:40])
    _record(tmp_path / "mcap" / "b.mcap", msgs[40:])
    _former_learner(cfg, env, info, msgs, checkpoint_after=[80])
    newest = tmp_path / "mcap" / "b.mcap"
    os.truncate(newest, newest.stat().st_size // 2)
    before = _unread()
    with caplog.at_level(logging.WARNING, "fewhug.learner"):
        loop = _resume(cfg, env, info)
    readable = len(loop.buffer)
    assert 40 < readable < 80
    missing = 80 - readable
    missing_steps = sum(m.env_steps for m in msgs) - sum(m.env_steps for m in msgs[:readable])
    lines = [r.getMessage() for r in caplog.records if "could not read" in r.getMessage()]
    assert len(lines) == 1, [r.getMessage() for r in caplog.records]
    assert f"at least {missing} trajectories ({missing_steps} env steps)" in lines[0] and "cut short" in lines[0]
    assert _unread() == (before[0] + missing, before[1] + missing_steps)
    assert (loop.env_steps, loop.episodes) == (sum(m.env_steps for m in msgs), 80)  # counted from the checkpoint


@pytest.mark.parametrize("finished, where", [(True, "in_a_chunk"), (True, "4KiB_mid_file"), (False, "in_a_chunk")])
def test_a_resume_from_a_recording_damaged_in_the_middle_reads_around_the_damage(tmp_path, caplog, finished, where):
    """Random bytes in the middle of a file: a damaged chunk is skipped (its checksum fails) and every other one
    read, to the end of the file. A finished file's own statistics say exactly how many trajectories the damage
    took; in one a recorder did not finish (killed), the former learner's counts say it."""
    cfg, env, info = _run(tmp_path)
    msgs = _trajectories(info, 80)
    path = tmp_path / "mcap" / "a.mcap"
    _record(path, msgs, finish=finished)
    _record(tmp_path / "chunks.mcap", msgs)  # the same layout, finished: where its chunks are
    _former_learner(cfg, env, info, msgs, checkpoint_after=[80])
    if where == "in_a_chunk":
        offset, length = _middle_chunk(tmp_path / "chunks.mcap")
        _damage(path, offset=offset + length // 2, n=16)
    else:
        _damage(path, at=0.5, n=4096)
    before = _unread()
    with caplog.at_level(logging.WARNING, "fewhug.learner"):
        loop = _resume(cfg, env, info)
    readable = len(loop.buffer)
    assert 80 - (PER_CHUNK if where == "in_a_chunk" else 40) <= readable < 80
    assert np.array_equal(loop.buffer.trajectories[-1].observations, msgs[-1].observations)  # read on to the end
    missing = 80 - readable
    lines = [r.getMessage() for r in caplog.records if "could not read" in r.getMessage()]
    assert len(lines) == 1, [r.getMessage() for r in caplog.records]
    assert f"at least {missing} trajectories" in lines[0] and "damaged chunk" in lines[0]
    assert _unread()[0] == before[0] + missing
    read_steps = sum(t.env_steps for t in loop.buffer.trajectories)
    assert _unread()[1] == before[1] + sum(m.env_steps for m in msgs) - read_steps


def test_fewhug_replay_says_what_it_could_not_read(tmp_path):
    """No former learner to compare with: the file's statistics and the senders' sequence gaps say it."""
    cfg, env, info = _run(tmp_path)
    msgs = _trajectories(info, 80)
    path = tmp_path / "mcap" / "a.mcap"
    _record(path, msgs)
    offset, length = _middle_chunk(path)
    _damage(path, offset=offset + length // 2, n=16)
    proc = subprocess.run([sys.executable, "-m", "fewhug.cli", "replay", str(path), "--what", "selector",
                           "--out", str(tmp_path / "replay"), *SMALL], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads((tmp_path / "replay" / "replay_summary.json").read_text())
    missing = 80 - result["trajectories"]
    assert missing == PER_CHUNK  # the damaged chunk's, as the file's statistics count them
    lines = [x for x in proc.stderr.splitlines() if "could not read" in x]
    assert len(lines) == 1 and lines[0].startswith("fewhug replay: ") and f"at least {missing} trajectories" in lines[0]
    assert result["unread_trajectories"] == missing


def test_a_restarted_recorder_still_knows_what_the_undamaged_chunks_hold(tmp_path):
    """Its catch-up reads the folder as a resume does: a damaged chunk costs only its own trajectories (recorded
    again if a publisher still has them), not the whole file's."""
    from test_recorder import _recorder_on_a_router

    from fewhug.replay import read_recording

    cfg, env, info = _run(tmp_path)
    msgs = _trajectories(info, 80)
    path = tmp_path / "mcap" / "a.mcap"
    _record(path, msgs, run="disk")  # the run id _recorder_on_a_router uses
    _damage(path, at=0.5, n=4096)
    readable = len(read_recording([path])[0])
    assert 40 <= readable < 80
    router, client, rec = _recorder_on_a_router(tmp_path / "mcap")
    try:
        assert len(rec._seen) == readable
    finally:
        rec.close()
        rec.bus.close()
        client.close()
        router.close()


# -- end to end: the launcher says it -------------------------------------------------------------------------
def test_fewhug_run_says_on_its_stderr_what_the_resumed_learner_refused_and_could_not_read(tmp_path):
    """A damaged checkpoint and a recording cut short, then ``fewhug run --bus.resume``: one line each on the
    launcher's stderr (not only in logs/learner.log), and the run goes on."""
    out, endpoint = tmp_path / "run", free_endpoint()
    flags = ["--bus.actors", "1", "--budget-steps", "10000000", "--bus.connect", endpoint, "--no-progress"]
    cfg, env, info = _run(out, *flags)
    msgs = _trajectories(info, 80)
    _record(out / "mcap" / "a.mcap", msgs)
    _former_learner(cfg, env, info, msgs, checkpoint_after=[40, 80])
    _damage(out / "checkpoint.pt", 0.5)
    os.truncate(out / "mcap" / "a.mcap", (out / "mcap" / "a.mcap").stat().st_size // 2)
    launcher = subprocess.Popen([sys.executable, "-m", "fewhug.cli", "run", "--out", str(out), *SMALL, *flags,
                                 "--bus.resume"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(launcher.stderr.readline, "")), daemon=True)
    reader.start()

    def said(text):
        return [x for x in lines if text in x]

    try:
        assert wait_until(lambda: said("could not read") and said("the learner refused") or launcher.poll() is not None,
                          240)
        assert launcher.poll() is None, "".join(lines)[-3000:]
    finally:
        stop_process(launcher)
        reader.join(timeout=10)
    (refused,) = said("the learner refused")
    assert refused.startswith("fewhug run: ") and "checkpoint.pt" in refused and "checkpoint.prev.pt" in refused
    (unread,) = said("could not read")
    # (at least: the new actor's first episodes, recorded before the learner is back, hide some of the gap)
    assert unread.startswith("fewhug run: the learner's resume could not read at least ") and "cut short" in unread
    assert not said("Traceback")


def test_a_new_run_in_an_old_out_sets_the_previous_checkpoint_aside_too(tmp_path):
    """Else a new run's learner restarted before its first checkpoint would resume the old run's previous one."""
    from fewhug.launcher import Launcher

    for name in ("checkpoint.pt", "checkpoint.prev.pt"):
        (tmp_path / name).write_bytes(b"old")
    Launcher(parse_train_args(["--out", str(tmp_path)]))._set_aside_previous_state()
    assert not (tmp_path / "checkpoint.pt").exists() and not (tmp_path / "checkpoint.prev.pt").exists()
    assert [p.read_bytes() for p in tmp_path.glob("checkpoint.prev.pt.previous-*")] == [b"old"]


def test_the_launcher_says_each_learner_problem_once_per_learner_life(tmp_path):
    """From the learner's own /metrics, as for the recorder's: one line each, again only for a new learner."""
    from types import SimpleNamespace

    from fewhug.bus import metrics
    from fewhug.launcher import Launcher

    port = metrics.serve_metrics("learner")
    launcher = Launcher(parse_train_args(["--out", str(tmp_path)]))
    launcher.children["learner"] = SimpleNamespace(proc=SimpleNamespace(pid=1001))
    alive = [("learner", "learner", port)]
    metrics.NONFINITE_REFUSED.inc()  # (this process's counters: other tests may have counted too)
    metrics.CHECKPOINTS_REFUSED.labels("checkpoint.pt", "digest").inc()
    for source in metrics.RESUME_SOURCES:
        metrics.RESUMED_FROM.labels(source).set(source == "previous")
    metrics.RESUME_UNREAD_TRAJECTORIES.inc(3)
    metrics.RESUME_FILES_CUT_SHORT.inc()
    lines = launcher.learner_problems(alive)
    assert len(lines) == 3
    assert any(x.startswith("the learner refused ") and "checkpoint.pt: its content does not match its digest" in x
               and x.endswith("; resumed from checkpoint.prev.pt") for x in lines)
    assert any(x.startswith("the learner's resume could not read at least ") and "cut short" in x for x in lines)
    assert any(x.startswith("the learner undid ") for x in lines)
    assert launcher.learner_problems(alive) == []  # said once
    launcher.children["learner"].proc.pid = 1002  # a restarted learner says what it found again
    assert len(launcher.learner_problems(alive)) == 3
