"""The one place that builds FewHug's Zenoh keys, from the channels table (``fewhug.bus.channels``, the only
place a key pattern is written). Nothing else builds keys by hand. The key map (``channels.describe()``)::

    fewhug/<run>/traj/<actor>                      trajectories (sequence-numbered)
    fewhug/<run>/policy                            policy weights, latest value
    fewhug/<run>/policy/latest                     queryable: current weights for late joiners
    fewhug/<run>/selector/<version>/snapshot       a selector version's weights
    fewhug/<run>/selector/breadcrumb               queryable: breadcrumb from the active version
    fewhug/<run>/selector/<version>/distance       queryable: f(states, goal) of that version
    fewhug/<run>/labels/request/<question>         a comparison to answer
    fewhug/<run>/labels/answer/<labeller>          answers (sequence-numbered)
    fewhug/<run>/control/selector                  promote / pin / rollback / latest / weight
    fewhug/<run>/control/selector/versions         queryable: versions held, active, pinned
    fewhug/<run>/control/actor                     pause / resume / estop / clear / reset_done (operator)
    fewhug/<run>/control/actor/<actor>/state       queryable: an actor's state and control rate
    fewhug/<run>/learner/status                    learner progress, backlog and stop flag
    fewhug/<run>/audit                             operator actions: who did what, when (AuditEntry)
    fewhug/<run>/alive/<role>/<id>                 liveliness tokens (carry the metrics port)
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass

from fewhug.bus import codec
from fewhug.bus.channels import (
    CHANNELS,
    GATEWAY_PREFIX,
    ROLES,
    ROOT,
    SEGMENT,
    Channel,
    channel,
    channel_of,
    segment,
)

__all__ = ["GATEWAY_PREFIX", "ROLES", "ROOT", "KeySpace", "incarnation", "sender_owner"]


def incarnation(ident: str) -> str:
    """A sender name for one life of a process, ``<id>@<random nonce>``: its sequence numbers count within it,
    so a restarted actor or labeller never collides with its former self in the consumers' deduplication."""
    return f"{segment('id', ident)}@{secrets.token_hex(8)}"


def sender_owner(sender: str) -> str:
    """The id a sender name (``<id>@<incarnation>``) belongs to."""
    return sender.split("@", 1)[0]


