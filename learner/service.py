"""The learner process: GCSL on trajectories from the bus; publishes weights; evaluates.

Wraps the same pieces as ``fewhug train`` (GCSLLearner, TrajectoryBuffer, RunReport).
Trains at the configured replay ratio on the env steps it *received*; publishes its
backlog so actors pause rather than outrun it (which would silently lower the ratio).
"""

from __future__ import annotations

import collections
import logging
import threading
import time
import uuid

import numpy as np
import torch

from fewhug.builder import env_info, make_env, make_policy, plot_inputs, run_spec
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
from fewhug.bus.session import Deduplicator, bus_from_config
from fewhug.config import TrainConfig
from fewhug.demos import behaviour_cloning, demo_trajectories
from fewhug.nets import pick_device
from fewhug.reporting import RunReport
from learner.gcsl import GCSLLearner
from learner.replay import TrajectoryBuffer
from selector.model import GoalSelectorNet, net_distance

log = logging.getLogger("fewhug.learner")


def run_learner(cfg: TrainConfig, stop_event: threading.Event | None = None) -> dict:
    torch.set_num_threads(1)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    device = pick_device(cfg.device)
    env = make_env(cfg)
    task = env.unwrapped
    info = env_info(env, cfg.seed)
    goal = info.goal
    policy = make_policy(cfg, info, device)
    learner = GCSLLearner(policy, cfg.policy, seed=cfg.seed)
    buffer = TrajectoryBuffer(cfg.policy.buffer_trajectories)
    report = RunReport(cfg, [make_env(cfg) for _ in range(cfg.eval_episodes)], device, resume=cfg.bus.resume)
    metrics_port = metrics.serve_metrics()

    inbox: collections.deque[TrajectoryMsg] = collections.deque()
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
    env_steps = episodes = demo_steps = 0
    frontier = float("inf")
    # the same seeded demos as the selector service's warm start (fewhug.demos), kept in the buffer
    demos = demo_trajectories(cfg, rng) if cfg.demos.num_demos else []
    if cfg.bus.resume:
        # before subscribing: the actors' caches replay their history to a new subscriber at once, and
        # what the recording holds must already be known (deduplicated, counted) when it arrives
        for d in demos:
            buffer.add(d)  # the checkpoint's policy was cloned from them already
        env_steps, episodes, frontier, seen = resume_from(cfg, learner, buffer, dedup, task, goal, spec)
        latest_selector.update(version=seen.get("selector_version", 0), labels_used=seen.get("labels_used", 0))
        print(f"[learner] resumed at env steps {env_steps}, policy v{learner.version}, "
              f"{len(buffer)} trajectories rebuilt from the recording", flush=True)
    elif demos:  # paper D.1: behaviour cloning before any actor acts with the policy
        demo_steps = behaviour_cloning(learner, buffer, demos, cfg, rng)
        print(f"[learner] behaviour cloning: {len(demos)} demos ({demo_steps} env steps), "
              f"{cfg.demos.pretrain_steps} steps", flush=True)
    published["msg"] = PolicyWeights(version=learner.version, weights=state_dict_to_numpy(policy.state_dict()),
                                     samples_trained=learner.samples_trained, incarnation=incarnation)

    bus = bus_from_config(cfg.bus, spec=spec)
    keys = bus.keys
    bus.subscribe(keys.all_trajectories, on_trajectory, reliable=True)
    bus.subscribe(keys.all_selector_snapshots, on_snapshot)
    bus.queryable(keys.policy_latest, latest_weights)
    bus.declare_alive("learner", "learner", metrics_port)

    last_publish = last_status = 0.0
    stop = False
    # staleness of what each trajectory was collected with, over the last 200 taken in
    lags, selector_lags, fallbacks = (collections.deque(maxlen=200) for _ in range(3))

    def publish_weights() -> None:
        msg = PolicyWeights(version=learner.version, weights=state_dict_to_numpy(policy.state_dict()),
                            samples_trained=learner.samples_trained, incarnation=incarnation)
        with weights_lock:
            published["msg"] = msg
        bus.publish(keys.policy, msg)
        metrics.POLICY_VERSION.set(learner.version)

    def publish_status(stop_flag: bool) -> None:
        """Small and frequent: actors pause on the backlog, so it must be fresh."""
        backlog = int(learner.sample_credit / max(cfg.policy.replay_ratio, 1e-9))
        bus.publish(keys.learner_status, LearnerStatus(
            policy_version=learner.version, env_steps=env_steps, episodes=episodes, backlog_steps=backlog,
            success_rate=report.rows[-1]["success_rate"] if report.rows else 0.0, stop=stop_flag), block=stop_flag)

    def log_evaluation() -> bool:
        """Evaluate, write a metrics row and a checkpoint; True when it is time to stop."""
        done = report.evaluate(policy, {
            "env_steps": env_steps, "episodes": episodes, "labels_used": latest_selector["labels_used"],
            "frontier_distance": frontier, "policy_version": learner.version,
            "selector_version": latest_selector["version"], "grad_samples": learner.samples_trained,
            "mean_policy_lag": round(float(np.mean(lags)), 1) if lags else 0.0,
            "mean_selector_lag": round(float(np.mean(selector_lags)), 2) if selector_lags else None,
            "breadcrumb_fallback_fraction": round(float(np.mean(fallbacks)), 4) if fallbacks else None,
            "blocked_action_prob": learner.blocked_probability(buffer)})
        report.checkpoint({"learner": learner.state_dict(), "counters": {
            "env_steps": env_steps, "episodes": episodes, "frontier_distance": frontier,
            "selector_version": latest_selector["version"], "labels_used": latest_selector["labels_used"]}})
        metrics.SUCCESS_RATE.set(report.rows[-1]["success_rate"])
        metrics.STEPS_PER_SECOND.set(report.rows[-1]["steps_per_s"])
        metrics.TRAIN_SAMPLES_PER_SECOND.set(report.rows[-1]["grad_samples_per_s"])
        print(f"[learner] env steps {env_steps} {report.progress_text()}", flush=True)
        return done or env_steps >= cfg.budget_steps

    try:
        if demos and not cfg.bus.resume:
            stop = log_evaluation()  # what behaviour cloning alone achieves, at 0 env steps
        next_eval = (env_steps // cfg.eval_every_steps + 1) * cfg.eval_every_steps
        while not stop and not (stop_event and stop_event.is_set()):
            metrics.HEARTBEAT.set(time.time())
            # 1. Take in what the actors sent.
            while inbox and env_steps < cfg.budget_steps:
                traj = trajectory_from_msg(inbox.popleft())
                buffer.add(traj)
                learner.earn(traj.env_steps)
                env_steps += traj.env_steps
                episodes += 1
                lags.append(learner.version - traj.policy_version)
                if traj.selector_version >= 0:  # -1: the actor fell back (no breadcrumb from the selector)
                    selector_lags.append(latest_selector["version"] - traj.selector_version)
                fallbacks.append(traj.selector_version < 0)
                metrics.ENV_STEPS.inc(traj.env_steps)
                metrics.EPISODES.inc()
                frontier = min(frontier, float(task.oracle_distance(traj.achieved_goals, goal).min()))
            # 2. Train a slice at the replay ratio (small slices keep the loop responsive).
            trained = learner.train(buffer, max_steps=25)
            if not trained and not inbox:
                time.sleep(0.002)
            now = time.perf_counter()
            if now - last_publish >= cfg.bus.weights_every_s:
                publish_weights()
                last_publish = now
            if now - last_status >= 0.01:
                publish_status(env_steps >= cfg.budget_steps)  # at the budget, actors stop at once
                last_status = now
            # 3. Evaluate every eval_every_steps received steps.
            if env_steps >= next_eval or env_steps >= cfg.budget_steps:
                next_eval += cfg.eval_every_steps
                stop = log_evaluation()
        publish_weights()
        publish_status(True)  # tells actors to stop
        # 4. Summary and plots, with the latest selector version for the heatmap.
        selector_distance = None
        if latest_selector["weights"] is not None:
            net = GoalSelectorNet(info.net_goal, cfg.selector.net)
            net.load_state_dict(numpy_to_state_dict(latest_selector["weights"]))

            def selector_distance(states, g):
                return net_distance(net, states, g)
        visited = buffer.sample_states(3000, rng) if len(buffer) else None
        plot_goal, visited, selector_distance = plot_inputs(task, info, goal, visited, selector_distance)
        return report.finish({"env_steps": env_steps, "episodes": episodes,
                              "labels_used": latest_selector["labels_used"]}, task, plot_goal, visited,
                             selector_distance,
                             latest_selector["version"], extra={
                                 "actors": cfg.bus.actors, "envs_per_actor": cfg.bus.envs_per_actor,
                                 "demo_env_steps": demo_steps,
                                 # stopped: by a signal before its target or budget
                                 "status": "completed" if stop else "stopped"})
    finally:
        bus.close()


def resume_from(cfg: TrainConfig, learner: GCSLLearner, buffer: TrajectoryBuffer, dedup: Deduplicator,
                task, goal: np.ndarray, spec=None) -> tuple[int, int, float, dict]:
    """Load OUT/checkpoint.pt (if there is one yet) and rebuild the replay buffer from the recording.

    The counters come from the recording, not the checkpoint: every distinct trajectory recorded
    (by sender and sequence number) counts once, including those that arrived after the last
    checkpoint, and is marked seen so a resend from an actor's cache is not counted again. The
    replay-ratio credit is what those env steps earned minus what the checkpoint had trained.
    """
    from pathlib import Path

    from fewhug.replay import read_recording

    path = Path(cfg.out) / "checkpoint.pt"
    counters = {}
    if path.exists():
        state = torch.load(path, weights_only=False)
        learner.load_state_dict(state["learner"])
        counters = state.get("counters", {})
    else:  # died before its first evaluation: a fresh policy, but the data and counters are not lost
        log.warning("bus.resume: no checkpoint at %s yet; the policy starts afresh", path)
    recorded: dict = {}
    trajs, _answers, skipped = read_recording(sorted((Path(cfg.out) / "mcap").glob("*.mcap")), spec, recorded)
    if skipped:
        log.warning("bus.resume: skipped %d recorded messages that are malformed or do not fit this run", skipped)
        metrics.BUS_MALFORMED.labels("recorded").inc(skipped)
    env_steps = episodes = 0
    frontier = float("inf")
    for msg in trajs:
        if env_steps >= cfg.budget_steps:
            break  # the live learner stops taking in at the budget too
        dedup.first_time(msg.actor_id, msg.seq)
        env_steps += msg.env_steps
        episodes += 1
        frontier = min(frontier, float(task.oracle_distance(msg.achieved_goals, goal).min()))
    for msg in trajs[:episodes][-cfg.policy.buffer_trajectories:]:
        buffer.add(trajectory_from_msg(msg))
    if counters.get("env_steps", 0) > env_steps:  # no recording (bus.record off) or one cut short
        log.warning("bus.resume: the recording holds %d env steps, the checkpoint %d; counting from the checkpoint "
                    "(exact only with the recorder on)", env_steps, counters["env_steps"])
        env_steps, episodes = counters["env_steps"], counters["episodes"]
        frontier = min(frontier, counters.get("frontier_distance", float("inf")))
    learner.sample_credit = max(env_steps * cfg.policy.replay_ratio - learner.samples_trained, 0.0)
    # The former learner may have published (and reported) versions past its last checkpoint: continue
    # above all of them, so a version number never names two nets.
    last_row = _last_metrics_row(Path(cfg.out))
    learner.version = max(learner.version, recorded["max_policy_version"] + 1, last_row.get("policy_version", -1) + 1)
    for key in ("selector_version", "labels_used"):  # a row may be newer than the checkpoint (killed in between)
        counters[key] = max(counters.get(key, 0), last_row.get(key, 0))
    # the selector version and labels it last reported: a metrics row never shows fewer than before
    return env_steps, episodes, frontier, counters


def _last_metrics_row(out) -> dict:
    import json

    path = out / "metrics.jsonl"
    lines = [x for x in path.read_text().splitlines() if x.strip()] if path.exists() else []
    try:
        return json.loads(lines[-1]) if lines else {}
    except ValueError:  # a torn last line (killed mid-write): the one before
        return json.loads(lines[-2]) if len(lines) > 1 else {}
