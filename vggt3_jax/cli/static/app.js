// The page of `infer.py app` (vggt3_jax/cli/app.py, app_http.py): one session per page load, so two
// tabs never share uploads, runs or outputs. Every server failure arrives as {"error": line}.
"use strict";
const $ = (id) => document.getElementById(id);
let session = null, maxUpload = 0, busy = false, shownPort = null;

async function call(method, path, body, headers) {
  const sep = path.includes("?") ? "&" : "?";
  const r = await fetch(`${path}${sep}session=${session}`, { method, body, headers });
  const data = await r.json().catch(() => ({ error: `the server answered ${r.status}` }));
  if (!r.ok) throw new Error(data.error || `the server answered ${r.status}`);
  return data;
}

function showError(text) {
  $("error").textContent = text;
  $("error").hidden = !text;
}

function listUploads(names) {
  $("uploads").replaceChildren(...names.map((n) => Object.assign(document.createElement("li"), { textContent: n })));
  $("run").disabled = busy || names.length === 0;
}

async function upload(files) {
  const errors = [];
  let used = 0;
  for (const f of files) {
    if (f.size + used > maxUpload) {  // the server refuses it too; saying so here spares sending it
      errors.push(`${f.name}: ${(f.size / 1e6).toFixed(1)} MB; the server takes at most ${maxUpload / 1e6} MB in all`);
      continue;
    }
    $("status").textContent = `uploading ${f.name}`;
    $("progress").hidden = false;
    try {
      const st = await call("PUT", `/api/upload?name=${encodeURIComponent(f.name)}`, f);
      listUploads(st.uploads);
      used += f.size;
    } catch (e) {
      errors.push(e.message);
    }
  }
  $("progress").hidden = true;
  showError(errors.join("\n"));
}

function options() {
  return JSON.stringify({
    checkpoint: $("checkpoint").value, mode: $("mode").value, conf_percentile: $("conf").value,
    ttt_steps: $("steps").value, ba: $("ba").checked, focal_px: $("focal").value,
  });
}

async function run() {
  showError("");
  $("warning").hidden = true;
  try {
    await call("POST", "/api/run", options(), { "Content-Type": "application/json" });
  } catch (e) {
    showError(e.message);
    return;
  }
  busy = true;
  $("run").disabled = true;
  $("progress").hidden = false;
  poll();
}

async function poll() {
  let st;
  try {
    st = await call("GET", "/api/status");
  } catch (e) {
    showError(e.message);
    busy = false;
    return;
  }
  $("status").textContent = `${st.phase || st.state} · ${st.elapsed.toFixed(1)} s`;
  if (st.state === "queued" || st.state === "running") {
    setTimeout(poll, 500);
    return;
  }
  busy = false;
  $("progress").hidden = true;
  listUploads(st.uploads);
  if (st.state === "error") showError(st.error);
  if (st.state === "done") showResult(st);
}

function showResult(st) {
  const r = st.result;
  $("result").hidden = false;
  $("summary").textContent = `${r.views.length} views, ${r.points.toLocaleString()} points saved` +
    `${r.refined ? " (bundle adjusted)" : ""}, in ${r.seconds} s`;
  $("views").replaceChildren(...r.views.map((n) => Object.assign(document.createElement("li"), { textContent: n })));
  for (const what of ["zip", "ply", "glb", "colmap"]) $(`dl-${what}`).href = `/api/download?what=${what}&session=${session}`;
  if (r.warning) {
    $("warning").textContent = r.warning;
    $("warning").hidden = false;
  }
  if (st.viewer_port && st.viewer_port !== shownPort) {  // the viewer of this run (viser, its own port)
    shownPort = st.viewer_port;
    $("viewer").src = `${location.protocol}//${location.hostname}:${st.viewer_port}/`;
    $("viewer").hidden = false;
    $("placeholder").hidden = true;
  }
}

async function start() {
  const r = await fetch("/api/session", { method: "POST" });
  const s = await r.json();
  session = s.session;
  maxUpload = s.max_upload;
  $("checkpoint").value = s.defaults.checkpoint;
  document.body.dataset.session = session;
  const drop = $("drop");
  $("files").addEventListener("change", (e) => upload([...e.target.files]).then(() => { e.target.value = ""; }));
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => { e.preventDefault(); drop.classList.remove("over"); upload([...e.dataTransfer.files]); });
  $("run").addEventListener("click", run);
  $("clear").addEventListener("click", () => call("POST", "/api/clear").then((st) => listUploads(st.uploads),
                                                                            (e) => showError(e.message)));
  document.body.dataset.ready = "1";
}

start().catch((e) => showError(`could not start a session: ${e.message}`));
