// The page of `fabscan serve`: the scanner's preview, the calibration wizard, the scan and its results.
// Talks to the server only: /api (JSON), /ws/preview (camera frames), /ws/events (jobs and the growing cloud).

const TOKEN = new URLSearchParams(location.search).get("token");
const $ = (id) => document.getElementById(id);
const stats = { loadedAt: performance.now(), previewFrames: 0, cloudUpdates: 0, cloudPoints: 0, cloudTimes: [],
                events: 0, webgl: null, resultPoints: 0, resultFaces: 0 };
window.fabscan = { stats };

function withToken(path) {
  if (!TOKEN) return path;
  return path + (path.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(TOKEN);
}

async function api(method, path, body, raw = false) {
  const opt = { method, headers: { "X-FabScan": "1" } };
  if (body !== undefined) {
    if (raw) opt.body = body;
    else { opt.body = JSON.stringify(body); opt.headers["Content-Type"] = "application/json"; }
  }
  const r = await fetch(withToken(path), opt);
  const ct = r.headers.get("content-type") || "";
  const data = ct.includes("json") ? await r.json() : await r.arrayBuffer();
  if (!r.ok) throw new Error(data.error || `${r.status} ${r.statusText}`);
  return data;
}

function say(text, ok = false) {
  const m = $("message");
  m.textContent = text; m.hidden = !text; m.className = ok ? "ok" : "";
  clearTimeout(say.timer);
  if (text) say.timer = setTimeout(() => { m.hidden = true; }, ok ? 4000 : 12000);
}

async function act(fn) {
  try { return await fn(); } catch (e) { say(e.message); return null; }
}

function socket(path, onMessage, onOpen, wanted = () => true) {
  // reconnects after a drop (the server restarted) while it is wanted; close() ends it for good
  const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}${withToken(path)}`;
  const ws = new WebSocket(url);
  ws.binaryType = "arraybuffer";
  ws.onmessage = onMessage;
  ws.onopen = () => onOpen && onOpen(ws);
  ws.onclose = () => { if (!ws.closedByPage && wanted()) setTimeout(() => socket(path, onMessage, onOpen, wanted), 1000); };
  ws.closeByPage = () => { ws.closedByPage = true; ws.close(); };
  return ws;
}

function esc(s) {
  return String(s ?? "").replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
}

function figuresTable(figs) {
  return Object.entries(figs || {}).map(([k, v]) => `<tr><td>${esc(k)}</td><td>${esc(v)}</td></tr>`).join("");
}

// ---------------------------------------------------------------- binary messages (docs/serve.md)
function parseCloud(buf) {
  const dv = new DataView(buf);
  const magic = String.fromCharCode(...new Uint8Array(buf, 0, 4));
  if (magic !== "FSP1") throw new Error("not a point cloud message");
  const n = dv.getUint32(4, true), flags = dv.getUint32(8, true);
  const positions = new Float32Array(buf.slice(12, 12 + 12 * n));
  const colours = flags & 1 ? new Uint8Array(buf, 12 + 12 * n, 3 * n) : null;
  return { positions, colours, n };
}

function parseMesh(buf) {
  const dv = new DataView(buf);
  const nv = dv.getUint32(4, true), nf = dv.getUint32(8, true), flags = dv.getUint32(12, true);
  let o = 16;
  const vertices = new Float32Array(buf.slice(o, o + 12 * nv)); o += 12 * nv;
  const faces = new Uint32Array(buf.slice(o, o + 12 * nf)); o += 12 * nf;
  const colours = flags & 1 ? new Uint8Array(buf, o, 3 * nv) : null;
  return { vertices, faces, colours };
}

// ---------------------------------------------------------------- viewers (three.js loaded when first needed)
let viewerModule = null;
const viewers = {};
async function viewer(id) {
  if (!viewerModule) viewerModule = await import("./viewer.js");
  if (!viewers[id]) {
    viewers[id] = new viewerModule.Viewer($(id));
    stats.webgl = !!viewers[id].webgl;
  }
  return viewers[id];
}

// ---------------------------------------------------------------- tabs
let currentTab = "scanner";
function showTab(name) {
  currentTab = name;
  document.querySelectorAll("nav button").forEach((b) => b.classList.toggle("active", b.dataset.tab === name));
  document.querySelectorAll(".tab").forEach((s) => { s.hidden = s.id !== `tab-${name}`; });
  updatePreviewSocket();
  if (name === "results") refreshScans();
  if (name === "scan") viewer("scan-view");
}
document.querySelectorAll("nav button").forEach((b) => b.addEventListener("click", () => showTab(b.dataset.tab)));

// ---------------------------------------------------------------- status
let state = null;
async function refreshStatus() {
  const s = await act(() => api("GET", "/api/status"));
  if (!s) return;
  state = s;
  const d = s.device;
  $("device-status").textContent = d.connected
    ? `${d.name} · firmware ${d.firmware} · port ${d.port} · camera ${d.camera}` + (d.board ? ` · board ${d.board}` : "")
    : `${d.name} on ${d.port}: not connected${d.error ? " — " + d.error : ""}`;
  $("device-table").innerHTML = figuresTable({
    device: d.spec, name: d.name, firmware: d.firmware, port: d.port, camera: d.camera,
    "image size": d.image_size ? d.image_size.join(" × ") + " px" : "",
    lasers: (d.lasers || []).map((l) => `${l.id}: ${l.colour}${l.movable ? " (stepper)" : ""}`).join(", "),
    board: d.board || "(none given)", "work folder": s.workdir,
  });
  $("ctl-laser").checked = d.laser_on;
  $("ctl-light").value = d.light;
  if (d.exposure != null && document.activeElement !== $("ctl-exposure")) $("ctl-exposure").value = d.exposure;
  $("ctl-board-wrap").hidden = d.kind !== "sim";
  $("ctl-board").checked = d.board_on_table;
  $("board-wrap").hidden = d.kind === "sim";
  if (d.kind !== "sim" && d.board && !$("board").value) $("board").value = "";
  renderSteps(s.calibration);
  const sel = $("scan-resolution");
  if (!sel.options.length) {
    for (const r of s.resolutions) sel.add(new Option(r, r, r === "normal", r === "normal"));
  }
  const ref = $("reference");
  const keep = ref.value;
  ref.innerHTML = "";
  for (const r of s.references) ref.add(new Option(`${r.name}`, r.name));
  if (keep) ref.value = keep;
  else if (s.references.some((r) => r.name === "cone")) ref.value = "cone";
  $("scan-hint").textContent = s.calibration.ready ? "" : "Calibrate first: the Calibrate page's three steps.";
  $("scan-go").disabled = !s.calibration.ready;
  updateJob(s.job);
  if (!refreshStatus.once && s.job && s.job.kind === "scan" && (s.job.state === "running" || s.job.state === "paused")) {
    showTab("scan");  // the page was opened during a scan: its cloud
  }
  refreshStatus.once = true;
}

// ---------------------------------------------------------------- calibration wizard
const STEP_NAMES = { camera: "1. Camera", laser: "2. Laser", turntable: "3. Turntable" };
function renderSteps(cal) {
  const box = $("steps");
  box.innerHTML = "";
  for (const step of ["camera", "laser", "turntable"]) {
    const c = cal[step];
    const badge = c.done ? (c.stale ? '<span class="badge stale">again</span>' : '<span class="badge done">done</span>')
                         : '<span class="badge">to do</span>';
    const div = document.createElement("div");
    div.className = "step"; div.id = `step-${step}`;
    div.innerHTML = `<h3>${STEP_NAMES[step]} ${badge}</h3>
      <p>${esc(c.instructions)}</p>
      <button type="button" class="primary" data-step="${step}">${c.done ? "Calibrate again" : "Calibrate " + step}</button>
      <span class="muted">${c.when ? "last: " + esc(c.when) : ""}</span>
      <table class="figures">${figuresTable(c.figures)}</table>
      ${c.warnings.length ? `<ul class="warnings">${c.warnings.map((w) => `<li>${esc(w)}</li>`).join("")}</ul>` : ""}
      <div class="plots">${c.plots.map((p) => `<a href="${withToken("/files/" + p)}" target="_blank"><img loading="lazy" alt="${esc(p)}" src="${withToken("/files/" + p)}?t=${encodeURIComponent(c.when || "")}"></a>`).join("")}</div>`;
    box.appendChild(div);
  }
  box.querySelectorAll("button[data-step]").forEach((b) => b.addEventListener("click", () => act(async () => {
    const board = $("board").value.trim();
    const job = await api("POST", `/api/calibrate/${b.dataset.step}`, board ? { board } : {});
    updateJob(job);
  })));
}

$("import-go").addEventListener("click", () => act(async () => {
  const f = $("import-file").files[0];
  if (!f) throw new Error("choose the calibration file first");
  if (state && f.size > state.limits.upload_bytes) throw new Error(`the file is over the upload limit of ${state.limits.upload_bytes} bytes`);
  const r = await api("POST", `/api/upload/calibration?source=${$("import-source").value}`, f, true);
  say(`calibration imported${r.notes.length ? ": " + r.notes.join("; ") : ""}`, true);
  refreshStatus();
}));

// ---------------------------------------------------------------- the job bar
let job = null;
let lastJobState = null;
function updateJob(j) {
  job = j;
  const bar = $("jobbar");
  if (!j) { bar.hidden = true; return; }
  const active = j.state === "running" || j.state === "paused";
  bar.hidden = false;
  $("job-title").textContent = j.title;
  $("job-stage").textContent = active ? `${j.stage}${j.state === "paused" ? " (paused)" : ""}${j.cancelling ? " (cancelling)" : ""}`
                                      : j.state === "failed" ? `failed: ${j.error}` : `${j.state} in ${j.seconds} s`;
  const p = $("job-progress");
  if (active && j.total) { p.max = j.total; p.value = j.done; } else if (active) { p.removeAttribute("value"); }
  else { p.max = 1; p.value = 1; }
  $("job-count").textContent = active && j.total ? `${j.done}/${j.total}` : "";
  $("job-pause").hidden = !active || j.state === "paused";
  $("job-resume").hidden = j.state !== "paused";
  $("job-cancel").hidden = !active;
  $("job-prompt").hidden = !j.prompt;
  $("job-prompt-text").textContent = j.prompt || "";
  if (j.points != null) $("scan-points").textContent = `${j.points.toLocaleString()} points triangulated`;
  const key = `${j.id}:${j.state}`;
  if (lastJobState !== null && lastJobState !== key && !active) jobEnded(j);
  if (j.state === "failed" && lastJobState !== key) say(`${j.title} failed: ${j.error}`);
  lastJobState = key;
}

async function jobEnded(j) {
  await refreshStatus();
  if (j.kind === "scan" && j.result && j.result.scan && j.state === "done") {
    selected = j.result.scan;
    showTab("results");
  } else if (j.kind === "accuracy" && j.result && j.result.scan) {
    showResult(j.result.scan);
  }
}

for (const [id, action] of [["job-pause", "pause"], ["job-resume", "resume"], ["job-cancel", "cancel"], ["job-continue", "continue"]]) {
  $(id).addEventListener("click", () => act(async () => { if (job) updateJob(await api("POST", `/api/job/${job.id}/${action}`)); }));
}

// ---------------------------------------------------------------- events: jobs and the growing cloud
socket("/ws/events", async (ev) => {
  stats.events += 1;
  if (typeof ev.data === "string") {
    const m = JSON.parse(ev.data);
    if (m.type === "job") updateJob(m.job);
    return;
  }
  const { positions, colours, n } = parseCloud(ev.data);
  stats.cloudUpdates += 1; stats.cloudPoints = n; stats.cloudTimes.push(performance.now());
  const v = await viewer("scan-view");
  if (stats.cloudUpdates === 1 || (job && job.done <= 3)) v.framed = false;
  v.setCloud(positions, colours);
});

// ---------------------------------------------------------------- the preview
const preview = $("preview");
const pctx = preview.getContext("2d");
function onPreview(ev) {
  return drawPreview(ev);
}
async function drawPreview(ev) {
  const buf = ev.data, dv = new DataView(buf);
  const len = dv.getUint32(0, true);
  const meta = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, len)));
  if (meta.error) { $("preview-caption").textContent = meta.error; return; }
  const bmp = await createImageBitmap(new Blob([new Uint8Array(buf, 4 + len)], { type: "image/jpeg" }));
  if (preview.width !== meta.width || preview.height !== meta.height) { preview.width = meta.width; preview.height = meta.height; }
  pctx.drawImage(bmp, 0, 0, meta.width, meta.height);
  stats.previewFrames += 1;
  const r = Math.max(2, meta.width / 320);
  if (meta.corners.length) {
    pctx.strokeStyle = "#00e676"; pctx.lineWidth = r / 2;
    pctx.beginPath();
    meta.corners.forEach(([x, y], i) => (i ? pctx.lineTo(x, y) : pctx.moveTo(x, y)));
    pctx.stroke();
    pctx.fillStyle = "#00e676";
    for (const [x, y] of meta.corners) { pctx.beginPath(); pctx.arc(x, y, r, 0, 2 * Math.PI); pctx.fill(); }
  }
  if (meta.laser.length) {
    pctx.fillStyle = "#00e5ff";
    for (const [x, y] of meta.laser) pctx.fillRect(x - r / 2, y - r / 2, r, r);
  }
  $("preview-caption").textContent = meta.source === "job" ? meta.caption : "live";
  $("overlay-info").textContent = meta.source === "job" ? "" :
    `board: ${meta.board_found ? meta.corners.length + " corners" : "not found"} · laser line: ${meta.laser.length ? 2 * meta.laser.length + " rows" : "—"}`;
}

// the preview runs only while it is shown: the server grabs no frame for a page that does not look
let previewSocket = null;
function previewWanted() { return currentTab === "scanner" && !document.hidden; }
function updatePreviewSocket() {
  if (previewWanted() && !previewSocket) {
    previewSocket = socket("/ws/preview", onPreview, null, previewWanted);
  } else if (!previewWanted() && previewSocket) {
    previewSocket.closeByPage(); previewSocket = null;
  }
}
document.addEventListener("visibilitychange", updatePreviewSocket);

function setDevice(change) {
  return act(async () => { await api("POST", "/api/device", change); refreshStatus(); });
}
$("ctl-laser").addEventListener("change", (e) => setDevice({ laser: e.target.checked }));
$("ctl-light").addEventListener("change", (e) => setDevice({ light: Number(e.target.value) }));
$("ctl-exposure").addEventListener("change", (e) => setDevice({ exposure: Number(e.target.value) }));
$("ctl-corners").addEventListener("change", (e) => setDevice({ overlay_corners: e.target.checked }));
$("ctl-laserline").addEventListener("change", (e) => setDevice({ overlay_laser: e.target.checked }));
$("ctl-board").addEventListener("change", (e) => setDevice({ board_on_table: e.target.checked }));

// ---------------------------------------------------------------- scan
$("scan-go").addEventListener("click", () => act(async () => {
  const v = await viewer("scan-view");
  v.clear();
  stats.cloudUpdates = 0; stats.cloudPoints = 0; stats.cloudTimes = [];
  const body = { resolution: $("scan-resolution").value };
  if ($("scan-name").value.trim()) body.name = $("scan-name").value.trim();
  updateJob(await api("POST", "/api/scan", body));
}));

// ---------------------------------------------------------------- results
let selected = null;
async function refreshScans() {
  const r = await act(() => api("GET", "/api/scans"));
  if (!r) return;
  const t = $("scans");
  t.innerHTML = "<tr><th>scan</th><th>when</th><th>points</th><th>mesh</th><th>state</th></tr>" + r.scans.map((s) =>
    `<tr data-name="${esc(s.name)}" class="${s.name === selected ? "selected" : ""}"><td>${esc(s.name)}</td>
     <td>${esc((s.started || "").replace("T", " "))}</td><td>${s.points != null ? s.points.toLocaleString() : "—"}</td>
     <td>${s.mesh ? (s.mesh.written ? "yes" : "failed") : "—"}</td>
     <td>${esc(s.partial ? "partial" : s.state)}</td></tr>`).join("");
  t.querySelectorAll("tr[data-name]").forEach((tr) => tr.addEventListener("click", () => showResult(tr.dataset.name)));
  if (!selected && r.scans.length) selected = r.scans[0].name;
  if (selected && r.scans.some((s) => s.name === selected)) showResult(selected);
}

let shown = null;
async function showResult(name) {
  selected = name;
  document.querySelectorAll("#scans tr[data-name]").forEach((tr) => tr.classList.toggle("selected", tr.dataset.name === name));
  const s = await act(() => api("GET", `/api/scans/${encodeURIComponent(name)}`));
  if (!s) return;
  shown = s;
  $("result-title").textContent = s.name;
  const dl = [];
  if (s.files.ply) dl.push(`<a id="dl-ply" href="${withToken(`/api/scans/${encodeURIComponent(name)}/download/ply`)}" download>points.ply</a>`);
  if (s.files.stl) {
    dl.push(`<a id="dl-stl" href="${withToken(`/api/scans/${encodeURIComponent(name)}/download/stl`)}" download>mesh.stl</a>`);
    dl.push(`<a id="dl-obj" href="${withToken(`/api/scans/${encodeURIComponent(name)}/download/obj`)}" download>mesh.obj</a>`);
  }
  $("downloads").innerHTML = dl.length ? "download: " + dl.join(" · ") : "";
  let info = `<table class="figures">${figuresTable({
    state: (s.partial ? "partial" : s.state) + (s.error ? ": " + s.error : ""), frames: s.frames, points: s.points != null ? s.points.toLocaleString() : "—",
    mesh: s.mesh ? (s.mesh.summary || "") + (s.mesh.problems && s.mesh.problems.length ? " — " + s.mesh.problems.join("; ") : "") : "—",
    "reconstruction time": s.seconds != null ? `${s.seconds.toFixed(1)} s` : "—" })}</table>`;
  const a = s.accuracy;
  if (a) {
    const verdict = a.within_tolerance == null ? "" : a.within_tolerance ? '<b class="ok">all dimensions within tolerance</b>' : '<b class="bad">out of tolerance</b>';
    info += `<h2>Accuracy against ${esc(a.reference)}</h2><p id="accuracy-verdict">${verdict}</p>
      <table class="list"><tr><th>dimension</th><th>fitted</th><th>± 1σ</th><th>nominal</th><th>error</th><th>tolerance</th></tr>
      ${a.dimensions.map((d) => `<tr><td>${esc(d.name)}</td><td>${fmt(d.fitted)}</td><td>${fmt(d.sigma)}</td><td>${fmt(d.nominal)}</td>
        <td class="${d.within_tolerance === false ? "bad" : ""}">${fmt(d.error, true)}</td><td>${fmt(d.tolerance)}</td></tr>`).join("")}</table>
      <table class="figures">${figuresTable({ "RMS from the fitted shape": a.rms_from_fitted_mm != null ? fmt(a.rms_from_fitted_mm) + " mm" : "—",
        "RMS from the true surface (simulator)": a.truth_rms_mm != null ? fmt(a.truth_rms_mm) + " mm" : "—" })}</table>
      ${a.warnings.length ? `<ul class="warnings">${a.warnings.map((w) => `<li>${esc(w)}</li>`).join("")}</ul>` : ""}
      ${s.files.accuracy_html ? `<p><a href="${withToken("/files/" + s.files.accuracy_html)}" target="_blank">the full accuracy report</a></p>` : ""}`;
  }
  $("result-info").innerHTML = info;
  await drawResult();
}

function fmt(v, signed = false) {
  if (v == null || Number.isNaN(v)) return "—";
  return (signed && v >= 0 ? "+" : "") + Number(v).toFixed(3);
}

async function drawResult() {
  if (!shown) return;
  const v = await viewer("result-view");
  const mode = document.querySelector('input[name="view"]:checked').value;
  const colour = $("view-colour").checked;
  const name = encodeURIComponent(shown.name);
  v.framed = false;
  if (mode === "mesh" && shown.files.stl) {
    const m = parseMesh(await api("GET", `/api/scans/${name}/mesh.bin`));
    v.setMesh(m.vertices, m.faces, m.colours, colour);
    stats.resultFaces = m.faces.length / 3;
  } else if (shown.files.ply) {
    const c = parseCloud(await api("GET", `/api/scans/${name}/points.bin`));
    v.setCloud(c.positions, c.colours, colour);
    stats.resultPoints = c.n;
  } else v.clear();
}
document.querySelectorAll('input[name="view"]').forEach((r) => r.addEventListener("change", () => act(drawResult)));
$("view-colour").addEventListener("change", () => act(drawResult));

$("measure").addEventListener("click", () => act(async () => {
  if (!shown) throw new Error("choose a scan first");
  updateJob(await api("POST", `/api/scans/${encodeURIComponent(shown.name)}/accuracy`, { reference: $("reference").value }));
}));
$("ref-file").addEventListener("change", (e) => act(async () => {
  const f = e.target.files[0];
  if (!f) return;
  if (state && f.size > state.limits.upload_bytes) throw new Error(`the file is over the upload limit of ${state.limits.upload_bytes} bytes`);
  const r = await api("POST", `/api/upload/reference?name=${encodeURIComponent(f.name)}`, f, true);
  await refreshStatus();
  $("reference").value = r.reference;
  say(`reference ${r.reference} (${r.type}) added`, true);
}));
$("delete-scan").addEventListener("click", () => act(async () => {
  if (!shown || !confirm(`Delete scan ${shown.name} and its files?`)) return;
  await api("DELETE", `/api/scans/${encodeURIComponent(shown.name)}`);
  selected = null; shown = null;
  (await viewer("result-view")).clear();
  $("result-title").textContent = "—"; $("result-info").innerHTML = ""; $("downloads").innerHTML = "";
  refreshScans();
}));

refreshStatus();
updatePreviewSocket();