@dataclass(frozen=True)
class KeySpace:
    """All keys of one run; ``run`` separates runs sharing a router."""

    run: str = "default"
    """A run id, or '*': the patterns of every run (access-control rules for a shared router)."""

    def __post_init__(self):
        if self.run != "*":
            segment("run", self.run)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run}"

    # -- keys by channel name ---------------------------------------------------------------------------
    def key(self, name: str, **segments) -> str:
        """The key of channel ``name`` with ``segments`` filled (each checked: ``channels.segment``); a segment
        not given is ``*``, every one."""
        return self.pattern(name, **{k: segment(k, v) for k, v in segments.items()})

    def pattern(self, name: str, **segments) -> str:
        """A key expression of channel ``name``: ``segments`` filled unchecked (wildcards allowed), the others
        ``*``."""
        return f"{self.prefix}/{channel(name).below_prefix(**segments)}"

    def _of(self, key: str) -> tuple[Channel | None, list[str]]:
        """The channel a key of this run belongs to (None: not FewHug's), and the key's parts below the prefix."""
        parts = key[len(self.prefix) + 1:].split("/") if key.startswith(self.prefix + "/") else []
        return channel_of(parts), parts

    # trajectories
    def trajectory(self, actor: str) -> str:
        return self.key("trajectories", actor=actor)

    @property
    def all_trajectories(self) -> str:
        return self.key("trajectories")

    # policy
    @property
    def policy(self) -> str:
        return self.key("policy")

    @property
    def policy_latest(self) -> str:
        return self.key("policy_latest")

    # selector
    def selector_snapshot(self, version: int) -> str:
        return self.key("selector_snapshots", version=version)

    @property
    def all_selector_snapshots(self) -> str:
        return self.key("selector_snapshots")

    def selector_distance(self, version: int) -> str:
        return self.key("selector_distance", version=version)

    @property
    def all_selector_distances(self) -> str:
        return self.key("selector_distance")

    @property
    def breadcrumb(self) -> str:
        return self.key("breadcrumb")

    @property
    def selector_versions(self) -> str:
        return self.key("selector_versions")

    @property
    def learner_status(self) -> str:
        return self.key("learner_status")

    @property
    def audit(self) -> str:
        return self.key("audit")

    @property
    def selector_control(self) -> str:
        return self.key("selector_control")

    @property
    def actor_control(self) -> str:
        return self.key("actor_control")

    def actor_state(self, actor: str) -> str:
        return self.key("actor_state", actor=actor)

    @property
    def all_actor_states(self) -> str:
        return self.key("actor_state")

    # labels
    def label_request(self, question: str) -> str:
        return self.key("label_requests", question=question)

    @property
    def all_label_requests(self) -> str:
        return self.key("label_requests")

    def label_answer(self, labeller: str) -> str:
        return self.key("label_answers", labeller=labeller)

    @property
    def all_label_answers(self) -> str:
        return self.key("label_answers")

    @property
    def gateway_answers(self) -> str:
        """The answer keys of every label gateway (``labels/answer/gateway-<port>``)."""
        return self.pattern("label_answers", labeller=f"{GATEWAY_PREFIX}$*")

    # liveliness
    def alive(self, role: str, ident: str, metrics_port: int | None = None) -> str:
        key = self.key("alive", role=role, id=ident)
        return key if metrics_port is None else f"{key}/{int(metrics_port)}"

    def alive_of_id(self, role: str, ident: str) -> tuple[str, str]:
        """The liveliness keys the process ``ident`` of ``role`` may declare: without and with its metrics port."""
        key = self.alive(role, ident)
        return key, f"{key}/*"

    def alive_of(self, role: str) -> str:
        """Every liveliness token of one role (what the access rules let that role declare)."""
        return f"{self.prefix}/{channel('alive').subtree(role=segment('role', role))}"

    @property
    def all_alive(self) -> str:
        return f"{self.prefix}/{channel('alive').subtree()}"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    # -- what a key is ------------------------------------------------------------------------------------
    def stream(self, key: str) -> str:
        """The recording channel of a key: its channel's pattern without the segments (the id or version,
        which the payload also carries), so a long run's channels stay few: ``traj/<actor>`` -> ``traj``,
        ``selector/<v>/snapshot`` -> ``selector/snapshot``, ``labels/request/<q>`` -> ``labels/request``,
        ``labels/answer/<who>`` -> ``labels/answer``; fixed keys are their own stream; anything else (not
        FewHug's, or no messages put on it) goes to ``other``."""
        found, _parts = self._of(key)
        return f"{self.prefix}/{found.stream if found is not None and found.put is not None else 'other'}"

    def message_type(self, key: str, part: str = "put") -> type | None:
        """The message type that belongs on ``key``: what is published there (``part="put"``), a query's
        payload (``"request"``; None: a query without one) or its answer (``"reply"``). The Bus drops and
        counts (``wrong_type``) any other, so no callback sees a message of the wrong kind. None: a key
        that carries no such part, or not FewHug's."""
        if part not in ("put", "request", "reply"):
            raise ValueError(f"part: {part!r} is not put, request or reply")
        found, _parts = self._of(key)
        return getattr(found, part) if found is not None else None

    def parse_alive(self, key: str) -> tuple[str, str, int | None]:
        """(role, id, metrics port or None) from a liveliness key; ValueError for a key of another shape (an
        unknown role, an id that is no key segment, a port that is not a number)."""
        parts = key[len(self.prefix) + 1:].split("/") if key.startswith(self.prefix + "/") else []
        alive = channel("alive")
        token, port = parts[:len(alive.parts)], parts[len(alive.parts):]
        named = alive.fill(token) if alive.matches(token) else {}
        if not named or named["role"] not in ROLES or not SEGMENT.match(named["id"]) \
                or len(port) > 1 or (port and not port[0].isdigit()):
            raise ValueError(f"not a liveliness key of run {self.run!r}: {key!r}")
        return named["role"], named["id"], int(port[0]) if port else None

    def owner(self, key: str) -> str | None:
        """The actor or labeller id a key belongs to (its channel's ``owner`` segment: ``traj/<actor>``,
        ``control/actor/<actor>/state``, ``labels/answer/<labeller>``); None for the keys no one process owns."""
        found, parts = self._of(key)
        if found is None or found.owner is None:
            return None
        return found.fill(parts)[found.owner]

    def wrong_type(self, key: str, msg, part: str = "put") -> codec.CodecError | None:
        """A message of another type than the one that belongs on ``key`` as ``part`` (``message_type``): the
        ``CodecError`` the Bus drops it with, or None."""
        want = self.message_type(key, part)
        if want is not None and not isinstance(msg, want):
            return codec.CodecError("wrong_type", f"a {msg.TYPE} message on {key}, where a {want.__name__} belongs")
        return None

    def wrong_sender(self, key: str, msg) -> codec.CodecError | None:
        """A message that names its sender on a key that is not that sender's: the ``CodecError`` the Bus drops it
        with, or None. The one place that binds a message to its key, by the ``sender`` and ``speaks_for`` fields
        of its type's channel: a trajectory's ``actor_id`` up to '@' is its ``traj/<actor>``, an actor state's
        ``actor_id`` its ``control/actor/<actor>/state``, an answer's sender (or labeller id, without one) and
        labeller id its ``labels/answer/<labeller>`` (a gateway's answers carry the annotators' ids). With the
        router's rules (each host's user puts and serves only on its own ids' keys) no one can speak for, or
        squat the sequence numbers of, an id it does not own."""
        (found, parts), named = self._of(key), _NAMED_BY.get(type(msg))
        if found is None or found.owner is None or named is None:
            return None
        owner = found.fill(parts)[found.owner]
        said = next((getattr(msg, f) for f in named.sender if getattr(msg, f)), "")
        claimed = {sender_owner(said)}
        if not owner.startswith(found.role_ids):  # a host's key: the ids it carries are its own
            claimed |= {getattr(msg, f) for f in named.speaks_for}
        if claimed != {owner}:
            return codec.CodecError("wrong_sender", f"a {msg.TYPE} from {', '.join(sorted(claimed - {owner}))} on "
                                                    f"{key}, {owner}'s key")
        return None


#: the channel of each message type that names its sender (``Channel.sender``): which fields name it, on
#: whatever owned key the message comes
_NAMED_BY: dict[type, Channel] = {t: c for c in CHANNELS if c.sender for t in (c.put, c.reply) if t is not None}
