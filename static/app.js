// The GeGS debugger page: pairs, uploads, jobs (live over SSE), the job's viser scene, loss chart, links.
// Plain JS, no build step. Talks only to the JSON API under /api (see /docs).
"use strict";

const $ = (sel) => document.querySelector(sel);
const state = { job: null, source: null, losses: [], selectedIter: null, viewer: null, jobsTimer: null, pairs: {}, attention: { n: 0, kinds: {} } };
const pairName = (id) => (state.pairs[id] && state.pairs[id].name) || id;

async function api(path, opts = {}) {
  const r = await fetch(path, opts);
  let body = null;
  try { body = await r.json(); } catch (_) { /* not JSON */ }
  if (!r.ok) {
    const msg = body && body.error ? body.error : `${r.status} ${r.statusText}`;
    throw new Error(msg);
  }
  return body;
}

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

// -- pairs ------------------------------------------------------------------------------------------
async function loadPairs() {
  const tbody = $("#pairs tbody");
  try {
    const pairs = await api("/api/pairs");
    state.pairs = Object.fromEntries(pairs.map((p) => [p.id, p]));
    tbody.replaceChildren(...pairs.map((p) => el("tr", { "data-pair": p.id },
      el("td", { class: "name", title: p.id }, p.name || p.id),
      el("td", {}, `${(p.n_src / 1000).toFixed(1)}k / ${(p.n_tgt / 1000).toFixed(1)}k`),
      el("td", {}, p.has_gt ? "yes" : "-"),
      el("td", {}, el("button", { class: "run", onclick: () => runPair(p.id) }, "run")))));
  } catch (e) {
    tbody.replaceChildren(el("tr", {}, el("td", { colspan: 4, class: "err" }, `could not list pairs: ${e.message}`)));
  }
}

function runConfig() {
  let cfg = {};
  const text = $("#opt-config").value.trim();
  if (text) cfg = JSON.parse(text); // a SyntaxError is shown to the user by runPair
  if (!$("#opt-fine").checked) cfg.fine = Object.assign({}, cfg.fine, { enabled: false });
  const coarse = $("#opt-coarse").value;
  if (coarse) cfg.coarse = coarse;
  const matcher = $("#opt-matcher").value;
  if (matcher) cfg.matcher = matcher;
  return cfg;
}

async function runPair(pairId) {
  const msg = $("#upload-msg");
  try {
    const job = await api("/api/jobs", { method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ pair_id: pairId, config: runConfig() }) });
    await loadJobs();
    openJob(job.id, true);
  } catch (e) {
    msg.className = "msg err";
    msg.textContent = `run ${pairName(pairId)}: ${e.message}`;
  }
}

$("#upload").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const form = ev.target;
  const msg = $("#upload-msg");
  const fd = new FormData();
  for (const name of ["src", "tgt", "pair"]) {
    const f = form.elements[name].files[0];
    if (f) fd.append(name, f, f.name);
  }
  if (form.elements.T_gt.value.trim()) fd.append("T_gt", form.elements.T_gt.value);
  msg.className = "msg"; msg.textContent = "uploading...";
  try {
    const r = await api("/api/pairs", { method: "POST", body: fd });
    form.reset();
    await loadPairs();
    const name = (state.pairs[r.id] || {}).name || r.id;
    msg.className = "msg ok";
    const run = el("button", { id: "upload-run", onclick: () => runPair(r.id) }, `run ${name}`);
    msg.replaceChildren(`${r.existing ? "already here" : "added"}: ${name} `, run);
    // the new pair, selected in the list
    document.querySelectorAll("#pairs tr").forEach((tr) => tr.classList.toggle("selected", tr.dataset.pair === r.id));
    const row = document.querySelector(`#pairs tr[data-pair="${CSS.escape(r.id)}"]`);
    if (row) row.scrollIntoView({ block: "nearest" });
  } catch (e) {
    msg.className = "msg err"; msg.textContent = e.message;
  }
});

// -- jobs -------------------------------------------------------------------------------------------
// what a run was, in a few words: matcher, estimator (or a manual start), fine stage off
function runKind(j) {
  const c = j.config || {};
  const parts = j.init ? ["manual start"] : [c.matcher === "fpfh" ? "training-free" : "learned", c.coarse || "lgr"];
  if (c.fine && c.fine.enabled === false) parts.push("no fine");
  return parts.join(" · ");
}

