"""The ``fewhug`` command. Each subcommand has its own ``--help``."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path

import tyro

from fewhug.config import BASELINES, ConfigError, TrainConfig, defaults_for, load_file, validate

USAGE = """usage: fewhug <command> [options]

commands:
  train      train one env/method/seed in a single process (paper Algorithm 1)
  run        the same, distributed: router, learner, selector, K actors, labeller, recorder
  router     a Zenoh router in this Python process (the embedded default)
  learner    the GCSL learner service
  selector   the selector service (serve) and its operator controls (pin, promote, rollback, latest,
             weight LABELLER W, list)
  actor      an actor service stepping K envs in lockstep, and its operator controls (pause, resume,
             estop, clear, reset-done ID, status)
  labeller   a synthetic labeller on the bus
  gateway    the label gateway: a web page where people answer comparisons
  annotate   synthetic annotators that answer through the gateway's HTTP API
  record     record all bus traffic of a run to MCAP files
  replay     retrain the selector and/or policy offline from MCAP recordings
  credentials  write a credentials file: a user per role and per actor/labeller host (deploy/README.md)
  envs       list the registered environments

Run `fewhug <command> --help` for a command's options."""

TRAIN_HELP = """Train a goal-conditioned policy in one process: roll out to breadcrumbs, relabel, train,
ask comparisons of a synthetic labeller, train the goal selector, evaluate.

Configuration layers, later winning: defaults with the env's preset, then --config FILE
(YAML or JSON, nested like the options below), then the command-line flags."""


_JOIN = ("\n\nIt joins a run's bus: give the run's --config OUT/run_config.json (fewhug run prints it), or "
         "--bus.connect tcp/HOST:PORT and --bus.run-id.")
ACTOR_CONTROLS = """  fewhug actor status [ID]               each actor's state, control rate and late steps
  fewhug actor pause [ID]                stop stepping after the current step (every actor without ID)
  fewhug actor resume [ID]               step again
  fewhug actor estop                     every actor halts at once; latched until cleared
  fewhug actor clear                     lift the emergency stop
  fewhug actor reset-done ID             the robot ID waits for was reset by a person"""
SELECTOR_CONTROLS = """  fewhug selector list                   the versions held, the active one, pinned or not
  fewhug selector pin V                  serve version V until told otherwise
  fewhug selector promote V              serve version V, newer versions take over again
  fewhug selector rollback               back to the version served before, pinned
  fewhug selector latest                 unpin: always serve the newest version
  fewhug selector weight LABELLER W      weight LABELLER's answers W in training (0 excludes them)"""
#: what each command's --help says about itself (its options follow, from TrainConfig's docstrings)
HELP = {
    "fewhug train": TRAIN_HELP,
    "fewhug run": "Train distributed: start a Zenoh router, the recorder, the learner, the selector, a synthetic "
                  "labeller (or, with --gateway.enabled, the label gateway) and K actors as processes on this "
                  "machine, supervise them (a role that dies is restarted, see --bus.restart-*), and show progress. "
                  "Every option means what it means for fewhug train.\n\n--actors K  actor processes (the same as "
                  "--bus.actors K)",
    "fewhug router": "A Zenoh router in this Python process (what fewhug run starts)." + _JOIN,
    "fewhug learner": "The learner service: GCSL on the trajectories actors publish; publishes weights and its status; "
                      "evaluates, checkpoints, writes metrics.jsonl and the summary." + _JOIN,
    "fewhug selector serve": "The selector service: trains the goal selector on label answers, asks questions, serves "
                             "breadcrumbs and distances. Operator controls:\n" + SELECTOR_CONTROLS + _JOIN,
    "fewhug actor": "An actor service: steps --bus.envs-per-actor envs in lockstep with the learner's policy, to "
                    "breadcrumbs from the selector, and publishes the trajectories, in robot time (the env's "
                    "control rate, operator controls, manual resets). Operator controls:\n" + ACTOR_CONTROLS + _JOIN,
    "fewhug labeller": "A synthetic labeller on the bus (--profile: perfect, noisy, ...)." + _JOIN,
    "fewhug gateway": ("The label gateway: a web page where people answer the selector's comparisons." + _JOIN
                       + "\n\n`fewhug gateway rotate-admin-token --out OUT` makes a new admin token; the old one "
                       "stops working at once (see its --help)."),
    "fewhug annotate": "Synthetic annotators that answer through a gateway's HTTP API, as people would." + _JOIN,
    "fewhug record": "The recorder: every message of the run's bus to MCAP files (OUT/mcap)." + _JOIN,
    "fewhug replay": "Retrain from a recording (OUT/mcap) without a bus.",
    **{f"fewhug selector {a}": f"Operator control of a running selector:\n{SELECTOR_CONTROLS}" + _JOIN
       for a in ("list", "pin", "promote", "rollback", "latest", "weight")},
    **{f"fewhug actor {a}": f"Operator control of a run's actors:\n{ACTOR_CONTROLS}" + _JOIN
       for a in ("status", "pause", "resume", "estop", "clear", "reset-done")},
}


