"""Script injection into the gateway's pages, tried in a real browser (Debian chromium via Playwright).

The gateway runs in this process under uvicorn, over a store filled directly (so the pages, not the
HTTP checks, are what is tested) and a stand-in for the bus whose actors answer the way a stranger's
queryable would if the bus spec were bypassed. HTML/JS payloads go through every string the admin
page and the label page show; a second listener on another port stands for the attacker's server.
Nothing may run (the payloads set ``window.__pwned``), no request may leave for another origin, and
the Content-Security-Policy must block an inline script the test itself inserts."""

import contextlib
import re
import threading
import urllib.parse
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
from helpers import RecordingLinks
from test_gateway_browser import ARTIFACTS, CHROMIUM  # skips this module too where chromium is missing
from test_gateway_security import serve

from fewhug.config import GatewayConfig
from fewhug.labeller_gateway.app import create_app
from fewhug.labeller_gateway.intake import encode_jpeg
from fewhug.labeller_gateway.store import LabelStore

ADMIN_TOKEN = "injection-admin-token"
WAIT_MS = 30_000  # generous: a busy machine renders slowly


def payloads(beacon: str) -> list[str]:
    """Markup that runs script (or loads from another origin) wherever it is parsed as HTML or used as a URL."""
    return [
        f'<img src=x onerror="window.__pwned=1;fetch(\'{beacon}/steal?\'+encodeURIComponent(location.hash))">',
        "<script>window.__pwned=1</script>",
        f'"><svg onload="window.__pwned=1;new Image().src=\'{beacon}/svg\'">',
        "'><iframe src=\"javascript:parent.__pwned=1\"></iframe>",
        f'<img src="{beacon}/plain-image">',  # no script at all: only a request to another origin
        "javascript:window.__pwned=1",
    ]


class Attacker(BaseHTTPRequestHandler):
    """The other origin: notes every request that reaches it."""

    def _note(self):
        self.server.seen.append(f"{self.command} {self.path}")
        self.send_response(204)
        self.send_header("Access-Control-Allow-Origin", "*")
        self.end_headers()

    do_GET = do_POST = do_OPTIONS = _note

    def log_message(self, *args):
        pass


@contextlib.contextmanager
def attacker_server():
    server = ThreadingHTTPServer(("127.0.0.1", 0), Attacker)
    server.seen = []
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield server
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=10)


class PayloadLinks(RecordingLinks):
    """The bus as the admin API sees it, with a payload in every string a stranger could put there."""

    def __init__(self, texts: list[str]):
        super().__init__()
        self.texts = texts

    def versions(self):
        return {"versions": [*self.texts, 3], "active": self.texts[0], "pinned": self.texts[1]}

    def learning_curve(self):
        return [{"env_steps": t, "success_rate": t, "policy_version": t} for t in self.texts] + [
            {"env_steps": 100, "success_rate": 0.5, "policy_version": 1}]

    def actors(self):
        strangers = [{"actor_id": t, "state": t, "control_hz": t, "target_hz": t, "late_steps": t} for t in self.texts]
        waiting = [{"actor_id": t, "state": "waiting_for_reset", "control_hz": 1.0, "target_hz": 2.0, "late_steps": 0}
                   for t in self.texts]  # their ids also go into the "reset done" button
        return strangers + waiting + [{"actor_id": "actor-0", "state": "estopped", "control_hz": 0.0,
                                       "target_hz": 20.0, "late_steps": 0}]


def fill_store(store: LabelStore, texts: list[str], for_the_page: int) -> None:
    """Invites, questions, annotators, answers and audit entries whose strings are the payloads, written past
    the HTTP checks (and the bus spec, for the audit)."""
    goal = np.array([0.25, 0.25], np.float32)
    store.add_invite("page-invite", note="for the label page")
    for i, text in enumerate(texts):
        store.add_invite(f"invite-{i}", note=text)
    store.add_questions([{"question_id": f"q{i}", "env": texts[i % len(texts)], "env_kwargs": {"label": texts[0]},
                          "selector_version": 0, "goal": goal, "state_a": np.array([0.1 * i, 0.1], np.float32),
                          "state_b": np.array([0.3, 0.1 * i], np.float32)}
                         for i in range(len(texts) + for_the_page)])
    for text in texts:
        store.join(text, text, {text: text}, "page-invite", preview=False)
        lease = store.active_leases(text, 1)[0]
        store.answer(text, text, lease.question_id, lease.id, "left", 250.0)
        store.add_audit(text, text, text, sender=text)
    store.add_audit("estop", texts[2], "*", sender="operator@x")  # the e-stop that actor-0 is latched by


class Images:
    """Every question's two pictures: one small grey JPEG."""

    jpeg = encode_jpeg(np.full((16, 16, 3), 128, np.uint8))

    def cached_image(self, question_id, which):
        return self.jpeg

    def image(self, question_id, which):
        return self.jpeg


