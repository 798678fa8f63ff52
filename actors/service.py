"""An actor process: K envs in lockstep, rolling out to breadcrumbs from the selector service.

Wraps the same pieces as ``fewhug train`` (ExplorationActor, run_lockstep). Takes
newer policy weights between episodes; asks the selector for one breadcrumb per
episode and falls back (last good breadcrumb, else the true goal) if it does not
answer in time; publishes each trajectory with a sequence number. The next episode's
breadcrumbs are asked while this episode runs, so the envs never wait for the selector's
round trip (a breadcrumb is then one episode older: it is drawn from the states visited before).
"""

from __future__ import annotations

import concurrent.futures
import logging
import math
import threading
import time

import numpy as np
import torch

from fewhug.actors.robot import RobotControls
from fewhug.actors.rollout import EpisodeInterrupted, ExplorationActor, run_lockstep
from fewhug.builder import env_info, go_steps, make_actor_env, make_env, make_policy, random_episodes, run_spec
from fewhug.bus import metrics
from fewhug.bus.codec import (
    ActorControl,
    ActorState,
    BreadcrumbReply,
    BreadcrumbRequest,
    LearnerStatus,
    PolicyWeights,
    numpy_to_state_dict,
    trajectory_to_msg,
)
from fewhug.bus.keys import incarnation
from fewhug.config import TrainConfig
from fewhug.service import Service

log = logging.getLogger("fewhug.actor")


def learner_backlog(status: LearnerStatus | None, sent_since: int) -> int:
    """The learner's backlog as an actor estimates it: the last reported one plus what was sent since (counted
    for every actor). Decoupled collection: the learner counts as backlog only what is below its replay-ratio
    floor, and what was sent since its status eats its headroom above that floor first."""
    if status is None:
        return sent_since
    return status.backlog_steps + max(sent_since - status.headroom_steps, 0)


