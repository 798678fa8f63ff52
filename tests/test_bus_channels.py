"""The wire declared once: the channels table (fewhug.bus.channels) is what the key space, the Bus's type checks,
the recording's streams, the router's access rules and the docs' key map come from, and nothing else in the
source writes a key pattern."""

import ast
import re
from pathlib import Path

import pytest

from fewhug.bus import access, channels, codec, keys
from fewhug.bus.channels import CHANNELS, HOST_ROLES, channel
from fewhug.bus.keys import KeySpace

ROOT = Path(__file__).resolve().parent.parent
KEYS = KeySpace("r1")
#: a value for every segment name the table uses (an owner segment gets an id a host below owns)
SAMPLE = {"actor": "actor-0", "labeller": "lab-1", "question": "q1", "version": 3, "role": "learner", "id": "learner"}
HOSTS = access.parse_hosts(["labA:actor-0,actor-1"], ["labC:lab-1"])


def test_every_message_type_is_on_a_channel_or_said_to_be_off_the_wire():
    on_the_wire = {t for c in CHANNELS for t in (c.put, c.request, c.reply) if t is not None}
    assert set(codec.MESSAGES.values()) == on_the_wire | set(channels.NOT_ON_THE_WIRE)
    assert not on_the_wire & set(channels.NOT_ON_THE_WIRE)
    assert all(why.strip() for why in channels.NOT_ON_THE_WIRE.values())
    assert on_the_wire <= set(codec.MESSAGES.values()), "a channel carries a type the codec does not know"


def test_the_table_is_well_formed():
    assert len({c.name for c in CHANNELS}) == len(CHANNELS) and len({c.pattern for c in CHANNELS}) == len(CHANNELS)
    roles = set(channels.ROLES) | set(access.IDENTITIES)
    for c in CHANNELS:
        assert c.put or c.reply or c.token, c.name
        assert c.request is None or c.reply is not None, f"{c.name}: a request with no answer"
        assert bool(c.servers) == (c.reply is not None) and bool(c.publishers) == (c.put is not None or c.token), c
        assert set(c.publishers + c.subscribers + c.servers + c.queriers) <= roles, c.name
        assert set(c.segments) <= set(SAMPLE), f"{c.name}: add a sample value for its segments"
        # a channel whose keys hosts own binds its message's sender to the key, and the other way round
        assert bool(c.sender) == (c.owner is not None), c.name
        assert not c.reliable or c.put is not None, c.name


@pytest.mark.parametrize("c", CHANNELS, ids=lambda c: c.name)
def test_a_key_of_every_channel_maps_back_to_it(c):
    segments = {name: SAMPLE[name] for name in c.segments}
    key = KEYS.key(c.name, **segments)
    assert key == f"fewhug/r1/{c.pattern}".replace("<", "{").replace(">", "}").format(**segments)
    assert channels.channel_of(key.split("/")[2:]) == c
    assert all(KEYS.message_type(key, part) is getattr(c, part) for part in ("put", "request", "reply"))
    assert KEYS.stream(key) == (f"fewhug/r1/{c.stream}" if c.put else "fewhug/r1/other")
    assert KEYS.owner(key) == (segments[c.owner] if c.owner else None)
    # and a key expression of every one of them is one of its keys to Zenoh too (what the subscriptions use)
    every = KEYS.key(c.name)
    assert every.count("*") == len(c.segments)
    if c.segments:
        with pytest.raises(ValueError, match=c.segments[0]):
            KEYS.key(c.name, **{c.segments[0]: "no/slash" if c.segments[0] != "version" else "v"})


def test_the_named_key_builders_are_the_tables_keys():
    """KeySpace's named builders (what the code and the recordings have always used) build the table's keys."""
    built = {  # channel -> keys of one id or version, and the key expression of all of them
        "trajectories": ((KEYS.trajectory("a0"),), KEYS.all_trajectories),
        "policy": ((KEYS.policy,), None), "policy_latest": ((KEYS.policy_latest,), None),
        "selector_snapshots": ((KEYS.selector_snapshot(2),), KEYS.all_selector_snapshots),
        "selector_distance": ((KEYS.selector_distance(2),), KEYS.all_selector_distances),
        "breadcrumb": ((KEYS.breadcrumb,), None), "selector_versions": ((KEYS.selector_versions,), None),
        "label_requests": ((KEYS.label_request("q"),), KEYS.all_label_requests),
        "label_answers": ((KEYS.label_answer("lab-1"), KEYS.label_answer("gateway-8700")), KEYS.all_label_answers),
        "selector_control": ((KEYS.selector_control,), None), "actor_control": ((KEYS.actor_control,), None),
        "actor_state": ((KEYS.actor_state("a0"),), KEYS.all_actor_states),
        "learner_status": ((KEYS.learner_status,), None), "audit": ((KEYS.audit,), None),
        "alive": ((KEYS.alive("actor", "a0"), KEYS.alive_of_id("labeller", "l")[0]), None),
    }
    assert set(built) == {c.name for c in CHANNELS}
    for name, (one, every) in built.items():
        for key in one:
            assert channels.channel_of(key.split("/")[2:]) == channel(name), (name, key)
        assert every is None or every == KEYS.key(name), name
    assert KEYS.gateway_answers == "fewhug/r1/labels/answer/gateway-$*"
    assert KEYS.alive("actor", "a0", 9100) == "fewhug/r1/alive/actor/a0/9100"
    assert (KEYS.alive_of("gateway"), KEYS.all_alive) == ("fewhug/r1/alive/gateway/**", "fewhug/r1/alive/**")


