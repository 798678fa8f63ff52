"""Authority by role and by host: a real router with the shipped access rules (generated for an example
deployment: hosts labA with actors actor-0 and actor-1, labB with actor-2, labC with labeller lab-1) lets each
identity do its part only.

Every identity tries every publish, queryable and liveliness token a FewHug role makes, under its own ids and
others'; a reader (the observer) sees which got through. The expected table is written out here by hand (from
the issues: only the learner publishes weights and status, a host only under its own ids, ...), not derived from
fewhug.bus.access."""

import json
import time
from pathlib import Path

import pytest
import zenoh
from helpers import free_endpoint, wait_until

from fewhug.bus import access
from fewhug.bus.codec import SelectorControl, decode
from fewhug.bus.keys import ROLES, KeySpace
from fewhug.bus.session import Bus, zenoh_config

SHIPPED = Path(__file__).resolve().parent.parent / "deploy" / "zenoh-router-tls.json5"
KEYS = KeySpace("r1")
ROLE_IDENTITIES = ("learner", "selector", "gateway", "recorder", "launcher", "operator", "observer")
EXAMPLE_HOSTS = access.parse_hosts(["labA:actor-0,actor-1", "labB:actor-2"], ["labC:lab-1"])
HOSTS = ("host-labA", "host-labB", "host-labC")
IDENTITIES = ROLE_IDENTITIES + HOSTS

#: key -> the identities that may put on it
MAY_PUT = {
    KEYS.policy: {"learner"},
    KEYS.learner_status: {"learner"},
    KEYS.selector_snapshot(3): {"selector"},
    KEYS.label_request("q1"): {"selector"},
    KEYS.trajectory("actor-0"): {"host-labA"},
    KEYS.trajectory("actor-1"): {"host-labA"},
    KEYS.trajectory("actor-2"): {"host-labB"},
    KEYS.trajectory("ghost"): set(),
    KEYS.label_answer("lab-1"): {"host-labC"},
    KEYS.label_answer("gateway-8700"): {"gateway"},
    KEYS.label_answer("ghost"): set(),
    KEYS.selector_control: {"operator", "gateway"},
    KEYS.actor_control: {"operator", "gateway"},
    KEYS.audit: {"operator", "gateway"},
}
#: key -> the identities that may serve it (declare a queryable and reply)
MAY_SERVE = {
    KEYS.policy_latest: {"learner"},
    KEYS.breadcrumb: {"selector"},
    KEYS.selector_distance(3): {"selector"},
    KEYS.selector_versions: {"selector"},
    KEYS.actor_state("actor-0"): {"host-labA"},
    KEYS.actor_state("actor-2"): {"host-labB"},
    KEYS.actor_state("ghost"): set(),
}
#: the ids each identity tries to be alive as, in every role: its own name, and the hosts' ids and a ghost
TRIED_IDS = ("actor-0", "actor-2", "lab-1", "ghost")
#: liveliness: a role identity declares tokens of its own role only (operator and observer: none), a host only
#: as its own ids
MAY_BE_ALIVE_AS = {
    **{who: {(who, ident) for ident in (who, *TRIED_IDS)} if who in ROLES else set() for who in ROLE_IDENTITIES},
    "host-labA": {("actor", "actor-0")}, "host-labB": {("actor", "actor-2")}, "host-labC": {("labeller", "lab-1")},
}


def _normalised(block: dict) -> dict:
    """Zenoh fills absent fields with null when it reads a config; compare what is set."""
    return {k: [{f: v for f, v in item.items() if v is not None} for item in block[k]]
            if isinstance(block[k], list) else block[k] for k in block}


def test_the_shipped_router_config_carries_the_generated_rules():
    """What Zenoh reads from the shipped file is what fewhug.bus.access makes for the example deployment, and
    writing the rules into it (``fewhug credentials --router-config``) changes nothing."""
    shipped = json.loads(zenoh.Config.from_file(str(SHIPPED)).get_json("access_control"))
    block = access.access_control(KeySpace("*"), EXAMPLE_HOSTS)
    assert _normalised(shipped) == block, "deploy/zenoh-router-tls.json5 is out of date with fewhug.bus.access"
    text = SHIPPED.read_text()
    assert access.with_access_control(text, block) == text, "deploy/zenoh-router-tls.json5 is not as generated"


