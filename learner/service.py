"""The learner process: GCSL on trajectories from the bus; publishes weights; evaluates.

Drives the same ``LearnerLoop`` as ``fewhug train`` (``learner/loop.py``): this file only adapts
it to the bus. Trains at the configured replay ratio on the env steps it *received*; publishes its
backlog so actors pause rather than outrun it (which would silently lower the ratio). Started by
torchrun, it is one member of a data-parallel group (``learner/group.py``): every member takes in
and trains, rank 0 alone evaluates, checkpoints and publishes.
"""

from __future__ import annotations

import collections
import os
import threading
import time
import uuid

import numpy as np
import torch

from fewhug.builder import env_info, make_env, plot_inputs, run_spec
from fewhug.bus import metrics
from fewhug.bus.codec import (
    LearnerStatus,
    PolicyWeights,
    SelectorSnapshot,
    TrajectoryMsg,
    numpy_to_state_dict,
    state_dict_to_numpy,
    trajectory_from_msg,
)
from fewhug.bus.session import Deduplicator
from fewhug.bus.spec import MAX_COUNT
from fewhug.config import TrainConfig
from fewhug.demos import demo_trajectories
from fewhug.learner.group import LearnerGroup
from fewhug.learner.loop import LearnerLoop
from fewhug.nets import pick_device
from fewhug.reporting import RunReport
from fewhug.selector.model import GoalSelectorNet, net_distance
from fewhug.service import Service


def run_learner(cfg: TrainConfig, stop_event: threading.Event | None = None) -> dict:
    torch.set_num_threads(1)
    if cfg.bus.learner_nice:
        os.nice(cfg.bus.learner_nice)  # bus.learner_nice: collection first where the roles share cores
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    device = LearnerGroup.member_device(cfg.device, pick_device(cfg.device))
    group = LearnerGroup.join(device)  # None: the only learner
    try:
        return _run_learner(cfg, stop_event, rng, device, group)
    finally:
        if group is not None:
            group.close()


