// The annotator page: join with the invite link, get questions pushed (SSE), answer by click or
// key. Every answer is kept in localStorage until the server acknowledges it, and resent with the
// same Idempotency-Key after a reconnect, so a flaky network never loses or doubles an answer.
// What the server sends is shown as text (textContent) and a URL from it is used only if it is
// http(s) or on this site (a javascript: link would run script).
"use strict";

const $ = (id) => document.getElementById(id);
const params = Object.fromEntries(new URLSearchParams(location.search));
const OUTBOX_KEY = "fewhug-outbox";

const state = {
  session: null, timeoutS: 30, batchSize: 20, answered: 0, preview: false,
  leases: [],            // from the server: current question first, then prefetched ones
  answeredLeases: new Set(),
  current: null, shownAt: 0, timer: null, flushing: false,
};

function clientId() {
  let id = localStorage.getItem("fewhug-client-id");
  if (!id) {
    id = (crypto.randomUUID ? crypto.randomUUID() : String(Math.random()).slice(2)).replace(/[^A-Za-z0-9-]/g, "");
    localStorage.setItem("fewhug-client-id", id);
  }
  return id;
}

function newKey() {
  return crypto.randomUUID ? crypto.randomUUID() : `${Date.now()}-${Math.random().toString(36).slice(2)}`;
}

function outbox() { return JSON.parse(localStorage.getItem(OUTBOX_KEY) || "[]"); }
function saveOutbox(items) { localStorage.setItem(OUTBOX_KEY, JSON.stringify(items)); }

function setStatus(text) { $("status").textContent = text; }

// ``text`` as an absolute http(s) URL (relative ones resolve against this page), else null.
function safeUrl(text) {
  try {
    const url = new URL(String(text), location.href);
    return url.protocol === "https:" || url.protocol === "http:" ? url.href : null;
  } catch (err) {
    return null;
  }
}

// The reason in an error reply: FastAPI's 422 gives a list of {loc, msg}, other errors a string.
function reason(body) {
  const d = body && body.detail;
  return Array.isArray(d) ? d.map((e) => e.msg).join("; ") : d;
}

function showProgress() {
  const inBatch = state.answered % state.batchSize;
  $("progress").textContent = `You answered ${state.answered} question(s); ${inBatch} of ${state.batchSize} in this batch.`;
  const waiting = outbox().length;
  $("pending").hidden = waiting === 0;
  $("pending").textContent = `${waiting} answer(s) waiting to be sent (they are kept and resent when the connection is back).`;
}

async function join() {
  const { invite, ...rest } = params;
  const resp = await fetch("/api/join", {
    method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ invite: invite || "", params: rest, client_id: clientId() }),
  });
  const body = await resp.json().catch(() => ({}));
  if (!resp.ok) {
    setStatus(resp.status === 401 ? "This link is not valid. Please use the invite link you were given."
                                  : `Could not join: ${reason(body) || resp.status}`);
    return false;
  }
  Object.assign(state, { session: body.session, timeoutS: body.timeout_s, batchSize: body.batch_size,
                         answered: body.answered, preview: body.preview });
  $("instructions").textContent = body.instructions;
  return true;
}

function preload(lease) {
  for (const url of [lease.left_image, lease.right_image].map(safeUrl)) { if (url) { const img = new Image(); img.src = url; } }
}

function onQuestions(event) {
  const data = JSON.parse(event.data);
  state.leases = data.leases.filter((l) => !state.answeredLeases.has(l.lease_id));
  state.leases.forEach(preload);
  if (!state.current || !state.leases.some((l) => l.lease_id === state.current.lease_id)) showNext();
}

// An image that failed to load (offline, gateway restarting) is asked for again until it arrives.
for (const id of ["left-img", "right-img"]) {
  const img = $(id);
  img.addEventListener("error", () => {
    const url = img.getAttribute("src");
    if (url) setTimeout(() => { if (img.getAttribute("src") === url) { img.removeAttribute("src"); img.src = url; } }, 1000);
  });
}