// the jobs grouped by pair (a pair's runs together: other matcher, estimator, config, a manual start)
async function loadJobs() {
  let jobs;
  try { jobs = await api("/api/jobs"); } catch (_) { return; }
  state.jobs = jobs;
  const groups = new Map();
  for (const j of jobs.slice(0, 50)) {
    if (!groups.has(j.pair_id)) groups.set(j.pair_id, []);
    groups.get(j.pair_id).push(j);
  }
  const items = [];
  for (const [pid, js] of groups) {
    items.push(el("li", { class: "group", "data-group": pid, title: pid },
      el("span", { class: "pair" }, pairName(pid)), el("span", { class: "hint" }, `${js.length} run${js.length > 1 ? "s" : ""}`)));
    for (const j of js) {
      items.push(el("li", { "data-job": j.id, "data-pair": j.pair_id, class: state.job === j.id ? "selected" : "",
        onclick: () => openJob(j.id, true), title: outcomeOf(j).reason || "" },
      el("span", { class: `status ${outcomeClass(j)}`, title: outcomeOf(j).reason }, outcomeText(outcomeOf(j))),
      el("span", { class: "pair", title: j.parent ? `from job ${j.parent}` : "" }, (j.parent ? "\u21B3 " : "") + runKind(j)),
      el("code", {}, j.id)));
    }
  }
  $("#jobs").replaceChildren(...items);
  const cur = jobs.find((j) => j.id === state.job);
  if (cur) showJobStatus(cur);
  fillCompare();
  return jobs;
}

// the job the landing page shows: the newest queued or running one, else the newest if it ran on the
// demo pair (what `gegs-app --demo` / `make demo` starts); the address stays "/"
function landingJob(jobs) {
  const active = jobs.find((j) => j.status === "queued" || j.status === "running");
  if (active) return active.id;
  return jobs.length && jobs[0].pair_id === "demo" ? jobs[0].id : null;
}

// the server's one rule for what a job means (app/jobs/record.py Job.outcome): registered / not registered / ...
function outcomeOf(job) { return job.outcome || { label: job.status, reason: job.error || "" }; }
function outcomeClass(job) { return outcomeOf(job).label.replace(/ /g, "-"); }
// "registered 0.97" / "uncertain 0.55" / "not registered 0.04": the label and the calibrated confidence
function outcomeText(o) { return o.confidence == null ? o.label : `${o.label} ${Number(o.confidence).toFixed(2)}`; }

function showJobStatus(job) {
  const st = $("#job-status");
  const o = outcomeOf(job);
  st.textContent = outcomeText(o); st.className = `status ${outcomeClass(job)}`; st.title = o.reason;
  const explain = ["not registered", "uncertain", "failed", "interrupted", "cancelled"].includes(o.label) && o.reason;
  $("#job-error").textContent = explain ? `${o.label}: ${o.reason}` : "";
  $("#job-cancel").disabled = !(job.status === "queued" || job.status === "running");
  state.jobStatus = job.status; showExports();
  const final = ["done", "failed", "cancelled"].includes(job.status);
  setLink("#link-rrd", final ? `/api/jobs/${job.id}/recording.rrd` : null);
  setLink("#link-result", job.status === "done" ? `/api/jobs/${job.id}/result.json` : null);
  const v = state.viewer;
  setLink("#link-rerun-live", v ? v.web_url : null);
  const rrdAbs = `${location.origin}/api/jobs/${job.id}/recording.rrd${(v && v.recording_query) || ""}`;
  setLink("#link-rerun-file", v && final ? v.file_viewer_prefix + encodeURIComponent(rrdAbs) : null);
}

function setLink(sel, href) {
  const a = $(sel);
  if (href) { a.href = href; a.removeAttribute("aria-disabled"); } else { a.removeAttribute("href"); a.setAttribute("aria-disabled", "true"); }
}

