"""The one message codec: msgpack envelopes with named, versioned message types.

    bytes = encode(msg)          # msg is one of the dataclasses below
    msg = decode(bytes)          # raises CodecError with a reason on bad input

Envelope: ``{"type": name, "v": schema version, "body": {field: value}}``. A message with numpy
arrays is the msgpack array ``[blob, envelope]``: ``blob`` (bin 32 as written here; any bin is read)
holds every array's bytes back to back and each array in the body is an extension (type 2) holding
``[dtype, shape, offset]`` into it.
So encoding copies each array once, and decoding copies nothing: the arrays are read-only views of
the received bytes (paper-size policy weights, 3.4 MB, to 4 subscribers: see bench/results/bus.json).
A plain envelope is a message too (what has no arrays is sent so), and so is one whose arrays are
inline extensions (type 1, ``[dtype, shape, raw bytes]``: recordings made before the blob).
decode checks the size limit, the framing, the envelope, the type name and version, that the body
has exactly the declared fields with the declared kinds, and that every array lies inside the
blob and its bytes match its dtype and shape. Consumers count and drop what fails.
"""

from __future__ import annotations

import dataclasses
import struct
import types
import typing
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from fewhug.types import Trajectory

MAX_MESSAGE_BYTES = 64 * 1024 * 1024
_ARRAY_INLINE = 1  # [dtype, shape, raw bytes]: what recordings made before the blob hold
_ARRAY_IN_BLOB = 2  # [dtype, shape, offset into the blob]
_ALIGN = 8  # arrays start 8-aligned in the received bytes (the blob itself starts 6 bytes in)
_BLOB_HEADER = struct.Struct(">BBI")  # fixarray of 2, bin32, blob length (what encode writes)
# what decode takes: the blob as any msgpack bin (another client's msgpack writes the shortest), by its length
_BIN_LENGTH = {0xC4: struct.Struct(">B"), 0xC5: struct.Struct(">H"), 0xC6: struct.Struct(">I")}
_ALLOWED_DTYPES = {"bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
                   "float16", "float32", "float64"}


class CodecError(ValueError):
    """A message could not be decoded; ``reason`` is a short machine-friendly tag."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


MESSAGES: dict[str, Any] = {}  # wire name -> message class (with TYPE, VERSION, _hints)


@typing.dataclass_transform()  # type checkers see each message's fields and constructor
def message(name: str, version: int = 1, optional: tuple[str, ...] | None = None):
    """Register a dataclass as a message type with a wire name and schema version. ``optional``: the fields a
    sender may leave out (decode gives them their defaults); None: every field with a default."""

    def wrap(cls):
        cls = dataclass(cls)
        cls.TYPE, cls.VERSION = name, version
        cls._hints = typing.get_type_hints(cls)
        defaulted = [f.name for f in dataclasses.fields(cls)
                     if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING]
        cls._optional = frozenset(defaulted if optional is None else optional)
        MESSAGES[name] = cls
        return cls

    return wrap


# -- the messages -------------------------------------------------------------------

@dataclass
class _Sent:
    """What the wire adds to a trajectory: who sent it and its number in that sender's life."""

    actor_id: str
    """``<actor id>@<incarnation>`` (``fewhug.bus.keys.incarnation``)."""
    seq: int


# the sender's fields first, then Trajectory's in its order (a dataclass takes its bases' fields from the last
# base on); a sender may leave out only the blocked pair (older actors do): Trajectory's other defaults are
# the algorithm's convenience, and a trajectory without its env_steps is malformed
@message("trajectory", optional=("blocked_observations", "blocked_actions"))
class TrajectoryMsg(Trajectory, _Sent):
    """A ``fewhug.types.Trajectory`` as an actor sends it (``trajectory_to_msg``; ``trajectory_from_msg`` the
    way back)."""


