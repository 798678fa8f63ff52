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
import os
import resource
import secrets
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from tqdm import tqdm

from fewhug import watchdog
from fewhug.atomic import write_json
from fewhug.bus import metrics
from fewhug.bus.access import one_host_per_id, read_credentials, write_credentials
from fewhug.config import ConfigError, TrainConfig, to_dict
from fewhug.node import EXIT_FATAL

PR_SET_PDEATHSIG = 1
LABELLER_ID = "synthetic-0"
"""The id of the synthetic labeller a run without the gateway starts."""


RESERVE = ".summary-reserve"
RESERVE_BYTES = 256 * 1024  # summary.json is ~2-5 KB; its temporary copy and the learning curve's plot fit too


def die_with_parent() -> None:
    """SIGTERM to this process when its parent dies (Linux), so no child outlives its launcher."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass  # not Linux: Ctrl-C / SIGTERM handling below still stops the children


def _child_setup() -> None:
    """In each child before it starts: it dies with the launcher, and a role killed for hanging (SIGABRT) leaves
    the stacks of its threads in its log (faulthandler) but no core file."""
    die_with_parent()
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))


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


def _main_thread_cpu(pid: int) -> int:
    """Clock ticks of CPU time the main thread of process ``pid`` has used (0 if it cannot be read)."""
    try:
        fields = Path(f"/proc/{pid}/task/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12])  # utime, stime
    except (OSError, IndexError, ValueError):
        return 0


def _mtime(path: Path) -> float | None:
    try:
        return path.stat().st_mtime
    except OSError:
        return None


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


class Child:
    """One supervised role: how to start it, its process, its recent restarts and its signs of life."""

    def __init__(self, name: str, args: list[str], module: str = "fewhug.cli", watched: bool = True):
        self.name, self.args, self.module = name, args, module  # python -m MODULE ARGS
        self.watched = watched
        """Its main loop beats a heartbeat (fewhug.watchdog) the supervisor checks (not the annotators: no role)."""
        self.proc: subprocess.Popen | None = None
        self.restart_times: collections.deque[float] = collections.deque()
        self.restarts = 0
        self.restart_at: float | None = None  # when a pending restart is due
        self.log = self.beat_file = Path()  # set by Launcher.spawn
        self.beaten = False  # this life has beaten its heartbeat at least once
        self.first_beat_at = 0.0  # when it was first seen to (monotonic)
        self.sign: tuple = ()  # what last showed this life alive, and when (monotonic)
        self.sign_at = 0.0
        self.hung: str | None = None  # why this life was killed as hung ("31 s without a heartbeat")
        self.kill_at: float | None = None  # SIGKILL then, if a hung life did not end on SIGABRT
        self.longest_gap_s = 0.0  # the longest time between two heartbeats seen, over every life

    def started(self, proc: subprocess.Popen) -> None:
        """A new life: nothing seen of it yet."""
        self.proc, self.beaten, self.hung, self.kill_at = proc, False, None, None
        self.sign, self.sign_at = (), time.monotonic()

    def silence(self, now: float) -> float:
        """Seconds this life has shown no sign of life. Once it beats, only the heartbeat counts (the main loop
        beats it; a thread serving /metrics does not); before its first beat, its log growing or its main
        thread's CPU time moving count too (a start importing torch or reading a recording)."""
        beat = _mtime(self.beat_file)
        if beat is not None and not self.beaten:
            self.beaten, self.first_beat_at = True, now
        sign = (beat,) if self.beaten else (beat, _size(self.log), _main_thread_cpu(self.proc.pid if self.proc else 0))
        if sign != self.sign:
            if self.beaten and len(self.sign) == 1:
                self.longest_gap_s = max(self.longest_gap_s, now - self.sign_at)
            self.sign, self.sign_at = sign, now
        return now - self.sign_at

    def stopping(self) -> bool:
        """Its main loop has ended: what is left (a summary, plots, closing) ends the process (``watchdog.stopping``
        writes the heartbeat file)."""
        return _size(self.beat_file) > 0


