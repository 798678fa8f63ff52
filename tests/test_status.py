"""Status that tells the truth (issue 39): summary.json says ``stopped`` with a reason for every run not ended by
its own target or budget, whoever writes it last; its counts are the latest even before the first evaluation; a
standalone learner does not claim a labeller it never used; the plots are written on every stop; the operator
commands say in one line what is wrong with their credentials, and each describes itself."""

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request

import pytest
from helpers import free_endpoint, metrics_rows, process_gone, run_pids, stop_process, wait_until

from fewhug.bus import access
from fewhug.cli import parse_train_args
from fewhug.reporting import RunReport

SMALL = ["--policy.net.hidden-sizes", "64", "64", "--selector.net.hidden-sizes", "64", "64",
         "--policy.replay-ratio", "20"]


def _learner_metric(out, name: str) -> int:
    """A metric of the learner's /metrics (its port from the launcher's Prometheus targets); 0 if not there."""
    from prometheus_client.parser import text_string_to_metric_families

    try:
        groups = json.loads((out / "prometheus_targets.json").read_text())
        target = next(g["targets"][0] for g in groups if g["labels"]["role"] == "learner")
        with urllib.request.urlopen(f"http://{target}/metrics", timeout=2.0) as r:
            text = r.read().decode()
    except (OSError, ValueError, StopIteration):
        return 0
    return int(sum(s.value for f in text_string_to_metric_families(text) for s in f.samples
                   if s.name == name))


def _run(tmp_path, *flags):
    out, err = tmp_path / "run", open(tmp_path / "stderr.txt", "w")
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--actors", "1", "--out", str(out), "--bus.connect",
           free_endpoint(), "--no-progress", *SMALL, *flags]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err), out, tmp_path / "stderr.txt"


# -- who writes it last -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("streak, full_budget, env_steps, status", [
    (2, False, 1000, "completed"),  # its target, twice in a row
    (2, True, 1000, "stopped"),     # at the target, but told to use the whole budget
    (0, False, 5000, "completed"),  # its budget
    (1, False, 1000, "stopped")])   # neither: stopped from outside
def test_the_learners_summary_says_what_ended_the_run_from_its_counts(tmp_path, streak, full_budget, env_steps,
                                                                      status):
    cfg = parse_train_args(["--out", str(tmp_path), "--budget-steps", "5000", *(["--full-budget"] * full_budget)])
    report = RunReport(cfg, [], None)
    report.at_target_streak = streak
    ending = report.ending(env_steps)
    assert ending["status"] == status and ending["reason"]
    if status == "stopped":
        assert ending["reason"] == f"stopped at {env_steps} of 5000 env steps, before its target or budget"


def test_a_run_whose_launcher_is_killed_says_stopped_with_a_reason(tmp_path):
    """kill -9 of the launcher: nobody writes after the learner (stopped by its parent-death SIGTERM), so its own
    summary must say stopped, not completed at a fraction of the budget."""
    launcher, out, stderr = _run(tmp_path, "--budget-steps", "10000000", "--eval-every-steps", "500")
    try:
        assert wait_until(lambda: metrics_rows(out), 600, every=0.5), stderr.read_text()[-3000:]
        learner = run_pids(out)["learner"]
        launcher.send_signal(signal.SIGKILL)
        launcher.wait()
        assert wait_until(lambda: process_gone(learner), 120)
    finally:
        stop_process(launcher)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "stopped" and summary["env_steps"] < 10_000_000, summary
    assert summary["reason"] == f"stopped at {summary['env_steps']} of 10000000 env steps, before its target or budget"


