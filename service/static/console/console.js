// The regiontx web console: upload, submit, watch, view in 3D, download, list jobs.
// It uses the ordinary /v1 routes; the API key lives in this tab's sessionStorage.
import { PointViewer, decodePoints } from "/console/viewer.js";

const KEY_STORAGE = "regiontx-api-key";
const BUDGETS = [100000, 250000, 500000, 1000000, 2000000];
const DOWNLOADS = [
  ["labels_npy", "labels (.npy)"], ["labels_csv", "labels (.csv)"], ["labels_json", "labels (.json)"],
  ["result_ply", "result (.ply)"], ["result_las", "result (.las)"], ["result_laz", "result (.laz)"],
];
const $ = (id) => document.getElementById(id);
const state = { config: null, viewer: null, jobId: null, job: null, poll: null, points: null };

function apiKey() { return sessionStorage.getItem(KEY_STORAGE) || ""; }
function authHeaders(extra = {}) {
  const key = apiKey();
  return key ? { ...extra, Authorization: `Bearer ${key}` } : extra;
}

async function problemText(response) {
  try {
    const body = await response.json();
    return `${body.title || response.statusText}: ${body.detail || ""}`.trim();
  } catch { return `HTTP ${response.status}`; }
}

async function api(path, options = {}) {
  const response = await fetch(path, { ...options, headers: authHeaders(options.headers || {}) });
  if (!response.ok) throw new Error(await problemText(response));
  return response;
}
const apiJson = async (path, options) => (await api(path, options)).json();

// POST a file to /v1/uploads with an upload progress bar; resolves to the upload record.
function upload(file, label) {
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open("POST", `/v1/uploads?filename=${encodeURIComponent(file.name)}`);
    for (const [name, value] of Object.entries(authHeaders({ "Content-Type": "application/octet-stream" })))
      xhr.setRequestHeader(name, value);
    xhr.upload.onprogress = (e) => {
      if (!e.lengthComputable) return;
      const share = e.loaded / e.total;
      $("upload-bar").style.width = `${(100 * share).toFixed(1)}%`;
      $("upload-state").textContent = `uploading ${label}: ${(e.loaded / 1e6).toFixed(1)} of ${(e.total / 1e6).toFixed(1)} MB`;
    };
    xhr.onload = () => {
      let body = {};
      try { body = JSON.parse(xhr.responseText); } catch { /* not JSON */ }
      if (xhr.status === 201) resolve(body);
      else reject(new Error(`${body.title || "upload failed"}: ${body.detail || xhr.status}`));
    };
    xhr.onerror = () => reject(new Error("the upload could not reach the service"));
    xhr.send(file);
  });
}

// -- the form -----------------------------------------------------------------------------

const shown = (value) => (value === null || value === undefined ? "none" : String(value));

function optionField(option) {
  // One field of a method's options model (model.growth.options); empty means the method's default.
  const label = document.createElement("label");
  label.textContent = option.name.replaceAll("_", " ");
  const needs = option.requires.length ? ` (needs ${option.requires.join("; ")})` : "";
  label.title = `${option.doc}${needs}`;
  let field;
  if (option.kind === "bool" || option.kind === "choice") {
    field = document.createElement("select");
    const values = option.kind === "bool" ? ["true", "false"] : option.choices;
    field.append(new Option(`default (${shown(option.default)})`, ""), ...values.map((v) => new Option(v, v)));
  } else {
    field = document.createElement("input");
    field.type = option.kind === "text" ? "text" : "number";
    if (option.kind === "int") field.step = "1"; else if (option.kind === "number") field.step = "any";
    if (option.minimum !== null) field.min = option.minimum;
    if (option.maximum !== null) field.max = option.maximum;
    field.placeholder = `default ${shown(option.default)}`;
  }
  field.id = `opt-${option.name}`;
  field.dataset.option = option.name;
  field.dataset.kind = option.kind;
  label.append(field);
  return label;
}

function buildOptionFields(config) {
  // The chosen method's options, grouped by pipeline stage; plugins without a model get none.
  const fields = $("option-fields");
  fields.replaceChildren();
  const options = (config.method_options || {})[$("method").value] || [];
  const stages = [...new Set(options.map((o) => o.stage))];
  for (const stage of stages) {
    const group = document.createElement("fieldset");
    group.dataset.stage = stage;
    const legend = document.createElement("legend");
    legend.textContent = stage;
    group.append(legend, ...options.filter((o) => o.stage === stage).map(optionField));
    fields.append(group);
  }
}

