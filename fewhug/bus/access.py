"""Who may do what on a run's bus: one identity per role, one per host for actors and labellers, and the
Zenoh access-control rules that hold each identity to its part.

Every process connects as a Zenoh user (user/password; a TLS certificate's common name works the same
way in the rules). The roles a run has once (learner, selector, gateway, recorder, launcher), an
operator and a read-only observer each have their own user (``fewhug-learner``, ...). Actors and
labellers run on many hosts: each host has its own user (``fewhug-host-<host>``), which owns the
actor and labeller ids that host runs and no others. The router admits only known users and, with
``default_permission`` deny, lets each do only its part: what the channels table (``fewhug.bus.channels``) says
the role publishes and serves, so that

- everyone may subscribe, query and watch liveliness anywhere in the run, and receive it all;
- only the learner publishes weights and its status and serves the latest-policy query;
- only the selector serves breadcrumbs, distances and its version list, and publishes label
  requests and snapshots;
- a host's user puts trajectories only on ``traj/<its actor ids>``, answers state queries only on
  ``control/actor/<its actor id>/state`` and answers questions only on ``labels/answer/<its labeller
  ids>``; the gateway answers on ``labels/answer/gateway-<port>``;
- only an operator (and the gateway, whose admin page is one) sends selector and actor control (pause,
  resume, emergency stop, reset done) and the audit entries that record them;
- each role declares liveliness only under its own ``alive/<role>/``, a host only as its own ids
  (``alive/actor/<id>``, ``alive/labeller/<id>``, with a metrics port after).

With the Bus binding each message to its key (``KeySpace.wrong_sender``: a trajectory on ``traj/actor-0``
must be actor-0's) no host can speak for, count as, or squat the sequence numbers of an id it does
not own.

The credentials file (JSON, mode 0600; an older file of role lines only still reads)::

    {"learner": "<password>", "selector": "...", ...,
     "hosts": {"labA": {"password": "...", "actors": ["actor-0", "actor-1"]},
               "labC": {"password": "...", "labellers": ["lab-1"]}}}

``fewhug credentials`` makes one (``--actor-host labA:actor-0,actor-1``), and a host's copy with only
its lines (``--from FILE --only labA``); ``fewhug run`` writes ``OUT/credentials.json`` with a host per
actor id and per labeller, and its router applies these rules (``deploy/README.md``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import secrets
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from fewhug import atomic
from fewhug.bus.channels import CHANNELS, GATEWAY_PREFIX, HOST_ROLES, Channel, channel, role_id_prefix
from fewhug.bus.keys import KeySpace
from fewhug.config import ConfigError

IDENTITIES = ("learner", "selector", "gateway", "recorder", "launcher", "operator", "observer")
"""The users of a run's bus besides the hosts': the roles a run has once, an operator (``fewhug selector ...``)
and a read-only observer. The hosts' users are those of ``HOST_ROLES`` (``fewhug.bus.channels``), found by id."""
_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,100}$")  # a host or id: a key segment (fewhug.bus.keys), in user names too


@dataclass(frozen=True)
class Host:
    """What one host's user owns: the actor and labeller ids it runs (and no others)."""

    actors: tuple[str, ...] = ()
    labellers: tuple[str, ...] = ()

    def ids(self, role: str) -> tuple[str, ...]:
        return self.actors if role == "actor" else self.labellers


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
    alive: tuple[str, ...] = ()
    """Key expressions of the liveliness tokens it may declare."""


def _authority(role_keys: dict[Channel, tuple[str, ...]], speaks: tuple[str, ...]) -> Authority:
    """What ``speaks`` (a role, or a host's roles) may send, from the channels table's role columns:
    ``role_keys``, the key expressions of each channel that are theirs."""
    def of(column: str, reliable: bool | None = None) -> tuple[str, ...]:
        return tuple(key for c, keys in role_keys.items() if set(speaks) & set(getattr(c, column))
                     and (reliable is None or c.reliable == reliable) for key in keys)

    return Authority(publish=of("publishers", reliable=False), serve=of("servers"), reliable=of("publishers", True))


