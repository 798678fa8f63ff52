"""The wire, declared once: every channel of a run, what travels on it, who speaks and who listens.

A channel's ``pattern`` is its key below ``fewhug/<run>/``; a ``<name>`` segment is filled per message (an
actor id, a version, a question id) or left as ``*`` to listen to all of them. ``KeySpace`` builds keys from
this table, the Bus checks every message's type against it, the router's access rules are derived from its
role columns, and the key map in the docs is generated from it (``describe()``). A node asks for a channel
by name (``Node.listen("trajectories", ...)``); nothing else writes a key pattern.
"""

from __future__ import annotations

from dataclasses import dataclass

from fewhug.bus import codec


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
    """Roles that put on it (``host`` roles, actors and labellers, only on their own ids' keys)."""
    subscribers: tuple[str, ...] = ()
    """Roles that listen to it."""
    servers: tuple[str, ...] = ()
    """Roles that serve its queryable."""
    queriers: tuple[str, ...] = ()
    """Roles that query it."""
    reliable: bool = False
    """Published through the recovering (advanced) publisher and subscribed the same way: must not be lost."""

    @property
    def segments(self) -> tuple[str, ...]:
        """The per-message segments' names, in order (``("actor",)`` for ``traj/<actor>``)."""
        return tuple(part[1:-1] for part in self.pattern.split("/") if part.startswith("<"))

    def below_prefix(self, **segments) -> str:
        """The key below the run prefix with ``segments`` filled; a segment not given is ``*`` (every one)."""
        return "/".join(str(segments.get(part[1:-1], "*")) if part.startswith("<") else part
                        for part in self.pattern.split("/"))

    def matches(self, parts: list[str]) -> bool:
        """Whether a key below the run prefix, split at '/', is one of this channel's."""
        own = self.pattern.split("/")
        return len(parts) == len(own) and all(p.startswith("<") or p == q for p, q in zip(own, parts))


CHANNELS: tuple[Channel, ...] = (
    Channel("trajectories", "traj/<actor>", "trajectories (sequence-numbered)",
            put=codec.TrajectoryMsg, publishers=("actor",), subscribers=("learner", "selector", "recorder"),
            reliable=True),
    Channel("policy", "policy", "policy weights, latest value",
            put=codec.PolicyWeights, publishers=("learner",), subscribers=("actor", "recorder")),
    Channel("policy_latest", "policy/latest", "queryable: current weights for late joiners",
            reply=codec.PolicyWeights, servers=("learner",), queriers=("actor",)),
    Channel("selector_snapshots", "selector/<version>/snapshot", "a selector version's weights",
            put=codec.SelectorSnapshot, publishers=("selector",), subscribers=("learner", "recorder")),
    Channel("selector_distance", "selector/<version>/distance", "queryable: f(states, goal) of that version",
            request=codec.DistanceRequest, reply=codec.DistanceReply, servers=("selector",),
            queriers=("gateway", "operator")),
    Channel("breadcrumb", "selector/breadcrumb", "queryable: breadcrumb from the active version",
            request=codec.BreadcrumbRequest, reply=codec.BreadcrumbReply, servers=("selector",), queriers=("actor",)),
    Channel("label_requests", "labels/request/<question>", "a comparison to answer",
            put=codec.LabelRequest, publishers=("selector",), subscribers=("labeller", "gateway", "recorder"),
            reliable=True),
    Channel("label_answers", "labels/answer/<labeller>", "answers (sequence-numbered)",
            put=codec.LabelAnswer, publishers=("labeller", "gateway"), subscribers=("selector", "recorder"),
            reliable=True),
    Channel("selector_control", "control/selector", "promote / pin / rollback / latest / weight",
            put=codec.SelectorControl, publishers=("gateway", "operator"), subscribers=("selector", "recorder")),
    Channel("selector_versions", "control/selector/versions", "queryable: versions held, active, pinned",
            reply=codec.SelectorVersions, servers=("selector",), queriers=("gateway", "operator")),
    Channel("actor_control", "control/actor", "pause / resume / estop / clear / reset_done (operator)",
            put=codec.ActorControl, publishers=("gateway", "operator"), subscribers=("actor", "recorder")),
    Channel("actor_state", "control/actor/<actor>/state", "queryable: an actor's state and control rate",
            reply=codec.ActorState, servers=("actor",), queriers=("gateway", "operator")),
    Channel("learner_status", "learner/status", "learner progress, backlog and stop flag",
            put=codec.LearnerStatus, publishers=("learner",),
            subscribers=("actor", "labeller", "gateway", "launcher", "recorder")),
    Channel("audit", "audit", "operator actions: who did what, when (AuditEntry)",
            put=codec.AuditEntry, publishers=("gateway", "operator"), subscribers=("gateway", "recorder")),
)

BY_NAME: dict[str, Channel] = {c.name: c for c in CHANNELS}


def channel(name: str) -> Channel:
    """The channel called ``name``; KeyError with the known names otherwise."""
    try:
        return BY_NAME[name]
    except KeyError:
        raise KeyError(f"no channel {name!r} (channels: {', '.join(BY_NAME)})") from None


def channel_of(parts: list[str]) -> Channel | None:
    """The channel a key below the run prefix (split at '/') belongs to, or None (not FewHug's)."""
    return next((c for c in CHANNELS if c.matches(parts)), None)
