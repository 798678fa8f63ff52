"""One configuration system: defaults + env preset, then a file, then flags; errors name the field."""

import json
import subprocess
import sys
from operator import attrgetter
from pathlib import Path

import pytest

from fewhug.builder import make_env
from fewhug.cli import main, parse_train_args
from fewhug.config import ConfigError, TrainConfig, from_dict, validate
from tests.helpers import all_fields


def test_layers_preset_then_file_then_flags(tmp_path):
    cfg_file = tmp_path / "run.yaml"
    cfg_file.write_text("method: oracle\nselector: {temperature: 2.0}\npolicy: {net: {hidden_sizes: [64, 32]}}\n")
    cfg = parse_train_args(["--config", str(cfg_file), "--env", "maze", "--selector.temperature", "0.5"])
    assert cfg.method == "oracle"  # from the file
    assert cfg.selector.temperature == 0.5  # flag beats file
    assert cfg.policy.net.hidden_sizes == (64, 32)
    assert cfg.exploration.sticky_prob == 0.9  # maze preset
    assert cfg.budget_steps == 3_000_000


def test_the_few_labels_file_sets_the_label_budget_schedule_and_nothing_else():
    """deploy/few_labels.yaml (the schedule bench/results/README.md measured) loads, validates and changes only
    its four fields, on an env whose preset does not set them; four rooms' preset is that schedule."""
    path = Path(__file__).resolve().parents[1] / "deploy" / "few_labels.yaml"
    fields = {"queries.every_episodes", "queries.stop_at_goal", "selector.true_goal_once_reached",
              "selector.score_scale"}
    cfg, default = parse_train_args(["--config", str(path), "--env", "pusher_walls"]), \
        parse_train_args(["--env", "pusher_walls"])
    assert (cfg.queries.every_episodes, cfg.queries.stop_at_goal) == (40, True)
    assert (cfg.selector.true_goal_once_reached, cfg.selector.score_scale) == (True, "rank")
    changed = {name for name in all_fields() if attrgetter(name)(cfg) != attrgetter(name)(default)}
    assert changed == fields
    four_rooms, with_file = parse_train_args(["--env", "four_rooms"]), parse_train_args(["--config", str(path)])
    assert all(attrgetter(name)(four_rooms) == attrgetter(name)(cfg) for name in fields)
    assert all(attrgetter(name)(four_rooms) == attrgetter(name)(with_file) for name in all_fields())


def test_env_kwargs_from_the_command_line():
    cfg = parse_train_args(["--env-kwargs", '{"goal": [0.3, 0.3], "start_jitter": 0.0}'])
    assert cfg.env_kwargs == {"goal": [0.3, 0.3], "start_jitter": 0.0}
    env = make_env(cfg)
    obs, _ = env.reset(seed=0)
    assert obs["desired_goal"].tolist() == pytest.approx([0.3, 0.3])


@pytest.mark.parametrize("data,field", [
    ({"selector": {"temprature": 1.0}}, "temprature"),
    ({"policy": {"lr": "fast"}}, "policy.lr"),
    ({"nonsense": 1}, "nonsense"),
])
def test_file_errors_name_the_field(data, field):
    with pytest.raises(ConfigError, match=field):
        from_dict(data)


@pytest.mark.parametrize("mutate,field", [
    (lambda c: setattr(c.selector, "temperature", 0.0), "selector.temperature"),
    (lambda c: setattr(c.policy, "batch_size", 0), "policy.batch_size"),
    (lambda c: setattr(c.exploration, "sticky_prob", 1.5), "exploration.sticky_prob"),
    (lambda c: setattr(c.policy.net, "hidden_sizes", ()), "policy.net.hidden_sizes"),
    (lambda c: setattr(c, "budget_steps", -5), "budget_steps"),
    (lambda c: setattr(c, "budget_steps", 0), "budget_steps"),  # 0 is behaviour cloning alone: needs demos
    # Literal fields set in Python (the CLI checks them when parsing): a typo is an error, not a default
    (lambda c: setattr(c.selector, "score_scale", "ranks"), "selector.score_scale"),
    (lambda c: setattr(c, "method", "gcls"), "method"),
    (lambda c: setattr(c.bus, "collection", "hold"), "bus.collection"),
    # strings that reach people's pages and links: refused at start, not at the first join
    (lambda c: setattr(c.gateway, "invite_tokens", ("ok", "<b>x</b>")), "gateway.invite_tokens"),
    (lambda c: setattr(c.gateway, "admin_token", "short"), "gateway.admin_token"),
    (lambda c: setattr(c.gateway, "completion_url", "javascript:alert('{code}')"), "gateway.completion_url"),
])
def test_invalid_values_name_the_field(mutate, field):
    cfg = TrainConfig()
    mutate(cfg)
    with pytest.raises(ConfigError, match=field):
        validate(cfg)


def test_zero_budget_is_behaviour_cloning_alone():
    cfg = TrainConfig(budget_steps=0)
    cfg.demos.num_demos = 5
    assert validate(cfg) is cfg


