"""Messages checked against the run before any callback: wrong shapes, dtypes, NaN and absurd numbers
are refused with a reason (they used to crash the selector, the labeller and the learner)."""

import numpy as np
import pytest
from helpers import free_endpoint, selector_on_a_router, wait_until

from fewhug.builder import env_info, make_env, make_policy
from fewhug.bus import metrics
from fewhug.bus.codec import (
    MESSAGES,
    ActorControl,
    ActorState,
    AuditEntry,
    BreadcrumbReply,
    BreadcrumbRequest,
    DistanceReply,
    DistanceRequest,
    LabelAnswer,
    LabelRequest,
    LearnerStatus,
    PolicyWeights,
    SelectorControl,
    SelectorSnapshot,
    SelectorVersions,
    TrajectoryMsg,
    decode,
    encode,
    state_dict_to_numpy,
)
from fewhug.bus.spec import run_spec
from fewhug.cli import parse_train_args
from fewhug.selector.model import GoalSelectorNet

SMALL = ["--policy.net.hidden-sizes", "16", "--selector.net.hidden-sizes", "16"]


@pytest.fixture(scope="module")
def run():
    cfg = parse_train_args(SMALL)
    info = env_info(make_env(cfg), 0)
    return cfg, info, run_spec(cfg, info)


def good_messages(cfg, info) -> list:
    """One valid message of every type for four rooms (2-D states, 9 discrete actions)."""
    xs = np.linspace([0.4, -0.4], [0.1, -0.3], 11).astype(np.float32)
    g = info.goal
    policy = state_dict_to_numpy(make_policy(cfg, info).state_dict())
    selector = state_dict_to_numpy(GoalSelectorNet(info.net_goal, cfg.selector.net).state_dict())
    return [
        TrajectoryMsg("a0@1", 0, xs, xs, np.arange(10) % 9, g, xs[3], 12, True, 5, 2,
                      xs[:2], np.array([1, 2])),
        PolicyWeights(3, policy, 300, "abc"),
        SelectorSnapshot(2, selector, 10),
        BreadcrumbRequest("a0", g),
        BreadcrumbReply(xs[0], 2),
        BreadcrumbReply(None, -1),
        DistanceRequest(xs, g),
        DistanceReply(np.zeros(11, np.float32), 2),
        LearnerStatus(3, 100, 4, 10, 0.5, False),
        LabelRequest("q1", "four_rooms", g, xs[0], xs[1], 2),
        LabelAnswer("q1", "user-a", 0, "left", True, g, xs[0], xs[1], "user-a@x"),
        SelectorVersions([0, 1, 2], 2, False),
        SelectorControl("pin", 1),
        SelectorControl("weight", labeller_id="user-a", weight=0.0),
        ActorControl("estop", "*", "operator@laptop"),
        ActorState("actor-0", "paused", 19.8, 20.0, 3),
        AuditEntry("estop", "admin@127.0.0.1", 1.77e9, "*", "gateway-8700@0a1b2c"),
    ]


def test_every_message_type_has_a_valid_example_that_passes(run):
    cfg, info, spec = run
    msgs = good_messages(cfg, info)
    assert {type(m) for m in msgs} == set(MESSAGES.values())
    for m in msgs:
        assert spec.explain(m) is None, (m.TYPE, spec.explain(m))


def test_the_messages_that_crashed_roles_are_refused_with_a_reason(run):
    cfg, info, spec = run
    g = info.goal
    five, seven, three = np.zeros(5, np.float32), np.zeros(7, np.float32), np.zeros(3, np.float32)
    assert spec.check(LabelAnswer("q", "x", 0, "left", True, five, five, five)) == "bad_shape"  # the selector's
    assert spec.check(LabelRequest("q", "four_rooms", g, seven, three, 0)) == "bad_shape"  # the labeller's
    states = np.zeros((5, 3), np.float32)
    assert spec.check(TrajectoryMsg("a", 0, states, states, np.zeros(4, np.int64), g, None, 4, False, 0, 0)) \
        == "bad_shape"  # the learner's
    xs = np.zeros((3, 2), np.float32)
    assert spec.check(TrajectoryMsg("a", 0, xs, xs, np.zeros(2, np.int64), g, None, 10**8, False, 0, 0)) \
        == "out_of_range"  # 100 M env steps in one episode
    assert spec.check(SelectorSnapshot(7, {"junk": np.zeros(3, np.float32)}, 10**6)) == "bad_shape"
    assert spec.check(DistanceRequest(np.zeros((500_000, 2), np.float32), g)) == "too_large"
    assert spec.check(TrajectoryMsg("a", 0, xs, xs, np.array([0, 9]), g, None, 2, False, 0, 0)) == "out_of_range"
    nan = xs.copy()
    nan[1, 0] = np.nan
    assert spec.check(LabelAnswer("q", "x", 0, "left", True, g, nan[1], xs[0])) == "not_finite"
    assert spec.check(LabelAnswer("q", "x", 0, "maybe", True, g, xs[0], xs[0])) == "out_of_range"
    assert spec.check(LearnerStatus(0, -5, 0, 0, 0.0, False)) == "out_of_range"
    assert spec.check(BreadcrumbReply(np.array(["a", "b"]).astype("U1"), 0)) in ("bad_dtype", "bad_shape")