def _split_config_flag(argv: list[str]) -> tuple[str | None, list[str]]:
    """Pull ``--config FILE`` out of argv (it selects the defaults, so it is read before tyro)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config")
    known, rest = pre.parse_known_args(argv)
    return known.config, rest


def parse_train_args(argv: list[str], prog: str = "fewhug train") -> TrainConfig:
    """Build and validate a TrainConfig from ``--config`` and flags; raises ConfigError."""
    config_path, rest = _split_config_flag(argv)
    rest = ["--bus.connect" if a == "--connect" else a for a in rest]  # the short form every role accepts
    file_data = load_file(config_path) if config_path else {}
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--env")
    env = pre.parse_known_args(rest)[0].env or file_data.get("env", TrainConfig.env)
    default = defaults_for(env, file_data)
    cfg = tyro.cli(TrainConfig, args=rest, default=default, prog=prog,
                   description=HELP.get(prog, TRAIN_HELP) + "\n\n--config FILE  load a YAML/JSON config file first")
    return validate(cfg)


def check_out_dir(cfg: TrainConfig) -> None:
    """``--out`` must be a folder this process can write (made if missing): a ConfigError line if not."""
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"out: {out} is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".fewhug-write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise ConfigError(f"out: {out}: {e.strerror or e}") from None


def cmd_train(argv: list[str]) -> int:
    from fewhug.train import train  # heavy imports only when training

    # Ctrl-C (SIGINT) stops training with the summary and plots written, also in a process started in the
    # background, which inherits SIGINT ignored and would then get no KeyboardInterrupt from Python
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        cfg = parse_train_args(argv)
        check_out_dir(cfg)
        summary = train(cfg)
    except ConfigError as e:
        print(f"fewhug train: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    if summary.get("status") == "stopped":
        print(f"fewhug train: stopped; summary and plots written to {cfg.out}", file=sys.stderr)
        return 130
    return 0


def cmd_envs(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="fewhug envs", description="List the registered environments.")
    parser.parse_args(argv)
    import gymnasium as gym

    from fewhug import envs

    envs.registry.load_entry_points()  # envs of installed packages (the fewhug.envs entry-point group)
    for name, gid in sorted(envs.ENVS.items()):
        print(f"{name:20s} {gid:32s} T={gym.spec(gid).max_episode_steps}")
    return 0


def _role_args(prog: str, argv: list[str], *flags: tuple[str, dict]):
    """Role-specific flags (e.g. --id) first; everything else is the run's TrainConfig."""
    parser = argparse.ArgumentParser(prog=prog, add_help=False)
    for name, kw in flags:
        parser.add_argument(name, **kw)
    known, rest = parser.parse_known_args(argv)
    if "-h" in rest or "--help" in rest:
        extra = "\n".join(f"  {name}  {kw.get('help', '')}" for name, kw in flags)
        print(f"{prog}: role options:\n{extra}\n" if flags else "", end="")
    return known, parse_train_args(rest, prog=prog)


