"""The watchdog: a role whose main loop stops beating (hung, not dead: SIGSTOP keeps its PID, its sockets and its
HTTP port) is killed and restarted by fewhug run like a crash, with one stderr line; the systemd units watch the
same beat (Type=notify, WatchdogSec= = bus.watchdog_s)."""

import configparser
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import free_endpoint, metrics_rows, process_gone, run_pids, wait_until

from fewhug.config import BusConfig

SMALL = ["--policy.net.hidden-sizes", "64", "64", "--selector.net.hidden-sizes", "64", "64",
         "--policy.replay-ratio", "20"]
UNITS = sorted((Path(__file__).parents[1] / "deploy" / "systemd").glob("*.service"))


def test_a_stopped_learner_then_selector_are_restarted_as_hung_and_the_run_goes_on(tmp_path):
    """SIGSTOP the learner, then the selector: each is found silent after bus.watchdog_s, killed, said hung in one
    line, restarted after its backoff (the learner from its checkpoint and the recording), and the run goes on (a
    new evaluation after both). The stopped process is restarted within bus.watchdog_s + the backoff, plus 15 s for
    what a loaded machine adds: the beat's 1 s granularity, the supervisor's turn, the killed process's end and the
    new one's spawn. (The budget is open-ended: a run that ended while a role was stopped would restart nothing.)"""
    out, err_path = tmp_path / "run", tmp_path / "stderr.txt"
    watchdog_s, backoff_s = 30.0, 0.5
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--actors", "1", "--budget-steps", "10000000",
           "--eval-every-steps", "1000", "--out", str(out), "--bus.connect", free_endpoint(), "--no-progress",
           "--bus.watchdog-s", str(watchdog_s), "--bus.restart-backoff-s", str(backoff_s), *SMALL]
    with open(err_path, "w") as err:
        launcher = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
    try:
        assert wait_until(lambda: len(metrics_rows(out)) >= 1, 600, every=0.5), err_path.read_text()[-3000:]
        for name in ("learner", "selector"):
            old = run_pids(out)[name]
            os.kill(old, signal.SIGSTOP)
            stopped = time.monotonic()
            assert wait_until(lambda: run_pids(out).get(name, old) != old, watchdog_s + 300, every=0.2), \
                f"{name} was not restarted: {err_path.read_text()[-3000:]}"
            took = time.monotonic() - stopped
            assert watchdog_s <= took <= watchdog_s + backoff_s + 15, took
            assert wait_until(lambda: process_gone(old), 30)
            assert f"fewhug run: {name} hung (" in err_path.read_text()
        rows = len(metrics_rows(out))
        assert wait_until(lambda: len(metrics_rows(out)) > rows, 600, every=0.5), err_path.read_text()[-3000:]
        assert launcher.poll() is None, err_path.read_text()[-3000:]
        launcher.send_signal(signal.SIGINT)
        launcher.wait(timeout=300)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    err = err_path.read_text()
    assert launcher.returncode == 130, err[-3000:]
    for name in ("learner", "selector"):
        hung = [x for x in err.splitlines() if x.startswith(f"fewhug run: {name} hung (")]
        assert len(hung) == 1 and "s without a heartbeat), log " in hung[0] and "restart 1 in 0.5 s" in hung[0], err
        silent = float(hung[0].split("hung (")[1].split(" s")[0])
        assert watchdog_s <= silent <= watchdog_s + 10, hung
        # the killed life left its threads' stacks (faulthandler on SIGABRT): where it hung
        assert "Fatal Python error: Aborted" in (out / "logs" / f"{name}.log").read_text()
    assert " died (" not in err  # said as hung, once, not also as a death
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "stopped" and summary["restarts"] == {"learner": 1, "selector": 1}, summary
    assert "resumed at env steps" in (out / "logs" / "learner.log").read_text()


def _unit(path: Path) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # systemd keys are case-sensitive
    parser.read(path)
    return parser


@pytest.mark.parametrize("path", UNITS, ids=[p.name for p in UNITS])
def test_each_systemd_unit_is_notified_and_watched_with_the_beat_of_fewhug_run(path):
    service = _unit(path)["Service"]
    assert service["Type"] == "notify"  # READY=1 at Node.announce (the router: once listening)
    assert float(service["WatchdogSec"]) == BusConfig.watchdog_s  # the same silence as fewhug run's supervisor
    assert service["Restart"] in ("on-failure", "always")  # a watchdog kill is a failure: restarted


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_the_systemd_units_verify():
    """systemd-analyze verify finds nothing wrong, but what it cannot know here (no /opt/fewhug) and the two
    restart keys older systemd ignores (the units say so)."""
    proc = subprocess.run(["systemd-analyze", "verify", "--man=no", *map(str, UNITS)], capture_output=True,
                          text=True, timeout=120)
    lines = [x for x in (proc.stdout + proc.stderr).splitlines() if x.strip()]
    unexpected = [x for x in lines if "is not executable" not in x
                  and not ("Unknown key" in x and ("'RestartSteps'" in x or "'RestartMaxDelaySec'" in x))]
    assert not unexpected, unexpected


def test_beats_touch_the_supervisors_file_and_tell_systemd_at_most_once_a_second_and_the_stop(tmp_path, monkeypatch):
    """fewhug.watchdog as a systemd unit's process sees it: READY=1, WATCHDOG=1 and STOPPING=1 on $NOTIFY_SOCKET (an
    abstract socket here, as systemd gives), the heartbeat file's time moved, no more than once a second."""
    import socket

    from fewhug import watchdog

    name = f"fewhug-test-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind("\0" + name)
        sock.settimeout(10.0)
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        monkeypatch.setenv(watchdog.ENV_FILE, str(tmp_path / "learner.heartbeat"))
        monkeypatch.setattr(watchdog, "_last", 0.0)
        watchdog.ready()
        assert sock.recv(64) == b"READY=1"
        watchdog.beat()
        assert sock.recv(64) == b"WATCHDOG=1"
        first = (tmp_path / "learner.heartbeat").stat().st_mtime_ns
        watchdog.beat()  # within the second: nothing
        sock.settimeout(0.2)
        with pytest.raises(TimeoutError):
            sock.recv(64)
        time.sleep(1.05)
        watchdog.beat()
        sock.settimeout(10.0)
        assert sock.recv(64) == b"WATCHDOG=1"
        assert (tmp_path / "learner.heartbeat").stat().st_mtime_ns > first
        assert (tmp_path / "learner.heartbeat").stat().st_size == 0  # beating, not stopping
        watchdog.stopping()  # the main loop has ended: the supervisor gives it bus.stop_grace_s, not the beat's limit
        assert sock.recv(64) == b"STOPPING=1"
        assert (tmp_path / "learner.heartbeat").read_text() == "stopping\n"


def test_a_beat_from_a_long_phase_moves_the_heartbeat_metric_too(monkeypatch):
    """An evaluation or a selector round beats through fewhug.watchdog alone; the node's heartbeat metric (what
    FewhugHeartbeatStale reads) moves with it."""
    from fewhug import node, watchdog  # noqa: F401 (importing the node base links the metric to the beat)
    from fewhug.bus import metrics

    metrics.HEARTBEAT.set(0.0)
    monkeypatch.setattr(watchdog, "_last", 0.0)
    watchdog.beat()
    assert abs(metrics.HEARTBEAT._value.get() - time.time()) < 60
