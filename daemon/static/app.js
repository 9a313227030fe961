// Sublayer dashboard. Plain JS, no libraries: the daemon runs next to a printer with no internet.
// Data: GET /api/status once, then the /api/events WebSocket (status <= 4/s, layer and log
// events); layer geometry from GET /api/layers/{n}. History for the charts is kept here.
"use strict";

const $ = (id) => document.getElementById(id);
const TOKEN_KEY = "sublayer.token";
const HISTORY_S = 300;          // seconds of buffer / rate history on the charts
const TIMING_LAYERS = 120;      // layers on the per-layer timing chart

const state = {
  status: null,
  history: [],                  // {t, buffer, rate}
  timing: new Map(),            // n -> {proc, print}
  logs: new Map(),              // level|message -> time last shown
  viewLayer: null, fetching: false, wantLayer: null, layer: null,
  ws: null, retry: 1000,
};

// ------------------------------------------------------------------ token

let tokenWaiters = [];
function token() { return localStorage.getItem(TOKEN_KEY) || ""; }

function askToken(reason) {
  $("token-reason").textContent = reason;
  $("token-box").hidden = false;
  $("token-input").focus();
  return new Promise((resolve) => tokenWaiters.push(resolve));
}

$("token-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  localStorage.setItem(TOKEN_KEY, $("token-input").value.trim());
  $("token-input").value = "";
  $("token-box").hidden = true;
  const waiters = tokenWaiters; tokenWaiters = [];
  waiters.forEach((w) => w());
});

// fetch with the token; asks for it (once, then kept in localStorage) when the daemon says 401/403
async function api(method, path, body, headers) {
  for (;;) {
    const h = Object.assign({}, headers || {});
    if (token()) h["X-Api-Key"] = token();
    const resp = await fetch(path, { method, body, headers: h, cache: "no-store" });
    if (resp.status !== 401 && resp.status !== 403) return resp;
    localStorage.removeItem(TOKEN_KEY);
    await askToken(resp.status === 403 ? "Wrong token; enter the daemon's API token"
                                       : "The daemon asks for its API token (api.token, or api.state_dir/token)");
  }
}

async function errorText(resp) {
  try { const j = await resp.json(); return j.message || j.error || resp.statusText; }
  catch (e) { return resp.status + " " + resp.statusText; }
}

// ------------------------------------------------------------------ live connection

function setPill(el, text, ok) {
  el.textContent = text;
  el.dataset.state = ok === null ? "connecting" : (ok ? "ok" : "bad");
}

async function connect() {
  setPill($("ws-state"), "connecting…", null);
  try {
    const resp = await api("GET", "/api/status");   // also asks for the token if reads need it
    if (!resp.ok) throw new Error(await errorText(resp));
    applyStatus(await resp.json(), Date.now() / 1000);
  } catch (e) {
    return reconnectLater();
  }
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const q = token() ? "?token=" + encodeURIComponent(token()) : "";
  const ws = new WebSocket(proto + "//" + location.host + "/api/events" + q);
  state.ws = ws;
  ws.onopen = () => { state.retry = 1000; setPill($("ws-state"), "live", true); };
  ws.onmessage = (ev) => {
    let msg; try { msg = JSON.parse(ev.data); } catch (e) { return; }
    if (msg.type === "status" || msg.type === "hello") applyStatus(msg.status, msg.time);
    else if (msg.type === "layer") addTiming(msg);
    else if (msg.type === "log") addLog(msg);
  };
  ws.onclose = () => { if (state.ws === ws) { state.ws = null; reconnectLater(); } };
}

function reconnectLater() {
  setPill($("ws-state"), "reconnecting…", false);
  setTimeout(connect, state.retry);
  state.retry = Math.min(state.retry * 2, 8000);
}

// ------------------------------------------------------------------ status

const fmt = (v, d = 0) => (v === null || v === undefined || Number.isNaN(v)) ? "–" : Number(v).toFixed(d);

