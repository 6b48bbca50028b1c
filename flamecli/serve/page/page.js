// The page of `flame serve`: plain JavaScript, no build step. Submits a render job
// (POST /jobs), polls it (GET /jobs/{id}), shows the preview and offers the zip.
"use strict";

const $ = (id) => document.getElementById(id);
const KNOBS = ["volume", "height", "spread", "turbulence"];
let current = null;   // the job being watched
let timer = null;

function headers(extra) {
  const h = Object.assign({}, extra || {});
  const token = $("token").value || sessionStorage.getItem("flame-token") || "";
  if (token) h["Authorization"] = "Bearer " + token;
  return h;
}

async function api(path, options) {
  const opts = Object.assign({}, options || {});
  opts.headers = headers(opts.headers);
  const response = await fetch(path, opts);
  if (!response.ok) {
    let message = response.status + " " + response.statusText;
    try {
      const body = await response.json();
      if (body && body.error) message = (body.error.field ? body.error.field + ": " : "") + body.error.message;
    } catch (e) { /* not JSON */ }
    throw new Error(message);
  }
  return response;
}

function showError(message) {
  $("error").textContent = message;
  $("error").hidden = !message;
}

async function loadPresets() {
  try {
    const data = await (await api("/presets")).json();
    const select = $("preset");
    select.textContent = "";
    for (const p of data.presets) {
      const option = document.createElement("option");
      option.value = p.key;
      option.textContent = p.name + (p.description ? " — " + p.description : "");
      if (p.key === "default") option.selected = true;
      select.appendChild(option);
    }
  } catch (e) {
    $("job").hidden = false;
    showError("could not list the presets: " + e.message);
  }
}

function jobBody() {
  const knobs = {};
  for (const k of KNOBS) knobs[k] = parseFloat($("knob-" + k).value);
  const options = {
    duration: parseFloat($("duration").value),
    fps: parseFloat($("fps").value),
    size: $("size").value.trim() || "auto",
    renderer: $("renderer").value,
    preview: "gif",
  };
  if ($("preroll").value !== "") options.preroll = parseFloat($("preroll").value);
  return { kind: "render", preset: $("preset").value || "default", knobs: knobs, options: options };
}

async function submit(event) {
  event.preventDefault();
  if ($("token").value) sessionStorage.setItem("flame-token", $("token").value);
  showError("");
  $("result").hidden = true;
  $("job").hidden = false;
  try {
    const response = await api("/jobs", {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify(jobBody()),
    });
    const job = await response.json();
    current = job.id;
    $("job-id").textContent = job.id;
    $("job-state").textContent = job.state;
    $("progress").removeAttribute("value");
    if (timer) clearTimeout(timer);
    poll(job.id);
  } catch (e) {
    $("job-state").textContent = "not submitted";
    showError(e.message);
  }
}

async function poll(id) {
  if (id !== current) return;
  let job;
  try {
    job = await (await api("/jobs/" + id)).json();
  } catch (e) {
    showError(e.message);
    timer = setTimeout(() => poll(id), 2000);
    return;
  }
  $("job-state").textContent = job.state;
  const p = job.progress;
  if (p.frames_total) {
    $("progress").max = p.frames_total;
    if (p.frames_done !== null) $("progress").value = p.frames_done;
    let text = (p.frames_done === null ? 0 : p.frames_done) + " / " + p.frames_total + " frames";
    if (p.elapsed_s !== null) text += ", " + p.elapsed_s.toFixed(1) + " s";
    if (p.estimate_s) text += ", about " + p.estimate_s.toFixed(0) + " s left";
    $("progress-text").textContent = text;
  }
  if (job.state === "done") {
    await showResult(id);
  } else if (job.state === "failed") {
    showError(job.error ? job.error.kind + ": " + job.error.message : "failed");
  } else if (job.state === "cancelled") {
    showError("cancelled");
  } else {
    timer = setTimeout(() => poll(id), 500);
  }
}

async function showResult(id) {
  try {
    const preview = await (await api("/jobs/" + id + "/preview")).blob();
    $("preview").src = URL.createObjectURL(preview);
    const link = $("download");
    link.href = "/jobs/" + id + "/zip";
    link.download = "flame-" + id + ".zip";
    $("result").hidden = false;
  } catch (e) {
    showError(e.message);
  }
}

async function cancel() {
  if (!current) return;
  try {
    const job = await (await api("/jobs/" + current, { method: "DELETE" })).json();
    $("job-state").textContent = job.state;
  } catch (e) {
    showError(e.message);
  }
}

for (const k of KNOBS) {
  const input = $("knob-" + k);
  const out = input.nextElementSibling;
  const show = () => { out.textContent = parseFloat(input.value).toFixed(2); };
  input.addEventListener("input", show);
  show();
}
// With a token the zip is fetched with the Authorization header, then saved.
async function download(event) {
  if (!headers()["Authorization"] || !current) return;  // no token: the link itself downloads
  event.preventDefault();
  try {
    const zip = await (await api("/jobs/" + current + "/zip")).blob();
    const a = document.createElement("a");
    a.href = URL.createObjectURL(zip);
    a.download = "flame-" + current + ".zip";
    document.body.appendChild(a);
    a.click();
    a.remove();
  } catch (e) {
    showError(e.message);
  }
}

$("job-form").addEventListener("submit", submit);
$("download").addEventListener("click", download);
$("cancel").addEventListener("click", cancel);
loadPresets();
