// Operator dashboard: polls /admin/api/overview; the admin token comes from the URL fragment
// (#token=...), which the browser never sends to the server in a request line or a log.
"use strict";

const $ = (id) => document.getElementById(id);
const token = new URLSearchParams(location.hash.slice(1)).get("token") || prompt("Admin token") || "";
const auth = { Authorization: `Bearer ${token}` };

async function api(path, options = {}) {
  const resp = await fetch(path, { ...options, headers: { ...auth, "Content-Type": "application/json", ...(options.headers || {}) } });
  if (!resp.ok) throw new Error(`${path}: ${resp.status} ${(await resp.json().catch(() => ({}))).detail || ""}`);
  return resp;
}

const fmt = (x, digits = 2) => (x === null || x === undefined ? "-" : typeof x === "number" ? x.toFixed(digits).replace(/\.?0+$/, "") : x);

function drawCurve(points) {
  const svg = $("curve"), W = 420, H = 240, pad = 30;
  if (!points.length) { svg.innerHTML = `<text x="20" y="120">no evaluations yet</text>`; return; }
  const maxX = Math.max(...points.map((p) => p.env_steps), 1);
  const xy = points.map((p) => [pad + (W - 2 * pad) * p.env_steps / maxX, H - pad - (H - 2 * pad) * p.success_rate]);
  svg.innerHTML = `
    <line x1="${pad}" y1="${H - pad}" x2="${W - pad}" y2="${H - pad}" stroke="#888"/>
    <line x1="${pad}" y1="${pad}" x2="${pad}" y2="${H - pad}" stroke="#888"/>
    <text x="${pad}" y="${H - 8}" font-size="11">0</text><text x="${W - pad - 60}" y="${H - 8}" font-size="11">${maxX} steps</text>
    <text x="2" y="${pad + 4}" font-size="11">1.0</text><text x="2" y="${H - pad}" font-size="11">0</text>
    <polyline fill="none" stroke="#1f77b4" stroke-width="2" points="${xy.map((p) => p.join(",")).join(" ")}"/>`;
}

async function refresh() {
  try {
    const data = await (await api("/admin/api/overview")).json();
    const c = data.counts;
    $("cards").innerHTML = [
      ["labels / min", c.labels_last_minute], ["active annotators", c.active_annotators], ["queue depth", c.queue_depth],
      ["answers", c.answers], ["timeouts", c.timeouts], ["outbox pending", c.outbox_pending],
    ].map(([k, v]) => `<div class="card">${k}<b>${v}</b></div>`).join("");
    const s = data.selector;
    $("versions").textContent = s ? `active v${s.active}${s.pinned ? " (pinned)" : " (follows latest)"}; held: ${s.versions.join(", ")}` : "selector not reachable";
    const tbody = $("annotators").querySelector("tbody");
    tbody.innerHTML = data.annotators.map((a) => `<tr><td>${a.annotator_id}</td><td>${a.answers}</td><td>${a.dont_know}</td>
      <td>${a.timeouts}</td><td>${a.late}</td><td>${fmt(a.median_latency_ms, 0)}</td><td>${fmt(a.left_rate)}</td>
      <td>${fmt(a.gold_accuracy)}</td><td>${fmt(a.oracle_agreement)}</td><td>${a.weight}</td>
      <td><button data-annotator="${a.annotator_id}" data-weight="${a.weight > 0 ? 0 : 1}">${a.weight > 0 ? "Exclude" : "Include"}</button></td></tr>`).join("");
    $("robots").querySelector("tbody").innerHTML = (data.actors || []).map((r) => `<tr><td>${r.actor_id}</td>
      <td>${r.state.replaceAll("_", " ")}</td><td>${fmt(r.control_hz, 1)}</td><td>${r.target_hz ? fmt(r.target_hz, 1) : "-"}</td>
      <td>${r.late_steps}</td><td>${r.state === "waiting_for_reset" ? `<button data-robot="reset_done" data-actor="${r.actor_id}">Reset done</button>` : ""}</td></tr>`).join("")
      || `<tr><td colspan="6">no actor answering</td></tr>`;
    drawCurve(data.learning_curve);
    $("status").textContent = `Updated ${new Date().toLocaleTimeString()}`;
    const png = await fetch("/admin/api/heatmap.png", { headers: auth });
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
      const body = await (await api("/admin/api/invites", { method: "POST", body: "{}" })).json();
      $("invite-url").textContent = body.url;
    } else return;
    refresh();
  } catch (err) { $("status").textContent = String(err); }
});

refresh();
setInterval(refresh, 3000);
