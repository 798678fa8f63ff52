"""What a person looks at in a recording, as JSON with a JSON Schema (what Foxglove and other viewers
decode without FewHug): trajectories (states, actions, commanded goal and breadcrumb), label requests
and answers, the learner's status rows, operator controls (selector and actor) and the audit of operator actions.

The recorder writes each of these streams twice: the msgpack payload as it came off the bus (what
``fewhug replay`` and resume read, exactly) and a view on ``<stream>/view`` (message encoding
``json``, schema encoding ``jsonschema``). Image observations are left out of the views (``null``,
``observations_shape`` says what they were): pixels as JSON numbers would be most of the file.
"""

from __future__ import annotations

import json

import numpy as np

from fewhug.bus import codec

VIEW_SUFFIX = "/view"
MAX_VIEW_OBS = 64
"""Observations with more numbers per step than this (images) are not written into a view."""

_NUMBERS = {"type": "array", "items": {"type": "number"}}
_MATRIX = {"type": "array", "items": _NUMBERS}
_OPTIONAL = {"anyOf": [_NUMBERS, {"type": "null"}]}


def _schema(title: str, description: str, properties: dict) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "description": description,
            "type": "object", "properties": properties, "required": sorted(properties),
            "additionalProperties": False}


SCHEMAS: dict[str, dict] = {
    "trajectory": _schema("fewhug.Trajectory", "One actor episode: go to the breadcrumb, then explore", {
        "actor_id": {"type": "string", "description": "the actor and its incarnation (ID@nonce)"},
        "seq": {"type": "integer", "description": "sequence number within that incarnation"},
        "observations": {"anyOf": [_MATRIX, {"type": "null"}], "description": "one row per state (null: images)"},
        "observations_shape": {"type": "array", "items": {"type": "integer"}},
        "achieved_goals": {**_MATRIX, "description": "the goal-space state after each step (row 0: the start)"},
        "actions": {"type": "array", "description": "one per step: an integer, or a vector for a box action"},
        "commanded_goal": {**_NUMBERS, "description": "the goal this episode was for"},
        "breadcrumb": {**_OPTIONAL, "description": "the visited state the selector commanded (null: none)"},
        "env_steps": {"type": "integer", "description": "env steps taken, the stuck ones that were cut included"},
        "reached_breadcrumb": {"type": "boolean"},
        "policy_version": {"type": "integer"},
        "selector_version": {"type": "integer", "description": "-1: no selector (the true goal was used)"},
    }),
    "label_request": _schema("fewhug.LabelRequest", "A comparison asked: which state is closer to the goal?", {
        "question_id": {"type": "string"},
        "env": {"type": "string"},
        "goal": _NUMBERS,
        "state_a": _NUMBERS,
        "state_b": _NUMBERS,
        "selector_version": {"type": "integer"},
    }),
    "label_answer": _schema("fewhug.LabelAnswer", "A person's (or synthetic labeller's) answer", {
        "question_id": {"type": "string"},
        "labeller_id": {"type": "string"},
        "sender": {"type": "string", "description": "the labeller's incarnation (its seq counts within it)"},
        "seq": {"type": "integer"},
        "answer": {"enum": ["left", "right", "dont_know"], "description": "as shown on the page"},
        "left_is_a": {"type": "boolean", "description": "whether state_a was shown on the left"},
        "goal": _NUMBERS,
        "state_a": _NUMBERS,
        "state_b": _NUMBERS,
    }),
    "learner_status": _schema("fewhug.LearnerStatus", "The learner's progress, published with each weights update", {
        "policy_version": {"type": "integer"},
        "env_steps": {"type": "integer", "description": "true env steps taken in"},
        "episodes": {"type": "integer"},
        "backlog_steps": {"type": "integer", "description": "received, not yet trained on"},
        "headroom_steps": {"type": "integer", "description": "decoupled: steps before the ratio floor"},
        "success_rate": {"type": "number", "minimum": 0, "maximum": 1, "description": "last evaluation"},
        "labels_used": {"type": "integer"},
        "selector_version": {"type": "integer"},
        "stop": {"type": "boolean"},
    }),
    "selector_control": _schema("fewhug.SelectorControl", "An operator's command to the selector", {
        "action": {"enum": ["promote", "pin", "rollback", "latest", "weight"]},
        "version": {"type": ["integer", "null"]},
        "labeller_id": {"type": ["string", "null"]},
        "weight": {"type": ["number", "null"]},
    }),
    "actor_control": _schema("fewhug.ActorControl", "An operator's pause, resume, emergency stop or reset", {
        "action": {"enum": ["pause", "resume", "estop", "clear", "reset_done"]},
        "actor_id": {"type": "string", "description": "'*': every actor"},
        "operator": {"type": "string"},
    }),
    "audit_entry": _schema("fewhug.AuditEntry", "An operator action: who did what, when", {
        "action": {"enum": list(codec.AUDIT_ACTIONS)},
        "operator": {"type": "string", "description": "user@host (CLI) or admin@<address> (admin page)"},
        "at": {"type": "number", "description": "Unix time it was sent"},
        "target": {"type": "string", "description": "actor id ('*': all), selector version, annotator, invite note"},
        "sender": {"type": "string", "description": "the publishing process and its incarnation"},
    }),
}
_OF_TYPE = {codec.TrajectoryMsg: "trajectory", codec.LabelRequest: "label_request", codec.LabelAnswer: "label_answer",
            codec.LearnerStatus: "learner_status", codec.SelectorControl: "selector_control",
            codec.ActorControl: "actor_control", codec.AuditEntry: "audit_entry"}


VIEWED = frozenset(_OF_TYPE)
"""The message types that have a view (the recorder decodes only these)."""


def _plain(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def view_of(msg) -> tuple[str, bytes] | None:
    """(schema name, JSON bytes) of a message a person looks at; None for the others (weights, queries)."""
    name = _OF_TYPE.get(type(msg))
    if name is None:
        return None
    fields = SCHEMAS[name]["properties"]
    body = {k: _plain(getattr(msg, k)) for k in fields if hasattr(msg, k)}
    if name == "trajectory":
        obs = msg.observations
        body["observations_shape"] = list(obs.shape)
        body["observations"] = obs.reshape(len(obs), -1).tolist() if obs[0].size <= MAX_VIEW_OBS else None
    return name, json.dumps(body, allow_nan=False).encode()
