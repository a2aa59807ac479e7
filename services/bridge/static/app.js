// The teaching page of `ferl teach`. The bridge holds the state (pushed over the WebSocket as
// {"type": "state", ...}); this script only draws it and sends the person's requests
// ({"action": ...}, answered by {"type": "reply"}). Held jog keys and gamepad sticks are input, not
// state: while one is held a jog request goes out every 100 ms (each moves the hand for 0.2 s).
"use strict";

const TOKEN = new URLSearchParams(location.search).get("token") || "";
const $ = (id) => document.getElementById(id);
let S = null;            // the last state from the bridge
let ws = null, reqId = 0;
const pending = {};      // request id -> action, until its reply
const fields = {};       // feature -> {version, points, learned, truth}
const held = new Set();  // jog directions held by keys or buttons ("x+", "rz-", ...)
let fine = false;

// --- talking to the bridge --------------------------------------------------------------------
function send(action, fields = {}) {
  const body = {action, ...fields};
  if (ws && ws.readyState === WebSocket.OPEN) {
    pending[++reqId] = action;
    ws.send(JSON.stringify({...body, req: reqId}));
    return;
  }
  fetch("api/cmd" + (TOKEN ? "?token=" + encodeURIComponent(TOKEN) : ""),
        {method: "POST", headers: {"Content-Type": "application/json"}, body: JSON.stringify(body)})
    .then((r) => r.json()).then(onReply).catch((e) => showError(String(e)));
}

function onReply(r) {
  const action = pending[r.req]; delete pending[r.req];
  if (r.error) showError((action ? action + ": " : "") + (r.field ? r.field + ": " : "") + r.error);
  else if (action !== "jog") showError("");
}

function showError(text) { $("error").textContent = text; }

function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  ws = new WebSocket(`${proto}//${location.host}/ws` + (TOKEN ? "?token=" + encodeURIComponent(TOKEN) : ""));
  ws.onopen = () => { $("conn").textContent = "connected"; $("conn").className = "conn ok"; };
  ws.onclose = () => { $("conn").textContent = "offline: reconnecting"; $("conn").className = "conn"; setTimeout(connect, 1000); };
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.type === "state") { S = m; scheduleRender(); }
    else if (m.type === "reply") onReply(m);
  };
}

// --- drawing -----------------------------------------------------------------------------------
const VIEW = {top: {a: 0, b: 1, lo: [-0.9, -0.9], hi: [0.9, 0.9]}, side: {a: 0, b: 2, lo: [-0.9, -0.3], hi: [0.9, 1.3]}};

function toCanvas(c, view, p) {
  return [(p[view.a] - view.lo[0]) / (view.hi[0] - view.lo[0]) * c.width,
          c.height - (p[view.b] - view.lo[1]) / (view.hi[1] - view.lo[1]) * c.height];
}
function fromCanvas(c, view, x, y) {
  return [view.lo[0] + x / c.width * (view.hi[0] - view.lo[0]), view.lo[1] + (c.height - y) / c.height * (view.hi[1] - view.lo[1])];
}

function viridis(t) {  // 0 purple .. 1 yellow
  const stops = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
  const x = Math.max(0, Math.min(1, t)) * (stops.length - 1), i = Math.min(Math.floor(x), stops.length - 2), f = x - i;
  const c = stops[i].map((v, k) => Math.round(v + f * (stops[i + 1][k] - v)));
  return `rgb(${c[0]},${c[1]},${c[2]})`;
}

function grid(ctx, c, view) {
  ctx.clearRect(0, 0, c.width, c.height);
  ctx.strokeStyle = "#1f252d"; ctx.lineWidth = 1;
  for (let v = -1; v <= 1.5; v += 0.25) {
    const [x] = toCanvas(c, view, [v, v, v]); const [, y] = toCanvas(c, view, [v, v, v]);
    ctx.beginPath(); ctx.moveTo(x, 0); ctx.lineTo(x, c.height); ctx.stroke();
    ctx.beginPath(); ctx.moveTo(0, y); ctx.lineTo(c.width, y); ctx.stroke();
  }
  ctx.fillStyle = "#556"; const [ox, oy] = toCanvas(c, view, [0, 0, 0]);
  ctx.fillRect(ox - 5, oy - 5, 10, 10);  // the arm's base
}

