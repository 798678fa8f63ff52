"""The wire protocol: one codec, one key space; bad input is a CodecError, never a crash."""

import msgpack
import numpy as np
import pytest

from fewhug.bus.codec import (
    CodecError,
    LabelAnswer,
    PolicyWeights,
    SelectorControl,
    TrajectoryMsg,
    decode,
    encode,
)
from fewhug.bus.keys import KeySpace


def trajectory(**over):
    base = dict(actor_id="a0", seq=3, observations=np.zeros((5, 2), np.float32),
                achieved_goals=np.ones((5, 2), np.float32), actions=np.arange(4), commanded_goal=np.zeros(2),
                breadcrumb=None, env_steps=7, reached_breadcrumb=False, policy_version=10, selector_version=2)
    base.update(over)
    return TrajectoryMsg(**base)


def test_round_trip_keeps_arrays_and_fields():
    msg = trajectory(breadcrumb=np.array([0.1, 0.2], np.float32))
    out = decode(encode(msg))
    assert isinstance(out, TrajectoryMsg) and out.seq == 3 and out.breadcrumb.dtype == np.float32
    assert np.array_equal(out.actions, msg.actions) and out.observations.shape == (5, 2)
    assert out.blocked_observations is None and out.blocked_actions is None   # optional: older actors omit them
    msg = trajectory(blocked_observations=np.ones((1, 2), np.float32), blocked_actions=np.array([5]))
    blocked = decode(encode(msg))
    assert blocked.blocked_actions.tolist() == [5] and blocked.blocked_observations.shape == (1, 2)
    w = decode(encode(PolicyWeights(version=4, weights={"w": np.eye(3, dtype=np.float32)})))
    assert w.version == 4 and np.array_equal(w.weights["w"], np.eye(3))


def test_arrays_are_views_of_the_received_bytes_one_contiguous_blob():
    weights = {f"w{i}": np.full((300, 7 + i), i, np.float32) for i in range(3)} | {
        "b": np.arange(5, dtype=np.int64), "scalar": np.array(3.0), "empty": np.zeros((0, 3), np.float32),
        "strided": np.arange(20, dtype=np.int16)[::3], "mask": np.ones(3, bool)}
    data = encode(PolicyWeights(version=1, weights=weights))
    whole = np.frombuffer(data, np.uint8)
    out = decode(data)
    for k, v in weights.items():
        got = out.weights[k]
        assert np.array_equal(got, v) and got.dtype == v.dtype and got.shape == v.shape
        assert np.shares_memory(got, whole) or got.size == 0
        assert got.flags.aligned and not got.flags.writeable  # read-only: consumers copy what they change
    assert len(data) < sum(v.nbytes for v in weights.values()) + 400  # the bytes once (8-aligned), a small envelope
    # what has no arrays stays a plain msgpack envelope
    assert msgpack.unpackb(encode(SelectorControl("pin", 3)))["type"] == "selector_control"


def test_inline_arrays_of_older_recordings_still_decode():
    legacy = msgpack.packb({"type": "policy_weights", "v": 1, "body": {"version": 2, "weights": {
        "w": msgpack.ExtType(1, msgpack.packb(["float32", [2], np.array([1, 2], np.float32).tobytes()]))}}})
    assert decode(legacy).weights["w"].tolist() == [1.0, 2.0]


def _with_blob(blob: bytes, envelope: dict, length: int | None = None) -> bytes:
    return b"\x92\xc6" + (len(blob) if length is None else length).to_bytes(4, "big") + blob + msgpack.packb(envelope)


def _weights_ref(*ref):
    return {"type": "policy_weights", "v": 1, "body": {"version": 1, "weights": {
        "w": msgpack.ExtType(2, msgpack.packb(list(ref)))}}}


