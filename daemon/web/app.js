// focusd web client: tap to focus, a virtual aperture, strokes for freeform depth of field.
// Plain ES module, no build step. Talks to focusd.daemon.http (see docs/web.md).

const $ = (sel) => document.querySelector(sel);
const ui = {
  status: $("#status"), capture: $("#capture"), jobs: $("#jobs"), login: $("#login"),
  token: $("#token"), stage: $("#stage"), photo: $("#photo"), overlay: $("#overlay"),
  ink: $("#ink"), busy: $("#busy"), aperture: $("#aperture"), apertureValue: $("#aperture-value"),
  brush: $("#brush"), brushValue: $("#brush-value"), strength: $("#strength"),
  strengthValue: $("#strength-value"), overlayKind: $("#overlay-kind"), undo: $("#undo"),
  clear: $("#clear"), final: $("#final"), download: $("#download"), info: $("#info"),
};

// Stroke colours of the paper's Figure 13: defocus red, focus blue, pilot green.
const INK = { defocus: "rgba(232,66,12,.55)", focus: "rgba(42,110,245,.55)", pilot: "rgba(35,166,68,.6)" };
const MAX_POINTS_PER_STROKE = 400;

const state = {
  job: null,        // job id being edited
  info: null,       // its session info (size, optics)
  focus: null,      // [x, y] full-resolution pixels, or null (all in focus)
  strokes: [],      // [{kind, points, radius_px, strength}]
  drawing: null,    // the stroke being drawn
  tool: "focus",
  latest: null,     // last render summary shown
  latestFinal: null,
  previewBusy: false, previewAgain: false, finalSeq: 0,
  awaiting: null,   // job id of a capture started here
  lastStatus: null, // the last status event (they come only when the status changes)
  editable: null,   // job id -> editable (from the last listing)
};
window.focusd = state; // for debugging (and the browser tests)

// -- HTTP ------------------------------------------------------------------------------------
class ApiError extends Error {
  constructor(status, message) { super(message); this.status = status; }
}

async function api(method, path, body) {
  const opts = { method, headers: {}, credentials: "same-origin" };
  if (method === "POST") {
    opts.headers["Content-Type"] = "application/json";
    opts.body = JSON.stringify(body ?? {});
  }
  const resp = await fetch(path, opts);
  let doc = null;
  try { doc = await resp.json(); } catch { doc = { ok: false, error: `HTTP ${resp.status}` }; }
  if (resp.status === 401) showLogin();
  if (!resp.ok) throw new ApiError(resp.status, doc.error || `HTTP ${resp.status}`);
  return doc;
}

function say(text) { ui.info.textContent = text; }
let working = 0; // operations in flight (previews, finals and session openings overlap)
function busy(on) { working = Math.max(0, working + (on ? 1 : -1)); ui.busy.hidden = working === 0; }

function showLogin() { ui.login.hidden = false; }
ui.login.addEventListener("submit", async (ev) => {
  ev.preventDefault();
  try {
    await api("POST", "/api/login", { token: ui.token.value.trim() });
    ui.login.hidden = true;
    start();
  } catch (err) { say(err.message); }
});

// -- aperture: slider position -> virtual f-number (or flip factor without optics) ----------
function apertureRequest() {
  const s = Number(ui.aperture.value) / 100;
  const info = state.info;
  if (info && info.physical) {
    // from the stack's own f-number (left) to 1/16 of it (right): 4 stops shallower
    const n = info.f_number * Math.pow(2, -4 * s);
    return { f_number: Math.round(n * 1000) / 1000 };
  }
  return { k: Math.round(3 * s * 100) / 100 };
}
function showAperture() {
  const a = apertureRequest();
  ui.apertureValue.textContent = a.f_number !== undefined ? `f/${a.f_number.toFixed(2)}` : `k = ${a.k}`;
}

function renderBody(quality) {
  const body = { quality, strokes: state.strokes };
  if (state.focus) Object.assign(body, { focus: state.focus }, apertureRequest());
  return body;
}

