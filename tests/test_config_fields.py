"""Every TrainConfig field means the same in ``fewhug run`` as in ``fewhug train``, or ``fewhug run``
rejects it at once.

How: the config is tracked (every field a FewHug module reads is recorded), ``fewhug train`` runs a
few hundred env steps, then the distributed roles (router, learner, selector, labeller, actor, as
``fewhug run`` starts them, here in threads) run the same config. A field the single-process run reads
that no distributed role reads is one ``fewhug run`` would silently ignore.
"""

import ast
import dataclasses
import sys
import threading
from pathlib import Path

from fewhug.cli import parse_train_args
from tests.helpers import all_fields, free_endpoint

# Read only on some paths: not by the four-rooms configuration tracked here (why, per field).
PATH_ONLY = {
    "policy.net.conv_channels": "image observations only",
    "policy.net.image_features": "image observations only",
    "selector.net.conv_channels": "image observations only",
    "selector.net.image_features": "image observations only",
    "exploration.reach_pixel_threshold": "image observations only",
    "labeller_params.flip_prob": "the noisy profile",
    "labeller_params.left_prob": "the biased profile",
    "labeller_params.wrong_goal": "the adversarial profile",
    "labeller_params.silent_after": "the silent profile",
    "labeller_params.dont_know_margin": "the unsure profile",
    "exploration.random_episodes": "runs without demos (fewhug.actors.loop.random_episodes)",
    "full_budget": "read once the target is reached twice in a row",
    **{f"ddl.{f}": "the ddl baseline (fewhug train only; tests/test_ppo_baselines.py)"
       for f in ("lr", "batch_size", "buffer_states", "train_every_episodes", "steps_per_round")},
    **{f"preferences.{f}": "the human_preferences baseline (fewhug train only; tests/test_ppo_baselines.py)"
       for f in ("normalise_reward", "normalise_states")},
}
# Fields of the distributed runner the launcher alone reads (it is not run in-process here; the test
# checks its source reads each one).
LAUNCHER_ONLY = {"bus.actors", "bus.record", "bus.restart_limit", "bus.restart_window_s", "bus.restart_backoff_s",
                 "gateway.enabled", "gateway.synthetic_annotators", "progress"}
# Fields the gateway alone reads (tests/test_gateway_*.py cover them); this test runs the bus labeller.
GATEWAY = "gateway."
# What fewhug run refuses: the field and flags that make it refuse.
RUN_REJECTS: dict[str, list[str]] = {"selector.goal_choice": ["--selector.goal-choice", "closest_pick"]}

FLAGS = ["--env", "four_rooms", "--budget-steps", "600", "--eval-every-steps", "300", "--eval-episodes", "2",
         "--policy.net.hidden-sizes", "32", "32", "--selector.net.hidden-sizes", "32", "32",
         "--policy.replay-ratio", "5", "--selector.steps-per-round", "5", "--queries.every-episodes", "2",
         "--demos.num-demos", "2", "--demos.pretrain-steps", "5", "--labeller", "noisy", "--no-progress",
         "--exploration.random-episodes", "0"]
# serialising, validating, copying, and this test itself
SKIP_READERS = {"fewhug.config", "dataclasses", "copy", "json", "tyro", "tests"}


def tracked(cfg, reads: set, prefix: str = ""):
    """Turn every dataclass in ``cfg`` into a subclass that records each field read (outside SKIP_READERS)."""
    names = {f.name for f in dataclasses.fields(cfg)}
    for name in names:
        value = object.__getattribute__(cfg, name)
        if dataclasses.is_dataclass(value):
            tracked(value, reads, f"{prefix}{name}.")
    base = type(cfg)

    def __getattribute__(self, name, _names=names, _prefix=prefix):
        if name in _names:
            reader = sys._getframe(1).f_globals.get("__name__", "").split(".")
            if ".".join(reader[:2]) not in SKIP_READERS and reader[0] not in SKIP_READERS:
                reads.add(_prefix + name)
        return base.__getattribute__(self, name)

    cfg.__class__ = type(f"Tracked{base.__name__}", (base,), {"__getattribute__": __getattribute__})
    return cfg


