"""What every message of one run must look like, checked before any callback sees it.

The codec checks that a message is well-formed (its fields have the declared kinds); a ``RunSpec``
checks that it makes sense for *this* run: every array has the env's shape and a sane dtype and
is finite, every number is in its range, every query is of a bounded size, and every string field
holds what ``STRINGS`` says (ids: the key-segment charset and a length cap; enums: one of their
values; free text: printable and capped), so no string from a host reaches a page or a log as
anything but a short plain value. ``check`` returns the reason a message fails (``bad_shape``,
``bad_dtype``, ``not_finite``, ``out_of_range``, ``too_large``, ``bad_string``) or None; ``Bus``
counts the reason in ``fewhug_bus_malformed_dropped_total`` and drops the message, so no role ever
crashes on bus input. Resume and ``fewhug replay`` skip recorded
messages that fail the same checks.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field

import msgpack
import numpy as np

from fewhug.bus.codec import (
    ACTOR_ACTIONS,
    ACTOR_STATES,
    AUDIT_ACTIONS,
    SELECTOR_ACTIONS,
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
)
from fewhug.types import ANSWERS

MAX_ID = 100
"""Characters in an id (actor, labeller, question, incarnation nonce)."""
MAX_TEXT = 200
"""Characters in a free-text field (an operator's ``user@host``, an audit entry's target)."""
MAX_ENV_KWARGS_BYTES = 4096
"""A label request's env kwargs, msgpack-encoded (a goal, a layout name: never more)."""
_ID = re.compile(rf"^[A-Za-z0-9_.-]{{1,{MAX_ID}}}$")  # a key segment (fewhug.bus.keys)
_SENDER = re.compile(rf"^[A-Za-z0-9_.-]{{1,{MAX_ID}}}(@[A-Za-z0-9_.-]{{1,{MAX_ID}}})?$")  # id@incarnation
_ACTOR_TARGET = re.compile(rf"^(\*|[A-Za-z0-9_.-]{{1,{MAX_ID}}})$")  # '*': every actor
_ENV = re.compile(rf"^[A-Za-z0-9_.:/-]{{1,{MAX_TEXT}}}$")  # four_rooms, package.module:Class, ns/Id-v0
_TEXT = re.compile(rf"^[^\x00-\x1f\x7f]{{0,{MAX_TEXT}}}$")  # printable, one line


def _pattern(regex: re.Pattern, what: str, allow: tuple = ()):
    """A check: None when ``value`` matches ``regex`` (or is one of ``allow``: None or '' for a field's default),
    else what it should have been."""
    def check(value: str | None) -> str | None:
        if value in allow:
            return None
        return None if isinstance(value, str) and regex.match(value) else what
    return check


def _one_of(values: tuple[str, ...]):
    def check(value: str) -> str | None:
        return None if value in values else f"one of {', '.join(values)}"
    return check


_is_id = _pattern(_ID, f"an id ({MAX_ID} letters, digits, _ . - at most)")
_is_sender = _pattern(_SENDER, "an id with an optional @incarnation")
_is_sender_or_empty = _pattern(_SENDER, "an id with an optional @incarnation", allow=("",))
_is_text = _pattern(_TEXT, f"one line of at most {MAX_TEXT} printable characters")

#: every string field of every message, and what it may hold (tests check that none is missing)
STRINGS: dict[type, dict[str, Callable[[str | None], str | None]]] = {
    TrajectoryMsg: {"actor_id": _is_sender},
    PolicyWeights: {"incarnation": _pattern(_ID, "an incarnation nonce", allow=("",))},
    BreadcrumbRequest: {"actor_id": _is_sender},
    LabelRequest: {"question_id": _is_id, "env": _pattern(_ENV, "an env name or module:Name")},
    LabelAnswer: {"question_id": _is_id, "labeller_id": _is_id, "answer": _one_of(ANSWERS),
                  "sender": _is_sender_or_empty},
    SelectorControl: {"action": _one_of(SELECTOR_ACTIONS), "labeller_id": _pattern(_ID, "an id", allow=(None,))},
    ActorControl: {"action": _one_of(ACTOR_ACTIONS), "actor_id": _pattern(_ACTOR_TARGET, "'*' or an actor id"),
                   "operator": _is_text},
    ActorState: {"actor_id": _is_id, "state": _one_of(ACTOR_STATES)},
    AuditEntry: {"action": _one_of(AUDIT_ACTIONS), "operator": _is_text, "target": _is_text,
                 "sender": _is_sender_or_empty},
}
MAX_VERSION = 10**12
"""No version or sequence number of a real run gets near this (10^6 gradient steps a day for 3,000 years)."""
MAX_COUNT = 10**10
"""Env steps, episodes, labels: a bound no real run reaches, so absurd values are refused."""


