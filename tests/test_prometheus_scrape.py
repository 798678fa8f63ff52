"""A real Prometheus (Debian's) scrapes FewHug processes found the way deploy/prometheus.yml
finds them: liveliness tokens -> OUT/prometheus_targets.json (file-based discovery)."""

import json
import os
import re
import shutil
import subprocess
import sys
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
from helpers import free_endpoint, free_port, stop_process, wait_until

from fewhug.bus.session import bus_from_config
from fewhug.cli import parse_train_args
from fewhug.launcher import Launcher

PROMETHEUS = shutil.which("prometheus")
if PROMETHEUS is None:
    if os.environ.get("FEWHUG_REQUIRE_PROMETHEUS"):
        raise RuntimeError("no prometheus binary; .ci/run installs Debian's prometheus")
    pytest.skip("Debian's prometheus is not installed (apt-get install prometheus)", allow_module_level=True)


def prom_query(port: int, expr: str) -> list:
    url = f"http://127.0.0.1:{port}/api/v1/query?query={urllib.parse.quote(expr)}"
    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return json.loads(r.read())["data"]["result"]
    except OSError:
        return []


def _start_prometheus(tmp_path: Path, targets: Path):
    """Debian's Prometheus on a free port with the shipped config, only its targets file pointed at
    ``targets`` and 1 s intervals (the alert rules beside it loaded too). Returns (process, port)."""
    import yaml

    port = free_port()
    deploy = Path(__file__).parents[1] / "deploy"
    shipped = yaml.safe_load((deploy / "prometheus.yml").read_text())
    shipped["global"].update(scrape_interval="1s", evaluation_interval="1s")
    shipped["rule_files"] = [str(deploy / "alerts.yml")]  # beside the shipped file
    (job,) = shipped["scrape_configs"]
    job["file_sd_configs"][0].update(files=[str(targets)], refresh_interval="1s")
    (tmp_path / "prometheus.yml").write_text(yaml.safe_dump(shipped))
    prom = subprocess.Popen([PROMETHEUS, f"--config.file={tmp_path / 'prometheus.yml'}",
                             f"--web.listen-address=127.0.0.1:{port}", f"--storage.tsdb.path={tmp_path / 'tsdb'}"],
                            stdout=open(tmp_path / "prometheus.log", "w"), stderr=subprocess.STDOUT)
    return prom, port


def test_prometheus_scrapes_the_gateway_found_by_liveliness(tmp_path):
    endpoint = free_endpoint()
    flags = ["--bus.connect", endpoint, "--bus.run-id", "prom", "--out", str(tmp_path)]
    cfg = parse_train_args(flags)
    router = bus_from_config(cfg.bus, mode="router", listen=endpoint)
    client = bus_from_config(cfg.bus)
    gateway = subprocess.Popen([sys.executable, "-m", "fewhug.cli", "gateway", *flags, "--gateway.port", "0"],
                               stdout=open(tmp_path / "gateway.log", "w"), stderr=subprocess.STDOUT)
    prom = None
    try:
        launcher = Launcher(cfg)
        assert wait_until(lambda: launcher.write_scrape_targets(client) or "gateway" in
                          (tmp_path / "prometheus_targets.json").read_text(), 120)  # its start imports torch
        prom, port = _start_prometheus(tmp_path, tmp_path / "prometheus_targets.json")
        # the gateway's own series, labelled with its role by the discovery file, scraped for real
        assert wait_until(lambda: prom_query(port, 'fewhug_heartbeat_timestamp_seconds{role="gateway"}'), 60), \
            Path(tmp_path / "prometheus.log").read_text()[-2000:]
        up = prom_query(port, 'up{job="fewhug", role="gateway"}')
        assert up and up[0]["value"][1] == "1" and up[0]["metric"]["run"] == "prom"
        assert prom_query(port, "fewhug_gateway_queue_depth")  # the gateway's metrics, not only the defaults
        gateway.kill()  # a dead process shows as down within a few scrapes
        gateway.wait()
        assert wait_until(lambda: (prom_query(port, 'up{role="gateway"}') or [{"value": [0, "1"]}])[0]["value"][1]
                          == "0", 30)
    finally:
        for proc in (prom, gateway):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
        client.close()
        router.close()