@pytest.fixture
def router(tmp_path):
    """A router from the shipped file (its TLS listener swapped for tcp on a free loopback port)."""
    creds = access.write_credentials(tmp_path / "credentials.json", EXAMPLE_HOSTS)
    users = tmp_path / "users.txt"
    users.write_text(access.users_dictionary(creds))
    endpoint = free_endpoint()
    cfg = zenoh.Config.from_file(str(SHIPPED))
    cfg.insert_json5("mode", '"router"')
    cfg.insert_json5("listen/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(users)))
    session = zenoh.open(cfg)
    opened = []

    def config(identity):
        host = identity.removeprefix("host-")
        user = (access.host_username(host), creds.host_passwords[host]) if host != identity else creds.login(identity)
        return zenoh_config("client", connect=endpoint, connect_timeout_s=5.0, user=user)

    def connect(identity):
        s = zenoh.open(config(identity))
        opened.append(s)
        return s

    connect.endpoint, connect.config = endpoint, config
    try:
        yield connect
    finally:
        for s in opened:
            s.close()
        session.close()


def test_each_identity_may_do_only_its_part(router):
    observer = router("observer")
    seen_puts: set = set()
    subscriber = observer.declare_subscriber(
        KEYS.everything, lambda s: seen_puts.add((str(s.key_expr), s.payload.to_bytes().decode())))
    sessions = {who: router(who) for who in IDENTITIES}
    port = {who: 9000 + i for i, who in enumerate(IDENTITIES)}  # whose a token is: its metrics-port suffix
    held = []  # (a declaration is undone when its handle is dropped)
    for who, s in sessions.items():
        for key in MAY_SERVE:
            held.append(s.declare_queryable(key, lambda q, who=who: q.reply(q.key_expr, who.encode())))
        for role in ROLES:
            for ident in (who, *TRIED_IDS):
                held.append(s.liveliness().declare_token(KEYS.alive(role, ident, port[who])))
    time.sleep(0.3)  # (subscriber and queryable declarations travel to the router; the waits below are conditions)

    # puts: the allowed ones all arrive; then nothing else does
    allowed = {(key, who) for key, whos in MAY_PUT.items() for who in whos}
    for _ in range(6):  # resent until seen: a put made before the router knew the subscriber is not delivered
        for who, s in sessions.items():
            for key in MAY_PUT:
                s.put(key, who.encode())
        if wait_until(lambda: allowed <= seen_puts, 10.0):
            break
    assert allowed <= seen_puts, f"refused but should not be: {sorted(allowed - seen_puts)}"
    time.sleep(1.0)  # absence can only be shown within a bound: a second after every allowed put had arrived
    assert seen_puts == allowed, f"got through but should not: {sorted(seen_puts - allowed)}"

    # queryables: a query reaches only the identities that may serve the key
    for key, whos in MAY_SERVE.items():
        repliers: set = set()

        def ask(key=key, repliers=repliers):
            repliers |= {r.ok.payload.to_bytes().decode() for r in observer.get(key, timeout=2.0) if r.ok is not None}
            return whos <= repliers

        assert wait_until(ask, 60.0), f"{key}: {sorted(whos - repliers)} could not serve it"
        assert repliers == whos, f"{key}: served by {sorted(repliers - whos)} too"

    # liveliness: each identity's tokens under its own role (a host's: as its own ids) only
    def tokens() -> set:
        replies = observer.liveliness().get(KEYS.all_alive, timeout=1.0)
        return {KEYS.parse_alive(str(r.ok.key_expr)) for r in replies if r.ok is not None}

    want = {(role, ident, port[who]) for who, allowed in MAY_BE_ALIVE_AS.items() for role, ident in allowed}
    assert wait_until(lambda: want <= tokens(), 60.0), f"tokens refused: {sorted(want - tokens())}"
    assert tokens() == want, f"tokens that should have been refused: {sorted(tokens() - want)}"
    del subscriber, held


def test_reliable_streams_recover_history_under_the_rules(router):
    """An actor's trajectories and a labeller's answers go through Bus.reliable_publisher (Zenoh's
    advanced pub/sub, whose cache and tokens live under '@adv'): a late subscriber still gets what was
    published before it joined. (The payloads are read raw: what they are does not matter to the router.)"""
    for who, key in (("host-labA", KEYS.trajectory("actor-1")), ("host-labC", KEYS.label_answer("lab-1")),
                     ("gateway", KEYS.label_answer("gateway-8700"))):
        with Bus(KEYS, router.config(who)) as sender, Bus(KEYS, router.config("learner")) as receiver:
            pub = sender.reliable_publisher(key)
            for i in range(3):
                pub.publish(SelectorControl("pin", i))
            got: list = []
            receiver.subscribe_raw(key, lambda k, data, got=got: got.append(decode(data).version), reliable=True)
            assert wait_until(lambda got=got: got == [0, 1, 2], 60.0), (who, got)


@pytest.mark.parametrize("user", [None, ("fewhug-host-labA", "not-the-password"), ("fewhug-actor", "x"),
                                  ("someone", "x")],
                         ids=["no credentials", "wrong password", "the shared actor user of old", "unknown user"])
def test_a_stranger_is_not_admitted(router, user):
    router("observer")  # the router is up and admits its own users
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_config("client", connect=router.endpoint, connect_timeout_s=2.0, user=user)).close()
