"""The wire, declared once: every channel of a run, what travels on it, who speaks and who listens.

A channel's ``pattern`` is its key below ``fewhug/<run>/``; a ``<name>`` segment is filled per message (an
actor id, a version, a question id) or left as ``*`` to listen to all of them. ``KeySpace`` builds keys from
this table, the Bus checks every message's type against it, the router's access rules are derived from its
role columns (``fewhug.bus.access``), a recording's streams are its patterns without their segments, and
the key map in the docs is generated from it (``describe()``). A node asks for a channel by name
(``Node.listen("trajectories", ...)``); nothing else writes a key pattern.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from fewhug.bus import codec

ROOT = "fewhug"
"""Every key of every run starts ``fewhug/<run>/``."""
ROLES = ("router", "learner", "selector", "actor", "labeller", "gateway", "recorder", "launcher")
"""The processes of a run: each declares a liveliness token under ``alive/<role>/`` (the census counts them)."""
HOST_ROLES = ("actor", "labeller")
"""The roles that run on many hosts and own keys by their id (``traj/<actor>``, ``labels/answer/<labeller>``):
they connect as their host's user, which may speak only on its own ids' keys."""
SEGMENT = re.compile(r"^[A-Za-z0-9_.-]+$")
"""What a filled segment (an id, a run id) may hold: no '/', no wildcard."""


def role_id_prefix(role: str) -> str:
    """The ids a role that is not a host role speaks under on a channel its hosts' ids own:
    ``<role>-<anything>`` (a label gateway answers on ``labels/answer/gateway-<port>``)."""
    return f"{role}-"


GATEWAY_PREFIX = role_id_prefix("gateway")
"""A label gateway's answers go on ``labels/answer/gateway-<port>``; no labeller id starts so (its answers carry
the annotators' ids, which the gateway vouches for)."""


def segment(name: str, value: str | int) -> str:
    """``value`` as the key segment ``name``: a version is a number, a role one of ``ROLES``, anything else an id
    (letters, digits, _ . -); ValueError naming the segment otherwise."""
    if name == "version":
        try:
            return str(int(value))
        except (TypeError, ValueError):
            raise ValueError(f"version: {value!r} is not a number") from None
    if name == "role" and value not in ROLES:
        raise ValueError(f"role: {value!r} is not one of {', '.join(ROLES)}")
    text = str(value)
    if not SEGMENT.match(text):
        raise ValueError(f"{name}: {text!r} is not a valid key segment (letters, digits, _ . - only)")
    return text


def _is_segment(part: str) -> bool:
    return part.startswith("<")