function applyStatus(s, time) {
  if (!s) return;
  state.status = s;
  const host = s.host || {}, printer = s.printer || {}, job = s.job || {}, c = s.counters || {};
  setPill($("host-state"), "host " + (host.connected ? "connected" : "waiting"), !!host.connected);
  setPill($("printer-state"), "printer " + (printer.connected ? (printer.state || "connected") : "offline"), !!printer.connected);

  const jobState = !job.active ? "idle" : (job.paused ? "paused" : "printing");
  $("job-state").textContent = jobState;
  const n = job.layer, total = job.layers_total;
  $("layer-counter").textContent = (n === null || n === undefined ? "–" : n) + " / " + (total || "–");
  $("progress-bar").style.width = (total && n !== null && n !== undefined) ? Math.min(100, 100 * n / total) + "%" : "0%";
  const mesh = job.mesh;
  $("job-mesh").textContent = mesh ? (mesh.name || "loaded") + " · " + (job.transform || "auto") : "none (layers pass through)";
  $("job-lines").textContent = fmt(job.lines_sent) + " / " + fmt(job.lines_acked) + "  (received " + fmt(job.lines_received) + ")";
  $("job-buffer").textContent = fmt(job.buffer_lines) + " lines · " + fmt(job.buffer_layers) + " layers";
  $("job-rate").textContent = fmt(c.lines_per_s, 1);
  $("btn-pause").textContent = job.paused ? "Resume" : "Pause";

  renderTemps(printer.temperatures || {});
  renderCounters(c);
  if (s.last_layer) addTiming(s.last_layer);
  (s.log || []).forEach(addLog);

  state.history.push({ t: time || Date.now() / 1000, buffer: job.buffer_lines, rate: c.lines_per_s });
  const cut = state.history[state.history.length - 1].t - HISTORY_S;
  while (state.history.length && state.history[0].t < cut) state.history.shift();
  drawHistory();

  const want = (n !== null && n !== undefined) ? n : (s.last_layer ? s.last_layer.n : null);
  if (want !== null && want !== undefined) requestLayer(want);
}

function renderTemps(temps) {
  const body = $("temps").tBodies[0];
  body.textContent = "";
  for (const [sensor, r] of Object.entries(temps)) {
    let actual = r, target = null;
    if (Array.isArray(r)) { actual = r[0]; target = r[1]; }
    else if (r && typeof r === "object") { actual = r.actual; target = r.target; }
    const tr = body.insertRow();
    tr.insertCell().textContent = sensor;
    tr.insertCell().textContent = fmt(actual, 1) + " °C";
    tr.insertCell().textContent = target === null || target === undefined ? "" : "→ " + fmt(target, 0) + " °C";
  }
  if (!body.rows.length) body.insertRow().insertCell().textContent = "no readings yet";
}

function fillKv(dl, pairs) {
  dl.textContent = "";
  for (const [k, v] of pairs) {
    const dt = document.createElement("dt"); dt.textContent = k;
    const dd = document.createElement("dd"); dd.textContent = v;
    dl.append(dt, dd);
  }
}

function renderCounters(c) {
  const reasons = Object.entries(c.passed_reasons || {}).map(([r, k]) => r + " " + k).join(", ");
  fillKv($("counters"), [
    ["Layers processed", fmt(c.layers_processed)],
    ["Layers passed", fmt(c.layers_passed) + (reasons ? " (" + reasons + ")" : "")],
    ["Resends", fmt(c.resends)],
    ["Errors", fmt(c.errors)],
  ]);
}

function addTiming(l) {
  if (!l || l.n === undefined || l.n === null) return;
  if (state.timing.size && l.n < Math.max(...state.timing.keys()) - 1) state.timing.clear();  // a new job
  state.timing.set(l.n, { proc: l.processing_time, print: l.print_time });
  while (state.timing.size > TIMING_LAYERS) state.timing.delete(state.timing.keys().next().value);
  const ms = (v) => v === null || v === undefined ? "–" : (1000 * v).toFixed(1) + " ms";
  fillKv($("last-layer"), [
    ["Last layer", l.n + (l.passed ? " (passed: " + (l.reason || "?") + ")" : "")],
    ["Processing / print", ms(l.processing_time) + " / " + fmt(l.print_time, 1) + " s"],
    ["Vertices moved", fmt(l.vertices_displaced) + (l.vertices ? " of " + l.vertices : "")],
    ["Max |Δz|", fmt(l.max_abs_delta, 3) + " mm"],
    ["Ordering", ms(l.ordering_time)],
    ["Seams / ploughs", fmt(l.seams) + " / " + fmt(l.ploughs)],
  ]);
  drawTiming();
}

