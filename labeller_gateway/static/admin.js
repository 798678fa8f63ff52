// Operator dashboard: polls /admin/api/overview; the admin token comes from the URL fragment
// (#token=...), which the browser never sends to the server in a request line or a log.
// Every value from the server is shown as text: the DOM is built with createElement / textContent /
// setAttribute, never from markup (an actor id or an annotator id is whatever someone sent).
"use strict";

const $ = (id) => document.getElementById(id);
let token = new URLSearchParams(location.hash.slice(1)).get("token") || prompt("Admin token") || "";
const auth = () => ({ Authorization: `Bearer ${token}` });

// The reason in an error reply: FastAPI's 422 gives a list of {loc, msg}, other errors a string.
function reason(body) {
  const d = body && body.detail;
  return Array.isArray(d) ? d.map((e) => `${(e.loc || []).join(".")}: ${e.msg}`).join("; ") : String(d || "");
}

async function api(path, options = {}) {
  const resp = await fetch(path, { ...options, headers: { ...auth(), "Content-Type": "application/json", ...(options.headers || {}) } });
  if (!resp.ok) throw new Error(`${path}: ${resp.status} ${reason(await resp.json().catch(() => ({})))}`);
  return resp;
}

// An element with attributes and children; a child that is not a node becomes a text node.
function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs)) node.setAttribute(name, String(value));
  node.append(...children.map((c) => (c instanceof Node ? c : String(c ?? ""))));
  return node;
}

const SVG = "http://www.w3.org/2000/svg";
function svgEl(tag, attrs, text) {
  const node = document.createElementNS(SVG, tag);
  for (const [name, value] of Object.entries(attrs)) node.setAttribute(name, String(value));
  if (text !== undefined) node.textContent = String(text);
  return node;
}

// A number with at most ``digits`` decimals, trailing zeros dropped (120 stays 120); anything else as text.
function fmt(x, digits = 2) {
  if (x === null || x === undefined) return "-";
  if (typeof x !== "number") return String(x);
  const text = x.toFixed(digits);
  return text.includes(".") ? text.replace(/\.?0+$/, "") : text;
}
const when = (t) => (typeof t === "number" ? new Date(t * 1000).toLocaleString() : "-");

// Rows into a table's body, or one row saying there are none.
function fill(table, rows, columns, none) {
  $(table).querySelector("tbody").replaceChildren(...(rows.length ? rows : [el("tr", {}, el("td", { colspan: columns }, none))]));
}

function drawCurve(points) {
  const box = $("curve"), W = 420, H = 240, pad = 30;
  const usable = (points || []).filter((p) => Number.isFinite(p.env_steps) && Number.isFinite(p.success_rate));
  if (!usable.length) { box.replaceChildren(svgEl("text", { x: 20, y: 120 }, "no evaluations yet")); return; }
  const maxX = Math.max(...usable.map((p) => p.env_steps), 1);
  const xy = usable.map((p) => [pad + (W - 2 * pad) * p.env_steps / maxX, H - pad - (H - 2 * pad) * p.success_rate]);
  const axis = { stroke: "#888" }, small = { "font-size": 11 };
  box.replaceChildren(
    svgEl("line", { x1: pad, y1: H - pad, x2: W - pad, y2: H - pad, ...axis }),
    svgEl("line", { x1: pad, y1: pad, x2: pad, y2: H - pad, ...axis }),
    svgEl("text", { x: pad, y: H - 8, ...small }, "0"),
    svgEl("text", { x: W - pad - 60, y: H - 8, ...small }, `${maxX} steps`),
    svgEl("text", { x: 2, y: pad + 4, ...small }, "1.0"),
    svgEl("text", { x: 2, y: H - pad, ...small }, "0"),
    svgEl("polyline", { fill: "none", stroke: "#1f77b4", "stroke-width": 2, points: xy.map((p) => p.join(",")).join(" ") }));
}

function showEstop(estop) {
  const banner = $("estop-banner");
  banner.hidden = !(estop && estop.latched);
  if (banner.hidden) return;
  const by = estop.by ? ` by ${estop.by} at ${when(estop.at)}` : "";
  banner.textContent = `EMERGENCY STOP latched${by}: ${estop.actors.length} robot(s) stopped `
    + `(${estop.actors.join(", ")}). They stay stopped until "Clear stop".`;
}

