// The dashboard's Queue panel: the trial queue (/api/queue), over app.js's helpers
// ($, api, act, say, row, trialBody); app.js calls loadQueue() on the "queue" event.
"use strict";

const QUEUE_DONE_SHOWN = 10; // finished entries listed, newest first
let queueBusy = false;

function listOf(text) {
  return text
    .split(",")
    .map((p) => p.trim())
    .filter((p) => p !== "");
}

// "1, 2, 5-8" -> [1, 2, 5, 6, 7, 8]; null when it is not such a list
function seedsOf(text) {
  const out = [];
  for (const part of listOf(text)) {
    const m = /^(\d+)(?:\s*-\s*(\d+))?$/.exec(part);
    if (!m) return null;
    const lo = Number(m[1]);
    const hi = m[2] === undefined ? lo : Number(m[2]);
    if (hi < lo || hi - lo >= 1000) return null;
    for (let s = lo; s <= hi; s += 1) out.push(s);
  }
  return out.length ? out : null;
}

function requestText(r) {
  const parts = [r.kind, r.method || "plan"];
  if (r.task) parts.push(r.task);
  if (r.seed !== undefined) parts.push(`seed ${r.seed}`);
  if (r.max_steps !== undefined) parts.push(`max ${r.max_steps} steps`);
  return parts.join(" ");
}

function queueRow(e, done) {
  const outcome = e.status === "completed" ? "" : e.reason || "";
  const tr = row(
    [e.id, e.status, requestText(e.request || {}), e.trial_id ?? "", outcome, ""],
    "status-" + e.status,
  );
  tr.dataset.entry = String(e.id);
  if (!done && e.status === "pending") {
    const cell = tr.lastChild;
    const next = document.createElement("button");
    next.type = "button";
    next.textContent = "Run next";
    next.setAttribute("aria-label", `Run entry ${e.id} next`);
    next.addEventListener("click", () =>
      queueAct(`move entry ${e.id}`, () => api("POST", `/api/queue/${e.id}/move`, { position: 0 })),
    );
    const rm = document.createElement("button");
    rm.type = "button";
    rm.textContent = "Remove";
    rm.setAttribute("aria-label", `Remove entry ${e.id}`);
    rm.addEventListener("click", () =>
      queueAct(`remove entry ${e.id}`, () => api("DELETE", `/api/queue/${e.id}`)),
    );
    cell.append(next, " ", rm);
  }
  return tr;
}

function renderQueue(q) {
  const s = $("queue-state");
  s.textContent = q.state;
  s.dataset.state = q.state;
  $("queue-reason").textContent = q.reason || "";
  $("queue-pause").disabled = q.paused;
  $("queue-resume").disabled = !q.paused;
  $("queue").replaceChildren(...q.entries.map((e) => queueRow(e, false)));
  $("queue-done").replaceChildren(...(q.done || []).map((e) => queueRow(e, true)));
}

async function loadQueue() {
  if (queueBusy) return;
  queueBusy = true;
  try {
    renderQueue(await api("GET", `/api/queue?done=${QUEUE_DONE_SHOWN}`));
  } catch (err) {
    $("queue-state").textContent = "unavailable";
    $("queue-state").dataset.state = "unknown";
  } finally {
    queueBusy = false;
  }
}

async function queueAct(label, fn) {
  const out = await act(label, fn);
  loadQueue();
  return out;
}

function batchBody() {
  const kind = $("batch-kind").value;
  const methods = listOf($("batch-methods").value);
  const batch = { kind, methods: methods.length ? methods : [null] };
  if (kind === "manipulate") batch.tasks = listOf($("batch-tasks").value);
  const seeds = seedsOf($("batch-seeds").value);
  batch.seeds = seeds === null ? $("batch-seeds").value : seeds; // refused by the daemon
  const repeats = intField("batch-repeats");
  if (repeats !== undefined) batch.repeats = repeats;
  const maxSteps = intField("batch-max-steps");
  if (maxSteps !== undefined) batch.max_steps = maxSteps;
  return batch;
}

async function queueBatch(ev) {
  ev.preventDefault();
  const out = await queueAct("queue batch", () => api("POST", "/api/queue", { batch: batchBody() }));
  if (out) say(`queued ${out.entries.length} trials; queue ${out.state}`, false);
}

async function queueTrial() {
  const out = await queueAct("queue trial", () => api("POST", "/api/queue", { trials: [trialBody()] }));
  if (out) say(`queued entry ${out.entries[0].id}; queue ${out.state}`, false);
}

function queueMain() {
  $("batch-form").addEventListener("submit", queueBatch);
  $("queue-add").addEventListener("click", queueTrial);
  $("queue-pause").addEventListener("click", () => queueAct("pause queue", () => api("POST", "/api/queue/pause")));
  $("queue-resume").addEventListener("click", () =>
    queueAct("resume queue", () => api("POST", "/api/queue/resume")),
  );
  loadQueue();
  // the queue's own changes come as events; a hold by the rig's state shows here
  setInterval(loadQueue, 2000);
}

document.addEventListener("DOMContentLoaded", queueMain);