def _service(run, argv, prog, *flags):
    """Run a service: ``run(known_flags, cfg, stop_event)`` (its int result is the exit code); Zenoh sessions
    always closed at the end."""
    import faulthandler

    from fewhug.stopping import stop_on_signals

    stop = stop_on_signals()  # first, before anything (zenoh's import) starts threads that would take the signal
    faulthandler.enable()  # a crash, or fewhug run's SIGABRT to a role that hung, leaves each thread's stack in its log
    try:
        known, cfg = _role_args(prog, argv, *flags)
    except ConfigError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    from fewhug.bus.session import close_all

    try:
        code = run(known, cfg, stop)
    except ConfigError as e:  # found once the service starts (a credentials file without this role's line)
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    finally:
        close_all()  # even after a crash, so the process exits instead of hanging on Zenoh threads
    return code if isinstance(code, int) else 0


def cmd_router(argv):
    def run(known, cfg, stop):
        from fewhug import watchdog
        from fewhug.bus.session import DEFAULT_ENDPOINT
        from fewhug.node import Node

        listen = known.listen or cfg.bus.connect or DEFAULT_ENDPOINT
        import zenoh

        # RUST_LOG=zenoh::net::routing::interceptor::access_control=trace shows each refusal in the router's log
        zenoh.try_init_log_from_env()
        with Node(cfg, known.nonce or "router", role="router", stop_event=stop, mode="router", listen=listen) as router:
            if known.nonce:  # fewhug run checks that the router it reaches is the one it started
                router.announce()
            else:
                watchdog.ready()  # (announce() says it too) systemd's Type=notify: started
            print(f"router listening on {listen}", flush=True)
            while not stop.is_set():  # the heartbeat of the one loop the router's Python runs
                router.beat()
                stop.wait(1.0)

    return _service(run, argv, "fewhug router", ("--listen", {"help": "endpoint to listen on, tcp/HOST:PORT"}),
                    ("--nonce", {"default": None, "help": "an id to declare (fewhug run checks it is its router)"}))


def cmd_learner(argv):
    def run(known, cfg, stop):
        from fewhug.learner.service import run_learner

        print(json.dumps(run_learner(cfg, stop), indent=2), flush=True)

    return _service(run, argv, "fewhug learner")


def cmd_selector(argv):
    if argv and argv[0] in ("-h", "--help"):
        print(f"usage: fewhug selector [serve] [options] | fewhug selector CONTROL ...\n\n"
              f"  fewhug selector serve [options]        the selector service (options: serve --help)\n"
              f"{SELECTOR_CONTROLS}")
        return 0
    if argv and argv[0] in ("pin", "promote", "rollback", "latest", "list", "weight"):
        return _selector_control(argv[0], argv[1:])
    if argv and argv[0] == "serve":
        argv = argv[1:]

    def run(known, cfg, stop):
        from fewhug.selector.service import run_selector

        run_selector(cfg, stop)

    return _service(run, argv, "fewhug selector serve")


def _operator_bus(cfg: TrainConfig, prog: str):
    """(bus, where) as the operator identity, or (None, where) after saying in one line why not."""
    from fewhug.bus.session import bus_from_config

    where = f"{cfg.bus.connect or 'tcp/127.0.0.1:7447'}, run {cfg.bus.run_id or 'default'}"
    try:
        return bus_from_config(cfg.bus, connect_timeout_s=5.0, identity="operator"), where
    except ConfigError:
        raise
    except Exception as e:  # zenoh's own error: no router there (or it refuses the operator's credentials)
        reason = str(e).split(" at /")[0]  # zenoh appends its source location
        print(f"{prog}: error: no router at {where} admits the operator ({reason}); give --config "
              "OUT/run_config.json", file=sys.stderr)
        return None, where


