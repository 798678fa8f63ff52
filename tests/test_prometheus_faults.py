"""Debian's Prometheus with the shipped deploy/ files against a live ``fewhug run`` (four rooms, 2 actors):
the shipped config, started as its own comment says, finds the run; and real faults (kill -9 an actor,
SIGSTOP an actor, the labeller, the router, both actors) each raise the alert named for them, which clears
once the fault is over.

The fault test's Prometheus loads the SAME rules as deploy/alerts.yml but for one documented change,
``scaled_for``: every ``for:`` duration divided by ``FOR_SCALE`` (1 m becomes 5 s), so five faults fit in
one short run; expressions, thresholds and ranges stay as shipped. It scrapes and evaluates every second."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
import yaml
from helpers import free_endpoint, free_port, stop_process, wait_until

PROMETHEUS = shutil.which("prometheus")
if PROMETHEUS is None:
    if os.environ.get("FEWHUG_REQUIRE_PROMETHEUS"):
        raise RuntimeError("no prometheus binary; .ci/run installs Debian's prometheus")
    pytest.skip("Debian's prometheus is not installed (apt-get install prometheus)", allow_module_level=True)

DEPLOY = Path(__file__).parents[1] / "deploy"
FOR_SCALE = 12
"""The fault test's rules wait ``for:`` a twelfth of the shipped durations (FewhugProcessDown: 5 s, not 1 m)."""
SLACK_S = 45.0
"""What a busy machine may add to an alert's own delay (scrapes, evaluations, a slow /metrics)."""
RUN_ID = f"faults-{os.getpid()}"  # its own, should another session run this test at the same time
EXPECTED = {("launcher", RUN_ID), ("learner", "learner"), ("selector", "selector"), ("recorder", "recorder"),
            ("labeller", "synthetic-0"), ("actor", "actor-0"), ("actor", "actor-1")}
"""Every process of the run that serves /metrics (the router serves none), by (role, id)."""
RESTART_BACKOFF_S = 12.0
"""The run's bus.restart_backoff_s: a killed actor stays down longer than FewhugProcessDown's scaled ``for:``."""

_DURATION = re.compile(r"(\d+)(ms|s|m|h|d)")
_UNIT_S = {"ms": 0.001, "s": 1, "m": 60, "h": 3600, "d": 86400}


def duration_s(text: str) -> float:
    """Seconds of a Prometheus duration ("1m", "30s", "1h30m")."""
    parts = _DURATION.findall(text)
    assert parts and "".join(n + u for n, u in parts) == text, f"not a Prometheus duration: {text!r}"
    return sum(int(n) * _UNIT_S[u] for n, u in parts)


def scaled_for(rules: dict, factor: int) -> dict:
    """The alert rules with every ``for:`` divided by ``factor`` (in whole milliseconds), nothing else changed."""
    out = json.loads(json.dumps(rules))  # a deep copy
    for group in out["groups"]:
        for rule in group["rules"]:
            if "for" in rule:
                rule["for"] = f"{round(duration_s(rule['for']) * 1000 / factor)}ms"
    return out


def test_the_fault_tests_rules_are_the_shipped_ones_with_for_scaled(tmp_path):
    shipped = yaml.safe_load((DEPLOY / "alerts.yml").read_text())
    scaled = scaled_for(shipped, FOR_SCALE)
    pairs = [(a, b) for ga, gb in zip(shipped["groups"], scaled["groups"], strict=True)
             for a, b in zip(ga["rules"], gb["rules"], strict=True)]
    assert len(pairs) == sum(len(g["rules"]) for g in shipped["groups"]) and [g["name"] for g in shipped["groups"]] \
        == [g["name"] for g in scaled["groups"]]
    for a, b in pairs:
        assert {k: v for k, v in a.items() if k != "for"} == {k: v for k, v in b.items() if k != "for"}
        assert ("for" in a) == ("for" in b)
        if "for" in a:
            assert duration_s(b["for"]) == pytest.approx(duration_s(a["for"]) / FOR_SCALE, abs=0.001)
    assert duration_s("1m") == 60 and duration_s("1h30m") == 5400 and duration_s("7500ms") == 7.5
    with pytest.raises(AssertionError):
        duration_s("1 minute")
    (tmp_path / "alerts.yml").write_text(yaml.safe_dump(scaled))
    check = subprocess.run([shutil.which("promtool") or "promtool", "check", "rules", str(tmp_path / "alerts.yml")],
                           capture_output=True, text=True, timeout=60)
    assert check.returncode == 0, check.stdout + check.stderr