def test_the_recording_streams_are_those_of_older_recordings():
    """A recording's channel per stream is the pattern without its segments: the names recordings have always
    had, so replay and the recorder's catch-up read older folders the same."""
    streams = {c.name: KEYS.stream(KEYS.key(c.name, **{s: SAMPLE[s] for s in c.segments})) for c in CHANNELS}
    assert {name: s.removeprefix("fewhug/r1/") for name, s in streams.items()} == {
        "trajectories": "traj", "policy": "policy", "policy_latest": "other", "selector_snapshots": "selector/snapshot",
        "breadcrumb": "other", "selector_distance": "other", "label_requests": "labels/request",
        "label_answers": "labels/answer", "selector_control": "control/selector", "selector_versions": "other",
        "actor_control": "control/actor", "actor_state": "other", "learner_status": "learner/status",
        "audit": "audit", "alive": "other"}
    # a version is a number: another segment there is no key of FewHug's
    assert KEYS.stream("fewhug/r1/selector/x/snapshot") == "fewhug/r1/other"
    assert KEYS.message_type("fewhug/r1/selector/x/distance", "reply") is None


def _grants(auth: access.Authority) -> dict[str, set[str]]:
    return {"publish": set(auth.publish), "reliable": set(auth.reliable), "serve": set(auth.serve),
            "alive": set(auth.alive)}


def test_every_channels_publishers_and_servers_are_in_the_access_rules_and_no_one_else_is():
    auths = access.authorities(KEYS)
    hosts = {h: access.host_authority(KEYS, host) for h, host in HOSTS.items()}
    expected: dict[str, dict[str, set[str]]] = {who: {k: set() for k in ("publish", "reliable", "serve", "alive")}
                                                for who in [*auths, *hosts]}
    for c in CHANNELS:
        if c.token:
            continue
        how = "reliable" if c.reliable else "publish"
        for column, grant in (("publishers", how), ("servers", "serve")):
            for role in getattr(c, column):
                if role in auths:  # a role's: every key, on a host-owned channel those of its own ids
                    own = {c.owner: f"{role}-$*"} if c.owner else {}
                    expected[role][grant].add(KEYS.pattern(c.name, **own))
                else:
                    assert role in HOST_ROLES, (c.name, role)
                    for h, host in HOSTS.items():
                        expected[h][grant] |= {KEYS.key(c.name, **{c.owner: i}) for i in host.ids(role)}
    for who in auths:
        expected[who]["alive"] = {KEYS.alive_of(who)} if who in channel("alive").publishers else set()
    for h, host in HOSTS.items():
        expected[h]["alive"] = {k for role in HOST_ROLES for i in host.ids(role) for k in KEYS.alive_of_id(role, i)}
    assert {who: _grants(a) for who, a in {**auths, **hosts}.items()} == expected
    # the facts the deployment docs state, spelled out
    assert _grants(auths["selector"])["publish"] == {"fewhug/r1/selector/*/snapshot", "fewhug/r1/labels/request/*"}
    assert _grants(auths["gateway"])["reliable"] == {"fewhug/r1/labels/answer/gateway-$*"}
    assert _grants(hosts["labA"])["reliable"] == {"fewhug/r1/traj/actor-0", "fewhug/r1/traj/actor-1"}
    assert _grants(hosts["labA"])["serve"] == {"fewhug/r1/control/actor/actor-0/state",
                                               "fewhug/r1/control/actor/actor-1/state"}
    assert not any(_grants(auths[who])[g] for who in ("recorder", "launcher", "observer") for g in
                   ("publish", "reliable", "serve"))


#: each role's node code, and the Node methods that name a channel, with the table's column each says the role is in
NODE_CODE = {"actor": ("actors/service.py",), "learner": ("learner/service.py",), "selector": ("selector/service.py",),
             "gateway": ("labeller_gateway/service.py", "labeller_gateway/app.py"),
             "labeller": ("labeller_gateway/bus_labeller.py",)}
USES = {"listen": "subscribers", "serve": "servers", "ask": "queriers", "ask_all": "queriers",
        "publish": "publishers", "reliable_publisher": "publishers"}


def _channels_used(path: Path) -> list[tuple[int, str, str]]:
    """(line, method, channel name) of every ``listen("name", ...)``-like call in a file."""
    return [(n.lineno, n.func.attr, n.args[0].value) for n in ast.walk(ast.parse(path.read_text()))
            if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr in USES and n.args
            and isinstance(n.args[0], ast.Constant) and isinstance(n.args[0].value, str)]