def test_every_string_field_of_every_message_has_a_rule():
    """A new string field cannot reach a page unchecked: each one is named in spec.STRINGS."""
    import dataclasses

    from fewhug.bus.spec import STRINGS

    for cls in MESSAGES.values():
        strings = {f.name for f in dataclasses.fields(cls) if "str" in str(cls._hints[f.name])
                   and "dict" not in str(cls._hints[f.name])}
        assert strings == set(STRINGS.get(cls, {})), (cls.__name__, strings)


PAYLOADS = ['<img src=x onerror="window.__pwned=1">', "<script>alert(1)</script>", '"><svg onload=alert(1)>',
            "actor-0\nFAKE LOG LINE", "x" * 300, "", "javascript:alert(1)"]


@pytest.mark.parametrize("payload", PAYLOADS)
def test_markup_control_characters_and_overlong_strings_are_refused_in_every_id(run, payload):
    cfg, info, spec = run
    g, xs = info.goal, np.zeros((3, 2), np.float32)
    refused = [
        ActorState(payload, "running", 1.0, 0.0, 0),
        TrajectoryMsg(payload, 0, xs, xs, np.zeros(2, np.int64), g, None, 2, False, 0, 0),
        TrajectoryMsg(f"actor-0@{payload}", 0, xs, xs, np.zeros(2, np.int64), g, None, 2, False, 0, 0),
        BreadcrumbRequest(payload, g),
        LabelAnswer("q1", payload, 0, "left", True, g, xs[0], xs[1]),
        LabelAnswer(payload, "user-a", 0, "left", True, g, xs[0], xs[1]),
        LabelAnswer("q1", "user-a", 0, "left", True, g, xs[0], xs[1], sender=f"user-a@{payload}"),
        LabelRequest(payload, "four_rooms", g, xs[0], xs[1], 0),
        LabelRequest("q1", payload, g, xs[0], xs[1], 0),
        SelectorControl("weight", labeller_id=payload, weight=0.0),
        ActorControl("pause", payload, "op@host"),
        PolicyWeights(1, {}, 0, payload),
    ]
    for msg in refused:
        if payload == "" and (isinstance(msg, PolicyWeights) or getattr(msg, "sender", None) == "user-a@"):
            continue  # an empty incarnation is legal (older learners); "user-a@" is not: checked below
        assert spec.check(msg) == "bad_string", (msg, spec.explain(msg))
    assert spec.check(LabelAnswer("q1", "user-a", 0, "left", True, g, xs[0], xs[1], sender="user-a@")) == "bad_string"


def test_enums_are_refused_out_of_range_and_free_text_is_capped(run):
    cfg, info, spec = run
    assert spec.check(ActorState("actor-0", "<b>running</b>", 1.0, 0.0, 0)) == "out_of_range"
    assert spec.check(ActorState("actor-0", "waiting_for_reset", 1.0, 0.0, 0)) is None
    assert spec.check(AuditEntry("drop_tables", "op@host", 1.0)) == "out_of_range"
    assert spec.check(SelectorControl("delete", 1)) == "out_of_range"
    # free text may hold any printable characters (it is shown as text), but one line and capped
    assert spec.check(ActorControl("estop", "*", "<i>op</i>@host")) is None
    assert spec.check(ActorControl("estop", "*", "o" * 201)) == "bad_string"
    assert spec.check(AuditEntry("pin", "op@host", 1.0, "v3\r\nforged")) == "bad_string"
    assert spec.check(AuditEntry("pin", "op@host", float("nan"), "3")) == "out_of_range"
    g = info.goal
    assert spec.check(LabelRequest("q1", "four_rooms", g, g, g, 0, env_kwargs={"k": "v" * 5000})) == "too_large"
    assert spec.check(LabelRequest("q1", "gymnasium_robotics:PointMaze_UMaze-v3", g, g, g, 0,
                                   env_kwargs={"goal": [0.4, 0.4]})) is None