@dataclass(frozen=True)
class Channel:
    """One key pattern of the run and its traffic."""

    name: str
    """What nodes call it (``Node.listen("policy", ...)``)."""
    pattern: str
    """The key below ``fewhug/<run>/``; ``<segment>`` parts are filled per message or matched with ``*``."""
    doc: str
    """One line for the key map."""
    put: type | None = None
    """The message published on it (None: a queryable only)."""
    request: type | None = None
    """A query's payload (None: queries carry none)."""
    reply: type | None = None
    """A query's answer (None: not a queryable)."""
    publishers: tuple[str, ...] = ()
    """Roles that put on it (host roles, actors and labellers, only on their own ids' keys; another role on
    a channel they own only under its ``role_id_prefix``)."""
    subscribers: tuple[str, ...] = ()
    """Roles that listen to it."""
    servers: tuple[str, ...] = ()
    """Roles that serve its queryable."""
    queriers: tuple[str, ...] = ()
    """Roles that query it."""
    reliable: bool = False
    """Published through the recovering (advanced) publisher and subscribed the same way: must not be lost."""
    sender: tuple[str, ...] = ()
    """The message fields that name who sent it, the first non-empty one counting: its id (up to '@') must be
    the key's ``owner`` (``KeySpace.wrong_sender``)."""
    speaks_for: tuple[str, ...] = ()
    """Fields that must name the owner too, on a host's key (a gateway's answers carry the annotators' ids,
    which it vouches for)."""
    token: bool = False
    """Liveliness tokens, not messages (a metrics port may follow the pattern)."""

    @property
    def parts(self) -> tuple[str, ...]:
        return tuple(self.pattern.split("/"))

    @property
    def segments(self) -> tuple[str, ...]:
        """The per-message segments' names, in order (``("actor",)`` for ``traj/<actor>``)."""
        return tuple(part[1:-1] for part in self.parts if _is_segment(part))

    @property
    def owner(self) -> str | None:
        """The segment naming the id that owns each key (a host role's: ``actor`` of ``traj/<actor>``), or None."""
        return next((s for s in self.segments if s in HOST_ROLES), None)

    @property
    def role_ids(self) -> tuple[str, ...]:
        """On a channel hosts' ids own, the id prefixes the other roles publishing there speak under (``gateway-``:
        a gateway's answers carry its annotators' ids, which it vouches for)."""
        return tuple(role_id_prefix(r) for r in self.publishers if r not in HOST_ROLES) if self.owner else ()

    @property
    def stream(self) -> str:
        """Its recording stream: the pattern without its segments (``traj``, ``selector/snapshot``); the id or
        version is in the payload too, so a long run's streams stay few."""
        return "/".join(part for part in self.parts if not _is_segment(part))

    def below_prefix(self, **segments) -> str:
        """The key below the run prefix with ``segments`` filled as given (unchecked: key expressions may hold
        wildcards); a segment not given is ``*`` (every one)."""
        unknown = set(segments) - set(self.segments)
        if unknown:
            raise ValueError(f"channel {self.name} ({self.pattern}) has no segment {', '.join(sorted(unknown))}")
        return "/".join(str(segments.get(part[1:-1], "*")) if _is_segment(part) else part for part in self.parts)

    def subtree(self, **segments) -> str:
        """A key expression for every key below the pattern cut at its first segment not given
        (``alive/<role>/**`` for ``role=``; ``alive/**`` for none)."""
        out = []
        for part in self.parts:
            if _is_segment(part) and part[1:-1] not in segments:
                break
            out.append(str(segments[part[1:-1]]) if _is_segment(part) else part)
        return "/".join([*out, "**"])

    def matches(self, parts: list[str]) -> bool:
        """Whether a key below the run prefix, split at '/', is one of this channel's (a version a number)."""
        own = self.parts
        return len(parts) == len(own) and all(
            (q.isdigit() if p == "<version>" else True) if _is_segment(p) else p == q for p, q in zip(own, parts))

    def fill(self, parts: list[str]) -> dict[str, str]:
        """The segments of one of its keys (``matches``), by name."""
        return {p[1:-1]: q for p, q in zip(self.parts, parts) if _is_segment(p)}


