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
from dataclasses import dataclass

from fewhug.bus import codec

ROOT = "fewhug"
ROLES = ("router", "learner", "selector", "actor", "labeller", "gateway", "recorder", "launcher")
_SEGMENT = re.compile(r"^[A-Za-z0-9_.-]+$")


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

    # liveliness
    def alive(self, role: str, ident: str, metrics_port: int | None = None) -> str:
        if role not in ROLES:
            raise ValueError(f"role: {role!r} is not one of {', '.join(ROLES)}")
        key = f"{self.prefix}/alive/{role}/{_seg('id', ident)}"
        return key if metrics_port is None else f"{key}/{int(metrics_port)}"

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
        """(role, id, metrics port or None) from a liveliness key."""
        parts = key[len(self.prefix) + 1:].split("/")
        if len(parts) not in (3, 4) or parts[0] != "alive":
            raise ValueError(f"not a liveliness key of run {self.run!r}: {key!r}")
        return parts[1], parts[2], int(parts[3]) if len(parts) == 4 else None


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
