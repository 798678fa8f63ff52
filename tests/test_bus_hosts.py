"""One identity per host, bound to what that host owns (issue 38).

First the pieces: ``fewhug credentials`` with actor and labeller hosts, a host's copy, the router config it
writes, clear errors; the one check that binds a message to its key (``KeySpace.wrong_sender``); the shape
of liveliness keys. Then a live ``fewhug run`` whose router applies the rules generated for a deployment
with two stranger hosts: labB (actor-2, not started) and labD (labeller lab-9, not started). Holding their
credentials, a stranger tries to publish, answer, be alive and squat sequence numbers as the run's own
actors (host labA) and labeller (host labC); none of it reaches a role, the census counts the real actors
only, and the learner (also restarted from the recording) and the selector take in every real trajectory
and answer."""

import dataclasses
import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import urllib.request

import numpy as np
import pytest
import zenoh
from helpers import free_endpoint, stop_process, wait_until
from prometheus_client.parser import text_string_to_metric_families

from fewhug.bus import access, metrics
from fewhug.bus.codec import (
    ActorControl,
    ActorState,
    LabelAnswer,
    LearnerStatus,
    TrajectoryMsg,
)
from fewhug.bus.keys import KeySpace, incarnation, sender_owner
from fewhug.bus.session import Bus, zenoh_config
from fewhug.cli import main

HOSTS = ["--actor-host", "labA:actor-0,actor-1", "--actor-host", "labB:actor-2",
         "--labeller-host", "labC:synthetic-0", "--labeller-host", "labD:lab-9"]


def _credentials(tmp_path, *flags):
    out = tmp_path / "credentials.json"
    assert main(["credentials", str(out), *HOSTS, *flags]) == 0
    return out


# -- the pieces ---------------------------------------------------------------------------------
def test_credentials_make_a_user_per_host_that_owns_its_ids_and_a_copy_per_host(tmp_path, capsys):
    path = _credentials(tmp_path, "--users-file", str(tmp_path / "users.txt"))
    assert oct(path.stat().st_mode & 0o777) == "0o600"
    data = json.loads(path.read_text())
    # readable: the role lines as before, and the hosts with the ids each owns
    assert set(data) == {*access.IDENTITIES, "hosts"} and all(isinstance(data[who], str) for who in access.IDENTITIES)
    assert {h: {k: v for k, v in e.items() if k != "password"} for h, e in data["hosts"].items()} == {
        "labA": {"actors": ["actor-0", "actor-1"]}, "labB": {"actors": ["actor-2"]},
        "labC": {"labellers": ["synthetic-0"]}, "labD": {"labellers": ["lab-9"]}}
    creds = access.read_credentials(path)
    assert creds.login("actor", "actor-1") == ("fewhug-host-labA", data["hosts"]["labA"]["password"])
    assert creds.login("labeller", "lab-9")[0] == "fewhug-host-labD"
    assert creds.login("learner") == ("fewhug-learner", data["learner"])
    users = (tmp_path / "users.txt").read_text().splitlines()
    assert [u.split(":")[0] for u in users] == access.usernames(creds.hosts) and len(set(users)) == 11
    # a host's copy holds its own line only; the learner's host its roles'
    lab_b = tmp_path / "labB.json"
    assert main(["credentials", str(lab_b), "--from", str(path), "--only", "labB"]) == 0
    assert oct(lab_b.stat().st_mode & 0o777) == "0o600"
    assert json.loads(lab_b.read_text()) == {"hosts": {"labB": data["hosts"]["labB"]}}
    learner_host = tmp_path / "learner.json"
    assert main(["credentials", str(learner_host), "--from", str(path), "--only", "learner,selector,recorder"]) == 0
    assert json.loads(learner_host.read_text()) == {w: data[w] for w in ("learner", "selector", "recorder")}
    # with its copy, labB's actor finds its user, and another host's actor is told which file lacks it
    copy = access.read_credentials(lab_b)
    assert copy.login("actor", "actor-2")[0] == "fewhug-host-labB"
    with pytest.raises(access.CredentialsError, match=r"no host user that owns actor id 'actor-0'.*--actor-host"):
        copy.login("actor", "actor-0")
    with pytest.raises(access.CredentialsError, match="holds no password for 'learner'"):
        copy.login("learner")
    # an older file of role lines only still reads
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"learner": "pw", "observer": "pw2"}))
    assert access.read_credentials(old).login("observer") == ("fewhug-observer", "pw2")
    capsys.readouterr()


