// The grainctl dashboard: plain JavaScript over the daemon's API (/api, see /docs).
"use strict";

const TOKEN_KEY = "grainctl.token";
const TERMINAL = new Set(["completed", "aborted", "fault", "estopped", "interrupted"]);
const METHODS = {
  manipulate: [
    ["grain", "grain: learned model, image actions"],
    ["grain-plus", "grain-plus: summed distance to targets"],
    ["grain-plan", "grain-plan: chance of placing every obstacle, two digs ahead"],
    ["vector", "vector: learned model, vector actions"],
    ["baseline", "baseline: dig at the location nearest the target"],
  ],
  collect: [
    ["", "drawn as the paper's proportions"],
    ["same_location", "same_location"],
    ["same_start", "same_start"],
    ["vary_both", "vary_both"],
  ],
};
const MAX_LOG = 300;
// the Task menu's labels; the menu offers the tasks the rig runs (status.tasks)
const TASK_LABELS = {
  single: "single: one obstacle, one target",
  sequential: "sequential: one obstacle, two targets in turn",
  multi: "multi: four obstacles",
  unseen: "unseen: a star-shaped obstacle",
  quadruped: "quadruped: three obstacles, front legs",
};
const SVG_NS = "http://www.w3.org/2000/svg";

const $ = (id) => document.getElementById(id);

let status = null; // the last GET /api/status
let geometry = null; // GET /api/camera/geometry: pixel <-> slope cm homographies
let placed = []; // [{kind: "target" | "obstacle", x_cm, y_cm}]
let imageBusy = false;
let imageAgain = false;
let viewTab = "slope"; // the view shown: "slope" (GET /api/camera/slope.png) or "camera"
let slopeBusy = false;
let slopeAgain = false;
let lastTrialLogged = ""; // the trial's last logged status: each is logged once
let historyTimer = null; // a history reload due (steps come faster than it is needed)
let tasksShown = ""; // the tasks the Task menu offers now, joined

// --- the API ----------------------------------------------------------------------

class ApiError extends Error {
  constructor(code, message) {
    super(message);
    this.code = code;
  }
}

function token() {
  return sessionStorage.getItem(TOKEN_KEY) || "";
}

function describe(doc, text) {
  const detail = doc && doc.detail !== undefined ? doc.detail : text;
  if (Array.isArray(detail)) {
    // FastAPI's validation errors: loc names the field
    return detail
      .map((e) => {
        const loc = Array.isArray(e.loc) ? e.loc.filter((p) => p !== "body").join(".") : "";
        return (loc ? loc + ": " : "") + (e.msg || JSON.stringify(e));
      })
      .join("; ");
  }
  return typeof detail === "string" ? detail : JSON.stringify(detail);
}