// -- rendering -----------------------------------------------------------------------------
function show(result) {
  state.latest = result;
  ui.photo.src = result.image;
  ui.photo.dataset.render = result.render;
  ui.photo.dataset.quality = result.quality;
  const focus = result.focus_dpt != null ?
    `focus ${result.focus_dpt.toFixed(2)} dpt (${result.focus_dpt > 0 ? (1 / result.focus_dpt).toFixed(2) + " m" : "∞"})` :
    result.focus_index != null ? `focus at slice ${result.focus_index.toFixed(1)}` : "all in focus";
  say(`${result.quality} ${result.mode}, ${focus}; ${result.width}×${result.height}; ` +
      `server ${(result.server_s * 1000).toFixed(0)} ms`);
  if (result.quality === "final") {
    state.latestFinal = result;
    ui.download.href = `${result.image}?download=1`;
    ui.download.hidden = false;
    document.body.dataset.finalRender = result.render;
  }
  refreshOverlay();
}

async function preview() {
  if (!state.job) return;
  if (state.previewBusy) { state.previewAgain = true; return; } // the latest edit wins
  state.previewBusy = true;
  busy(true);
  try {
    do {
      state.previewAgain = false;
      const result = await api("POST", `/api/jobs/${state.job}/render`, renderBody("preview"));
      if (!state.previewAgain) show(result);
    } while (state.previewAgain);
  } catch (err) {
    say(`preview failed: ${err.message}`);
  } finally {
    state.previewBusy = false;
    busy(false);
  }
}

async function renderFinal() {
  if (!state.job) return;
  const seq = ++state.finalSeq;
  ui.final.disabled = true;
  busy(true);
  say("rendering final (halo-free, full size)…");
  try {
    const result = await api("POST", `/api/jobs/${state.job}/render`, renderBody("final"));
    if (seq === state.finalSeq) show(result);
  } catch (err) {
    say(`final render failed: ${err.message}`);
  } finally {
    ui.final.disabled = false;
    busy(false);
  }
}

function refreshOverlay() {
  const kind = ui.overlayKind.value;
  const r = state.latest;
  let src = null;
  if (kind === "depth" && state.job) {
    // a prepared job: the depth map in the paper's grey levels; view-only: the job's own file
    src = state.info ? `/api/jobs/${state.job}/maps/depth.png` : `/api/jobs/${state.job}/files/depth.png`;
  }
  if (kind === "defocus" && r) src = r.defocus;
  if (kind === "markup" && r && r.markup) src = r.markup;
  ui.overlay.hidden = !src;
  // white = sharp / unspecified: multiply leaves the photo visible under white
  ui.overlay.classList.toggle("multiply", kind !== "depth");
  if (src && ui.overlay.getAttribute("src") !== src) ui.overlay.src = src;
}

// -- strokes and taps ------------------------------------------------------------------------
function toImage(ev) {
  const rect = ui.ink.getBoundingClientRect();
  const w = state.info.width, h = state.info.height;
  const x = Math.min(w - 1, Math.max(0, ((ev.clientX - rect.left) / rect.width) * w));
  const y = Math.min(h - 1, Math.max(0, ((ev.clientY - rect.top) / rect.height) * h));
  return [Math.round(x * 10) / 10, Math.round(y * 10) / 10];
}

function brushRadius() {
  // the slider is in screen pixels; strokes are in image pixels
  const rect = ui.ink.getBoundingClientRect();
  return Math.max(1, Number(ui.brush.value) * state.info.width / Math.max(rect.width, 1));
}

function drawInk() {
  const ctx = ui.ink.getContext("2d");
  ctx.clearRect(0, 0, ui.ink.width, ui.ink.height);
  const all = state.drawing ? [...state.strokes, state.drawing] : state.strokes;
  for (const s of all) {
    ctx.strokeStyle = ctx.fillStyle = INK[s.kind];
    ctx.lineWidth = 2 * s.radius_px;
    ctx.lineCap = ctx.lineJoin = "round";
    ctx.beginPath();
    s.points.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
    if (s.points.length === 1) { ctx.arc(s.points[0][0], s.points[0][1], s.radius_px, 0, 2 * Math.PI); ctx.fill(); }
    else ctx.stroke();
  }
  if (state.focus) {
    const [x, y] = state.focus, r = Math.max(6, state.info.width / 60);
    ctx.strokeStyle = "#fff"; ctx.lineWidth = Math.max(1.5, r / 4);
    ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.moveTo(x - 2 * r, y); ctx.lineTo(x - r, y);
    ctx.moveTo(x + r, y); ctx.lineTo(x + 2 * r, y); ctx.stroke();
  }
}

