"""An actor says what it waits for (issue 39): no weights yet, a selector that does not answer, a learner behind,
a learner whose status stopped. Through its actor_state queryable, its fewhug_actor_state metric and `fewhug actor
status`; and it collects again once the learner is back. The test plays the learner and a hung selector on a
real router; the actor is the real node (in a thread)."""

import subprocess
import sys
import threading
import time
import urllib.request

from prometheus_client.parser import text_string_to_metric_families

from fewhug.actors.loop import (
    WAITING_FOR_BACKLOG,
    WAITING_FOR_LEARNER,
    WAITING_FOR_SELECTOR,
    WAITING_FOR_WEIGHTS,
    ActorLoop,
)
from fewhug.bus.codec import ACTOR_STATES, ActorControl, LearnerStatus, PolicyWeights, state_dict_to_numpy
from fewhug.cli import parse_train_args
from tests.helpers import free_endpoint, reply, wait_until

LEARNER_TIMEOUT_S = 2.0


def test_the_loops_waits_are_states_on_the_wire():
    assert {WAITING_FOR_LEARNER, WAITING_FOR_BACKLOG, WAITING_FOR_WEIGHTS, WAITING_FOR_SELECTOR} <= set(ACTOR_STATES)


def test_the_pause_rules_in_their_order():
    loop = ActorLoop(parse_train_args(["--bus.learner-timeout-s", "15", "--bus.max-backlog-steps", "300"]), 50)
    assert loop.wait_reason(None, 0, False, warming_up=True) is None  # a warm-up acts at random: no weights needed
    assert loop.wait_reason(None, 0, False, warming_up=False) == WAITING_FOR_WEIGHTS
    assert loop.wait_reason(14.0, 301, False, warming_up=False) == WAITING_FOR_BACKLOG
    assert loop.wait_reason(16.0, 301, False, warming_up=False) == WAITING_FOR_LEARNER  # away comes first
    assert loop.wait_reason(16.0, 0, True, warming_up=False) == WAITING_FOR_LEARNER
    assert loop.wait_reason(1.0, 300, True, warming_up=False) is None


def test_an_actors_share_of_the_warm_up_and_its_go_steps_are_fewhug_trains():
    cfg = parse_train_args(["--exploration.random-episodes", "10"])
    assert ActorLoop(cfg, 50).random_share == 10 and ActorLoop(cfg, 50, actors=3).random_share == 4
    assert ActorLoop(parse_train_args(["--demos.num-demos", "2"]), 50).random_share == 0  # demos: cloned policy
    e = cfg.exploration
    loop = ActorLoop(cfg, 50)
    assert loop.go_steps(0) == min(50, e.horizon_start)
    assert loop.go_steps(10 * e.horizon_every) == min(50, e.horizon_start + 10 * e.horizon_growth)
    assert loop.go_steps(10**9) == 50


def actor_metric_states(bus) -> dict:
    """The actor's fewhug_actor_state series from its own /metrics (the port its liveliness token names)."""
    ports = [port for role, ident, port in bus.alive(timeout=2.0) if role == "actor" and ident == "actor-0"]
    assert ports and ports[0], "the actor announced no metrics port"
    text = urllib.request.urlopen(f"http://127.0.0.1:{ports[0]}/metrics", timeout=10).read().decode()
    family = next(f for f in text_string_to_metric_families(text) if f.name == "fewhug_actor_state")
    return {s.labels["state"]: s.value for s in family.samples}


class LearnerStandIn:
    """Publishes a learner status every 0.2 s while ``speaking`` (the test changes what it says)."""

    def __init__(self, bus):
        self.bus, self.speaking, self.backlog, self.stop = bus, threading.Event(), 0, False
        self.done = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self):
        while not self.done.is_set():
            if self.speaking.is_set():
                self.bus.publish(self.bus.keys.learner_status,
                                 LearnerStatus(1, 0, 0, self.backlog, 0.0, self.stop), block=True)
            time.sleep(0.2)