def _run_learner(cfg: TrainConfig, stop_event, rng, device, group: LearnerGroup | None) -> dict:
    leads = group is None or group.leads  # evaluates, checkpoints, publishes (rank 0 of a group)
    env = make_env(cfg)
    task = env.unwrapped
    info = env_info(env, cfg.seed)
    goal = info.goal
    report = RunReport(cfg, [make_env(cfg) for _ in range(cfg.eval_episodes)], device,
                       resume=cfg.bus.resume) if leads else None
    learning = LearnerLoop(cfg, info, task, report, device, rng, group)
    policy = learning.policy

    inbox: collections.deque[TrajectoryMsg] = collections.deque()
    # decoupled collection: the replay ratio is a ceiling and bus.min_replay_ratio a floor
    decoupled, ratio_floor = cfg.bus.collection == "decoupled", cfg.bus.min_replay_ratio
    dedup = Deduplicator("trajectory")
    latest_selector: dict = {"version": 0, "labels_used": 0, "weights": None}
    weights_lock = threading.Lock()
    incarnation = uuid.uuid4().hex[:12]
    published: dict = {"msg": None}  # nothing is served before resume / behaviour cloning is done

    def on_trajectory(key: str, msg) -> None:
        if isinstance(msg, TrajectoryMsg) and dedup.first_time(msg.actor_id, msg.seq):
            inbox.append(msg)

    def on_snapshot(key: str, msg) -> None:
        if isinstance(msg, SelectorSnapshot) and msg.version >= latest_selector["version"] \
                and msg.labels_used >= latest_selector["labels_used"]:
            latest_selector.update(version=msg.version, labels_used=msg.labels_used, weights=msg.weights)

    def latest_weights(_request):
        with weights_lock:
            return published["msg"]  # None: no reply (the actor waits for the first weights)

    spec = run_spec(cfg, info)  # what a message must look like in this run (bus and recording alike)
    # the same seeded demos as the selector service's warm start (fewhug.demos), kept in the buffer
    demos = demo_trajectories(cfg, rng) if cfg.demos.num_demos else []
    if cfg.bus.resume:
        # before subscribing: the actors' caches replay their history to a new subscriber at once, and
        # what the recording holds must already be known (deduplicated, counted) when it arrives
        for d in demos:
            learning.buffer.add(d)  # the checkpoint's policy was cloned from them already
        seen = learning.resume(dedup.first_time, spec)  # what the former learner last reported of the selector
        latest_selector.update(version=seen["selector_version"], labels_used=seen["labels_used"])
        print(f"[learner] resumed at env steps {learning.env_steps}, policy v{learning.learner.version}, "
              f"{len(learning.buffer)} trajectories rebuilt from the recording", flush=True)
    elif demos:  # paper D.1: behaviour cloning before any actor acts with the policy
        learning.pretrain(demos)
        print(f"[learner] behaviour cloning: {len(demos)} demos ({learning.demo_steps} env steps), "
              f"{cfg.demos.pretrain_steps} steps", flush=True)
    if group is not None:  # every member from rank 0's resumed state (its optimiser's moments too)
        learning.learner.load_state_dict(group.share_state(learning.learner.state_dict() if leads else None))
        print(f"[learner] rank {group.rank} of {group.size} data-parallel learners", flush=True)

    def weights_msg() -> PolicyWeights:
        return PolicyWeights(version=learning.learner.version, weights=state_dict_to_numpy(policy.state_dict()),
                             samples_trained=learning.learner.samples_trained, incarnation=incarnation)

    published["msg"] = weights_msg()
    ident = "learner" if group is None or leads else f"learner-rank{group.rank}"
    service = Service(cfg, "learner", ident, spec=spec, stop_event=stop_event)
    bus, keys = service.bus, service.keys
    bus.subscribe(keys.all_trajectories, on_trajectory, reliable=True)
    if leads:
        bus.subscribe(keys.all_selector_snapshots, on_snapshot)
        bus.queryable(keys.policy_latest, latest_weights)
    service.announce()
    metrics.REPLAY_RATIO.set(cfg.policy.replay_ratio)

    def publish_weights() -> None:
        msg = weights_msg()
        with weights_lock:
            published["msg"] = msg
        bus.publish(keys.policy, msg)
        metrics.POLICY_VERSION.set(learning.learner.version)

    def publish_status(stop_flag: bool) -> None:
        """Small and frequent: actors pause on the backlog, so it must be fresh. The backlog is every
        env step received and not trained on yet, in the inbox or as unspent credit (decoupled: those
        below the ratio floor, ``bus.min_replay_ratio``)."""
        # held: every untrained step counts; decoupled: only the steps below the replay-ratio floor
        untrained = learning.steps_below_ratio(ratio_floor) if decoupled else learning.backlog_steps
        in_inbox = sum(m.env_steps for m in list(inbox))
        backlog = untrained + in_inbox
        # decoupled: what actors send between two statuses eats this headroom first (a late status, say
        # during an evaluation, must not pause actors while the learner is far above its floor)
        headroom = max(learning.steps_above_ratio(ratio_floor, MAX_COUNT) - in_inbox, 0) if decoupled else 0
        metrics.LEARNER_BACKLOG.set(backlog)
        metrics.REPLAY_RATIO_MET.set(learning.replay_ratio_met)
        bus.publish(keys.learner_status, LearnerStatus(
            policy_version=learning.learner.version, env_steps=learning.env_steps, episodes=learning.episodes,
            backlog_steps=backlog, success_rate=report.rows[-1]["success_rate"] if report.rows else 0.0,
            stop=stop_flag, labels_used=latest_selector["labels_used"], selector_version=latest_selector["version"],
            headroom_steps=headroom),
            block=stop_flag)

    def log_evaluation() -> bool:
        """Evaluate, write a metrics row and a checkpoint; True when it is time to stop."""
        done = learning.evaluate(latest_selector["labels_used"], latest_selector["version"])
        metrics.SUCCESS_RATE.set(report.rows[-1]["success_rate"])
        metrics.STEPS_PER_SECOND.set(report.rows[-1]["steps_per_s"])
        metrics.TRAIN_SAMPLES_PER_SECOND.set(report.rows[-1]["grad_samples_per_s"])
        metrics.MEAN_POLICY_LAG.set(report.rows[-1]["mean_policy_lag"] or 0.0)
        print(f"[learner] env steps {learning.env_steps} {report.progress_text()}", flush=True)
        return done

    last_publish = last_status = 0.0
    stop = False
    try:
        if demos and not cfg.bus.resume and leads:
            stop = log_evaluation()  # what behaviour cloning alone achieves, at 0 env steps
        while True:
            stop = stop or not service.running()
            # 1. Take in what the actors sent (held: not past an evaluation that is due, which sees what was
            # taken in trained on; decoupled, or a member that does not evaluate: everything, at once).
            while not stop and inbox and not learning.at_budget and (
                    decoupled or not leads or learning.env_steps < learning.next_eval):
                traj = trajectory_from_msg(inbox.popleft())
                learning.take_in(traj, latest_selector["version"])
                if leads:
                    metrics.ENV_STEPS.inc(traj.env_steps)
                    metrics.EPISODES.inc()
            if decoupled:
                metrics.LEARNER_SKIPPED_SAMPLES.inc(learning.cap_credit(cfg.bus.max_backlog_steps))
            # 2. Train a slice at the replay ratio (small slices keep the loop responsive). A group takes the
            # steps its leader's credit pays for once every member holds data to sample, and stops when any
            # member stops (the leader's credit: a member that missed a trajectory must not hold the group back).
            steps = min(learning.learner.steps_available() if leads else 25 * (len(learning.buffer) > 0), 25)
            if group is not None:
                steps, stop = group.agree(steps, stop)
            if stop:
                break
            trained = learning.train(max_steps=steps) if leads else learning.train(exactly=steps)
            if not trained and not inbox:
                time.sleep(0.002)
            if not leads:
                continue
            now = time.perf_counter()
            if now - last_publish >= cfg.bus.weights_every_s:
                publish_weights()
                last_publish, last_status = now, 0.0  # a status right after: it records the version just published
            if now - last_status >= 0.01:
                publish_status(learning.at_budget)  # at the budget, actors stop at once
                last_status = now
            # 3. Evaluate every eval_every_steps received steps, once they are trained on.
            if learning.evaluation_due(trained_first=not decoupled):
                stop = log_evaluation()
        if not leads:
            return {"rank": group.rank if group else 0, "env_steps": learning.env_steps,
                    "grad_samples": learning.learner.samples_trained}
        publish_weights()
        publish_status(True)  # tells actors to stop
        # 4. Summary and plots, with the latest selector version for the heatmap.
        selector_distance = None
        if latest_selector["weights"] is not None:
            net = GoalSelectorNet(info.net_goal, cfg.selector.net)
            net.load_state_dict(numpy_to_state_dict(latest_selector["weights"]))

            def selector_distance(states, g):
                return net_distance(net, states, g)
        plot_goal, visited, selector_distance = plot_inputs(task, info, goal, learning.visited_states(),
                                                            selector_distance)
        return report.finish(learning.counters(latest_selector["labels_used"]), task, plot_goal, visited,
                             selector_distance, latest_selector["version"], extra={
                                 "actors": cfg.bus.actors, "envs_per_actor": cfg.bus.envs_per_actor,
                                 "demo_env_steps": learning.demo_steps,
                                 "learner_niceness": os.getpriority(os.PRIO_PROCESS, 0),  # read wall clocks with it
                                 # distinct trajectories that reached the learner: taken in, or queued at its stop
                                 "trajectories_received": learning.episodes + len(inbox),
                                 # stopped: by a signal before its target or budget
                                 "status": "completed" if stop else "stopped"})
    finally:
        service.close()
