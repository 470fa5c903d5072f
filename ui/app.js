// The page: /ui/ lists studies and jobs (live over SSE) with the upload and
// submit form; /ui/jobs/{id} shows one job. Plain ES module, no framework.

import * as api from "./api.js";
import { Viewer, parsePly, OVERLAY_COLORMAPS } from "./viewer.js";
import { drawPolarMap, segmentTarget } from "./polar.js";

const $ = (id) => document.getElementById(id);

/// What tests and people can read about the page's state.
const status = {
  view: null,
  viewer: { state: "idle", volumes: 0, meshes: [], error: null },
  lastError: null,
};
window.cardiofuse = status;

function showMessage(text, kind = "error") {
  const box = $("message");
  box.textContent = text;
  box.dataset.kind = kind;
  box.hidden = !text;
}

function reportError(error) {
  const text = api.describe(error);
  status.lastError = { status: error && error.status, text };
  showMessage(text, "error");
}

function cell(row, text, className) {
  const td = document.createElement("td");
  if (text instanceof Node) td.appendChild(text);
  else td.textContent = text === null || text === undefined ? "—" : String(text);
  if (className) td.className = className;
  row.appendChild(td);
  return td;
}

function shortId(id) {
  return id.slice(0, 8) + "…" + id.slice(-4);
}

function formatTime(rfc3339) {
  if (!rfc3339) return "—";
  const d = new Date(rfc3339);
  return d.toLocaleString(undefined, { dateStyle: "short", timeStyle: "medium" });
}

function progressElement(value, label) {
  const p = document.createElement("progress");
  p.max = 1;
  p.value = value || 0;
  p.setAttribute("aria-label", label);
  return p;
}

// ---------------------------------------------------------------- token

function setupToken() {
  const input = $("token");
  input.value = api.token();
  $("token-form").addEventListener("submit", (e) => {
    e.preventDefault();
    api.setToken(input.value.trim());
    showMessage("Access token saved for this tab.", "info");
    route();
  });
  $("token-clear").addEventListener("click", () => {
    api.setToken("");
    input.value = "";
    showMessage("Access token cleared.", "info");
  });
}

// ---------------------------------------------------------------- list view

const followed = new Map(); // job id → AbortController of its event stream

function jobRow(job) {
  const row = document.createElement("tr");
  row.id = `job-${job.id}`;
  const link = document.createElement("a");
  link.href = `/ui/jobs/${job.id}`;
  link.textContent = shortId(job.id);
  link.title = job.id;
  cell(row, link);
  cell(row, (job.options && job.options.method) || "—");
  cell(row, job.state, `state state-${job.state}`);
  const td = cell(row, progressElement(job.progress, `Progress of job ${shortId(job.id)}`));
  const stage = document.createElement("span");
  stage.className = "stage";
  stage.textContent = job.stage ? ` ${job.stage}` : "";
  td.appendChild(stage);
  cell(row, job.needs_review === null || job.needs_review === undefined ? "—" : job.needs_review ? "needs review" : "ok");
  cell(row, formatTime(job.created_at));
  return row;
}

function updateJobRow(id, body) {
  const row = document.getElementById(`job-${id}`);
  if (!row) return;
  const stateCell = row.children[2];
  stateCell.textContent = body.state;
  stateCell.className = `state state-${body.state}`;
  row.children[3].querySelector("progress").value = body.progress;
  row.children[3].querySelector(".stage").textContent = body.stage ? ` ${body.stage}` : "";
}

async function follow(id, onEvent) {
  if (followed.has(id)) return;
  const controller = new AbortController();
  followed.set(id, controller);
  try {
    for await (const e of api.events(`/v1/jobs/${id}/events`, controller.signal)) {
      // `end` carries the terminal state
      onEvent(JSON.parse(e.data));
      if (e.event === "end") break;
    }
  } catch (error) {
    if (error.name !== "AbortError") reportError(error);
  } finally {
    followed.delete(id);
  }
}

const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);

async function refreshJob(id) {
  const job = await api.getJson(`/v1/jobs/${id}`);
  const row = document.getElementById(`job-${id}`);
  if (row) row.replaceWith(jobRow(job));
  return job;
}