async function openJob(id, push) {
  if (push) history.pushState({ job: id }, "", `/?job=${encodeURIComponent(id)}`);
  if (state.source) { state.source.close(); state.source = null; }
  state.job = id; state.losses = []; state.selectedIter = null; state.finished = false; state.jobStatus = null;
  state.attention = { n: 0, kinds: {} };
  state.jobInfo = null; showManual(null); $("#compare").hidden = true; $("#compare").replaceChildren(); $("#job-parent").replaceChildren();
  $("#job-empty").hidden = true; $("#job").hidden = false;
  $("#job-title").textContent = `job ${id}`;
  // nothing of the previous job may show as this one's (its badge read "registered" until the fetch came)
  $("#job-status").textContent = "loading"; $("#job-status").className = "status"; $("#job-error").textContent = "";
  for (const sel of ["#link-rerun-live", "#link-rerun-file"]) setLink(sel, null);
  $("#timeline").replaceChildren(); $("#job-progress").value = 0;
  $("#metrics").replaceChildren(el("span", { class: "hint" }, "when the job ends: errors, inliers, timings, the pose"));
  stopPlay(); $("#step-label").textContent = "";
  document.querySelectorAll("#jobs li").forEach((li) => li.classList.toggle("selected", li.dataset.job === id));
  drawLoss();
  let job;
  try { job = await api(`/api/jobs/${id}`); } catch (e) {
    if (state.job !== id) return;
    $("#job-error").textContent = e.message; $("#scene").removeAttribute("src"); return;
  }
  if (state.job !== id) return;  // another job was opened meanwhile (a click while the landing job loads)
  $("#job-title").textContent = `job ${id}: ${pairName(job.pair_id)}`;
  state.jobInfo = job;
  showParent(job); fillCompare();
  showJobStatus(job);
  try {
    const sc = await api(`/api/jobs/${id}/scene`);
    if (state.job !== id) return;
    showResidual(sc);
    // through the app's own port (a WebSocket relay to the job's viser server): works over one tunnel
    const ws = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/api/jobs/${id}/scene/ws`;
    const url = `/api/jobs/${id}/scene/view?websocket=${ws}`;
    if ($("#scene").getAttribute("src") !== url) $("#scene").setAttribute("src", url);
    $("#link-scene").href = url;
  } catch (e) {
    if (state.job !== id) return;
    $("#job-error").textContent = `scene: ${e.message}`;
  }
  if (state.job === id) follow(id);
}

function follow(id) {
  const src = new EventSource(`/api/jobs/${id}/events?arrays=shapes`);
  state.source = src;
  const types = ["PairLoaded", "SuperpointGaussians", "Correspondences", "Attention", "CoarsePose", "RenderViews",
    "RefineStep", "Finished", "Failed"];
  for (const t of types) {
    src.addEventListener(t, (ev) => {
      if (state.job !== id) return;
      onEvent(t, JSON.parse(ev.data), Number(ev.lastEventId));
      if (t === "Finished" || t === "Failed") { src.close(); loadJobs(); }
    });
  }
}

function onEvent(type, d, seq) {
  const tl = $("#timeline");
  const prog = $("#job-progress");
  let text = type;
  if (type === "PairLoaded") text = `pair ${d.name}: ${d.src_xyz.shape ? d.src_xyz.shape[0] : d.src_xyz.length} / ${d.tgt_xyz.shape ? d.tgt_xyz.shape[0] : d.tgt_xyz.length} points`;
  else if (type === "SuperpointGaussians") text = `${d.side}: ${d.means.shape ? d.means.shape[0] : d.means.length} superpoint Gaussians`;
  else if (type === "Correspondences") {
    const n = d.src_idx.shape ? d.src_idx.shape[0] : d.src_idx.length;
    const inl = Array.isArray(d.inlier_mask) ? ` (${d.inlier_mask.filter(Boolean).length} true inliers)`
      : (d.inlier_mask && d.inlier_mask.sum != null ? ` (${d.inlier_mask.sum} true inliers)` : "");
    text = `${n} ${d.kind} matches${inl}`;
  } else if (type === "CoarsePose") {
    text = `coarse pose (${d.method}): ${d.n_inliers} inliers`;
    if (d.kept === false) text += " - not kept (no tighter than its seed)";
  }
  else if (type === "Attention") {
    // one line for all the maps of a run: "attention: 13 maps (1 match, 3 self + 3 cross per cloud)"
    const a = state.attention;
    a.n += 1; (a.kinds[d.kind] = a.kinds[d.kind] || { n: 0, sides: new Set() }).n += 1; a.kinds[d.kind].sides.add(d.side);
    const parts = Object.entries(a.kinds).map(([k, v]) => (v.sides.size > 1 ? `${v.n / v.sides.size} ${k}` : `${v.n} ${k}`));
    const both = Object.values(a.kinds).some((v) => v.sides.size > 1);
    text = `attention: ${a.n} map${a.n > 1 ? "s" : ""} (${parts.join(both ? " + " : ", ")}${both ? " per cloud" : ""})`;
    const last = [...tl.children].find((li) => li.dataset.type === "Attention");
    if (last) { last.textContent = text; return; }
  }
  else if (type === "RenderViews") text = `${d.names.length} virtual cameras`;
  else if (type === "RefineStep") {
    state.losses.push({ it: d.iteration, total: d.loss_total, photo: d.loss_photo, geo: d.loss_geo,
      level: d.level || 0, voxel: d.voxel || 0, photometric: !!d.photometric });
    drawLoss();
    prog.max = 1; prog.value = Math.min(1, 0.5 + state.losses.length / 60);
    const last = tl.lastElementChild;
    if (last && last.dataset.type === "RefineStep") { last.textContent = `fine iterations: ${state.losses.length}`; return; }
    text = "fine iterations: 1";
  } else if (type === "Finished") {
    const r = d.result || {};
    text = `finished: ${outcomeText(resultOutcome(r))} (${r.reason || ""})`;
    prog.value = 1;
    renderMetrics(r);
  } else if (type === "Failed") { text = `failed (${d.kind}): ${d.error}`; prog.value = 1; state.finished = true; drawLoss(); }
  if (type !== "RefineStep" && type !== "Finished" && type !== "Failed") prog.value = Math.max(prog.value, Math.min(0.5, (seq + 1) / 16));
  tl.append(el("li", { "data-type": type }, text));
}

// -- loss chart (x: fine iteration, y: each level's loss relative to its first iteration, log) ---------
// Each coarse-to-fine level has its own scale (a coarser voxel normalizes residuals differently), so
// one raw curve reads as divergence at every level change; per level, loss / loss at the level's start.
const SERIES = [["total", "#222"], ["photo", "#d62728"], ["geo", "#1f77b4"]];

function relativeLosses(L) {
  const first = {};
  return L.map((p) => {
    const f = first[p.level] || (first[p.level] = p);
    const rel = (k) => (p[k] != null && p[k] > 0 && f[k] > 0 ? p[k] / f[k] : null);
    return { ...p, total: rel("total"), photo: p.photometric ? rel("photo") : null, geo: rel("geo") };
  });
}

function drawLoss() {
  const c = $("#loss"), g = c.getContext("2d");
  const W = c.width, H = c.height, pad = 30;
  g.clearRect(0, 0, W, H);
  const L = relativeLosses(state.losses);
  const photoOn = state.losses.some((p) => p.photometric);
  const legend = SERIES.filter(([k]) => k !== "photo" || photoOn)
    .map(([k, col]) => el("span", { style: `color:${col}`, "data-series": k }, `- ${k}`));
  if (state.losses.length && !photoOn) legend.push(el("span", { class: "hint", "data-series": "photo-off" }, "photometric term: off"));
  $("#loss-legend").replaceChildren(...(state.losses.length ? legend : []));
  if (!L.length) {
    g.fillStyle = "#999";
    g.fillText(state.finished ? "no fine iterations (fine stage skipped or off)" : "no fine iterations yet", pad, H / 2);
    return;
  }
  const vals = L.flatMap((p) => SERIES.map(([k]) => p[k])).filter((v) => v != null && v > 0 && isFinite(v));
  const lo = Math.log10(Math.min(1, ...vals)), hi = Math.log10(Math.max(1, ...vals));
  const span = hi - lo || 1;
  const x0 = L[0].it, x1 = L[L.length - 1].it;
  const X = (it) => pad + (W - 2 * pad) * (x1 > x0 ? (it - x0) / (x1 - x0) : 0.5);
  const Y = (v) => H - pad - (H - 2 * pad) * ((Math.log10(v) - lo) / span);
  g.strokeStyle = "#ccc"; g.strokeRect(pad, pad, W - 2 * pad, H - 2 * pad);
  g.fillStyle = "#555"; g.font = "10px sans-serif";
  g.fillText(`x${Math.pow(10, hi).toPrecision(2)}`, 2, pad + 4); g.fillText(`x${Math.pow(10, lo).toPrecision(2)}`, 2, H - pad);
  g.fillText(`iteration ${x0}`, pad, H - 8); g.fillText(`${x1}`, W - pad - 10, H - 8);
  // level boundaries, labelled with the level's voxel
  g.setLineDash([3, 3]); g.strokeStyle = "#bbb";
  L.forEach((p, i) => {
    if (i > 0 && p.level === L[i - 1].level) return;
    const x = X(p.it);
    if (i > 0) { g.beginPath(); g.moveTo(x, pad); g.lineTo(x, H - pad); g.stroke(); }
    g.fillStyle = "#888"; g.fillText(p.voxel ? `${Math.round(p.voxel * 100)} cm` : `level ${p.level}`, x + 2, pad - 4);
  });
  g.setLineDash([]);
  for (const [k, col] of SERIES) {
    g.strokeStyle = col; g.lineWidth = k === "total" ? 2 : 1; g.beginPath();
    let prevLevel = null;
    for (const p of L) {
      const v = p[k];
      if (v == null || !(v > 0)) { prevLevel = null; continue; }
      if (prevLevel !== p.level) g.moveTo(X(p.it), Y(v)); else g.lineTo(X(p.it), Y(v));
      prevLevel = p.level;
    }
    g.stroke();
  }
  if (state.selectedIter != null) {
    g.strokeStyle = "#f90"; g.beginPath(); g.moveTo(X(state.selectedIter), pad); g.lineTo(X(state.selectedIter), H - pad); g.stroke();
  }
}

// -- the result card ------------------------------------------------------------------------------------
function resultOutcome(r) {
  return { label: r.outcome || (r.success ? "registered" : "not registered"), confidence: r.confidence };
}
// what the confidence read (gegs/registration/confidence.py Evidence), in one line
function evidenceText(e) {
  const pc = (v) => `${Math.round(100 * v)}%`;
  return [`${e.n_inliers} inliers (${(100 * e.inlier_ratio).toFixed(1)}%) in ${e.patches} patch pairs, spread ${Number(e.spread).toFixed(2)} m`,
    `surface: ${pc(e.overlap)} on the target, ${pc(e.near1)} within 1 and ${pc(e.near3)} within 3 point spacings (${(100 * e.spacing).toFixed(1)} cm)`,
    `next-best other pose ${pc(e.runner_up)} of this one`, `mean match score ${Number(e.score).toFixed(2)}`,
    // null: the clouds carry no viewpoint (gegs/registration/visibility.py)
    e.free_space == null ? "free space: not checked (no camera viewpoint)"
      : `free space: ${pc(e.free_space)} of a scan where the other camera saw through`].join("; ");
}
function renderMetrics(r) {
  state.finished = true; drawLoss();
  const m = r.metrics || {}, c = m.coarse || {};
  const f = (v, d = 3) => (v == null || !isFinite(v) ? "-" : Number(v).toFixed(d));
  const rows = [["outcome", `${outcomeText(resultOutcome(r))}: ${r.reason || ""}`]];
  const ev = (r.details || {}).evidence, evf = (r.details || {}).evidence_final;
  if (ev) rows.push([evf ? "evidence (coarse pose)" : "evidence", evidenceText(ev)]);
  if (evf) {  // read again at the fine stage's pose; it is the confidence when the calibration has a model for it
    const cc = (r.details || {}).coarse_confidence;
    rows.push(["evidence (refined pose)", evidenceText(evf) + (cc != null ? ` (coarse-pose confidence ${Number(cc).toFixed(2)})` : "")]);
  }
  if (m.rre_deg != null) {
    rows.push(["RRE", `${f(m.rre_deg)} deg (coarse ${f(c.rre_deg)})`]);
    rows.push(["RTE", `${f(m.rte_m * 100)} cm (coarse ${f(c.rte_m * 100)})`]);
    rows.push(["RMSE", m.rmse_m != null ? `${f(m.rmse_m * 100)} cm` : "-"]);
  } else rows.push(["errors", "no ground truth for this pair"]);
  rows.push(["inliers", `${r.n_inliers} (${f((r.inlier_ratio || 0) * 100, 1)}%)`]);
  const det = r.details || {};
  if (det.matcher) rows.push(["matcher", `${det.matcher}, ${r.method}`]);
  const t = r.timings || {};
  const order = ["startup", "preprocess", "superpoints", "matching", "estimation", "gaussian_registration", "fine", "total"];
  const keys = Object.keys(t).sort((a, b) => (order.indexOf(a) + 99) % 99 - (order.indexOf(b) + 99) % 99);
  rows.push(["time", keys.map((k) => `${k} ${f(t[k], 2)} s`).join(", ")]);
  const T = (r.transform || []).map((row) => row.map((v) => (v >= 0 ? " " : "") + Number(v).toFixed(4)).join(" ")).join("\n");
  const copy = el("button", { id: "copy-T", title: "copy the 4x4 (src -> tgt), full precision" }, "copy 4x4");
  copy.addEventListener("click", async () => {
    const text = (r.transform || []).map((row) => row.join(" ")).join("\n");
    try { await navigator.clipboard.writeText(text); copy.textContent = "copied"; } catch (_) { copy.textContent = "select the matrix to copy"; }
  });
  $("#metrics").replaceChildren(
    el("table", {}, ...rows.map(([k, v]) => el("tr", { "data-k": k }, el("td", { class: "k" }, k), el("td", {}, v)))),
    el("pre", { id: "pose" }, T), copy, exportGroup(state.job));
  showExports();
}

// the result as files (GET /api/jobs/{id}/export/{what}); shown once the API says the job is done
const EXPORTS = [["transform.txt", "transform .txt", "the 4x4 (src -> tgt), 4 lines of 4 numbers"],
  ["transform.npy", "transform .npy", "the 4x4 as a float64 (4, 4) numpy array"],
  ["source_aligned.ply", "source aligned .ply", "the source cloud moved into the target's frame (binary PLY, colors)"],
  ["merged.ply", "merged .ply", "target + aligned source in one cloud (binary PLY, colors)"],
  ["result.json", "result .json", "the whole result"]];

function exportGroup(id) {
  return el("div", { id: "export", class: "export", hidden: "" }, el("span", { class: "k" }, "export"),
    ...EXPORTS.map(([what, label, title]) => el("a", { href: `/api/jobs/${encodeURIComponent(id)}/export/${what}`,
      download: `${id}_${what}`, "data-export": what, title }, label)));
}

function showExports() {
  const g = $("#export");
  if (g) g.hidden = state.jobStatus !== "done";
}

// -- steps of the pose history (the scene's slider, from the page: buttons never touch the camera) ------
async function sceneState() { return api(`/api/jobs/${state.job}/scene`); }

// the shown step, and with ground truth its own RRE / RTE: a step that makes the pose worse shows at once
function showStepLabel(sc) {
  const e = (sc.step_errors || [])[sc.shown];
  // the errors first: a long step name is cut at the bar's end, the numbers must stay in view
  const err = e ? ` · RRE ${e[0].toFixed(3)} deg · RTE ${e[1].toFixed(2)} cm` : "";
  const text = `step ${sc.shown + 1} / ${sc.n_steps}${err} · ${sc.shown_label || ""}`;
  $("#step-label").textContent = text; $("#step-label").title = text;
}

async function showStep(k) {
  const sc = await api(`/api/jobs/${state.job}/scene/step`, { method: "POST",
    headers: { "Content-Type": "application/json" }, body: JSON.stringify({ step: k }) });
  showStepLabel(sc);
  showResidual(sc);
  return sc;
}

async function stepBy(delta) {
  if (!state.job) return;
  try {
    const sc = await sceneState();
    const k = Math.max(0, Math.min(sc.n_steps - 1, sc.shown + delta));
    if (k !== sc.shown) await showStep(k);
    else showStepLabel(sc);
  } catch (e) { $("#job-error").textContent = `scene: ${e.message}`; }
}

// -- colors and the residual view (the scene's "colors" control, from the page) -------------------------
function showResidual(sc) {
  const r = sc.residual;
  $("#res-controls").hidden = sc.color_mode !== "residual";
  if (r && document.activeElement !== $("#res-thresh")) {
    $("#res-thresh").value = r.threshold_cm; $("#res-thresh-v").textContent = `${Number(r.threshold_cm).toFixed(1)} cm`;
  }
  if (sc.color_mode && $("#color-mode").value !== sc.color_mode) $("#color-mode").value = sc.color_mode;
  if (!r || sc.color_mode !== "residual") { $("#res-stats").textContent = ""; return; }
  const rmse = r.rmse_cm == null ? "-" : r.rmse_cm.toFixed(2);
  $("#res-stats").textContent = `inliers < ${r.threshold_cm} cm: ${(100 * r.inlier_fraction).toFixed(1)}%, ` +
    `RMSE ${rmse} cm, median ${r.median_cm.toFixed(2)} cm (step ${r.step})`;
}

async function setColors() {
  if (!state.job) return;
  const mode = $("#color-mode").value, t = Number($("#res-thresh").value);
  $("#res-thresh-v").textContent = `${t.toFixed(1)} cm`;
  try {
    showResidual(await api(`/api/jobs/${state.job}/scene/colors`, { method: "POST",
      headers: { "Content-Type": "application/json" }, body: JSON.stringify({ mode, threshold_cm: t }) }));
  } catch (e) { $("#job-error").textContent = `scene: ${e.message}`; }
}
$("#color-mode").addEventListener("change", setColors);
$("#res-thresh").addEventListener("input", () => { $("#res-thresh-v").textContent = `${Number($("#res-thresh").value).toFixed(1)} cm`; });
$("#res-thresh").addEventListener("change", setColors);

function stopPlay() { if (state.play) { clearInterval(state.play); state.play = null; $("#step-play").textContent = "\u25B6\u25B6 play"; } }

$("#step-prev").addEventListener("click", () => { stopPlay(); stepBy(-1); });
$("#step-next").addEventListener("click", () => { stopPlay(); stepBy(1); });
// arrow keys step too, on the page (not inside the scene): they reach the API, never viser's camera
document.addEventListener("keydown", (ev) => {
  if (!state.job || ev.altKey || ev.ctrlKey || ev.metaKey) return;
  if (ev.target.closest && ev.target.closest("input, select, textarea, button")) return;
  if (ev.key === "ArrowLeft" || ev.key === "ArrowRight") {
    ev.preventDefault(); stopPlay(); stepBy(ev.key === "ArrowLeft" ? -1 : 1);
  }
});
$("#fit-camera").addEventListener("click", async () => {
  if (!state.job) return;
  try { await api(`/api/jobs/${state.job}/scene/fit`, { method: "POST" }); } catch (e) { $("#job-error").textContent = `scene: ${e.message}`; }
});
$("#step-play").addEventListener("click", async () => {
  if (state.play) { stopPlay(); return; }
  try {
    const sc = await sceneState();
    let k = sc.shown >= sc.n_steps - 1 ? 0 : sc.shown;
    $("#step-play").textContent = "\u25A0 stop";
    state.play = setInterval(async () => {
      if (k >= sc.n_steps) { stopPlay(); return; }
      try { await showStep(k++); } catch (_) { stopPlay(); }
    }, 400);
  } catch (e) { $("#job-error").textContent = `scene: ${e.message}`; }
});

$("#loss").addEventListener("click", async (ev) => {
  const L = state.losses;
  if (!L.length || !state.job) return;
  const c = ev.target, r = c.getBoundingClientRect(), pad = 30;
  const fx = ((ev.clientX - r.left) * (c.width / r.width) - pad) / (c.width - 2 * pad);
  const x0 = L[0].it, x1 = L[L.length - 1].it;
  const it = Math.max(x0, Math.min(x1, Math.round(x0 + fx * (x1 - x0))));
  state.selectedIter = it; drawLoss();
  try {
    const idx = (await sceneState()).steps.findIndex((s) => s === `fine iteration ${it}`);
    if (idx >= 0) await showStep(idx);
  } catch (e) { $("#job-error").textContent = `scene: ${e.message}`; }
});

$("#job-cancel").addEventListener("click", async () => {
  if (!state.job) return;
  try { showJobStatus(await api(`/api/jobs/${state.job}`, { method: "DELETE" })); } catch (e) { $("#job-error").textContent = e.message; }
});
$("#job-rerun").addEventListener("click", async () => {
  if (!state.job) return;
  try { const j = await api(`/api/jobs/${state.job}/rerun`, { method: "POST" }); await loadJobs(); openJob(j.id, true); } catch (e) { $("#job-error").textContent = e.message; }
});

// -- lineage, and one click to run the pair another way -----------------------------------------------
function showParent(job) {
  const p = $("#job-parent");
  if (!job.parent) { p.replaceChildren(); return; }
  const a = el("a", { href: `/?job=${encodeURIComponent(job.parent)}`, onclick: (ev) => { ev.preventDefault(); openJob(job.parent, true); } }, job.parent);
  p.replaceChildren(job.init ? "refined from a manual start, from job " : "from job ", a);
}

async function submitFrom(job, config, extra = {}) {
  const j = await api("/api/jobs", { method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify(Object.assign({ pair_id: job.pair_id, config, parent: job.id }, extra)) });
  await loadJobs();
  openJob(j.id, true);
  return j;
}

// this job's pair and config, with one thing changed (a refine job's variant runs the whole pipeline again)
async function runVariant(change) {
  const job = state.jobInfo;
  if (!job) return;
  const config = Object.assign({}, job.config, change);
  if (config.coarse === "none") delete config.coarse;
  try { await submitFrom(job, config); } catch (e) { $("#job-error").textContent = `run: ${e.message}`; }
}
$("#job-run-fpfh").addEventListener("click", () => runVariant({ matcher: "fpfh" }));
$("#job-run-ransac").addEventListener("click", () => runVariant({ coarse: "ransac" }));

// -- manual alignment (the scene's gizmo and picked pairs: /api/jobs/{id}/scene/manual) ----------------
const fmtT = (T) => (T || []).map((row) => row.map((v) => (v >= 0 ? " " : "") + Number(v).toFixed(4)).join(" ")).join("\n");

function showManual(m) {
  state.manual = m;
  const on = !!(m && m.active);
  $("#manual-refine").disabled = !on || !state.jobInfo;
  $("#manual-pick").textContent = m && m.picking ? "stop picking" : "pick pairs";
  $("#manual-pose").hidden = !on;
  if (!m) { $("#manual-state").textContent = "off"; return; }
  const parts = [on ? `manual pose (set by ${m.via})` : "off"];
  if (on && m.error) parts.push(`vs ground truth RRE ${m.error.rre_deg.toFixed(2)} deg, RTE ${(100 * m.error.rte_m).toFixed(1)} cm`);
  const n = m.picks.tgt.length;
  if (n || m.picking) parts.push(`${n} pairs picked` + (m.pair_fit && m.pair_fit.rmse != null ? ` (fit RMSE ${(100 * m.pair_fit.rmse).toFixed(1)} cm)` : ""));
  if (m.picking) parts.push(`click a ${m.next_pick === "src" ? "source" : "target"} point in the scene`);
  $("#manual-state").textContent = parts.join("; ");
  if (on) $("#manual-pose").textContent = fmtT(m.T);
}

async function refreshManual() {
  const id = state.job;
  if (!id || !state.jobInfo) return;
  try { const m = await api(`/api/jobs/${id}/scene/manual`); if (state.job === id) showManual(m); } catch (_) { /* no scene yet */ }
}

async function manual(method, body) {
  if (!state.job) return;
  try {
    showManual(await api(`/api/jobs/${state.job}/scene/manual`, { method,
      headers: { "Content-Type": "application/json" }, body: body === undefined ? undefined : JSON.stringify(body) }));
  } catch (e) { $("#job-error").textContent = `manual alignment: ${e.message}`; }
}
$("#manual-start").addEventListener("click", () => manual("POST", {}));
$("#manual-pick").addEventListener("click", () => manual("POST", { picking: !(state.manual && state.manual.picking) }));
$("#manual-end").addEventListener("click", () => manual("DELETE"));
// a job on the same pair: the coarse stage off, the fine stage from the manual pose, linked to this job
$("#manual-refine").addEventListener("click", async () => {
  const job = state.jobInfo;
  if (!job) return;
  try {
    const m = await api(`/api/jobs/${job.id}/scene/manual`);  // the pose as it is now (a drag just ended)
    if (!m.active) { showManual(m); return; }
    await submitFrom(job, Object.assign({}, job.config, { coarse: "none" }), { init: m.T });
  } catch (e) { $("#job-error").textContent = `refine: ${e.message}`; }
});

// -- compare two runs of one pair (GET /api/jobs/{id}/compare, POST .../scene/compare) --------------------
function fillCompare() {
  const sel = $("#compare-with"), job = state.jobInfo;
  if (!sel || !job) return;
  const others = (state.jobs || []).filter((j) => j.pair_id === job.pair_id && j.id !== job.id);
  const keep = sel.value;
  sel.replaceChildren(el("option", { value: "" }, others.length ? "compare with..." : "no other run of this pair"),
    ...others.map((j) => el("option", { value: j.id }, `${j.id} · ${runKind(j)} · ${outcomeText(outcomeOf(j))}`)));
  if (others.some((j) => j.id === keep)) sel.value = keep;
  $("#compare-go").disabled = !others.length;
}

function compareCard(d) {
  const f = (v, k = 1, dd = 3) => (v == null || !isFinite(v) ? "-" : (k * Number(v)).toFixed(dd));
  const a = d.a, b = d.b;
  const stages = [...new Set([...Object.keys(a.timings), ...Object.keys(b.timings)])];
  const rows = [["run", a.id, b.id], ["outcome", outcomeText(a.outcome), outcomeText(b.outcome)],
    ["RRE (deg)", f(a.rre_deg), f(b.rre_deg)], ["RTE (cm)", f(a.rte_m, 100, 2), f(b.rte_m, 100, 2)],
    ["RMSE (cm)", f(a.rmse_m, 100, 2), f(b.rmse_m, 100, 2)],
    ["inliers", `${a.n_inliers ?? "-"} (${f(a.inlier_ratio, 100, 1)}%)`, `${b.n_inliers ?? "-"} (${f(b.inlier_ratio, 100, 1)}%)`],
    ["matcher", `${a.matcher || "-"}, ${a.method || "-"}`, `${b.matcher || "-"}, ${b.method || "-"}`], ["start", a.start, b.start],
    ...stages.map((k) => [`${k} (s)`, f(a.timings[k], 1, 2), f(b.timings[k], 1, 2)])];
  const show = (which) => async () => {
    try {
      const sc = await api(`/api/jobs/${a.id}/scene/compare`, { method: "POST", headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ other: b.id, show: which }) });
      showStepLabel(sc);
      $("#compare-shown").textContent = which === "other" ? `showing ${b.id}'s final pose` : `showing ${a.id}'s final pose`;
      if (which === "other") $("#step-label").textContent = `job ${b.id}: final pose (the other run; a step shows this run's again)`;
    } catch (e) { $("#job-error").textContent = `compare: ${e.message}`; }
  };
  const diff = d.config_diff.length ? el("table", { class: "diff" }, el("tr", {}, el("th", {}, "config"), el("th", {}, a.id), el("th", {}, b.id)),
    ...d.config_diff.map((r) => el("tr", { "data-key": r.key }, el("td", { class: "k" }, r.key),
      el("td", {}, r.a == null ? "-" : (Array.isArray(r.a) ? "given" : String(r.a))),
      el("td", {}, r.b == null ? "-" : (Array.isArray(r.b) ? "given" : String(r.b))))))
    : el("div", { class: "hint" }, "the same config");
  $("#compare").replaceChildren(
    el("table", { class: "cards" }, ...rows.map(([k, x, y], i) => el("tr", { "data-k": k }, el(i ? "td" : "th", { class: "k" }, k), el(i ? "td" : "th", { class: "a" }, x), el(i ? "td" : "th", { class: "b" }, y)))),
    diff,
    el("div", { class: "switch" }, el("button", { id: "compare-show-a", onclick: show("this") }, "this run's pose"),
      el("button", { id: "compare-show-b", onclick: show("other") }, `${b.id}'s pose`),
      el("span", { id: "compare-shown", class: "hint" }, "")));
  $("#compare-show-b").disabled = !b.transform;
  $("#compare").hidden = false;
}