def test_the_nodes_use_their_channels_as_the_table_says():
    """A node that listens to, serves, asks or publishes on a channel is in that column of the table (so the
    access rules, derived from it, let it)."""
    wrong, used = [], 0
    for role, files in NODE_CODE.items():
        for name in files:
            for line, method, used_channel in _channels_used(ROOT / name):
                used += 1
                if role not in getattr(channel(used_channel), USES[method]):
                    wrong.append(f"{name}:{line}: the {role} {method}s {used_channel!r}, not in its {USES[method]}")
    assert used >= 20 and not wrong, wrong


MAP_LINE = re.compile(r"^\s*fewhug/<run>/\S+\s{2,}\S")


def test_the_docs_key_map_is_the_tables():
    """The keys module's docstring holds exactly ``channels.describe()``; a key map in the READMEs, if any,
    too."""
    assert channels.describe() in (keys.__doc__ or "")
    map_lines = [line for line in (keys.__doc__ or "").splitlines() if MAP_LINE.match(line)]
    assert "\n".join(map_lines) == channels.describe()
    for doc in ("README.md", "deploy/README.md"):
        lines = [line for line in (ROOT / doc).read_text().splitlines() if MAP_LINE.match(line)]
        if lines:
            assert [line.strip() for line in lines] == [line.strip() for line in channels.describe().splitlines()], doc


# -- nothing else writes a key pattern --------------------------------------------------------------
SOURCES = ("fewhug", "actors", "learner", "selector", "labeller_gateway", "envs", "bench", "deploy")


def _pattern_regexes() -> list[re.Pattern]:
    """What a key pattern of the table looks like in a string (an f-string's values read as ``X``): the pattern
    with any segment filled, and a recording stream's name; a one-word one only after a '/' (the word alone is
    a channel's or a metric's name)."""
    out = []
    for c in CHANNELS:
        for parts in {c.parts, tuple(p for p in c.parts if not p.startswith("<"))}:
            body = "/".join(r"[^/\s]+" if p.startswith("<") else re.escape(p) for p in parts)
            start = "/" if len(parts) == 1 else "(?:^|/)"
            out.append(re.compile(f"{start}{body}(?:/|$)"))
    return out


def _strings(tree: ast.AST):
    """(line, text) of every string in the code that is not a docstring; an f-string with its values as X."""
    docstrings = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)}
    in_fstrings = {id(v) for n in ast.walk(tree) if isinstance(n, ast.JoinedStr) for v in n.values}
    for n in ast.walk(tree):
        if isinstance(n, ast.JoinedStr):
            yield n.lineno, "".join(v.value if isinstance(v, ast.Constant) else "X" for v in n.values)
        elif isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in docstrings | in_fstrings:
            yield n.lineno, n.value


def _key_patterns_in(source: str) -> list[tuple[int, str]]:
    regexes = _pattern_regexes()
    return sorted((line, text) for line, text in _strings(ast.parse(source)) if any(r.search(text) for r in regexes))


def test_the_check_for_key_patterns_finds_them():
    bad = '''
prefix = "fewhug/r"
a = f"{prefix}/traj/{actor}"
b = f"{prefix}/labels/answer/{who}"
c = prefix + "/control/actor"
d = f"{prefix}/policy"
e = "fewhug/r/alive/actor/a0"
f = f"{prefix}/selector/{v}/snapshot"
g = "labels/request"
'''
    assert [line for line, _ in _key_patterns_in(bad)] == [3, 4, 5, 6, 7, 8, 9]
    fine = '''
"""A docstring may name traj/<actor> and labels/answer/<labeller>."""
x = ("policy", "audit", "trajectories", "learner/policy.py", "selector/breadcrumbs.py", "/api/status")
def f():
    """control/actor/<actor>/state"""
'''
    assert _key_patterns_in(fine) == []


def test_no_key_pattern_is_written_outside_the_channels_table():
    found = []
    for folder in SOURCES:
        for path in sorted((ROOT / folder).rglob("*.py")):
            if path == ROOT / "fewhug" / "bus" / "channels.py":
                continue
            found += [f"{path.relative_to(ROOT)}:{line}: {text!r}" for line, text in _key_patterns_in(path.read_text())]
    assert not found, "key patterns written outside fewhug/bus/channels.py (use KeySpace / Node.key):\n" + \
        "\n".join(found)


def test_the_readme_channels_table_is_the_tables():
    """The README's architecture section shows the channels as ``channels.markdown_table()`` writes them."""
    table = channels.markdown_table()
    assert table.count("\n") == len(channels.CHANNELS) + 1 and "| `traj/<actor>` | TrajectoryMsg | actor |" in table
    assert table in (ROOT / "README.md").read_text(), "regenerate: python -c 'from fewhug.bus import channels; " \
                                                      "print(channels.markdown_table())'"
