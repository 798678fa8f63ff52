"""``fewhug run``: router, learner, selector, K actors, a synthetic labeller and the recorder
(or, with ``--gateway.enabled``, the label gateway and synthetic annotators using its HTTP API).

Each is its own process (``python -m fewhug.cli <role> --config OUT/run_config.json``),
so the same commands start any of them on another machine against the same router.
Children get SIGTERM if the launcher dies for any reason (Linux parent-death signal),
and Ctrl-C / SIGTERM on the launcher stops them all; no orphans.

The launcher is also the run's supervisor: a role that dies (non-zero exit or a signal) is
restarted after a backoff, at most ``bus.restart_limit`` times per ``bus.restart_window_s``;
the learner comes back with ``--bus.resume``. The run goes on meanwhile. Only a role past its
limit stops the run (status ``failed``, exit 1). ``summary.json`` says ``status`` and ``restarts``.
"""

from __future__ import annotations

import collections
import ctypes
import json
import logging
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from tqdm import tqdm

from fewhug.atomic import write_json
from fewhug.bus import metrics
from fewhug.bus.access import one_host_per_id, read_credentials, write_credentials
from fewhug.config import ConfigError, TrainConfig, to_dict
from fewhug.service import EXIT_FATAL

log = logging.getLogger("fewhug.launcher")

PR_SET_PDEATHSIG = 1
LABELLER_ID = "synthetic-0"
"""The id of the synthetic labeller a run without the gateway starts."""


def die_with_parent() -> None:
    """SIGTERM to this process when its parent dies (Linux), so no child outlives its launcher."""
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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_port(host: str, port: int, timeout: float, proc: subprocess.Popen) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RunFailed(f"the router exited with code {proc.returncode}; is {host}:{port} already in use?")
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise RunFailed(f"the router did not listen on {host}:{port} within {timeout:.0f} s")


def _scrape(port: int) -> list:
    """The samples a process's /metrics serves on ``port`` (empty if it does not answer)."""
    from prometheus_client.parser import text_string_to_metric_families

    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=0.5) as r:
            text = r.read().decode()
    except OSError:
        return []
    return [s for fam in text_string_to_metric_families(text) for s in fam.samples]


def _router_connected(bus) -> bool:
    """Whether the bus session is linked to a router now (a stalled router is dropped after the session lease)."""
    return any(True for _ in bus.session.info.routers_zid())


class RunFailed(RuntimeError):
    """The run could not go on (a role past its restart limit, a router that cannot bind)."""


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"signal {-code} ({signal.Signals(-code).name})"
        except ValueError:
            return f"signal {-code}"
    return f"exit code {code}"


class Child:
    """One supervised role: how to start it, its process, and its recent restarts."""

    def __init__(self, name: str, args: list[str], module: str = "fewhug.cli"):
        self.name, self.args, self.module = name, args, module  # python -m MODULE ARGS
        self.proc: subprocess.Popen | None = None
        self.restart_times: collections.deque[float] = collections.deque()
        self.restarts = 0
        self.restart_at: float | None = None  # when a pending restart is due