def authorities(keys: KeySpace) -> dict[str, Authority]:
    """The role identities' (``IDENTITIES``): the channels each publishes or serves in the channels table (every
    key of one; on a channel hosts' ids own, those of its ``role_id_prefix``), and its own role's liveliness
    tokens; a host's is ``host_authority``."""
    def role_keys(c: Channel, who: str) -> tuple[str, ...]:
        return (keys.pattern(c.name, **({c.owner: f"{role_id_prefix(who)}$*"} if c.owner else {})),)

    out = {}
    for who in IDENTITIES:
        auth = _authority({c: role_keys(c, who) for c in CHANNELS if not c.token}, (who,))
        alive = (keys.alive_of(who),) if who in channel("alive").publishers else ()
        out[who] = dataclasses.replace(auth, alive=alive)
    return out


def host_authority(keys: KeySpace, host: Host) -> Authority:
    """A host's: what its roles publish and serve in the channels table, on its own ids' keys only (trajectories
    and state answers of its actor ids, answers of its labeller ids), and the liveliness of those ids."""
    def host_keys(c: Channel) -> tuple[str, ...]:
        if c.owner is None:  # (none today: a host role speaks on its own ids' keys)
            return (keys.pattern(c.name),)
        return tuple(keys.key(c.name, **{c.owner: ident}) for ident in host.ids(c.owner))

    roles = tuple(role for role in HOST_ROLES if host.ids(role))
    auth = _authority({c: host_keys(c) for c in CHANNELS if not c.token}, roles)
    return dataclasses.replace(auth, alive=tuple(key for role in HOST_ROLES for ident in host.ids(role)
                                                 for key in keys.alive_of_id(role, ident)))


def username(identity: str) -> str:
    """The Zenoh user name of a role identity (``fewhug-learner``)."""
    if identity not in IDENTITIES:
        raise ValueError(f"identity {identity!r} is not one of {', '.join(IDENTITIES)}")
    return f"fewhug-{identity}"


def host_username(host: str) -> str:
    """The Zenoh user name of a host (``fewhug-host-labA``)."""
    if not _NAME.match(host):
        raise ValueError(f"host {host!r} is not a valid name (letters, digits, _ . - only, 100 at most)")
    return f"fewhug-host-{host}"


def usernames(hosts: Mapping[str, Host] = {}) -> list[str]:
    """Every Zenoh user of a deployment with these hosts: one per role identity, then one per host."""
    return [*(username(who) for who in IDENTITIES), *(host_username(h) for h in hosts)]


def _adv(expr: str) -> str:
    # Zenoh's advanced pub/sub put their tokens and cache queryables under a verbatim '@adv' chunk,
    # which '**' never matches: it has to be named
    return f"{expr}/@adv/**"


def _subject(subject: str, user: str, names: tuple[str, ...]) -> dict:
    """A subject of the rules: the one user ``user``, known by each of ``names`` (``usernames``, its login;
    ``cert_common_names``, its TLS certificate, ``fewhug.bus.tls``; both: Zenoh ANDs them, a client then
    needs the password and the certificate of the same user)."""
    return {"id": subject, **{name: [user] for name in names}}