@message("policy_weights")
class PolicyWeights:
    version: int
    weights: dict[str, np.ndarray]
    samples_trained: int = 0
    incarnation: str = ""
    """The learner's start nonce: versions are ordered within one incarnation; a restarted learner
    resumes from its checkpoint, below the last version its former self published."""


@message("selector_snapshot")
class SelectorSnapshot:
    version: int
    weights: dict[str, np.ndarray]
    labels_used: int = 0


@message("breadcrumb_request")
class BreadcrumbRequest:
    actor_id: str
    goal: np.ndarray


@message("breadcrumb_reply")
class BreadcrumbReply:
    breadcrumb: np.ndarray | None
    """None: command the true goal."""
    selector_version: int


@message("distance_request")
class DistanceRequest:
    states: np.ndarray
    goal: np.ndarray


@message("distance_reply")
class DistanceReply:
    distances: np.ndarray
    selector_version: int


@message("learner_status")
class LearnerStatus:
    policy_version: int
    env_steps: int
    episodes: int
    backlog_steps: int
    """Collected env steps the learner has not yet trained on at its replay ratio."""
    success_rate: float
    stop: bool
    labels_used: int = 0
    """The newest selector's labels and version the learner knows of (for progress lines)."""
    selector_version: int = 0
    headroom_steps: int = 0
    """Decoupled collection: env steps the actors may still send before the replay ratio met falls to the
    floor (what they sent since this status counts against it first, not as backlog); held: 0."""


@message("label_request")
class LabelRequest:
    question_id: str
    env: str
    goal: np.ndarray
    state_a: np.ndarray
    state_b: np.ndarray
    selector_version: int
    env_kwargs: dict[str, Any] = field(default_factory=dict)


@message("label_answer")
class LabelAnswer:
    question_id: str
    labeller_id: str
    seq: int
    answer: str
    left_is_a: bool
    goal: np.ndarray
    state_a: np.ndarray
    state_b: np.ndarray
    sender: str = ""
    """Who published it, with its incarnation (``labeller@nonce``): ``seq`` counts within it, so a
    restarted labeller never collides with its former self. Empty: ``labeller_id`` (the gateway's
    seqs are durable answer ids)."""


@message("selector_versions")
class SelectorVersions:
    versions: list[int]
    active: int
    pinned: bool


@message("selector_control")
class SelectorControl:
    action: str
    """promote / pin / rollback / latest (versions), or weight (a labeller's labels)."""
    version: int | None = None
    labeller_id: str | None = None
    weight: float | None = None
    """For ``weight``: 0 excludes the labeller's answers from training, 1 is normal."""


ACTOR_ACTIONS = ("pause", "resume", "estop", "clear", "reset_done")
ACTOR_STATES = ("running", "paused", "estopped", "waiting_for_reset",  # the operators' (fewhug.actors.robot)
                "waiting_for_learner", "waiting_for_learner_backlog", "waiting_for_weights",  # fewhug.actors.loop
                "waiting_for_selector")
SELECTOR_ACTIONS = ("promote", "pin", "rollback", "latest", "weight")


@message("actor_control")
class ActorControl:
    action: str
    """pause / resume (stepping), estop (every actor halts at once, latched) / clear, or reset_done (a person
    has reset the robot an actor waits for)."""
    actor_id: str = "*"
    """The actor it is for ('*': every actor of the run)."""
    operator: str = ""
    """Who sent it (recorded with it)."""


@message("actor_state")
class ActorState:
    actor_id: str
    state: str
    """running, paused, estopped (latched until cleared), waiting_for_reset (a person must reset the robot), or
    waiting for the run: waiting_for_learner (its status stopped), waiting_for_learner_backlog, waiting_for_weights,
    waiting_for_selector (no breadcrumb answer). An operator's state comes first."""
    control_hz: float
    """Steps per second over the last steps of an episode (0 before the first)."""
    target_hz: float
    """The env's declared control rate (0: none declared, the actor steps as fast as it can)."""
    late_steps: int
    """Steps that came more than 5 % after their tick."""


