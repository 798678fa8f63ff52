"""The label gateway's HTTP API in process (no bus): joining, leases, answers, bad input, operators."""

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from helpers import RecordingLinks

from fewhug.bus.codec import LabelRequest
from fewhug.config import GatewayConfig
from fewhug.labeller_gateway.app import create_app
from fewhug.labeller_gateway.intake import QuestionIntake
from fewhug.labeller_gateway.quality import closer_state
from fewhug.labeller_gateway.store import LabelStore, completion_code

GOAL = np.array([0.25, 0.25], np.float32)  # four rooms' goal
ADMIN = {"Authorization": "Bearer admin-secret"}


class Clock:
    def __init__(self):
        self.t = 1_000_000.0

    def __call__(self):
        return self.t


@pytest.fixture()
def gw(tmp_path):
    """A store on a fake clock with 5 questions, its app and a client; ``gw.join(name)`` gives headers."""

    class Gateway:
        pass

    g = Gateway()
    g.clock = Clock()
    g.path = tmp_path / "labels.sqlite"
    g.store = LabelStore(g.path, question_timeout_s=30, lease_grace_s=10, clock=g.clock)
    g.store.add_invite("good-invite")
    g.cfg = GatewayConfig(batch_size=3, rate_per_s=1000, rate_burst=1000,
                          completion_url="https://example.org/done?cc={code}")
    g.intake = QuestionIntake(g.store, image_px=64)
    for i in range(5):
        g.intake.add(LabelRequest(f"q{i}", "four_rooms", GOAL, np.array([0.1 * i, 0.1], np.float32),
                                  np.array([0.5, 0.1 * i], np.float32), selector_version=0))
        g.clock.t += 1  # newer questions are served first
    g.app = create_app(g.cfg, g.store, g.intake, "admin-secret", "instructions", code_secret="s3cret")
    g.client = TestClient(g.app)

    def join(name, **params):
        r = g.client.post("/api/join", json={"invite": "good-invite", "params": {"annotator": name, **params}})
        assert r.status_code == 200, r.text
        return {"Authorization": f"Bearer {r.json()['session']}"}

    g.join = join
    yield g
    g.store.close()


def post_answer(gw, headers, lease, answer="left", key="k1", latency=420.0):
    body = {"question_id": lease.question_id, "lease_id": lease.id, "answer": answer, "client_latency_ms": latency}
    return gw.client.post("/api/answers", json=body, headers={**headers, "Idempotency-Key": key})


def n_answers(gw) -> int:
    return len(gw.store.rows())


def test_join_maps_crowd_parameters_and_refuses_bad_invites(gw):
    c = gw.client
    assert c.post("/api/join", json={"invite": "nope", "params": {"annotator": "a"}}).status_code == 401
    r = c.post("/api/join", json={"invite": "good-invite", "params": {"PROLIFIC_PID": "p123", "STUDY_ID": "s",
                                                                      "SESSION_ID": "x"}})
    assert r.status_code == 200 and r.json()["annotator_id"] == "prolific-p123" and not r.json()["preview"]
    r = c.post("/api/join", json={"invite": "good-invite", "params": {"workerId": "W9", "assignmentId": "A1"}})
    assert r.json()["annotator_id"] == "mturk-W9"
    r = c.post("/api/join", json={"invite": "good-invite", "params": {"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE"},
                                  "client_id": "c1"})
    assert r.json()["preview"] is True
    preview = {"Authorization": f"Bearer {r.json()['session']}"}
    lease = gw.store.active_leases("user-x", 1)[0]
    assert post_answer(gw, preview, lease).status_code == 403  # a preview never answers
    assert c.get("/api/events", headers=preview).status_code == 403
    r = c.post("/api/join", json={"invite": "good-invite", "client_id": "abc-1"})
    assert r.json()["annotator_id"] == "anon-abc-1"
    assert c.post("/api/join", json={"invite": "good-invite"}).status_code == 422  # no id at all
    assert c.post("/api/join", json={"invite": "good-invite", "params": {"annotator": "a/b"}}).status_code == 422