class SpecError(ValueError):
    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class RunSpec:
    obs_shape: tuple[int, ...]
    """One observation (d,) or (H, W, C)."""
    goal_shape: tuple[int, ...]
    """One achieved / desired goal."""
    action_shape: tuple[int, ...]
    """One action: () for a discrete action, (d,) for a box."""
    action_n: int | None
    """Discrete actions: how many (actions are integers in [0, n)); None for a box."""
    max_episode_steps: int
    """Env steps one trajectory can take: the horizon plus the exploration phase."""
    policy_shapes: dict[str, tuple[int, ...]] = field(default_factory=dict)
    """The policy's parameter names and shapes (PolicyWeights must match exactly)."""
    selector_shapes: dict[str, tuple[int, ...]] = field(default_factory=dict)
    """The selector network's (SelectorSnapshot must match exactly)."""
    max_distance_states: int = 10_000
    """States in one distance request (a request asks one forward pass of this many)."""
    obs_kind: str = "f"
    """numpy dtype kind of observations: 'f' (floats, any width) or 'u' (uint8 images)."""
    goal_kind: str = "f"
    """numpy dtype kind of goals."""

    # -- the checks ---------------------------------------------------------------------------
    def check(self, msg) -> str | None:
        """The reason ``msg`` does not fit this run, or None."""
        try:
            self._check(msg)
        except SpecError as e:
            return e.reason
        return None

    def explain(self, msg) -> str | None:
        try:
            self._check(msg)
        except SpecError as e:
            return str(e)
        return None

    def _check(self, msg) -> None:
        for name, allowed in STRINGS.get(type(msg), {}).items():
            value = getattr(msg, name)
            want = allowed(value)
            if want is None:
                continue
            shown = repr(value[:40]) + ("..." if len(value) > 40 else "") if isinstance(value, str) else repr(value)
            detail = f"{type(msg).__name__}.{name} {shown} is not {want}"
            if want.startswith("one of"):  # an enum's: like a number out of its range
                raise SpecError("out_of_range", detail)
            raise SpecError("bad_string", detail)
        g = self.goal_shape
        if isinstance(msg, TrajectoryMsg):
            _int(msg.seq, "seq")
            n = _array(msg.observations, "observations", (None, *self.obs_shape), self.obs_kind)
            if n < 1:
                raise SpecError("bad_shape", "a trajectory has at least its first state")
            _array(msg.achieved_goals, "achieved_goals", (n, *g), self.goal_kind)
            self._actions(msg.actions, "actions", n - 1)
            _array(msg.commanded_goal, "commanded_goal", g, self.goal_kind)
            if msg.breadcrumb is not None:
                _array(msg.breadcrumb, "breadcrumb", g, self.goal_kind)
            _int(msg.env_steps, "env_steps", hi=self.max_episode_steps)
            if msg.env_steps < n - 1:
                raise SpecError("out_of_range", f"env_steps {msg.env_steps} < {n - 1} stored actions")
            _int(msg.policy_version, "policy_version")
            _int(msg.selector_version, "selector_version", lo=-1)
            if (msg.blocked_observations is None) != (msg.blocked_actions is None):
                raise SpecError("bad_shape", "blocked_observations and blocked_actions come together")
            if msg.blocked_observations is not None and msg.blocked_actions is not None:
                m = _array(msg.blocked_observations, "blocked_observations", (None, *self.obs_shape), self.obs_kind)
                self._actions(msg.blocked_actions, "blocked_actions", m)
        elif isinstance(msg, PolicyWeights):
            _int(msg.version, "version")
            _int(msg.samples_trained, "samples_trained", hi=MAX_COUNT * 1000)
            _weights(msg.weights, self.policy_shapes, "policy")
        elif isinstance(msg, SelectorSnapshot):
            _int(msg.version, "version")
            _int(msg.labels_used, "labels_used", hi=MAX_COUNT)
            _weights(msg.weights, self.selector_shapes, "selector")
        elif isinstance(msg, BreadcrumbRequest):
            _array(msg.goal, "goal", g, self.goal_kind)
        elif isinstance(msg, BreadcrumbReply):
            if msg.breadcrumb is not None:
                _array(msg.breadcrumb, "breadcrumb", g, self.goal_kind)
            _int(msg.selector_version, "selector_version", lo=-1)
        elif isinstance(msg, DistanceRequest):
            n = _array(msg.states, "states", (None, *g), self.goal_kind)
            if n > self.max_distance_states:
                raise SpecError("too_large", f"{n} states > {self.max_distance_states} per distance request")
            # one goal, or one per state
            _array(msg.goal, "goal", g if msg.goal.shape == g else (n, *g), self.goal_kind)
        elif isinstance(msg, DistanceReply):
            n = _array(msg.distances, "distances", (None,), "f")
            if n > self.max_distance_states:
                raise SpecError("too_large", f"{n} distances")
            _int(msg.selector_version, "selector_version")
        elif isinstance(msg, LearnerStatus):
            _int(msg.policy_version, "policy_version")
            _int(msg.env_steps, "env_steps", hi=MAX_COUNT)
            _int(msg.episodes, "episodes", hi=MAX_COUNT)
            _int(msg.backlog_steps, "backlog_steps", hi=MAX_COUNT)
            _int(msg.headroom_steps, "headroom_steps", hi=MAX_COUNT)
            _int(msg.labels_used, "labels_used", hi=MAX_COUNT)
            _int(msg.selector_version, "selector_version", hi=MAX_COUNT)
            if not (0.0 <= msg.success_rate <= 1.0):
                raise SpecError("out_of_range", f"success_rate {msg.success_rate}")
        elif isinstance(msg, LabelRequest):
            for name in ("goal", "state_a", "state_b"):
                _array(getattr(msg, name), name, g, self.goal_kind)
            _int(msg.selector_version, "selector_version")
            if len(msgpack.packb(msg.env_kwargs, default=repr)) > MAX_ENV_KWARGS_BYTES:
                raise SpecError("too_large", f"env_kwargs over {MAX_ENV_KWARGS_BYTES} bytes")
        elif isinstance(msg, LabelAnswer):
            _int(msg.seq, "seq")
            for name in ("goal", "state_a", "state_b"):
                _array(getattr(msg, name), name, g, self.goal_kind)
        elif isinstance(msg, SelectorVersions):
            for v in msg.versions:
                _int(v, "versions")
            _int(msg.active, "active")
        elif isinstance(msg, ActorState):
            for name in ("control_hz", "target_hz"):
                value = getattr(msg, name)
                if not (np.isfinite(value) and 0.0 <= value <= 1e6):
                    raise SpecError("out_of_range", f"{name} {value}")
            _int(msg.late_steps, "late_steps", hi=MAX_COUNT)
        elif isinstance(msg, AuditEntry):
            if not (np.isfinite(msg.at) and 0.0 <= msg.at <= 1e11):
                raise SpecError("out_of_range", f"at {msg.at}")
        elif isinstance(msg, SelectorControl):
            if msg.version is not None:
                _int(msg.version, "version")
            if msg.weight is not None and not (np.isfinite(msg.weight) and 0.0 <= msg.weight <= 1e6):
                raise SpecError("out_of_range", f"weight {msg.weight}")

    def _actions(self, actions: np.ndarray, name: str, n: int) -> None:
        if self.action_n is not None:
            _array(actions, name, (n,), "iu")
            if n and (actions.min() < 0 or actions.max() >= self.action_n):
                raise SpecError("out_of_range", f"{name} outside [0, {self.action_n})")
        else:
            _array(actions, name, (n, *self.action_shape), "f")


