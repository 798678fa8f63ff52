"""The gateway's doors, at the HTTP level (in process, no bus): security headers on every response,
every string field of a request checked (422 with a reason, nothing stored), the admin API's refusals,
path traversal under /static, the admin token kept as a hash and rotated, and the audit of admin actions."""

import contextlib
import http.client
import re
import socket
import sqlite3
import threading
import urllib.parse

import numpy as np
import pytest
import uvicorn
from fastapi.testclient import TestClient
from helpers import RecordingLinks, wait_until

from fewhug.bus.codec import LabelRequest
from fewhug.config import GatewayConfig
from fewhug.labeller_gateway.app import SECURITY_HEADERS, create_app
from fewhug.labeller_gateway.intake import QuestionIntake
from fewhug.labeller_gateway.service import choose_admin_token
from fewhug.labeller_gateway.store import LabelStore, token_hash

GOAL = np.array([0.25, 0.25], np.float32)
TOKEN = "admin-secret"
ADMIN = {"Authorization": f"Bearer {TOKEN}"}
MARKUP = '<img src=x onerror="window.__pwned=1">'


@contextlib.contextmanager
def serve(app):
    """The app under uvicorn on a free loopback port, in a thread; yields its base URL."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(128)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        assert wait_until(lambda: server.started, 60), "uvicorn did not start"
        yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(timeout=15)
        sock.close()


@pytest.fixture()
def gw(tmp_path):
    class Gateway:
        pass

    g = Gateway()
    g.store = LabelStore(tmp_path / "labels.sqlite")
    g.store.add_invite("good-invite")
    g.intake = QuestionIntake(g.store, image_px=32)
    g.intake.add(LabelRequest("q0", "four_rooms", GOAL, np.array([0.1, 0.1], np.float32),
                              np.array([0.4, 0.1], np.float32), selector_version=0))
    g.links = RecordingLinks(versions={"versions": [0, 1], "active": 1, "pinned": False})
    g.rotated: list[str] = []
    g.app = create_app(GatewayConfig(rate_per_s=1000, rate_burst=1000), g.store, g.intake, TOKEN, "instructions",
                       links=g.links, on_admin_token=g.rotated.append)
    g.client = TestClient(g.app, raise_server_exceptions=False)
    yield g
    g.store.close()


def counts(store: LabelStore) -> dict:
    con = sqlite3.connect(store.path)
    try:
        return {t: con.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0]
                for t in ("annotators", "sessions", "answers", "invites", "audit")}
    finally:
        con.close()


def assert_secure(resp) -> None:
    for name, value in SECURITY_HEADERS.items():
        assert resp.headers.get(name) == value, f"{resp.request.method} {resp.request.url}: {name} missing"


def test_every_response_carries_the_security_headers(gw):
    c = gw.client
    session = c.post("/api/join", json={"invite": "good-invite", "params": {"annotator": "a"}}).json()["session"]
    user = {"Authorization": f"Bearer {session}"}
    responses = {
        "label page": c.get("/"), "admin page": c.get("/admin"), "script": c.get("/static/app.js"),
        "style": c.get("/static/admin.css"), "openapi": c.get("/openapi.json"),
        "join refused": c.post("/api/join", json={"invite": "nope", "params": {"annotator": "a"}}),
        "422": c.post("/api/join", json={}), "image": c.get("/api/questions/q0/a.jpg", headers=user),
        "admin 200": c.get("/admin/api/overview", headers=ADMIN), "admin 401": c.get("/admin/api/overview"),
        "export": c.get("/admin/api/export.csv", headers=ADMIN), "heatmap 404": c.get("/admin/api/heatmap.png",
                                                                                        headers=ADMIN),
        "404": c.get("/nothing-here"), "static 404": c.get("/static/nothing.js"),
        "405": c.delete("/api/join"), "preflight": c.options("/admin/api/actors", headers={
            "Origin": "https://evil.example", "Access-Control-Request-Method": "POST"}),
    }
    for name, resp in responses.items():
        assert_secure(resp)
    assert responses["admin page"].status_code == 200 and "<style" not in responses["admin page"].text
    assert "unsafe-inline" not in SECURITY_HEADERS["Content-Security-Policy"]
    assert responses["export"].headers["content-disposition"].startswith("attachment")

    def broken():
        raise RuntimeError("the bus fell over")

    gw.links.versions = broken  # a server error gets them too
    resp = c.get("/admin/api/overview", headers=ADMIN)
    assert resp.status_code == 500 and "fell over" not in resp.text
    assert_secure(resp)


def test_no_page_or_script_puts_data_into_markup():
    """What the browser test shows, at the source: no innerHTML, no inline script, style or handler."""
    from fewhug.labeller_gateway.app import STATIC

    for path in STATIC.iterdir():
        text = path.read_text()
        assert "innerHTML" not in text and "outerHTML" not in text and "insertAdjacentHTML" not in text, path
        if path.suffix == ".html":
            assert "<style" not in text and not re.search(r"<[^>]*\s(style|on[a-z]+)\s*=", text), path
            scripts = text.count("<script")
            assert scripts == text.count('<script src="/static/'), f"{path}: an inline script"


# (a name, a join body): each with markup, a wrong charset or a wrong length in one field
BAD_JOINS = {
    "markup in client_id": {"invite": "good-invite", "client_id": MARKUP},
    "MTurk preview with markup in client_id": {"invite": "good-invite", "client_id": MARKUP,
                                               "params": {"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE"}},
    "MTurk preview, an id too long": {"invite": "good-invite", "client_id": "c" * 60,
                                      "params": {"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE"}},
    "markup in PROLIFIC_PID": {"invite": "good-invite", "params": {"PROLIFIC_PID": MARKUP}},
    "markup in workerId": {"invite": "good-invite", "params": {"workerId": "W<b>1</b>"}},
    "markup in annotator": {"invite": "good-invite", "params": {"annotator": "x\"><svg onload=alert(1)>"}},
    "a path in annotator": {"invite": "good-invite", "params": {"annotator": "../etc"}},
    "markup in a parameter's name": {"invite": "good-invite", "params": {MARKUP: "1", "annotator": "a"}},
    "markup in a parameter's value": {"invite": "good-invite", "params": {"annotator": "a", "STUDY_ID": MARKUP}},
    "a newline in a parameter's value": {"invite": "good-invite", "params": {"annotator": "a", "x": "1\r\nSet-Cookie"}},
    "markup in the invite": {"invite": MARKUP, "params": {"annotator": "a"}},
    "an empty invite": {"invite": "", "params": {"annotator": "a"}},
    "a long prolific id": {"invite": "good-invite", "params": {"PROLIFIC_PID": "p" * 70}},
}


@pytest.mark.parametrize("name", list(BAD_JOINS))
def test_a_join_with_a_bad_string_is_refused_with_a_reason_and_stores_nothing(gw, name):
    before = counts(gw.store)
    resp = gw.client.post("/api/join", json=BAD_JOINS[name])
    assert resp.status_code == 422, resp.text
    assert resp.json()["detail"], "no reason given"
    assert counts(gw.store) == before


def test_crowd_links_that_are_fine_still_join(gw):
    c = gw.client
    for params, client_id, expected in [
        ({"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE", "hitId": "3X", "turkSubmitTo": "https://www.mturk.com"},
         "0f3c-uuid", "mturk-preview-0f3c-uuid"),
        ({"workerId": "A1B2", "assignmentId": "3K", "turkSubmitTo": "https://workersandbox.mturk.com"}, None,
         "mturk-A1B2"),
        ({"PROLIFIC_PID": "5f2a", "STUDY_ID": "60b1", "SESSION_ID": "x-1"}, None, "prolific-5f2a"),
    ]:
        resp = c.post("/api/join", json={"invite": "good-invite", "params": params, "client_id": client_id})
        assert resp.status_code == 200, resp.text
        assert resp.json()["annotator_id"] == expected


def test_other_string_fields_are_checked_too(gw):
    c = gw.client
    session = c.post("/api/join", json={"invite": "good-invite", "params": {"annotator": "al"}}).json()["session"]
    user = {"Authorization": f"Bearer {session}"}
    lease = gw.store.active_leases("user-al", 1)[0]
    ok = {"question_id": lease.question_id, "lease_id": lease.id, "answer": "left"}
    before = counts(gw.store)
    refused = {
        "markup Idempotency-Key": c.post("/api/answers", json=ok, headers={**user, "Idempotency-Key": MARKUP}),
        "markup question id": c.post("/api/answers", json={**ok, "question_id": MARKUP},
                                     headers={**user, "Idempotency-Key": "k1"}),
        "markup lease id": c.post("/api/answers", json={**ok, "lease_id": "l<b>"}, headers={**user,
                                                                                           "Idempotency-Key": "k2"}),
        "markup image path": c.get(f"/api/questions/{urllib.parse.quote(MARKUP, safe='')}/a.jpg", headers=user),
        "note with a newline": c.post("/admin/api/invites", json={"note": "a\nb"}, headers=ADMIN),
        "note too long": c.post("/admin/api/invites", json={"note": "n" * 201}, headers=ADMIN),
        "markup annotator in the path": c.post(f"/admin/api/annotators/{urllib.parse.quote(MARKUP, safe='')}/weight",
                                               json={"weight": 0}, headers=ADMIN),
        "markup gold question": c.post("/admin/api/gold", json={"question_id": MARKUP, "closer": "a"}, headers=ADMIN),
        "markup actor id": c.post("/admin/api/actors", json={"action": "pause", "actor_id": MARKUP}, headers=ADMIN),
    }
    for name, resp in refused.items():
        assert resp.status_code == 422, f"{name}: {resp.status_code} {resp.text}"
        assert resp.json()["detail"], name
    assert counts(gw.store) == before and gw.links.sent == []
    # free text stays data: a note with markup is stored and given back as it was, never interpreted
    assert c.post("/admin/api/invites", json={"note": MARKUP}, headers=ADMIN).status_code == 200
    invites = c.get("/admin/api/overview", headers=ADMIN).json()["invites"]
    assert invites[-1]["note"] == MARKUP


ADMIN_ENDPOINTS = [("GET", "/admin/api/overview", None), ("GET", "/admin/api/export.csv", None),
                   ("GET", "/admin/api/export.jsonl", None), ("GET", "/admin/api/heatmap.png", None),
                   ("POST", "/admin/api/selector", {"action": "rollback"}),
                   ("POST", "/admin/api/actors", {"action": "estop"}),
                   ("POST", "/admin/api/annotators/user-a/weight", {"weight": 0}),
                   ("POST", "/admin/api/gold", {"question_id": "q0", "closer": "a"}),
                   ("POST", "/admin/api/invites", {"note": "x"}), ("POST", "/admin/api/admin-token", {})]


@pytest.mark.parametrize("method,path,body", ADMIN_ENDPOINTS)
def test_the_admin_api_refuses_everyone_without_the_token(gw, method, path, body):
    c = gw.client
    session = c.post("/api/join", json={"invite": "good-invite", "params": {"annotator": "a"}}).json()["session"]
    before = counts(gw.store)
    json_body = {"json": body} if body is not None else {}
    attempts = {
        "no token": c.request(method, path, **json_body),
        "a wrong token": c.request(method, path, headers={"Authorization": "Bearer not-it"}, **json_body),
        "the token in the query string": c.request(method, f"{path}?token={TOKEN}", **json_body),
        "the token as Basic": c.request(method, path, headers={"Authorization": f"Basic {TOKEN}"}, **json_body),
        "the token as a cookie": c.request(method, path, headers={"Cookie": f"token={TOKEN}"}, **json_body),
        "an annotator session": c.request(method, path, headers={"Authorization": f"Bearer {session}"}, **json_body),
        "an annotator's cookie": c.request(method, path, headers={"Cookie": f"fewhug_session={session}"}, **json_body),
    }
    if method == "POST":  # what a cross-site form or a no-preflight fetch can send: no Authorization header
        attempts["a form post"] = c.post(path, data={"token": TOKEN, **(body or {})})
        attempts["a text/plain post"] = c.post(path, content=b'{"action": "estop"}',
                                               headers={"Content-Type": "text/plain"})
    for name, resp in attempts.items():
        assert resp.status_code == 401, f"{name}: {resp.status_code}"
    assert counts(gw.store) == before and gw.links.sent == [] and gw.links.audited == [] and gw.rotated == []
    # a preflight from another origin is not let through (CORS is closed): no allow-origin for it
    pre = c.options(path, headers={"Origin": "https://evil.example", "Access-Control-Request-Method": method,
                                   "Access-Control-Request-Headers": "authorization,content-type"})
    assert "access-control-allow-origin" not in pre.headers


def test_guessing_the_admin_token_is_slowed_down_per_address(gw):
    """Wrong admin tokens count against the client's address (as wrong sessions do): past the burst, 429."""
    app = create_app(GatewayConfig(rate_per_s=0.1, rate_burst=2), gw.store, gw.intake, TOKEN, "i", links=gw.links)
    c = TestClient(app)
    codes = [c.get("/admin/api/overview", headers={"Authorization": f"Bearer guess-{i}"}).status_code
             for i in range(60)]  # the burst is 20 and refills at 1/s: 60 can never all be 401
    assert codes[0] == 401 and 429 in codes and set(codes) == {401, 429}