CHANNELS: tuple[Channel, ...] = (
    Channel("trajectories", "traj/<actor>", "trajectories (sequence-numbered)",
            put=codec.TrajectoryMsg, publishers=("actor",), subscribers=("learner", "selector", "recorder"),
            reliable=True, sender=("actor_id",)),
    Channel("policy", "policy", "policy weights, latest value",
            put=codec.PolicyWeights, publishers=("learner",), subscribers=("actor", "recorder")),
    Channel("policy_latest", "policy/latest", "queryable: current weights for late joiners",
            reply=codec.PolicyWeights, servers=("learner",), queriers=("actor",)),
    Channel("selector_snapshots", "selector/<version>/snapshot", "a selector version's weights",
            put=codec.SelectorSnapshot, publishers=("selector",), subscribers=("learner", "recorder")),
    Channel("breadcrumb", "selector/breadcrumb", "queryable: breadcrumb from the active version",
            request=codec.BreadcrumbRequest, reply=codec.BreadcrumbReply, servers=("selector",), queriers=("actor",)),
    Channel("selector_distance", "selector/<version>/distance", "queryable: f(states, goal) of that version",
            request=codec.DistanceRequest, reply=codec.DistanceReply, servers=("selector",), queriers=("gateway",)),
    # put plainly by the selector (not through a recovering publisher): the router lets it put, nothing more
    Channel("label_requests", "labels/request/<question>", "a comparison to answer",
            put=codec.LabelRequest, publishers=("selector",), subscribers=("labeller", "gateway", "recorder")),
    Channel("label_answers", "labels/answer/<labeller>", "answers (sequence-numbered)",
            put=codec.LabelAnswer, publishers=("labeller", "gateway"), subscribers=("selector", "recorder"),
            reliable=True, sender=("sender", "labeller_id"), speaks_for=("labeller_id",)),
    Channel("selector_control", "control/selector", "promote / pin / rollback / latest / weight",
            put=codec.SelectorControl, publishers=("gateway", "operator"), subscribers=("selector", "recorder")),
    Channel("selector_versions", "control/selector/versions", "queryable: versions held, active, pinned",
            reply=codec.SelectorVersions, servers=("selector",), queriers=("gateway", "operator")),
    Channel("actor_control", "control/actor", "pause / resume / estop / clear / reset_done (operator)",
            put=codec.ActorControl, publishers=("gateway", "operator"), subscribers=("actor", "recorder")),
    Channel("actor_state", "control/actor/<actor>/state", "queryable: an actor's state and control rate",
            reply=codec.ActorState, servers=("actor",), queriers=("gateway", "operator"), sender=("actor_id",)),
    Channel("learner_status", "learner/status", "learner progress, backlog and stop flag",
            put=codec.LearnerStatus, publishers=("learner",), subscribers=("actor", "gateway", "launcher", "recorder")),
    Channel("audit", "audit", "operator actions: who did what, when (AuditEntry)",
            put=codec.AuditEntry, publishers=("gateway", "operator"), subscribers=("gateway", "recorder")),
    Channel("alive", "alive/<role>/<id>", "liveliness tokens (carry the metrics port)",
            publishers=ROLES, queriers=("launcher", "selector"), token=True),
)
"""In the order of the key map (and of the access rules' key expressions)."""

BY_NAME: dict[str, Channel] = {c.name: c for c in CHANNELS}

NOT_ON_THE_WIRE: dict[type, str] = {}
"""Message types of ``codec.MESSAGES`` on no channel, and why (none today; a test keeps this honest)."""


def channel(name: str) -> Channel:
    """The channel called ``name``; KeyError with the known names otherwise."""
    try:
        return BY_NAME[name]
    except KeyError:
        raise KeyError(f"no channel {name!r} (channels: {', '.join(BY_NAME)})") from None


def channel_of(parts: list[str]) -> Channel | None:
    """The channel a key below the run prefix (split at '/') belongs to, or None (not FewHug's)."""
    return next((c for c in CHANNELS if c.matches(parts)), None)


def describe(indent: str = "    ") -> str:
    """The key map, a line per channel: its full key pattern and what travels on it (the docs hold exactly this:
    the ``fewhug.bus.keys`` docstring; tests/test_bus_channels.py checks)."""
    return "\n".join(f"{indent}{f'{ROOT}/<run>/{c.pattern}':<47}{c.doc}" for c in CHANNELS)


def markdown_table() -> str:
    """The channels as the README's table: key, what travels on it and who speaks and listens (README.md holds
    exactly this; tests/test_bus_channels.py checks)."""

    def names(roles) -> str:
        return ", ".join(roles) or "-"

    rows = ["| key below `fewhug/<run>/` | carries | put by | heard by | served by | asked by | reliable |",
            "|---|---|---|---|---|---|---|"]
    for c in CHANNELS:
        carries = " / ".join(t.__name__ for t in (c.put, c.request, c.reply) if t is not None) or "liveliness token"
        rows.append(f"| `{c.pattern}` | {carries} | {names(c.publishers)} | {names(c.subscribers)} | "
                    f"{names(c.servers)} | {names(c.queriers)} | {'yes' if c.reliable else 'no'} |")
    return "\n".join(rows)