ui.ink.addEventListener("pointerdown", (ev) => {
  if (!state.info) return;
  ev.preventDefault();
  ui.ink.setPointerCapture(ev.pointerId);
  const p = toImage(ev);
  if (state.tool === "focus") { state.focus = p; drawInk(); preview(); return; }
  const kind = state.tool === "sharpen" ? "focus" : state.tool;
  state.drawing = { kind, points: [p], radius_px: Math.round(brushRadius() * 10) / 10,
                    strength: Number(ui.strength.value) / 100 };
  drawInk();
});
ui.ink.addEventListener("pointermove", (ev) => {
  const s = state.drawing;
  if (!s) return;
  const p = toImage(ev), last = s.points[s.points.length - 1];
  // keep points a third of a brush radius apart: smooth enough, few points to send
  if (Math.hypot(p[0] - last[0], p[1] - last[1]) < s.radius_px / 3) return;
  if (s.points.length < MAX_POINTS_PER_STROKE) s.points.push(p);
  drawInk();
});
function endStroke() {
  if (!state.drawing) return;
  state.strokes.push(state.drawing);
  state.drawing = null;
  drawInk();
  preview();
}
ui.ink.addEventListener("pointerup", endStroke);
ui.ink.addEventListener("pointercancel", endStroke);

for (const radio of document.querySelectorAll('input[name="tool"]')) {
  radio.addEventListener("change", () => { state.tool = radio.value; ui.stage.dataset.tool = radio.value; });
}
ui.aperture.addEventListener("input", () => { showAperture(); if (state.focus) preview(); });
ui.brush.addEventListener("input", () => { ui.brushValue.textContent = `${ui.brush.value} px`; });
ui.strength.addEventListener("input", () => { ui.strengthValue.textContent = `${ui.strength.value} %`; });
ui.overlayKind.addEventListener("change", refreshOverlay);
ui.undo.addEventListener("click", () => { state.strokes.pop(); drawInk(); preview(); });
ui.clear.addEventListener("click", () => { state.strokes = []; state.focus = null; drawInk(); preview(); });
ui.final.addEventListener("click", renderFinal);

// -- jobs ------------------------------------------------------------------------------------
async function refreshJobs(select) {
  const list = await api("GET", "/api/jobs");
  const jobs = [...list.active.filter((j) => j.editable), ...list.jobs.slice().reverse()];
  const current = state.job;
  state.editable = Object.fromEntries(jobs.map((j) => [j.job, j.editable]));
  ui.jobs.replaceChildren(...jobs.map((j) => {
    const o = document.createElement("option");
    o.value = j.job;
    o.textContent = `${j.job} (${j.status || j.state}${j.editable ? "" : ", view only"})`;
    return o;
  }));
  if (!jobs.length) ui.jobs.replaceChildren(new Option("no jobs yet", ""));
  const target = select || current || (jobs.find((j) => j.editable) || jobs[0] || {}).job;
  if (target && target !== current && jobs.some((j) => j.job === target)) {
    ui.jobs.value = target;
    await openJob(target);
  } else if (current) ui.jobs.value = current;
}

// Editing controls are off for jobs whose stack was not kept.
function editing(on) {
  for (const el of [$("#toolset"), ui.aperture, ui.brush, ui.strength, ui.undo, ui.clear, ui.final]) {
    el.disabled = !on;
  }
}