function followRow(job) {
  if (TERMINAL.has(job.state)) return;
  follow(job.id, (body) => {
    updateJobRow(job.id, body);
    if (TERMINAL.has(body.state)) refreshJob(job.id).catch(reportError);
  });
}

async function loadJobs() {
  const page = await api.getJson("/v1/jobs?limit=50");
  const body = $("jobs-table").tBodies[0];
  body.replaceChildren(...page.items.map(jobRow));
  if (!page.items.length) {
    const row = body.insertRow();
    const td = cell(row, "No jobs yet.");
    td.colSpan = 6;
  }
  page.items.forEach(followRow);
}

async function loadStudies() {
  const page = await api.getJson("/v1/studies?limit=100");
  const body = $("studies-table").tBodies[0];
  body.replaceChildren();
  for (const s of page.items) {
    const row = body.insertRow();
    cell(row, shortId(s.id)).title = s.id;
    cell(row, s.modality);
    cell(row, s.format);
    cell(row, s.dims ? s.dims.join(" × ") : "—");
    cell(row, s.spacing ? s.spacing.map((v) => v.toFixed(2)).join(" × ") : "—");
    cell(row, formatTime(s.created_at));
  }
  for (const [selectId, modality] of [["cta-study", "CT"], ["spect-study", "NM"]]) {
    const select = $(selectId);
    const keep = select.value;
    select.replaceChildren(select.options[0]);
    for (const s of page.items.filter((x) => x.modality === modality && x.state !== "importing" && x.state !== "failed")) {
      const o = document.createElement("option");
      o.value = s.id;
      o.textContent = `${shortId(s.id)} · ${s.dims ? s.dims.join("×") : ""} · ${formatTime(s.created_at)}`;
      select.appendChild(o);
    }
    select.value = keep;
  }
}

async function loadMethods() {
  const methods = await api.getJson("/v1/methods");
  const method = $("method");
  const compare = $("compare");
  method.replaceChildren();
  compare.replaceChildren();
  for (const m of methods) {
    for (const select of [method, compare]) {
      const o = document.createElement("option");
      o.value = m.name;
      o.textContent = m.available ? m.name : `${m.name} (unavailable)`;
      o.disabled = !m.available;
      o.title = m.summary;
      select.appendChild(o);
    }
  }
  const first = methods.find((m) => m.available && m.name === "bcpd++") || methods.find((m) => m.available);
  if (first) method.value = first.name;
  const describeMethod = () => {
    const m = methods.find((x) => x.name === method.value);
    $("method-description").textContent = m ? m.summary : "";
  };
  method.addEventListener("change", describeMethod);
  describeMethod();
}

async function uploadStudy(file, modality) {
  const form = new FormData();
  form.append("modality", modality);
  form.append("file", file, file.name);
  const response = await api.request("/v1/studies", { method: "POST", body: form });
  return (await response.json()).id;
}

async function studyFor(fileInput, select, modality, label) {
  if (select.value) return select.value;
  const file = fileInput.files[0];
  if (!file) throw new Error(`choose a ${label} file or a stored ${label} study`);
  $("submit-status").textContent = `Uploading the ${label} (${(file.size / 1e6).toFixed(1)} MB)…`;
  return uploadStudy(file, modality);
}