function buildForm(config) {
  const select = $("method");
  select.replaceChildren(...config.methods.map((name) => new Option(name, name, false, name === config.default_method)));
  const props = config.params_schema.properties || {};
  const fields = $("param-fields");
  fields.replaceChildren();
  for (const name of ["voxel_size", "min_region_points", "seed", "device"]) {
    const prop = props[name];
    if (!prop) continue;
    const types = prop.anyOf ? prop.anyOf.map((t) => t.type) : [prop.type];
    const numeric = types.includes("number") || types.includes("integer");
    const label = document.createElement("label");
    label.textContent = name.replaceAll("_", " ");
    const input = document.createElement("input");
    input.type = numeric ? "number" : "text";
    input.id = `param-${name}`;
    input.dataset.param = name;
    input.dataset.kind = types.includes("integer") ? "integer" : numeric ? "number" : "string";
    if (types.includes("integer")) input.step = "1"; else if (numeric) input.step = "any";
    const limits = prop.anyOf ? prop.anyOf.find((t) => t.type !== "null") || {} : prop;
    if (limits.minimum !== undefined) input.min = limits.minimum;
    if (limits.maximum !== undefined) input.max = limits.maximum;
    input.placeholder = prop.default !== undefined && prop.default !== null ? `default ${prop.default}` : "default";
    input.title = prop.description || "";
    label.append(input);
    fields.append(label);
  }
  buildOptionFields(config);
  select.addEventListener("change", () => buildOptionFields(config));
  const budget = $("budget");
  const start = softwareWebGL() ? BUDGETS[0] : config.default_point_limit;
  budget.replaceChildren(...BUDGETS.filter((n) => n <= config.display_points)
    .map((n) => new Option(n.toLocaleString("en"), n, false, n === start)));
}

// True when WebGL is drawn on the CPU (SwiftShader, llvmpipe): start with a small budget.
function softwareWebGL() {
  const gl = document.createElement("canvas").getContext("webgl");
  if (!gl) return false;
  const info = gl.getExtension("WEBGL_debug_renderer_info");
  const renderer = info ? String(gl.getParameter(info.UNMASKED_RENDERER_WEBGL)) : "";
  return /swiftshader|llvmpipe|software/i.test(renderer);
}

function params() {
  const out = { method: $("method").value };
  for (const input of document.querySelectorAll("#param-fields input")) {
    if (input.value === "") continue;
    const kind = input.dataset.kind;
    out[input.dataset.param] = kind === "integer" ? parseInt(input.value, 10) : kind === "number" ? parseFloat(input.value) : input.value;
  }
  const options = {};
  for (const field of document.querySelectorAll("#option-fields [data-option]")) {
    if (field.value === "") continue; // left at the method's default
    const kind = field.dataset.kind;
    const name = field.dataset.option;
    if (kind === "bool") options[name] = field.value === "true";
    else if (kind === "int") options[name] = parseInt(field.value, 10);
    else if (kind === "number") options[name] = parseFloat(field.value);
    else options[name] = field.value;
  }
  const text = $("options").value.trim();
  if (text) {
    let extra;
    try { extra = JSON.parse(text); } catch { throw new Error("method options must be a JSON object"); }
    if (typeof extra !== "object" || Array.isArray(extra) || extra === null) throw new Error("method options must be a JSON object");
    Object.assign(options, extra);
  }
  if (Object.keys(options).length) out.options = options;
  return out;
}

async function submit(event) {
  event.preventDefault();
  const file = $("file").files[0];
  if (!file) { $("upload-state").textContent = "choose a point cloud file first"; return; }
  $("submit").disabled = true;
  try {
    const body = { params: params() };
    const uploaded = await upload(file, file.name);
    body.upload_id = uploaded.id;
    const gt = $("gt-file").files[0];
    if (gt) body.ground_truth_upload_id = (await upload(gt, gt.name)).id;
    const field = $("gt-field").value.trim();
    if (field) body.ground_truth_field = field;
    $("upload-state").textContent = "submitting";
    const job = await apiJson("/v1/jobs", {
      method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body),
    });
    $("upload-state").textContent = `job ${job.id} submitted`;
    openJob(job.id);
    listJobs();
  } catch (error) {
    $("upload-state").textContent = error.message;
    $("upload-bar").style.width = "0";
  } finally {
    $("submit").disabled = false;
  }
}

