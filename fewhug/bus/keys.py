"""The one place that defines FewHug's Zenoh key space. Nothing else builds keys by hand.

    fewhug/<run>/traj/<actor>                      trajectories (sequence-numbered)
    fewhug/<run>/policy                            policy weights, latest value
    fewhug/<run>/policy/latest                     queryable: current weights for late joiners
    fewhug/<run>/selector/<version>/snapshot       a selector version's weights
    fewhug/<run>/selector/<version>/distance       queryable: f(states, goal) of that version
    fewhug/<run>/selector/breadcrumb               queryable: breadcrumb from the active version
    fewhug/<run>/labels/request/<question>         a comparison to answer
    fewhug/<run>/labels/answer/<labeller>          answers (sequence-numbered)
    fewhug/<run>/control/selector                  promote / pin / rollback / latest
    fewhug/<run>/control/selector/versions         queryable: versions held, active, pinned
    fewhug/<run>/control/actor                     pause / resume / estop / clear / reset_done (operator)
    fewhug/<run>/control/actor/<id>/state          queryable: an actor's state and control rate
    fewhug/<run>/learner/status                    learner progress, backlog and stop flag
    fewhug/<run>/audit                             operator actions: who did what, when (AuditEntry)
    fewhug/<run>/alive/<role>/<id>                 liveliness tokens (carry the metrics port)
"""

from __future__ import annotations

import re
import secrets
from dataclasses import dataclass

from fewhug.bus import codec

ROOT = "fewhug"
ROLES = ("router", "learner", "selector", "actor", "labeller", "gateway", "recorder", "launcher")
_SEGMENT = re.compile(r"^[A-Za-z0-9_.-]+$")
GATEWAY_PREFIX = "gateway-"
"""A label gateway's answers go on ``labels/answer/gateway-<port>``; no labeller id starts so (its answers carry
the annotators' ids, which the gateway vouches for)."""


def incarnation(ident: str) -> str:
    """A sender name for one life of a process, ``<id>@<random nonce>``: its sequence numbers count within it,
    so a restarted actor or labeller never collides with its former self in the consumers' deduplication."""
    return f"{_seg('id', ident)}@{secrets.token_hex(8)}"


def sender_owner(sender: str) -> str:
    """The id a sender name (``<id>@<incarnation>``) belongs to."""
    return sender.split("@", 1)[0]


def _seg(name: str, value: object) -> str:
    text = str(value)
    if not _SEGMENT.match(text):
        raise ValueError(f"{name}: {text!r} is not a valid key segment (letters, digits, _ . - only)")
    return text


