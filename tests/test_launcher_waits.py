"""fewhug run's start waits fit a busy machine: a child that is slow to start but alive (its log moves) is waited
for as long as it takes, saying what the launcher waits for; one that hangs silent fails the run in one line.

The children are the real roles of a real ``fewhug run``; what makes one slow or silent is a ``sitecustomize``
module on the children's PYTHONPATH (Python imports it at every start), which this test writes: it makes the
role named in FEWHUG_TEST_SLOW print a line a second for N seconds before starting (a start on a machine so
loaded that importing takes a minute), or stops the role named in FEWHUG_TEST_SILENT (SIGSTOP) at once.
"""

import os
import signal
import subprocess
import sys
import time

import pytest
from helpers import free_endpoint, stop_process, wait_until

SMALL = ["--policy.net.hidden-sizes", "64", "64", "--selector.net.hidden-sizes", "64", "64",
         "--policy.replay-ratio", "20"]

SITECUSTOMIZE = '''
import os, signal, sys, time
_argv = open("/proc/self/cmdline", "rb").read().split(b"\\0")
_role = _argv[3].decode() if len(_argv) > 3 and _argv[1:3] == [b"-m", b"fewhug.cli"] else None
_slow = dict(x.split(":") for x in os.environ.get("FEWHUG_TEST_SLOW", "").split(",") if x)
if _role in _slow:
    for _i in range(int(_slow[_role])):
        print(f"test: {_role} starting slowly, {_i} s", flush=True)
        time.sleep(1.0)
if _role is not None and _role == os.environ.get("FEWHUG_TEST_SILENT"):  # (not the helper pythons: -c ...)
    os.kill(os.getpid(), signal.SIGSTOP)
'''


def _launch(tmp_path, env_extra: dict, *flags: str):
    (tmp_path / "site").mkdir(exist_ok=True)
    (tmp_path / "site" / "sitecustomize.py").write_text(SITECUSTOMIZE)
    path = os.pathsep.join(p for p in (str(tmp_path / "site"), os.environ.get("PYTHONPATH", "")) if p)
    env = {**os.environ, "PYTHONPATH": path, **env_extra}
    err = open(tmp_path / "stderr.txt", "w")
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--actors", "1", "--out", str(tmp_path / "run"),
           "--bus.connect", free_endpoint(), "--no-progress", *SMALL, *flags]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env), tmp_path / "stderr.txt"


def test_a_router_and_gateway_slow_to_start_but_alive_are_waited_for_saying_so(tmp_path):
    """The router takes 40 s to listen (the old limit: 30 s), the gateway 70 s to write OUT/gateway.json (the old
    limit: 60 s), both printing all the while: the run waits, says what for, and goes on."""
    launcher, stderr = _launch(tmp_path, {"FEWHUG_TEST_SLOW": "router:40,gateway:70"}, "--budget-steps", "10000000",
                               "--gateway.enabled", "--gateway.port", "0", "--bus.watchdog-s", "30")
    try:
        assert wait_until(lambda: "label gateway: share" in stderr.read_text() or launcher.poll() is not None, 600,
                          every=0.5), stderr.read_text()[-3000:]
        err = stderr.read_text()
        assert launcher.poll() is None, err[-3000:]
        assert "fewhug run: waiting for the router to listen on tcp/127.0.0.1:" in err, err
        assert f"fewhug run: waiting for the gateway to write {tmp_path / 'run' / 'gateway.json'}" in err, err
        assert "failed" not in err
    finally:
        stop_process(launcher)
    assert launcher.returncode == 130, stderr.read_text()[-3000:]


@pytest.mark.parametrize("role, what", [("router", "listen on tcp/127.0.0.1:"),
                                        ("gateway", "write ")])
def test_a_child_that_hangs_silent_at_start_fails_the_run_in_one_line(tmp_path, role, what):
    """Stopped at its first instruction: no log line, no CPU time, no heartbeat. After bus.watchdog_s (15 s here)
    the run fails with one line saying which child and what it waited for, and stops every process."""
    watchdog_s = 15
    start = time.monotonic()
    launcher, stderr = _launch(tmp_path, {"FEWHUG_TEST_SILENT": role}, "--budget-steps", "10000000",
                               "--gateway.enabled", "--gateway.port", "0", "--bus.watchdog-s", str(watchdog_s))
    try:
        launcher.wait(timeout=600)
    finally:
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGKILL)
            launcher.wait()
    err = stderr.read_text()
    assert launcher.returncode == 1, err[-3000:]
    failed = [x for x in err.splitlines() if x.startswith("fewhug run: failed:")]
    assert len(failed) == 1, err[-3000:]
    assert f"the {role} showed no sign of life for" in failed[0] and f"before it could {what}" in failed[0], failed
    assert f"{role}.log" in failed[0] and "Traceback" not in err
    silent_s = float(failed[0].split("no sign of life for ")[1].split(" s")[0])
    assert watchdog_s <= silent_s <= watchdog_s + 5, failed  # found as soon as the watchdog allows
    assert time.monotonic() - start < 600