async function api(method, path, body) {
  const headers = {};
  if (method !== "GET") {
    if (!token()) {
      $("token").focus();
      throw new ApiError(401, "enter the API token first");
    }
    headers.Authorization = "Bearer " + token();
  }
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const r = await fetch(path, {
    method,
    headers,
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const text = await r.text();
  let doc = null;
  try {
    doc = text ? JSON.parse(text) : null;
  } catch (_) {
    doc = null;
  }
  if (!r.ok) {
    if (r.status === 401) $("token").focus();
    const what = r.status === 401 ? "token rejected" : describe(doc, text);
    throw new ApiError(r.status, what);
  }
  return doc;
}

function say(text, isError) {
  const m = $("message");
  m.textContent = text;
  m.classList.toggle("error", Boolean(isError));
}

async function act(label, fn) {
  try {
    const out = await fn();
    say(label + ": done", false);
    return out;
  } catch (err) {
    say(label + ": " + (err.code ? err.code + " " : "") + err.message, true);
    return null;
  }
}

// --- slope cm <-> pixels ------------------------------------------------------------

function apply(h, x, y) {
  const w = h[2][0] * x + h[2][1] * y + h[2][2];
  return [(h[0][0] * x + h[0][1] * y + h[0][2]) / w, (h[1][0] * x + h[1][1] * y + h[1][2]) / w];
}

async function loadGeometry() {
  try {
    geometry = await api("GET", "/api/camera/geometry");
  } catch (err) {
    geometry = null;
  }
  if (geometry && geometry.slope_view) {
    const sv = geometry.slope_view;
    $("slope-overlay").setAttribute("viewBox", `0 0 ${sv.width} ${sv.height}`);
    $("slope").width = sv.width;
    $("slope").height = sv.height;
  }
  if (geometry) {
    $("overlay").setAttribute("viewBox", `0 0 ${geometry.width} ${geometry.height}`);
    $("depth").width = geometry.width;
    $("depth").height = geometry.height;
  }
  drawOverlay();
}

function svg(name, attrs, text) {
  const el = document.createElementNS(SVG_NS, name);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, String(v));
  if (text !== undefined) el.textContent = text;
  return el;
}

function drawOverlay() {
  drawSlopeOverlay();
  const o = $("overlay");
  o.replaceChildren();
  if (!geometry || !geometry.slope_to_pixel) return;
  const h = geometry.slope_to_pixel;
  for (const g of geometry.grid || []) {
    o.appendChild(svg("circle", { cx: g.px, cy: g.py, r: 2.5, class: "grid" }));
  }
  for (const region of (geometry.workspace && geometry.workspace.regions) || []) {
    const [u0, v0, u1, v1] = region;
    const pts = [[u0, v0], [u1, v0], [u1, v1], [u0, v1]].map(([u, v]) => apply(h, u, v));
    o.appendChild(svg("polygon", { points: pts.map((p) => p.join(",")).join(" "), class: "workspace" }));
  }
  placedIndices().forEach(({ p, n }) => {
    const [x, y] = apply(h, p.x_cm, p.y_cm);
    if (p.kind === "target") {
      o.appendChild(svg("rect", { x: x - 6, y: y - 6, width: 12, height: 12, class: "target" }));
    } else {
      o.appendChild(svg("circle", { cx: x, cy: y, r: 10, class: "obstacle" }));
    }
    o.appendChild(svg("text", { x: x + 9, y: y - 8, class: "label" }, String(n)));
  });
}

function placedIndices() {
  const count = { target: 0, obstacle: 0 };
  return placed.map((p) => ({ p, n: count[p.kind]++ }));
}

// --- placing targets and obstacles ------------------------------------------------------

function place(kind, x, y) {
  placed.push({ kind, x_cm: Math.round(x * 100) / 100, y_cm: Math.round(y * 100) / 100 });
  renderPlaced();
  refreshImage(); // the view as it is now: an ended trial's drawings are gone
}

function renderPlaced() {
  const ul = $("placed");
  ul.replaceChildren();
  placedIndices().forEach(({ p, n }, i) => {
    const li = document.createElement("li");
    li.textContent = `${p.kind} ${n}: (${p.x_cm.toFixed(2)}, ${p.y_cm.toFixed(2)}) cm `;
    const rm = document.createElement("button");
    rm.type = "button";
    rm.textContent = "Remove";
    rm.setAttribute("aria-label", `Remove ${p.kind} ${n}`);
    rm.addEventListener("click", () => {
      placed.splice(i, 1);
      renderPlaced();
    });
    li.appendChild(rm);
    ul.appendChild(li);
  });
  drawOverlay();
}

function onViewClick(ev) {
  if (!geometry || !geometry.pixel_to_slope) {
    say("the camera is not calibrated: there is no pixel to slope map yet", true);
    return;
  }
  const r = $("depth").getBoundingClientRect();
  const px = ((ev.clientX - r.left) * geometry.width) / r.width;
  const py = ((ev.clientY - r.top) * geometry.height) / r.height;
  const [x, y] = apply(geometry.pixel_to_slope, px, py);
  const kind = document.querySelector("input[name=place]:checked").value;
  place(kind, x, y);
  say(`${kind} placed at (${x.toFixed(2)}, ${y.toFixed(2)}) cm`, false);
}

// --- the slope view: rectified, slope cm <-> pixels is an affine map -----------------------

function drawSlopeOverlay() {
  const o = $("slope-overlay");
  o.replaceChildren();
  const sv = geometry && geometry.slope_view;
  if (!sv) return;
  const k = sv.px_per_cm;
  placedIndices().forEach(({ p, n }) => {
    const [x, y] = apply(sv.slope_to_pixel, p.x_cm, p.y_cm);
    if (p.kind === "target") {
      // the success distance: 2.5 cm
      o.appendChild(svg("rect", { x: x - 2.5 * k, y: y - 2.5 * k, width: 5 * k, height: 5 * k, class: "target" }));
    } else {
      o.appendChild(svg("circle", { cx: x, cy: y, r: 2.5 * k, class: "obstacle" }));
    }
    o.appendChild(svg("text", { x: x + 2.5 * k + 3, y: y - 2.5 * k, class: "label" }, String(n)));
  });
}

function onSlopeClick(ev) {
  const sv = geometry && geometry.slope_view;
  if (!sv) {
    say("no slope geometry yet", true);
    return;
  }
  const r = $("slope").getBoundingClientRect();
  const px = ((ev.clientX - r.left) * sv.width) / r.width;
  const py = ((ev.clientY - r.top) * sv.height) / r.height;
  const [x, y] = apply(sv.pixel_to_slope, px, py);
  const kind = document.querySelector("input[name=place]:checked").value;
  place(kind, x, y);
  say(`${kind} placed at (${x.toFixed(2)}, ${y.toFixed(2)}) cm`, false);
}

function showTab(name) {
  viewTab = name;
  $("slope-view").hidden = name !== "slope";
  $("view").hidden = name !== "camera";
  $("tab-slope").setAttribute("aria-selected", String(name === "slope"));
  $("tab-camera").setAttribute("aria-selected", String(name === "camera"));
  refreshImage();
}

function refreshSlope() {
  if (slopeBusy) {
    slopeAgain = true;
    return;
  }
  slopeBusy = true;
  $("slope").src = "/api/camera/slope.png?t=" + Date.now();
}

function slopeDone(ok) {
  slopeBusy = false;
  $("view-note").textContent = ok ? "" : "no camera frame yet";
  if (slopeAgain) {
    slopeAgain = false;
    refreshSlope();
  }
}

// --- a trial's page: its steps, trajectory plot and video ------------------------------------

function pos(list) {
  return (list || []).map((o) => `${o.id} ${fmt(o)}`).join(", ");
}

async function showTrial(id) {
  let t;
  try {
    t = await api("GET", `/api/trials/${id}`);
  } catch (err) {
    say(`trial ${id}: ${err.message}`, true);
    return;
  }
  $("trial-detail").hidden = false;
  $("detail-title").textContent = `Trial ${t.id}`;
  let outcome = t.status;
  if (t.status === "completed") outcome = t.success ? "success" : "no success";
  $("detail-summary").textContent =
    `${t.kind} ${t.method}${t.task ? " " + t.task : ""}: ${outcome}` +
    `${t.reason ? " (" + t.reason + ")" : ""}, ${steps(t.excavations)}`;
  const have = t.steps.length > 0;
  $("detail-media").hidden = !have;
  $("detail-plot").hidden = !have;
  if (have) {
    $("detail-media").href = `/api/trials/${t.id}/media`;
    $("detail-plot").src = `/api/trials/${t.id}/plot.png?steps=${t.steps.length}`;
  }
  const tbody = $("detail-steps");
  tbody.replaceChildren();
  for (const s of t.steps) {
    const dig = s.action === null || s.action === undefined ? "final" : String(s.action);
    tbody.appendChild(
      row([s.index, dig, pos(s.obstacles_before), pos(s.obstacles_after), pos(s.predicted), s.why]),
    );
  }
}

// --- the depth view -------------------------------------------------------------------

function refreshImage() {
  if (viewTab === "slope") {
    refreshSlope();
    return;
  }
  if (imageBusy) {
    imageAgain = true;
    return;
  }
  imageBusy = true;
  $("depth").src = "/api/camera/depth.png?t=" + Date.now();
}

function imageDone(ok) {
  imageBusy = false;
  $("view-note").textContent = ok ? "" : "no camera frame yet";
  if (imageAgain) {
    imageAgain = false;
    refreshImage();
  }
}

// --- status ---------------------------------------------------------------------------

function running() {
  return Boolean(status && (status.state === "running" || status.state === "awaiting_reset"));
}

function renderStatus() {
  if (!status) return;
  const s = $("state");
  s.textContent = status.state;
  s.dataset.state = status.state;
  $("reason").textContent = status.reason || "";
  const tr = status.trial;
  $("start").disabled = status.state !== "idle";
  $("abort").disabled = !(tr && tr.id !== null);
  $("continue").disabled = !(tr && tr.awaiting_reset);
  $("reset").disabled = !(status.state === "fault" || status.state === "estopped");
  $("trial-now").textContent = tr
    ? `Trial ${tr.id ?? "(starting)"}: ${tr.kind} ${tr.method}${tr.task ? " " + tr.task : ""}, ` +
      `${tr.status}, ${steps(tr.excavations)}`
    : "No trial under way.";
  fillTasks(status.tasks);
  const tbody = $("devices");
  tbody.replaceChildren();
  for (const [name, d] of Object.entries(status.devices || {})) {
    const detail = [];
    if (d.fault) detail.push("fault: " + d.fault);
    else if (status.last_fault && status.last_fault[name]) {
      detail.push("last fault: " + status.last_fault[name]);
    }
    if (d.homed !== undefined) detail.push(d.homed ? "homed" : "not homed");
    if (d.position_rev !== undefined && d.position_rev !== null) {
      detail.push(`${Number(d.position_rev).toFixed(3)} rev`);
    }
    if (d.frames !== undefined) detail.push(`${d.frames} frames`);
    tbody.appendChild(row([name, d.state, detail.join(", ")], d.fault ? "fault" : ""));
  }
  const g = status.gantry_position_mm;
  $("gantry").textContent = g
    ? `Gantry at (${g.map((v) => Number(v).toFixed(1)).join(", ")}) mm. ` +
      `Backend ${status.backend}, mode ${status.mode}.`
    : `Backend ${status.backend}, mode ${status.mode}.`;
}

// excavations, as the history and the live trial count them (the final look is none)
function steps(n) {
  const k = Number(n) || 0;
  return `${k} ${k === 1 ? "step" : "steps"}`;
}

function fillTasks(tasks) {
  if (!Array.isArray(tasks) || tasks.join(",") === tasksShown) return;
  tasksShown = tasks.join(",");
  const sel = $("task");
  const was = sel.value;
  sel.replaceChildren();
  for (const t of tasks) {
    const o = document.createElement("option");
    o.value = t;
    o.textContent = TASK_LABELS[t] || t;
    sel.appendChild(o);
  }
  if (tasks.includes(was)) sel.value = was;
}

function historySoon() {
  if (historyTimer !== null) return;
  historyTimer = setTimeout(() => {
    historyTimer = null;
    loadHistory();
  }, 1000);
}

function row(cells, cls) {
  const tr = document.createElement("tr");
  if (cls) tr.className = cls;
  for (const c of cells) {
    const td = document.createElement("td");
    td.textContent = c === null || c === undefined ? "" : String(c);
    tr.appendChild(td);
  }
  return tr;
}

async function loadStatus() {
  try {
    status = await api("GET", "/api/status");
    renderStatus();
  } catch (err) {
    $("state").textContent = "unreachable";
    $("state").dataset.state = "unknown";
  }
}

// the history filter row as query parameters ("" when nothing is chosen)
function historyQuery() {
  const q = new URLSearchParams();
  for (const name of ["status", "method", "task"]) {
    const value = $("filter-" + name).value.trim();
    if (value) q.set(name, value);
  }
  return q.toString();
}

function onHistoryFilter() {
  const q = historyQuery();
  $("export-csv").href = "/api/trials/export?format=csv" + (q ? "&" + q : "");
  loadHistory();
}

async function loadHistory() {
  let doc;
  try {
    const q = historyQuery();
    doc = await api("GET", "/api/trials?limit=20" + (q ? "&" + q : ""));
  } catch (err) {
    return;
  }
  const tbody = $("history");
  tbody.replaceChildren();
  for (const t of doc.trials) {
    let outcome = t.reason || "";
    if (t.status === "completed") {
      outcome = (t.success ? "success" : "no success") + (t.reason ? ` (${t.reason})` : "");
    }
    const started = t.started_at ? new Date(t.started_at * 1000).toLocaleString() : "";
    const tr = row(
      [t.id, t.kind, t.method, t.task, t.status, outcome, steps(t.excavations), started],
      "status-" + t.status,
    );
    tr.dataset.trial = String(t.id);
    tbody.appendChild(tr);
  }
}

// --- events ---------------------------------------------------------------------------

function fmt(xy) {
  return `(${Number(xy.x_cm).toFixed(1)}, ${Number(xy.y_cm).toFixed(1)})`;
}

function log(text, cls) {
  const ol = $("log");
  const li = document.createElement("li");
  li.textContent = text;
  if (cls) li.className = cls;
  ol.appendChild(li);
  while (ol.children.length > MAX_LOG) ol.removeChild(ol.firstChild);
  ol.scrollTop = ol.scrollHeight;
}

function stepText(s) {
  const parts = [`trial ${s.trial_id} step ${s.index}:`];
  if (s.action === null || s.action === undefined) {
    parts.push("final observation;");
  } else {
    const at = s.action_pos_mm ? ` at (${s.action_pos_mm.map((v) => v.toFixed(1)).join(", ")}) mm` : "";
    parts.push(`action ${s.action}${at};`);
  }
  const seen = s.action === null || s.action === undefined ? s.obstacles_before : s.obstacles_after;
  parts.push("obstacles " + ((seen || []).map((o) => `${o.id} ${fmt(o)}`).join(", ") || "none"));
  if (s.predicted && s.predicted.length) {
    parts.push("; predicted " + s.predicted.map((p) => `${p.id} ${fmt(p)}`).join(", "));
  }
  return parts.join(" ") + " cm" + (s.why ? ` (${s.why})` : "");
}

function connectEvents() {
  const es = new EventSource("/api/events");
  es.onopen = () => {
    $("stream").textContent = "";
  };
  es.onerror = () => {
    $("stream").textContent = "(event stream lost, reconnecting)";
  };
  es.addEventListener("status", (ev) => {
    status = JSON.parse(ev.data);
    renderStatus();
  });
  es.addEventListener("state", (ev) => {
    const d = JSON.parse(ev.data);
    if (status) {
      status.state = d.state;
      status.reason = d.reason;
      renderStatus();
    }
    log(`state ${d.state}${d.reason ? ": " + d.reason : ""}`, "ev-state");
    loadStatus();
    refreshImage();
  });
  es.addEventListener("trial", (ev) => {
    const t = JSON.parse(ev.data);
    if (status) {
      status.trial = TERMINAL.has(t.status) ? null : t;
      renderStatus();
    }
    const what = t.awaiting_reset ? "awaiting reset" : t.status;
    const key = `${t.id} ${what}`;
    if ((TERMINAL.has(t.status) || t.awaiting_reset) && key !== lastTrialLogged) {
      lastTrialLogged = key;
      const end = t.status === "completed" ? (t.success ? " (success)" : " (no success)") : "";
      log(`trial ${t.id} ${what}${end}${t.reason ? ": " + t.reason : ""}`, "ev-trial");
    }
    loadHistory();
  });
  es.addEventListener("step", (ev) => {
    const s = JSON.parse(ev.data);
    log(stepText(s), "ev-step");
    if (status && status.trial && status.trial.id === s.trial_id) {
      status.trial.step = s.index + 1;
      if (s.action !== null && s.action !== undefined) {
        status.trial.excavations = (status.trial.excavations || 0) + 1;
      }
      renderStatus();
    }
    historySoon();
    refreshImage();
  });
  // the stream resumed (the browser sends Last-Event-ID) but some events were not kept
  es.addEventListener("lost", () => {
    loadStatus();
    loadHistory();
  });
  // the trial queue changed (queue.js)
  es.addEventListener("queue", () => {
    if (typeof loadQueue === "function") loadQueue();
  });
  es.addEventListener("fault", (ev) => {
    const f = JSON.parse(ev.data);
    log(`fault ${f.device}: ${f.reason}`, "ev-fault");
    loadStatus();
  });
}

// --- commands -------------------------------------------------------------------------

function fillMethods() {
  const kind = $("kind").value;
  const sel = $("method");
  sel.replaceChildren();
  for (const [value, text] of METHODS[kind]) {
    const o = document.createElement("option");
    o.value = value;
    o.textContent = text;
    sel.appendChild(o);
  }
  $("task").disabled = kind !== "manipulate";
}

function intField(id) {
  const v = $(id).value.trim();
  return v === "" ? undefined : Number.parseInt(v, 10);
}

function trialBody() {
  const kind = $("kind").value;
  // kind and method always named (a collection's "" draws its group: null)
  const body = { kind, method: $("method").value || null };
  const maxSteps = intField("max-steps");
  if (maxSteps !== undefined) body.max_steps = maxSteps;
  const seed = intField("seed");
  if (seed !== undefined) body.seed = seed;
  const targets = placed.filter((p) => p.kind === "target");
  const obstacles = placed.filter((p) => p.kind === "obstacle");
  if (kind === "manipulate") {
    body.task = $("task").value;
    // the sequential task's targets all belong to obstacle 0 (p, then q)
    const seq = body.task === "sequential";
    if (targets.length) {
      body.targets = targets.map((t, i) => ({ id: seq ? 0 : i, x_cm: t.x_cm, y_cm: t.y_cm }));
    }
  }
  if (obstacles.length) body.obstacles = obstacles.map((o) => ({ x_cm: o.x_cm, y_cm: o.y_cm }));
  return body;
}

async function startTrial(ev) {
  ev.preventDefault();
  const body = trialBody();
  if (body.kind === "collect" && placed.some((p) => p.kind === "target")) {
    say("start: a collect trial takes no targets (clear them or place obstacles)", true);
    return;
  }
  const out = await act("start", () => api("POST", "/api/trials", body));
  if (out) {
    say(`trial ${out.id} started`, false);
    placed = [];
    renderPlaced();
    loadStatus();
  }
}

async function estop() {
  const out = await act("e-stop", () => api("POST", "/api/estop"));
  if (out) {
    status = out;
    renderStatus();
  }
}

function wire() {
  $("token").value = token();
  $("token-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    sessionStorage.setItem(TOKEN_KEY, $("token").value.trim());
    say(token() ? "token set" : "token cleared", false);
  });
  $("estop").addEventListener("click", estop);
  $("trial-form").addEventListener("submit", startTrial);
  $("abort").addEventListener("click", () => {
    const t = status && status.trial;
    if (t && t.id !== null) act(`abort trial ${t.id}`, () => api("POST", `/api/trials/${t.id}/abort`));
  });
  $("continue").addEventListener("click", () => {
    const t = status && status.trial;
    if (t && t.id !== null) {
      act(`continue trial ${t.id}`, () => api("POST", `/api/trials/${t.id}/continue`));
    }
  });
  $("reset").addEventListener("click", async () => {
    const out = await act("clear fault", () => api("POST", "/api/reset"));
    if (out) {
      status = out;
      renderStatus();
    }
  });
  $("kind").addEventListener("change", fillMethods);
  $("view").addEventListener("click", onViewClick);
  $("slope-view").addEventListener("click", onSlopeClick);
  $("tab-slope").addEventListener("click", () => showTab("slope"));
  $("tab-camera").addEventListener("click", () => showTab("camera"));
  $("slope").addEventListener("load", () => slopeDone(true));
  $("slope").addEventListener("error", () => slopeDone(false));
  $("history").addEventListener("click", (ev) => {
    const tr = ev.target.closest("tr[data-trial]");
    if (tr) showTrial(Number(tr.dataset.trial));
  });
  $("point-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const kind = document.querySelector("input[name=place]:checked").value;
    place(kind, Number($("point-x").value), Number($("point-y").value));
  });
  $("clear-placed").addEventListener("click", () => {
    placed = [];
    renderPlaced();
  });
  $("history-filter").addEventListener("change", onHistoryFilter);
  $("history-filter").addEventListener("submit", (ev) => {
    ev.preventDefault();
    onHistoryFilter();
  });
  $("depth").addEventListener("load", () => imageDone(true));
  $("depth").addEventListener("error", () => imageDone(false));
}

function main() {
  fillMethods();
  wire();
  connectEvents();
  loadStatus();
  loadHistory();
  loadGeometry();
  refreshImage();
  let tick = 0;
  setInterval(() => {
    tick += 1;
    // every second while a trial runs, every 5 s otherwise
    if (running() || tick % 5 === 0) refreshImage();
    if (tick % 2 === 0) loadStatus();
    if (!geometry || !geometry.pixel_to_slope) {
      if (tick % 5 === 0) loadGeometry();
    }
  }, 1000);
}

document.addEventListener("DOMContentLoaded", main);