def test_a_preflight_from_an_origin_not_named_is_refused_when_cors_is_open(gw):
    app = create_app(GatewayConfig(cors_origins=("https://lab.example",)), gw.store, gw.intake, None, "i")
    c = TestClient(app)
    evil = c.options("/admin/api/actors", headers={"Origin": "https://evil.example",
                                                   "Access-Control-Request-Method": "POST"})
    assert evil.status_code == 400 and "access-control-allow-origin" not in evil.headers
    assert_secure(evil)


TRAVERSALS = ["/static/../app.py", "/static/..%2fapp.py", "/static/%2e%2e/app.py", "/static/%2e%2e%2fapp.py",
              "/static/..%5capp.py", "/static/....//app.py", "/static/%252e%252e%252fapp.py", "/static//etc/passwd",
              "/static/..;/app.py", "/static/%c0%ae%c0%ae/app.py", "/static/../../labeller_gateway/store.py",
              "/static/.%2e/store.py", "/static/%2e%2e%2f%2e%2e%2fpyproject.toml"]


def test_no_path_under_static_reaches_outside_it(gw):
    """Sent as raw request lines to a real server (an HTTP client library would tidy the dots away)."""
    with serve(gw.app) as base:
        port = int(base.rsplit(":", 1)[1])
        for path in TRAVERSALS:
            con = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
            try:
                con.request("GET", path)
                resp = con.getresponse()
                body = resp.read().decode(errors="replace")
            finally:
                con.close()
            assert resp.status in (400, 404), f"{path}: {resp.status}"
            assert "def " not in body and "root:" not in body and "[project]" not in body, path
            assert resp.getheader("Content-Security-Policy") == SECURITY_HEADERS["Content-Security-Policy"], path
        con = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        con.request("GET", "/static/app.js")  # and the files under it are served
        assert con.getresponse().status == 200
        con.close()


