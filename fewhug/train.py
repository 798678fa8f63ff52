"""``fewhug train``: the paper's Algorithm 1 in one process, top to bottom.

The same pieces (ExplorationActor, GCSLLearner, GoalSelector, samplers, labellers)
are what the distributed services wrap; here one loop drives them in turn:

    roll out to a breadcrumb -> store -> train the policy at the replay ratio
    -> every N episodes ask M comparisons -> train the selector -> evaluate.
"""

from __future__ import annotations

import numpy as np
import torch
from tqdm import tqdm

from actors.rollout import ExplorationActor
from fewhug.builder import breadcrumb_candidates, env_info, go_steps, make_env, make_policy, make_sampler, plot_inputs
from fewhug.config import TrainConfig, validate
from fewhug.demos import behaviour_cloning, demo_trajectories, warm_start_comparisons
from fewhug.nets import pick_device
from fewhug.reporting import RunReport
from fewhug.types import Comparison
from labeller_gateway.synthetic import SyntheticLabeller
from learner.gcsl import GCSLLearner
from learner.replay import TrajectoryBuffer
from selector.model import GoalSelector
from selector.queries import choose_pairs


def oracle_rank(distances: np.ndarray, chosen: int) -> float:
    """Fraction of the candidates the oracle says are closer than the chosen one (0 = the best choice).

    A diagnostic for synthetic runs: how far the breadcrumbs are from the oracle method's."""
    return float(np.mean(distances < distances[chosen]))


def train(cfg: TrainConfig) -> dict:
    validate(cfg)
    torch.set_num_threads(1)  # one core per process; the runner scales by processes
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    device = pick_device(cfg.device)
    # -- assemble the pieces ---------------------------------------------------------
    env = make_env(cfg)
    task = env.unwrapped
    eval_envs = [make_env(cfg) for _ in range(cfg.eval_episodes)]
    info = env_info(env, cfg.seed)
    goal = info.goal
    policy = make_policy(cfg, info, device)
    learner = GCSLLearner(policy, cfg.policy, seed=cfg.seed)
    buffer = TrajectoryBuffer(cfg.policy.buffer_trajectories)
    selector = GoalSelector(info.net_goal, cfg.selector, device, seed=cfg.seed)
    sampler = make_sampler(cfg, selector.distance, task)
    labeller = SyntheticLabeller(cfg.labeller, cfg.labeller_params, task.oracle_distance, rng,
                                 default_wrong_goal=info.start)
    actor = ExplorationActor(env, cfg.exploration, rng, seed=cfg.seed)
    report = RunReport(cfg, eval_envs, device)  # its wall clock starts here: demos and BC are part of the run

    # -- demonstrations (paper D.1): BC pretraining and selector warm start -----------
    demo_steps = 0
    if cfg.demos.num_demos:
        demos = demo_trajectories(cfg, rng)
        demo_steps = behaviour_cloning(learner, buffer, demos, cfg, rng)
        for c in warm_start_comparisons(demos, goal, cfg, rng):
            selector.labels.add(c)
        selector.train_round()

    # -- the loop ------------------------------------------------------------------------
    env_steps = episodes = labels_used = 0
    frontier_distance = float("inf")  # closest any visited state got to the goal (oracle units)
    breadcrumb_ranks: list[float] = []  # how good each breadcrumb was by the oracle, since the last evaluation
    reached: list[bool] = []  # whether each commanded breadcrumb was reached, since the last evaluation
    next_eval = cfg.eval_every_steps
    bar = tqdm(total=cfg.budget_steps, unit="step", dynamic_ncols=True, disable=not cfg.progress,
               desc=f"{cfg.env}/{cfg.method}/s{cfg.seed}", mininterval=1.0)

    def log_evaluation() -> bool:
        """Evaluate, write a metrics row and a checkpoint; True when it is time to stop."""
        stop = report.evaluate(policy, {
            "env_steps": env_steps, "episodes": episodes, "labels_used": labels_used,
            "frontier_distance": frontier_distance, "policy_version": learner.version,
            "selector_version": selector.version, "grad_samples": learner.samples_trained,
            "breadcrumb_oracle_rank": round(float(np.mean(breadcrumb_ranks)), 4) if breadcrumb_ranks else None,
            "breadcrumb_reached_fraction": round(float(np.mean(reached)), 4) if reached else None,
            "blocked_action_prob": learner.blocked_probability(buffer)})
        breadcrumb_ranks.clear()
        reached.clear()
        bar.set_postfix_str(report.progress_text())
        report.checkpoint({"learner": learner.state_dict(), "selector": selector.state_dict()})
        return stop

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
            if idx is not None and candidates.ndim == 2:
                breadcrumb_ranks.append(oracle_rank(task.oracle_distance(candidates, goal), idx))
        traj = actor.run_episode(None if warmup else policy.act, breadcrumb, go_steps(cfg, episodes, info.horizon))
        traj.policy_version, traj.selector_version = learner.version, selector.version
        if breadcrumb is not None:
            reached.append(traj.reached_breadcrumb)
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
            for left, right in choose_pairs(buffer, cfg.queries, rng, lambda pool: sampler.probs(pool, goal)):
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
    counters = {"env_steps": env_steps, "episodes": episodes, "labels_used": labels_used}
    visited = buffer.sample_states(3000, rng) if len(buffer) else None
    plot_goal, visited, plot_distance = plot_inputs(task, info, goal, visited,
                                                    selector.distance if cfg.method == "fewhug" else None)
    return report.finish(counters, task, plot_goal, visited, plot_distance, selector.version,
                         extra={"demo_env_steps": demo_steps})
