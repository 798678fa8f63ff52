"""Issue 18's table, replayed against a live ``fewhug run``: a stranger on the run's router, holding
the credentials an actor host has (one actor's user: the most widely copied kind), tries every attack that used
to work. Each is refused by the router (nothing it sends reaches any role) or harmless (the roles keep
their state), and the run goes on. Without credentials it cannot even connect."""

import dataclasses
import json
import subprocess
import sys
import threading

import numpy as np
import pytest
import zenoh
from helpers import free_endpoint, reply, stop_process, wait_until

from fewhug.bus.access import read_credentials
from fewhug.bus.codec import (
    BreadcrumbReply,
    DistanceReply,
    DistanceRequest,
    LabelAnswer,
    LearnerStatus,
    PolicyWeights,
    SelectorControl,
    TrajectoryMsg,
)
from fewhug.bus.keys import KeySpace
from fewhug.bus.session import Bus, zenoh_config

SMALL = ["--policy.net.hidden-sizes", "64", "64", "--selector.net.hidden-sizes", "64", "64",
         "--policy.replay-ratio", "20"]
HUGE = 10**12
FAR = np.array([7.0, -7.0], np.float32)  # outside the four-rooms map


class Watch:
    """Everything the run's bus carries, as the observer identity sees it."""

    def __init__(self, bus: Bus):
        self.lock = threading.Lock()
        self.messages: list = []
        bus.subscribe(bus.keys.everything, self._on)

    def _on(self, key, msg):
        with self.lock:
            self.messages.append((key, msg))

    def of(self, kind) -> list:
        with self.lock:
            return [m for _, m in self.messages if isinstance(m, kind)]