def test_the_store_keeps_a_hash_of_the_admin_token_and_a_rotation_counts_at_once(gw, tmp_path):
    c = gw.client
    raw = sqlite3.connect(gw.store.path)
    assert raw.execute("SELECT value FROM meta WHERE key='admin_token_sha256'").fetchone()[0] == token_hash(TOKEN)
    assert raw.execute("SELECT COUNT(*) FROM meta WHERE value LIKE ?", (f"%{TOKEN}%",)).fetchone()[0] == 0
    assert c.get("/admin/api/overview", headers=ADMIN).status_code == 200
    # another process (fewhug gateway rotate-admin-token) changes the database: the next request knows
    other = LabelStore(gw.store.path)
    new = other.rotate_admin_token()
    other.close()
    assert c.get("/admin/api/overview", headers=ADMIN).status_code == 401
    assert c.get("/admin/api/overview", headers={"Authorization": f"Bearer {new}"}).status_code == 200
    # the admin page's own rotation: the token it came with stops working, the new one is handed on
    resp = c.post("/admin/api/admin-token", headers={"Authorization": f"Bearer {new}"})
    assert resp.status_code == 200
    newer = resp.json()["admin_url"].split("#token=")[1]
    assert gw.rotated == [newer] and newer != new
    assert c.get("/admin/api/overview", headers={"Authorization": f"Bearer {new}"}).status_code == 401
    overview = c.get("/admin/api/overview", headers={"Authorization": f"Bearer {newer}"}).json()
    assert overview["audit"][0]["action"] == "rotate_admin_token"
    assert overview["audit"][0]["operator"] == "admin@testclient"
    assert newer not in resp.text.split("#token=")[0]  # (the token only in the URL's fragment)
    assert raw.execute("SELECT COUNT(*) FROM meta WHERE value LIKE ?", (f"%{newer}%",)).fetchone()[0] == 0
    raw.close()


