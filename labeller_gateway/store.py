"""The gateway's durable state: questions, leases, annotators and answers in one SQLite file.

Nothing here knows about HTTP or the bus. Rules it enforces:
- an answer is committed (WAL, ``synchronous=FULL``) before the caller may acknowledge it;
- one answer per (question, annotator); an ``Idempotency-Key`` retry returns the first result,
  the same key with a different body is refused;
- a question is leased to one annotator at a time; an expired lease goes back to the queue;
  an answer inside the grace period is stored and flagged late, after it the lease is gone;
- the answers table is the outbox: rows are published to the bus in id order and marked sent,
  so a restart resends exactly what was not yet marked (the selector drops repeats by id).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

ANSWERS = ("left", "right", "dont_know", "timeout")
LABEL_ANSWERS = ("left", "right", "dont_know")  # what the selector gets; a timeout is not a label

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS invites (token TEXT PRIMARY KEY, created REAL NOT NULL, note TEXT);
CREATE TABLE IF NOT EXISTS annotators (
    id TEXT PRIMARY KEY, source TEXT NOT NULL, params TEXT NOT NULL, invite TEXT NOT NULL,
    created REAL NOT NULL, weight REAL NOT NULL DEFAULT 1.0);
CREATE TABLE IF NOT EXISTS sessions (
    token TEXT PRIMARY KEY, annotator_id TEXT NOT NULL REFERENCES annotators(id),
    preview INTEGER NOT NULL, created REAL NOT NULL);
CREATE TABLE IF NOT EXISTS questions (
    id TEXT PRIMARY KEY, env TEXT NOT NULL, env_kwargs TEXT NOT NULL, selector_version INTEGER NOT NULL,
    goal BLOB NOT NULL, state_a BLOB NOT NULL, state_b BLOB NOT NULL, created REAL NOT NULL,
    done INTEGER NOT NULL DEFAULT 0,
    gold TEXT, from_selector INTEGER NOT NULL);
CREATE INDEX IF NOT EXISTS questions_open ON questions (done, created);
CREATE TABLE IF NOT EXISTS leases (
    id TEXT PRIMARY KEY, question_id TEXT NOT NULL REFERENCES questions(id), annotator_id TEXT NOT NULL,
    left_is_a INTEGER NOT NULL, leased_at REAL NOT NULL, due REAL NOT NULL, deadline REAL NOT NULL,
    state TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS leases_active ON leases (state, annotator_id);
CREATE INDEX IF NOT EXISTS leases_question ON leases (question_id, annotator_id);
CREATE TABLE IF NOT EXISTS answers (
    id INTEGER PRIMARY KEY AUTOINCREMENT, idempotency_key TEXT NOT NULL, body_hash TEXT NOT NULL,
    question_id TEXT NOT NULL, lease_id TEXT NOT NULL, annotator_id TEXT NOT NULL, answer TEXT NOT NULL,
    left_is_a INTEGER NOT NULL, served_at REAL NOT NULL, received_at REAL NOT NULL,
    client_latency_ms REAL, late INTEGER NOT NULL, publish INTEGER NOT NULL, sent_at REAL,
    UNIQUE (annotator_id, idempotency_key), UNIQUE (question_id, annotator_id));
CREATE INDEX IF NOT EXISTS answers_outbox ON answers (publish, sent_at, id);
CREATE INDEX IF NOT EXISTS answers_annotator ON answers (annotator_id, id);
CREATE INDEX IF NOT EXISTS answers_received ON answers (received_at);
CREATE TABLE IF NOT EXISTS audit (
    id INTEGER PRIMARY KEY AUTOINCREMENT, at REAL NOT NULL, operator TEXT NOT NULL, action TEXT NOT NULL,
    target TEXT NOT NULL, sender TEXT NOT NULL, published INTEGER NOT NULL DEFAULT 0);
CREATE INDEX IF NOT EXISTS audit_action ON audit (action, id);
CREATE INDEX IF NOT EXISTS audit_unpublished ON audit (published, id);
"""
ADMIN_TOKEN_HASH = "admin_token_sha256"
"""The meta key of the admin token's hash (the token itself is never stored here)."""
SQLITE_FILES = ("", "-wal", "-shm", "-journal")
"""Suffixes of a database's files: SQLite creates the last three with the database file's mode."""


