"""``fewhug train``: the paper's Algorithm 1 in one process, top to bottom.

The same pieces (ExplorationActor, GCSLLearner, GoalSelector, samplers, labellers)
are what the distributed services wrap; here one loop drives them in turn:

    roll out to a breadcrumb -> store -> train the policy at the replay ratio
    -> every N episodes ask M comparisons -> train the selector -> evaluate.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import envs
from actors.rollout import ExplorationActor, cut_unchanged
from fewhug import plots
from fewhug.config import ConfigError, TrainConfig, to_dict, validate
from fewhug.evaluation import evaluate
from fewhug.nets import pick_device
from fewhug.types import Comparison, Trajectory
from labeller_gateway.synthetic import SyntheticLabeller
from learner.gcsl import GCSLLearner
from learner.policy import GoalConditionedPolicy
from learner.replay import TrajectoryBuffer
from selector.breadcrumbs import LowDensitySampler, OracleSampler, SelectorSampler, TrueGoalSampler
from selector.model import GoalSelector
from selector.queries import choose_pairs


def make_env(cfg: TrainConfig):
    """The configured env; a bad env kwarg becomes a ConfigError naming it."""
    try:
        return envs.make(cfg.env, **cfg.env_kwargs)
    except TypeError as e:  # unexpected keyword from the env constructor
        raise ConfigError(f"env_kwargs: {e}") from None
    except ValueError as e:
        raise ConfigError(f"env_kwargs: {e}" if cfg.env in envs.ENVS else f"env: {e}") from None


def make_sampler(cfg: TrainConfig, selector: GoalSelector, task):
    if cfg.method == "fewhug":
        return SelectorSampler(selector.distance, cfg.selector.temperature)
    if cfg.method == "oracle":
        return OracleSampler(task.oracle_distance)
    if cfg.method == "gcsl":
        return TrueGoalSampler()
    return LowDensitySampler()


def breadcrumb_candidates(buffer: TrajectoryBuffer, cfg, rng: np.random.Generator) -> np.ndarray:
    """Visited states the sampler chooses a breadcrumb from."""
    if cfg.candidates == "recent":
        pool = buffer.recent_states(cfg.candidate_trajectories, cfg.candidate_steps)
        if len(pool) > cfg.num_candidates:
            pool = pool[rng.choice(len(pool), cfg.num_candidates, replace=False)]
        return pool
    return buffer.sample_states(cfg.num_candidates, rng)


def machine() -> str:
    return f"{platform.node()} {platform.machine()} {torch.get_num_threads()} torch thread(s), device {{}}"


def demo_trajectories(cfg: TrainConfig, rng: np.random.Generator) -> list[Trajectory]:
    """Scripted demonstrations from jittered starts, with no-change steps cut like any rollout."""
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
        o, ag, act = cut_unchanged(np.asarray(observations), np.asarray(achieved), np.asarray(actions))
        demos.append(Trajectory(o, ag, act, commanded_goal=obs["desired_goal"], env_steps=len(actions)))
    return demos


def train(cfg: TrainConfig) -> dict:
    validate(cfg)
    torch.set_num_threads(1)  # one core per process; the runner scales by processes
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    device = pick_device(cfg.device)
    out = Path(cfg.out)
    (out / "plots").mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(to_dict(cfg), indent=2))

    # -- assemble the pieces ---------------------------------------------------------
    env = make_env(cfg)
    task = env.unwrapped
    eval_envs = [make_env(cfg) for _ in range(cfg.eval_episodes)]
    first_obs, _ = env.reset(seed=cfg.seed)
    goal = first_obs["desired_goal"].copy()
    obs_dim, goal_dim = first_obs["observation"].shape[-1], first_obs["achieved_goal"].shape[-1]
    policy = GoalConditionedPolicy(obs_dim, goal_dim, env.action_space, cfg.policy.net).to(device)
    learner = GCSLLearner(policy, cfg.policy, seed=cfg.seed)
    buffer = TrajectoryBuffer(cfg.policy.buffer_trajectories)
    selector = GoalSelector(goal_dim, cfg.selector, device, seed=cfg.seed)
    sampler = make_sampler(cfg, selector, task)
    labeller = SyntheticLabeller(cfg.labeller, cfg.labeller_params, task.oracle_distance, rng,
                                 default_wrong_goal=first_obs["achieved_goal"])
    actor = ExplorationActor(env, cfg.exploration, rng, seed=cfg.seed)
    T = env.spec.max_episode_steps if env.spec and env.spec.max_episode_steps else task.max_episode_steps

    # -- demonstrations (paper D.1): BC pretraining and selector warm start -----------
    demo_steps = 0
    if cfg.demos.num_demos:
        demos = demo_trajectories(cfg, rng)
        demo_steps = sum(d.env_steps for d in demos)
        for d in demos:
            buffer.add(d)
        for _ in range(cfg.demos.pretrain_steps):
            learner.step(*buffer.sample_relabelled(cfg.policy.batch_size, rng))
        for _ in range(cfg.demos.warm_start_pairs):
            d = demos[int(rng.integers(len(demos)))]
            i, j = sorted(rng.choice(len(d.achieved_goals), size=2, replace=False))
            selector.labels.add(Comparison(d.achieved_goals[j], d.achieved_goals[i], goal, "left", "demo"))
        selector.train_round()

    # -- the loop ------------------------------------------------------------------------
    env_steps = episodes = labels_used = eval_env_steps = 0
    frontier_distance = float("inf")  # closest any visited state got to the goal (oracle units)
    next_eval = cfg.eval_every_steps
    rows: list[dict] = []
    at_target_streak = 0
    t0 = time.perf_counter()
    metrics_file = (out / "metrics.jsonl").open("w")
    bar = tqdm(total=cfg.budget_steps, unit="step", dynamic_ncols=True, disable=not cfg.progress,
               desc=f"{cfg.env}/{cfg.method}/s{cfg.seed}", mininterval=1.0)

    def act(obs, g):
        return policy.act(obs, g)

    def log_evaluation() -> bool:
        """Evaluate, write a metrics row and a checkpoint; True when it is time to stop."""
        nonlocal eval_env_steps, at_target_streak
        result = evaluate(policy, eval_envs, seed=1_000_000 + cfg.seed * 1000)
        eval_env_steps += result.env_steps
        wall = time.perf_counter() - t0
        row = {"env_steps": env_steps, "episodes": episodes, "labels_used": labels_used,
               "success_rate": result.success_rate, "eval_env_steps": eval_env_steps,
               "mean_final_distance": round(result.mean_final_distance, 4),
               "frontier_distance": round(frontier_distance, 4) if frontier_distance < float("inf") else None,
               "policy_version": learner.version, "selector_version": selector.version,
               "grad_samples": learner.samples_trained, "wall_s": round(wall, 2),
               "steps_per_s": round(env_steps / wall, 1),
               "grad_samples_per_s": round(learner.samples_trained / wall, 1)}
        rows.append(row)
        metrics_file.write(json.dumps(row) + "\n")
        metrics_file.flush()
        bar.set_postfix_str(f"success {result.success_rate:.2f} labels {labels_used} "
                            f"policy v{learner.version} selector v{selector.version} {row['steps_per_s']:.0f} steps/s")
        at_target_streak = at_target_streak + 1 if result.success_rate >= cfg.target_success else 0
        _checkpoint(out, cfg, learner, selector, row)
        return at_target_streak >= 2 and not cfg.full_budget

    if cfg.demos.num_demos:
        log_evaluation()  # what behaviour cloning alone achieves, at 0 env steps
    while env_steps < cfg.budget_steps:
        # 1. Exploration: command a breadcrumb, then explore (Algorithm 2).
        warmup = episodes < cfg.exploration.random_episodes and not cfg.demos.num_demos
        breadcrumb = None
        if not warmup and len(buffer):
            candidates = breadcrumb_candidates(buffer, cfg.selector, rng)
            idx = sampler.choose(candidates, goal, rng)
            breadcrumb = None if idx is None else candidates[idx]
        e = cfg.exploration
        go_steps = min(T, e.horizon_start + e.horizon_growth * (episodes // e.horizon_every))
        traj = actor.run_episode(None if warmup else act, breadcrumb, go_steps)
        traj.policy_version, traj.selector_version = learner.version, selector.version
        episodes += 1
        env_steps += traj.env_steps
        bar.update(traj.env_steps)

        # 2. Store and train the policy by hindsight relabelling at the replay ratio.
        buffer.add(traj)
        frontier_distance = min(frontier_distance, float(task.oracle_distance(traj.achieved_goals, goal).min()))
        learner.earn(traj.env_steps)
        learner.train(buffer)

        # 3. Every N episodes ask M comparisons; answers train the selector.
        frozen = cfg.selector.freeze_after_labels is not None and labels_used >= cfg.selector.freeze_after_labels
        if cfg.method == "fewhug" and episodes % cfg.queries.every_episodes == 0 and not frozen:
            new = 0
            for left, right in choose_pairs(buffer, cfg.queries, rng):
                answer = labeller.answer(left, right, goal)
                if answer is None:
                    continue  # the annotator is silent: nothing to store, nothing counted
                selector.labels.add(Comparison(left, right, goal, answer, labeller.labeller_id))
                labels_used += 1
                new += 1
            if new:
                selector.train_round()

        # 4. Evaluate on the true goal every eval_every_steps training steps.
        if env_steps >= next_eval or env_steps >= cfg.budget_steps:
            next_eval += cfg.eval_every_steps
            if log_evaluation():
                break
    bar.close()
    metrics_file.close()

    bar.close()
    metrics_file.close()

    summary = _summary(cfg, rows, env_steps, labels_used, episodes, demo_steps, time.perf_counter() - t0, device)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    _plots(cfg, out, rows, task, selector, buffer, goal, rng)
    return summary


def _checkpoint(out: Path, cfg: TrainConfig, learner: GCSLLearner, selector: GoalSelector, row: dict) -> None:
    tmp = out / "checkpoint.pt.tmp"
    torch.save({"config": to_dict(cfg), "learner": learner.state_dict(), "selector": selector.state_dict(),
                "progress": row}, tmp)
    tmp.replace(out / "checkpoint.pt")  # atomic: a crash never leaves a half-written checkpoint


def _summary(cfg, rows, env_steps, labels_used, episodes, demo_steps, wall, device) -> dict:
    hit = next((r for r in rows if r["success_rate"] >= cfg.target_success), None)
    return {
        "env": cfg.env, "method": cfg.method, "seed": cfg.seed, "labeller": cfg.labeller,
        "env_steps": env_steps, "episodes": episodes, "labels_used": labels_used,
        "final_success_rate": rows[-1]["success_rate"] if rows else 0.0,
        "best_success_rate": max((r["success_rate"] for r in rows), default=0.0),
        "final_distance": rows[-1]["mean_final_distance"] if rows else None,
        "frontier_distance": rows[-1]["frontier_distance"] if rows else None,
        "env_steps_to_target": hit["env_steps"] if hit else None,
        "labels_to_target": hit["labels_used"] if hit else None,
        "wall_s_to_target": hit["wall_s"] if hit else None,
        "eval_env_steps": rows[-1]["eval_env_steps"] if rows else 0,
        "demo_env_steps": demo_steps,
        "wall_s": round(wall, 2),
        "steps_per_s": round(env_steps / max(wall, 1e-9), 1),
        "machine": machine().format(device),
    }


def _plots(cfg, out, rows, task, selector, buffer, goal, rng) -> None:
    if rows:
        plots.learning_curve(rows, out / "plots" / "learning_curve.png", f"{cfg.env} / {cfg.method} / seed {cfg.seed}",
                             cfg.target_success)
    try:
        task.heatmap_grid(2)
    except (NotImplementedError, AttributeError):
        return  # not a 2-D env
    visited = buffer.sample_states(3000, rng) if len(buffer) else None
    if cfg.method == "fewhug":
        plots.distance_heatmap(task, selector.distance, goal, out / "plots" / "selector_heatmap.png",
                               f"learned selector v{selector.version} ({cfg.env})", visited)
    plots.distance_heatmap(task, task.oracle_distance, goal, out / "plots" / "oracle_heatmap.png",
                           f"oracle distance ({cfg.env})", visited)