def test_which_admin_token_a_start_accepts(tmp_path):
    """A configured one wins; a restart reuses the one in gateway.json if it matches the stored hash;
    otherwise a new one (also in place of a token an older database kept in clear, which is erased)."""
    import json

    store = LabelStore(tmp_path / "labels.sqlite")
    gateway_json = tmp_path / "gateway.json"
    with store.lock:  # what a gateway from before issue 38 left in its meta table
        store.db.execute("INSERT OR REPLACE INTO meta VALUES ('admin_token', 'from-before')")
    gateway_json.write_text(json.dumps({"url": "http://h", "admin_url": "http://h/admin#token=from-before"}))
    first = choose_admin_token(store, None, gateway_json)
    assert first != "from-before" and len(first) >= 24 and store.is_admin_token(first)
    assert not store.is_admin_token("from-before")
    assert store.db.execute("SELECT COUNT(*) FROM meta WHERE value='from-before'").fetchone()[0] == 0
    gateway_json.write_text(json.dumps({"url": "http://h", "admin_url": f"http://h/admin#token={first}"}))
    assert choose_admin_token(store, None, gateway_json) == first  # a restart: the same token
    gateway_json.write_text(json.dumps({"url": "http://h", "admin_url": "http://h/admin#token=forged"}))
    fresh = choose_admin_token(store, None, gateway_json)  # not the stored one: a new token, not the forged one
    assert fresh not in ("forged", first) and store.is_admin_token(fresh) and not store.is_admin_token(first)
    assert choose_admin_token(store, "configured", gateway_json) == "configured"
    assert store.is_admin_token("configured") and not store.is_admin_token(fresh)
    store.close()