function addLog(e) {
  if (!e || !e.message) return;
  // the same entry arrives as a "log" event and again in the next status' log: one line
  const key = (e.level || "info") + "|" + e.message;
  const seen = state.logs.get(key);
  if (seen !== undefined && Math.abs(seen - (e.time || 0)) < 3) return;
  state.logs.delete(key);
  state.logs.set(key, e.time || 0);
  while (state.logs.size > 200) state.logs.delete(state.logs.keys().next().value);
  const li = document.createElement("li");
  li.className = e.level || "info";
  const t = document.createElement("time");
  t.textContent = e.time ? new Date(e.time * 1000).toLocaleTimeString() : "";
  li.append(t, document.createTextNode((e.level || "info") + ": " + e.message));
  const list = $("log");
  list.prepend(li);
  while (list.children.length > 200) list.lastChild.remove();
}

// ------------------------------------------------------------------ canvas helpers

function fitCanvas(canvas) {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(canvas.clientWidth * dpr));
  const h = Math.max(1, Math.round(canvas.clientHeight * dpr));
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, canvas.clientWidth, canvas.clientHeight);
  return { ctx, w: canvas.clientWidth, h: canvas.clientHeight };
}

// series: [{points: [[x, y]], color}]; opts: {xmin, xmax, log, xlabel, ylabel}
function drawChart(canvas, series, opts) {
  const { ctx, w, h } = fitCanvas(canvas);
  const pad = { l: 44, r: 6, t: 6, b: 16 };
  const tf = opts.log ? (v) => Math.log10(Math.max(v, 1e-4)) : (v) => v;
  let ymin = Infinity, ymax = -Infinity;
  for (const s of series) for (const [, y] of s.points) {
    if (y === null || y === undefined || !isFinite(y)) continue;
    ymin = Math.min(ymin, tf(y)); ymax = Math.max(ymax, tf(y));
  }
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillStyle = "#9aa3ad";
  if (!isFinite(ymin)) { ctx.fillText("no data yet", pad.l, h / 2); return; }
  if (!opts.log) ymin = Math.min(0, ymin);
  if (ymax - ymin < 1e-9) ymax = ymin + 1;
  const X = (x) => pad.l + (x - opts.xmin) / Math.max(opts.xmax - opts.xmin, 1e-9) * (w - pad.l - pad.r);
  const Y = (y) => h - pad.b - (tf(y) - ymin) / (ymax - ymin) * (h - pad.t - pad.b);
  ctx.strokeStyle = "#2c323a"; ctx.lineWidth = 1;
  ctx.beginPath(); ctx.moveTo(pad.l, pad.t); ctx.lineTo(pad.l, h - pad.b); ctx.lineTo(w - pad.r, h - pad.b); ctx.stroke();
  const label = (v) => opts.log ? Number(Math.pow(10, v).toPrecision(2)).toString() : Number(v.toPrecision(3)).toString();
  ctx.fillText(label(ymax), 2, pad.t + 9);
  ctx.fillText(label(ymin), 2, h - pad.b);
  ctx.fillText(opts.xlabel[0], pad.l, h - 3);
  const right = opts.xlabel[1];
  ctx.fillText(right, w - pad.r - ctx.measureText(right).width, h - 3);
  for (const s of series) {
    ctx.strokeStyle = s.color; ctx.lineWidth = 1.6;
    ctx.beginPath();
    let pen = false;
    for (const [x, y] of s.points) {
      if (y === null || y === undefined || !isFinite(y)) { pen = false; continue; }
      if (pen) ctx.lineTo(X(x), Y(y)); else ctx.moveTo(X(x), Y(y));
      pen = true;
    }
    ctx.stroke();
    const last = s.points[s.points.length - 1];       // a lone sample still shows
    if (last && last[1] !== null && last[1] !== undefined && isFinite(last[1])) {
      ctx.fillStyle = s.color;
      ctx.beginPath(); ctx.arc(X(last[0]), Y(last[1]), 2.5, 0, 2 * Math.PI); ctx.fill();
    }
  }
}