AUDIT_ACTIONS = ("promote", "pin", "rollback", "latest", "weight", "pause", "resume", "estop", "clear",
                 "reset_done", "invite", "rotate_admin_token", "gold")


@message("audit_entry")
class AuditEntry:
    """One operator action, published by whoever took it (the gateway's admin page or the operator CLI) after
    taking it, so the recording and every admin page hold who did what and when."""

    action: str
    """One of ``AUDIT_ACTIONS``."""
    operator: str
    """Who: the CLI's ``user@host``, or ``admin@<client address>`` for the admin page."""
    at: float
    """Unix time at which it was sent."""
    target: str = ""
    """What it was for: an actor id ('*': every actor), a selector version, a labeller id, an invite note."""
    sender: str = ""
    """The publishing process with its incarnation (``gateway-8700@nonce``), so a gateway skips its own echo."""


# -- encoding -----------------------------------------------------------------------

def encode(msg) -> bytes:
    if type(msg).__name__ not in {c.__name__ for c in MESSAGES.values()}:
        raise TypeError(f"{type(msg).__name__} is not a registered message type")
    body = {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}
    chunks: list = []  # the blob: (offset, bytes) of each array, in order
    size = 0  # of the blob so far

    def to_wire(obj):
        nonlocal size
        if isinstance(obj, np.ndarray):
            if obj.dtype.name not in _ALLOWED_DTYPES:
                raise TypeError(f"array dtype {obj.dtype} cannot travel on the bus")
            arr = obj if obj.flags.c_contiguous else obj.copy(order="C")  # (ascontiguousarray makes 0-d 1-d)
            size += -(_BLOB_HEADER.size + size) % _ALIGN  # aligned in the message, not just in the blob
            ref = msgpack.ExtType(_ARRAY_IN_BLOB, msgpack.packb([arr.dtype.name, list(arr.shape), size]))
            chunks.append((size, arr.reshape(-1).view(np.uint8).data))
            size += arr.nbytes
            return ref
        if isinstance(obj, np.generic):
            return obj.item()
        raise TypeError(f"cannot encode {type(obj).__name__}")

    envelope = msgpack.packb({"type": msg.TYPE, "v": msg.VERSION, "body": body}, default=to_wire, use_bin_type=True)
    if not chunks:
        return envelope
    parts, at = [_BLOB_HEADER.pack(0x92, 0xC6, size)], 0
    for offset, data in chunks:
        parts += [bytes(offset - at), data] if offset > at else [data]
        at = offset + data.nbytes
    parts.append(envelope)
    return b"".join(parts)


def _array(dtype, shape) -> tuple[np.dtype, int]:
    if dtype not in _ALLOWED_DTYPES or not isinstance(shape, list) or not all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise CodecError("bad_array", f"dtype {dtype!r} shape {shape!r}")
    return np.dtype(dtype), int(np.prod(shape, dtype=np.int64))


def _ext_hook(blob: memoryview | None):
    def hook(code: int, data: bytes):
        if code not in (_ARRAY_INLINE, _ARRAY_IN_BLOB) or (code == _ARRAY_IN_BLOB and blob is None):
            raise CodecError("bad_extension", f"unknown extension type {code}")
        try:
            dtype, shape, where = msgpack.unpackb(data, raw=False)
            dt, count = _array(dtype, shape)
            if code == _ARRAY_INLINE or blob is None:
                return np.frombuffer(where, dtype=dt).reshape(shape)
            end = len(blob) - count * dt.itemsize
            if not (isinstance(where, int) and not isinstance(where, bool) and 0 <= where <= end):
                raise CodecError("bad_array", f"{count} x {dtype} at {where!r}: outside the {len(blob)}-byte blob")
            return np.frombuffer(blob, dtype=dt, count=count, offset=where).reshape(shape)
        except CodecError:
            raise
        except Exception as e:  # wrong sizes, wrong types inside the extension
            raise CodecError("bad_array", str(e)) from None
    return hook


