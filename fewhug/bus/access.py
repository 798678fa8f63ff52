"""Who may do what on a run's bus: one identity per role, and the Zenoh access-control rules that
hold each identity to its part.

Every process connects as its role's user (Zenoh user/password; a TLS certificate's common name
works the same way in the rules). The router admits only known users and, with ``default_permission``
deny, lets each do only what its role does:

- everyone may subscribe, query and watch liveliness anywhere in the run, and receive it all;
- only the learner publishes weights and its status and serves the latest-policy query;
- only the selector serves breadcrumbs, distances and its version list, and publishes label
  requests and snapshots;
- only actors publish trajectories, only labellers and the gateway answer;
- only an operator (and the gateway, whose admin page is one) sends selector and actor control
  (pause, resume, emergency stop, reset done) and the audit entries that record them; only actors
  answer for their state;
- each role declares liveliness only under its own ``alive/<role>/``.

``fewhug run`` writes a credentials file per run (``OUT/credentials.json``, mode 0600) and its router
applies these rules; across machines, give each host the file with its role's line only
(``deploy/README.md``). ``access_control(KeySpace("*"))`` is the block shipped in
``deploy/zenoh-router-tls.json5`` (every run on that router).
"""

from __future__ import annotations

import json
import os
import secrets
import tempfile
from dataclasses import dataclass
from pathlib import Path

from fewhug import atomic
from fewhug.bus.keys import KeySpace
from fewhug.config import ConfigError

IDENTITIES = ("learner", "selector", "actor", "labeller", "gateway", "recorder", "launcher", "operator", "observer")
"""The users of a run's bus: the roles, an operator (``fewhug selector ...``) and a read-only observer."""


@dataclass(frozen=True)
class Authority:
    """What one identity may send, beyond reading (which every identity may)."""

    publish: tuple[str, ...] = ()
    """Key expressions it may put on."""
    serve: tuple[str, ...] = ()
    """Key expressions it may declare a queryable on and reply from."""
    reliable: tuple[str, ...] = ()
    """Key expressions it publishes with a reliable (advanced) publisher: put, and its history cache
    answers recovery queries (replies, a queryable and a token under ``<key>/@adv/``)."""
    alive: bool = True
    """It declares a liveliness token under ``alive/<identity>/``."""


def authorities(keys: KeySpace) -> dict[str, Authority]:
    return {
        "learner": Authority(publish=(keys.policy, keys.learner_status), serve=(keys.policy_latest,)),
        "selector": Authority(publish=(keys.all_selector_snapshots, keys.all_label_requests),
                              serve=(keys.breadcrumb, keys.all_selector_distances, keys.selector_versions)),
        "actor": Authority(reliable=(keys.all_trajectories,), serve=(keys.all_actor_states,)),
        "labeller": Authority(reliable=(keys.all_label_answers,)),
        "gateway": Authority(reliable=(keys.all_label_answers,),
                             publish=(keys.selector_control, keys.actor_control, keys.audit)),
        "recorder": Authority(),
        "launcher": Authority(),
        "operator": Authority(publish=(keys.selector_control, keys.actor_control, keys.audit), alive=False),
        "observer": Authority(alive=False),
    }


def _adv(expr: str) -> str:
    # Zenoh's advanced pub/sub put their tokens and cache queryables under a verbatim '@adv' chunk,
    # which '**' never matches: it has to be named
    return f"{expr}/@adv/**"


