"""The gateway with real processes: labels for a `fewhug run` come only through its HTTP API, and
a gateway killed with SIGKILL under load loses no acknowledged answer."""

import json
import signal
import sqlite3
import subprocess
import sys

from helpers import free_endpoint, stop_process, wait_until
from test_distributed import SMALL, alive

from bench.gateway_load import run as gateway_load
from fewhug.selector.store import SelectorStore


def _labelled_rows(out) -> bool:
    """An evaluation row of metrics.jsonl counts labels the selector trained on."""
    path = out / "metrics.jsonl"
    try:
        return any(json.loads(x).get("labels_used", 0) > 0 for x in path.read_text().splitlines() if x.strip())
    except (OSError, ValueError):
        return False


def test_fewhug_run_takes_its_labels_through_the_gateway_http_api(tmp_path):
    """The run goes on until an evaluation counts labels (however fast the learner is next to the annotators on
    HTTP), then is stopped by SIGINT; every label it used came through the gateway."""
    out, err_path = tmp_path / "run", tmp_path / "stderr.txt"
    cmd = [sys.executable, "-m", "fewhug.cli", "run", "--env", "four_rooms", "--actors", "1", "--seed", "0",
           "--budget-steps", "10000000", "--eval-every-steps", "1500", "--out", str(out),
           "--bus.connect", free_endpoint(), "--no-progress", "--bus.no-record", "--gateway.enabled",
           "--gateway.port", "0", "--gateway.synthetic-annotators", "2", "--queries.every-episodes", "2", *SMALL]
    with open(err_path, "w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
    try:
        assert wait_until(lambda: _labelled_rows(out) or proc.poll() is not None, 600, every=0.5)
        assert proc.poll() is None, err_path.read_text()[-3000:]
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=300)
    finally:
        stop_process(proc)
    stderr = err_path.read_text()
    assert proc.returncode == 130, stderr[-3000:]
    assert "label gateway: share http://127.0.0.1:" in stderr  # the link to give people
    summary = json.loads((out / "summary.json").read_text())
    pids = json.loads((out / "pids.json").read_text())
    assert {"gateway", "annotate"} <= set(pids) and "labeller" not in pids  # no bus shortcut
    assert not [n for n, pid in pids.items() if alive(pid)]
    con = sqlite3.connect(out / "labels.sqlite")
    rows = con.execute("SELECT id, annotator_id, question_id FROM answers WHERE publish=1 ORDER BY id").fetchall()
    con.close()
    assert rows and {a for _, a, _ in rows} <= {"user-synthetic-perfect-0", "user-synthetic-perfect-1"}
    assert summary["labels_used"] > 0
    # every label the selector took in came through the web path: each answer in the selector's own store is
    # one the gateway stored (the bus message's seq is the gateway's answer id), and none came from elsewhere
    store = SelectorStore(out / "selector.sqlite", keep_versions=1)
    taken = store.answers()
    store.close()
    from_gateway = {(answer_id, annotator, question) for answer_id, annotator, question in rows}
    assert taken and all((m.seq, m.labeller_id, m.question_id) in from_gateway for _, m, _ in taken)
    assert summary["labels_used"] <= sum(used for _, _, used in taken)
    # every file of OUT that holds the admin token (gateway.json, the gateway's log) is the operator's only
    token = json.loads((out / "gateway.json").read_text())["admin_url"].split("#token=")[1]
    holding = [p for p in out.rglob("*") if p.is_file() and token.encode() in p.read_bytes()]
    assert {p.name for p in holding} >= {"gateway.json", "gateway.log"}, holding
    assert all(p.stat().st_mode & 0o077 == 0 for p in holding), [(p.name, oct(p.stat().st_mode)) for p in holding]
    assert (out / "logs").stat().st_mode & 0o777 == 0o700
    assert (out / "credentials.json").stat().st_mode & 0o777 == 0o600


def test_sigkill_under_load_loses_no_acknowledged_answer(tmp_path):
    # kill after 3 s, then go on until every annotator reconnected and 8 answers were acked after the
    # restart (a condition: on a busy machine the restart takes longer, which is not a failure)
    result = gateway_load(annotators=8, seconds=8, out=tmp_path / "crash.json", kill_at=3.0, think=(0.05, 0.2),
                          work=tmp_path / "work", after_restart_answers=8)
    assert result["kill"] is not None  # the gateway really was killed and restarted mid-run
    # no throughput target here (that is the benchmark's job: a loaded machine acks fewer): the kill cut
    # every annotator's event stream, and answers were acknowledged
    assert result["reconnects"] >= 8
    assert result["acked"] >= 8
    assert result["lost"] == 0 and result["duplicated"] == 0
    assert result["stored_once"] == result["acked"]
    assert result["reached_selector_once"] == result["label_answers_acked"] and result["not_reached_selector"] == 0


def test_admin_bus_links_reach_a_real_selector(tmp_path):
    """Versions, pin (the CLI's control), weights and the heatmap, against a selector service on a router."""
    import numpy as np
    from helpers import selector_on_a_router, wait_until

    from fewhug import envs
    from fewhug.bus.codec import LabelAnswer, TrajectoryMsg
    from fewhug.labeller_gateway.service import GatewayBus

    with selector_on_a_router(tmp_path, "links", *SMALL) as (cfg, client):
        goal = np.array([0.25, 0.25], np.float32)
        links = GatewayBus(client, envs.make("four_rooms").unwrapped, goal)
        assert wait_until(lambda: links.versions() is not None, 60)
        xs = np.linspace([0.4, -0.4], [0.1, -0.3], 30).astype(np.float32)
        client.reliable_publisher(client.keys.trajectory("a0")).publish(
            TrajectoryMsg("a0", 0, xs, xs, np.zeros(29, np.int64), goal, None, 29, False, 0, 0))
        answers = client.reliable_publisher(client.keys.label_answer("gateway-test"))
        for seq in range(2):
            answers.publish(LabelAnswer(f"q{seq}", "user-a", seq, "left", True, goal, xs[-1], xs[0],
                                        sender="gateway-test"))  # a gateway's answers: its key, its name
            assert wait_until(lambda: (links.versions() or {}).get("active") == seq + 1, 60)  # None: no reply yet
        links.control("pin", 1)
        assert wait_until(lambda: links.versions() == {"versions": [0, 1, 2], "active": 1, "pinned": True}, 60)
        controls = []
        client.subscribe(client.keys.selector_control, lambda k, m: controls.append(m))
        assert wait_until(lambda: links.weight("user-a", 0.0) or any(
            c.action == "weight" and c.labeller_id == "user-a" and c.weight == 0.0 for c in controls), 60)
        assert wait_until(lambda: (links.heatmap_png() or b"")[:8] == b"\x89PNG\r\n\x1a\n", 60)  # None: a query missed
        links.control("latest", None)
        assert wait_until(lambda: (v := links.versions()) is not None and v["active"] == 2 and not v["pinned"], 60)