def test_every_annotator_endpoint_needs_a_session_and_admin_needs_the_admin_token(gw):
    c = gw.client
    body = {"question_id": "q0", "lease_id": "x", "answer": "left"}
    assert c.post("/api/answers", json=body, headers={"Idempotency-Key": "k"}).status_code == 401
    assert c.post("/api/answers", json=body, headers={"Idempotency-Key": "k", "Authorization": "Bearer bad"}
                  ).status_code == 401
    assert c.get("/api/events").status_code == 401
    assert c.get("/api/questions/q0/a.jpg").status_code == 401
    user = gw.join("alice")
    assert c.get("/admin/api/overview").status_code == 401
    assert c.get("/admin/api/overview", headers=user).status_code == 401  # a session is not an admin token
    assert c.get("/admin/api/overview", headers=ADMIN).status_code == 200
    assert n_answers(gw) == 0


def test_answers_are_durable_before_the_reply(gw):
    """WAL with synchronous=FULL (2): a committed answer survives power loss; and the reply comes
    after the commit, so a second connection sees the row as soon as the 2xx is back."""
    assert gw.store.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert gw.store.db.execute("PRAGMA synchronous").fetchone()[0] == 2
    alice = gw.join("alice")
    lease = gw.store.active_leases("user-alice", 1)[0]
    assert post_answer(gw, alice, lease).status_code == 200
    import sqlite3

    other = sqlite3.connect(gw.path)
    assert other.execute("SELECT COUNT(*) FROM answers").fetchone()[0] == 1
    other.close()


def test_an_answer_is_stored_once_and_a_retry_returns_the_first_result(gw):
    user = gw.join("alice")
    current, prefetched = gw.store.active_leases("user-alice", 2)
    assert current.question_id == "q4" and prefetched.question_id == "q3"  # newest first
    first = post_answer(gw, user, current)
    assert first.status_code == 200 and first.json()["stored"] and not first.json()["replayed"]
    again = post_answer(gw, user, current)
    assert again.status_code == 200 and again.json()["replayed"]
    assert again.json()["answer_id"] == first.json()["answer_id"]
    other_body = post_answer(gw, user, current, answer="right")  # same key, different body
    assert other_body.status_code == 422 and "Idempotency-Key" in other_body.json()["detail"]
    second = post_answer(gw, user, current, answer="right", key="k2")  # a second answer to the same question
    assert second.status_code == 409
    rows = gw.store.rows()
    assert len(rows) == 1
    row = rows[0]
    assert row["answer"] == "left" and row["annotator_id"] == "user-alice" and row["client_latency_ms"] == 420.0
    assert row["left_is_a"] == current.left_is_a and row["goal"] == pytest.approx(GOAL.tolist())
    shown_left = row["state_a"] if row["left_is_a"] else row["state_b"]
    assert shown_left == pytest.approx(current.left_state.tolist())
    assert row["served_at"] <= row["received_at"] and not row["late"]


def test_bad_answers_get_a_4xx_with_a_reason_and_store_nothing(gw):
    user, bob = gw.join("alice"), gw.join("bob")
    lease = gw.store.active_leases("user-alice", 1)[0]
    c = gw.client

    def send(body, headers=user, key="k"):
        return c.post("/api/answers", json=body, headers={**headers, "Idempotency-Key": key})

    ok = {"question_id": lease.question_id, "lease_id": lease.id, "answer": "left"}
    cases = {
        "unknown question": (send({**ok, "question_id": "nope"}), 404),
        "unknown lease": (send({**ok, "lease_id": "nope"}), 404),
        "someone else's lease": (send(ok, headers=bob), 403),
        "answer outside the set": (send({**ok, "answer": "maybe"}), 422),
        "missing field": (send({"question_id": lease.question_id}), 422),
        "negative latency": (send({**ok, "client_latency_ms": -5}), 422),
        "no Idempotency-Key": (c.post("/api/answers", json=ok, headers=user), 422),
        "malformed JSON": (c.post("/api/answers", content=b'{"question_id": ',
                                  headers={**user, "Idempotency-Key": "k", "Content-Type": "application/json"}), 422),
        "oversize body": (c.post("/api/answers", content=b'{"a": "' + b"x" * 20_000 + b'"}',
                                 headers={**user, "Idempotency-Key": "k", "Content-Type": "application/json"}), 413),
    }
    for name, (resp, status) in cases.items():
        assert resp.status_code == status, f"{name}: {resp.status_code} {resp.text}"
        assert resp.text, f"{name}: no reason given"
    assert n_answers(gw) == 0
    assert send(ok).status_code == 200  # and the right answer still goes through afterwards