def test_a_stranger_with_an_actors_credentials_changes_nothing(tmp_path):
    out, endpoint = tmp_path / "run", free_endpoint()
    launcher = subprocess.Popen(
        [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "2", "--budget-steps", "200000",
         "--eval-every-steps", "100000", "--out", str(out), "--bus.connect", endpoint, "--no-progress", *SMALL],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    buses: list[Bus] = []
    try:
        assert wait_until(lambda: (out / "run_config.json").exists() and (out / "credentials.json").exists(), 60)
        assert oct((out / "credentials.json").stat().st_mode & 0o777) == "0o600"
        run_id = json.loads((out / "run_config.json").read_text())["bus"]["run_id"]
        keys, creds = KeySpace(run_id), read_credentials(out / "credentials.json")

        def connect(identity: str, ident: str | None = None) -> Bus:
            buses.append(Bus(keys, zenoh_config("client", connect=endpoint, connect_timeout_s=30,
                                                user=creds.login(identity, ident))))
            return buses[-1]

        with pytest.raises(zenoh.ZError):  # no credentials: not admitted at all
            zenoh.open(zenoh_config("client", connect=endpoint, connect_timeout_s=2.0)).close()

        observer = connect("observer")
        watch = Watch(observer)
        assert wait_until(lambda: watch.of(PolicyWeights) and len(watch.of(TrajectoryMsg)) >= 2, 240), \
            launcher.stderr.read() if launcher.poll() is not None else "no weights or trajectories"
        real = watch.of(PolicyWeights)[-1]

        stranger = connect("actor", "actor-1")  # the user of actor-1's host (fewhug run: one per actor)
        # operator controls, from a host that is not an operator's
        for control in (SelectorControl("pin", 0), SelectorControl("rollback"), SelectorControl("latest"),
                        SelectorControl("weight", labeller_id="synthetic-0", weight=0.0)):
            stranger.publish(keys.selector_control, control, block=True)
        # answers to every question, sent the moment it appears (the selector keeps the first answer)
        stranger.subscribe(keys.all_label_requests, lambda k, q: stranger.publish(
            keys.label_answer("stranger"),
            LabelAnswer(q.question_id, "stranger", 0, "right", True, q.goal, q.state_a, q.state_b, "stranger@1")))
        # the learner's authority: weights, status, stop, the latest-policy query
        zeros = {k: np.zeros_like(v) for k, v in real.weights.items()}
        stranger.publish(keys.policy, PolicyWeights(HUGE, zeros, 0, "evil"), block=True)
        stranger.queryable(keys.policy_latest, lambda req: PolicyWeights(HUGE, zeros, 0, "evil"))
        for _ in range(200):
            stranger.publish(keys.learner_status, LearnerStatus(HUGE, 0, 0, 10**9, 0.0, False))
        stranger.publish(keys.learner_status, LearnerStatus(HUGE, 0, 0, 0, 1.0, True), block=True)
        # the selector's authority: breadcrumbs to a point outside the map
        stranger.queryable(keys.breadcrumb, lambda req: BreadcrumbReply(FAR, 0))
        # liveliness of processes that do not exist
        stranger.declare_alive("learner", "fake")
        stranger.declare_alive("actor", "fake")
        # a distance query far past the cap: refused, and the selector still serves the next ones
        # (asked again while a reply misses 5 s: the selector trains between queries on a busy machine)
        version = max(m.selector_version for m in watch.of(TrajectoryMsg))
        goal = np.zeros(2, np.float32)
        assert observer.query(keys.selector_distance(version), DistanceRequest(
            np.zeros((500_000, 2), np.float32), goal), timeout=5.0) is None
        assert isinstance(reply(observer, keys.selector_distance(version), DistanceRequest(
            np.zeros((10, 2), np.float32), goal)), DistanceReply)

        # the run goes on: both actors publish well after the stop, under the real learner's policy
        seen_before = len(watch.of(TrajectoryMsg))

        def both_actors_went_on() -> bool:
            later = [m.actor_id.split("@")[0] for m in watch.of(TrajectoryMsg)[seen_before:]]
            return all(later.count(a) >= 3 for a in ("actor-0", "actor-1"))

        assert wait_until(both_actors_went_on, 240), "the actors stopped"
        assert launcher.poll() is None, launcher.stderr.read()

        # nothing the stranger sent reached any role
        assert watch.of(SelectorControl) == []
        assert [a for a in watch.of(LabelAnswer) if a.labeller_id == "stranger"] == []
        assert all(w.version < HUGE for w in watch.of(PolicyWeights))
        assert all(s.policy_version < HUGE and not s.stop and s.backlog_steps < 10**9 for s in watch.of(LearnerStatus))
        trajectories = watch.of(TrajectoryMsg)
        assert all(t.policy_version < HUGE for t in trajectories)
        assert not [t for t in trajectories if t.breadcrumb is not None and np.allclose(t.breadcrumb, FAR)]
        latest = reply(observer, keys.policy_latest)
        assert isinstance(latest, PolicyWeights) and latest.version < HUGE and latest.incarnation != "evil"
        # a learner that does not exist is refused, and so is an actor: a host is alive as its own ids only
        fakes = {role for role, ident, _ in observer.alive() if ident == "fake"}
        assert fakes == set()
        assert not reply(observer, keys.selector_versions).pinned
    finally:
        for bus in buses:
            bus.close()
        stop_process(launcher)


#: which processes of a ``fewhug run`` decode what arrives on each kind of key (liveliness ids; the
#: launcher's is the run id, "fuzz" here)
RECEIVERS = {
    "trajectory": ("learner", "selector"),
    "policy": ("actor-0", "actor-1"),
    "learner_status": ("actor-0", "actor-1", "fuzz"),
    "selector_snapshot": ("learner",),
    "label_request": ("synthetic-0",),
    "label_answer": ("selector",),
    "selector_control": ("selector",),
    "breadcrumb": ("selector",),
    "distance": ("selector",),
}


def _malformed_counted(port: int) -> float:
    import urllib.request

    from prometheus_client.parser import text_string_to_metric_families

    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    return sum(s.value for fam in text_string_to_metric_families(text) if fam.name == "fewhug_bus_malformed_dropped"
               for s in fam.samples if s.name.endswith("_total"))


def test_a_fuzz_of_every_message_type_sent_to_live_roles_crashes_none_and_each_refusal_is_counted(tmp_path):
    """Thousands of messages of every type with wrong shapes, dtypes, NaN/inf and out-of-range numbers,
    each on the key where its type belongs (reply types on the policy key: the wrong type there), sent
    to the roles of a live ``fewhug run`` by a sender holding every identity's credentials (an insider
    with broken code): no process dies or restarts, and each process counts exactly the cases it
    received that do not fit the run."""
    from test_bus_spec import _mutations, good_messages

    from fewhug.builder import env_info, make_env
    from fewhug.bus.codec import CodecError, decode, encode
    from fewhug.bus.spec import run_spec
    from fewhug.cli import parse_train_args

    out, endpoint = tmp_path / "run", free_endpoint()
    launcher = subprocess.Popen(
        [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "2", "--budget-steps", "200000",
         "--eval-every-steps", "100000", "--out", str(out), "--bus.connect", endpoint, "--no-progress",
         "--bus.run-id", "fuzz", *SMALL], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    buses: list[Bus] = []
    try:
        assert wait_until(lambda: (out / "credentials.json").exists() and (out / "run_config.json").exists(), 60)
        cfg = parse_train_args(["--config", str(out / "run_config.json")])
        info = env_info(make_env(cfg), cfg.seed)
        spec, keys, creds = run_spec(cfg, info), KeySpace("fuzz"), read_credentials(out / "credentials.json")
        logins = {who: creds.login(who) for who in creds.roles}  # and the users of an actor's and the labeller's hosts
        logins |= {"actor-0": creds.login("actor", "actor-0"), "synthetic-0": creds.login("labeller", "synthetic-0")}
        sender = {who: Bus(keys, zenoh_config("client", connect=endpoint, connect_timeout_s=30, user=login))
                  for who, login in logins.items()}
        buses += sender.values()
        observer = sender["observer"]
        ids = {ident for receivers in RECEIVERS.values() for ident in receivers}

        def ports() -> dict:
            return {ident: port for _, ident, port in observer.alive() if port is not None}

        assert wait_until(lambda: ids <= set(ports()), 240), (ports(), launcher.poll())
        # every role is serving (the actors are collecting) before the fuzz
        assert wait_until(lambda: observer.query(keys.selector_versions, timeout=1.0) is not None, 120)
        pids_before = json.loads((out / "pids.json").read_text())
        port_of = ports()
        before = {ident: _malformed_counted(port_of[ident]) for ident in ids}

        where = {  # type -> (kind of key, key, sending identity, put or query)
            "trajectory": ("trajectory", keys.trajectory("actor-0"), "actor-0", "put"),
            "policy_weights": ("policy", keys.policy, "learner", "put"),
            "learner_status": ("learner_status", keys.learner_status, "learner", "put"),
            "selector_snapshot": ("selector_snapshot", keys.selector_snapshot(999), "selector", "put"),
            "label_request": ("label_request", keys.label_request("fuzz"), "selector", "put"),
            "label_answer": ("label_answer", keys.label_answer("synthetic-0"), "synthetic-0", "put"),
            "selector_control": ("selector_control", keys.selector_control, "operator", "put"),
            "breadcrumb_request": ("breadcrumb", keys.breadcrumb, "observer", "query"),
            "distance_request": ("distance", keys.selector_distance(0), "observer", "query"),
        }
        # sent as their key's owner (a host puts only on its own ids' keys, and says so in what it sends)
        own = {"trajectory": {"actor_id": "actor-0@fuzz"},
               "label_answer": {"labeller_id": "synthetic-0", "sender": "synthetic-0@fuzz"}}
        rng = np.random.default_rng(int.from_bytes(b"fuzz", "big"))
        expected = dict.fromkeys(ids, 0)
        cases = 0
        for _ in range(20):
            for msg in good_messages(cfg, info):
                msg = dataclasses.replace(msg, **own.get(msg.TYPE, {}))
                kind, key, who, how = where.get(msg.TYPE, ("policy", keys.policy, "learner", "put"))
                for name, value in _mutations(msg, rng):
                    try:
                        data = encode(type(msg)(**{**msg.__dict__, name: value}))
                    except TypeError:
                        continue  # not even encodable: the codec refuses to send it
                    try:
                        back = decode(data)
                        part = "request" if how == "query" else "put"
                        refused = not isinstance(back, keys.message_type(key, part)) or spec.check(back) is not None \
                            or keys.wrong_sender(key, back) is not None
                    except CodecError:
                        refused = True
                    cases += 1
                    if how == "put":
                        sender[who].session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
                    else:
                        list(sender[who].session.get(key, payload=data, timeout=5.0))
                    for ident in RECEIVERS[kind]:
                        expected[ident] += refused
        print(f"fuzz: {cases} cases sent, refusals each process should count: {expected}")
        assert cases > 1500 and sum(expected.values()) > 1500

        def counted() -> dict:
            return {ident: _malformed_counted(port_of[ident]) - before[ident] for ident in ids}

        assert wait_until(lambda: counted() == expected, 120), (counted(), expected)
        # nobody died or was restarted, and the run goes on
        assert launcher.poll() is None, launcher.stderr.read()
        assert json.loads((out / "pids.json").read_text()) == pids_before
        assert reply(observer, keys.selector_versions) is not None
    finally:
        for bus in buses:
            bus.close()
        stop_process(launcher)