function drawHistory() {
  const hist = state.history;
  if (!hist.length) return;
  const now = hist[hist.length - 1].t;
  const o = { xmin: now - HISTORY_S, xmax: now, xlabel: ["−5 min", "now"] };
  drawChart($("chart-buffer"), [{ points: hist.map((p) => [p.t, p.buffer]), color: "#58a6ff" }], o);
  drawChart($("chart-rate"), [{ points: hist.map((p) => [p.t, p.rate]), color: "#3fb950" }], o);
}

function drawTiming() {
  const ns = [...state.timing.keys()].sort((a, b) => a - b);
  if (!ns.length) return;
  const pts = (k) => ns.map((n) => [n, state.timing.get(n)[k]]);
  drawChart($("chart-timing"), [{ points: pts("print"), color: "#58a6ff" }, { points: pts("proc"), color: "#f0883e" }],
            { xmin: ns[0], xmax: Math.max(ns[ns.length - 1], ns[0] + 1), log: true,
              xlabel: ["layer " + ns[0], "layer " + ns[ns.length - 1]] });
}

// ------------------------------------------------------------------ the layer from above

const BINS = 10;   // colour steps each side of zero
function deltaColor(f) {          // f in [-1, 1]: blue (lower) - light grey (0) - red (higher)
  const a = Math.min(1, Math.abs(f));
  const lo = [225, 228, 232], hi = f < 0 ? [59, 130, 246] : [239, 68, 68];
  const c = lo.map((v, i) => Math.round(v + (hi[i] - v) * a));
  return "rgb(" + c.join(",") + ")";
}

function requestLayer(n) {
  state.wantLayer = n;
  if (state.fetching || n === state.viewLayer) return;
  state.fetching = true;
  api("GET", "/api/layers/" + n).then(async (resp) => {
    if (resp.ok) { state.layer = await resp.json(); state.viewLayer = n; drawLayer(); }
    else state.viewLayer = n;   // not kept (e.g. passed through before a mesh): keep the last drawing
  }).catch(() => {}).finally(() => {
    state.fetching = false;
    if (state.wantLayer !== state.viewLayer) requestLayer(state.wantLayer);
  });
}

function drawLayer() {
  const d = state.layer;
  const { ctx, w, h } = fitCanvas($("layer-canvas"));
  if (!d) return;
  $("layer-title").textContent = d.n + " · z " + fmt(d.z, 2) + " mm" + (d.passed ? " · passed through" : "");
  const all = [...(d.before || []), ...(d.after || [])];
  let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
  for (const path of all) for (const p of path) {
    x0 = Math.min(x0, p[0]); x1 = Math.max(x1, p[0]); y0 = Math.min(y0, p[1]); y1 = Math.max(y1, p[1]);
  }
  if (!isFinite(x0)) { ctx.fillStyle = "#9aa3ad"; ctx.fillText("layer has no extrusion", 10, 20); return; }
  let maxd = 0;
  for (const row of d.delta || []) for (const v of row) if (isFinite(v)) maxd = Math.max(maxd, Math.abs(v));
  // the scale spans what anti-aliasing can do, +-h/2, when the layer height is known
  const last = (state.status && state.status.last_layer) || {};
  const layerH = d.height || (d.stats && d.stats.height) || last.height;
  const range = layerH ? layerH / 2 : Math.max(maxd, 0.05);
  const pad = 10, span = Math.max(x1 - x0, y1 - y0, 1e-6);
  const s = Math.min(w - 2 * pad, h - 2 * pad) / span;
  const ox = (w - (x1 - x0) * s) / 2, oy = (h - (y1 - y0) * s) / 2;
  const X = (x) => ox + (x - x0) * s, Y = (y) => h - oy - (y - y0) * s;   // printer Y up
  ctx.lineCap = "round"; ctx.lineJoin = "round";

  ctx.strokeStyle = "rgba(140,150,160,0.35)"; ctx.lineWidth = 1;
  ctx.beginPath();
  for (const path of d.before || []) path.forEach((p, i) => i ? ctx.lineTo(X(p[0]), Y(p[1])) : ctx.moveTo(X(p[0]), Y(p[1])));
  ctx.stroke();

  // one Path2D per colour step: a few strokes instead of one per segment
  const bins = new Map();
  (d.after || []).forEach((path, i) => {
    const dl = (d.delta || [])[i] || [];
    for (let j = 1; j < path.length; j++) {
      const v = ((dl[j - 1] || 0) + (dl[j] || 0)) / 2;
      const b = Math.max(-BINS, Math.min(BINS, Math.round(v / range * BINS)));
      if (!bins.has(b)) bins.set(b, new Path2D());
      const p2 = bins.get(b);
      p2.moveTo(X(path[j - 1][0]), Y(path[j - 1][1]));
      p2.lineTo(X(path[j][0]), Y(path[j][1]));
    }
  });
  ctx.lineWidth = Math.max(1.2, Math.min(4, 0.8 * s * 0.5));
  for (const b of [...bins.keys()].sort((a, c) => Math.abs(a) - Math.abs(c))) {
    ctx.strokeStyle = deltaColor(b / BINS);
    ctx.stroke(bins.get(b));
  }
  drawLegend(range);
}