$("#compare-go").addEventListener("click", async () => {
  const other = $("#compare-with").value;
  if (!state.job || !other) return;
  try { compareCard(await api(`/api/jobs/${state.job}/compare?other=${encodeURIComponent(other)}`)); }
  catch (e) { $("#job-error").textContent = `compare: ${e.message}`; }
});

window.addEventListener("popstate", () => {
  const id = new URLSearchParams(location.search).get("job");
  if (id) openJob(id, false);
});

// the server builds its pipeline (network weights, kernels) at start-up: say so until it is ready
async function showHealth() {
  try {
    const h = await api("/api/health");
    const st = (h.startup || {}).pipeline || "ready";
    $("#version").textContent = `v${h.version}` + (st === "building" ? " · loading the network…" :
      st.startsWith("failed") ? ` · start-up ${st}` : "");
    if (st === "building") setTimeout(showHealth, 1000);
  } catch (_) { /* offline */ }
}

async function init() {
  showHealth();
  try { const v = await api("/api/viewer"); state.viewer = v.rerun; } catch (_) { state.viewer = null; }
  const [, jobs] = await Promise.all([loadPairs(), loadJobs()]);
  const id = new URLSearchParams(location.search).get("job") || landingJob(jobs || []);
  if (id) openJob(id, false);
  state.jobsTimer = setInterval(() => { loadJobs(); refreshManual(); }, 1500);
}
init();

// -- the side column collapses, so the scene can take the page's width ----------------------------------
$("#toggle-side").addEventListener("click", () => {
  const collapsed = document.querySelector("main").classList.toggle("side-collapsed");
  $("#toggle-side").textContent = collapsed ? "show pairs & jobs" : "hide pairs & jobs";
  $("#toggle-side").setAttribute("aria-expanded", String(!collapsed));
});