function robotRow(r) {
  const state = String(r.state ?? "");
  return el("tr", {}, el("td", {}, r.actor_id), el("td", state === "estopped" ? { class: "stopped" } : {}, state.replaceAll("_", " ")),
    el("td", {}, fmt(r.control_hz, 1)), el("td", {}, r.target_hz ? fmt(r.target_hz, 1) : "-"), el("td", {}, fmt(r.late_steps, 0)),
    el("td", {}, state === "waiting_for_reset" ? el("button", { "data-robot": "reset_done", "data-actor": r.actor_id }, "Reset done") : ""));
}

function annotatorRow(a) {
  return el("tr", {}, el("td", {}, a.annotator_id), el("td", {}, fmt(a.answers, 0)), el("td", {}, fmt(a.dont_know, 0)),
    el("td", {}, fmt(a.timeouts, 0)), el("td", {}, fmt(a.late, 0)), el("td", {}, fmt(a.median_latency_ms, 0)),
    el("td", {}, fmt(a.left_rate)), el("td", {}, fmt(a.gold_accuracy)), el("td", {}, fmt(a.oracle_agreement)),
    el("td", {}, fmt(a.weight)),
    el("td", {}, el("button", { "data-annotator": a.annotator_id, "data-weight": a.weight > 0 ? 0 : 1 }, a.weight > 0 ? "Exclude" : "Include")));
}

async function refresh() {
  try {
    const data = await (await api("/admin/api/overview")).json();
    const c = data.counts;
    $("cards").replaceChildren(...[
      ["labels / min", c.labels_last_minute], ["active annotators", c.active_annotators], ["queue depth", c.queue_depth],
      ["answers", c.answers], ["timeouts", c.timeouts], ["outbox pending", c.outbox_pending],
    ].map(([k, v]) => el("div", { class: "card" }, k, el("b", {}, fmt(v, 0)))));
    const s = data.selector;
    $("versions").textContent = s ? `active v${s.active}${s.pinned ? " (pinned)" : " (follows latest)"}; held: ${(s.versions || []).join(", ")}`
      : "selector not reachable";
    showEstop(data.estop);
    fill("robots", (data.actors || []).map(robotRow), 6, "no actor answering");
    fill("annotators", (data.annotators || []).map(annotatorRow), 11, "no answers yet");
    fill("audit", (data.audit || []).map((e) => el("tr", {}, el("td", {}, when(e.at)), el("td", {}, e.operator),
      el("td", {}, e.action), el("td", {}, e.target))), 4, "no operator action yet");
    fill("invites", (data.invites || []).map((i) => el("tr", {}, el("td", {}, i.invite), el("td", {}, i.note),
      el("td", {}, when(i.created)))), 3, "no invites");
    drawCurve(data.learning_curve);
    $("status").textContent = `Updated ${new Date().toLocaleTimeString()}`;
    const png = await fetch("/admin/api/heatmap.png", { headers: auth() });
    $("heatmap").hidden = !png.ok;
    if (png.ok) $("heatmap").src = URL.createObjectURL(await png.blob());
  } catch (err) {
    $("status").textContent = String(err);
  }
}

document.addEventListener("click", async (e) => {
  const t = e.target;
  try {
    if (t.dataset.action) {
      const v = $("version").value;
      await api("/admin/api/selector", { method: "POST", body: JSON.stringify({ action: t.dataset.action, version: v === "" ? null : Number(v) }) });
    } else if (t.dataset.robot) {
      await api("/admin/api/actors", { method: "POST", body: JSON.stringify({ action: t.dataset.robot, actor_id: t.dataset.actor || "*" }) });
    } else if (t.dataset.annotator) {
      await api(`/admin/api/annotators/${encodeURIComponent(t.dataset.annotator)}/weight`, { method: "POST", body: JSON.stringify({ weight: Number(t.dataset.weight) }) });
    } else if (t.id === "csv" || t.id === "jsonl") {
      const blob = await (await api(`/admin/api/export.${t.id}`)).blob();
      const a = document.createElement("a");
      a.href = URL.createObjectURL(blob); a.download = `answers.${t.id}`; a.click();
    } else if (t.id === "invite") {
      const body = await (await api("/admin/api/invites", { method: "POST", body: JSON.stringify({ note: $("invite-note").value }) })).json();
      $("invite-url").textContent = body.url;
    } else if (t.id === "rotate") {
      if (!confirm("Make a new admin token? This link stops working; the new one is in gateway.json and this page.")) return;
      const body = await (await api("/admin/api/admin-token", { method: "POST", body: "{}" })).json();
      token = new URLSearchParams(new URL(body.admin_url, location.href).hash.slice(1)).get("token") || "";
      history.replaceState(null, "", `#token=${encodeURIComponent(token)}`);
    } else return;
    refresh();
  } catch (err) { $("status").textContent = String(err); }
});

refresh();
setInterval(refresh, 3000);
