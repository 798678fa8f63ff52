"""The annotator page in a real browser (Debian chromium driven by Playwright) against a real
gateway process on a real router: click, keyboard, a timeout on a fake clock, an offline answer
resent once, rows in SQLite and messages on the bus. Saves a screenshot as a test artifact."""

import json
import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import free_endpoint, wait_until

from fewhug.bus.codec import LabelAnswer, LabelRequest, SelectorControl
from fewhug.bus.session import bus_from_config
from fewhug.cli import parse_train_args

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARTIFACTS = Path(os.environ.get("FEWHUG_TEST_ARTIFACTS", "test-artifacts"))

if not Path(CHROMIUM).exists():
    if os.environ.get("FEWHUG_REQUIRE_BROWSER"):
        raise RuntimeError(f"no chromium at {CHROMIUM}; .ci/run installs Debian's chromium")
    pytest.skip("Debian's chromium is not installed (apt-get install chromium)", allow_module_level=True)


def rows(db: Path) -> list[dict]:
    con = sqlite3.connect(db)
    con.row_factory = sqlite3.Row
    try:
        return [dict(r) for r in con.execute("SELECT * FROM answers ORDER BY id")]
    finally:
        con.close()


def test_annotator_page_in_a_real_browser(tmp_path):
    from playwright.sync_api import expect, sync_playwright

    endpoint = free_endpoint()
    flags = ["--bus.connect", endpoint, "--bus.run-id", "browser", "--out", str(tmp_path)]
    cfg = parse_train_args(flags)
    router = bus_from_config(cfg.bus, mode="router", listen=endpoint)
    client = bus_from_config(cfg.bus)
    on_bus: list[LabelAnswer] = []
    client.subscribe(client.keys.all_label_answers, lambda k, m: on_bus.append(m) if isinstance(m, LabelAnswer)
                     else None, reliable=True)
    controls: list[SelectorControl] = []
    client.subscribe(client.keys.selector_control, lambda k, m: controls.append(m))
    gateway = subprocess.Popen([sys.executable, "-m", "fewhug.cli", "gateway", *flags, "--gateway.port", "0",
                                "--gateway.invite-tokens", "browser-invite"],
                               stdout=open(tmp_path / "gateway.log", "w"), stderr=subprocess.STDOUT)
    try:
        assert wait_until(lambda: (tmp_path / "gateway.json").exists(), 60), (tmp_path / "gateway.log").read_text()
        info = json.loads((tmp_path / "gateway.json").read_text())
        db = Path(info["db"])
        goal = np.array([0.25, 0.25], np.float32)  # four rooms' goal
        published = 0

        def ask(n):
            nonlocal published
            for i in range(published, published + n):
                client.publish(client.keys.label_request(f"q{i}"), LabelRequest(
                    f"q{i}", "four_rooms", goal, np.array([0.05 * i - 0.3, -0.4], np.float32),
                    np.array([0.4, 0.05 * i - 0.3], np.float32), selector_version=3), block=True)
            published += n

        # the gateway may subscribe a moment after writing gateway.json: ask until it has questions
        assert wait_until(lambda: ask(1) or sqlite3.connect(db).execute("SELECT COUNT(*) FROM questions")
                          .fetchone()[0] > 0, 30)
        ask(6)
        # (the pages' CSP allows no eval: what the test runs in them is a function, never an expression string,
        # which Playwright would poll with eval)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            context = browser.new_context(viewport={"width": 390, "height": 844})  # a phone-size screen
            page = context.new_page()
            page.clock.install()
            page.goto(f"{info['url']}/?invite=browser-invite&annotator=playwright")
            expect(page.locator("#instructions")).to_contain_text("blue dot", timeout=20_000)
            shown = page.locator("#question")
            expect(shown).to_be_visible(timeout=20_000)

            def current_images():
                return page.locator("#left-img").get_attribute("src"), page.locator("#right-img").get_attribute("src")

            def wait_next(before):
                page.wait_for_function("([l, r]) => { const a = document.getElementById('left-img');"
                                       " return !document.getElementById('question').hidden &&"
                                       " a.getAttribute('src') !== l && a.complete && a.naturalWidth > 0; }",
                                       arg=list(before), timeout=20_000)

            page.wait_for_function("() => document.getElementById('left-img').naturalWidth > 0", timeout=20_000)
            assert 0 < int(page.locator("#timer-text").inner_text()) <= 30  # the countdown is visible
            before = current_images()
            page.click("#btn-left")  # 1: by click
            wait_next(before)
            before = current_images()
            page.keyboard.press("ArrowRight")  # 2: by keyboard
            wait_next(before)
            before = current_images()
            page.clock.fast_forward(31_000)  # 3: nobody answers within 30 s
            wait_next(before)
            assert wait_until(lambda: len(rows(db)) == 3, 60)
            # the server commits before the browser reads its reply: wait until the page has seen every ack,
            # or an answer still in flight when the network goes would be counted as the offline one
            page.wait_for_function("() => JSON.parse(localStorage.getItem('fewhug-outbox') || '[]').length === 0",
                                   timeout=20_000)
            # 4: answered while offline: kept in the browser, resent after reconnecting, stored once
            context.set_offline(True)
            page.keyboard.press("ArrowDown")
            expect(page.locator("#pending")).to_be_visible(timeout=20_000)
            assert page.evaluate("() => JSON.parse(localStorage.getItem('fewhug-outbox')).length") == 1
            assert len(rows(db)) == 3
            context.set_offline(False)
            assert wait_until(lambda: len(rows(db)) == 4, 30)
            page.wait_for_function("() => JSON.parse(localStorage.getItem('fewhug-outbox')).length === 0",
                                   timeout=20_000)
            expect(page.locator("#progress")).to_contain_text("You answered 3", timeout=20_000)
            # the question shown while offline gets its pictures once the connection is back
            page.wait_for_function("() => ['left-img', 'right-img'].every(i => document.getElementById(i).naturalWidth"
                                   " > 0)", timeout=20_000)
            ARTIFACTS.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "gateway_page.png"), full_page=True)

            # the operator's page: the annotator's stats, and the same selector control as the CLI
            admin = context.new_page()
            admin.goto(info["admin_url"])
            expect(admin.locator("#annotators")).to_contain_text("user-playwright", timeout=20_000)
            expect(admin.locator("#cards")).to_contain_text("answers", timeout=20_000)
            late = sum(r["late"] for r in rows(db))  # (0 unless this machine was slow): 0 is shown as 0, 10 as 10
            expect(admin.locator("#annotators tbody td:nth-child(5)")).to_have_text(str(late), timeout=20_000)
            admin.click("button[data-action='rollback']")
            assert wait_until(lambda: any(c.action == "rollback" for c in controls), 60)
            admin.click("button[data-annotator='user-playwright']")  # exclude
            assert wait_until(lambda: any(c.action == "weight" and c.weight == 0 for c in controls), 60)
            # both in the page's history of operator actions, with who sent them
            for entry in ("rollback", "user-playwright=0", "admin@127.0.0.1"):
                expect(admin.locator("#audit")).to_contain_text(entry, timeout=20_000)
            admin.screenshot(path=str(ARTIFACTS / "gateway_admin.png"), full_page=True)
            # a new admin token from the page: its own link and gateway.json's change, the old token stops
            old_token = info["admin_url"].split("#token=")[1]
            admin.on("dialog", lambda dialog: dialog.accept())
            admin.click("#rotate")
            admin.wait_for_function("(t) => !location.hash.endsWith(t)", arg=old_token, timeout=20_000)
            assert admin.url == json.loads((tmp_path / "gateway.json").read_text())["admin_url"]
            # (shown only by an overview fetched with the new token)
            expect(admin.locator("#audit")).to_contain_text("rotate_admin_token", timeout=20_000)
            assert admin.evaluate("(t) => fetch('/admin/api/overview', {headers: {Authorization: 'Bearer ' + t}})"
                                  ".then((r) => r.status)", old_token) == 401
            browser.close()

        stored = rows(db)
        assert [r["answer"] for r in stored] == ["left", "right", "timeout", "dont_know"]
        assert len({r["idempotency_key"] for r in stored}) == 4 and len({r["question_id"] for r in stored}) == 4
        assert all(r["annotator_id"] == "user-playwright" and r["received_at"] >= r["served_at"] for r in stored)
        assert all(r["client_latency_ms"] is not None for r in stored)
        assert stored[2]["client_latency_ms"] >= 30_000  # the timeout fired on the page's (fake) clock
        # the bus carries the three labels (not the timeout), once each after de-duplication by seq
        labels = [r for r in stored if r["answer"] != "timeout"]
        assert wait_until(lambda: len({m.seq for m in on_bus}) == 3, 60)
        by_seq = {m.seq: m for m in on_bus}
        for r in labels:
            m = by_seq[r["id"]]
            assert (m.question_id, m.answer, m.left_is_a, m.labeller_id) == (
                r["question_id"], r["answer"], bool(r["left_is_a"]), "user-playwright")
        assert all(r["sent_at"] is not None for r in labels)
    finally:
        gateway.terminate()
        try:
            gateway.wait(timeout=15)
        except subprocess.TimeoutExpired:
            gateway.kill()
            gateway.wait()
        client.close()
        router.close()