# -- a live run and the Prometheus servers that watch it ------------------------------------------------------
def _get(port: int, path: str):
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as r:
            return json.loads(r.read())["data"]
    except OSError:
        return None


def query(port: int, expr: str) -> list:
    return (_get(port, f"/api/v1/query?query={urllib.parse.quote(expr)}") or {"result": []})["result"]


def alerts(port: int) -> list[dict]:
    """Prometheus's active alerts (pending or firing), each with its labels and state."""
    return (_get(port, "/api/v1/alerts") or {"alerts": []})["alerts"]


def up_targets(port: int) -> set[tuple[str, str]]:
    return {(s["metric"]["role"], s["metric"]["id"]) for s in query(port, f'up{{run="{RUN_ID}"}}')
            if s["value"][1] == "1"}


def start_prometheus(cwd: Path, args: list[str], port: int) -> subprocess.Popen:
    """Debian's Prometheus with ``args`` in ``cwd``, once it answers on ``port`` as itself (the port was free
    when picked: another process may have taken it since)."""
    prom = subprocess.Popen([PROMETHEUS, *args], cwd=cwd, stdout=open(cwd / "prometheus.log", "w"),
                            stderr=subprocess.STDOUT)
    config = next(a.removeprefix("--config.file=") for a in args if a.startswith("--config.file="))
    assert wait_until(lambda: prom.poll() is None and (_get(port, "/api/v1/status/flags") or {}).get("config.file")
                      == config or prom.poll() is not None, 120, every=0.5) and prom.poll() is None, \
        (cwd / "prometheus.log").read_text()[-2000:]
    return prom


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A live ``fewhug run`` in a checkout-like folder: its OUT is ``ROOT/runs/four_rooms``, the path the shipped
    prometheus.yml names (relative to ROOT/deploy). Yields ROOT; stops the run after the module's tests."""
    root = tmp_path_factory.mktemp("checkout")
    out = root / "runs" / "four_rooms"
    launcher = subprocess.Popen(
        [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "2", "--budget-steps",
         "10000000", "--full-budget", "--eval-every-steps", "10000000", "--out", str(out), "--bus.connect",
         free_endpoint(), "--bus.run-id", RUN_ID, "--bus.restart-backoff-s", str(RESTART_BACKOFF_S), "--no-progress",
         "--policy.net.hidden-sizes", "64", "64", "--selector.net.hidden-sizes", "64", "64"],
        stdout=subprocess.DEVNULL, stderr=open(root / "run.log", "w"))
    try:
        yield root
    finally:
        stop_process(launcher, grace_s=180)


def _log(root: Path) -> str:
    return (root / "run.log").read_text()[-3000:]


def test_the_shipped_config_started_as_its_comment_says_finds_every_process(run):
    """``prometheus --config.file=deploy/prometheus.yml`` from the checkout (the command in its comment, on a
    free port) reads the run's targets from runs/four_rooms, with the shipped files byte for byte."""
    (run / "deploy").mkdir()
    for name in ("prometheus.yml", "alerts.yml"):
        shutil.copyfile(DEPLOY / name, run / "deploy" / name)
    (command,) = [line.removeprefix("#").strip() for line in (DEPLOY / "prometheus.yml").read_text().splitlines()
                  if line.removeprefix("#").strip().startswith("prometheus ")]
    port = free_port()
    args = command.replace("127.0.0.1:9090", f"127.0.0.1:{port}").split()
    assert args[0] == "prometheus" and f"--web.listen-address=127.0.0.1:{port}" in args, command
    prom = start_prometheus(run, args[1:], port)
    try:
        assert wait_until(lambda: up_targets(port) >= EXPECTED, 400, every=1.0), \
            (sorted(up_targets(port)), _log(run), (run / "prometheus.log").read_text()[-2000:])
        assert discovered(run) == sorted(EXPECTED)  # each once
        rules = _get(port, "/api/v1/rules")["groups"]
        assert {r["name"] for g in rules for r in g["rules"]} >= {"FewhugProcessDown", "FewhugRouterDown"}
    finally:
        stop_process(prom)