class Launcher:
    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.out = Path(cfg.out)
        self.children: dict[str, Child] = {}
        self.logs = self.out / "logs"
        self.status = "completed"
        self.reason: str | None = None
        self._said: set[tuple[int, str]] = set()  # (learner pid, kind) of the learner problems said (learner_problems)
        self.targets: dict[tuple[str, str], int] = {}
        """(role, id) -> the metrics port of that process's latest life: a Prometheus target while the run lives."""
        self._ports_seen: set[tuple[str, str, int]] = set()  # every (role, id, port) a liveliness token carried

    # -- processes -------------------------------------------------------------------
    def spawn(self, name: str, args: list[str], module: str = "fewhug.cli") -> subprocess.Popen:
        restart = name in self.children
        child = self.children[name] if restart else Child(name, args, module)
        self.children[name] = child
        metrics.RESTARTS.labels(name)  # 0 from the start, so the dashboard's restarts panel has a series
        # a restart appends, so the log keeps what the role's previous life wrote (why it died)
        # 0600: a role's log can hold a secret (the gateway's admin link)
        path = self.logs / f"{name}.log"
        log = os.fdopen(os.open(path, os.O_WRONLY | os.O_CREAT | (os.O_APPEND if restart else os.O_TRUNC), 0o600), "w")
        os.chmod(path, 0o600)  # (a log a former run left readable)
        child.proc = subprocess.Popen([sys.executable, "-m", child.module, *child.args], stdout=log,
                                      stderr=subprocess.STDOUT, preexec_fn=die_with_parent)
        log.close()
        write_json(self.out / "pids.json", {n: c.proc.pid for n, c in self.children.items() if c.proc})
        return child.proc

    def stop_all(self, grace: float = 5.0) -> None:
        """Workers first, then the recorder (so it keeps their last messages), then the router."""
        last = ("recorder", "router")
        workers = [n for n in self.children if n not in last]
        for group in (workers, ["recorder"], ["router"]):
            procs = [self.children[n].proc for n in group if n in self.children and self.children[n].proc]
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

    def supervise(self, now: float | None = None) -> None:
        """Restart what died (after its backoff); raise RunFailed for a role past its limit.

        A role that exits 0 decided to stop (an actor told to by the learner): it is not restarted. One that
        exits ``EXIT_FATAL`` (3) stops the run: restarting it would not help (``bus.record_errors stop``)."""
        bus = self.cfg.bus
        now = time.monotonic() if now is None else now
        for child in self.children.values():
            code = child.proc.poll() if child.proc else None
            if code is None or code == 0:
                continue
            if code == EXIT_FATAL:  # the role asked for the run to stop (a recording that cannot be written)
                raise RunFailed(f"{child.name} stopped the run (exit {code}); see {self.logs / (child.name + '.log')}")
            if child.restart_at is None:  # just found dead
                while child.restart_times and now - child.restart_times[0] > bus.restart_window_s:
                    child.restart_times.popleft()
                log_file = self.logs / f"{child.name}.log"
                if len(child.restart_times) >= bus.restart_limit:
                    raise RunFailed(f"{child.name} died ({_describe_exit(code)}) {len(child.restart_times) + 1} "
                                    f"times in {bus.restart_window_s:.0f} s, past bus.restart_limit "
                                    f"{bus.restart_limit}; see {log_file}")
                delay = min(bus.restart_backoff_s * 2 ** len(child.restart_times), 30.0)
                child.restart_at = now + delay
                print(f"fewhug run: {child.name} died ({_describe_exit(code)}), log {log_file}; restart "
                      f"{child.restarts + 1} in {delay:.1f} s", file=sys.stderr, flush=True)
            if now >= child.restart_at:
                child.restart_at = None
                child.restart_times.append(now)
                child.restarts += 1
                metrics.RESTARTS.labels(child.name).inc()
                if child.name == "learner" and "--bus.resume" not in child.args:
                    child.args = [*child.args, "--bus.resume"]  # back from its checkpoint and the recording
                self.spawn(child.name, child.args, child.module)

    # -- the run ---------------------------------------------------------------------
    def run(self) -> dict:
        cfg = self.cfg
        self.logs.mkdir(parents=True, exist_ok=True)
        self.logs.chmod(0o700)  # the roles' logs are the operator's only
        # runs never mix: a free port and a unique run id unless told otherwise, and the router checked
        if cfg.bus.connect is None:
            cfg.bus.connect = f"{'tls' if cfg.bus.tls_dir else 'tcp'}/127.0.0.1:{_free_port()}"
        if cfg.bus.run_id is None:
            cfg.bus.run_id = f"run-{secrets.token_hex(4)}"
        actor_ids = [f"actor-{i}" for i in range(cfg.bus.actors)]  # a restarted actor keeps its id
        labeller_ids = [LABELLER_ID] if cfg.method == "fewhug" and not cfg.gateway.enabled else []
        for field in ("credentials", "tls_dir"):  # absolute in run_config.json: other commands join from anywhere
            if getattr(cfg.bus, field):
                setattr(cfg.bus, field, str(Path(getattr(cfg.bus, field)).resolve()))
        if cfg.bus.tls_dir and not cfg.bus.credentials:  # certificates are named after the users of a file
            raise ConfigError("bus.tls_dir: give the --bus.credentials FILE the certificates were made with "
                              "(fewhug credentials FILE --tls DIR --actor-host HOST:actor-0,...)")
        if cfg.bus.credentials is None and not cfg.bus.open_bus:  # each role its own user, each actor its own
            path = (self.out / "credentials.json").resolve()
            write_credentials(path, one_host_per_id(actor_ids, labeller_ids))
            cfg.bus.credentials = str(path)
        elif cfg.bus.credentials:  # the user's: each process started here must find its user in it, before any is
            creds = read_credentials(cfg.bus.credentials)
            roles = ["launcher", "learner", "selector", *(["recorder"] if cfg.bus.record else []),
                     *(["gateway"] if cfg.gateway.enabled else [])]
            for role, ident in [(r, None) for r in roles] + [("actor", a) for a in actor_ids] + \
                    [("labeller", i) for i in labeller_ids]:
                creds.login(role, ident)  # CredentialsError (fewhug run: error: ...) names what is missing
        host, port = _endpoint_host_port(cfg.bus.connect)
        if not cfg.bus.resume:
            self._set_aside_previous_state()
        config_path = self.out / "run_config.json"
        write_json(config_path, to_dict(cfg))
        common = ["--config", str(config_path)]
        nonce = secrets.token_hex(8)
        print(f"fewhug run: router {cfg.bus.connect}, run id {cfg.bus.run_id}; other commands join with "
              f"--config {config_path}", file=sys.stderr, flush=True)
        (self.out / "summary.json").unlink(missing_ok=True)  # never a previous run's

        def on_signal(signum, frame):
            raise KeyboardInterrupt

        # SIGINT too, explicitly: a launcher started in the background inherits SIGINT ignored (Python then
        # installs no KeyboardInterrupt), and Ctrl-C or a supervisor's SIGINT must still stop the run
        previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            router = self.spawn("router", ["router", "--listen", cfg.bus.connect, "--nonce", nonce, *common])
            _wait_for_port(host, port, 30.0, router)
            self._check_own_router(nonce)
            if cfg.bus.record:
                self.spawn("recorder", ["record", *common, "--dir", str(self.out / "mcap")])
            if cfg.bus.learners > 1:  # data-parallel (learner/group.py): torchrun starts, watches and stops the
                # group as one role; a member that dies ends the group, and the supervisor restarts it whole
                self.spawn("learner", ["--standalone", "--nproc-per-node", str(cfg.bus.learners), "--max-restarts",
                                       "0", "-m", "fewhug.cli", "learner", *common], module="torch.distributed.run")
            else:
                self.spawn("learner", ["learner", *common])
            self.spawn("selector", ["selector", "serve", *common])
            if cfg.gateway.enabled:  # labels come through the web gateway (people and/or synthetic annotators)
                (self.out / "gateway.json").unlink(missing_ok=True)  # not a previous run's URLs
                self.spawn("gateway", ["gateway", *common])
                if cfg.method == "fewhug" and cfg.gateway.synthetic_annotators > 0:
                    self.spawn("annotate", ["annotate", *common, "--count", str(cfg.gateway.synthetic_annotators)])
                self._announce_gateway()
            elif labeller_ids:
                self.spawn("labeller", ["labeller", *common, "--id", LABELLER_ID])
            for i, actor_id in enumerate(actor_ids):
                self.spawn(actor_id, ["actor", *common, "--id", actor_id, "--index", str(i)])
            self._watch()
        except KeyboardInterrupt:
            self.status = "stopped"
            raise
        except RunFailed as e:
            self.status, self.reason = "failed", str(e)
        finally:
            self.stop_all()
            self._write_targets([])  # the run is over: none of its processes is expected up any more
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            summary = self._final_summary()
        if self.status == "failed":
            raise RunFailed(self.reason)
        return summary

    def _set_aside_previous_state(self) -> None:
        """A new run in an old OUT: the old recording and selector state are moved aside (never deleted),
        so a restarted learner or selector of this run resumes from this run's state only."""
        stamp = time.strftime("%Y%m%d-%H%M%S")
        old_recording = sorted((self.out / "mcap").glob("*.mcap")) + sorted((self.out / "mcap").glob("*.crashed"))
        if old_recording:
            aside = self.out / "mcap" / f"previous-{stamp}"
            aside.mkdir(parents=True, exist_ok=True)
            for path in old_recording:
                path.rename(aside / path.name)
        for name in ("selector.sqlite", "selector.sqlite-wal", "selector.sqlite-shm", "checkpoint.pt",
                     "checkpoint.prev.pt"):
            if (self.out / name).exists():
                (self.out / name).rename(self.out / f"{name}.previous-{stamp}")

    def _check_own_router(self, nonce: str, timeout_s: float = 30.0) -> None:
        """The router on our address must be the one we started: another process may hold the port, in
        which case ours exits (it cannot listen) and whatever answers there is not ours (or refuses us)."""
        from fewhug.bus.session import bus_from_config

        router, end, bus = self.children["router"].proc, time.monotonic() + timeout_s, None
        try:
            while time.monotonic() < end:
                if router.poll() is not None:
                    raise RunFailed(f"the router could not listen on {self.cfg.bus.connect} (exit {router.returncode})"
                                    f"; is the address in use? see {self.logs / 'router.log'}")
                if bus is None:
                    try:
                        bus = bus_from_config(self.cfg.bus, connect_timeout_s=2.0, identity="launcher")
                    except Exception:  # what listens there does not speak Zenoh, or not to our credentials
                        time.sleep(0.2)
                        continue
                if ("router", nonce, None) in bus.alive(timeout=0.5):
                    return
                time.sleep(0.1)
            raise RunFailed(f"the router at {self.cfg.bus.connect} is not this run's (another process listens there)")
        finally:
            if bus is not None:
                bus.close()

    def _final_summary(self) -> dict:
        """The learner's summary (if it wrote one) with the run's status and restarts, written atomically."""
        path = self.out / "summary.json"
        summary = {}
        if path.exists():
            try:
                summary = json.loads(path.read_text())
            except ValueError:
                summary = {}
        learner = self.children.get("learner")
        if self.status == "completed" and (not summary or learner is None or learner.proc.returncode != 0):
            self.status = "failed"
            self.reason = self.reason or f"the learner wrote no summary; see {self.logs / 'learner.log'}"
        if not summary:  # what the metrics say so far, so a failed or stopped run still reports
            rows = [json.loads(x) for x in (self.out / "metrics.jsonl").read_text().splitlines() if x.strip()] \
                if (self.out / "metrics.jsonl").exists() else []
            last = rows[-1] if rows else {}
            summary = {"env": self.cfg.env, "method": self.cfg.method, "seed": self.cfg.seed,
                       "env_steps": last.get("env_steps", 0), "labels_used": last.get("labels_used", 0),
                       "final_success_rate": last.get("success_rate")}
        if summary.get("status") == "stopped" and self.status == "completed":
            self.status = "stopped"  # the learner was stopped before its target or budget
        summary.update(status=self.status, reason=self.reason,
                       restarts={n: c.restarts for n, c in self.children.items() if c.restarts})
        try:
            write_json(path, summary)
        except OSError as e:
            print(f"fewhug run: could not write {path}: {e}", file=sys.stderr, flush=True)
        return summary

    def _announce_gateway(self, timeout_s: float = 60.0) -> None:
        """Wait for the gateway's URLs and print the link to share and the admin page."""
        path = self.out / "gateway.json"
        end = time.monotonic() + timeout_s
        while not path.exists():
            proc = self.children["gateway"].proc
            if proc.poll() is not None:
                raise RunFailed(f"the gateway exited with code {proc.returncode}; see {self.logs / 'gateway.log'}")
            if time.monotonic() > end:
                raise RunFailed(f"the gateway wrote no {path} within {timeout_s:.0f} s")
            time.sleep(0.1)
        info = json.loads(path.read_text())
        print(f"label gateway: share {info['invite_url']}\n  admin page: {info['admin_url']}\n"
              f"  answers are stored in {info['db']}", file=sys.stderr, flush=True)

    def write_scrape_targets(self, bus) -> list[tuple[str, str, int | None]]:
        """Prometheus file_sd targets, one group per process ever seen on the bus (its liveliness token carries its
        metrics port), labelled with its role, its id (actor-0, synthetic-0, ...) and the run. A process stays a
        target while the run lives: one that dies or hangs loses its token, but Prometheus keeps scraping its
        port and reads ``up == 0`` (FewhugProcessDown); a restarted one is scraped at its new port. Returns the
        processes alive now (role, id, metrics port)."""
        alive = bus.alive(timeout=0.5)
        for role, ident, port in alive:
            if port and (role, ident, port) not in self._ports_seen:  # a new life (the first, or a restart)
                self._ports_seen.add((role, ident, port))
                self.targets[(role, ident)] = port
        run = self.cfg.bus.run_id or "default"
        self._write_targets([{"targets": [f"127.0.0.1:{port}"], "labels": {"role": role, "id": ident, "run": run}}
                             for (role, ident), port in sorted(self.targets.items())])
        return alive

    def _write_targets(self, groups: list[dict]) -> None:
        try:
            write_json(self.out / "prometheus_targets.json", groups)
        except OSError as e:  # a full disk must not end the run; the next write tries again
            log.warning("could not write the Prometheus targets: %s", e)

    def recording_problems(self, alive) -> str:
        """What the recorder's own metrics say went wrong ("" if nothing): write errors, lost messages."""
        from prometheus_client.parser import text_string_to_metric_families

        port = next((p for role, _, p in alive if role == "recorder" and p), None)
        if port is None:
            return ""
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=0.5) as r:
                text = r.read().decode()
        except OSError:
            return ""
        values = {s.name: s.value for fam in text_string_to_metric_families(text) for s in fam.samples}
        errors = int(values.get("fewhug_recorder_write_errors_total", 0))
        lost = int(values.get("fewhug_recorder_lost_total", 0))
        return ", ".join(x for x in (f"{errors} write errors" if errors else "", f"{lost} lost" if lost else "") if x)

    def learner_problems(self, alive) -> list[str]:
        """What the learner's own metrics say it refused or could not read, each said once per learner life:
        a checkpoint refused (and what it resumed from), a recording it could not read all of, training slices
        undone for non-finite weights."""
        from fewhug.checkpoint import refusal_line
        from fewhug.replay import unread_line

        port = next((p for role, ident, p in alive if role == "learner" and ident == "learner" and p), None)
        samples = _scrape(port) if port else []
        if not samples:
            return []
        value = {(s.name, tuple(sorted(s.labels.items()))): s.value for s in samples}

        def total(name: str) -> int:
            return int(sum(v for (n, _), v in value.items() if n == name))

        refused = [(dict(labels)["file"], dict(labels)["reason"]) for (name, labels), v in value.items()
                   if name == "fewhug_learner_checkpoints_refused_total" and v > 0]
        source = next((dict(labels)["source"] for (name, labels), v in value.items()
                       if name == "fewhug_learner_resumed_from" and v == 1), "recording")
        unread = [total(f"fewhug_learner_resume_{what}_total") for what in
                  ("unread_trajectories", "unread_env_steps", "files_cut_short", "damaged_chunks")]
        undone = total("fewhug_learner_nonfinite_refused_total")
        found = {"checkpoint": f"the learner {refusal_line(refused, source)}" if refused else "",
                 "recording": f"the learner's resume {unread_line(*unread)}" if any(unread) else "",
                 "nonfinite": f"the learner undid {undone} training slices that left its weights not finite (its "
                              f"last good state put back, nothing non-finite published)" if undone else ""}
        life = self.children["learner"].proc.pid
        lines = [line for kind, line in found.items() if line and (life, kind) not in self._said]
        self._said |= {(life, kind) for kind, line in found.items() if line}
        return lines

    def _watch(self) -> None:
        """Live progress from the learner's metrics and supervision until the learner finishes."""
        from fewhug.builder import env_info, make_env, run_spec
        from fewhug.service import Service

        # its progress line believes no junk; it hears no weights, so no networks (torch) are built here
        spec = run_spec(self.cfg, env_info(make_env(self.cfg), self.cfg.seed), weights=False)
        with Service(self.cfg, "launcher", self.cfg.bus.run_id or "default", spec=spec) as service:
            service.announce()
            self._watch_loop(service.bus)

    def _watch_loop(self, bus) -> None:
        """Supervise the children until the learner is done; the progress line follows the learner's status
        (env steps taken in, last success, labels and versions), so it moves between evaluations."""
        from fewhug.bus.codec import LearnerStatus
        from fewhug.reporting import RUN_BAR_FORMAT, progress_text

        latest: dict = {}
        bus.subscribe(bus.keys.learner_status,
                      lambda key, msg: latest.update(status=msg) if isinstance(msg, LearnerStatus) else None)
        last_targets = 0.0
        recording = ""  # what is wrong with the recording, shown on the progress line
        bar = tqdm(total=self.cfg.budget_steps, unit="step", unit_scale=True, disable=not self.cfg.progress,
                   dynamic_ncols=True, mininterval=1.0, desc=f"{self.cfg.env} x{self.cfg.bus.actors}",
                   bar_format=RUN_BAR_FORMAT)
        learner = self.children["learner"]
        while not (learner.proc.poll() == 0):
            metrics.HEARTBEAT.set(time.time())  # the launcher's own loop turns (FewhugHeartbeatStale reads it)
            metrics.ROUTER_CONNECTED.set(_router_connected(bus))  # 0: the router gone (FewhugRouterDown)
            self.supervise()
            status = latest.get("status")
            if status is not None and status.env_steps != bar.n:
                text = progress_text(status.success_rate, status.labels_used, status.policy_version,
                                     status.selector_version)
                bar.set_postfix_str(f"{text} REC: {recording}" if recording else text, refresh=False)
                bar.update(status.env_steps - bar.n)
            if time.monotonic() - last_targets > 2.0:
                alive = self.write_scrape_targets(bus)
                problems = self.recording_problems(alive) if self.cfg.bus.record else ""
                if problems and not recording:  # once when it starts, not at every count
                    print(f"fewhug run: the recording has {problems}; see {self.logs / 'recorder.log'}",
                          file=sys.stderr, flush=True)
                recording = problems
                for line in self.learner_problems(alive):
                    print(f"fewhug run: {line}; see {self.logs / 'learner.log'}", file=sys.stderr, flush=True)
                last_targets = time.monotonic()
            time.sleep(0.2)
        bar.close()