def _int(value: int, name: str, lo: int = 0, hi: int = MAX_VERSION) -> None:
    if not (lo <= value <= hi):
        raise SpecError("out_of_range", f"{name} {value} not in [{lo}, {hi}]")


def _array(a: np.ndarray, name: str, shape: tuple, kinds: str) -> int:
    """Check shape (None: any length on that axis), dtype kind (one of ``kinds``, numpy's letters) and
    finiteness; returns the first axis' length."""
    if len(a.shape) != len(shape) or any(want is not None and have != want for have, want in zip(a.shape, shape)):
        raise SpecError("bad_shape", f"{name} has shape {a.shape}, this run's is {tuple(shape)}")
    kind = a.dtype.kind
    if kind not in kinds:
        raise SpecError("bad_dtype", f"{name} is {a.dtype}, this run's kind is {kinds!r}")
    if kind == "f" and a.size and not np.isfinite(a).all():
        raise SpecError("not_finite", f"{name} has NaN or inf")
    return a.shape[0] if a.shape else 0


def _weights(weights: dict[str, np.ndarray], shapes: dict[str, tuple[int, ...]], what: str) -> None:
    if not shapes:
        return  # nothing to compare with (a role without this network)
    if set(weights) != set(shapes):
        raise SpecError("bad_shape", f"{what} weights have other parameters than this run's network")
    for k, v in weights.items():
        _array(v, f"{what} weight {k}", shapes[k], "fiub")  # float weights, integer buffers


def run_spec(cfg, info, weights: bool = True) -> RunSpec:
    """What this run's bus messages must look like (a ``RunSpec``), from the config, the env's
    ``fewhug.builder.EnvInfo`` and the networks.

    ``weights=False``: without the networks' parameter shapes (weights then go unchecked), for the roles that
    never receive weights (launcher, labeller, gateway): building the networks would import torch there."""
    import gymnasium as gym

    from fewhug.builder import make_policy  # (the env's info: fewhug.builder.env_info)

    space = info.action_space
    discrete = isinstance(space, gym.spaces.Discrete)
    policy_shapes: dict[str, tuple[int, ...]] = {}
    selector_shapes: dict[str, tuple[int, ...]] = {}
    if weights:
        from fewhug.selector.model import GoalSelectorNet  # torch

        policy_shapes = {k: tuple(v.shape) for k, v in make_policy(cfg, info).state_dict().items()}
        selector_shapes = {k: tuple(v.shape) for k, v in GoalSelectorNet(info.net_goal, cfg.selector.net)
                           .state_dict().items()}
    return RunSpec(obs_shape=info.obs_shape, goal_shape=info.goal_shape,
                   action_shape=() if discrete else tuple(space.shape), action_n=int(space.n) if discrete else None,
                   max_episode_steps=info.horizon + cfg.exploration.explore_steps,
                   policy_shapes=policy_shapes, selector_shapes=selector_shapes,
                   obs_kind="u" if info.images else "f", goal_kind="u" if len(info.goal_shape) == 3 else "f")