def discovered(run: Path) -> list[tuple[str, str]]:
    """(role, id) of every target in the run's discovery file, in order."""
    groups = json.loads((run / "runs" / "four_rooms" / "prometheus_targets.json").read_text())
    return sorted((g["labels"]["role"], g["labels"]["id"]) for g in groups)


def _pid(run: Path, child: str) -> int:
    return json.loads((run / "runs" / "four_rooms" / "pids.json").read_text())[child]


def _matches(alert: dict, name: str, labels: dict) -> bool:
    return alert["labels"]["alertname"] == name and all(alert["labels"].get(k) == v for k, v in labels.items())


class Faults:
    """Inject a fault, wait for its alert to fire and, once the fault is over, to clear; keep the times."""

    def __init__(self, run: Path, port: int):
        self.run, self.port = run, port
        self.times: dict[str, tuple[float, float]] = {}  # fault -> (seconds to fire, seconds to clear)

    def active(self, name: str, labels: dict, state: str | None = None) -> bool:
        seen = alerts(self.port)
        return any(_matches(a, name, labels) and state in (None, a["state"]) for a in seen)

    def expect(self, fault: str, name: str, labels_each: list[dict], fire_within: float, start, end,
               clear_within: float = 120.0, meanwhile=None) -> None:
        """``start()`` the fault; every ``labels_each`` alert ``name`` must fire within ``fire_within`` s (then
        ``meanwhile()``, checks while the fault lasts); then ``end()`` it (or None: it ends by itself) and each
        must clear (neither pending nor firing) within ``clear_within`` s."""
        t0 = time.monotonic()
        start()
        try:
            for labels in labels_each:
                assert wait_until(lambda: self.active(name, labels, "firing"), fire_within, every=0.5), \
                    f"{fault}: {name} {labels} did not fire within {fire_within:.0f} s; active: {alerts(self.port)}"
            fired = time.monotonic() - t0
            if meanwhile is not None:
                meanwhile()
        finally:
            if end is not None:
                end()
        t1 = time.monotonic()
        for labels in labels_each:
            assert wait_until(lambda: not self.active(name, labels), clear_within, every=0.5), \
                f"{fault}: {name} {labels} still active {clear_within:.0f} s after; {alerts(self.port)}"
        self.times[fault] = (round(fired, 1), round(time.monotonic() - t1, 1))


def _signal(run: Path, children: list[str], sig: int):
    pids = [_pid(run, child) for child in children]
    return lambda: [os.kill(pid, sig) for pid in pids]