def token_hash(token: str) -> str:
    # A plain SHA-256 is enough: generated tokens carry 144 random bits, past any guessing, so a slow
    # password hash would only slow down every admin request.
    return hashlib.sha256(token.encode()).hexdigest()


def make_private(db_path: Path) -> None:
    """Create the database file 0600 if it is missing, and make it and its -wal/-shm/-journal 0600 if they
    were not (an older gateway left them 0644): they hold invite and session tokens and the secrets."""
    os.close(os.open(db_path, os.O_RDWR | os.O_CREAT, 0o600))
    for suffix in SQLITE_FILES:
        path = db_path.with_name(db_path.name + suffix)
        if path.exists():
            os.chmod(path, 0o600)


class AnswerRejected(Exception):
    """An answer that must not be stored; ``status`` is the HTTP status that says why."""

    def __init__(self, status: int, reason: str):
        super().__init__(reason)
        self.status = status
        self.reason = reason


def _blob(x: np.ndarray) -> bytes:
    return np.asarray(x, dtype=np.float32).tobytes()


def _array(b: bytes) -> np.ndarray:
    return np.frombuffer(b, dtype=np.float32).copy()


@dataclass
class Lease:
    id: str
    question_id: str
    left_is_a: bool
    leased_at: float
    due: float
    deadline: float
    goal: np.ndarray
    left_state: np.ndarray
    right_state: np.ndarray
    env: str

    def payload(self, question_timeout_s: float) -> dict:
        """What the page needs to show this question (images by immutable per-question URL)."""
        left, right = ("a", "b") if self.left_is_a else ("b", "a")
        return {"question_id": self.question_id, "lease_id": self.id, "env": self.env,
                "left_image": f"/api/questions/{self.question_id}/{left}.jpg",
                "right_image": f"/api/questions/{self.question_id}/{right}.jpg",
                "timeout_s": question_timeout_s, "deadline": self.deadline,
                "goal": self.goal.tolist(), "left_state": self.left_state.tolist(),
                "right_state": self.right_state.tolist()}