// -- one job ------------------------------------------------------------------------------

function openJob(jobId) {
  clearTimeout(state.poll);
  state.jobId = jobId;
  state.job = null;
  $("job-id").textContent = jobId;
  $("result").hidden = true;
  $("job-error").hidden = true;
  $("cancel-job").hidden = true;
  watch(jobId);
}

async function watch(jobId) {
  if (state.jobId !== jobId) return;
  let job;
  try { job = await apiJson(`/v1/jobs/${jobId}`); } catch (error) {
    $("job-state").textContent = error.message;
    return;
  }
  if (state.jobId !== jobId) return;
  state.job = job;
  const eta = job.eta_seconds != null ? `, about ${Math.ceil(job.eta_seconds)} s left` : "";
  $("job-state").textContent = `${job.status} · ${job.stage} · ${(100 * job.progress).toFixed(0)} %${job.status === "running" ? eta : ""}`
    + ` · ${job.input.filename} (${(job.input.points || 0).toLocaleString("en")} points, ${job.params.method})`;
  $("job-state").dataset.status = job.status;
  $("job-bar").style.width = `${(100 * job.progress).toFixed(1)}%`;
  $("cancel-job").hidden = !["queued", "running"].includes(job.status) || job.cancel_requested;
  if (job.status === "succeeded") { showResult(job); listJobs(); return; }
  if (job.status === "failed" || job.status === "canceled") {
    if (job.error) { $("job-error").hidden = false; $("job-error").textContent = `${job.error.title}: ${job.error.detail}`; }
    listJobs();
    return;
  }
  state.poll = setTimeout(() => watch(jobId), 700);
}

async function download(path, filename) {
  const blob = await (await api(path)).blob();
  const url = URL.createObjectURL(blob);
  const anchor = document.createElement("a");
  anchor.href = url;
  anchor.download = filename;
  document.body.append(anchor);
  anchor.click();
  anchor.remove();
  setTimeout(() => URL.revokeObjectURL(url), 60000);
}

function showDownloads(job) {
  const list = $("downloads");
  list.replaceChildren();
  for (const [name, text] of DOWNLOADS) {
    const path = job.links[name];
    if (!path) continue;
    const ext = name.split("_")[1];
    const filename = `${job.id}-${name.startsWith("labels") ? "labels" : "instances"}.${ext}`;
    const item = document.createElement("li");
    const anchor = document.createElement("a");
    anchor.href = path;
    anchor.textContent = text;
    anchor.dataset.download = name;
    anchor.addEventListener("click", (e) => {
      e.preventDefault();
      download(path, filename).catch((error) => { item.dataset.error = error.message; anchor.textContent = `${text}: ${error.message}`; });
    });
    item.append(anchor);
    list.append(item);
  }
}

async function showMetrics(job) {
  const body = $("metrics").tBodies[0];
  body.replaceChildren();
  const rows = [["instances", job.instances], ["points", job.points]];
  if (job.links.metrics) {
    try {
      const metrics = await apiJson(job.links.metrics);
      for (const name of ["ari", "ami", "nmi", "precision", "recall", "miou", "instances_true", "instances_pred"])
        if (metrics[name] !== undefined) rows.push([name, metrics[name]]);
    } catch (error) { rows.push(["metrics", error.message]); }
  } else rows.push(["metrics", "submit with ground truth to get scores"]);
  for (const [name, value] of rows) {
    const tr = body.insertRow();
    tr.insertCell().textContent = name;
    tr.insertCell().textContent = typeof value === "number" && !Number.isInteger(value) ? value.toFixed(4) : String(value ?? "");
  }
}

async function showPreviews(job) {
  const box = $("previews");
  box.replaceChildren();
  for (const view of state.config.preview_views) {
    const path = job.links[`preview_${view}`];
    if (!path) continue;
    try {
      const blob = await (await api(path)).blob();
      const img = document.createElement("img");
      img.alt = `${view} preview`;
      img.src = URL.createObjectURL(blob);
      box.append(img);
    } catch (error) { box.append(document.createTextNode(error.message)); }
  }
}