function drawLegend(range) {
  const { ctx, w, h } = fitCanvas($("legend-canvas"));
  for (let i = 0; i < w; i++) { ctx.fillStyle = deltaColor((i / (w - 1)) * 2 - 1); ctx.fillRect(i, 0, 1, h); }
  $("legend-min").textContent = "−" + range.toFixed(2);
  $("legend-max").textContent = "+" + range.toFixed(2);
}

// ------------------------------------------------------------------ actions

async function jobAction(action) {
  const msg = $("job-msg");
  msg.className = "msg"; msg.textContent = action + "…";
  try {
    const resp = await api("POST", "/api/job", JSON.stringify({ action }), { "Content-Type": "application/json" });
    if (resp.ok) { msg.className = "msg ok"; msg.textContent = action + ": done"; }
    else { msg.className = "msg bad"; msg.textContent = action + ": " + await errorText(resp); }
  } catch (e) { msg.className = "msg bad"; msg.textContent = action + ": " + e; }
}

$("btn-pause").addEventListener("click", () => {
  const paused = state.status && state.status.job && state.status.job.paused;
  jobAction(paused ? "resume" : "pause");
});
$("btn-flush").addEventListener("click", () => jobAction("flush"));
$("btn-cancel").addEventListener("click", () => {
  if (confirm("Cancel the print? Buffered layers are dropped.")) jobAction("cancel");
});

$("mesh-transform").addEventListener("change", () => { $("mesh-offset").hidden = $("mesh-transform").value !== "offset"; });

$("mesh-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const msg = $("mesh-msg");
  const file = $("mesh-file").files[0];
  if (!file) return;
  let transform = $("mesh-transform").value;
  if (transform === "offset") transform = $("mesh-offset").value.trim();
  msg.className = "msg"; msg.textContent = "uploading " + file.name + "…";
  const q = "?name=" + encodeURIComponent(file.name) + "&transform=" + encodeURIComponent(transform);
  try {
    const resp = await api("PUT", "/api/mesh" + q, file, { "Content-Type": "application/octet-stream" });
    if (resp.ok) {
      const j = await resp.json();
      msg.className = "msg ok"; msg.textContent = "mesh " + j.name + " in use (" + j.transform + ")";
    } else { msg.className = "msg bad"; msg.textContent = "refused: " + await errorText(resp); }
  } catch (e) { msg.className = "msg bad"; msg.textContent = "upload failed: " + e; }
});

$("mesh-clear").addEventListener("click", async () => {
  const resp = await api("DELETE", "/api/mesh");
  $("mesh-msg").className = resp.ok ? "msg ok" : "msg bad";
  $("mesh-msg").textContent = resp.ok ? "mesh cleared: layers pass through" : await errorText(resp);
});

window.addEventListener("resize", () => { drawLayer(); drawHistory(); drawTiming(); });
connect();
