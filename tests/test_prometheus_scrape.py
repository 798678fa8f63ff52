"""A real Prometheus (Debian's) scrapes FewHug processes found the way deploy/prometheus.yml
finds them: liveliness tokens -> OUT/prometheus_targets.json (file-based discovery)."""

import json
import os
import shutil
import subprocess
import sys
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
from helpers import free_endpoint, free_port, wait_until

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
                          (tmp_path / "prometheus_targets.json").read_text(), 30)
        port = free_port()
        # the shipped config, with only its targets file pointed at this run (and faster intervals)
        import yaml

        shipped = yaml.safe_load((Path(__file__).parents[1] / "deploy" / "prometheus.yml").read_text())
        shipped["global"]["scrape_interval"] = "1s"
        shipped["rule_files"] = [str(Path(__file__).parents[1] / "deploy" / "alerts.yml")]  # beside the shipped file
        (job,) = shipped["scrape_configs"]
        job["file_sd_configs"][0].update(files=[str(tmp_path / "prometheus_targets.json")], refresh_interval="1s")
        (tmp_path / "prometheus.yml").write_text(yaml.safe_dump(shipped))
        prom = subprocess.Popen([PROMETHEUS, f"--config.file={tmp_path / 'prometheus.yml'}",
                                 f"--web.listen-address=127.0.0.1:{port}", f"--storage.tsdb.path={tmp_path / 'tsdb'}"],
                                stdout=open(tmp_path / "prometheus.log", "w"), stderr=subprocess.STDOUT)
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
    assert "10 rules found" in proc.stdout + proc.stderr  # the alert rules are loaded by the shipped config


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
