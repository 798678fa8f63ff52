"""The ``fewhug`` command. Each subcommand has its own ``--help``."""

from __future__ import annotations

import argparse
import json
import sys

import tyro

from fewhug.config import ConfigError, TrainConfig, defaults_for, load_file, validate

USAGE = """usage: fewhug <command> [options]

commands:
  train    train one env/method/seed in a single process (paper Algorithm 1)
  envs     list the registered environments

Run `fewhug <command> --help` for a command's options."""

TRAIN_HELP = """Train a goal-conditioned policy in one process: roll out to breadcrumbs, relabel, train,
ask comparisons of a synthetic labeller, train the goal selector, evaluate.

Configuration layers, later winning: defaults with the env's preset, then --config FILE
(YAML or JSON, nested like the options below), then the command-line flags."""


def _split_config_flag(argv: list[str]) -> tuple[str | None, list[str]]:
    """Pull ``--config FILE`` out of argv (it selects the defaults, so it is read before tyro)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config")
    known, rest = pre.parse_known_args(argv)
    return known.config, rest


def parse_train_args(argv: list[str]) -> TrainConfig:
    """Build and validate a TrainConfig from ``--config`` and flags; raises ConfigError."""
    config_path, rest = _split_config_flag(argv)
    file_data = load_file(config_path) if config_path else {}
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--env")
    env = pre.parse_known_args(rest)[0].env or file_data.get("env", TrainConfig.env)
    default = defaults_for(env, file_data)
    cfg = tyro.cli(TrainConfig, args=rest, default=default, prog="fewhug train",
                   description=TRAIN_HELP + "\n\n--config FILE  load a YAML/JSON config file first")
    return validate(cfg)


def cmd_train(argv: list[str]) -> int:
    from fewhug.train import train  # heavy imports only when training

    try:
        cfg = parse_train_args(argv)
        summary = train(cfg)
    except ConfigError as e:
        print(f"fewhug train: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


def cmd_envs(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="fewhug envs", description="List the registered environments.")
    parser.parse_args(argv)
    import gymnasium as gym

    import envs

    for name, gid in sorted(envs.ENVS.items()):
        print(f"{name:16s} {gid:28s} T={gym.spec(gid).max_episode_steps}")
    return 0


COMMANDS = {"train": cmd_train, "envs": cmd_envs}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0
    command = COMMANDS.get(argv[0])
    if command is None:
        print(f"fewhug: unknown command {argv[0]!r}\n\n{USAGE}", file=sys.stderr)
        return 2
    return command(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