function setupSubmit() {
  $("submit-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    const button = $("submit-job");
    button.disabled = true;
    showMessage("");
    try {
      let extra;
      try {
        extra = JSON.parse($("options-json").value || "{}");
      } catch (err) {
        throw new Error(`the advanced options are not valid JSON: ${err.message}`);
      }
      if (typeof extra !== "object" || extra === null || Array.isArray(extra)) throw new Error("the advanced options must be a JSON object");
      const cta = await studyFor($("cta-file"), $("cta-study"), "CT", "CTA");
      const spect = await studyFor($("spect-file"), $("spect-study"), "NM", "SPECT");
      const method = $("method").value;
      const compare = [...$("compare").selectedOptions].map((o) => o.value).filter((m) => m !== method);
      const body = { ...extra, cta_study_id: cta, spect_study_id: spect, method };
      if (compare.length) body.compare_methods = compare;
      if (!["scanner", "manual"].includes(method)) body.coarse_registration = $("coarse").checked;
      $("submit-status").textContent = "Submitting the job…";
      const job = await api.postJson("/v1/jobs", body, { "Idempotency-Key": crypto.randomUUID() });
      $("submit-status").textContent = `Job ${shortId(job.id)} submitted.`;
      $("submit-status").dataset.jobId = job.id;
      await Promise.all([loadJobs(), loadStudies()]);
    } catch (error) {
      $("submit-status").textContent = "";
      if (error instanceof api.ApiError) reportError(error);
      else showMessage(`Cannot submit: ${error.message}.`);
    } finally {
      button.disabled = false;
    }
  });
}

async function showList() {
  status.view = "list";
  $("list-view").hidden = false;
  $("job-view").hidden = true;
  document.title = "cardiofuse — jobs";
  try {
    await Promise.all([loadMethods(), loadJobs(), loadStudies()]);
    status.listLoaded = true;
  } catch (error) {
    reportError(error);
  }
}

// ---------------------------------------------------------------- job view

function setViewerStatus(state, text) {
  const el = $("viewer-status");
  status.viewer.state = state;
  el.dataset.state = state;
  el.dataset.volumes = String(status.viewer.volumes);
  el.dataset.meshes = status.viewer.meshes.join(" ");
  el.textContent = text;
}

function fillTable(table, rows) {
  const body = table.tBodies[0];
  body.replaceChildren();
  for (const values of rows) {
    const row = body.insertRow();
    values.forEach((v) => cell(row, v));
  }
  if (!rows.length) {
    const row = body.insertRow();
    cell(row, "None.").colSpan = table.tHead.rows[0].cells.length;
  }
}

function formatValue(v) {
  if (typeof v !== "number") return v;
  if (Number.isInteger(v)) return String(v);
  return Math.abs(v) >= 1000 || Math.abs(v) < 0.01 ? v.toExponential(3) : v.toFixed(3);
}

const REASONS = {
  surface_residual_high: "The registered SPECT epicardium stays far from the CTA one.",
  landmark_residual_high: "Paired landmarks stay far apart after registration.",
  coarse_fine_disagree: "The fine stage moved the SPECT far from the coarse placement.",
  methods_disagree: "A compared method's transform departs far from the main one.",
  roll_off_peak: "The uptake/myocardium agreement peaks at another roll about the long axis.",
  roll_ambiguous: "The agreement does not single out the roll (or too little RV uptake).",
  uptake_mismatch: "The SPECT uptake hardly follows the CTA LV myocardium.",
  coarse_stage_off: "The landmark (coarse) stage was off.",
  qa_incomplete: "A QA signal could not be computed.",
};

function renderJobDetails(job) {
  $("job-title").textContent = `Job ${job.id}`;
  document.title = `cardiofuse — job ${shortId(job.id)}`;
  const state = $("job-state");
  state.textContent = job.state;
  state.className = `state state-${job.state}`;
  $("job-progress").value = job.progress;
  $("job-stage").textContent = job.stage ? `stage: ${job.stage}` : "";
  fillTable($("metrics"), job.metrics.filter((m) => !m.name.startsWith("stage.")).map((m) => [m.name, formatValue(m.value), m.unit || ""]));
  fillTable($("timings"), job.stage_timings.map((t) => [t.stage, t.wall_time_s.toFixed(2)]));
  const flag = $("qa-flag");
  const reasons = $("qa-reasons");
  reasons.replaceChildren();
  if (job.needs_review === null || job.needs_review === undefined) {
    flag.textContent = job.state === "succeeded" ? "No QA verdict (QA is for the automatic methods)." : "QA runs when the job succeeds.";
    flag.className = "qa";
  } else {
    flag.textContent = job.needs_review ? "⚠ Needs review before use" : "✓ No QA concern";
    flag.className = job.needs_review ? "qa qa-review" : "qa qa-ok";
    for (const r of job.review_reasons) {
      const li = document.createElement("li");
      li.textContent = `${r}: ${REASONS[r] || ""}`;
      reasons.appendChild(li);
    }
  }
  if (job.error) {
    flag.textContent = `Failed: ${job.error.title}${job.error.detail ? ` — ${job.error.detail}` : ""}`;
    flag.className = "qa qa-review";
  }
}

