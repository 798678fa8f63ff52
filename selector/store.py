"""The selector service's durable state: one SQLite file (WAL, synchronous=FULL), as the gateway keeps its.

What a restarted selector must not lose: every answer it used (so ``labels_used`` never goes
down and nobody is asked again), which (sender, seq) it has seen (so a resend is not a new
label), annotator weights and exclusions, and its held versions with which one is active (so
a version number never names two nets), and whether exploration has reached the goal (what
``queries.stop_at_goal`` and ``selector.true_goal_once_reached`` act on, restart or not). Answers are kept as
the bus message's own bytes: one codec, nothing to keep in step.
"""

from __future__ import annotations

import io
import sqlite3
import threading
from pathlib import Path

import torch

from fewhug.bus.codec import LabelAnswer, decode, encode

_SCHEMA = """
CREATE TABLE IF NOT EXISTS answers (sender TEXT NOT NULL, seq INTEGER NOT NULL, question_id TEXT NOT NULL,
                                    message BLOB NOT NULL, used INTEGER NOT NULL, PRIMARY KEY (sender, seq));
CREATE TABLE IF NOT EXISTS weights (labeller_id TEXT PRIMARY KEY, weight REAL NOT NULL);
CREATE TABLE IF NOT EXISTS versions (version INTEGER PRIMARY KEY, state BLOB NOT NULL, labels_used INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


class SelectorStore:
    def __init__(self, path: Path, keep_versions: int):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.keep_versions = keep_versions
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)
        self._lock = threading.Lock()

    # -- answers ----------------------------------------------------------------------
    def add_answer(self, sender: str, msg: LabelAnswer, used: bool) -> None:
        """Keep an answer (``used``: the first answer to its question, trained on)."""
        with self._lock:
            self._db.execute("INSERT OR IGNORE INTO answers VALUES (?, ?, ?, ?, ?)",
                             (sender, msg.seq, msg.question_id, encode(msg), int(used)))

    def answers(self) -> list[tuple[str, LabelAnswer, bool]]:
        """(sender, answer, used) in the order they were taken in."""
        with self._lock:
            rows = self._db.execute("SELECT sender, message, used FROM answers ORDER BY rowid").fetchall()
        return [(sender, decode(blob), bool(used)) for sender, blob, used in rows]

    # -- annotator weights ---------------------------------------------------------------
    def set_weight(self, labeller_id: str, weight: float) -> None:
        with self._lock:
            self._db.execute("INSERT OR REPLACE INTO weights VALUES (?, ?)", (labeller_id, weight))

    def weights(self) -> dict[str, float]:
        with self._lock:
            return dict(self._db.execute("SELECT labeller_id, weight FROM weights").fetchall())

    # -- versions ---------------------------------------------------------------------------
    def add_version(self, version: int, state_dict: dict, labels_used: int) -> None:
        buf = io.BytesIO()
        torch.save(state_dict, buf)
        with self._lock, self._db:
            self._db.execute("INSERT OR REPLACE INTO versions VALUES (?, ?, ?)", (version, buf.getvalue(),
                                                                                 labels_used))
            active = self._meta("active")
            self._db.execute("DELETE FROM versions WHERE version NOT IN (SELECT version FROM versions ORDER BY "
                             "version DESC LIMIT ?) AND version != ?", (self.keep_versions,
                                                                       int(active) if active else -1))

    def versions(self) -> dict[int, dict]:
        with self._lock:
            rows = self._db.execute("SELECT version, state FROM versions ORDER BY version").fetchall()
        return {v: torch.load(io.BytesIO(blob), weights_only=True) for v, blob in rows}

    def set_serving(self, active: int, pinned: bool, history: list[int]) -> None:
        with self._lock, self._db:
            for key, value in (("active", active), ("pinned", int(pinned)),
                               ("history", ",".join(map(str, history[-100:])))):
                self._db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, str(value)))

    def serving(self) -> tuple[int | None, bool, list[int]]:
        with self._lock:
            active, pinned, history = self._meta("active"), self._meta("pinned"), self._meta("history")
        return (None if active is None else int(active), pinned == "1",
                [int(v) for v in history.split(",") if v] if history else [])

    # -- queries.stop_at_goal ---------------------------------------------------------------
    def mark_goal_reached(self) -> None:
        """An explored trajectory reached the goal, for this selector and its restarts."""
        with self._lock, self._db:
            self._db.execute("INSERT OR REPLACE INTO meta VALUES ('goal_reached', '1')")

    def goal_reached(self) -> bool:
        with self._lock:
            return self._meta("goal_reached") == "1"

    def _meta(self, key: str) -> str | None:
        row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else row[0]

    def close(self) -> None:
        with self._lock:
            self._db.close()