def test_leases_expire_back_to_the_queue_and_late_answers_are_flagged(gw):
    alice = gw.join("alice")
    gw.join("bob")
    a1, a2 = gw.store.active_leases("user-alice", 2)
    b_before = {lease.question_id for lease in gw.store.active_leases("user-bob", 2)}
    assert not b_before & {a1.question_id, a2.question_id}  # one annotator per question at a time
    gw.clock.t += 35  # past the 30 s countdown, inside the 10 s grace
    late = post_answer(gw, alice, a1, key="late")
    assert late.status_code == 200 and late.json()["late"] is True
    gw.clock.t += 40  # a2's lease (60 s + grace as the prefetched one) is now gone too
    expired = post_answer(gw, alice, a2, key="expired")
    assert expired.status_code == 410 and "expired" in expired.json()["detail"]
    # the expired question is back in the queue: bob can get it, alice never again
    gw.clock.t += 100  # bob's own leases expire as well, so he takes fresh ones
    bob_now = {lease.question_id for lease in gw.store.active_leases("user-bob", 5)}
    assert a2.question_id in bob_now and a1.question_id not in bob_now
    alice_now = {lease.question_id for lease in gw.store.active_leases("user-alice", 5)}
    assert a2.question_id not in alice_now
    rows = gw.store.rows()
    assert [r["late"] for r in rows] == [True]


def test_a_timeout_is_stored_sends_the_question_to_someone_else_and_is_not_a_label(gw):
    alice = gw.join("alice")
    gw.join("bob")
    lease = gw.store.active_leases("user-alice", 1)[0]
    assert post_answer(gw, alice, lease, answer="timeout").status_code == 200
    assert lease.question_id in {x.question_id for x in gw.store.active_leases("user-bob", 5)}
    assert gw.store.unsent() == []  # the outbox only carries labels
    assert gw.store.counts()["timeouts"] == 1


def test_outbox_is_in_order_and_resends_after_a_restart(gw):
    alice = gw.join("alice")
    ids = []
    for i in range(3):
        lease = gw.store.active_leases("user-alice", 1)[0]
        ids.append(post_answer(gw, alice, lease, answer=["left", "right", "dont_know"][i], key=f"k{i}").json()
                   ["answer_id"])
    pending = gw.store.unsent()
    assert [r["id"] for r in pending] == ids and [r["answer"] for r in pending] == ["left", "right", "dont_know"]
    gw.store.mark_sent(ids[:1])
    gw.store.close()
    reopened = LabelStore(gw.path, clock=gw.clock)  # a restart: what was not marked sent goes out again
    assert [r["id"] for r in reopened.unsent()] == ids[1:]
    reopened.close()
    gw.store = LabelStore(gw.path, clock=gw.clock)


def test_batches_end_with_a_stable_completion_code(gw):
    alice = gw.join("alice")
    replies = []
    for i in range(3):
        lease = gw.store.active_leases("user-alice", 1)[0]
        replies.append(post_answer(gw, alice, lease, key=f"k{i}").json())
    assert [r["batch_done"] for r in replies] == [False, False, True]
    code = replies[-1]["completion_code"]
    assert code == completion_code("s3cret", "user-alice", 1) and len(code) == 10
    assert replies[-1]["completion_url"] == f"https://example.org/done?cc={code}"