@pytest.mark.parametrize("argv, says", [
    (["--actor-host", "labA"], "expected HOST:ID"),
    (["--actor-host", "labA:"], "expected HOST:ID"),
    (["--actor-host", "labA:actor-0", "--actor-host", "labB:actor-0"], "'actor-0' is owned by both 'labA' and 'labB'"),
    (["--actor-host", "lab A:actor-0"], "host name 'lab A' is not valid"),
    (["--actor-host", "labA:<b>x</b>"], "actor id '<b>x</b>' is not valid"),
    (["--labeller-host", "labC:gateway-1"], "may not start with 'gateway-'"),
    (["--only", "labA"], "--from FILE and --only NAME,... go together"),
])
def test_credentials_refuse_what_cannot_be_used_in_one_line_and_write_nothing(tmp_path, capsys, argv, says):
    out = tmp_path / "c.json"
    assert main(["credentials", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert says in err and err.startswith("fewhug credentials: error: ") and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_a_credentials_file_that_cannot_be_used_says_why(tmp_path):
    cases = {
        '{"learner": "pw", "actor": "pw"}': "shared 'actor' password",
        '{"wizard": "pw"}': "unknown identities ['wizard']",
        '{"learner": ""}': "password of learner must be a non-empty string",
        '{"hosts": {"labA": {"actors": ["a-0"]}}}': "host 'labA' needs a non-empty \"password\"",
        '{"hosts": {"labA": {"password": "pw", "actors": "a-0"}}}': "lists of ids",
        '{"hosts": {"labA": {"password": "pw"}}}': "host 'labA' owns no actor or labeller id",
        '{"hosts": {"a": {"password": "p", "actors": ["x"]}, "b": {"password": "q", "actors": ["x"]}}}':
            "'x' is owned by both",
        '[1, 2]': "must be a JSON object",
        'not json': "is not JSON",
    }
    for i, (text, says) in enumerate(cases.items()):
        path = tmp_path / f"c{i}.json"
        path.write_text(text)
        with pytest.raises(access.CredentialsError) as e:
            access.read_credentials(path)
        assert says in str(e.value) and str(path) in str(e.value), (text, str(e.value))
    full = _credentials(tmp_path)
    with pytest.raises(access.CredentialsError, match="no identity or host 'labZ'"):
        access.read_credentials(full).only(["labZ"])


def test_credentials_write_the_router_config_of_the_deployment(tmp_path, capsys):
    # a new file: users file and the generated rules, which Zenoh reads as such
    fresh = tmp_path / "router.json5"
    _credentials(tmp_path, "--users-file", str(tmp_path / "users.txt"), "--router-config", str(fresh))
    block = access.access_control(KeySpace("*"), access.read_credentials(tmp_path / "credentials.json").hosts)
    cfg = zenoh.Config.from_file(str(fresh))
    assert json.loads(cfg.get_json("transport/auth/usrpwd/dictionary_file")) == str(tmp_path / "users.txt")
    rules = json.loads(cfg.get_json("access_control"))
    assert [r["id"] for r in rules["rules"]] == [r["id"] for r in block["rules"]]
    assert {s["id"] for s in rules["subjects"]} == {*access.IDENTITIES, "host-labA", "host-labB", "host-labC",
                                                    "host-labD"}
    # an existing config (a copy of the shipped one): only its generated block is replaced
    from test_bus_access import SHIPPED

    copy = tmp_path / "copy.json5"
    copy.write_text(SHIPPED.read_text())
    assert main(["credentials", str(tmp_path / "c2.json"), *HOSTS, "--router-config", str(copy), "--force"]) == 0
    before, after = SHIPPED.read_text(), copy.read_text()
    begin = access.BEGIN
    assert after.split(begin)[0] == before.split(begin)[0] and after.split(access.END)[1] == before.split(access.END)[1]
    assert "host-labD" in after and "host-labD" not in before
    # one without the markers is refused, and nothing is written
    plain = tmp_path / "plain.json5"
    plain.write_text("{ mode: 'router' }")
    assert main(["credentials", str(tmp_path / "c3.json"), *HOSTS, "--router-config", str(plain)]) == 2
    assert "BEGIN access_control" in capsys.readouterr().err
    assert plain.read_text() == "{ mode: 'router' }" and not (tmp_path / "c3.json").exists()


def _trajectory(actor_id: str, seq: int = 0) -> TrajectoryMsg:
    xs = np.zeros((3, 2), np.float32)
    return TrajectoryMsg(actor_id, seq, xs, xs, np.zeros(2, np.int64), xs[0], None, 2, False, 0, 0)


def _answer(labeller_id: str, sender: str, seq: int = 0, question: str = "q1") -> LabelAnswer:
    g = np.zeros(2, np.float32)
    return LabelAnswer(question, labeller_id, seq, "left", True, g, g, g, sender)


def test_a_message_that_names_its_sender_is_bound_to_that_senders_key():
    keys = KeySpace("r")
    cases = [  # (key, message, refused)
        (keys.trajectory("actor-0"), _trajectory("actor-0@1f2e"), False),
        (keys.trajectory("actor-2"), _trajectory("actor-0@1f2e"), True),
        (keys.trajectory("actor-0"), _trajectory("actor-0"), False),
        (keys.trajectory("actor-0"), _trajectory("actor-00@x"), True),
        (keys.actor_state("actor-0"), ActorState("actor-0", "running", 1.0, 0.0, 0), False),
        (keys.actor_state("actor-2"), ActorState("actor-0", "running", 1.0, 0.0, 0), True),
        (keys.label_answer("lab-1"), _answer("lab-1", "lab-1@9a"), False),
        (keys.label_answer("lab-1"), _answer("lab-1", ""), False),
        (keys.label_answer("lab-9"), _answer("lab-1", "lab-1@9a"), True),  # another's sender
        (keys.label_answer("lab-9"), _answer("lab-1", ""), True),
        (keys.label_answer("lab-9"), _answer("lab-1", "lab-9@x"), True),  # its sender, another's labeller id
        # a gateway's answers carry the annotators' ids, under the gateway's sender
        (keys.label_answer("gateway-8700"), _answer("annotator-7", "gateway-8700@ab"), False),
        (keys.label_answer("gateway-8700"), _answer("annotator-7", ""), True),
        (keys.label_answer("gateway-8700"), _answer("annotator-7", "gateway-8701@ab"), True),
        (keys.breadcrumb, _trajectory("anyone"), False),  # a key no one owns: nothing to bind (its type is checked)
    ]
    for key, msg, refused in cases:
        wrong = keys.wrong_sender(key, msg)
        assert (wrong is not None) == refused, (key, msg.TYPE, wrong)
        assert wrong is None or wrong.reason == "wrong_sender"
    assert "wrong_sender" in metrics.DROP_REASONS


def test_each_life_of_a_sender_has_its_own_name_and_liveliness_keys_have_one_shape():
    names = {incarnation("actor-0") for _ in range(100)}
    assert len(names) == 100 and {sender_owner(n) for n in names} == {"actor-0"}
    keys = KeySpace("r")
    assert keys.parse_alive(keys.alive("actor", "actor-0", 9100)) == ("actor", "actor-0", 9100)
    assert keys.parse_alive(keys.alive("actor", "actor-0")) == ("actor", "actor-0", None)
    for bad in ("fewhug/r/alive/actor/actor-0/notaport", "fewhug/r/alive/wizard/x", "fewhug/r/alive/actor/a/1/2",
                "fewhug/other/alive/actor/a", "fewhug/r/alive/actor"):
        with pytest.raises(ValueError):
            keys.parse_alive(bad)


# -- a live run with stranger hosts ---------------------------------------------------------------
SMALL = ["--policy.net.hidden-sizes", "64", "64", "--selector.net.hidden-sizes", "64", "64",
         "--policy.replay-ratio", "20"]
MARK = 424242
"""The policy version a stranger's trajectories carry (the run's own never get near it)."""


class Watch:
    """What the observer's Bus lets through: trajectories and answers (reliably: every one published), the
    learner's statuses. A trajectory carrying ``MARK`` is a stranger's: counted apart, never taken as real."""

    def __init__(self, bus: Bus):
        self.lock = threading.Lock()
        self.trajectories: dict = {}  # (sender, seq) -> message
        self.answers: dict = {}
        self.squats = 0  # a stranger's trajectories that got through to the observer
        self.status: LearnerStatus | None = None
        bus.subscribe(bus.keys.all_trajectories, self._on_trajectory, reliable=True)
        bus.subscribe(bus.keys.all_label_answers, self._on_answer, reliable=True)
        bus.subscribe(bus.keys.learner_status, self._on_status)

    def _on_trajectory(self, key, msg):
        with self.lock:
            if msg.policy_version == MARK:
                self.squats += 1
            else:
                self.trajectories.setdefault((msg.actor_id, msg.seq), msg)

    def _on_answer(self, key, msg):
        with self.lock:
            self.answers.setdefault((msg.sender, msg.seq), msg)

    def _on_status(self, key, msg):
        with self.lock:
            self.status = msg

    def of(self, actor: str) -> list[TrajectoryMsg]:
        with self.lock:
            return sorted((m for m in self.trajectories.values() if sender_owner(m.actor_id) == actor),
                          key=lambda m: m.seq)


def _scrape(port: int) -> dict:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for fam in text_string_to_metric_families(text) for s in fam.samples}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A ``fewhug run`` (2 actors on host labA, the synthetic labeller on host labC) on the rules of a
    deployment that also has the stranger hosts labB and labD; the observer watching."""
    tmp = tmp_path_factory.mktemp("hosts")
    creds_path = _credentials(tmp)
    out, endpoint = tmp / "run", free_endpoint()
    launcher = subprocess.Popen(
        [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "2", "--budget-steps",
         "1000000", "--eval-every-steps", "500000", "--out", str(out), "--bus.connect", endpoint, "--no-progress",
         "--bus.run-id", "hosts", "--bus.credentials", str(creds_path), *SMALL],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    keys, creds = KeySpace("hosts"), access.read_credentials(creds_path)
    buses: list[Bus] = []

    def connect(role: str, ident: str | None = None) -> Bus:
        buses.append(Bus(keys, zenoh_config("client", connect=endpoint, connect_timeout_s=60,
                                            user=creds.login(role, ident))))
        return buses[-1]

    try:
        observer = connect("observer")
        watch = Watch(observer)
        ready = wait_until(lambda: len(watch.of("actor-0")) >= 2 and len(watch.of("actor-1")) >= 1
                           and watch.answers, 300)
        assert ready, launcher.stderr.read() if launcher.poll() is not None else "no trajectories or answers"
        yield dataclasses.make_dataclass("Run", ["out", "keys", "observer", "watch", "connect", "launcher"])(
            out, keys, observer, watch, connect, launcher)
    finally:
        for bus in buses:
            bus.close()
        stop_process(launcher)


def _ports(observer: Bus) -> dict:
    return {(role, ident): port for role, ident, port in observer.alive() if port is not None}


def test_a_host_cannot_speak_answer_or_count_as_another_hosts_actor(run):
    keys, observer, watch = run.keys, run.observer, run.watch
    stranger = run.connect("actor", "actor-2")  # host labB's user
    wrong_before = metrics.BUS_MALFORMED.labels("wrong_sender")._value.get()  # the observer's Bus, in this process
    real = watch.of("actor-0")[-1]
    fake = dataclasses.replace(real, policy_version=MARK)
    # trajectories as actor-0: on its key (the router refuses it), on labB's own (dropped: not its sender's)
    stranger.session.put(keys.trajectory("actor-0"), _encoded(fake))
    stranger.reliable_publisher(keys.trajectory("actor-0")).publish(fake)
    stranger.reliable_publisher(keys.trajectory("actor-2")).publish(fake)
    # actor-0's state: a queryable on its key (refused), and an answer on labB's own key claiming to be it
    forged = ActorState("actor-0", "estopped", 12345.0, 0.0, 0)
    stranger.queryable(keys.actor_state("actor-0"), lambda req: forged)
    stranger.queryable(keys.actor_state("actor-2"), lambda req: forged)
    # liveliness as another host's actor, as one that does not exist, as another role
    for role, ident, port in (("actor", "actor-0", None), ("actor", "actor-0", 9999), ("actor", "ghost", None),
                              ("actor", "ghost", 1), ("learner", "actor-2", None), ("labeller", "actor-2", None)):
        stranger.declare_alive(role, ident, port)

    # the real actors answer for their state; the forged answer never reaches the observer
    states: list = []
    assert wait_until(lambda: states.extend(observer.query_all(keys.all_actor_states, timeout=2.0))
                      or {s.actor_id for s in states} >= {"actor-0", "actor-1"}, 120)
    assert {s.actor_id for s in states} == {"actor-0", "actor-1"} and all(s.control_hz != 12345.0 for s in states)
    assert all(s.control_hz != 12345.0 for s in observer.query_all(keys.actor_state("actor-0"), timeout=2.0))
    assert wait_until(lambda: metrics.BUS_MALFORMED.labels("wrong_sender")._value.get() > wrong_before, 60)
    # the forged trajectory reached no one: the observer, the learner and the selector dropped it as wrong_sender
    assert wait_until(lambda: all(_scrape(_ports(observer)[(role, ident)]).get(
        ("fewhug_bus_malformed_dropped_total", (("reason", "wrong_sender"),)), 0) >= 1
        for role, ident in (("learner", "learner"), ("selector", "selector"))), 120)
    assert watch.squats == 0

    # the census: no token of labB's went through, so the selector counts the 2 real actors only
    def census() -> float:
        port = _ports(observer)[("selector", "selector")]
        return _scrape(port)[("fewhug_alive_processes", (("of_role", "actor"),))]

    tokens = {(r, i) for r, i, _ in observer.alive()}
    assert {("actor", "actor-0"), ("actor", "actor-1")} <= tokens
    assert not tokens & {("actor", "ghost"), ("learner", "actor-2"), ("labeller", "actor-2"), ("actor", "actor-2")}
    assert wait_until(lambda: census() == 2, 60)
    # its own id counts once however many tokens it holds, and a token of another shape counts nothing
    stranger.declare_alive("actor", "actor-2")
    stranger.declare_alive("actor", "actor-2", 1234)
    stranger.session.liveliness().declare_token(f"{keys.alive('actor', 'actor-2')}/notaport")
    assert wait_until(lambda: {("actor", "actor-2", None), ("actor", "actor-2", 1234)} <= set(observer.alive()), 60)
    assert wait_until(lambda: census() == 3, 60)
    assert not wait_until(lambda: census() != 3, 5.0), "two tokens of one id, or a malformed one, counted"
    stranger.close()
    assert wait_until(lambda: census() == 2, 60)


def _encoded(msg) -> bytes:
    from fewhug.bus.codec import encode

    return encode(msg)


def test_a_labeller_host_cannot_answer_as_another_labeller_or_squat_its_sequence(run):
    keys, watch = run.keys, run.watch
    stranger = run.connect("labeller", "lab-9")  # host labD's user
    with watch.lock:
        real = max(watch.answers.values(), key=lambda a: a.seq)
    squats = [dataclasses.replace(real, seq=real.seq + 1 + i, question_id=f"squat-{i}") for i in range(60)] + \
             [dataclasses.replace(real, seq=real.seq + 1000 + i, question_id=f"squat-far-{i}") for i in range(20)]
    for msg in squats:  # on synthetic-0's key: refused by the router
        stranger.session.put(keys.label_answer("synthetic-0"), _encoded(msg))
    for pub in (stranger.reliable_publisher(keys.label_answer("synthetic-0")),
                stranger.reliable_publisher(keys.label_answer("lab-9"))):
        for msg in squats:  # on its key, with synthetic-0's sender (dropped: not its sender's key)
            pub.publish(msg)
    own = stranger.reliable_publisher(keys.label_answer("lab-9"))
    for i, msg in enumerate(squats):  # its own sender, as synthetic-0's labeller id (dropped too)
        own.publish(dataclasses.replace(msg, sender="lab-9@x", seq=i))
    stranger.declare_alive("labeller", "synthetic-0")
    stranger.declare_alive("labeller", "lab-8")

    # the real labeller answers on past the squatted seqs, and the selector keeps every one of its answers
    assert wait_until(lambda: max(s for (_, s) in watch.answers) > real.seq + 20, 300), "the labeller stopped"
    with watch.lock:
        answered = dict(watch.answers)
    assert all(sender_owner(s) == "synthetic-0" and not a.question_id.startswith("squat") for (s, _), a in
               answered.items())

    def stored() -> dict:
        with sqlite3.connect(f"file:{run.out / 'selector.sqlite'}?mode=ro", uri=True, timeout=10) as db:
            return {(s, q): question for s, q, question in db.execute("SELECT sender, seq, question_id FROM answers")}

    assert wait_until(lambda: {k: a.question_id for k, a in answered.items()}.items() <= stored().items(), 120), \
        sorted(set(answered) - set(stored()))
    assert not [q for q in stored().values() if q.startswith("squat")]
    tokens = {(r, i) for r, i, _ in run.observer.alive()}
    assert ("labeller", "synthetic-0") in tokens and ("labeller", "lab-8") not in tokens
    stranger.close()


def test_squatting_an_actors_next_sequence_numbers_cannot_make_the_learner_drop_its_trajectories(run):
    """Every way a host holds to put a well-formed trajectory as actor-0, with the sequence numbers actor-0
    uses next (and some far ahead): then the learner has taken in exactly the real trajectories, live and
    again after a restart from the recording (which would have kept a squat the consumers dropped)."""
    keys, observer, watch = run.keys, run.observer, run.watch
    actor_host = run.connect("actor", "actor-2")  # host labB
    labeller_host = run.connect("labeller", "lab-9")  # host labD: a labeller's key, a trajectory's payload
    last = watch.of("actor-0")[-1]
    # what the real actor-0 would send next (its sender with this life's nonce), with another length
    squats = [dataclasses.replace(last, seq=last.seq + 1 + i, policy_version=MARK, env_steps=last.env_steps + 1)
              for i in range(40)]
    squats += [dataclasses.replace(s, seq=s.seq + 1000) for s in squats[:20]]
    publishers = [actor_host.reliable_publisher(keys.trajectory(a)) for a in ("actor-0", "actor-2")]
    publishers.append(labeller_host.reliable_publisher(keys.label_answer("lab-9")))
    for msg in squats:
        actor_host.session.put(keys.trajectory("actor-0"), _encoded(msg))
        actor_host.session.put(keys.trajectory("actor-2"), _encoded(msg))
        for pub in publishers:
            pub.publish(msg)

    # actor-0 goes on past every squatted seq near by; then the actors pause, and the learner has taken in
    # exactly what they sent: as many trajectories, as many env steps (a squat taken in would add steps, one
    # that silenced a real trajectory would lose them)
    assert wait_until(lambda: watch.of("actor-0")[-1].seq > last.seq + 45, 600), "actor-0 stopped"
    operator = run.connect("operator")
    operator.publish(keys.actor_control, ActorControl("pause", "*", "test"), block=True)

    def paused() -> bool:
        states = observer.query_all(keys.all_actor_states, timeout=2.0)
        return {s.actor_id for s in states if s.state == "paused"} == {"actor-0", "actor-1"}

    assert wait_until(paused, 120)

    def learner_has_all() -> bool:
        with watch.lock:
            status, real = watch.status, list(watch.trajectories.values())
        return status is not None and (status.episodes, status.env_steps) == (
            len(real), sum(m.env_steps for m in real))

    assert wait_until(learner_has_all, 120), (watch.status, len(watch.trajectories))
    assert watch.squats == 0

    # the learner dies; the supervisor restarts it from the recording (and the actors' caches): still exactly
    old = json.loads((run.out / "pids.json").read_text())["learner"]
    os.kill(old, signal.SIGKILL)

    def restarted() -> bool:  # a new learner process, serving (its token: the old one's went with its socket)
        return json.loads((run.out / "pids.json").read_text())["learner"] != old and \
            ("learner", "learner") in _ports(observer)

    assert wait_until(restarted, 300), \
        run.launcher.stderr.read() if run.launcher.poll() is not None else "the learner did not come back"
    with watch.lock:
        watch.status = None  # from now on: the restarted learner's
    assert wait_until(learner_has_all, 180), (watch.status, len(watch.trajectories))
    assert run.launcher.poll() is None