@dataclass(frozen=True)
class KeySpace:
    """All keys of one run; ``run`` separates runs sharing a router."""

    run: str = "default"
    """A run id, or '*': the patterns of every run (access-control rules for a shared router)."""

    def __post_init__(self):
        if self.run != "*":
            _seg("run", self.run)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run}"

    # trajectories
    def trajectory(self, actor: str) -> str:
        return f"{self.prefix}/traj/{_seg('actor', actor)}"

    @property
    def all_trajectories(self) -> str:
        return f"{self.prefix}/traj/*"

    # policy
    @property
    def policy(self) -> str:
        return f"{self.prefix}/policy"

    @property
    def policy_latest(self) -> str:
        return f"{self.prefix}/policy/latest"

    # selector
    def selector_snapshot(self, version: int) -> str:
        return f"{self.prefix}/selector/{int(version)}/snapshot"

    @property
    def all_selector_snapshots(self) -> str:
        return f"{self.prefix}/selector/*/snapshot"

    def selector_distance(self, version: int) -> str:
        return f"{self.prefix}/selector/{int(version)}/distance"

    @property
    def all_selector_distances(self) -> str:
        return f"{self.prefix}/selector/*/distance"

    @property
    def breadcrumb(self) -> str:
        return f"{self.prefix}/selector/breadcrumb"

    @property
    def selector_versions(self) -> str:
        return f"{self.prefix}/control/selector/versions"

    @property
    def learner_status(self) -> str:
        return f"{self.prefix}/learner/status"

    @property
    def audit(self) -> str:
        return f"{self.prefix}/audit"

    @property
    def selector_control(self) -> str:
        return f"{self.prefix}/control/selector"

    @property
    def actor_control(self) -> str:
        return f"{self.prefix}/control/actor"

    def actor_state(self, actor: str) -> str:
        return f"{self.prefix}/control/actor/{_seg('actor', actor)}/state"

    @property
    def all_actor_states(self) -> str:
        return f"{self.prefix}/control/actor/*/state"

    # labels
    def label_request(self, question: str) -> str:
        return f"{self.prefix}/labels/request/{_seg('question', question)}"

    @property
    def all_label_requests(self) -> str:
        return f"{self.prefix}/labels/request/*"

    def label_answer(self, labeller: str) -> str:
        return f"{self.prefix}/labels/answer/{_seg('labeller', labeller)}"

    @property
    def all_label_answers(self) -> str:
        return f"{self.prefix}/labels/answer/*"

    @property
    def gateway_answers(self) -> str:
        """The answer keys of every label gateway (``labels/answer/gateway-<port>``)."""
        return f"{self.prefix}/labels/answer/{GATEWAY_PREFIX}$*"

    # liveliness
    def alive(self, role: str, ident: str, metrics_port: int | None = None) -> str:
        if role not in ROLES:
            raise ValueError(f"role: {role!r} is not one of {', '.join(ROLES)}")
        key = f"{self.prefix}/alive/{role}/{_seg('id', ident)}"
        return key if metrics_port is None else f"{key}/{int(metrics_port)}"

    def alive_of_id(self, role: str, ident: str) -> tuple[str, str]:
        """The liveliness keys the process ``ident`` of ``role`` may declare: without and with its metrics port."""
        key = self.alive(role, ident)
        return key, f"{key}/*"

    def alive_of(self, role: str) -> str:
        """Every liveliness token of one role (what the access rules let that role declare)."""
        if role not in ROLES:
            raise ValueError(f"role: {role!r} is not one of {', '.join(ROLES)}")
        return f"{self.prefix}/alive/{role}/**"

    @property
    def all_alive(self) -> str:
        return f"{self.prefix}/alive/**"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    def stream(self, key: str) -> str:
        """The recording channel of a key: one per stream, with the id or version (which the payload also
        carries) left out, so a long run's channels stay few: ``traj/<actor>`` -> ``traj``,
        ``selector/<v>/snapshot`` -> ``selector/snapshot``, ``labels/request/<q>`` -> ``labels/request``,
        ``labels/answer/<who>`` -> ``labels/answer``; fixed keys are their own stream; anything else
        (not FewHug's) goes to ``other``."""
        parts = key[len(self.prefix) + 1:].split("/") if key.startswith(self.prefix + "/") else []
        if len(parts) == 2 and parts[0] == "traj":
            return f"{self.prefix}/traj"
        if len(parts) == 3 and parts[:2] in (["labels", "request"], ["labels", "answer"]):
            return f"{self.prefix}/{parts[0]}/{parts[1]}"
        if len(parts) == 3 and parts[0] == "selector" and parts[1].isdigit() and parts[2] == "snapshot":
            return f"{self.prefix}/selector/snapshot"
        if key in (self.policy, self.learner_status, self.selector_control, self.actor_control, self.audit):
            return key
        return f"{self.prefix}/other"

    def message_type(self, key: str, part: str = "put") -> type | None:
        """The message type that belongs on ``key``: what is published there (``part="put"``), a query's
        payload (``"request"``; None: a query without one) or its answer (``"reply"``). The Bus drops and
        counts (``wrong_type``) any other, so no callback sees a message of the wrong kind. None: a key
        that carries no such part, or not FewHug's."""
        parts = key[len(self.prefix) + 1:].split("/") if key.startswith(self.prefix + "/") else []
        shape = "/".join(parts)
        if len(parts) == 2 and parts[0] == "traj":
            shape = "traj/<actor>"
        elif len(parts) == 3 and parts[0] == "labels":
            shape = f"labels/{parts[1]}/<id>"
        elif len(parts) == 3 and parts[0] == "selector" and parts[1].isdigit():
            shape = f"selector/<v>/{parts[2]}"
        elif len(parts) == 4 and parts[:2] == ["control", "actor"] and parts[3] == "state":
            shape = "control/actor/<id>/state"
        return _MESSAGE_TYPES.get(shape, {}).get(part)

    def parse_alive(self, key: str) -> tuple[str, str, int | None]:
        """(role, id, metrics port or None) from a liveliness key; ValueError for a key of another shape (an
        unknown role, an id that is no key segment, a port that is not a number)."""
        parts = key[len(self.prefix) + 1:].split("/") if key.startswith(self.prefix + "/") else []
        if len(parts) not in (3, 4) or parts[0] != "alive" or parts[1] not in ROLES or not _SEGMENT.match(parts[2]) \
                or (len(parts) == 4 and not parts[3].isdigit()):
            raise ValueError(f"not a liveliness key of run {self.run!r}: {key!r}")
        return parts[1], parts[2], int(parts[3]) if len(parts) == 4 else None

    def owner(self, key: str) -> str | None:
        """The actor or labeller id a key belongs to (``traj/<actor>``, ``control/actor/<actor>/state``,
        ``labels/answer/<labeller>``); None for the keys no one process owns."""
        parts = key[len(self.prefix) + 1:].split("/") if key.startswith(self.prefix + "/") else []
        if len(parts) == 2 and parts[0] == "traj" or parts[:2] == ["labels", "answer"] and len(parts) == 3:
            return parts[-1]
        if len(parts) == 4 and parts[:2] == ["control", "actor"] and parts[3] == "state":
            return parts[2]
        return None

    def wrong_type(self, key: str, msg, part: str = "put") -> codec.CodecError | None:
        """A message of another type than the one that belongs on ``key`` as ``part`` (``message_type``): the
        ``CodecError`` the Bus drops it with, or None."""
        want = self.message_type(key, part)
        if want is not None and not isinstance(msg, want):
            return codec.CodecError("wrong_type", f"a {msg.TYPE} message on {key}, where a {want.__name__} belongs")
        return None

    def wrong_sender(self, key: str, msg) -> codec.CodecError | None:
        """A message that names its sender on a key that is not that sender's: the ``CodecError`` the Bus drops it
        with, or None. The one place that binds a message to its key: a trajectory's ``actor_id`` up to '@' is
        its ``traj/<actor>``, an actor state's ``actor_id`` its ``control/actor/<id>/state``, an answer's sender
        (or labeller id, without one) and labeller id its ``labels/answer/<id>`` (a gateway's answers carry the
        annotators' ids). With the router's rules (each host's user puts and serves only on its own ids' keys)
        no one can speak for, or squat the sequence numbers of, an id it does not own."""
        owner = self.owner(key)
        if owner is None:
            return None
        if isinstance(msg, codec.TrajectoryMsg):
            claimed = {sender_owner(msg.actor_id)}
        elif isinstance(msg, codec.ActorState):
            claimed = {msg.actor_id}
        elif isinstance(msg, codec.LabelAnswer):
            claimed = {sender_owner(msg.sender or msg.labeller_id)}
            if not owner.startswith(GATEWAY_PREFIX):
                claimed.add(msg.labeller_id)
        else:
            return None
        if claimed != {owner}:
            return codec.CodecError("wrong_sender", f"a {msg.TYPE} from {', '.join(sorted(claimed - {owner}))} on "
                                                    f"{key}, {owner}'s key")
        return None


#: what travels on each key (by its shape below the run prefix): published messages, query payloads, answers
_MESSAGE_TYPES: dict[str, dict[str, type]] = {
    "traj/<actor>": {"put": codec.TrajectoryMsg},
    "policy": {"put": codec.PolicyWeights},
    "policy/latest": {"reply": codec.PolicyWeights},
    "selector/<v>/snapshot": {"put": codec.SelectorSnapshot},
    "selector/<v>/distance": {"request": codec.DistanceRequest, "reply": codec.DistanceReply},
    "selector/breadcrumb": {"request": codec.BreadcrumbRequest, "reply": codec.BreadcrumbReply},
    "labels/request/<id>": {"put": codec.LabelRequest},
    "labels/answer/<id>": {"put": codec.LabelAnswer},
    "control/selector": {"put": codec.SelectorControl},
    "control/selector/versions": {"reply": codec.SelectorVersions},
    "control/actor": {"put": codec.ActorControl},
    "control/actor/<id>/state": {"reply": codec.ActorState},
    "learner/status": {"put": codec.LearnerStatus},
    "audit": {"put": codec.AuditEntry},
}