def test_a_blob_written_by_another_clients_msgpack_decodes_whatever_its_bin_size():
    """Another client's msgpack writes the blob as the shortest bin (8, 16 or 32-bit length): all decode,
    arrays at any offset (unaligned ones too)."""
    for size in (8, 300, 70_000):  # bin 8, bin 16, bin 32
        values = np.arange(size // 4, dtype=np.float32)
        blob = b"\x01" + values.tobytes()  # the array 1 byte in: unaligned
        data = msgpack.packb([blob, _weights_ref("float32", [len(values)], 1)], use_bin_type=True)
        assert data[1] == {8: 0xC4, 300: 0xC5, 70_000: 0xC6}[size]
        assert np.array_equal(decode(data).weights["w"], values)


@pytest.mark.parametrize("data,reason", [
    (b"\x92\xc5\x00", "malformed"),  # cut in the blob's length
    (b"\x92\xc4\x09" + b"\x00" * 8, "malformed"),  # bin 8 blob past the end
    (_with_blob(b"\x00" * 8, _weights_ref("float32", [2], 0), length=100), "malformed"),  # blob past the end
    (_with_blob(b"\x00" * 8, _weights_ref("float32", [3], 0)), "bad_array"),  # array past the blob
    (_with_blob(b"\x00" * 8, _weights_ref("float32", [2], 4)), "bad_array"),
    (_with_blob(b"\x00" * 8, _weights_ref("float32", [1], -1)), "bad_array"),
    (_with_blob(b"\x00" * 8, _weights_ref("float32", [1], "0")), "bad_array"),
    (_with_blob(b"\x00" * 8, _weights_ref("object", [1], 0)), "bad_array"),
    (_with_blob(b"\x00" * 8, _weights_ref("float32", [-1], 0)), "bad_array"),
    (_with_blob(b"\x00" * 8, _weights_ref("float32", [1])), "bad_array"),
    (msgpack.packb(_weights_ref("float32", [1], 0)), "bad_extension"),  # a reference with no blob
    (_with_blob(b"", [1, 2]), "bad_envelope"),
])
def test_bad_blob_framing_is_a_codec_error_with_a_reason(data, reason):
    with pytest.raises(CodecError) as e:
        decode(data)
    assert e.value.reason == reason


@pytest.mark.parametrize("data,reason", [
    (b"\xc1\xff\x00", "malformed"),
    (encode(SelectorControl("promote", 3))[:-1], "malformed"),
    (msgpack.packb([1, 2, 3]), "bad_envelope"),
    (msgpack.packb({"type": "nope", "v": 1, "body": {}}), "unknown_type"),
    (msgpack.packb({"type": "selector_control", "v": 99, "body": {"action": "pin"}}), "wrong_version"),
    (msgpack.packb({"type": "selector_control", "v": 1, "body": {"action": 5}}), "bad_body"),
    (msgpack.packb({"type": "selector_control", "v": 1, "body": {"action": "pin", "extra": 1}}), "bad_body"),
    (msgpack.packb({"type": "label_answer", "v": 1, "body": {"question_id": "q"}}), "bad_body"),
    (msgpack.packb({"type": "policy_weights", "v": 1, "body": {"version": 1, "weights": {
        "w": msgpack.ExtType(1, msgpack.packb(["float32", [10], b"\x00" * 8]))}}}), "bad_array"),
    (msgpack.packb({"type": "policy_weights", "v": 1, "body": {"version": 1, "weights": {
        "w": msgpack.ExtType(1, msgpack.packb(["object", [1], b"\x00" * 8]))}}}), "bad_array"),
    (msgpack.packb({"type": "policy_weights", "v": 1, "body": {"version": 1, "weights": {
        "w": msgpack.ExtType(7, b"")}}}), "bad_extension"),
])
def test_bad_input_is_a_codec_error_with_a_reason(data, reason):
    with pytest.raises(CodecError) as e:
        decode(data)
    assert e.value.reason == reason


def test_oversize_is_rejected_before_parsing():
    with pytest.raises(CodecError) as e:
        decode(encode(trajectory()), max_bytes=10)
    assert e.value.reason == "oversize"


def test_fuzzed_bytes_never_raise_anything_but_codec_error():
    rng = np.random.default_rng(0)
    good = encode(LabelAnswer("q1", "lab", 1, "left", True, np.zeros(2), np.ones(2), np.ones(2)))
    for _ in range(3000):
        data = bytearray(good)
        for i in rng.integers(len(data), size=rng.integers(1, 6)):
            data[i] = rng.integers(256)
        data = bytes(data[: rng.integers(1, len(data) + 1)])
        try:  # (arrays travel in a blob: its length, the references and the envelope are all fuzzed)
            decode(data)
        except CodecError:
            pass


def test_key_space():
    ks = KeySpace("run1")
    assert ks.trajectory("actor-3") == "fewhug/run1/traj/actor-3"
    assert ks.selector_distance(4) == "fewhug/run1/selector/4/distance"
    key = ks.alive("actor", "a1", 9100)
    assert ks.parse_alive(key) == ("actor", "a1", 9100)
    with pytest.raises(ValueError, match="actor"):
        ks.trajectory("bad/actor")
    with pytest.raises(ValueError, match="role"):
        ks.alive("wizard", "x")