def run_actor(cfg: TrainConfig, actor_id: str, index: int = 0, stop_event: threading.Event | None = None) -> int:
    """Returns the number of env steps this actor collected.

    Trajectories are sent as ``<actor_id>@<random nonce>`` (``keys.incarnation``) so a restarted actor's
    sequence numbers never collide with its previous life's in the consumers' deduplication.
    """
    torch.set_num_threads(1)
    seed = cfg.seed * 1000 + 17 * (index + 1)
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    k = cfg.bus.envs_per_actor
    stopping = threading.Event()  # the service or the learner says stop: a wait for an operator ends

    def waiting() -> None:  # while an operator's pause, stop or reset holds the envs
        metrics.HEARTBEAT.set(time.time())
        report_state()

    controls = RobotControls(should_stop=stopping.is_set, on_wait=waiting)
    clocks = [make_actor_env(cfg, controls) for _ in range(k)]
    actors = [ExplorationActor(clock, cfg.exploration, rng, seed=seed + i) for i, clock in enumerate(clocks)]

    def actor_state() -> ActorState:
        rates = [c.control_hz for c in clocks]
        return ActorState(actor_id, controls.state, float(np.mean(rates)), clocks[0].target_hz,
                          sum(c.late_steps for c in clocks))

    reported_late = [0]

    def report_state() -> None:
        s = actor_state()
        for name in RobotControls.STATES:
            metrics.ACTOR_STATE.labels(name).set(float(name == s.state))
        metrics.ACTOR_CONTROL_HZ.set(s.control_hz)
        metrics.ACTOR_TARGET_HZ.set(s.target_hz)
        metrics.ACTOR_LATE_STEPS.inc(s.late_steps - reported_late[0])
        reported_late[0] = s.late_steps
    info = env_info(make_env(cfg), seed)
    goal = info.goal
    policy = make_policy(cfg, info)
    state = {"weights": None, "status": None, "status_at": None, "unseen_steps": 0}
    lock = threading.Lock()

    def on_weights(key, msg) -> None:
        if isinstance(msg, PolicyWeights):
            with lock:
                held = state["weights"]
                # newer within one learner incarnation; a restarted learner's versions start below
                if held is None or msg.incarnation != held.incarnation or msg.version > held.version:
                    state["weights"] = msg

    def on_status(key, msg) -> None:
        if isinstance(msg, LearnerStatus):
            with lock:
                state["status"], state["status_at"] = msg, time.monotonic()
                state["unseen_steps"] = 0  # the learner's backlog now includes what we sent
            if msg.stop:
                stopping.set()

    def on_control(key, msg: ActorControl) -> None:
        if msg.actor_id in ("*", actor_id):
            controls.apply(msg.action)
            log.warning("operator %s: %s (now %s)", msg.operator or "?", msg.action, controls.state)
            report_state()

    service = Service(cfg, "actor", actor_id, spec=run_spec(cfg, info), stop_event=stop_event)
    bus, keys = service.bus, service.keys
    controls.should_stop = lambda: stopping.is_set() or service.stop_event.is_set()
    bus.subscribe(keys.policy, on_weights)
    bus.subscribe(keys.learner_status, on_status)
    bus.subscribe(keys.actor_control, on_control)
    bus.queryable(keys.actor_state(actor_id), lambda request: actor_state())
    report_state()
    service.announce()
    sender = incarnation(actor_id)
    traj_pub = bus.reliable_publisher(keys.trajectory(actor_id))
    late = bus.query(keys.policy_latest, timeout=2.0)  # a late joiner starts from the current weights
    if isinstance(late, PolicyWeights):
        on_weights(keys.policy_latest, late)

    policy_version, policy_incarnation = -1, None
    paused_for_learner = False
    last_good = [None] * k
    seq = episodes = steps = 0
    # this actor's share of the run's random warm-up (as in fewhug train)
    random_share = math.ceil(random_episodes(cfg) / max(cfg.bus.actors, 1))

    def breadcrumb(i: int):
        t = time.perf_counter()
        reply = bus.query(keys.breadcrumb, BreadcrumbRequest(actor_id=actor_id, goal=goal),
                          timeout=cfg.bus.breadcrumb_timeout_s)
        metrics.BREADCRUMB_LATENCY.observe(time.perf_counter() - t)
        if isinstance(reply, BreadcrumbReply):
            last_good[i] = reply.breadcrumb
            return reply.breadcrumb, reply.selector_version
        metrics.BREADCRUMB_FALLBACKS.labels("last_good" if last_good[i] is not None else "true_goal").inc()
        return last_good[i], -1

    asker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="breadcrumbs")  # one: last_good is its own
    next_crumbs: concurrent.futures.Future | None = None

    def every_env():
        return [breadcrumb(i) for i in range(k)]

    def ask_breadcrumbs():
        """This episode's breadcrumbs (asked during the last one) and the next episode's, asked now."""
        nonlocal next_crumbs
        t = time.perf_counter()
        crumbs = (next_crumbs or asker.submit(every_env)).result()
        metrics.BREADCRUMB_WAIT.observe(time.perf_counter() - t)
        next_crumbs = asker.submit(every_env)
        return zip(*crumbs)

    try:
        while service.running():
            with lock:
                weights, status, unseen = state["weights"], state["status"], state["unseen_steps"]
                status_at = state["status_at"]
            if status is not None and status.stop:
                break
            # The learner is away (died, restarting): pause rather than collect what it may never take in;
            # what was sent and not yet taken is held in the publisher's cache and replayed to it.
            if status_at is not None and time.monotonic() - status_at > cfg.bus.learner_timeout_s:
                if not paused_for_learner:
                    log.warning("no learner status for %.0f s: pausing", cfg.bus.learner_timeout_s)
                    paused_for_learner = True
                time.sleep(0.05)
                continue
            paused_for_learner = False
            # Wait rather than outrun the learner (that would silently lower its replay ratio).
            if learner_backlog(status, unseen * cfg.bus.actors) > cfg.bus.max_backlog_steps:
                time.sleep(0.002)
                continue
            if weights is not None and (weights.version, weights.incarnation) != (policy_version, policy_incarnation):
                policy.load_state_dict(numpy_to_state_dict(weights.weights))
                policy_version, policy_incarnation = weights.version, weights.incarnation
                metrics.POLICY_VERSION.set(policy_version)
            if status is not None:
                metrics.POLICY_LAG.set(max(status.policy_version - max(policy_version, 0), 0))
            global_episodes = status.episodes if status is not None else episodes
            warmup = episodes < random_share
            if not warmup and weights is None:
                time.sleep(0.05)  # act with the learner's policy, never with this process's random init
                continue
            crumbs, sel_versions = ask_breadcrumbs() if not warmup else ([None] * k, [0] * k)
            try:
                trajs = run_lockstep(actors, lambda o, g: policy.act(o, g), list(crumbs),
                                     go_steps(cfg, global_episodes, info.horizon), use_policy=not warmup)
            except EpisodeInterrupted:  # stopping while an operator's pause or a manual reset held the envs
                continue
            report_state()
            for traj, sv in zip(trajs, sel_versions):
                if traj.env_steps == 0:
                    continue  # halted before its first step: nothing to learn from
                traj.policy_version, traj.selector_version = max(policy_version, 0), sv
                if sv >= 0:
                    metrics.SELECTOR_VERSION.set(sv)  # the version this actor's breadcrumbs came from
                traj_pub.publish(trajectory_to_msg(traj, sender, seq))
                seq += 1
                steps += traj.env_steps
                with lock:
                    state["unseen_steps"] += traj.env_steps
                metrics.ENV_STEPS.inc(traj.env_steps)
                metrics.EPISODES.inc()
            episodes += k
        return steps
    finally:
        stopping.set()
        asker.shutdown(wait=True, cancel_futures=True)  # a query in flight ends within its timeout
        service.close()
