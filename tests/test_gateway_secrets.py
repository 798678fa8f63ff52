"""A real ``fewhug gateway`` process on a real router: every file in OUT that holds a secret is 0600 (also
when an older gateway left it 0644), the database holds no admin token, ``fewhug gateway
rotate-admin-token`` locks the old token out of the running gateway at once, a restart keeps the
current token, and admin actions and the operator CLI's audit entries meet in the admin page's history."""

import json
import os
import sqlite3
import stat
import subprocess
import sys
import time

import httpx
from helpers import free_endpoint, stop_process, subscribed, wait_until

from fewhug.bus.codec import AuditEntry
from fewhug.bus.session import bus_from_config
from fewhug.cli import parse_train_args

SECRET_FILES = ("gateway.json", "labels.sqlite", "labels.sqlite-wal", "labels.sqlite-shm", "labels.sqlite-journal")


def mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def start_gateway(out, flags, log):
    """A gateway process (umask 022, as a login shell has) and its gateway.json, once this process wrote it."""
    proc = subprocess.Popen([sys.executable, "-m", "fewhug.cli", "gateway", *flags, "--gateway.port", "0"],
                            stdout=open(log, "a"), stderr=subprocess.STDOUT, umask=0o022)

    def written() -> bool:
        try:
            return json.loads((out / "gateway.json").read_text())["pid"] == proc.pid
        except (OSError, ValueError, KeyError):
            return False

    assert wait_until(written, 120), log.read_text()[-3000:]
    return proc, json.loads((out / "gateway.json").read_text())


def token_of(info: dict) -> str:
    return info["admin_url"].split("#token=")[1]


def overview(info: dict, token: str) -> httpx.Response:
    return httpx.get(f"{info['url']}/admin/api/overview", headers={"Authorization": f"Bearer {token}"}, timeout=30)


def test_secret_files_are_0600_and_the_admin_token_rotates_at_once(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    log = tmp_path / "gateway.log"
    # what a gateway from before issue 38 left: a database (still open, with its -wal and -shm) and a
    # gateway.json, all 0644, the database with an admin token in clear
    old = sqlite3.connect(out / "labels.sqlite")
    old.execute("PRAGMA journal_mode=WAL")
    old.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
    old.execute("INSERT INTO meta VALUES ('admin_token', 'the-old-plaintext-token')")
    old.commit()
    (out / "gateway.json").write_text(json.dumps({"url": "http://127.0.0.1:1", "admin_url": "x/admin#token=stale"}))
    for name in SECRET_FILES:
        if (out / name).exists():
            os.chmod(out / name, 0o644)
    assert {"labels.sqlite-wal", "labels.sqlite-shm"} <= {p.name for p in out.iterdir()}

    endpoint = free_endpoint()
    flags = ["--bus.connect", endpoint, "--bus.run-id", "secrets", "--out", str(out)]
    cfg = parse_train_args(flags)
    router = bus_from_config(cfg.bus, mode="router", listen=endpoint)
    client = bus_from_config(cfg.bus)
    gateway = None
    try:
        gateway, info = start_gateway(out, flags, log)
        old.close()
        token = token_of(info)
        # the old token sat in a file anyone could read: it is replaced, and erased from the database
        assert token not in ("the-old-plaintext-token", "stale")
        assert overview(info, token).status_code == 200
        assert overview(info, "the-old-plaintext-token").status_code == 401
        present = [name for name in SECRET_FILES if (out / name).exists()]
        assert {"gateway.json", "labels.sqlite", "labels.sqlite-wal", "labels.sqlite-shm"} <= set(present)
        assert {name: oct(mode(out / name)) for name in present} == {name: "0o600" for name in present}
        # the token is in gateway.json only: not in the database (nor its WAL), nor anywhere else in OUT
        holding = {p.name for p in out.rglob("*") if p.is_file() and token.encode() in p.read_bytes()}
        assert holding == {"gateway.json"}, holding
        assert not any(b"the-old-plaintext-token" in p.read_bytes() for p in out.rglob("*") if p.is_file())

        heard: list[AuditEntry] = []  # what the gateway puts on the run's audit key
        client.subscribe(client.keys.audit, lambda k, m: heard.append(m) if isinstance(m, AuditEntry) else None)
        assert subscribed(client, client.keys.audit)

        # rotation from another process while the gateway runs: the old token is refused from the next request
        rotated = subprocess.run([sys.executable, "-m", "fewhug.cli", "gateway", "rotate-admin-token", "--out",
                                  str(out)], capture_output=True, text=True, timeout=120)
        assert rotated.returncode == 0, rotated.stderr
        new_url = rotated.stdout.strip().rsplit(" ", 1)[1]
        new = new_url.split("#token=")[1]
        assert overview(info, token).status_code == 401
        assert overview(info, new).status_code == 200
        assert json.loads((out / "gateway.json").read_text())["admin_url"] == new_url
        assert mode(out / "gateway.json") == 0o600
        assert not any(new.encode() in (out / name).read_bytes() for name in present if name != "gateway.json")

        # the rotation (by a process with no bus) reaches the bus, and so the recording, through the gateway
        assert wait_until(lambda: any(e.action == "rotate_admin_token" for e in heard), 60)
        (rotation,) = [e for e in heard if e.action == "rotate_admin_token"]
        assert "@" in rotation.operator and rotation.sender.startswith("gateway-auto@")

        # audit: the operator CLI's entries come in over the bus; the admin page's go out on it, stored once
        client.publish(client.keys.audit, AuditEntry("pin", "alice@lab-a", time.time(), "v2",
                                                     sender="operator@0123abcd"), block=True)
        assert wait_until(lambda: any(e["operator"] == "alice@lab-a" for e in overview(info, new).json()["audit"]),
                          60)
        resp = httpx.post(f"{info['url']}/admin/api/actors", json={"action": "estop"},
                          headers={"Authorization": f"Bearer {new}"}, timeout=30)
        assert resp.status_code == 200, resp.text
        assert wait_until(lambda: any(e.action == "estop" for e in heard), 60)
        published = next(e for e in heard if e.action == "estop")
        assert (published.operator, published.target) == ("admin@127.0.0.1", "*")
        assert published.sender.startswith("gateway-auto@")
        history = overview(info, new).json()["audit"]
        assert [(e["action"], e["operator"], e["target"]) for e in history[:3]] == [
            ("estop", "admin@127.0.0.1", "*"), ("pin", "alice@lab-a", "v2"),
            ("rotate_admin_token", history[2]["operator"], "")]
        assert sum(e["action"] == "estop" for e in history) == 1  # its own echo is not stored again
        assert history[1]["sender"] == "operator@0123abcd" and history[0]["sender"] == ""

        # a restart accepts the current token (read back from gateway.json: the database has only its hash)
        stop_process(gateway)
        gateway, info = start_gateway(out, flags, log)
        assert token_of(info) == new
        assert overview(info, new).status_code == 200 and overview(info, token).status_code == 401
        assert all(mode(out / name) == 0o600 for name in SECRET_FILES if (out / name).exists())
    finally:
        stop_process(gateway)
        client.close()
        router.close()


def test_rotating_without_a_database_says_so(tmp_path):
    result = subprocess.run([sys.executable, "-m", "fewhug.cli", "gateway", "rotate-admin-token", "--out",
                             str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 1 and "no gateway database" in result.stderr
    assert not (tmp_path / "labels.sqlite").exists()
