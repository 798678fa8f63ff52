"""The roles that train nothing (launcher, router, recorder, synthetic labeller, gateway) never import torch:
each costs ~250 MB more with it (bench/memory.py), and a robot PC or a labelling server need not have it.

Each role runs as the CLI starts it (``fewhug.cli.main``), in a process of its own, on a real router, until
it has announced itself on the bus (its node is built and serving), then is stopped; at exit the process
reports whether ``torch`` is in its ``sys.modules`` and, if it is, the stack that first imported it."""

import json
import subprocess
import sys

import pytest
from helpers import free_endpoint, stop_process, wait_until

from fewhug.bus.session import bus_from_config
from fewhug.cli import parse_train_args

#: runs ``fewhug ARGS`` (argv[2:]) and writes {"torch": bool, "first": [stack]} to argv[1] at exit
DRIVER = r"""
import atexit, json, sys, traceback

first = []

class WatchTorch:  # a finder that finds nothing: it only notes who asks for torch first
    def find_spec(self, name, path=None, target=None):
        if name == "torch" and not first:
            first.append("".join(traceback.format_stack(limit=15)))

sys.meta_path.insert(0, WatchTorch())

def report():
    with open(sys.argv[1], "w") as f:
        json.dump({"torch": "torch" in sys.modules, "first": first}, f)

atexit.register(report)
from fewhug.cli import main
sys.exit(main(sys.argv[2:]))
"""


def start(report, args, log):
    return subprocess.Popen([sys.executable, "-c", DRIVER, str(report), *args], stdout=log, stderr=subprocess.STDOUT)


def torch_report(proc, report, log_path) -> dict:
    stop_process(proc, grace_s=60)
    assert report.exists(), f"the role wrote no report at exit: {log_path.read_text()[-3000:]}"
    return json.loads(report.read_text())


def assert_no_torch(found: dict, role: str) -> None:
    assert not found["torch"], f"the {role} imported torch, first from:\n{''.join(found['first'])}"


class Router:
    """A router started as ``fewhug router`` (through DRIVER), and a client bus on it."""

    def __init__(self, tmp_path):
        endpoint = free_endpoint()
        self.common = ["--bus.connect", endpoint, "--bus.run-id", "imports", "--out", str(tmp_path / "out")]
        self.report, self.log_path = tmp_path / "router.json", tmp_path / "router.log"
        with open(self.log_path, "w") as log:
            self.proc = start(self.report, ["router", "--listen", endpoint, "--nonce", "n0", *self.common], log)
        listening = wait_until(lambda: self.proc.poll() is not None or "listening" in self.log_path.read_text(), 120)
        assert listening and self.proc.poll() is None, self.log_path.read_text()[-3000:]
        self.client = bus_from_config(parse_train_args(self.common).bus, connect_timeout_s=30.0)

    def stop(self) -> dict:
        self.client.close()
        return torch_report(self.proc, self.report, self.log_path)


@pytest.fixture
def router(tmp_path):
    router = Router(tmp_path)
    try:
        yield router
    finally:
        router.stop()


def test_the_router_imports_no_torch(router):
    assert ("router", "n0", None) in router.client.alive(timeout=2.0)  # it is up and serving
    assert_no_torch(router.stop(), "router")


@pytest.mark.parametrize("role, args", [
    ("recorder", ["record", "--dir", "{tmp}/mcap"]),
    ("labeller", ["labeller", "--id", "synthetic-0"]),
    ("gateway", ["gateway", "--gateway.port", "0"]),
])
def test_a_role_that_trains_nothing_imports_no_torch(tmp_path, router, role, args):
    common, client = router.common, router.client
    report, log_path = tmp_path / f"{role}.json", tmp_path / f"{role}.log"
    with open(log_path, "w") as log:
        proc = start(report, [a.format(tmp=tmp_path) for a in args] + common, log)
    try:
        announced = wait_until(lambda: proc.poll() is not None or
                               any(r == role for r, _ident, _port in client.alive(timeout=1.0)), 180)
        assert announced and proc.poll() is None, f"the {role} never announced itself: {log_path.read_text()[-3000:]}"
    finally:
        found = torch_report(proc, report, log_path)
    assert_no_torch(found, role)


def test_the_launcher_imports_no_torch(tmp_path):
    """A whole small ``fewhug run`` (its children train; the launcher that checks, starts and watches them does not)."""
    report, log_path = tmp_path / "launcher.json", tmp_path / "launcher.log"
    out = tmp_path / "run"
    with open(log_path, "w") as log:
        proc = start(report, ["run", "--actors", "1", "--budget-steps", "300", "--eval-every-steps", "300",
                              "--eval-episodes", "1", "--no-progress", "--out", str(out),
                              "--policy.net.hidden-sizes", "16", "--selector.net.hidden-sizes", "16"], log)
    try:
        proc.wait(timeout=600)
    finally:
        found = torch_report(proc, report, log_path)
    assert proc.returncode == 0, log_path.read_text()[-3000:]
    assert json.loads((out / "summary.json").read_text())["env_steps"] >= 300  # the children did train
    assert_no_torch(found, "launcher")


def test_envs_are_built_without_torch():
    """Every registered env is constructed and reset in a process that then holds no torch (the labeller and the
    gateway build the run's env for its oracle distance and its images)."""
    code = ("import sys\nfrom fewhug import envs\nfor name in envs.ENVS:\n    envs.make(name).reset(seed=0)\n"
            "print('torch' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().splitlines()[-1] == "False"


def test_no_module_is_imported_by_a_bare_folder_name():
    """The role folders install as fewhug.learner, fewhug.selector, ... (pyproject's package-dir); the bare names
    only resolve from a checkout's root and are other projects on the package index (tests/test_namespace.py)."""
    import ast
    from pathlib import Path

    root = Path(__file__).parents[1]
    folders = {"actors", "envs", "learner", "selector", "labeller_gateway"}
    bare = []
    for path in sorted(root.glob("**/*.py")):
        if ".venv" in path.parts or "site-packages" in path.parts:
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module] if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else []
            bare += [f"{path.relative_to(root)}:{node.lineno} {n}" for n in names if n.split(".")[0] in folders]
    assert not bare, "import these as fewhug.<folder>:\n" + "\n".join(bare)