function showNext() {
  clearInterval(state.timer);
  state.current = state.leases.find((l) => !state.answeredLeases.has(l.lease_id)) || null;
  $("question").hidden = !state.current;
  if (!state.current) { setStatus("Waiting for the next question…"); return; }
  setStatus("Which picture shows the agent closer to the goal?");
  $("left-img").src = safeUrl(state.current.left_image) || "";
  $("right-img").src = safeUrl(state.current.right_image) || "";
  state.shownAt = Date.now();
  tick();
  state.timer = setInterval(tick, 250);
}

function tick() {
  if (!state.current) return;
  const left = state.timeoutS - (Date.now() - state.shownAt) / 1000;
  $("timer-text").textContent = Math.max(0, Math.ceil(left));
  $("timer-bar").style.width = `${Math.max(0, (100 * left) / state.timeoutS)}%`;
  if (left <= 0) answer("timeout");
}

function answer(value) {
  const lease = state.current;
  if (!lease || state.preview) return;
  clearInterval(state.timer);
  state.answeredLeases.add(lease.lease_id);
  const items = outbox();
  items.push({ key: newKey(), body: { question_id: lease.question_id, lease_id: lease.lease_id, answer: value,
                                      client_latency_ms: Date.now() - state.shownAt } });
  saveOutbox(items);  // kept until the server says it has it
  state.current = null;
  showNext();
  flush();
}

async function flush() {
  if (state.flushing) return;
  state.flushing = true;
  try {
    let items = outbox();
    while (items.length) {
      const item = items[0];
      let resp;
      try {
        resp = await fetch("/api/answers", {
          method: "POST",
          headers: { "Content-Type": "application/json", "Idempotency-Key": item.key,
                     "Authorization": `Bearer ${state.session}` },
          body: JSON.stringify(item.body),
        });
      } catch (err) {  // offline or the server is down: keep it, try again later
        showProgress();
        setTimeout(flush, 2000);
        return;
      }
      if (resp.status === 429 || resp.status >= 500) { setTimeout(flush, 2000); return; }
      const body = await resp.json().catch(() => ({}));
      items = outbox().filter((x) => x.key !== item.key);
      saveOutbox(items);
      if (resp.ok) {
        if (item.body.answer !== "timeout") state.answered = Math.max(state.answered, body.answered);
        if (body.batch_done) showDone(body);
      } else {
        setStatus(`An answer was not stored: ${reason(body) || resp.status}`);
      }
      showProgress();
    }
  } finally {
    state.flushing = false;
  }
}

function showDone(body) {
  $("done").hidden = false;
  $("code").textContent = body.completion_code;
  const url = body.completion_url ? safeUrl(body.completion_url) : null;
  $("redirect").hidden = !url;
  if (url) $("redirect-link").href = url;
}

function connect() {
  // Same-origin EventSource sends the session cookie set by /api/join; it reconnects by itself.
  const source = new EventSource("/api/events");
  source.addEventListener("questions", onQuestions);
  source.onopen = () => { flush(); };
  source.onerror = () => { setStatus("Connection lost, reconnecting… (your answers are kept)"); };
}

document.addEventListener("keydown", (e) => {
  if (e.repeat || !state.current) return;
  const key = { ArrowLeft: "left", ArrowRight: "right", ArrowDown: "dont_know", " ": "dont_know" }[e.key];
  if (key) { e.preventDefault(); answer(key); }
});
for (const btn of document.querySelectorAll("button[data-answer]")) {
  btn.addEventListener("click", () => answer(btn.dataset.answer));
}
$("btn-continue").addEventListener("click", () => { $("done").hidden = true; });
window.addEventListener("online", flush);

(async () => {
  if (!(await join())) return;
  showProgress();
  if (state.preview) {
    setStatus("Preview: read the instructions, then accept the task to start answering.");
    return;
  }
  connect();
  flush();
})();