def test_rate_limit_and_closed_cors(gw, tmp_path):
    cfg = GatewayConfig(rate_per_s=0.001, rate_burst=3)
    app = create_app(cfg, gw.store, gw.intake, "admin-secret", "i")
    c = TestClient(app)
    session = c.post("/api/join", json={"invite": "good-invite", "params": {"annotator": "eve"}}).json()["session"]
    headers = {"Authorization": f"Bearer {session}"}
    statuses = [c.get("/api/questions/q0/a.jpg", headers=headers).status_code for _ in range(5)]
    assert statuses[:3] == [200, 200, 200] and statuses[3:] == [429, 429]
    # CORS: closed by default (no allow-origin header), open only for the configured origins
    origin = {"Origin": "https://evil.example"}
    assert "access-control-allow-origin" not in gw.client.get("/api/questions/q0/a.jpg", headers=origin).headers
    open_cfg = GatewayConfig(cors_origins=("https://lab.example",))
    open_app = TestClient(create_app(open_cfg, gw.store, gw.intake, "a", "i"))
    r = open_app.options("/api/answers", headers={"Origin": "https://lab.example", "Access-Control-Request-Method":
                                                  "POST"})
    assert r.headers.get("access-control-allow-origin") == "https://lab.example"


def test_questions_are_pushed_on_the_event_stream_with_their_images(gw):
    alice = gw.join("alice")
    with gw.client.stream("GET", "/api/events", headers=alice) as stream:
        assert stream.headers["content-type"].startswith("text/event-stream")
        for line in stream.iter_lines():
            if line.startswith("data:"):
                event = json.loads(line[5:])
                break
    leases = event["leases"]
    assert [x["question_id"] for x in leases] == ["q4", "q3"]  # the current one and one prefetched
    for lease in leases:
        left = gw.client.get(lease["left_image"], headers=alice)
        right = gw.client.get(lease["right_image"], headers=alice)
        assert left.headers["content-type"] == "image/jpeg" and left.content[:2] == b"\xff\xd8"
        assert left.content != right.content  # two states, two pictures
        assert "immutable" in left.headers["cache-control"]
    assert gw.client.get("/api/questions/nope/a.jpg", headers=alice).status_code == 404
    assert gw.client.get("/api/questions/q1/c.jpg", headers=alice).status_code == 422


def test_gold_questions_and_quality_stats(gw, tmp_path):
    store = LabelStore(tmp_path / "gold.sqlite", clock=gw.clock)
    store.add_invite("inv")
    intake = QuestionIntake(store, image_px=32, gold_fraction=1.0)
    far, near = np.array([0.4, -0.4], np.float32), np.array([0.3, 0.3], np.float32)
    intake.add(LabelRequest("q", "four_rooms", GOAL, far, near, selector_version=0))
    task = intake.task("four_rooms", {})
    app = create_app(GatewayConfig(rate_burst=1000), store, intake, "admin-secret", "i", oracle=task.oracle_distance)
    c = TestClient(app)
    session = c.post("/api/join", json={"invite": "inv", "params": {"annotator": "gus"}}).json()["session"]
    headers = {"Authorization": f"Bearer {session}"}
    for i, lease in enumerate(store.active_leases("user-gus", 2)):
        correct = "left" if closer_state("left", lease.left_is_a) == "b" else "right"  # b (near) is closer
        body = {"question_id": lease.question_id, "lease_id": lease.id, "answer": correct}
        assert c.post("/api/answers", json=body, headers={**headers, "Idempotency-Key": str(i)}).status_code == 200
    stats = c.get("/admin/api/overview", headers=ADMIN).json()["annotators"][0]
    assert stats["answers"] == 2 and stats["gold_answered"] == 1 and stats["gold_accuracy"] == 1.0
    assert stats["oracle_agreement"] == 1.0
    assert [r["question_id"] for r in store.unsent()] == ["q"]  # gold answers are not selector labels
    assert c.post("/admin/api/gold", json={"question_id": "q", "closer": "a"}, headers=ADMIN).status_code == 200
    assert c.get("/admin/api/overview", headers=ADMIN).json()["annotators"][0]["gold_accuracy"] == 0.5
    assert c.post("/admin/api/gold", json={"question_id": "zz", "closer": "a"}, headers=ADMIN).status_code == 404
    store.close()