async function downloadWithToken(e, href, name) {
  if (!api.token()) return; // a plain link works when the server needs no token
  e.preventDefault();
  try {
    const blob = await (await api.request(href)).blob();
    const url = URL.createObjectURL(blob);
    const a = document.createElement("a");
    a.href = url;
    a.download = name;
    a.click();
    setTimeout(() => URL.revokeObjectURL(url), 10_000);
  } catch (error) {
    reportError(error);
  }
}

function renderDownloads(artifacts) {
  const list = $("downloads");
  list.replaceChildren();
  for (const a of artifacts) {
    const li = document.createElement("li");
    const link = document.createElement("a");
    link.href = a.href;
    link.textContent = a.name;
    link.setAttribute("download", a.name);
    link.addEventListener("click", (e) => downloadWithToken(e, a.href, a.name));
    li.appendChild(link);
    li.append(` (${(a.bytes / 1024).toFixed(0)} KiB)`);
    list.appendChild(li);
  }
}

const MESH_STYLE = {
  cta_lv_epi: { artifact: "cta_lv_epi.ply", rgba: [0, 200, 255, 255], radius: 0.9 },
  spect_lv_epi_registered: { artifact: "spect_lv_epi_registered.ply", rgba: [255, 60, 220, 255], radius: 0.7 },
  landmarks: { artifact: "landmarks.ply", rgba: [60, 255, 60, 255], radius: 3 },
};

async function setupViewer(job, artifacts) {
  const names = new Set(artifacts.map((a) => a.name));
  const base = `/v1/jobs/${job.id}/artifacts/`;
  const viewer = new Viewer($("viewer"));
  status.viewerObject = viewer;
  setViewerStatus("loading", "Loading the CTA and the fused SPECT…");
  await viewer.attach();
  const [cta, spect] = await Promise.all([
    api.getBuffer(`/v1/studies/${job.cta_study_id}/volume`),
    api.getBuffer(`${base}spect_on_cta.nii.gz`),
  ]);
  await viewer.loadVolumes(cta, spect);
  status.viewer.volumes = viewer.nv.volumes.length;
  const surfaces = {};
  for (const [name, style] of Object.entries(MESH_STYLE)) {
    if (!names.has(style.artifact)) continue;
    const text = await (await api.request(base + style.artifact)).text();
    const points = parsePly(text);
    surfaces[name] = points;
    viewer.addPoints(name, points, style.rgba, style.radius);
    status.viewer.meshes.push(name);
  }
  for (const box of document.querySelectorAll("[data-mesh]")) {
    box.disabled = !surfaces[box.dataset.mesh];
    box.onchange = () => viewer.setMeshVisible(box.dataset.mesh, box.checked);
  }
  const readout = (p) => {
    $("cx").value = p[0].toFixed(1);
    $("cy").value = p[1].toFixed(1);
    $("cz").value = p[2].toFixed(1);
    const v = viewer.spectAt(p);
    $("spect-value").textContent = Number.isFinite(v) ? `SPECT ${formatValue(v)}` : "";
  };
  viewer.onLocation = readout;
  const lv = surfaces.cta_lv_epi;
  if (lv && lv.length) {
    const c = lv.reduce((s, p) => [s[0] + p[0], s[1] + p[1], s[2] + p[2]], [0, 0, 0]).map((v) => v / lv.length);
    viewer.setCrosshairLps(c);
  } else {
    readout(viewer.crosshairLps());
  }
  viewer.nv.drawScene();
  return { viewer, surfaces };
}