async function loadPoints(job) {
  const viewerState = $("viewer-state");
  if (!job.links.points) { viewerState.textContent = "no display points for this job"; return; }
  const limit = $("budget").value;
  viewerState.textContent = "loading points…";
  try {
    const buffer = await (await api(`${job.links.points}?limit=${limit}`)).arrayBuffer();
    if (state.jobId !== job.id) return;
    const points = decodePoints(buffer);
    state.points = points;
    if (!state.viewer) state.viewer = new PointViewer($("viewer"), showPick);
    state.viewer.setPoints(points);
    const instances = points.sizes.filter((n) => n > 0).length;
    viewerState.textContent = `${points.count.toLocaleString("en")} of ${points.totalPoints.toLocaleString("en")} points shown · ${instances.toLocaleString("en")} instances`;
    viewerState.dataset.points = points.count;
  } catch (error) { viewerState.textContent = error.message; }
}

function showPick(index) {
  const pick = $("pick");
  if (index < 0 || !state.points) { pick.textContent = "no point there"; delete pick.dataset.instance; return; }
  const label = state.points.labels[index];
  if (label < 0) { pick.textContent = "point not processed (non-finite input)"; return; }
  const size = state.points.sizes[label] || 0;
  pick.textContent = `instance #${label} · ${size.toLocaleString("en")} points`;
  pick.dataset.instance = label;
}

function showResult(job) {
  $("result").hidden = false;
  showDownloads(job);
  showMetrics(job);
  showPreviews(job);
  loadPoints(job);
}

// -- the job list -------------------------------------------------------------------------

async function listJobs() {
  const body = $("jobs").tBodies[0];
  try {
    const page = await apiJson("/v1/jobs?limit=20");
    body.replaceChildren();
    for (const job of page.items) {
      const tr = body.insertRow();
      tr.dataset.job = job.id;
      for (const text of [job.id.slice(0, 8), job.input.filename, job.status, job.instances ?? "", job.created_at.slice(0, 19).replace("T", " ")])
        tr.insertCell().textContent = text;
      tr.addEventListener("click", () => openJob(job.id));
    }
    if (!page.items.length) body.insertRow().insertCell().textContent = "no jobs yet";
  } catch (error) {
    body.replaceChildren();
    body.insertRow().insertCell().textContent = error.message;
  }
}

// -- start --------------------------------------------------------------------------------

function showKeyState() {
  const needed = state.config && state.config.auth_required;
  $("key-state").textContent = apiKey() ? "key set" : needed ? "this service needs a key" : "no key needed";
}

function wire() {
  $("api-key").value = apiKey();
  $("key-form").addEventListener("submit", (e) => {
    e.preventDefault();
    sessionStorage.setItem(KEY_STORAGE, $("api-key").value.trim());
    showKeyState();
    listJobs();
  });
  const drop = $("drop");
  const chosen = () => { const f = $("file").files[0]; $("file-name").textContent = f ? `${f.name} (${(f.size / 1e6).toFixed(2)} MB)` : "no file chosen"; };
  $("file").addEventListener("change", chosen);
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    if (e.dataTransfer.files.length) { $("file").files = e.dataTransfer.files; chosen(); }
  });
  $("job-form").addEventListener("submit", submit);
  $("refresh-jobs").addEventListener("click", listJobs);
  $("cancel-job").addEventListener("click", async () => {
    if (!state.job) return;
    try { await api(state.job.links.cancel, { method: "POST" }); } catch (error) { $("job-state").textContent = error.message; }
    $("cancel-job").hidden = true;
  });
  for (const mode of ["instance", "input"]) {
    $(`colour-${mode}`).addEventListener("click", () => {
      $("colour-instance").classList.toggle("on", mode === "instance");
      $("colour-input").classList.toggle("on", mode === "input");
      if (state.viewer) state.viewer.setColourMode(mode);
    });
  }
  $("budget").addEventListener("change", () => { if (state.job && state.job.status === "succeeded") loadPoints(state.job); });
  $("reset-view").addEventListener("click", () => { if (state.viewer) { state.viewer.resetCamera(); state.viewer.draw(); } });
}

async function start() {
  wire();
  try {
    state.config = await (await fetch("/console/config.json")).json();
    buildForm(state.config);
  } catch (error) { $("upload-state").textContent = `could not load the service's options: ${error.message}`; }
  showKeyState();
  listJobs();
}

start();
