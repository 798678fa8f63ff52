"""``fewhug train``: the paper's Algorithm 1 in one process, top to bottom.

The same pieces (ExplorationActor, LearnerLoop, SelectorLoop, labellers) are what the
distributed services drive over the bus; here one loop drives them in turn:

    roll out to a breadcrumb -> store (every N episodes: ask M comparisons, train the selector)
    -> train the policy at the replay ratio -> evaluate when due (``LearnerLoop.step``, as the learner node).
"""

from __future__ import annotations

import collections

import numpy as np
import torch
from tqdm import tqdm

from fewhug.actors.loop import ActorLoop
from fewhug.actors.robot import make_actor_env
from fewhug.actors.rollout import ExplorationActor
from fewhug.builder import env_info, make_env, plot_inputs
from fewhug.config import BASELINES, TrainConfig, validate
from fewhug.demos import demo_trajectories
from fewhug.labeller_gateway.synthetic import SyntheticLabeller
from fewhug.learner.loop import LearnerLoop, StepHooks
from fewhug.nets import pick_device
from fewhug.reporting import RunReport
from fewhug.selector.loop import SelectorLoop
from fewhug.types import Trajectory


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
    # -- assemble the pieces: the same loops the learner and selector services drive -----
    env = make_env(cfg)
    task = env.unwrapped
    info = env_info(env, cfg.seed)
    goal = info.goal
    report = RunReport(cfg, [make_env(cfg) for _ in range(cfg.eval_episodes)], device)  # wall clock starts here
    if cfg.method in BASELINES:  # the PPO baselines: SB3's own loop
        from fewhug.learner.baselines.ppo import train_ppo

        return train_ppo(cfg, report, device)
    learning = LearnerLoop(cfg, info, task, report, device, rng)
    selecting = SelectorLoop(cfg, info, task, device, candidates=learning.buffer)  # one process: one buffer
    sampler = selecting.sampler(selecting.selector.distance)
    labeller = SyntheticLabeller(cfg.labeller, cfg.labeller_params, task.oracle_distance, rng,
                                 default_wrong_goal=info.start)
    actor = ExplorationActor(make_actor_env(cfg), cfg.exploration, rng, seed=cfg.seed)
    schedule = ActorLoop(cfg, info.horizon)  # the warm-up and go-phase cap an actor node keeps too
    policy = learning.policy
    breadcrumb_ranks: list[float] = []  # how good each breadcrumb was by the oracle, since the last evaluation
    bar = tqdm(total=cfg.budget_steps, unit="step", dynamic_ncols=True, disable=not cfg.progress,
               desc=f"{cfg.env}/{cfg.method}/s{cfg.seed}", mininterval=1.0)

    def selector_turn(traj: Trajectory) -> None:
        """The selector's part of each trajectory, as the learner takes it in (before it trains and evaluates)."""
        selecting.observe(traj, store=False)  # the buffer it draws from is the learner's: already stored
        # Every N episodes ask M comparisons; answers train the selector (the selector node's schedule).
        selecting.step(rng, labeller)

    incoming: collections.deque[Trajectory] = collections.deque()  # the episode just run
    hooks = StepHooks(taken_in=selector_turn, row=lambda: {
        "breadcrumb_oracle_rank": round(float(np.mean(breadcrumb_ranks)), 4) if breadcrumb_ranks else None},
        checkpoint=lambda: {"selector": selecting.selector.state_dict()})

    def learner_step() -> bool:
        """The learner's schedule (``LearnerLoop.step``, as the learner node's): take in what the actor ran,
        train on it at the replay ratio, evaluate when due; True when it is time to stop."""
        result = learning.step(incoming, selecting, hooks=hooks)
        if result.evaluated:
            breadcrumb_ranks.clear()
            bar.set_postfix_str(report.progress_text())
        return result.done

    # -- demonstrations (paper D.1): BC pretraining and selector warm start -----------
    done = False
    if cfg.demos.num_demos:
        demos = demo_trajectories(cfg, rng)
        learning.pretrain(demos)
        selecting.warm_start(demos, rng)
        done = learner_step()  # evaluates what behaviour cloning alone achieves, at 0 env steps

    # -- the loop ------------------------------------------------------------------------
    stopped = False  # Ctrl-C: the summary and the plots are still written
    try:
        while not done:
            # 1. Exploration: command a breadcrumb, then explore (Algorithm 2).
            warmup = schedule.warming_up(learning.episodes)
            breadcrumb = None
            if not warmup:
                candidates, idx = selecting.choose_breadcrumb(sampler, goal, rng)
                if idx is not None:
                    breadcrumb = candidates[idx]
                    if candidates.ndim == 2:
                        breadcrumb_ranks.append(oracle_rank(task.oracle_distance(candidates, goal), idx))
            traj = actor.run_episode(None if warmup else policy.act, breadcrumb,
                                     schedule.go_steps(learning.episodes))
            traj.policy_version, traj.selector_version = learning.learner.version, selecting.version
            bar.update(traj.env_steps)

            # 2. Store it (the selector takes its turn: selector_turn) and train the policy by hindsight
            # relabelling at the replay ratio; 3. evaluate on the true goal every eval_every_steps env steps.
            incoming.append(traj)
            done = learner_step()
    except KeyboardInterrupt:
        stopped = True
    bar.close()
    plot_goal, visited, plot_distance = plot_inputs(task, info, goal, learning.visited_states(),
                                                    selecting.selector.distance
                                                    if cfg.method == "fewhug" and selecting.closest is None else None)
    return report.finish(learning.counters(selecting.labels_used), task, plot_goal, visited, plot_distance,
                         selecting.version, extra={"demo_env_steps": learning.demo_steps,
                                                   "status": "stopped" if stopped else "completed"})