def distributed_reads(cfg) -> set:
    """Run the roles fewhug run starts (router, recorder, learner, selector, labeller, an actor) on one
    tracked config, in threads, to the budget."""
    from fewhug.actors.service import run_actor
    from fewhug.bus.session import bus_from_config
    from fewhug.labeller_gateway.bus_labeller import run_labeller
    from fewhug.learner.service import run_learner
    from fewhug.recorder import run_recorder
    from fewhug.selector.service import run_selector

    reads: set = set()
    tracked(cfg, reads)
    router = bus_from_config(cfg.bus, mode="router", listen=cfg.bus.connect)
    stop = threading.Event()
    roles = [threading.Thread(target=run_selector, args=(cfg, stop), daemon=True),
             threading.Thread(target=run_labeller, args=(cfg, "synthetic-0", stop), daemon=True),
             threading.Thread(target=run_actor, args=(cfg, "actor-0", 0, stop), daemon=True),
             threading.Thread(target=run_recorder, args=(cfg, None, stop), daemon=True)]
    for t in roles:
        t.start()
    try:
        summary = run_learner(cfg, stop)  # returns at the budget; its stop status ends the actor
    finally:
        stop.set()
        for t in roles:
            t.join(timeout=30)
        router.close()
    assert summary["env_steps"] >= 600
    return reads


def launcher_reads() -> set:
    """``cfg.<section>.<field>`` attribute chains in fewhug/launcher.py's source (also through ``self.cfg``
    and through a local ``bus`` / ``gateway`` alias of the section)."""
    tree = ast.parse((Path(__file__).parents[1] / "fewhug" / "launcher.py").read_text())
    found = set()
    for node in ast.walk(tree):
        chain = []
        while isinstance(node, ast.Attribute):
            chain.append(node.attr)
            node = node.value
        if isinstance(node, ast.Name):
            chain.append(node.id)
        chain.reverse()
        if "cfg" in chain:
            found.add(".".join(chain[chain.index("cfg") + 1:]))
        elif chain and chain[0] in ("bus", "gateway"):  # a local alias of the section (bus = self.cfg.bus)
            found.add(".".join(chain))
    return found


def test_every_field_of_fewhug_train_is_honoured_by_fewhug_run_or_rejected(tmp_path):
    from fewhug.train import train

    single: set = set()
    train(tracked(parse_train_args([*FLAGS, "--out", str(tmp_path / "single")]), single))
    run = distributed_reads(parse_train_args([*FLAGS, "--out", str(tmp_path / "run"), "--bus.connect",
                                              free_endpoint(), "--bus.run-id", "fields"]))
    fields = all_fields()
    assert len(fields) > 80  # the walk found the nested sections

    # every field is read somewhere, or named with the path that reads it: no dead field
    runner_only = [f for f in fields if f.startswith(("bus.", GATEWAY))]
    unread = [f for f in fields if f not in single | run | PATH_ONLY.keys() | LAUNCHER_ONLY and f not in runner_only]
    assert not unread, f"fields no runner reads: {unread}"
    # what fewhug train reads, a distributed role reads too, or fewhug run refuses
    ignored = sorted(f for f in single if f not in run and f not in LAUNCHER_ONLY and f not in RUN_REJECTS)
    assert not ignored, f"fewhug run would silently ignore: {ignored}"
    # the runner's own fields: read by its roles, or by the launcher, or the gateway's
    launcher = launcher_reads()
    assert LAUNCHER_ONLY <= launcher, f"the launcher does not read {sorted(LAUNCHER_ONLY - launcher)}"
    unread_bus = [f for f in runner_only if f.startswith("bus.") and f not in run | launcher]
    assert not unread_bus, f"bus fields no role reads: {unread_bus}"