// A job whose stack was not kept: show its all-in-focus file, nothing to edit.
async function viewJob(job) {
  editing(false);
  const doc = await api("GET", `/api/jobs/${job}`);
  const files = (doc.doc && doc.doc.files) || [];
  const name = ["allfocus.jpg", "allfocus.png", "allfocus.tif"].find((f) => files.includes(f));
  if (!name) { say(`job ${job} (${doc.status}) has no all-in-focus image`); return; }
  ui.photo.removeAttribute("width"); ui.photo.removeAttribute("height");
  ui.photo.src = `/api/jobs/${job}/files/${name}` + (name.endsWith(".jpg") ? "" : "?w=1600");
  ui.photo.dataset.quality = "file";
  ui.download.href = `/api/jobs/${job}/files/${name}`;
  ui.download.hidden = false;
  say(`job ${job}: view only; its stack was not kept (set outputs.save_stack = true to edit ` +
      "older jobs; the last capture is always editable)");
}

async function openJob(job) {
  state.job = job; state.info = null; state.focus = null; state.strokes = [];
  state.latest = state.latestFinal = null;
  ui.download.hidden = true;
  document.body.dataset.job = job;
  delete document.body.dataset.ready;
  ui.ink.getContext("2d").clearRect(0, 0, ui.ink.width, ui.ink.height);
  refreshOverlay();
  if (state.editable && state.editable[job] === false) {
    try { await viewJob(job); } catch (err) { say(err.message); }
    return;
  }
  busy(true);
  say(`preparing ${job} (alignment and depth, once)…`);
  try {
    const info = await api("POST", `/api/jobs/${job}/session`);
    if (state.job !== job) return;
    state.info = info;
    editing(true);
    ui.ink.width = info.width; ui.ink.height = info.height;
    ui.photo.width = info.width; ui.photo.height = info.height;
    showAperture();
    drawInk();
    document.body.dataset.ready = job;
    await renderFinal();
  } catch (err) {
    say(`cannot edit ${job}: ${err.message}`);
  } finally { busy(false); }
}
ui.jobs.addEventListener("change", () => ui.jobs.value && openJob(ui.jobs.value));

ui.capture.addEventListener("click", async () => {
  ui.capture.disabled = true;
  try {
    const job = await api("POST", "/api/capture");
    state.awaiting = job.job;
    say(`capture ${job.job} started`);
    // status events come only when the status changes: the one saying this job is done may
    // have arrived before this reply did
    if (state.lastStatus) awaitedDone(state.lastStatus);
  } catch (err) { say(`capture refused: ${err.message}`); }
  finally { ui.capture.disabled = false; }
});

// -- progress events ---------------------------------------------------------------------------
function onStatus(doc) {
  state.lastStatus = doc;
  const cur = doc.current;
  ui.status.textContent = cur && cur.frames ? `job ${cur.job}: sweeping ${cur.frames}` : doc.status_text;
  awaitedDone(doc);
}

// Open the capture started here once a status shows it done (or say how it failed).
function awaitedDone(doc) {
  if (!state.awaiting) return;
  const done = (doc.recent || []).find((j) => j.job === state.awaiting && j.state === "done");
  if (!done) return;
  const job = state.awaiting;
  state.awaiting = null;
  if (done.status === "ok") refreshJobs(job).catch((e) => say(e.message));
  else say(`capture ${job}: ${done.status}${done.error ? " (" + done.error + ")" : ""}`);
}

function listen() {
  const events = new EventSource("/api/events");
  events.addEventListener("status", (ev) => onStatus(JSON.parse(ev.data)));
  events.addEventListener("session", (ev) => {
    const d = JSON.parse(ev.data);
    if (d.job === state.job && d.stage !== "ready") say(`preparing ${d.job}: ${d.stage} ${Math.round(100 * d.fraction)} %`);
  });
  events.addEventListener("render", (ev) => {
    const d = JSON.parse(ev.data);
    if (d.job === state.job && d.quality === "final" && d.stage !== "done") say(`final render: ${d.stage}…`);
  });
  events.onerror = () => { ui.status.textContent = "reconnecting…"; };
}

async function start() {
  try {
    const status = await api("GET", "/api/status");
    onStatus(status);
    listen();
    await refreshJobs();
  } catch (err) {
    if (err.status !== 401) say(err.message);
  }
}
start();