def access_control(keys: KeySpace) -> dict:
    """The router's ``access_control`` config block for ``keys`` (``KeySpace("*")``: every run)."""
    everything = [keys.everything, _adv(keys.everything)]
    rules = [
        {"id": "read", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": everything},
        {"id": "receive", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete", "reply", "declare_queryable", "liveliness_token"], "key_exprs": everything},
        # a reliable subscriber announces itself to publishers (a token under '<key>/@adv/sub/')
        {"id": "reliable-subscribe", "permission": "allow", "flows": ["ingress"], "messages": ["liveliness_token"],
         "key_exprs": [f"{keys.everything}/@adv/sub/**"]},
    ]
    policies = []
    for who, auth in authorities(keys).items():
        own = []
        if auth.publish:
            own.append({"id": f"{who}-publish", "messages": ["put"], "key_exprs": list(auth.publish)})
        if auth.serve:
            own.append({"id": f"{who}-serve", "messages": ["declare_queryable", "reply"],
                        "key_exprs": list(auth.serve)})
        if auth.reliable:
            own.append({"id": f"{who}-reliable", "messages": ["put", "reply"], "key_exprs": list(auth.reliable)})
            own.append({"id": f"{who}-reliable-cache", "messages": ["put", "reply", "declare_queryable",
                                                                      "liveliness_token"],
                        "key_exprs": [_adv(k) for k in auth.reliable]})
        if auth.alive:
            own.append({"id": f"{who}-alive", "messages": ["liveliness_token"], "key_exprs": [keys.alive_of(who)]})
        for rule in own:
            rules.append({"id": rule["id"], "permission": "allow", "flows": ["ingress"],
                          "messages": rule["messages"], "key_exprs": rule["key_exprs"]})
        policies.append({"rules": ["read", "receive", "reliable-subscribe", *(r["id"] for r in own)],
                         "subjects": [who]})
    subjects = [{"id": who, "usernames": [f"fewhug-{who}"]} for who in authorities(keys)]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def username(identity: str) -> str:
    """The Zenoh user name of an identity (``fewhug-actor``; the subject names in the rules)."""
    if identity not in IDENTITIES:
        raise ValueError(f"identity {identity!r} is not one of {', '.join(IDENTITIES)}")
    return f"fewhug-{identity}"


# -- credentials ------------------------------------------------------------------------------
class CredentialsError(ConfigError):
    """A credentials file that cannot be used (its message names the file and what is wrong)."""


def write_credentials(path: Path) -> dict[str, str]:
    """A new password for every identity, written to ``path`` (JSON, mode 0600, never readable by others)."""
    creds = {who: secrets.token_urlsafe(24) for who in IDENTITIES}
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_json(path, creds, mode=0o600)
    return creds


def read_credentials(path: str | Path) -> dict[str, str]:
    """``{identity: password}`` from a credentials file (a host may hold only its own roles' lines)."""
    try:
        creds = json.loads(Path(path).read_text())
    except OSError as e:
        raise CredentialsError(f"cannot read the credentials file {path}: {e.strerror}") from None
    except ValueError as e:
        raise CredentialsError(f"the credentials file {path} is not JSON: {e}") from None
    if not isinstance(creds, dict) or not all(isinstance(v, str) and v for v in creds.values()):
        raise CredentialsError(f"the credentials file {path} must map identities to passwords")
    unknown = set(creds) - set(IDENTITIES)
    if unknown:
        raise CredentialsError(f"the credentials file {path} names unknown identities {sorted(unknown)} "
                               f"(known: {', '.join(IDENTITIES)})")
    return creds


def password_for(creds: dict[str, str], identity: str, path: str | Path) -> str:
    if identity not in creds:
        raise CredentialsError(f"the credentials file {path} holds no password for {identity!r} "
                               f"(it has {', '.join(sorted(creds)) or 'none'})")
    return creds[identity]


def users_dictionary(creds: dict[str, str]) -> str:
    """Zenoh's ``usrpwd`` dictionary (``user:password`` lines) for these credentials."""
    return "".join(f"{username(who)}:{pw}\n" for who, pw in creds.items())


def users_file(creds: dict[str, str]) -> str:
    """The dictionary in a private temporary file for the router (mode 0600; the caller removes it once
    the router is open: Zenoh reads it at start)."""
    fd, name = tempfile.mkstemp(prefix="fewhug-users-", suffix=".txt")
    with os.fdopen(fd, "w") as f:
        f.write(users_dictionary(creds))
    return name