function setupControls(viewer) {
  const colormap = $("colormap");
  colormap.replaceChildren(...OVERLAY_COLORMAPS.map((n) => new Option(n, n)));
  colormap.value = "warm";
  colormap.onchange = () => viewer.setColormap(colormap.value);
  $("opacity").oninput = () => {
    const v = Number($("opacity").value);
    $("opacity-value").textContent = `${v} %`;
    viewer.setOpacity(v / 100);
  };
  $("threshold").oninput = () => {
    const v = Number($("threshold").value);
    $("threshold-value").textContent = `${v} %`;
    viewer.setThreshold(v / 100);
  };
  $("layout").onchange = () => viewer.nv.setSliceType(Number($("layout").value));
  $("viewer-controls").onsubmit = (e) => {
    e.preventDefault();
    const p = ["cx", "cy", "cz"].map((id) => Number($(id).value));
    if (p.every(Number.isFinite)) viewer.setCrosshairLps(p);
  };
}

async function setupPolar(artifacts, job, surfaces, viewer) {
  const svg = $("polar");
  if (!artifacts.some((a) => a.name === "polar_map.json")) {
    $("polar-status").textContent = "No polar map: it needs an automatic method with the landmark stage.";
    svg.replaceChildren();
    return;
  }
  const polar = await api.getJson(`/v1/jobs/${job.id}/artifacts/polar_map.json`);
  status.polar = polar;
  drawPolarMap(svg, polar, (seg) => {
    const target = segmentTarget(polar, seg.id, surfaces.cta_lv_epi);
    if (viewer) viewer.setCrosshairLps(target);
    for (const p of svg.querySelectorAll(".segment")) p.classList.toggle("selected", p.dataset.segment === String(seg.id));
    $("polar-status").textContent = `Crosshair at segment ${seg.id} (${seg.name}, ${seg.territory}).`;
    status.selectedSegment = { id: seg.id, target };
  });
  fillTable(
    $("territories"),
    polar.territories.map((t) => [t.territory, t.segments.join(", "), t.percent_of_max === null ? "no data" : `${t.percent_of_max.toFixed(0)} %`]),
  );
}

async function showJob(id) {
  status.view = "job";
  $("list-view").hidden = true;
  $("job-view").hidden = false;
  let job;
  try {
    job = await api.getJson(`/v1/jobs/${id}`);
  } catch (error) {
    reportError(error);
    setViewerStatus("error", "The job could not be loaded.");
    return;
  }
  renderJobDetails(job);
  if (!TERMINAL.has(job.state)) {
    setViewerStatus("waiting", "The viewer opens when the job has succeeded.");
    await follow(id, (body) => {
      $("job-state").textContent = body.state;
      $("job-state").className = `state state-${body.state}`;
      $("job-progress").value = body.progress;
      $("job-stage").textContent = body.stage ? `stage: ${body.stage}` : "";
    });
    job = await api.getJson(`/v1/jobs/${id}`);
    renderJobDetails(job);
  }
  if (job.state !== "succeeded") {
    setViewerStatus("error", `No result to show: the job is ${job.state}.`);
    return;
  }
  try {
    const artifacts = (await api.getJson(`/v1/jobs/${id}/artifacts`)).items;
    renderDownloads(artifacts);
    const { viewer, surfaces } = await setupViewer(job, artifacts);
    setupControls(viewer);
    await setupPolar(artifacts, job, surfaces, viewer);
    // ready only when every control works
    setViewerStatus(
      "ready",
      `Rendered: CTA and fused SPECT${status.viewer.meshes.length ? `, ${status.viewer.meshes.length} surface/landmark layers` : " (this method writes no surfaces)"}.`,
    );
  } catch (error) {
    status.viewer.error = String(error && error.message ? error.message : error);
    setViewerStatus("error", `The viewer failed: ${api.describe(error)}`);
    if (error instanceof api.ApiError) reportError(error);
  }
}

// ---------------------------------------------------------------- routing

function route() {
  for (const c of followed.values()) c.abort();
  status.loaded = false;
  const m = /^\/ui\/jobs\/([^/]+)\/?$/.exec(location.pathname);
  status.ready = (m ? showJob(decodeURIComponent(m[1])) : showList()).then(() => {
    status.loaded = true;
  });
}

setupToken();
setupSubmit();
route();