#: what each control leaves an actor in (the command waits until the actors say so)
_ACTOR_EXPECT = {"pause": lambda s: s.state in ("paused", "estopped"), "resume": lambda s: s.state != "paused",
                 "estop": lambda s: s.state == "estopped", "clear": lambda s: s.state != "estopped",
                 "reset_done": lambda s: s.state != "waiting_for_reset", "status": lambda s: True}


def _operator_name() -> str:
    """Who an operator command says sent it: ``user@host`` (recorded with the control and its audit entry)."""
    import getpass
    import socket

    return f"{getpass.getuser()}@{socket.gethostname()}"[:200]


def _audit(bus, action: str, target: str) -> None:
    """Record an operator action on the run's audit key (the recording and every admin page show it)."""
    import time
    import uuid

    from fewhug.bus.codec import AuditEntry

    bus.publish(bus.keys.audit, AuditEntry(action, _operator_name(), time.time(), target,
                                           sender=f"operator@{uuid.uuid4().hex[:12]}"), block=True)


def _actor_control(action: str, argv: list[str]) -> int:
    import time

    from fewhug.bus.codec import ActorControl

    prog = f"fewhug actor {action}"
    action = action.replace("-", "_")
    target = "*"
    if argv and not argv[0].startswith("-"):
        target, argv = argv[0], argv[1:]
    if action == "reset_done" and target == "*" and not {"-h", "--help"} & set(argv):
        print(f"{prog}: error: give the actor ID (a person resets one robot at a time)", file=sys.stderr)
        return 2
    try:
        cfg = parse_train_args(argv, prog=prog)
        bus, where = _operator_bus(cfg, prog)
    except ConfigError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    if bus is None:
        return 1
    with bus:
        key = bus.keys.all_actor_states if target == "*" else bus.keys.actor_state(target)
        before = bus.query_all(key, timeout=3.0)
        if not before:
            print(f"{prog}: error: no actor{' ' + target if target != '*' else ''} answered at {where} within 3 s",
                  file=sys.stderr)
            return 1
        if action == "reset_done" and before[0].state != "waiting_for_reset":
            print(f"{prog}: error: {target} is not waiting for a reset (it is {before[0].state})", file=sys.stderr)
            return 1
        if action != "status":
            bus.publish(bus.keys.actor_control, ActorControl(action, target, _operator_name()), block=True)
            _audit(bus, action, target)
        asked = {s.actor_id for s in before}

        def done(states) -> bool:  # every actor asked has answered (a reply can miss 1 s) and complied
            return {s.actor_id for s in states} >= asked and all(_ACTOR_EXPECT[action](s) for s in states)

        end, states = time.monotonic() + 10.0, before
        while action != "status" and time.monotonic() < end:
            states = bus.query_all(key, timeout=1.0)
            if done(states):
                break
            time.sleep(0.1)
        for s in sorted(states, key=lambda s: s.actor_id):
            rate = f"{s.control_hz:.1f}/{s.target_hz:.1f} Hz" if s.target_hz else f"{s.control_hz:.1f} Hz"
            print(f"{s.actor_id}: {s.state} ({rate}, {s.late_steps} late steps)")
        if not done(states):
            missing = sorted(asked - {s.actor_id for s in states})
            print(f"{prog}: error: not every actor did it within 10 s"
                  + (f" ({', '.join(missing)} did not answer)" if missing else ""), file=sys.stderr)
            return 1
        return 0


