"""The gateway with real processes: labels for a `fewhug run` come only through its HTTP API, and
a gateway killed with SIGKILL under load loses no acknowledged answer."""

import json
import sqlite3
import subprocess
import sys

from helpers import free_endpoint
from test_distributed import SMALL, alive

from bench.gateway_load import run as gateway_load


def test_fewhug_run_takes_its_labels_through_the_gateway_http_api(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "1", "--seed", "0",
           "--budget-steps", "3000", "--full-budget", "--eval-every-steps", "1500", "--out", str(out),
           "--bus.connect", free_endpoint(), "--no-progress", "--bus.no-record", "--gateway.enabled",
           "--gateway.port", "0", "--gateway.synthetic-annotators", "2", "--queries.every-episodes", "2", *SMALL]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "label gateway: share http://127.0.0.1:" in proc.stderr  # the link to give people
    summary = json.loads((out / "summary.json").read_text())
    pids = json.loads((out / "pids.json").read_text())
    assert {"gateway", "annotate"} <= set(pids) and "labeller" not in pids  # no bus shortcut
    assert not [n for n, pid in pids.items() if alive(pid)]
    con = sqlite3.connect(out / "labels.sqlite")
    rows = con.execute("SELECT annotator_id, answer, sent_at FROM answers WHERE publish=1").fetchall()
    con.close()
    assert rows and {a for a, _, _ in rows} <= {"user-synthetic-perfect-0", "user-synthetic-perfect-1"}
    assert summary["labels_used"] > 0
    # every label the selector trained on came through the web path (the selector saw no other source)
    assert summary["labels_used"] <= len(rows)
    assert all(sent is not None for _, _, sent in rows[: summary["labels_used"]])


def test_sigkill_under_load_loses_no_acknowledged_answer(tmp_path):
    result = gateway_load(annotators=8, seconds=8, out=tmp_path / "crash.json", kill_at=3.0, think=(0.05, 0.2),
                          work=tmp_path / "work")
    assert result["kill"] is not None  # the gateway really was killed and restarted mid-run
    assert result["acked"] > 50
    assert result["lost"] == 0 and result["duplicated"] == 0
    assert result["stored_once"] == result["acked"]
    assert result["reached_selector_once"] == result["label_answers_acked"] and result["not_reached_selector"] == 0