def test_a_strangers_actor_state_with_markup_never_reaches_the_gateways_overview(run, tmp_path):
    """The XSS of issue 38 started here: a queryable answering control/actor/<id>/state with an HTML actor id.
    The gateway's bus (with the run's spec, as ``fewhug gateway`` opens it) drops and counts it, so the admin
    overview never holds it."""
    from fewhug.bus.session import bus_from_config
    from fewhug.labeller_gateway.service import GatewayBus

    cfg, info, spec = run
    endpoint = free_endpoint()
    flags = parse_train_args(["--bus.connect", endpoint, "--bus.run-id", "xss", *SMALL]).bus
    router = bus_from_config(flags, mode="router", listen=endpoint)
    stranger = bus_from_config(flags)
    reader = bus_from_config(flags, spec=spec)
    try:
        payload = '<img src=x onerror="window.__pwned=1">'
        answers = {"robot-9": ActorState(payload, "running", 1., 0., 0),  # markup in the id
                   "robot-8": ActorState("robot-8", "<b>x</b>", 1., 0., 0),  # a state not of the enum
                   "robot-7": ActorState("robot-7", "paused", 1., 0., 0)}  # a good one
        for ident, state in answers.items():
            stranger.queryable(stranger.keys.actor_state(ident), lambda req, state=state: state)
        links = GatewayBus(reader, make_env(cfg).unwrapped, info.goal)
        bad_string = metrics.BUS_MALFORMED.labels("bad_string")._value.get()
        bad_enum = metrics.BUS_MALFORMED.labels("out_of_range")._value.get()
        seen: list[dict] = []
        # once the good one answers, both bad ones have had their chance too (one query reaches all three)
        assert wait_until(lambda: seen.extend(links.actors()) or any(s["actor_id"] == "robot-7" for s in seen), 60)
        assert {s["actor_id"] for s in seen} == {"robot-7"} and {s["state"] for s in seen} == {"paused"}
        assert metrics.BUS_MALFORMED.labels("bad_string")._value.get() > bad_string
        assert metrics.BUS_MALFORMED.labels("out_of_range")._value.get() > bad_enum
    finally:
        for bus in (reader, stranger, router):
            bus.close()


def _mutations(msg, rng):
    """Wrong shapes, dtypes, NaN / inf and out-of-range numbers, one field at a time."""
    import dataclasses

    for f in dataclasses.fields(msg):
        v = getattr(msg, f.name)
        if isinstance(v, np.ndarray):
            yield f.name, np.zeros((*v.shape, 2), v.dtype)
            yield f.name, np.zeros(v.shape[:-1] if v.ndim else (3,), v.dtype)
            yield f.name, v.astype(np.complex64).real.astype(np.float16) if v.dtype.kind != "f" else v.astype(np.int8)
            if v.dtype.kind == "f" and v.size:
                bad = v.copy()
                bad.flat[int(rng.integers(v.size))] = rng.choice([np.nan, np.inf, -np.inf])
                yield f.name, bad
        elif isinstance(v, bool):
            continue
        elif isinstance(v, int):
            yield f.name, int(rng.choice([-1, -(10**9), 10**13, 2**62]))
        elif isinstance(v, float):
            yield f.name, float(rng.choice([np.nan, np.inf, -1.0, 1e9]))
        elif isinstance(v, dict) and v:
            k = next(iter(v))
            yield f.name, {**v, k: np.zeros((7, 7, 7), np.float32)}


def test_fuzz_every_type_with_wrong_values_never_raises_and_refuses_what_does_not_fit(run):
    cfg, info, spec = run
    rng = np.random.default_rng(0)
    cases = refused = 0
    for _ in range(60):
        for msg in good_messages(cfg, info):
            for name, value in _mutations(msg, rng):
                bad = type(msg)(**{**msg.__dict__, name: value})
                try:
                    data = encode(bad)
                except TypeError:
                    continue  # not even encodable (the codec refuses to send it)
                cases += 1
                try:
                    back = decode(data)
                except ValueError:
                    refused += 1  # the codec's own checks (kinds)
                    continue
                reason = spec.check(back)  # never raises
                refused += reason is not None
    assert cases > 3000
    # the rest keep a legal value (samples_trained 10**13, a breadcrumb reply's selector_version -1,
    # a 1-element distances vector): measured 5400 of 5580 refused at seed 0
    assert refused / cases > 0.95, (refused, cases)


def test_a_live_selector_drops_a_5d_answer_and_keeps_serving(tmp_path):
    """The LabelAnswer that crashed the selector: counted, dropped, and the next good answer trains it."""
    with selector_on_a_router(tmp_path, "spec", *SMALL) as (cfg, client):
        before = metrics.BUS_MALFORMED.labels("bad_shape")._value.get()
        goal = np.array([0.25, 0.25], np.float32)
        five = np.zeros(5, np.float32)
        pub = client.reliable_publisher(client.keys.label_answer("stranger"))
        versions = client.keys.selector_versions
        assert wait_until(lambda: client.query(versions, timeout=0.5) is not None, 60)
        pub.publish(LabelAnswer("q-bad", "stranger", 0, "left", True, five, five, five))
        # the selector runs in this process: the same counter
        assert wait_until(lambda: metrics.BUS_MALFORMED.labels("bad_shape")._value.get() > before, 60)
        xs = np.linspace([0.4, -0.4], [0.1, -0.3], 2).astype(np.float32)
        pub.publish(LabelAnswer("q-good", "stranger", 1, "left", True, goal, xs[1], xs[0]))
        assert wait_until(lambda: getattr(client.query(versions, timeout=0.5), "active", 0) >= 1, 60)  # None: no reply