def _kind_ok(value, hint) -> bool:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_kind_ok(value, h) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is Any:
        return True
    if hint is np.ndarray:
        return isinstance(value, np.ndarray)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin is dict:
        k, v = typing.get_args(hint)
        return isinstance(value, dict) and all(_kind_ok(a, k) and _kind_ok(b, v) for a, b in value.items())
    if origin is list:
        (v,) = typing.get_args(hint)
        return isinstance(value, list) and all(_kind_ok(b, v) for b in value)
    return isinstance(value, hint)


def decode(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES):
    """Bytes to a message dataclass; any problem raises CodecError (never anything else)."""
    if len(data) > max_bytes:
        raise CodecError("oversize", f"{len(data)} bytes > limit {max_bytes}")
    view, blob = memoryview(data), None
    if len(view) >= 2 and view[0] == 0x92 and view[1] in _BIN_LENGTH:  # [blob, envelope]
        length = _BIN_LENGTH[view[1]]
        head = 2 + length.size
        if len(view) < head:
            raise CodecError("malformed", f"a {len(view)}-byte message cut in its blob's length")
        (n,) = length.unpack_from(view, 2)
        if head + n > len(view):
            raise CodecError("malformed", f"a {n}-byte blob in a {len(view)}-byte message")
        blob, view = view[head:head + n], view[head + n:]
    try:
        env = msgpack.unpackb(view, raw=False, ext_hook=_ext_hook(blob), strict_map_key=True)
    except CodecError:
        raise
    except Exception as e:  # truncated or garbage bytes
        raise CodecError("malformed", f"{type(e).__name__}: {e}") from None
    if not isinstance(env, dict) or set(env) != {"type", "v", "body"} or not isinstance(env["body"], dict):
        raise CodecError("bad_envelope", "expected {type, v, body}")
    cls = MESSAGES.get(env["type"]) if isinstance(env["type"], str) else None
    if cls is None:
        raise CodecError("unknown_type", repr(env["type"]))
    if env["v"] != cls.VERSION:
        raise CodecError("wrong_version", f"{cls.TYPE} v{env['v']!r}, this process speaks v{cls.VERSION}")
    body = env["body"]
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(body) - set(fields)
    if unknown:
        raise CodecError("bad_body", f"{cls.TYPE}: unknown field(s) {sorted(unknown)}")
    for name in fields:
        if name not in body:
            if name not in cls._optional:
                raise CodecError("bad_body", f"{cls.TYPE}: missing field {name!r}")
            continue
        if not _kind_ok(body[name], cls._hints[name]):
            raise CodecError("bad_body", f"{cls.TYPE}.{name}: got {type(body[name]).__name__}")
    return cls(**body)


# -- conversions between the algorithm's plain data and messages ------------------------

_TRAJECTORY_ARRAYS = {name for name, hint in typing.get_type_hints(Trajectory).items()
                      if np.ndarray in (hint, *typing.get_args(hint))}
"""Trajectory's array fields: sent as numpy arrays whatever the actor holds (a list of actions)."""


def trajectory_to_msg(traj: Trajectory, actor_id: str, seq: int) -> TrajectoryMsg:
    values: dict[str, Any] = {f.name: getattr(traj, f.name) for f in dataclasses.fields(Trajectory)}
    for name in _TRAJECTORY_ARRAYS:
        if values[name] is not None:
            values[name] = np.asarray(values[name])
    return TrajectoryMsg(actor_id=actor_id, seq=seq, **values)


def trajectory_from_msg(msg: TrajectoryMsg) -> Trajectory:
    """The plain Trajectory (the algorithm's), without the wire's sender and sequence number."""
    return Trajectory(**{f.name: getattr(msg, f.name) for f in dataclasses.fields(Trajectory)})


def state_dict_to_numpy(state_dict) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy() for k, v in state_dict.items()}


def numpy_to_state_dict(weights: dict[str, np.ndarray]):
    import torch

    return {k: torch.from_numpy(np.array(v)) for k, v in weights.items()}