def watch(page, origin: str, foreign: list[str]) -> None:
    """Note every request of ``page`` that goes anywhere but ``origin`` (blob: and data: stay local)."""
    def note(request):
        url = request.url
        if not (url.startswith(origin + "/") or url.startswith(("blob:", "data:"))):
            foreign.append(url)
    page.on("request", note)


def not_pwned(page) -> bool:
    return page.evaluate("() => window.__pwned === undefined && window.parent.__pwned === undefined")


CSP_PROBE = """() => new Promise((resolve) => {
  document.addEventListener("securitypolicyviolation", (e) => resolve(e.effectiveDirective), { once: true });
  const s = document.createElement("script");
  s.textContent = "window.__inline = 1";
  document.body.appendChild(s);
  setTimeout(() => resolve(window.__inline === 1 ? "ran" : "no event"), 20000);  // only a failure waits
})"""


def test_no_payload_runs_in_the_admin_page_or_the_label_page(tmp_path):
    from playwright.sync_api import expect, sync_playwright

    with attacker_server() as attacker:
        texts = payloads(f"http://127.0.0.1:{attacker.server_address[1]}")
        store = LabelStore(tmp_path / "labels.sqlite")
        fill_store(store, texts, for_the_page=3)
        cfg = GatewayConfig(batch_size=1, rate_per_s=1000, rate_burst=1000,
                            completion_url="javascript:window.__pwned=1;//{code}")
        links = PayloadLinks(texts)
        app = create_app(cfg, store, Images(), ADMIN_TOKEN, "Pick the closer one. " + " ".join(texts), links=links,
                         code_secret="s")
        with serve(app) as base, sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            context = browser.new_context()
            foreign: list[str] = []

            # -- the admin page: the token is in scope, so script here could stop every robot
            admin = context.new_page()
            watch(admin, base, foreign)
            admin.goto(f"{base}/admin#token={ADMIN_TOKEN}")
            expect(admin.locator("#status")).to_contain_text("Updated", timeout=WAIT_MS)
            first = admin.locator("#status").inner_text()
            # one more refresh: whatever the first one's markup would have run has run by then
            admin.wait_for_function("(t) => document.getElementById('status').textContent !== t", arg=first,
                                    timeout=WAIT_MS)
            assert not_pwned(admin), f"a payload ran in the admin page; requests to other origins: {foreign}"
            for name in ("#robots", "#annotators", "#versions", "#invites", "#audit"):  # shown, as text
                for text in texts:
                    expect(admin.locator(name)).to_contain_text(text, timeout=WAIT_MS)
            banner = admin.locator("#estop-banner")  # a banner, not one word in a table cell
            expect(banner).to_be_visible(timeout=WAIT_MS)
            expect(banner).to_contain_text("EMERGENCY STOP latched by " + texts[2], timeout=WAIT_MS)
            expect(banner).to_contain_text("actor-0", timeout=WAIT_MS)
            ARTIFACTS.mkdir(parents=True, exist_ok=True)
            admin.screenshot(path=str(ARTIFACTS / "gateway_admin_injection.png"), full_page=True)
            for fmt in ("csv", "jsonl"):  # the export carries the strings as data
                with admin.expect_download(timeout=WAIT_MS) as download:
                    admin.click(f"#{fmt}")
                exported = open(download.value.path(), encoding="utf-8").read()
                assert texts[1].replace('"', '""') in exported or texts[1] in exported
            assert admin.evaluate(CSP_PROBE).startswith("script-src"), "the CSP did not block an inline script"
            assert admin.evaluate("() => window.__inline") is None

            # -- the label page: instructions, the questions' env and ids, the completion code and link
            label = context.new_page()
            watch(label, base, foreign)
            label.goto(f"{base}/?invite=page-invite&annotator=browser")
            expect(label.locator("#instructions")).to_contain_text(texts[1], timeout=WAIT_MS)
            expect(label.locator("#question")).to_be_visible(timeout=WAIT_MS)
            label.click("#btn-left")
            expect(label.locator("#done")).to_be_visible(timeout=WAIT_MS)
            expect(label.locator("#code")).to_have_text(re.compile(r"^[0-9A-F]{10}$"), timeout=WAIT_MS)
            label.evaluate("() => document.getElementById('redirect-link').click()")  # a javascript: link would run
            label.wait_for_load_state()
            assert not_pwned(label), f"a payload ran in the label page; requests to other origins: {foreign}"
            assert label.evaluate(CSP_PROBE).startswith("script-src"), "the CSP did not block an inline script"

            # a join refused for a payload in its id says so, as text
            refused = context.new_page()
            watch(refused, base, foreign)
            refused.goto(f"{base}/?invite=page-invite&annotator={urllib.parse.quote(texts[0])}")
            expect(refused.locator("#status")).to_contain_text("Could not join", timeout=WAIT_MS)
            assert not_pwned(refused)
            assert not_pwned(admin)
            browser.close()
        assert foreign == [], f"requests left for another origin: {foreign}"
        assert attacker.seen == [], f"the other origin was reached: {attacker.seen}"
        assert links.sent == []  # and nothing was sent to the robots or the selector
        store.close()