class LabelStore:
    """All gateway state; thread-safe. Writes go through one connection under a lock (SQLite has
    one writer); reads use a connection per thread, so they never wait behind a commit's fsync."""

    def __init__(self, path: str | Path, question_timeout_s: float = 30.0, lease_grace_s: float = 10.0,
                 clock: Callable[[], float] = time.time, rng: np.random.Generator | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.timeout = question_timeout_s
        self.grace = lease_grace_s
        self.clock = clock
        self.rng = rng or np.random.default_rng()
        self.lock = threading.Lock()
        make_private(self.path)  # before SQLite opens it, so the -wal and -shm it makes are 0600 too
        self.db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=FULL")  # NORMAL can roll back a committed answer on power loss
        self.db.execute("PRAGMA foreign_keys=ON")
        self.db.execute("PRAGMA secure_delete=ON")  # a deleted secret (an old plaintext admin token) is zeroed
        self.db.execute("PRAGMA wal_autocheckpoint=0")  # checkpoints run off the request path (checkpoint())
        self.db.executescript(SCHEMA)
        self._local = threading.local()
        self._sessions: dict[str, tuple[str, bool]] = {}
        self._readers: list[sqlite3.Connection] = []

    def _read(self) -> sqlite3.Connection:
        """This thread's read connection (WAL: readers see the last commit and never block the writer)."""
        con = getattr(self._local, "con", None)
        if con is None:
            con = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            self._local.con = con
            with self.lock:
                self._readers.append(con)
        return con

    def close(self) -> None:
        with self.lock:
            for con in self._readers:
                con.close()
            self._readers.clear()
            self.db.close()

    def _tx(self):
        return _Transaction(self.db)

    # -- tokens --------------------------------------------------------------------
    def meta(self, key: str, make: Callable[[], str]) -> str:
        """A stored value, created once by ``make`` (admin token, code secret)."""
        with self.lock, self._tx():
            row = self.db.execute("SELECT value FROM meta WHERE key=?", (key,)).fetchone()
            if row:
                return row[0]
            value = make()
            self.db.execute("INSERT INTO meta VALUES (?, ?)", (key, value))
            return value

    def set_admin_token(self, token: str) -> None:
        """Accept ``token`` on the admin API from now on, and no other: only its hash is kept. A running
        gateway reads the hash on every admin request, so a change by another process counts at once."""
        with self.lock, self._tx():
            self.db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (ADMIN_TOKEN_HASH, token_hash(token)))
            # a gateway from before issue 38 kept the token in clear: zeroed (secure_delete), and the WAL
            # frames that still hold it are dropped below
            scrub = self.db.execute("DELETE FROM meta WHERE key='admin_token'").rowcount > 0
        if scrub:
            self.db.execute("PRAGMA wal_checkpoint(TRUNCATE)")

    def rotate_admin_token(self) -> str:
        """A new admin token (returned once; only its hash is stored); the previous one stops working."""
        token = secrets.token_urlsafe(18)
        self.set_admin_token(token)
        return token

    def is_admin_token(self, token: str) -> bool:
        # one indexed read of the committed hash, never a cached copy: a rotation counts from the next request
        row = self._read().execute("SELECT value FROM meta WHERE key=?", (ADMIN_TOKEN_HASH,)).fetchone()
        return row is not None and hmac.compare_digest(token_hash(token), row[0])

    def add_invite(self, token: str | None = None, note: str = "") -> str:
        token = token or secrets.token_urlsafe(12)
        with self.lock, self._tx():
            self.db.execute("INSERT OR IGNORE INTO invites VALUES (?, ?, ?)", (token, self.clock(), note))
        return token

    def invites(self) -> list[str]:
        return [r[0] for r in self._read().execute("SELECT token FROM invites ORDER BY created")]

    def invite_rows(self) -> list[dict]:
        """Every invite with its note and when it was made (the admin page's list)."""
        return [{"invite": r[0], "created": r[1], "note": r[2] or ""} for r in
                self._read().execute("SELECT token, created, note FROM invites ORDER BY created")]

    def valid_invite(self, token: str) -> bool:
        return self._read().execute("SELECT 1 FROM invites WHERE token=?", (token,)).fetchone() is not None

    def join(self, annotator_id: str, source: str, params: dict, invite: str, preview: bool) -> str:
        """Register (or re-join) an annotator; returns a new session token."""
        token = secrets.token_urlsafe(24)
        now = self.clock()
        with self.lock, self._tx():
            self.db.execute("INSERT OR IGNORE INTO annotators (id, source, params, invite, created) "
                            "VALUES (?, ?, ?, ?, ?)", (annotator_id, source, json.dumps(params), invite, now))
            self.db.execute("INSERT INTO sessions VALUES (?, ?, ?, ?)", (token, annotator_id, int(preview), now))
        return token

    def session(self, token: str) -> tuple[str, bool] | None:
        """(annotator id, preview) of a session token, or None."""
        found = self._sessions.get(token)  # sessions never change once made: a dict is enough
        if found is None:
            row = self._read().execute("SELECT annotator_id, preview FROM sessions WHERE token=?", (token,)).fetchone()
            if row is None:
                return None
            found = self._sessions[token] = (row[0], bool(row[1]))
        return found

    def set_weight(self, annotator_id: str, weight: float) -> bool:
        with self.lock, self._tx():
            cur = self.db.execute("UPDATE annotators SET weight=? WHERE id=?", (weight, annotator_id))
            return cur.rowcount == 1

    # -- questions and leases ----------------------------------------------------------
    def add_questions(self, questions: list[dict]) -> int:
        """Store questions (keys: question_id, env, env_kwargs, selector_version, goal, state_a, state_b,
        optional gold and from_selector) in one commit; returns how many were new (an id already
        stored is a resend and is skipped)."""
        now = self.clock()
        with self.lock, self._tx():
            new = 0
            for q in questions:
                cur = self.db.execute(
                    "INSERT OR IGNORE INTO questions (id, env, env_kwargs, selector_version, goal, state_a, state_b, "
                    "created, gold, from_selector) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (q["question_id"], q["env"], json.dumps(q["env_kwargs"]), int(q["selector_version"]),
                     _blob(q["goal"]), _blob(q["state_a"]), _blob(q["state_b"]), now, q.get("gold"),
                     int(q.get("from_selector", True))))
                new += cur.rowcount
            return new

    def set_gold(self, question_id: str, closer: str) -> bool:
        """Mark a question's true answer ('a' or 'b' is closer, or 'dont_know')."""
        with self.lock, self._tx():
            return self.db.execute("UPDATE questions SET gold=? WHERE id=?", (closer, question_id)).rowcount == 1

    def question(self, question_id: str) -> dict | None:
        """What a question compares (env, kwargs, goal and the two states), or None if unknown."""
        row = self._read().execute("SELECT env, env_kwargs, goal, state_a, state_b FROM questions WHERE id=?",
                                   (question_id,)).fetchone()
        if row is None:
            return None
        return {"env": row[0], "env_kwargs": json.loads(row[1]), "goal": _array(row[2]), "state_a": _array(row[3]),
                "state_b": _array(row[4])}

    def checkpoint(self) -> None:
        """Move the WAL into the database file. Run from a background thread: with the automatic
        checkpoint off, no answer's commit ever waits for this."""
        con = self._read()
        con.execute("PRAGMA wal_checkpoint(PASSIVE)")

    _LEASES = ("SELECT l.id, l.question_id, l.left_is_a, l.leased_at, l.due, l.deadline, q.goal, q.state_a, "
               "q.state_b, q.env FROM leases l JOIN questions q ON q.id = l.question_id "
               "WHERE l.state='active' AND l.deadline >= ? AND l.annotator_id=? ORDER BY l.due")

    def active_leases(self, annotator_id: str, window: int) -> list[Lease]:
        """The annotator's current question and up to ``window - 1`` prefetched ones, leasing new ones
        from the queue (newest first: recent states matter most to the selector). A lease past its
        deadline is no longer anyone's, whether or not it was swept."""
        now = self.clock()
        rows = self._read().execute(self._LEASES, (now, annotator_id)).fetchall()
        if len(rows) < window:  # only then write: a full window is a plain read
            with self.lock, self._tx():
                self.db.execute("UPDATE leases SET state='expired' WHERE state='active' AND deadline < ?", (now,))
                held = self.db.execute("SELECT COUNT(*) FROM leases WHERE state='active' AND annotator_id=?",
                                       (annotator_id,)).fetchone()[0]
                for position in range(held + 1, window + 1):
                    row = self.db.execute(
                        "SELECT q.id FROM questions q WHERE q.done=0 "
                        "AND NOT EXISTS (SELECT 1 FROM leases l WHERE l.question_id=q.id "
                        "  AND (l.state='active' OR l.annotator_id=?)) "
                        "ORDER BY q.created DESC LIMIT 1", (annotator_id,)).fetchone()
                    if row is None:
                        break
                    # The k-th question in the window is shown at most (k-1) timeouts from now.
                    due = now + position * self.timeout
                    self.db.execute("INSERT INTO leases VALUES (?, ?, ?, ?, ?, ?, ?, 'active')",
                                    (secrets.token_hex(8), row[0], annotator_id, int(self.rng.random() < 0.5), now,
                                     due, due + self.grace))
                rows = self.db.execute(self._LEASES, (now, annotator_id)).fetchall()
        leases = []
        for lid, qid, left_is_a, leased_at, due, deadline, goal, a, b, env in rows:
            a, b = _array(a), _array(b)
            leases.append(Lease(lid, qid, bool(left_is_a), leased_at, due, deadline, _array(goal),
                                a if left_is_a else b, b if left_is_a else a, env))
        return leases

    # -- answers -------------------------------------------------------------------------
    def answer(self, annotator_id: str, idempotency_key: str, question_id: str, lease_id: str, answer: str,
               client_latency_ms: float | None) -> tuple[dict, bool]:
        """Commit one answer. Returns (result, replayed); raises AnswerRejected with a status and reason."""
        if answer not in ANSWERS:
            raise AnswerRejected(422, f"answer must be one of {', '.join(ANSWERS)}")
        body_hash = hashlib.sha256(json.dumps([question_id, lease_id, answer, client_latency_ms]).encode()).hexdigest()
        now = self.clock()
        with self.lock, self._tx():
            first = self.db.execute(
                "SELECT id, body_hash, late FROM answers WHERE annotator_id=? AND idempotency_key=?",
                (annotator_id, idempotency_key)).fetchone()
            if first is not None:
                if first[1] != body_hash:
                    raise AnswerRejected(422, "this Idempotency-Key was already used with a different body")
                return self._result(annotator_id, first[0], bool(first[2])), True
            q = self.db.execute("SELECT from_selector FROM questions WHERE id=?", (question_id,)).fetchone()
            if q is None:
                raise AnswerRejected(404, f"unknown question {question_id!r}")
            lease = self.db.execute(
                "SELECT annotator_id, question_id, left_is_a, leased_at, due, deadline, state FROM leases "
                "WHERE id=?", (lease_id,)).fetchone()
            if lease is None or lease[1] != question_id:
                raise AnswerRejected(404, f"unknown lease {lease_id!r} for question {question_id!r}")
            if lease[0] != annotator_id:
                raise AnswerRejected(403, "this question is leased to another annotator")
            if self.db.execute("SELECT 1 FROM answers WHERE question_id=? AND annotator_id=?",
                               (question_id, annotator_id)).fetchone():
                raise AnswerRejected(409, "you already answered this question")
            _, _, left_is_a, leased_at, due, deadline, state = lease
            if now > deadline or state != "active":
                raise AnswerRejected(410, f"the lease expired {max(now - deadline, 0):.1f} s ago; "
                                          "the question went back to the queue")
            late = now > due
            publish = answer in LABEL_ANSWERS and bool(q[0])
            cur = self.db.execute(
                "INSERT INTO answers (idempotency_key, body_hash, question_id, lease_id, annotator_id, answer, "
                "left_is_a, served_at, received_at, client_latency_ms, late, publish) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (idempotency_key, body_hash, question_id, lease_id, annotator_id, answer, left_is_a, leased_at,
                 now, client_latency_ms, int(late), int(publish)))
            self.db.execute("UPDATE leases SET state='answered' WHERE id=?", (lease_id,))
            if answer != "timeout":  # a timeout sends the question back to the queue for someone else
                self.db.execute("UPDATE questions SET done=1 WHERE id=?", (question_id,))
            return self._result(annotator_id, cur.lastrowid, late), False

    def answered_count(self, annotator_id: str) -> int:
        return self._read().execute("SELECT COUNT(*) FROM answers WHERE annotator_id=? AND answer != 'timeout'",
                                    (annotator_id,)).fetchone()[0]

    def _result(self, annotator_id: str, answer_id: int, late: bool) -> dict:
        answered = self.db.execute("SELECT COUNT(*) FROM answers WHERE annotator_id=? AND answer != 'timeout' "
                                   "AND id <= ?", (annotator_id, answer_id)).fetchone()[0]
        return {"stored": True, "answer_id": answer_id, "late": late, "answered": answered}

    # -- outbox ----------------------------------------------------------------------------
    def unsent(self, limit: int = 500) -> list[dict]:
        """Committed label answers not yet marked sent, oldest first, with what they compared."""
        rows = self._read().execute(
            "SELECT a.id, a.question_id, a.annotator_id, a.answer, a.left_is_a, q.goal, q.state_a, q.state_b "
            "FROM answers a JOIN questions q ON q.id = a.question_id "
            "WHERE a.publish=1 AND a.sent_at IS NULL ORDER BY a.id LIMIT ?", (limit,)).fetchall()
        return [{"id": r[0], "question_id": r[1], "annotator_id": r[2], "answer": r[3], "left_is_a": bool(r[4]),
                 "goal": _array(r[5]), "state_a": _array(r[6]), "state_b": _array(r[7])} for r in rows]

    def mark_sent(self, ids: list[int]) -> None:
        if ids:
            with self.lock, self._tx():
                self.db.executemany("UPDATE answers SET sent_at=? WHERE id=?", [(self.clock(), i) for i in ids])

    # -- operations ------------------------------------------------------------------------
    def counts(self) -> dict:
        now = self.clock()
        q = self._read().execute
        return {
            "queue_depth": q("SELECT COUNT(*) FROM questions c WHERE done=0 AND NOT EXISTS (SELECT 1 FROM "
                             "leases l WHERE l.question_id=c.id AND l.state='active' AND l.deadline >= ?)",
                             (now,)).fetchone()[0],
            "questions": q("SELECT COUNT(*) FROM questions").fetchone()[0],
            "answers": q("SELECT COUNT(*) FROM answers WHERE answer != 'timeout'").fetchone()[0],
            "timeouts": q("SELECT COUNT(*) FROM answers WHERE answer = 'timeout'").fetchone()[0],
            "outbox_pending": q("SELECT COUNT(*) FROM answers WHERE publish=1 AND sent_at IS NULL").fetchone()[0],
            "labels_last_minute": q("SELECT COUNT(*) FROM answers WHERE answer != 'timeout' AND received_at > ?",
                                    (now - 60,)).fetchone()[0],
            "active_annotators": q("SELECT COUNT(DISTINCT annotator_id) FROM answers WHERE received_at > ?",
                                   (now - 120,)).fetchone()[0],
        }

    def rows(self) -> list[dict]:
        """Every stored answer with the states and goal it compared (for export and stats)."""
        cur = self._read().execute(
            "SELECT a.id, a.question_id, a.annotator_id, a.answer, a.left_is_a, a.served_at, a.received_at, "
            "a.client_latency_ms, a.late, a.sent_at, q.env, q.selector_version, q.gold, q.from_selector, "
            "q.goal, q.state_a, q.state_b, n.weight FROM answers a JOIN questions q ON q.id = a.question_id "
            "JOIN annotators n ON n.id = a.annotator_id ORDER BY a.id")
        names = [d[0] for d in cur.description]
        out = []
        for r in cur.fetchall():
            row = dict(zip(names, r))
            for k in ("goal", "state_a", "state_b"):
                row[k] = _array(row[k]).tolist()
            row["left_is_a"], row["late"], row["from_selector"] = (
                bool(row["left_is_a"]), bool(row["late"]), bool(row["from_selector"]))
            out.append(row)
        return out

    def annotator_weights(self) -> dict[str, float]:
        return dict(self._read().execute("SELECT id, weight FROM annotators"))

    # -- audit -----------------------------------------------------------------------------
    def add_audit(self, action: str, operator: str, target: str = "", at: float | None = None,
                  sender: str = "", published: bool = False) -> dict:
        """Keep one operator action (``sender``: the bus process that reported it, '' for this gateway's own).
        ``published``: it is on the bus already; the others (a rotation by ``fewhug gateway rotate-admin-token``,
        an action taken while no bus was connected) a gateway with a bus publishes (``unpublished_audit``)."""
        entry = {"at": self.clock() if at is None else at, "operator": operator, "action": action, "target": target,
                 "sender": sender}
        with self.lock, self._tx():
            cur = self.db.execute("INSERT INTO audit (at, operator, action, target, sender, published) "
                                  "VALUES (?, ?, ?, ?, ?, ?)", (entry["at"], operator, action, target, sender,
                                                                int(published)))
        return {**entry, "id": cur.lastrowid}

    def unpublished_audit(self) -> list[dict]:
        """This gateway's audit entries not yet on the bus, oldest first."""
        rows = self._read().execute("SELECT id, at, operator, action, target FROM audit WHERE published=0 "
                                    "ORDER BY id").fetchall()
        return [dict(zip(("id", "at", "operator", "action", "target"), r)) for r in rows]

    def mark_audit_published(self, ids: list[int]) -> None:
        if ids:
            with self.lock, self._tx():
                self.db.executemany("UPDATE audit SET published=1 WHERE id=?", [(i,) for i in ids])

    _AUDIT = "SELECT at, operator, action, target, sender FROM audit"

    def audit(self, limit: int = 50) -> list[dict]:
        """The last ``limit`` operator actions, newest first."""
        rows = self._read().execute(f"{self._AUDIT} ORDER BY id DESC LIMIT ?", (limit,)).fetchall()
        return [dict(zip(("at", "operator", "action", "target", "sender"), r)) for r in rows]

    def last_audit(self, action: str) -> dict | None:
        row = self._read().execute(f"{self._AUDIT} WHERE action=? ORDER BY id DESC LIMIT 1", (action,)).fetchone()
        return dict(zip(("at", "operator", "action", "target", "sender"), row)) if row else None


def completion_code(secret: str, annotator_id: str, batch: int) -> str:
    """A code the crowd platform can check: the same annotator and batch always get the same code."""
    return hmac.new(secret.encode(), f"{annotator_id}:{batch}".encode(), hashlib.sha256).hexdigest()[:10].upper()


class _Transaction:
    """BEGIN IMMEDIATE ... COMMIT (ROLLBACK on error): the commit is durable when it returns."""

    def __init__(self, db: sqlite3.Connection):
        self.db = db

    def __enter__(self):
        self.db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type, exc, tb):
        self.db.execute("ROLLBACK" if exc_type else "COMMIT")
        return False
