"""Messages checked against the run before any callback: wrong shapes, dtypes, NaN and absurd numbers
are refused with a reason (they used to crash the selector, the labeller and the learner)."""

import numpy as np
import pytest
from fewhug.selector.model import GoalSelectorNet
from helpers import selector_on_a_router, wait_until

from fewhug.builder import env_info, make_env, make_policy, run_spec
from fewhug.bus import metrics
from fewhug.bus.codec import (
    MESSAGES,
    ActorControl,
    ActorState,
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
from fewhug.cli import parse_train_args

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