class Launcher:
    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.out = Path(cfg.out)
        self.children: dict[str, Child] = {}
        self.logs = self.out / "logs"
        self.status = "completed"
        self.reason: str | None = None
        self.latest: dict = {}
        """The learner's latest status heard on the bus ("status": LearnerStatus): the counts a summary falls back
        on before the learner's first evaluation."""
        self._said: set[tuple[int, str]] = set()  # (learner pid, kind) of the learner problems said (learner_problems)
        self.targets: dict[tuple[str, str], int] = {}
        """(role, id) -> the metrics port of that process's latest life: a Prometheus target while the run lives."""
        self._ports_seen: set[tuple[str, str, int]] = set()  # every (role, id, port) a liveliness token carried
        # when the recording's problems were last said and last changed, and whether their end was said
        self._recording_said_at = self._recording_changed_at = 0.0
        self._recording_quiet = False
        self._out_full_said_at = 0.0  # when a failed write in OUT was last said

    # -- processes -------------------------------------------------------------------
    def spawn(self, name: str, args: list[str], module: str = "fewhug.cli", watched: bool = True) -> subprocess.Popen:
        restart = name in self.children
        child = self.children[name] if restart else Child(name, args, module, watched)
        self.children[name] = child
        metrics.RESTARTS.labels(name)  # 0 from the start, so the dashboard's restarts panel has a series
        # a restart appends, so the log keeps what the role's previous life wrote (why it died)
        # 0600: a role's log can hold a secret (the gateway's admin link)
        path = child.log = self.logs / f"{name}.log"
        log = os.fdopen(os.open(path, os.O_WRONLY | os.O_CREAT | (os.O_APPEND if restart else os.O_TRUNC), 0o600), "w")
        os.chmod(path, 0o600)  # (a log a former run left readable)
        child.beat_file = self.logs / f"{name}.heartbeat"  # touched by the child's main loop (fewhug.watchdog)
        child.beat_file.unlink(missing_ok=True)  # this life has not beaten yet
        child.started(subprocess.Popen([sys.executable, "-m", child.module, *child.args], stdout=log,
                                       stderr=subprocess.STDOUT, preexec_fn=_child_setup,
                                       env={**os.environ, watchdog.ENV_FILE: str(child.beat_file)}))
        log.close()
        try:
            write_json(self.out / "pids.json", {n: c.proc.pid for n, c in self.children.items() if c.proc})
        except OSError as e:  # a full OUT: the run goes on (pids.json is for the operator's tools)
            self._say_out_full(e)
        return child.proc

    def stop_all(self, grace: float = 5.0) -> None:
        """Workers first, then the recorder (so it keeps their last messages), then the router. The learner has
        ``bus.stop_grace_s`` for its summary and plots (and gives itself as long once its loop ends: ``Node.run``)."""
        last = ("recorder", "router")
        workers = [n for n in self.children if n not in last]
        for group in (workers, ["recorder"], ["router"]):
            procs = [(n, self.children[n].proc) for n in group if n in self.children and self.children[n].proc]
            for _, proc in procs:
                if proc.poll() is None:
                    proc.terminate()
            start = time.monotonic()
            for name, proc in procs:
                end = start + (self.cfg.bus.stop_grace_s + grace if name == "learner" else grace)
                try:
                    proc.wait(timeout=max(end - time.monotonic(), 0.01))
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()

    def supervise(self, now: float | None = None, but: str | None = None) -> None:
        """Restart what died or hung (after its backoff); raise RunFailed for a role past its limit. ``but``: a
        child this leaves alone (one whose start the launcher is waiting for: ``wait_for_start``).

        A role that exits 0 decided to stop (an actor told to by the learner): it is not restarted. One that
        exits ``EXIT_FATAL`` (3) stops the run: restarting it would not help (``bus.record_errors stop``). One
        silent for ``bus.watchdog_s`` is hung: killed (``kill_hung``), then restarted as if it had died."""
        bus = self.cfg.bus
        now = time.monotonic() if now is None else now
        for child in self.children.values():
            if child.name == but:
                continue
            code = child.proc.poll() if child.proc else None
            if code is None:
                self.kill_hung(child, now)
                continue
            if child.hung is None and code == 0:
                continue
            if child.hung is None and code == EXIT_FATAL:  # the role asked for the run to stop (a recording
                # that cannot be written)
                raise RunFailed(f"{child.name} stopped the run (exit {code}); see {child.log}")
            if child.restart_at is None:  # just found dead
                while child.restart_times and now - child.restart_times[0] > bus.restart_window_s:
                    child.restart_times.popleft()
                what = f"hung ({child.hung})" if child.hung is not None else f"died ({_describe_exit(code)})"
                if len(child.restart_times) >= bus.restart_limit:
                    raise RunFailed(f"{child.name} {what} {len(child.restart_times) + 1} times in "
                                    f"{bus.restart_window_s:.0f} s, past bus.restart_limit {bus.restart_limit}; "
                                    f"see {child.log}")
                delay = min(bus.restart_backoff_s * 2 ** len(child.restart_times), 30.0)
                child.restart_at = now + delay
                print(f"fewhug run: {child.name} {what}, log {child.log}; restart {child.restarts + 1} in "
                      f"{delay:.1f} s", file=sys.stderr, flush=True)
            if now >= child.restart_at:
                child.restart_at = None
                child.restart_times.append(now)
                child.restarts += 1
                metrics.RESTARTS.labels(child.name).inc()
                if child.name == "learner" and "--bus.resume" not in child.args:
                    child.args = [*child.args, "--bus.resume"]  # back from its checkpoint and the recording
                self.spawn(child.name, child.args, child.module, child.watched)

    def kill_hung(self, child: Child, now: float) -> None:
        """Kill a child silent for longer than ``bus.watchdog_s`` (``Child.silence``), or still there
        ``bus.stop_grace_s`` after its main loop ended (``Child.stopping``: its summary and plots): SIGABRT, so its
        log gets the stack of each thread (faulthandler; SIGCONT lets a stopped one take it), then SIGKILL 5 s later
        if it is still there. Not SIGTERM: a clean stop would end the run (a stopping learner tells the actors to stop,
        an actor that stops cleanly exits 0 and is not restarted). Once it is gone, ``supervise`` restarts it."""
        if not self.cfg.bus.watchdog_s or not child.watched or child.proc is None:
            return
        if child.kill_at is not None:
            if now >= child.kill_at:
                child.proc.kill()
            return
        silent, stopping = child.silence(now), child.stopping()
        if silent > (self.cfg.bus.stop_grace_s if stopping else self.cfg.bus.watchdog_s):
            child.hung = f"{silent:.0f} s after its main loop ended, not exiting" if stopping else \
                f"{silent:.0f} s without a heartbeat"
            child.kill_at = now + 5.0
            child.proc.send_signal(signal.SIGABRT)
            child.proc.send_signal(signal.SIGCONT)

    # -- the run ---------------------------------------------------------------------
    def run(self) -> dict:
        """Start the run's processes (router first), watch them until the learner is done, stop them, and return
        the summary (written to OUT/summary.json however the run ended)."""
        cfg = self.cfg
        actor_ids, labeller_ids = self._prepare()
        config_path = self.out / "run_config.json"
        write_json(config_path, to_dict(cfg))
        common = ["--config", str(config_path)]
        print(f"fewhug run: router {cfg.bus.connect}, run id {cfg.bus.run_id}; other commands join with "
              f"--config {config_path}", file=sys.stderr, flush=True)
        (self.out / "summary.json").unlink(missing_ok=True)  # never a previous run's
        # set aside the room for summary.json, freed when it is written: a run whose OUT fills up still says why it
        # ended
        try:
            with open(self.out / RESERVE, "wb") as f:
                f.write(bytes(RESERVE_BYTES))
                f.flush()
                os.fsync(f.fileno())
        except OSError as e:
            raise RunFailed(f"could not write in {self.out}: {e.strerror or e}") from None

        def on_signal(signum, frame):
            self.reason = f"the launcher was stopped by {signal.Signals(signum).name}"
            raise KeyboardInterrupt

        # SIGINT too, explicitly: a launcher started in the background inherits SIGINT ignored (Python then
        # installs no KeyboardInterrupt), and Ctrl-C or a supervisor's SIGINT must still stop the run
        previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            self._start(common, actor_ids, labeller_ids)
            self._watch()
        except KeyboardInterrupt:
            self.status = "stopped"
            raise
        except RunFailed as e:
            self.status, self.reason = "failed", str(e)
        except OSError as e:  # a write of the launcher's own failed (a full or read-only OUT): one line, not a trace
            self.status, self.reason = "failed", f"could not write in {self.out}: {e.strerror or e}"
        finally:
            self.stop_all()
            self._write_targets([])  # the run is over: none of its processes is expected up any more
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            summary = self._final_summary()
        if self.status == "failed":
            raise RunFailed(self.reason)
        return summary

    def _prepare(self) -> tuple[list[str], list[str]]:
        """Fill in what the run's processes share (the router's address, the run id, the credentials: each role
        its own user, each actor its own) and set a former run's state aside; the actors' and labellers' ids."""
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
        _endpoint_host_port(cfg.bus.connect)  # tcp/HOST:PORT or tls/HOST:PORT, or a ValueError now
        if not cfg.bus.resume:
            self._set_aside_previous_state()
        return actor_ids, labeller_ids

    def _start(self, common: list[str], actor_ids: list[str], labeller_ids: list[str]) -> None:
        """Spawn the router (and wait until it is this run's), the recorder, the learner, the selector, the
        gateway or the labeller, and the actors."""
        cfg = self.cfg
        nonce = secrets.token_hex(8)
        self.spawn("router", ["router", "--listen", cfg.bus.connect, "--nonce", nonce, *common])
        self._wait_for_router(nonce)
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
            self._announce_gateway()  # before the annotators, who need its URL
            if cfg.method == "fewhug" and cfg.gateway.synthetic_annotators > 0:
                self.spawn("annotate", ["annotate", *common, "--count", str(cfg.gateway.synthetic_annotators)],
                           watched=False)  # people's stand-ins on HTTP: no role, no heartbeat
        elif labeller_ids:
            self.spawn("labeller", ["labeller", *common, "--id", LABELLER_ID])
        for i, actor_id in enumerate(actor_ids):
            self.spawn(actor_id, ["actor", *common, "--id", actor_id, "--index", str(i)])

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

    def wait_for_start(self, name: str, ready, what: str, exited: str = "") -> None:
        """Wait until ``ready()`` for child ``name`` to ``what`` (its words on the waiting line): as long as it lives
        and shows a sign of life at least every ``bus.watchdog_s`` (``Child.silence``), at most ``bus.start_wait_s``
        if set, meanwhile supervising the others; RunFailed saying which if not (``exited``: what its exit means)."""
        bus, child, start = self.cfg.bus, self.children[name], time.monotonic()
        said = 0.0
        while not ready():
            now = time.monotonic()
            if child.proc.poll() is not None:
                raise RunFailed(f"the {name} exited ({_describe_exit(child.proc.returncode)}) before it could {what}"
                                f"{exited}; see {child.log}")
            silent = child.silence(now)
            if bus.watchdog_s and silent > bus.watchdog_s:
                raise RunFailed(f"the {name} showed no sign of life for {silent:.0f} s (no log line, no CPU time, "
                                f"no heartbeat; bus.watchdog_s {bus.watchdog_s:g}) before it could {what}; see "
                                f"{child.log}")
            if bus.start_wait_s and now - start > bus.start_wait_s:
                raise RunFailed(f"the {name} did not {what} within bus.start_wait_s {bus.start_wait_s:g} s; see "
                                f"{child.log}")
            if now - start >= said + (10.0 if not said else 60.0):  # at 10 s, then every minute
                said = now - start
                print(f"fewhug run: waiting for the {name} to {what} ({said:.0f} s; it is alive, its last sign of "
                      f"life {silent:.0f} s ago)", file=sys.stderr, flush=True)
            self.supervise(but=name)
            time.sleep(0.1)

    def _wait_for_router(self, nonce: str) -> None:
        """Wait for the router we started: listening on bus.connect and declaring ``nonce``. Another process may
        hold the port, in which case ours exits (it cannot listen) or, once ours beats (it listens and declared
        itself), what answers there is still not ours after 30 s."""
        from fewhug.bus.session import bus_from_config

        router, sessions = self.children["router"], []

        def ours() -> bool:
            if not sessions:
                try:
                    sessions.append(bus_from_config(self.cfg.bus, connect_timeout_s=2.0, identity="launcher"))
                except Exception:  # not listening yet, or what listens there does not speak Zenoh (to us)
                    return False
            if ("router", nonce, None) in sessions[0].alive(timeout=0.5):
                return True
            if router.beaten and time.monotonic() - router.first_beat_at > 30.0:
                raise RunFailed(f"the router at {self.cfg.bus.connect} is not this run's (another process listens "
                                "there)")
            return False

        try:
            self.wait_for_start("router", ours, f"listen on {self.cfg.bus.connect}",
                                exited=f": it could not listen on {self.cfg.bus.connect}; is the address in use?")
        finally:
            for bus in sessions:
                bus.close()

    def _final_summary(self) -> dict:
        """The learner's summary (if it wrote one: its counts are exact) with the run's status, its reason, the
        labeller started and the restarts, written atomically; the learning curve drawn if the learner did not."""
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
        rows = self._metrics_rows()
        if not summary:  # what the metrics and the learner's last status say so far, so a failed or stopped run
            # still reports
            summary = {"env": self.cfg.env, "method": self.cfg.method, "seed": self.cfg.seed,
                       "final_success_rate": rows[-1]["success_rate"] if rows else None, **self._latest_counts(rows)}
        if self.status == "completed":  # the learner ended by itself: its own word on why (its target or budget,
            # or stopped from outside, say by a kill of the learner alone)
            self.status, self.reason = summary.get("status", "completed"), summary.get("reason")
        summary.update(status=self.status, reason=self.reason, labeller=self._labeller(),
                       restarts={n: c.restarts for n, c in self.children.items() if c.restarts},
                       longest_heartbeat_gap_s={n: round(c.longest_gap_s, 1) for n, c in self.children.items()
                                                if c.beaten or c.longest_gap_s})
        try:
            write_json(path, summary)
        except OSError:  # a full disk: the space set aside at the start is the summary's
            (self.out / RESERVE).unlink(missing_ok=True)
            try:
                write_json(path, summary)
            except OSError as e:
                print(f"fewhug run: could not write {path}: {e}", file=sys.stderr, flush=True)
        (self.out / RESERVE).unlink(missing_ok=True)
        self._draw_learning_curve(rows)
        return summary

    def _metrics_rows(self) -> list[dict]:
        path = self.out / "metrics.jsonl"
        try:
            lines = path.read_text().splitlines()
        except OSError:
            return []
        rows = []
        for line in lines:
            try:
                rows.append(json.loads(line))
            except ValueError:
                pass  # a line torn by a kill mid-write
        return rows

    def _latest_counts(self, rows: list[dict]) -> dict:
        """Env steps, episodes, labels and versions: the latest of the last metrics row and the learner's last
        status on the bus (which moves between evaluations)."""
        last = rows[-1] if rows else {}
        status = self.latest.get("status")
        heard = {"env_steps": status.env_steps, "episodes": status.episodes, "labels_used": status.labels_used,
                 "policy_version": status.policy_version, "selector_version": status.selector_version} if status else {}
        return {k: max(last.get(k) or 0, heard.get(k, 0)) for k in
                ("env_steps", "episodes", "labels_used", "policy_version", "selector_version")}

    def _labeller(self) -> str | None:
        """The labelling this run started: the bus labeller's profile, the gateway's (people, and the profile of its
        synthetic annotators), or None (a method that asks no questions)."""
        cfg = self.cfg
        if cfg.method != "fewhug":
            return None
        if not cfg.gateway.enabled:
            return cfg.labeller
        n = cfg.gateway.synthetic_annotators
        return f"gateway: people and {n} synthetic {cfg.labeller}" if n else "gateway: people"

    def _draw_learning_curve(self, rows: list[dict]) -> None:
        """plots/learning_curve.png from metrics.jsonl, where the learner did not draw it (it died, or was
        killed before it could)."""
        path = self.out / "plots" / "learning_curve.png"
        if not rows or path.exists():
            return
        from fewhug import plots

        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            plots.learning_curve(rows, path, f"{self.cfg.env} / {self.cfg.method} / seed {self.cfg.seed}",
                                 self.cfg.target_success)
        except (OSError, KeyError, ValueError) as e:
            print(f"fewhug run: could not draw {path}: {e}", file=sys.stderr, flush=True)

    def _announce_gateway(self) -> None:
        """Wait for the gateway's URLs and print the link to share and the admin page."""
        path = self.out / "gateway.json"
        self.wait_for_start("gateway", path.exists, f"write {path}")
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
            self._say_out_full(e)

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
        from fewhug.builder import env_info, make_env
        from fewhug.bus.spec import run_spec
        from fewhug.node import Node

        # its progress line believes no junk; it hears no weights, so no networks (torch) are built here
        spec = run_spec(self.cfg, env_info(make_env(self.cfg), self.cfg.seed), weights=False)
        with Node(self.cfg, self.cfg.bus.run_id or "default", role="launcher", spec=spec) as service:
            service.announce()
            self._watch_loop(service.bus)

    def _say_out_full(self, e: OSError) -> None:
        """A write of the launcher's in OUT failed: said at most once a minute."""
        now = time.monotonic()
        if now - self._out_full_said_at >= 60.0:  # (0.0 at first: said at once)
            self._out_full_said_at = now
            print(f"fewhug run: could not write in {self.out} ({e.strerror or e}); the run goes on", file=sys.stderr,
                  flush=True)

    def _say_recording(self, problems: str, before: str) -> None:
        """One stderr line when the recording's problems start, again at most once a minute while they grow (a
        disk still full), and one once they have not grown for a minute (the recorder's error counters only go
        up, so "no new errors" is what says the recording is written again)."""
        now = time.monotonic()
        if problems != before:
            self._recording_changed_at, self._recording_quiet = now, False
            if problems and (not before or now - self._recording_said_at >= 60.0):
                self._recording_said_at = now
                print(f"fewhug run: the recording has {problems}; see {self.logs / 'recorder.log'}",
                      file=sys.stderr, flush=True)
        elif problems and not self._recording_quiet and now - self._recording_changed_at >= 60.0:
            self._recording_quiet = True
            print(f"fewhug run: the recording has had no new errors for a minute ({problems} in all)",
                  file=sys.stderr, flush=True)

    def _watch_loop(self, bus) -> None:
        """Supervise the children until the learner is done; the progress line follows the learner's status
        (env steps taken in, last success, labels and versions), so it moves between evaluations."""
        from fewhug.reporting import RUN_BAR_FORMAT, progress_text

        latest = self.latest  # the Bus delivers only LearnerStatus on this key (fewhug.bus.channels)
        bus.subscribe(bus.keys.learner_status, lambda key, msg: latest.update(status=msg))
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
                self._say_recording(problems, recording)
                recording = problems
                for line in self.learner_problems(alive):
                    print(f"fewhug run: {line}; see {self.logs / 'learner.log'}", file=sys.stderr, flush=True)
                last_targets = time.monotonic()
            time.sleep(0.2)
        bar.close()