def test_every_process_seen_stays_a_target_at_its_latest_port(tmp_path):
    """Discovery remembers each process for the run's life: one whose token lapses (dead, hung) stays a
    target so Prometheus reads up == 0; a restarted one (a new token, a new port) replaces its former port;
    one process (the launcher, whose own token Zenoh answers twice) is one target."""
    endpoint = free_endpoint()
    cfg = parse_train_args(["--bus.connect", endpoint, "--bus.run-id", "disc", "--out", str(tmp_path)])
    router = bus_from_config(cfg.bus, mode="router", listen=endpoint)
    launcher_bus, actor, labeller = (bus_from_config(cfg.bus) for _ in range(3))
    restarted = None
    launcher = Launcher(cfg)

    def targets() -> list[tuple[str, str, str]]:
        launcher.write_scrape_targets(launcher_bus)
        groups = json.loads((tmp_path / "prometheus_targets.json").read_text())
        return sorted((g["labels"]["role"], g["labels"]["id"], *g["targets"]) for g in groups)

    try:
        launcher_bus.declare_alive("launcher", "disc", 1000)
        actor.declare_alive("actor", "actor-0", 1001)
        labeller.declare_alive("labeller", "synthetic-0", 1002)
        expected = [("actor", "actor-0", "127.0.0.1:1001"), ("labeller", "synthetic-0", "127.0.0.1:1002"),
                    ("launcher", "disc", "127.0.0.1:1000")]
        assert wait_until(lambda: targets() == expected, 60), targets()
        labeller.close()  # its token lapses: it stays a target (its scrape will fail: up == 0)
        actor.close()
        assert wait_until(lambda: ("actor", "actor-0", 1001) not in launcher_bus.alive(timeout=0.5), 60)
        assert targets() == expected
        restarted = bus_from_config(cfg.bus)  # actor-0's next life, at another port
        restarted.declare_alive("actor", "actor-0", 1003)
        expected[0] = ("actor", "actor-0", "127.0.0.1:1003")
        assert wait_until(lambda: targets() == expected, 60), targets()
    finally:
        for bus in (restarted, actor, labeller, launcher_bus, router):
            if bus is not None:
                bus.close()


def _promtool() -> str:
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip("promtool comes with Debian's prometheus")
    return promtool