@pytest.mark.parametrize("kwargs,field", [({"goal": [5.0, 5.0]}, "goal"), ({"gaol": [0.1, 0.1]}, "gaol"),
                                          ({"start_jitter": -1}, "start_jitter")])
def test_invalid_env_kwargs_name_the_field(kwargs, field):
    cfg = TrainConfig(env_kwargs=kwargs)
    with pytest.raises(ConfigError, match=rf"env_kwargs.*{field}"):
        make_env(cfg)


def test_unknown_env_is_an_error():
    with pytest.raises(ConfigError, match="env.*four_rooms"):
        make_env(TrainConfig(env="nowhere"))


def test_cli_reports_errors_with_the_field_and_exit_code_2(capsys, tmp_path):
    assert main(["train", "--selector.temperature", "-1", "--out", str(tmp_path)]) == 2
    assert "selector.temperature" in capsys.readouterr().err
    assert main(["train", "--env-kwargs", '{"goal": [9, 9]}', "--out", str(tmp_path)]) == 2
    assert "env_kwargs" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["train", "run"])
@pytest.mark.parametrize("setup, flags, says", [
    (lambda d: (d / "afile").write_text("x"), ["--out", "{d}/afile"], "out: {d}/afile is a file, not a folder"),
    (lambda d: None, ["--out", "/proc/fewhug-cannot"], "out: /proc/fewhug-cannot: "),
    (lambda d: None, ["--config", "{d}/missing.yaml"], "--config {d}/missing.yaml: No such file"),
    (lambda d: (d / "bad.yaml").write_text("policy: [\n"), ["--config", "{d}/bad.yaml"], "YAML error at line 2"),
    (lambda d: (d / "bad.json").write_text('{"seed": 1,}'), ["--config", "{d}/bad.json"], "JSON error at line 1"),
    (lambda d: (d / "s.yaml").write_text("policy:\n  net:\n    hidden_sizes: 256\n"), ["--config", "{d}/s.yaml"],
     "policy.net.hidden_sizes: expected a list, got 256"),
    (lambda d: (d / "m.yaml").write_text("policy: 3\n"), ["--config", "{d}/m.yaml"],
     "policy: expected a mapping of fields"),
])
def test_file_and_path_errors_are_one_line_before_anything_starts(command, setup, flags, says, tmp_path, capsys):
    setup(tmp_path)
    args = [f.format(d=tmp_path) for f in flags]
    if "--out" not in args:
        args += ["--out", str(tmp_path / "run")]
    assert main([command, *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says.format(d=tmp_path) in err[0], err
    assert not (tmp_path / "run" / "logs").exists()  # fewhug run started no process


def test_every_subcommand_has_help():
    helps = {}
    for cmd in ("--help", "train --help", "envs --help"):
        proc = subprocess.run([sys.executable, "-m", "fewhug.cli", *cmd.split()], capture_output=True, text=True,
                              timeout=120)
        assert proc.returncode == 0, proc.stderr
        assert "usage" in proc.stdout.lower()
        helps[cmd] = proc.stdout
    out = helps["train --help"]
    assert "--selector.temperature" in out and "Softmax temperature" in out  # docstrings become help


@pytest.mark.parametrize("command, says", [
    (["run"], ["Train distributed", "--actors K", "--bus.restart-limit"]),
    (["selector"], ["fewhug selector serve", "fewhug selector pin V", "rollback", "weight LABELLER W"]),
    (["selector", "list"], ["Operator control of a running selector", "--config OUT/run_config.json"]),
    (["selector", "serve"], ["The selector service", "--selector.temperature"]),
    (["actor"], ["An actor service", "--bus.envs-per-actor"]),
    (["record"], ["The recorder", "--bus.record-errors"]),
])
def test_each_subcommand_describes_itself_and_lists_its_options(command, says):
    proc = subprocess.run([sys.executable, "-m", "fewhug.cli", *command, "--help"], capture_output=True, text=True,
                          timeout=120)
    text = " ".join((proc.stdout + proc.stderr).split())  # tyro wraps lines
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert all(" ".join(w.split()) in text for w in says), [w for w in says if w not in text]
    assert "in one process: roll out" not in text  # not fewhug train's description


def test_config_round_trips_through_json(tmp_path):
    from fewhug.config import to_dict

    cfg = parse_train_args(["--method", "uniform", "--seed", "3"])
    path = tmp_path / "c.json"
    path.write_text(json.dumps(to_dict(cfg)))
    again = parse_train_args(["--config", str(path)])
    assert to_dict(again) == to_dict(cfg)


def test_the_run_progress_line_fits_80_columns_with_labels_and_versions():
    from tqdm import tqdm

    from fewhug.reporting import RUN_BAR_FORMAT, progress_text

    line = tqdm.format_meter(n=180_120, total=1_000_000, elapsed=1300.0, ncols=80, prefix="pusher_walls x8",
                             unit="step", unit_scale=True, bar_format=RUN_BAR_FORMAT,
                             postfix=progress_text(0.87, 1234, 2_701_234, 345))
    assert len(line) <= 80, line
    assert "180k/1.00M" in line and "labels 1234" in line and "pol v2701k" in line and "sel v345" in line