def test_an_actor_whose_learner_stops_publishing_status_says_it_waits_for_its_learner(tmp_path):
    from fewhug.actors.service import run_actor
    from fewhug.builder import env_info, make_env, make_policy
    from fewhug.bus.session import bus_from_config

    endpoint = free_endpoint()
    flags = ["--env", "four_rooms", "--bus.connect", endpoint, "--bus.run-id", "waits", "--out", str(tmp_path),
             "--bus.learner-timeout-s", str(LEARNER_TIMEOUT_S), "--exploration.random-episodes", "0",
             "--policy.net.hidden-sizes", "32", "32", "--selector.net.hidden-sizes", "32", "32", "--no-progress"]
    cfg = parse_train_args(flags)
    router = bus_from_config(cfg.bus, mode="router", listen=endpoint)
    stop, collected = threading.Event(), []
    actor = threading.Thread(target=lambda: collected.append(run_actor(cfg, "actor-0", 0, stop)), daemon=True)
    learner = selector = status = None
    held: list = []  # the hung selector's queries: held, so none is answered or closed
    try:
        learner, selector = bus_from_config(cfg.bus), bus_from_config(cfg.bus)
        # a hung selector: it takes every breadcrumb request and answers none (each times out at the actor)
        selector.session.declare_queryable(selector.keys.breadcrumb, held.append)
        status = LearnerStandIn(learner)
        status.speaking.set()
        actor.start()
        key = learner.keys.actor_state("actor-0")

        def state() -> str:
            return reply(learner, key).state

        # the warm-up is none: it waits for the learner's weights rather than act with its own random init
        assert wait_until(lambda: state() == WAITING_FOR_WEIGHTS, 120)
        info = env_info(make_env(cfg), 0)
        learner.publish(learner.keys.policy, PolicyWeights(1, state_dict_to_numpy(make_policy(cfg, info).state_dict()),
                                                           incarnation="standin"), block=True)
        # every breadcrumb request times out: between its episodes it waits for the selector
        assert wait_until(lambda: state() == WAITING_FOR_SELECTOR, 120)
        assert wait_until(lambda: actor_metric_states(learner)[WAITING_FOR_SELECTOR] == 1.0, 60)
        status.backlog = 10 * cfg.bus.max_backlog_steps  # the learner is behind: the actor holds
        assert wait_until(lambda: state() == WAITING_FOR_BACKLOG, 120)
        assert wait_until(lambda: actor_metric_states(learner)[WAITING_FOR_BACKLOG] == 1.0, 60)

        status.speaking.clear()  # the learner stops publishing (hung or dead)
        assert wait_until(lambda: state() == WAITING_FOR_LEARNER, LEARNER_TIMEOUT_S + 120)
        metric = actor_metric_states(learner)
        assert metric[WAITING_FOR_LEARNER] == 1.0 and sum(metric.values()) == 1.0, metric
        assert set(metric) == set(ACTOR_STATES)  # every state is a series (0 when not held)
        said = subprocess.run([sys.executable, "-m", "fewhug.cli", "actor", "status", "--bus.connect", endpoint,
                               "--bus.run-id", "waits"], capture_output=True, text=True, timeout=120)
        assert said.returncode == 0 and "actor-0: waiting_for_learner (" in said.stdout, (said.stdout, said.stderr)
        assert state() == WAITING_FOR_LEARNER  # still: nothing it waits for came
        # an operator's state comes first (`fewhug actor pause` waits to see "paused"), then the wait again
        learner.publish(learner.keys.actor_control, ActorControl("pause", "actor-0", "test"), block=True)
        assert wait_until(lambda: state() == "paused", 60)
        learner.publish(learner.keys.actor_control, ActorControl("resume", "actor-0", "test"), block=True)
        assert wait_until(lambda: state() == WAITING_FOR_LEARNER, 60)

        status.backlog = 0
        status.speaking.set()  # the learner is back: the actor collects again
        assert wait_until(lambda: state() != WAITING_FOR_LEARNER, 120)
        assert wait_until(lambda: actor_metric_states(learner)[WAITING_FOR_LEARNER] == 0.0, 60)
        status.stop = True  # the learner says the run is over: the actor ends on its own
        actor.join(timeout=120)
        assert not actor.is_alive() and collected and collected[0] > 0
    finally:
        stop.set()
        if status is not None:
            status.done.set()
            status.thread.join(timeout=10)
        if actor.ident is not None:
            actor.join(timeout=60)
        held.clear()
        for bus in (learner, selector):
            if bus is not None:
                bus.close()
        router.close()
