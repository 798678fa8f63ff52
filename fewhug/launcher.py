"""``fewhug run``: router, learner, selector, K actors, a synthetic labeller and the recorder
(or, with ``--gateway.enabled``, the label gateway and synthetic annotators using its HTTP API).

Each is its own process (``python -m fewhug.cli <role> --config OUT/run_config.json``),
so the same commands start any of them on another machine against the same router.
Children get SIGTERM if the launcher dies for any reason (Linux parent-death signal),
and Ctrl-C / SIGTERM on the launcher stops them all; no orphans.
"""

from __future__ import annotations

import ctypes
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from tqdm import tqdm

from fewhug.config import TrainConfig, to_dict

PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass  # not Linux: Ctrl-C / SIGTERM handling below still stops the children


def _endpoint_host_port(endpoint: str) -> tuple[str, int]:
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit():
        raise ValueError(f"bus.connect: expected tcp/HOST:PORT, got {endpoint!r}")
    return host, int(port)


def _wait_for_port(host: str, port: int, timeout: float, proc: subprocess.Popen) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"the router exited with code {proc.returncode}; is {host}:{port} already in use?")
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"the router did not listen on {host}:{port} within {timeout:.0f} s")


class Launcher:
    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.out = Path(cfg.out)
        self.children: dict[str, subprocess.Popen] = {}
        self.logs = self.out / "logs"

    def spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        log = open(self.logs / f"{name}.log", "w")
        proc = subprocess.Popen([sys.executable, "-m", "fewhug.cli", *args], stdout=log, stderr=subprocess.STDOUT,
                                preexec_fn=_die_with_parent)
        self.children[name] = proc
        tmp = self.out / "pids.json.tmp"  # written whole, then renamed: readers never see half a file
        tmp.write_text(json.dumps({n: p.pid for n, p in self.children.items()}))
        tmp.replace(self.out / "pids.json")
        return proc

    def stop_all(self, grace: float = 5.0) -> None:
        """Workers first, then the recorder (so it keeps their last messages), then the router."""
        last = ("recorder", "router")
        workers = [n for n in self.children if n not in last]
        for group in (workers, ["recorder"], ["router"]):
            procs = [self.children[n] for n in group if n in self.children]
            for proc in procs:
                if proc.poll() is None:
                    proc.terminate()
            end = time.monotonic() + grace
            for proc in procs:
                try:
                    proc.wait(timeout=max(end - time.monotonic(), 0.01))
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()

    def run(self) -> dict:
        cfg = self.cfg
        self.logs.mkdir(parents=True, exist_ok=True)
        config_path = self.out / "run_config.json"
        config_path.write_text(json.dumps(to_dict(cfg), indent=2))
        common = ["--config", str(config_path)]
        host, port = _endpoint_host_port(cfg.bus.connect)

        def on_signal(signum, frame):
            raise KeyboardInterrupt

        previous = signal.signal(signal.SIGTERM, on_signal)
        try:
            router = self.spawn("router", ["router", "--listen", cfg.bus.connect, *common])
            _wait_for_port(host, port, 15.0, router)
            if cfg.bus.record:
                self.spawn("recorder", ["record", *common, "--dir", str(self.out / "mcap")])
            learner = self.spawn("learner", ["learner", *common])
            self.spawn("selector", ["selector", "serve", *common])
            if cfg.gateway.enabled:  # labels come through the web gateway (people and/or synthetic annotators)
                (self.out / "gateway.json").unlink(missing_ok=True)  # not a previous run's URLs
                self.spawn("gateway", ["gateway", *common])
                if cfg.method == "fewhug" and cfg.gateway.synthetic_annotators > 0:
                    self.spawn("annotate", ["annotate", *common, "--count", str(cfg.gateway.synthetic_annotators)])
                self._announce_gateway()
            elif cfg.method == "fewhug":
                self.spawn("labeller", ["labeller", *common, "--id", "synthetic-0"])
            for i in range(cfg.bus.actors):
                self.spawn(f"actor-{i}", ["actor", *common, "--id", f"actor-{i}", "--index", str(i)])
            self._watch(learner)
        finally:
            self.stop_all()
            signal.signal(signal.SIGTERM, previous)
        summary_path = self.out / "summary.json"
        if learner.returncode != 0 or not summary_path.exists():
            raise RuntimeError(f"the learner failed (exit {learner.returncode}); see {self.logs / 'learner.log'}")
        return json.loads(summary_path.read_text())

    def _announce_gateway(self, timeout_s: float = 60.0) -> None:
        """Wait for the gateway's URLs and print the link to share and the admin page."""
        path = self.out / "gateway.json"
        end = time.monotonic() + timeout_s
        while not path.exists():
            proc = self.children["gateway"]
            if proc.poll() is not None:
                raise RuntimeError(f"the gateway exited with code {proc.returncode}; see {self.logs / 'gateway.log'}")
            if time.monotonic() > end:
                raise RuntimeError(f"the gateway wrote no {path} within {timeout_s:.0f} s")
            time.sleep(0.1)
        info = json.loads(path.read_text())
        print(f"label gateway: share {info['invite_url']}\n  admin page: {info['admin_url']}\n"
              f"  answers are stored in {info['db']}", file=sys.stderr, flush=True)

    def write_scrape_targets(self, bus) -> None:
        """Prometheus file_sd targets from the liveliness tokens (every process advertises its port)."""
        groups: dict[str, list[str]] = {}
        for role, ident, port in bus.alive(timeout=0.5):
            if port:
                groups.setdefault(role, []).append(f"127.0.0.1:{port}")
        targets = [{"targets": sorted(t), "labels": {"role": role, "run": self.cfg.bus.run_id}}
                   for role, t in sorted(groups.items())]
        tmp = self.out / "prometheus_targets.json.tmp"
        tmp.write_text(json.dumps(targets, indent=2))
        tmp.replace(self.out / "prometheus_targets.json")

    def _watch(self, learner: subprocess.Popen) -> None:
        """Live progress from the learner's metrics until it exits; a dead helper stops the run."""
        from fewhug.bus.session import bus_from_config

        bus = bus_from_config(self.cfg.bus)
        try:
            self._watch_loop(learner, bus)
        finally:
            bus.close()

    def _watch_loop(self, learner: subprocess.Popen, bus) -> None:
        metrics = self.out / "metrics.jsonl"
        last_targets = 0.0
        bar = tqdm(total=self.cfg.budget_steps, unit="step", disable=not self.cfg.progress, dynamic_ncols=True,
                   desc=f"run {self.cfg.env}/{self.cfg.method} x{self.cfg.bus.actors}", mininterval=1.0)
        seen = 0
        while learner.poll() is None:
            for name, proc in self.children.items():
                if name != "learner" and proc.poll() not in (None, 0):
                    raise RuntimeError(f"{name} exited with code {proc.returncode}; see {self.logs / (name + '.log')}")
            if metrics.exists():
                lines = metrics.read_text().splitlines()
                if len(lines) > seen:
                    row = json.loads(lines[-1])
                    bar.update(row["env_steps"] - bar.n)
                    bar.set_postfix_str(f"success {row['success_rate']:.2f} labels {row['labels_used']} "
                                        f"policy v{row['policy_version']} selector v{row['selector_version']} "
                                        f"lag {row.get('mean_policy_lag', 0)} {row['steps_per_s']:.0f} steps/s")
                    seen = len(lines)
            if time.monotonic() - last_targets > 2.0:
                self.write_scrape_targets(bus)
                last_targets = time.monotonic()
            time.sleep(0.5)
        bar.close()