def test_each_fault_fires_its_alert_and_clears_after(run):
    """In sequence, in one run: kill -9 actor-0 (the supervisor restarts it after RESTART_BACKOFF_S at a new
    port: the alert clears), SIGSTOP actor-1, the labeller, the router and both actors (SIGCONT clears). A
    stopped process's scrape times out (up == 0); a stalled router is seen by the launcher after the 10 s
    session lease. No target leaves the discovery file, and no heartbeat gets old enough for the shipped
    FewhugHeartbeatStale (its threshold and its for:, unscaled: a slow loop turn is not a hung one)."""
    rules = scaled_for(yaml.safe_load((DEPLOY / "alerts.yml").read_text()), FOR_SCALE)
    for_s = {r["alert"]: duration_s(r.get("for", "0s")) for g in rules["groups"] for r in g["rules"]}
    (run / "faults").mkdir()
    (run / "faults" / "alerts.yml").write_text(yaml.safe_dump(rules))
    config = yaml.safe_load((DEPLOY / "prometheus.yml").read_text())
    config["global"].update(scrape_interval="1s", evaluation_interval="1s")
    config["scrape_configs"][0]["file_sd_configs"][0].update(
        files=[str(run / "runs" / "four_rooms" / "prometheus_targets.json")], refresh_interval="1s")
    (run / "faults" / "prometheus.yml").write_text(yaml.safe_dump(config))  # rule_files: alerts.yml beside it
    port = free_port()
    prom = start_prometheus(run / "faults", ["--config.file=prometheus.yml", f"--web.listen-address=127.0.0.1:{port}",
                                             f"--storage.tsdb.path={run / 'faults' / 'tsdb'}"], port)
    faults = Faults(run, port)
    try:
        assert wait_until(lambda: up_targets(port) >= EXPECTED, 400, every=1.0), (sorted(up_targets(port)), _log(run))
        fresh = f'time() - fewhug_heartbeat_timestamp_seconds{{run="{RUN_ID}"}} < 60'  # every process's, the launcher's
        assert wait_until(lambda: {(s["metric"]["role"], s["metric"]["id"]) for s in query(port, fresh)} == EXPECTED,
                          60, every=1.0), query(port, f'fewhug_heartbeat_timestamp_seconds{{run="{RUN_ID}"}}')
        assert not faults.active("FewhugProcessDown", {}, "firing")
        t_healthy = time.monotonic()

        down, scrape = for_s["FewhugProcessDown"], 2.0  # a scrape fails (refused, or a 1 s timeout)
        faults.expect("kill -9 actor-0", "FewhugProcessDown", [{"id": "actor-0"}], down + scrape + SLACK_S,
                      _signal(run, ["actor-0"], signal.SIGKILL), None, clear_within=RESTART_BACKOFF_S + 240)
        for child, labels in (("actor-1", {"id": "actor-1"}), ("labeller", {"role": "labeller", "id": "synthetic-0"})):
            faults.expect(f"SIGSTOP {child}", "FewhugProcessDown", [labels], down + scrape + SLACK_S,
                          _signal(run, [child], signal.SIGSTOP), _signal(run, [child], signal.SIGCONT))
        def every_process_still_a_target_and_up() -> None:  # a router stall no longer empties the targets
            assert discovered(run) == sorted(EXPECTED)
            assert not faults.active("FewhugProcessDown", {}, "firing")

        lease = 10.0
        faults.expect("SIGSTOP the router", "FewhugRouterDown", [{"run": RUN_ID}],
                      lease + for_s["FewhugRouterDown"] + SLACK_S, _signal(run, ["router"], signal.SIGSTOP),
                      _signal(run, ["router"], signal.SIGCONT), meanwhile=every_process_still_a_target_and_up)
        faults.expect("SIGSTOP both actors", "FewhugProcessDown", [{"id": "actor-0"}, {"id": "actor-1"}],
                      down + scrape + SLACK_S, _signal(run, ["actor-0", "actor-1"], signal.SIGSTOP),
                      _signal(run, ["actor-0", "actor-1"], signal.SIGCONT))
        assert discovered(run) == sorted(EXPECTED)
        (stale,) = [r for g in yaml.safe_load((DEPLOY / "alerts.yml").read_text())["groups"] for r in g["rules"]
                    if r["alert"] == "FewhugHeartbeatStale"]
        fires_at = float(re.fullmatch(r".*> (\d+)", stale["expr"].strip())[1]) + duration_s(stale["for"])
        oldest = query(port, f'max_over_time((time() - fewhug_heartbeat_timestamp_seconds{{run="{RUN_ID}"}})'
                             f'[{time.monotonic() - t_healthy:.0f}s:1s])')
        assert len(oldest) >= len(EXPECTED) and all(float(s["value"][1]) < fires_at for s in oldest), oldest
        print("oldest heartbeat (s):", {s["metric"]["id"]: round(float(s["value"][1]), 1) for s in oldest})
        print("seconds to fire, to clear:", faults.times)
    finally:
        for child in ("actor-0", "actor-1", "labeller", "router"):  # nothing left stopped, whatever failed
            try:
                os.kill(_pid(run, child), signal.SIGCONT)
            except (OSError, KeyError, ValueError):
                pass
        stop_process(prom)