def access_control(keys: KeySpace, hosts: Mapping[str, Host] = {}, names: tuple[str, ...] = ("usernames",)) -> dict:
    """The router's ``access_control`` config block for ``keys`` (``KeySpace("*")``: every run) and the hosts of
    a deployment (``Credentials.hosts``). ``names``: what the rules know a user by (``_subject``)."""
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
    subjects = {who: (username(who), auth) for who, auth in authorities(keys).items()}
    subjects |= {f"host-{h}": (host_username(h), host_authority(keys, host)) for h, host in hosts.items()}
    policies = []
    for who, (_user, auth) in subjects.items():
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
            own.append({"id": f"{who}-alive", "messages": ["liveliness_token"], "key_exprs": list(auth.alive)})
        for rule in own:
            rules.append({"id": rule["id"], "permission": "allow", "flows": ["ingress"],
                          "messages": rule["messages"], "key_exprs": rule["key_exprs"]})
        policies.append({"rules": ["read", "receive", "reliable-subscribe", *(r["id"] for r in own)],
                         "subjects": [who]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": [_subject(who, user, names) for who, (user, _auth) in subjects.items()],
            "policies": policies}


# -- the router's config file, for a plain zenohd ---------------------------------------------
BEGIN, END = "// BEGIN access_control (generated)", "// END access_control"


def access_control_json5(block: dict, indent: str = "  ") -> str:
    """``block`` as the ``access_control`` entry of a JSON5 config, one rule, subject or policy a line, between
    the ``BEGIN`` / ``END`` marker comments."""
    lines = [f"{indent}{BEGIN}", f"{indent}access_control: {{"]
    for field, value in block.items():
        if isinstance(value, list):
            lines += [f"{indent * 2}{json.dumps(field)}: [", *(f"{indent * 3}{json.dumps(v)}," for v in value),
                      f"{indent * 2}],"]
        else:
            lines.append(f"{indent * 2}{json.dumps(field)}: {json.dumps(value)},")
    return "\n".join([*lines, f"{indent}}},", f"{indent}{END}"])


def with_access_control(config_text: str, block: dict, where: str = "the router config") -> str:
    """A router config's text with its generated ``access_control`` (between the markers) replaced by ``block``."""
    start, end = config_text.find(BEGIN), config_text.find(END)
    if start < 0 or end < start:
        raise CredentialsError(f"{where} has no '{BEGIN}' ... '{END}' lines to put the access rules between "
                               f"(copy deploy/zenoh-router-tls.json5, or name a file that does not exist yet)")
    line_start = config_text.rfind("\n", 0, start) + 1
    indent = config_text[line_start:start]
    return config_text[:line_start] + access_control_json5(block, indent or "  ") + config_text[end + len(END):]


def new_router_config(block: dict, users_file: str | Path | None = None) -> str:
    """A router config of its own for a plain ``zenohd``: the users file, if given, and ``block``
    (TLS and listeners are yours to add: see deploy/zenoh-router-tls.json5)."""
    auth = (f"  transport: {{ auth: {{ usrpwd: {{ dictionary_file: {json.dumps(str(users_file))} }} }} }},\n"
            if users_file else "")
    return (f"// Zenoh router config written by fewhug credentials: the users and access rules of one deployment.\n"
            f"{{\n{auth}{access_control_json5(block)}\n}}\n")


# -- credentials ------------------------------------------------------------------------------
class CredentialsError(ConfigError):
    """A credentials file that cannot be used (its message names the file and what is wrong)."""


@dataclass(frozen=True)
class Credentials:
    """The users of a deployment (or the part of them one host holds) and their passwords."""

    roles: dict[str, str]
    """Role identity -> password."""
    hosts: dict[str, Host]
    """Host name -> the ids its user owns."""
    host_passwords: dict[str, str]
    """Host name -> password."""
    source: str = "the credentials"
    """Where they come from (in error messages): the file."""

    def user(self, role: str, ident: str | None = None) -> str:
        """The user a process of ``role`` connects as: its role's, or for an actor or labeller the user of the
        host that owns ``ident``."""
        if role not in HOST_ROLES:
            if role not in self.roles:
                raise CredentialsError(f"{self.source} holds no password for {role!r} (it has "
                                       f"{', '.join(self.names()) or 'none'})")
            return username(role)
        owners = [h for h, host in self.hosts.items() if ident in host.ids(role)]
        if not owners:
            owned = sorted(i for host in self.hosts.values() for i in host.ids(role))
            raise CredentialsError(
                f"{self.source} has no host user that owns {role} id {ident!r} (its {role} ids: "
                f"{', '.join(owned) or 'none'}); make one with fewhug credentials --{role}-host HOST:{ident}")
        return host_username(owners[0])

    def login(self, role: str, ident: str | None = None) -> tuple[str, str]:
        """(user, password) of a process of ``role`` (with id ``ident``: actors and labellers)."""
        user = self.user(role, ident)
        if role not in HOST_ROLES:
            return user, self.roles[role]
        host = next(h for h in self.hosts if host_username(h) == user)
        return user, self.host_passwords[host]

    def passwords(self) -> dict[str, str]:
        """Zenoh user name -> password, every user here."""
        return {**{username(who): pw for who, pw in self.roles.items()},
                **{host_username(h): pw for h, pw in self.host_passwords.items()}}

    def names(self) -> list[str]:
        """The role identities and hosts held."""
        return [*self.roles, *self.hosts]

    def only(self, names: Iterable[str]) -> Credentials:
        """The lines of these role identities and hosts only (a host's copy)."""
        names = list(names)
        unknown = [n for n in names if n not in self.roles and n not in self.hosts]
        if unknown:
            raise CredentialsError(f"{self.source} has no identity or host {', '.join(map(repr, unknown))} (it has "
                                   f"{', '.join(self.names()) or 'none'})")
        return Credentials({n: pw for n, pw in self.roles.items() if n in names},
                           {h: host for h, host in self.hosts.items() if h in names},
                           {h: pw for h, pw in self.host_passwords.items() if h in names}, self.source)

    def to_json(self) -> dict:
        out: dict = dict(self.roles)
        if self.hosts:
            out["hosts"] = {h: {"password": self.host_passwords[h],
                                **{f"{role}s": list(host.ids(role)) for role in HOST_ROLES if host.ids(role)}}
                            for h, host in self.hosts.items()}
        return out


def parse_hosts(actor_hosts: Iterable[str] = (), labeller_hosts: Iterable[str] = ()) -> dict[str, Host]:
    """Hosts from ``HOST:ID,ID`` strings (``--actor-host labA:actor-0,actor-1``); a host named twice owns the ids of
    both. CredentialsError for a malformed one or an id owned by two hosts."""
    owned: dict[str, dict[str, list[str]]] = {}
    for role, specs in (("actor", actor_hosts), ("labeller", labeller_hosts)):
        for spec in specs:
            host, sep, ids = spec.partition(":")
            idents = [i.strip() for i in ids.split(",") if i.strip()]
            if not sep or not host or not idents:
                raise CredentialsError(f"--{role}-host {spec!r}: expected HOST:ID[,ID...], e.g. labA:{role}-0,{role}-1")
            owned.setdefault(host, {"actor": [], "labeller": []})[role] += idents
    hosts = {h: Host(tuple(ids["actor"]), tuple(ids["labeller"])) for h, ids in owned.items()}
    _check_hosts(hosts, "the hosts given")
    return hosts


def one_host_per_id(actors: Iterable[str] = (), labellers: Iterable[str] = ()) -> dict[str, Host]:
    """A user per actor id and per labeller id (``fewhug run`` on one machine: each process is its own host)."""
    return parse_hosts([f"{a}:{a}" for a in actors], [f"{i}:{i}" for i in labellers])


def _check_hosts(hosts: Mapping[str, Host], where: str) -> None:
    for role in HOST_ROLES:
        seen: dict[str, str] = {}
        for h, host in hosts.items():
            if not _NAME.match(h):
                raise CredentialsError(f"{where}: host name {h!r} is not valid (letters, digits, _ . - only, "
                                       f"100 at most)")
            if not host.actors and not host.labellers:
                raise CredentialsError(f"{where}: host {h!r} owns no actor or labeller id")
            for ident in host.ids(role):
                if not isinstance(ident, str) or not _NAME.match(ident):
                    raise CredentialsError(f"{where}: host {h!r}: {role} id {ident!r} is not valid (letters, digits, "
                                           f"_ . - only, 100 at most)")
                if role == "labeller" and ident.startswith(GATEWAY_PREFIX):
                    raise CredentialsError(f"{where}: host {h!r}: labeller id {ident!r} may not start with "
                                           f"{GATEWAY_PREFIX!r} (the label gateways' answer keys)")
                if ident in seen and seen[ident] != h:
                    raise CredentialsError(f"{where}: {role} id {ident!r} is owned by both {seen[ident]!r} and {h!r}")
                seen[ident] = h


def write_credentials(path: Path, hosts: Mapping[str, Host] = {}) -> Credentials:
    """A new password for every role identity and every host, written to ``path`` (JSON, mode 0600, never
    readable by others)."""
    _check_hosts(hosts, str(path))
    creds = Credentials({who: secrets.token_urlsafe(24) for who in IDENTITIES}, dict(hosts),
                        {h: secrets.token_urlsafe(24) for h in hosts}, str(path))
    write(path, creds)
    return creds


def write(path: Path, creds: Credentials) -> None:
    """``creds`` to ``path`` (JSON, mode 0600)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic.write_json(Path(path), creds.to_json(), mode=0o600)


def read_credentials(path: str | Path) -> Credentials:
    """The credentials in a file (a host may hold only its own lines)."""
    where = f"the credentials file {path}"
    try:
        data = json.loads(Path(path).read_text())
    except OSError as e:
        raise CredentialsError(f"cannot read {where}: {e.strerror}") from None
    except ValueError as e:
        raise CredentialsError(f"{where} is not JSON: {e}") from None
    if not isinstance(data, dict):
        raise CredentialsError(f"{where} must be a JSON object of identity -> password and \"hosts\"")
    shared = sorted(set(data) & set(HOST_ROLES))
    if shared:
        raise CredentialsError(f"{where} holds a shared {' and '.join(map(repr, shared))} password: each actor and "
                               f"labeller host has its own user now; make a new file with fewhug credentials OUT "
                               f"--actor-host HOST:ID,... (deploy/README.md, 'Identities per host')")
    unknown = sorted(set(data) - set(IDENTITIES) - {"hosts"})
    if unknown:
        raise CredentialsError(f"{where} names unknown identities {unknown} (known: {', '.join(IDENTITIES)}, "
                               f"and \"hosts\")")
    roles = {who: pw for who, pw in data.items() if who != "hosts"}
    bad = [who for who, pw in roles.items() if not isinstance(pw, str) or not pw]
    if bad:
        raise CredentialsError(f"{where}: the password of {', '.join(bad)} must be a non-empty string")
    hosts, host_passwords = {}, {}
    raw_hosts = data.get("hosts", {})
    if not isinstance(raw_hosts, dict):
        raise CredentialsError(f"{where}: \"hosts\" must map host names to {{\"password\": ..., \"actors\": [...], "
                               f"\"labellers\": [...]}}")
    for h, entry in raw_hosts.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("password"), str) or not entry["password"]:
            raise CredentialsError(f"{where}: host {h!r} needs a non-empty \"password\" (and its \"actors\" and/or "
                                   f"\"labellers\")")
        extra = sorted(set(entry) - {"password", "actors", "labellers"})
        ids = {role: entry.get(f"{role}s", []) for role in HOST_ROLES}
        if extra or not all(isinstance(v, list) for v in ids.values()):
            raise CredentialsError(f"{where}: host {h!r} may hold only \"password\", \"actors\" and \"labellers\" "
                                   f"(lists of ids)" + (f"; it has {extra}" if extra else ""))
        hosts[h], host_passwords[h] = Host(tuple(ids["actor"]), tuple(ids["labeller"])), entry["password"]
    _check_hosts(hosts, where)
    return Credentials(roles, hosts, host_passwords, where)


def users_dictionary(creds: Credentials) -> str:
    """Zenoh's ``usrpwd`` dictionary (``user:password`` lines) for these credentials."""
    return "".join(f"{user}:{pw}\n" for user, pw in creds.passwords().items())


def users_file(creds: Credentials) -> str:
    """The dictionary in a private temporary file for the router (mode 0600; the caller removes it once
    the router is open: Zenoh reads it at start)."""
    fd, name = tempfile.mkstemp(prefix="fewhug-users-", suffix=".txt")
    with os.fdopen(fd, "w") as f:
        f.write(users_dictionary(creds))
    return name