def _selector_control(action: str, argv: list[str]) -> int:
    from fewhug.bus.codec import SelectorControl

    version, control = None, None
    if action in ("pin", "promote"):
        if not argv or not argv[0].isdigit():
            print(f"fewhug selector {action}: error: give a version number", file=sys.stderr)
            return 2
        version, argv = int(argv[0]), argv[1:]
    if action == "weight":
        try:
            labeller, weight, argv = argv[0], float(argv[1]), argv[2:]
            if weight < 0:
                raise ValueError
        except (IndexError, ValueError):
            print("fewhug selector weight: error: give LABELLER WEIGHT (a number >= 0; 0 excludes)", file=sys.stderr)
            return 2
        control = SelectorControl("weight", labeller_id=labeller, weight=weight)
    try:
        cfg = parse_train_args(argv, prog=f"fewhug selector {action}")
    except ConfigError as e:
        print(f"fewhug selector {action}: error: {e}", file=sys.stderr)
        return 2
    import time

    prog = f"fewhug selector {action}"
    try:
        bus, where = _operator_bus(cfg, prog)
    except ConfigError as e:  # a credentials file without the operator's line, say
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    if bus is None:
        return 1
    with bus:
        before = bus.query(bus.keys.selector_versions, timeout=3.0)
        if before is None:
            print(f"{prog}: error: no selector answered at {where} within 3 s; give --config OUT/run_config.json "
                  "of the run", file=sys.stderr)
            return 1
        if action == "list":
            print(json.dumps(before.__dict__, indent=2))
            return 0
        if version is not None and version not in before.versions:
            print(f"{prog}: error: the selector holds no version {version} (it holds {before.versions})",
                  file=sys.stderr)
            return 1
        if control is not None:  # weight LABELLER W
            bus.publish(bus.keys.selector_control, control, block=True)
            _audit(bus, action, f"{control.labeller_id}={control.weight:g}")
            print(f"labeller {control.labeller_id} weighted {control.weight} from the selector's next round")
            return 0
        bus.publish(bus.keys.selector_control, SelectorControl(action, version), block=True)
        _audit(bus, action, "" if version is None else f"v{version}")

        def done(v) -> bool:
            if action in ("pin", "promote"):
                return v.active == version and v.pinned == (action == "pin")
            if action == "latest":
                return not v.pinned and v.active == max(v.versions)
            return v.pinned and (v.active != before.active or not before.versions)  # rollback

        end = time.monotonic() + 5.0
        while time.monotonic() < end:
            now = bus.query(bus.keys.selector_versions, timeout=1.0)
            if now is not None and done(now):
                print(f"selector: serving v{now.active}{' (pinned)' if now.pinned else ''}; was v{before.active}")
                return 0
            time.sleep(0.1)
        print(f"{prog}: error: the selector did not do it within 5 s (it serves v{before.active}; nothing to roll "
              "back to?)", file=sys.stderr)
        return 1


def cmd_actor(argv):
    if argv and argv[0] in ("status", "pause", "resume", "estop", "clear", "reset-done"):
        return _actor_control(argv[0], argv[1:])

    def run(known, cfg, stop):
        from fewhug.actors.service import run_actor

        run_actor(cfg, known.id, known.index, stop)

    return _service(run, argv, "fewhug actor", ("--id", {"default": "actor-0", "help": "actor id on the bus"}),
                    ("--index", {"type": int, "default": 0, "help": "actor index (seeds its envs)"}))


def cmd_labeller(argv):
    def run(known, cfg, stop):
        from fewhug.labeller_gateway.bus_labeller import run_labeller

        if known.profile:
            cfg.labeller = known.profile  # validated by SyntheticLabeller, which names the choices
        run_labeller(cfg, known.id, stop)

    return _service(run, argv, "fewhug labeller", ("--id", {"default": "synthetic-0", "help": "labeller id"}),
                    ("--profile", {"default": None, "help": "labeller profile (same as --labeller)"}))


def cmd_gateway(argv):
    if argv and argv[0] == "rotate-admin-token":
        return _rotate_admin_token(argv[1:])

    def run(known, cfg, stop):
        from fewhug.labeller_gateway.service import run_gateway

        run_gateway(cfg, stop)

    return _service(run, argv, "fewhug gateway")