def test_every_admin_action_is_audited_and_an_estop_is_reported_with_who_and_when(gw):
    c = gw.client
    session = c.post("/api/join", json={"invite": "good-invite", "params": {"annotator": "bo"}}).json()["session"]
    lease = gw.store.active_leases("user-bo", 1)[0]
    c.post("/api/answers", json={"question_id": lease.question_id, "lease_id": lease.id, "answer": "left"},
           headers={"Authorization": f"Bearer {session}", "Idempotency-Key": "k"})
    actions = [("/admin/api/selector", {"action": "promote", "version": 1}, "promote", "v1"),
               ("/admin/api/selector", {"action": "pin", "version": 0}, "pin", "v0"),
               ("/admin/api/selector", {"action": "rollback"}, "rollback", ""),
               ("/admin/api/selector", {"action": "latest"}, "latest", ""),
               ("/admin/api/annotators/user-bo/weight", {"weight": 0}, "weight", "user-bo=0"),
               ("/admin/api/actors", {"action": "pause"}, "pause", "*"),
               ("/admin/api/actors", {"action": "resume", "actor_id": "actor-1"}, "resume", "actor-1"),
               ("/admin/api/actors", {"action": "estop"}, "estop", "*"),
               ("/admin/api/actors", {"action": "clear"}, "clear", "*"),
               ("/admin/api/actors", {"action": "reset_done", "actor_id": "actor-0"}, "reset_done", "actor-0"),
               ("/admin/api/actors", {"action": "estop"}, "estop", "*"),
               ("/admin/api/invites", {"note": "lab B"}, "invite", "lab B"),
               ("/admin/api/gold", {"question_id": "q0", "closer": "a"}, "gold", "q0=a")]
    for path, body, _, _ in actions:
        assert c.post(path, json=body, headers=ADMIN).status_code == 200, path
    expected = [(action, "admin@testclient", target) for _, _, action, target in actions]
    assert gw.links.audited == expected  # told to the bus, in order
    # refused requests are not actions: nothing audited for them
    assert c.post("/admin/api/selector", json={"action": "pin"}, headers=ADMIN).status_code == 422
    assert c.post("/admin/api/annotators/nobody/weight", json={"weight": 1}, headers=ADMIN).status_code == 404
    gw.links.actor_states = [{"actor_id": "actor-0", "state": "estopped", "control_hz": 0.0, "target_hz": 20.0,
                              "late_steps": 0},
                             {"actor_id": "actor-1", "state": "running", "control_hz": 20.0, "target_hz": 20.0,
                              "late_steps": 0}]
    overview = c.get("/admin/api/overview", headers=ADMIN).json()
    stored = [(e["action"], e["operator"], e["target"]) for e in overview["audit"]]
    assert stored == expected[::-1]  # newest first
    assert all(e["at"] > 1.7e9 for e in overview["audit"])
    last_estop = next(e for e in overview["audit"] if e["action"] == "estop")  # newest first
    assert overview["estop"] == {"latched": True, "actors": ["actor-0"], "by": "admin@testclient",
                                 "at": last_estop["at"]}
    gw.links.actor_states = gw.links.actor_states[1:]  # cleared: no actor answers estopped
    assert c.get("/admin/api/overview", headers=ADMIN).json()["estop"]["latched"] is False
    # the history is the last 50
    for i in range(60):
        gw.store.add_audit("pause", f"op{i}@host", "*")
    audit = c.get("/admin/api/overview", headers=ADMIN).json()["audit"]
    assert len(audit) == 50 and audit[0]["operator"] == "op59@host"