function drawObjects(ctx, c, view) {
  if (!S || !S.arm) return;
  for (const [label, p] of Object.entries(S.arm.objects)) {
    const [x, y] = toCanvas(c, view, p);
    ctx.strokeStyle = label === "laptop" ? "#8ab4f8" : "#f28b82"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.arc(x, y, 10, 0, 2 * Math.PI); ctx.stroke();
    ctx.fillStyle = ctx.strokeStyle; ctx.font = "11px sans-serif"; ctx.fillText(label, x + 12, y + 4);
  }
}

function drawPath(ctx, c, view, pts, color, width) {
  if (!pts || pts.length < 2) return;
  ctx.strokeStyle = color; ctx.lineWidth = width; ctx.beginPath();
  pts.forEach((p, i) => { const [x, y] = toCanvas(c, view, p); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
  ctx.stroke();
  const [sx, sy] = toCanvas(c, view, pts[0]);
  ctx.fillStyle = color; ctx.beginPath(); ctx.arc(sx, sy, 3, 0, 2 * Math.PI); ctx.fill();
}

function drawTraces(ctx, c, view) {
  if (!S) return;
  for (const t of S.traces) if (t.feature === S.feature) drawPath(ctx, c, view, t.ee, "rgba(255,255,255,.55)", 1.5);
  if (S.recording || S.live.length) drawPath(ctx, c, view, S.live, "#ff4d4f", 3);
}

let drag = null;  // {canvas, start: [a, b], at: [a, b]}

function drawScene(id) {
  const c = $(id), ctx = c.getContext("2d"), view = VIEW[id];
  grid(ctx, c, view); drawObjects(ctx, c, view); drawTraces(ctx, c, view);
  if (!S || !S.arm) return;
  const links = [[0, 0, 0], ...S.arm.links];
  ctx.strokeStyle = "#c8ccd2"; ctx.lineWidth = 4; ctx.beginPath();
  links.forEach((p, i) => { const [x, y] = toCanvas(c, view, p); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
  ctx.stroke();
  const [ex, ey] = toCanvas(c, view, S.arm.ee);
  ctx.fillStyle = "#ffd35c"; ctx.beginPath(); ctx.arc(ex, ey, 7, 0, 2 * Math.PI); ctx.fill();
  if (drag && drag.canvas === id) {
    const [gx, gy] = toCanvas(c, view, target3(drag));
    ctx.strokeStyle = "#ffd35c"; ctx.setLineDash([4, 4]); ctx.beginPath(); ctx.moveTo(ex, ey); ctx.lineTo(gx, gy); ctx.stroke();
    ctx.setLineDash([]); ctx.beginPath(); ctx.arc(gx, gy, 7, 0, 2 * Math.PI); ctx.stroke();
  }
}

const fieldCache = {};  // canvas id -> {key, canvas}: the scatter is drawn once per field version

function drawField(id, which) {
  const c = $(id), ctx = c.getContext("2d"), view = VIEW.top;
  const f = S && fields[S.feature];
  const key = `${S && S.feature}:${f ? f.version : -1}:${f && f[which] ? 1 : 0}`;
  if (!fieldCache[id] || fieldCache[id].key !== key) {
    const off = document.createElement("canvas"); off.width = c.width; off.height = c.height;
    const o = off.getContext("2d");
    grid(o, off, view);
    if (f && f[which]) {
      const order = f.points.map((p, i) => i).sort((i, j) => f.points[i][2] - f.points[j][2]);
      for (const i of order) {
        const [x, y] = toCanvas(off, view, f.points[i]);
        o.fillStyle = viridis(f[which][i]); o.fillRect(x - 2, y - 2, 4, 4);
      }
    } else {
      o.fillStyle = "#777"; o.font = "13px sans-serif";
      o.fillText(!f ? "loading the field…" : which === "learned" ? "not trained yet: record traces, then Train"
                 : "no ground truth for this feature", 20, 30);
    }
    fieldCache[id] = {key, canvas: off};
  }
  ctx.clearRect(0, 0, c.width, c.height);
  ctx.drawImage(fieldCache[id].canvas, 0, 0);
  drawObjects(ctx, c, view); drawTraces(ctx, c, view);
  c.dataset.drawn = f && f[which] ? String(f.points.length) : "0";
}

function target3(d) {
  const p = S.arm.ee.slice(), view = VIEW[d.canvas];
  let da = d.at[0] - d.start[0], db = d.at[1] - d.start[1];
  if (d.axis) { if (Math.abs(da) > Math.abs(db)) db = 0; else da = 0; }
  p[view.a] = d.origin[view.a] + da; p[view.b] = d.origin[view.b] + db;
  return p;
}

// --- rendering the state ---------------------------------------------------------------------------
let renderQueued = false;
function scheduleRender() {  // at most once per animation frame, however fast states arrive
  if (renderQueued) return;
  renderQueued = true;
  requestAnimationFrame(() => { renderQueued = false; render(); });
}

function render() {
  if (!S) return;
  const cfg = S.config || {};
  $("session").textContent = cfg.session ? "session " + cfg.session : "";
  if (cfg.viewer_url && $("viewer-box").hidden) { $("viewer-box").hidden = false; $("viewer").src = cfg.viewer_url; }
  $("online").hidden = !S.online;
  const status = $("status");
  status.textContent = S.recording ? `● recording ${S.feature}` : `ready: ${S.feature}`;
  status.className = "status " + (S.recording ? "recording" : "idle");
  $("record").classList.toggle("on", S.recording);
  $("record").disabled = S.recording; $("stop").disabled = !S.recording;
  const sel = $("feature");
  if ([...sel.options].map((o) => o.value).join() !== S.features.join()) {
    sel.innerHTML = S.features.map((f) => `<option>${f}</option>`).join("");
  }
  sel.value = S.feature; sel.disabled = S.recording;
  $("count").textContent = S.count;
  for (const k of ["v0", "vn"]) {
    if (document.activeElement !== $(k)) $(k).value = S[k];
    $(k + "-out").textContent = Number(S[k]).toFixed(2);
  }
  const list = $("traces");
  const html = S.traces.map((t) => `<li data-id="${t.id}"><span>${t.id} <small>v0 ${t.v0.toFixed(2)} → vn ${t.vn.toFixed(2)}, ${t.n} states</small></span>`
                                  + `<button data-delete="${t.id}" title="delete ${t.id}">delete</button></li>`).join("");
  if (list.dataset.html !== html) { list.innerHTML = html; list.dataset.html = html; }
  const p = S.progress[S.feature], m = S.models[S.feature];
  $("progress").textContent = p ? (p.phase === "training" ? `training: epoch ${p.epoch}/${p.epochs}` : p.phase) : "";
  $("model").textContent = m ? `${S.feature} v${m.version} from ${m.n_traces} traces` + (m.mse_norm != null ? `, MSE_norm ${m.mse_norm.toFixed(3)} vs the ground truth (0 perfect, 1 untrained)` : "") : "";
  $("field-name").textContent = S.feature;
  $("field-info").textContent = m ? `v${m.version}` : "";
  if (S.arm) {
    const e = S.arm.ee;
    $("arm-info").textContent = `hand at (${e.map((v) => v.toFixed(3)).join(", ")}) m, sim ${S.arm.sim_time.toFixed(1)} s` + (S.undo ? `, ${S.undo} moves to undo` : "");
    renderJoints();
  }
  const q = S.query;
  $("query").hidden = !(q && q.open);
  if (q && q.open) $("query-text").textContent = `${q.message} (${q.n_traces} traces)`;
  if (S.reward) $("reward").textContent = `${S.reward.phase}: features ${S.reward.features.map((f, i) => `${f} ${S.reward.weights[i]}`).join(", ")}`;
  const ev = $("events"), evHtml = S.events.slice().reverse().map((e) => `<li class="${e.level}">${e.text}</li>`).join("");
  if (ev.dataset.html !== evHtml) { ev.innerHTML = evHtml; ev.dataset.html = evHtml; }
  loadField();
  drawScene("top"); drawScene("side"); drawField("learned", "learned"); drawField("truth", "truth");
}

let fieldLoading = null;
function loadField() {
  const f = S.feature, want = (S.field_version || {})[f] || 0, have = fields[f];
  if (fieldLoading === f + ":" + want || (have && have.version === want)) return;
  fieldLoading = f + ":" + want;
  fetch(`api/field?feature=${encodeURIComponent(f)}` + (TOKEN ? "&token=" + encodeURIComponent(TOKEN) : ""))
    .then((r) => r.json()).then((d) => { if (!d.error) { fields[f] = d; scheduleRender(); } fieldLoading = null; })
    .catch(() => { fieldLoading = null; });
}

function renderJoints() {
  const box = $("joints");
  if (!box.children.length) {
    box.innerHTML = S.arm.q.map((v, i) => `<label>joint ${i + 1}<input type="range" min="-3.14" max="3.14" step="0.01" data-joint="${i}"><output></output></label>`).join("");
    box.querySelectorAll("input").forEach((el) => el.addEventListener("change", () => send("joint", {index: +el.dataset.joint, value: +el.value})));
  }
  box.querySelectorAll("input").forEach((el, i) => {
    if (document.activeElement !== el) el.value = S.arm.q[i];
    el.nextElementSibling.textContent = S.arm.q[i].toFixed(2);
  });
}

// --- the person's input --------------------------------------------------------------------------
const KEYS = {w: "x+", s: "x-", a: "y+", d: "y-", q: "z+", e: "z-", ArrowUp: "x+", ArrowDown: "x-", ArrowLeft: "y+",
              ArrowRight: "y-", PageUp: "z+", PageDown: "z-", i: "rx+", k: "rx-", j: "ry+", l: "ry-", u: "rz+", o: "rz-"};
const AXIS = {x: 0, y: 1, z: 2};

function jogVector() {
  const v = [0, 0, 0], w = [0, 0, 0];
  for (const h of held) {
    const rot = h[0] === "r", ax = AXIS[rot ? h[1] : h[0]], sign = h.endsWith("+") ? 1 : -1;
    (rot ? w : v)[ax] += sign;
  }
  return {v: v.map((x) => Math.max(-1, Math.min(1, x))), w: w.map((x) => Math.max(-1, Math.min(1, x)))};
}

setInterval(() => {
  const pad = readGamepad();
  if (held.size || pad) {
    const j = held.size ? jogVector() : {v: [0, 0, 0], w: [0, 0, 0]};
    if (pad) for (let k = 0; k < 3; k++) j.v[k] = Math.max(-1, Math.min(1, j.v[k] + pad[k]));
    const msg = {v: j.v, fine};
    if (j.w.some((x) => x)) msg.w = j.w;
    send("jog", msg);
  }
}, 100);

let padButtons = [];
function readGamepad() {  // left stick: x/y, right stick vertical: z; A record, Y stop & save, B discard, X undo
  const pads = navigator.getGamepads ? [...navigator.getGamepads()].filter(Boolean) : [];
  if (!pads.length) return null;
  const g = pads[0], dz = (x) => (Math.abs(x) < 0.15 ? 0 : x);
  const pressed = g.buttons.map((b) => b.pressed);
  const edge = (i) => pressed[i] && !padButtons[i];
  if (edge(0)) send("record"); if (edge(3)) send("stop"); if (edge(1)) send("discard"); if (edge(2)) send("undo");
  padButtons = pressed;
  const v = [-dz(g.axes[1] || 0), -dz(g.axes[0] || 0), -dz(g.axes[3] || 0)];
  return v.some((x) => x) ? v : null;
}

function typing(ev) { return ["INPUT", "SELECT", "TEXTAREA"].includes(ev.target.tagName) && ev.target.type !== "range"; }

document.addEventListener("keydown", (ev) => {
  if (typing(ev)) return;
  fine = ev.shiftKey;
  const key = ev.key.length === 1 ? ev.key.toLowerCase() : ev.key;
  if (KEYS[key]) { held.add(KEYS[key]); ev.preventDefault(); return; }
  if (ev.repeat) return;
  if (key === "r") send("record");
  else if (key === "Enter") send("stop");
  else if (key === "Escape") send("discard");
  else if (key === "z") send("undo");
  else if (key === "t") send("train");
  else return;
  ev.preventDefault();
});
document.addEventListener("keyup", (ev) => {
  fine = ev.shiftKey;
  const key = ev.key.length === 1 ? ev.key.toLowerCase() : ev.key;
  if (KEYS[key]) held.delete(KEYS[key]);
});
window.addEventListener("blur", () => held.clear());

document.querySelectorAll("[data-jog]").forEach((b) => {
  b.addEventListener("pointerdown", () => held.add(b.dataset.jog));
  for (const e of ["pointerup", "pointerleave"]) b.addEventListener(e, () => held.delete(b.dataset.jog));
});
$("record").onclick = () => send("record");
$("stop").onclick = () => send("stop");
$("discard").onclick = () => send("discard");
$("undo").onclick = () => send("undo");
$("train").onclick = () => send("train");
$("feature").onchange = (ev) => send("feature", {name: ev.target.value});
$("name-feature").onclick = () => { const n = $("new-feature").value.trim(); if (n) send("feature", {name: n}); };
for (const k of ["v0", "vn"]) $(k).addEventListener("input", (ev) => send("labels", {[k]: +ev.target.value}));
$("traces").addEventListener("click", (ev) => { const id = ev.target.dataset.delete; if (id) send("delete", {trace: id}); });
$("start-task").onclick = () => send("start_task");
$("force").addEventListener("input", (ev) => { $("force-out").textContent = ev.target.value; });
document.querySelectorAll("[data-push]").forEach((b) => {
  b.onclick = () => send("push", {direction: b.dataset.push.split(",").map(Number), force: +$("force").value});
});

for (const id of ["top", "side"]) {
  const c = $(id), view = VIEW[id];
  const at = (ev) => { const r = c.getBoundingClientRect(); return fromCanvas(c, view, ev.clientX - r.left, ev.clientY - r.top); };
  c.addEventListener("pointerdown", (ev) => {
    if (!S || !S.arm) return;
    const [ex, ey] = toCanvas(c, view, S.arm.ee), r = c.getBoundingClientRect();
    if (Math.hypot(ev.clientX - r.left - ex, ev.clientY - r.top - ey) > 14) return;
    drag = {canvas: id, start: at(ev), at: at(ev), origin: S.arm.ee.slice(), axis: ev.shiftKey};
    c.setPointerCapture(ev.pointerId);
  });
  c.addEventListener("pointermove", (ev) => { if (drag && drag.canvas === id) { drag.at = at(ev); drag.axis = ev.shiftKey; scheduleRender(); } });
  c.addEventListener("pointerup", () => {
    if (!drag || drag.canvas !== id) return;
    const p = target3(drag); drag = null;
    send("move_to", {x: p[0], y: p[1], z: p[2]});
  });
}

// The keys reach this page only while it has the focus: not while the embedded 3D viewer has it.
setInterval(() => {
  const ok = document.hasFocus() && document.activeElement !== $("viewer");
  $("keys").textContent = ok ? "keys: on" : "keys: off (click outside the 3D viewer)";
  $("keys").className = "conn" + (ok ? " ok" : "");
  if (!ok) held.clear();
}, 300);

connect();