def test_the_shipped_prometheus_config_and_alert_rules_are_valid():
    deploy = Path(__file__).parents[1] / "deploy"
    proc = subprocess.run([_promtool(), "check", "config", str(deploy / "prometheus.yml")], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    import yaml

    rules = sum(len(g["rules"]) for g in yaml.safe_load((deploy / "alerts.yml").read_text())["groups"])
    assert f"{rules} rules found" in proc.stdout + proc.stderr  # the alert rules are loaded by the shipped config


def test_every_alert_fires_on_its_unit_test_series():
    """promtool's unit tests (deploy/alerts_test.yml): each alert fires where it should, with its labels
    and rendered summary, and not on the healthy neighbour series."""
    deploy = Path(__file__).parents[1] / "deploy"
    proc = subprocess.run([_promtool(), "test", "rules", "alerts_test.yml"], cwd=deploy, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    import yaml

    rules = {r["alert"] for g in yaml.safe_load((deploy / "alerts.yml").read_text())["groups"] for r in g["rules"]}
    tested = {t["alertname"] for case in yaml.safe_load((deploy / "alerts_test.yml").read_text())["tests"]
              for t in case["alert_rule_test"] if t.get("exp_alerts")}
    assert rules == tested, f"alerts without a firing test: {sorted(rules - tested)}"


DASHBOARD = Path(__file__).parents[1] / "deploy" / "grafana-dashboard.json"
_SELECTOR = re.compile(r"\b(fewhug_[a-z_]+|up)\{([^}]*)\}")


_LEGEND_LABEL = re.compile(r"\{\{([a-zA-Z_][a-zA-Z0-9_]*)\}\}")
TARGET_LABELS = {"job", "instance", "role", "id", "run"}
"""The labels Prometheus gives every FewHug series: its job and instance, and the discovery file's."""


def test_every_dashboard_legend_names_labels_its_series_carry():
    """Legends are Grafana templates: ``{{id}}`` and nothing else in braces (``{{{{id}}}}``, a Python format
    escape, would show as is), each naming a label of the panel's series: the target labels or the metric's."""
    from fewhug.bus import metrics

    label_names = {m._name: set(m._labelnames) for role in metrics.BY_ROLE for m in (*metrics.COMMON,
                                                                                     *metrics.BY_ROLE[role])}
    panels = json.loads(DASHBOARD.read_text())["panels"]
    for panel in panels:
        for target in panel.get("targets", []):
            legend = target["legendFormat"]
            assert not set("{}") & set(_LEGEND_LABEL.sub("", legend)), (panel["title"], legend)
            named = {name.removesuffix("_bucket").removesuffix("_total")
                     for name, _ in _SELECTOR.findall(target["expr"])}
            carried = TARGET_LABELS.union(*(label_names.get(n, set()) for n in named))
            assert set(_LEGEND_LABEL.findall(legend)) <= carried, (panel["title"], legend, sorted(carried))


def _dashboard_exprs(run: str) -> list[tuple[str, str]]:
    """(panel title, PromQL) of every dashboard target, with the run variable set and every actor chosen."""
    panels = json.loads(DASHBOARD.read_text())["panels"]
    return [(p["title"], t["expr"].replace("$run", run).replace("$actor", ".*"))
            for p in panels for t in p.get("targets", [])]


def test_every_dashboard_expression_returns_the_owning_roles_series_in_a_live_run(tmp_path):
    """A real Prometheus, loading the shipped prometheus.yml (pointed at this run's targets file), scrapes
    a live ``fewhug run`` with the label gateway and a synthetic annotator. Every expression of the shipped
    dashboard returns data, and every metric selector that names a role returns series of that role only,
    of a metric that role's registry serves (no zeros exported by other roles)."""

    from fewhug.bus import metrics

    out, run_id = tmp_path / "run", "promrun"
    launcher = subprocess.Popen(
        [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "2", "--budget-steps", "200000",
         "--eval-every-steps", "1000", "--out", str(out), "--bus.connect", free_endpoint(), "--bus.run-id", run_id,
         "--gateway.enabled", "--gateway.port", "0", "--no-progress", "--policy.net.hidden-sizes", "64", "64",
         "--selector.net.hidden-sizes", "64", "64", "--policy.replay-ratio", "20"],
        stdout=subprocess.DEVNULL, stderr=open(tmp_path / "run.log", "w"))
    prom = None
    try:
        prom, port = _start_prometheus(tmp_path, out / "prometheus_targets.json")
        roles = {"learner", "selector", "actor", "gateway", "recorder", "launcher"}
        assert wait_until(lambda: {s["metric"].get("role") for s in prom_query(port, f'up{{run="{run_id}"}}')
                                   if s["value"][1] == "1"} >= roles, 240), (tmp_path / "run.log").read_text()[-3000:]

        exprs = _dashboard_exprs(run_id)
        empty = set(range(len(exprs)))

        def all_return_data() -> bool:
            for i in list(empty):
                if prom_query(port, exprs[i][1]):
                    empty.discard(i)
            return not empty

        assert wait_until(all_return_data, 240), \
            "panels without data: " + "; ".join(f"{exprs[i][0]}: {exprs[i][1]}" for i in sorted(empty))
        # every metric a panel reads comes only from the roles that own it (a process exports its own role's
        # metrics, never zeros of another's): queried without the panel's role matcher
        owners: dict = {}
        for role in metrics.BY_ROLE:
            for m in (*metrics.COMMON, *metrics.BY_ROLE[role]):
                owners.setdefault(m._name.removesuffix("_total"), set()).add(role)
        for title, expr in exprs:
            for name, matchers in _SELECTOR.findall(expr):
                if name == "up":
                    continue
                base = name.removesuffix("_bucket").removesuffix("_total")
                assert base in owners, f"{title}: {name} is no FewHug metric"
                series = prom_query(port, f'{name}{{run="{run_id}"}}')
                roles_seen = {s["metric"]["role"] for s in series}
                assert series and roles_seen <= owners[base], (title, name, roles_seen, owners[base])
                role = re.search(r'role="([a-z]+)"', matchers)
                assert role is None or role[1] in roles_seen, (title, name, "the panel's role exports none")
    finally:
        stop_process(launcher)
        stop_process(prom)
