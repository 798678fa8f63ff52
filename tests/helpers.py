"""Shared by the tests: free loopback ports and condition polling (servers), stepping envs, config fields."""

import contextlib
import dataclasses
import json
import socket
import threading
import time


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def wait_until(cond, timeout: float, every: float = 0.02) -> bool:
    """Poll a condition every ``every`` s (not a sleep-and-hope): False only if it never held within the timeout."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(every)
    return False


def subscribed(bus, key: str, timeout: float = 60.0) -> bool:
    """Whether ``bus`` sees a subscriber for ``key`` within the timeout. Publish live only after it:
    Zenoh's advanced subscriber takes the first sample it sees from a publisher as that publisher's
    start, so a live sample that overtakes earlier ones still in flight makes it skip those."""
    probe = bus.session.declare_publisher(key)  # for its matching status only
    try:
        return wait_until(lambda: probe.matching_status.matching, timeout)
    finally:
        probe.undeclare()


def reply(bus, key: str, msg=None, timeout: float = 5.0, within: float = 60.0):
    """A role's reply to a query, asked again while one misses ``timeout`` (a busy machine delays
    a live role's answer); fails the test when none came ``within``."""
    got: list = []

    def answered() -> bool:
        got.append(bus.query(key, msg, timeout=timeout))
        return got[-1] is not None

    assert wait_until(answered, within), f"no reply on {key} within {within:.0f} s"
    return got[-1]


def stop_process(proc, grace_s: float = 60.0) -> None:
    """SIGTERM a process we started (a launcher stops its children on it), SIGKILL after ``grace_s``."""
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=grace_s)
    except Exception:  # subprocess.TimeoutExpired
        proc.kill()  # (a launcher's children die with it: its own guard)
        proc.wait()


@contextlib.contextmanager
def selector_on_a_router(out_dir, run_id: str, *flags: str):
    """A real router and a selector service (in a thread) on a free port, and a client bus.

    Yields ``(cfg, client)``; stops the service and closes both sessions afterwards.
    """
    from fewhug.bus.session import bus_from_config
    from fewhug.cli import parse_train_args
    from fewhug.selector.service import run_selector

    endpoint = free_endpoint()
    # a round per answer unless a test asks for pacing (--selector.min-round-interval-s in flags wins)
    cfg = parse_train_args(["--bus.connect", endpoint, "--bus.run-id", run_id, "--selector.steps-per-round", "5",
                            "--selector.min-round-interval-s", "0", "--out", str(out_dir), *flags])
    router = bus_from_config(cfg.bus, mode="router", listen=endpoint)
    stop = threading.Event()
    service = threading.Thread(target=run_selector, args=(cfg, stop), daemon=True)
    service.start()
    client = bus_from_config(cfg.bus)
    try:
        yield cfg, client
    finally:
        stop.set()
        service.join(timeout=10)
        client.close()
        router.close()


def run_actions(env, actions):
    """Step ``env`` through ``actions``; the states before and after each step, (len + 1, state dim)."""
    import numpy as np

    states = [env.unwrapped._achieved()]
    for a in actions:
        env.step(a)
        states.append(env.unwrapped._achieved())
    return np.array(states)


def all_fields(cls=None, prefix="") -> list[str]:
    """Every leaf field of a config dataclass (default: TrainConfig), by its dotted name."""
    from fewhug.config import TrainConfig

    out = []
    for f in dataclasses.fields(cls or TrainConfig):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            out += all_fields(type(default), f"{prefix}{f.name}.")
        else:
            out.append(prefix + f.name)
    return out


class RecordingLinks:
    """The bus as the gateway's admin API sees it (``labeller_gateway.app.BusLinks``): answers from its fields,
    and records what it is asked to send (``sent``) and to audit (``audited``)."""

    def __init__(self, actors=(), versions: dict | None = None):
        self.actor_states = list(actors)
        self.selector_versions = versions
        self.sent: list = []
        self.audited: list = []

    def versions(self):
        return self.selector_versions

    def control(self, action, version):
        self.sent.append((action, version))

    def weight(self, annotator_id, weight):
        self.sent.append(("weight", annotator_id, weight))

    def learning_curve(self):
        return []

    def heatmap_png(self):
        return None

    def actors(self):
        return self.actor_states

    def actor_control(self, action, actor_id):
        self.sent.append((action, actor_id))

    def audit(self, action, operator, target, at):
        self.audited.append((action, operator, target))


def run_pids(out) -> dict:
    """The pids a ``fewhug run`` in ``out`` last wrote to pids.json (empty while there is none)."""
    try:
        return json.loads((out / "pids.json").read_text())
    except (OSError, ValueError):
        return {}


def metrics_rows(out) -> list[dict]:
    """The evaluation rows of ``out/metrics.jsonl`` so far."""
    path = out / "metrics.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()] if path.exists() else []


def process_gone(pid: int) -> bool:
    """Whether process ``pid`` has ended (a zombie, not reaped yet, counts as ended)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True