def _rotate_admin_token(argv: list[str]) -> int:
    prog = "fewhug gateway rotate-admin-token"
    parser = argparse.ArgumentParser(prog=prog, description=(
        "Make a new admin token for a gateway's page and API: the database keeps its hash, OUT/gateway.json's "
        "admin_url gets the new link (mode 0600), and a running gateway refuses the old token from its next "
        "request. Prints the new admin URL once."))
    parser.add_argument("--out", type=Path, help="the run's OUT folder (its gateway.json and labels.sqlite)")
    parser.add_argument("--db", type=Path, help="the gateway's database, if not OUT/labels.sqlite")
    args = parser.parse_args(argv)
    if args.out is None and args.db is None:
        parser.error("give --out OUT (or --db PATH)")
    import sqlite3

    from fewhug.labeller_gateway.service import rotate_admin_token

    try:
        url = rotate_admin_token(args.db or args.out / "labels.sqlite", args.out / "gateway.json" if args.out else None,
                                 _operator_name())
    except (OSError, ValueError, sqlite3.Error) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 1
    print(f"new admin URL (the old token no longer works): {url}")
    return 0


def cmd_annotate(argv):
    def run(known, cfg, stop):
        from fewhug.labeller_gateway.http_annotator import annotate_until_stopped

        if known.profile:
            cfg.labeller = known.profile
        annotate_until_stopped(cfg, known.url, known.invite, known.count, (known.think_min, known.think_max), stop)

    return _service(run, argv, "fewhug annotate",
                    ("--url", {"default": None, "help": "gateway URL (default: from OUT/gateway.json)"}),
                    ("--invite", {"default": None, "help": "invite token (default: from OUT/gateway.json)"}),
                    ("--count", {"type": int, "default": 1, "help": "annotators in this process"}),
                    ("--profile", {"default": None, "help": "labeller profile (same as --labeller)"}),
                    ("--think-min", {"type": float, "default": 0.0, "help": "shortest think time, s"}),
                    ("--think-max", {"type": float, "default": 0.0, "help": "longest think time, s"}))


def cmd_record(argv):
    def run(known, cfg, stop):
        from fewhug.recorder import run_recorder

        return run_recorder(cfg, known.dir, stop)

    return _service(run, argv, "fewhug record", ("--dir", {"default": None, "help": "output folder (OUT/mcap)"}))


def _check_run_builds(cfg: TrainConfig) -> None:
    """Resolve the env and build the networks and learner once, so a wrong --env, bad --env-kwargs or a
    network that does not fit the env is a ConfigError now, not a traceback in a child's log later."""
    import subprocess
    import tempfile

    from fewhug import atomic
    from fewhug.config import to_dict

    if cfg.method in BASELINES:
        raise ConfigError(f"method: {cfg.method} is a baseline of fewhug train only (SB3's own loop, no bus)")
    if cfg.selector.goal_choice != "learned":
        raise ConfigError("selector.goal_choice: closest_pick is an ablation of fewhug train only (the selector "
                          "service serves versions of a learned f)")
    # built in a child python, from the config as run_config.json carries it: the networks import torch, which
    # the launcher would then hold (~250 MB) for the whole run without needing it (a multiprocessing child would
    # leave its resource tracker process running beside the launcher)
    with tempfile.TemporaryDirectory() as tmp:
        config, problem = Path(tmp) / "config.json", Path(tmp) / "problem.txt"
        atomic.write_json(config, to_dict(cfg))
        code = "import sys; from fewhug.cli import write_build_problem; write_build_problem(*sys.argv[1:])"
        subprocess.run([sys.executable, "-c", code, str(config), str(problem)], stdout=subprocess.DEVNULL,
                       check=True)  # (a crash that is no config problem: its traceback, then this one)
        if problem.read_text():
            raise ConfigError(problem.read_text())


def write_build_problem(config: str, problem: str) -> None:
    """``_check_run_builds``' child: writes to ``problem`` what is wrong building the env, the networks and the
    learner of the config file ``config`` (nothing if all is well)."""
    from fewhug import atomic
    from fewhug.builder import env_info, make_env, make_policy
    from fewhug.bus.spec import run_spec
    from fewhug.config import from_dict
    from fewhug.learner.gcsl import GCSLLearner

    cfg = from_dict(json.loads(Path(config).read_text()))
    try:
        info = env_info(make_env(cfg), cfg.seed)
        run_spec(cfg, info)
        GCSLLearner(make_policy(cfg, info), cfg.policy)
    except ValueError as e:  # a ConfigError, or the networks' own shape checks
        atomic.write_text(Path(problem), str(e))
        return
    atomic.write_text(Path(problem), "")