def test_a_standalone_learner_stopped_by_ctrl_c_says_stopped_and_claims_no_labeller(tmp_path):
    """`fewhug learner` on its own (a labeller is another process, here a noisy one): Ctrl-C is a stop, not a
    completion, and its summary does not claim the labeller of its own config ("perfect")."""
    endpoint, out = free_endpoint(), tmp_path / "out"
    common = ["--bus.connect", endpoint, "--bus.run-id", "standalone", "--bus.open-bus", "--out", str(out), *SMALL]
    router = subprocess.Popen([sys.executable, "-m", "fewhug.cli", "router", "--listen", endpoint, *common],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    labeller = learner = None
    try:
        labeller = subprocess.Popen([sys.executable, "-m", "fewhug.cli", "labeller", "--profile", "noisy", *common],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        beat = tmp_path / "learner.heartbeat"  # its main loop runs once it beats (fewhug.watchdog)
        with open(tmp_path / "learner.log", "w") as log:
            learner = subprocess.Popen([sys.executable, "-m", "fewhug.cli", "learner", *common], stdout=log,
                                       stderr=subprocess.STDOUT, env={**os.environ, "FEWHUG_WATCHDOG_FILE": str(beat)})
        assert wait_until(lambda: beat.exists() or learner.poll() is not None, 300, every=0.2)
        assert learner.poll() is None, (tmp_path / "learner.log").read_text()[-3000:]
        learner.send_signal(signal.SIGINT)
        learner.wait(timeout=180)
    finally:
        for proc in (learner, labeller, router):
            stop_process(proc)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "stopped", summary
    assert summary["reason"].startswith("stopped at 0 of ") and summary["labeller"] is None, summary


# -- the counts and the plots of a stop --------------------------------------------------------------------------

def _stop_with_the_learner_held(launcher, out, sig) -> None:
    """Stop the run with ``sig`` while its learner is held (SIGSTOP): it cannot write its summary or plots, and is
    killed after bus.stop_grace_s."""
    os.kill(run_pids(out)["learner"], signal.SIGSTOP)
    launcher.send_signal(sig)
    launcher.wait(timeout=180)


def test_an_early_ctrl_c_reports_the_env_steps_taken_in_before_any_evaluation(tmp_path):
    """Ctrl-C before the first evaluation, with a learner that cannot write its summary (stopped, then killed
    after bus.stop_grace_s): the launcher's summary has the env steps of the learner's last status, not 0."""
    launcher, out, stderr = _run(tmp_path, "--budget-steps", "10000000", "--eval-every-steps", "1000000",
                                 "--bus.stop-grace-s", "3")
    try:
        assert wait_until(lambda: _learner_metric(out, "fewhug_env_steps_total") > 0, 600, every=0.5), \
            stderr.read_text()[-3000:]
        version = _learner_metric(out, "fewhug_policy_version")
        taken = _learner_metric(out, "fewhug_env_steps_total")
        # weights published since: each is followed at once by a status, which counts at least those steps
        assert wait_until(lambda: _learner_metric(out, "fewhug_policy_version") > version, 300, every=0.2)
        _stop_with_the_learner_held(launcher, out, signal.SIGINT)
    finally:
        stop_process(launcher)
    assert launcher.returncode == 130, stderr.read_text()[-3000:]
    assert not metrics_rows(out)  # no evaluation happened
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "stopped" and summary["reason"] == "the launcher was stopped by SIGINT", summary
    assert summary["env_steps"] >= taken > 0, (summary, taken)
    assert summary["labeller"] == "perfect"  # the one fewhug run started


def test_ctrl_c_after_an_evaluation_gives_the_learner_time_for_its_summary_and_plots(tmp_path):
    """The learner is slow to stop (held stopped 8 s after the Ctrl-C, beyond the 5 s it used to get): it still
    writes its summary and every plot before the launcher ends."""
    launcher, out, stderr = _run(tmp_path, "--budget-steps", "10000000", "--eval-every-steps", "500")
    try:
        assert wait_until(lambda: metrics_rows(out), 600, every=0.5), stderr.read_text()[-3000:]
        learner = run_pids(out)["learner"]
        os.kill(learner, signal.SIGSTOP)
        launcher.send_signal(signal.SIGINT)
        time.sleep(8.0)  # the point of the test: longer than the old grace
        os.kill(learner, signal.SIGCONT)
        launcher.wait(timeout=300)
    finally:
        stop_process(launcher)
    assert launcher.returncode == 130, stderr.read_text()[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert "best_success_rate" in summary and summary["status"] == "stopped", summary  # the learner's own
    for plot in ("learning_curve.png", "oracle_heatmap.png"):
        assert (out / "plots" / plot).stat().st_size > 0, plot


def test_a_learner_killed_before_its_plots_still_leaves_the_learning_curve(tmp_path):
    """A learner that never stops cleanly (stopped, killed after bus.stop_grace_s): the launcher draws the learning
    curve from metrics.jsonl."""
    launcher, out, stderr = _run(tmp_path, "--budget-steps", "10000000", "--eval-every-steps", "500",
                                 "--bus.stop-grace-s", "3")
    try:
        assert wait_until(lambda: metrics_rows(out), 600, every=0.5), stderr.read_text()[-3000:]
        _stop_with_the_learner_held(launcher, out, signal.SIGTERM)
    finally:
        stop_process(launcher)
    assert launcher.returncode == 130, stderr.read_text()[-3000:]
    assert (out / "plots" / "learning_curve.png").stat().st_size > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "stopped" and summary["reason"] == "the launcher was stopped by SIGTERM", summary
    assert summary["env_steps"] >= metrics_rows(out)[-1]["env_steps"]


# -- the operator commands ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("command", [["actor", "status"], ["actor", "pause"], ["selector", "list"],
                                     ["selector", "pin", "1"], ["selector", "weight", "synthetic-0", "0.5"]])
def test_an_operator_command_given_credentials_without_its_line_says_so_in_one_line(tmp_path, command):
    path = tmp_path / "credentials.json"
    access.write_credentials(path, access.one_host_per_id(["actor-0"], ["synthetic-0"]))
    data = json.loads(path.read_text())
    del data["operator"]
    path.write_text(json.dumps(data))
    proc = subprocess.run([sys.executable, "-m", "fewhug.cli", *command, "--bus.credentials", str(path),
                           "--bus.connect", free_endpoint()], capture_output=True, text=True, timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"fewhug {' '.join(command[:2])}: error: the credentials file {path} holds no "
                               "password for 'operator' (it has "), lines


@pytest.mark.parametrize("action", ["status", "pause", "resume", "estop", "clear", "reset-done"])
def test_each_actor_control_describes_itself(action):
    proc = subprocess.run([sys.executable, "-m", "fewhug.cli", "actor", action, "--help"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert f"usage: fewhug actor {action}" in proc.stdout and "Operator control of a run's actors" in proc.stdout
    assert "Train a goal-conditioned policy" not in proc.stdout


# -- a full OUT ----------------------------------------------------------------------------------------------------

@pytest.fixture
def small_out(tmp_path):
    """OUT on a 64 MiB tmpfs (root only: `mount -t tmpfs`), unmounted afterwards."""
    mount = tmp_path / "disk"
    mount.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(mount)], capture_output=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({proc.stderr.decode().strip()})")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def _fill(disk) -> None:
    """Write a filler file until the disk is full."""
    with open(disk / "filler", "wb") as f:
        try:
            while True:
                f.write(b"\0" * 2**20)
                f.flush()
        except OSError:
            pass


def test_a_run_whose_out_fills_up_ends_in_one_line_with_a_summary(tmp_path, small_out):
    """OUT fills up after the first evaluation (the learner's checkpoint, metrics and summary cannot be written):
    the launcher does not crash; the run ends, stopped or failed, with at most one 'failed' line, no traceback on
    the launcher's stderr, and a summary.json (written into the room set aside at the start)."""
    out, err_path = small_out / "run", tmp_path / "stderr.txt"
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--actors", "1", "--out", str(out), "--bus.connect",
           free_endpoint(), "--no-progress", "--bus.no-record", "--budget-steps", "10000000", "--eval-every-steps",
           "500", "--bus.restart-limit", "1", "--bus.restart-backoff-s", "0.5", *SMALL]
    with open(err_path, "w") as err:
        launcher = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
    try:
        assert wait_until(lambda: metrics_rows(out), 600, every=0.5), err_path.read_text()[-3000:]
        _fill(small_out)
        rows = len(metrics_rows(out))
        # what a full OUT leads to: the learner fails to write and dies (then the run fails), or it goes on
        # without its rows; either way no evaluation row is written any more
        ended = wait_until(lambda: launcher.poll() is not None, 120, every=0.5)
        if not ended:
            assert len(metrics_rows(out)) <= rows + 1
            launcher.send_signal(signal.SIGINT)
        launcher.wait(timeout=300)
    finally:
        stop_process(launcher)
    err = err_path.read_text()
    assert "Traceback" not in err, err[-3000:]
    assert len([x for x in err.splitlines() if x.startswith("fewhug run: failed:")]) <= 1, err[-3000:]
    assert launcher.returncode in (1, 130), err[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] in ("failed", "stopped") and summary["reason"], summary
    assert summary["env_steps"] > 0, summary
