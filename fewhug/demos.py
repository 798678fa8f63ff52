"""Demonstrations (paper D.1), once for both runners: scripted demos, behaviour cloning on them,
and the selector's warm start. ``fewhug train`` calls these in one process; in ``fewhug run`` the
learner service clones and the selector service warm-starts, each from the same seeded demos."""

from __future__ import annotations

import numpy as np

from fewhug.actors.rollout import cut_redundant
from fewhug.builder import make_env
from fewhug.config import TrainConfig
from fewhug.types import Comparison, Trajectory


def demo_trajectories(cfg: TrainConfig, rng: np.random.Generator) -> list[Trajectory]:
    """Scripted demonstrations from jittered starts, cut like any rollout."""
    env = make_env(cfg)
    demos = []
    for i in range(cfg.demos.num_demos):
        obs, _ = env.reset(seed=10_000 + cfg.seed * 100 + i)
        observations, achieved, actions = [obs["observation"]], [obs["achieved_goal"]], []
        for a in env.unwrapped.scripted_demo(rng):
            obs, *_ = env.step(a)
            observations.append(obs["observation"])
            achieved.append(obs["achieved_goal"])
            actions.append(a)
        o, ag, act = cut_redundant(np.asarray(observations), np.asarray(achieved), np.asarray(actions),
                                   cfg.exploration.cut_loops, cfg.exploration.loop_tolerance)
        demos.append(Trajectory(o, ag, act, commanded_goal=obs["desired_goal"], env_steps=len(actions)))
    return demos


def behaviour_cloning(learner, buffer, demos: list[Trajectory], cfg: TrainConfig, rng: np.random.Generator) -> int:
    """Put the demos in the replay buffer and pretrain on them (relabelled); returns their env steps."""
    for d in demos:
        buffer.add(d)
    for _ in range(cfg.demos.pretrain_steps):
        learner.step(*buffer.sample_relabelled(cfg.policy.batch_size, rng))
    return sum(d.env_steps for d in demos)


def warm_start_comparisons(demos: list[Trajectory], goal: np.ndarray, cfg: TrainConfig,
                           rng: np.random.Generator) -> list[Comparison]:
    """Later-is-closer pairs from the demos (not counted as labels: nobody was asked)."""
    out = []
    for _ in range(cfg.demos.warm_start_pairs):
        d = demos[int(rng.integers(len(demos)))]
        i, j = sorted(rng.choice(len(d.achieved_goals), size=2, replace=False))
        out.append(Comparison(d.achieved_goals[j], d.achieved_goals[i], goal, "left", "demo"))
    return out