def cmd_run(argv):
    from fewhug.launcher import Launcher, RunFailed

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--actors", type=int)
    known, rest = pre.parse_known_args(argv)
    if known.actors is not None:
        rest += ["--bus.actors", str(known.actors)]
    try:
        cfg = parse_train_args(rest, prog="fewhug run")
        check_out_dir(cfg)
        _check_run_builds(cfg)  # before any process starts: the same one-line errors as fewhug train
        summary = Launcher(cfg).run()
    except ConfigError as e:
        print(f"fewhug run: error: {e}", file=sys.stderr)
        return 2
    except RunFailed as e:
        print(f"fewhug run: failed: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # OUT cannot be written before any role started (full, read-only)
        print(f"fewhug run: failed: could not write {e.filename or cfg.out}: {e.strerror or e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("fewhug run: stopped; every child process was stopped", file=sys.stderr)
        return 130
    print(json.dumps(summary, indent=2))
    return 0


def cmd_credentials(argv):
    parser = argparse.ArgumentParser(prog="fewhug credentials", description=(
        "Write a new credentials file (fewhug.bus.access), mode 0600: a password for every role identity of a run's "
        "bus, and one user per actor or labeller host that owns only its ids (--actor-host labA:actor-0,actor-1). "
        "Give the whole file to the router as --bus.credentials FILE; give every other host its own lines only "
        "(--from FILE --only HOST,... OUT). --users-file also writes the Zenoh usrpwd dictionary and "
        "--router-config the access rules for a plain zenohd router. --tls DIR also makes a CA and a certificate "
        "per user for mutual TLS (deploy/README.md, 'Identities per host' and 'TLS')."))
    parser.add_argument("out", type=Path, help="the credentials file to write (JSON)")
    parser.add_argument("--actor-host", action="append", default=[], metavar="HOST:ID,...", help=(
        "a host's user that runs these actor ids, and only these (repeat per host)"))
    parser.add_argument("--labeller-host", action="append", default=[], metavar="HOST:ID,...", help=(
        "a host's user that answers as these labeller ids, and only these (repeat per host)"))
    parser.add_argument("--from", dest="source", type=Path, metavar="FILE", help=(
        "copy lines of this existing credentials file instead of making new ones (with --only)"))
    parser.add_argument("--only", metavar="NAME,...", help=(
        "with --from: the role identities and hosts OUT holds (a host's copy: --only labA; the learner's host: "
        "--only learner,selector,recorder)"))
    parser.add_argument("--users-file", type=Path, help="also write zenohd's user:password dictionary here")
    parser.add_argument("--router-config", type=Path, metavar="FILE", help=(
        "also write the access rules of these users for a plain zenohd: into FILE's generated access_control "
        "block (a copy of deploy/zenoh-router-tls.json5), or a new FILE"))
    parser.add_argument("--tls", type=Path, metavar="DIR", help=(
        "also write, in DIR, a new CA (ca.pem; ca.key, keep it on this host), the router's certificate "
        "(router.pem/.key) and one per user (fewhug-learner.pem/.key, ...), keys mode 0600"))
    parser.add_argument("--router-host", action="append", default=[], metavar="HOST", help=(
        "with --tls: a DNS name or IP address clients reach the router at (repeat for more; localhost and "
        "127.0.0.1 are always in)"))
    parser.add_argument("--force", action="store_true", help="replace existing files")
    args = parser.parse_args(argv)
    from fewhug import atomic
    from fewhug.bus import access, tls
    from fewhug.bus.keys import KeySpace

    def error(text: str) -> int:
        print(f"fewhug credentials: error: {text}", file=sys.stderr)
        return 2

    if args.router_host and not args.tls:
        return error("--router-host names the router in its TLS certificate: give --tls DIR")
    if (args.source is None) != (args.only is None):
        return error("--from FILE and --only NAME,... go together (a copy of some lines of FILE)")
    if args.source and (args.actor_host or args.labeller_host or args.tls or args.users_file or args.router_config):
        return error("--from copies lines as they are: the hosts, users file, router config and certificates "
                     "come with the new credentials they were made with")
    try:
        if args.source:
            creds = access.read_credentials(args.source).only(n.strip() for n in args.only.split(",") if n.strip())
            hosts = creds.hosts
        else:
            hosts = access.parse_hosts(args.actor_host, args.labeller_host)
    except access.CredentialsError as e:
        return error(str(e))
    users = access.usernames(hosts)
    present = [p for p in [args.out] if p.exists()] + (tls.existing_files(args.tls) if args.tls else [])
    if present and not args.force:  # checked before anything is written: all new, or nothing
        more = f" and {len(present) - 3} more" if len(present) > 3 else ""
        return error(f"{', '.join(map(str, present[:3]))}{more} exist (--force replaces them; every process then "
                     f"needs the new ones)")
    router_config = None
    if args.router_config:  # made before anything is written, so a file without the markers writes nothing
        # with certificates, the rules know each user by its certificate's name too (both must match)
        block = access.access_control(KeySpace("*"), hosts,
                                      names=("usernames", "cert_common_names") if args.tls else ("usernames",))
        try:
            router_config = (access.with_access_control(args.router_config.read_text(), block, str(args.router_config))
                             if args.router_config.exists() else access.new_router_config(block, args.users_file))
        except access.CredentialsError as e:
            return error(str(e))
    if args.source:
        access.write(args.out, creds)
    else:
        creds = access.write_credentials(args.out, hosts)
    if args.users_file:
        atomic.write_text(args.users_file, access.users_dictionary(creds), mode=0o600)
    if router_config is not None:
        atomic.write_text(args.router_config, router_config)
    if args.tls:
        tls.write_certificates(args.tls, users, args.router_host, force=args.force)
    written = [p for p in (args.users_file, args.router_config) if p]
    print(f"wrote {args.out} ({', '.join(creds.names())})" + "".join(f" and {p}" for p in written))
    if args.tls:
        names = ", ".join(tls.router_hosts_with_defaults(args.router_host))
        print(f"wrote a CA, the router's certificate (for {names}) and one per user in {args.tls}")
    return 0


def cmd_replay(argv):
    def run(known, cfg, stop):
        from fewhug.replay import replay

        print(json.dumps(replay(cfg, [Path(p) for p in known.files], known.what), indent=2))

    return _service(run, argv, "fewhug replay", ("files", {"nargs": "+", "help": "MCAP files of a recording"}),
                    ("--what", {"choices": ["selector", "policy", "both"], "default": "both",
                                "help": "retrain the selector from labels, the policy from trajectories, or both"}))


COMMANDS = {"train": cmd_train, "run": cmd_run, "replay": cmd_replay, "router": cmd_router, "learner": cmd_learner,
            "selector": cmd_selector, "actor": cmd_actor, "labeller": cmd_labeller, "record": cmd_record,
            "gateway": cmd_gateway, "annotate": cmd_annotate, "credentials": cmd_credentials,
            "envs": cmd_envs}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0
    if os.getcwd() not in sys.path and "" not in sys.path:
        # the `fewhug` script does not put the current folder on sys.path and `python -m fewhug.cli` (how
        # fewhug run starts its roles) does: both find an env module there (--env my_module:MyEnv)
        sys.path.insert(0, os.getcwd())
    command = COMMANDS.get(argv[0])
    if command is None:
        print(f"fewhug: unknown command {argv[0]!r}\n\n{USAGE}", file=sys.stderr)
        return 2
    return command(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