def test_admin_exports_weights_and_invites(gw):
    alice = gw.join("alice")
    lease = gw.store.active_leases("user-alice", 1)[0]
    post_answer(gw, alice, lease)
    c = gw.client
    csv_text = c.get("/admin/api/export.csv", headers=ADMIN).text
    assert csv_text.splitlines()[0].startswith("id,question_id,annotator_id,answer,left_is_a")
    assert len(csv_text.splitlines()) == 2
    rows = [json.loads(x) for x in c.get("/admin/api/export.jsonl", headers=ADMIN).text.splitlines()]
    assert rows[0]["question_id"] == lease.question_id and len(rows[0]["state_a"]) == 2
    assert c.post("/admin/api/annotators/user-alice/weight", json={"weight": 0}, headers=ADMIN).status_code == 200
    assert gw.store.annotator_weights()["user-alice"] == 0
    assert c.post("/admin/api/annotators/nobody/weight", json={"weight": 0}, headers=ADMIN).status_code == 404
    assert c.post("/admin/api/annotators/user-alice/weight", json={"weight": -1}, headers=ADMIN).status_code == 422
    invite = c.post("/admin/api/invites", json={"note": "lab"}, headers=ADMIN).json()
    assert invite["url"].endswith(f"/?invite={invite['invite']}")
    assert c.post("/api/join", json={"invite": invite["invite"], "params": {"annotator": "z"}}).status_code == 200
    assert c.post("/admin/api/selector", json={"action": "rollback"}, headers=ADMIN).status_code == 503  # no bus


def test_the_admin_page_shows_the_robots_and_sends_their_controls(gw):
    """The robots table (actors' state and control rate) and its buttons: pause / resume / emergency stop /
    clear for every actor, "reset done" for one; bad requests are refused with a reason."""

    links = RecordingLinks([{"actor_id": "actor-0", "state": "waiting_for_reset", "control_hz": 19.9,
                             "target_hz": 20.0, "late_steps": 1}])
    client = TestClient(create_app(gw.cfg, gw.store, gw.intake, "admin-secret", "instructions", links=links,
                                   code_secret="s3cret"))
    overview = client.get("/admin/api/overview", headers=ADMIN).json()
    assert overview["actors"][0]["state"] == "waiting_for_reset"
    for action in ("pause", "resume", "estop", "clear"):
        assert client.post("/admin/api/actors", json={"action": action}, headers=ADMIN).status_code == 200
    assert client.post("/admin/api/actors", json={"action": "reset_done", "actor_id": "actor-0"},
                       headers=ADMIN).status_code == 200
    assert links.sent == [("pause", "*"), ("resume", "*"), ("estop", "*"), ("clear", "*"), ("reset_done", "actor-0")]
    assert links.audited == [(a, "admin@testclient", t) for a, t in links.sent]  # each one audited, on the bus too
    refused = [client.post("/admin/api/actors", json=body, headers=ADMIN) for body in (
        {"action": "reset_done"}, {"action": "explode"}, {"action": "pause", "actor_id": "../x"})]
    assert [r.status_code for r in refused] == [422, 422, 422] and all(r.json()["detail"] for r in refused)
    assert client.post("/admin/api/actors", json={"action": "estop"}).status_code == 401  # operators only
    assert len(links.sent) == 5
    page = client.get("/admin").text + client.get("/static/admin.js").text
    assert "EMERGENCY STOP" in page and "/admin/api/actors" in page
