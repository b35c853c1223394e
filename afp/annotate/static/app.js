// afp annotate: the page. Plain JS, no build step, no network beyond this server.
"use strict";

const $ = (id) => document.getElementById(id);
const ui = {
  state: null,        // last /api/state session object
  frame: 0,
  layer: null,        // current layer id
  negative: false,    // negative-click mode
  version: 0,         // bumps to refetch overlays after edits
  busy: false,
  imgs: { frame: null, overlay: null },
};

async function api(path, body) {
  const opts = body === undefined ? {} : { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) };
  const res = await fetch(path, opts);
  let data;
  try { data = await res.json(); } catch (e) { data = { error: `server answered ${res.status} without JSON` }; }
  if (!res.ok) {
    const msg = data.error || `request failed (${res.status})`;
    showError(msg);
    throw new Error(msg);
  }
  return data;
}

function showError(msg) {
  const el = $("error");
  if (msg) { el.textContent = msg; el.classList.remove("hidden"); } else { el.textContent = ""; el.classList.add("hidden"); }
}

function setStatus(msg) { $("status").textContent = msg; }

function applySession(s) {
  if (!s) return;
  ui.state = s;
  const layers = s.doc.layers;
  if (!layers.find((l) => l.id === ui.layer)) ui.layer = layers.length ? layers[0].id : null;
  ui.frame = Math.min(ui.frame, s.n_frames - 1);
  ui.version += 1;
  render();
}

async function refresh() {
  const data = await api("/api/state");
  if (data.choices && data.choices.cameras) setupChoices(data.choices, data.session);
  if (!data.ok) {
    showError(data.error || "no episode open");
    ui.state = null;
    setStatus("");
    return;
  }
  showError("");
  applySession(data.session);
  if (data.session.restored) setStatus("reopened autosaved work");
}

function setupChoices(choices, session) {
  $("lerobot").classList.remove("hidden");
  $("ep").max = Math.max(0, choices.episodes - 1);
  const cam = $("cam");
  if (!cam.options.length) {
    for (const c of choices.cameras) { const o = document.createElement("option"); o.value = c; o.textContent = c; cam.appendChild(o); }
  }
  if (session && session.source.kind === "lerobot") { $("ep").value = session.source.episode; cam.value = session.source.camera; }
}

// -- drawing ------------------------------------------------------------------------------------
function loadImage(url) {
  return new Promise((resolve, reject) => {
    const im = new Image();
    im.onload = () => resolve(im);
    im.onerror = () => reject(new Error(`could not load ${url}`));
    im.src = url;
  });
}

function viewScale() {
  const [h, w] = ui.state.size;
  const maxW = Math.max(320, Math.min(960, window.innerWidth - 400));
  return Math.max(1, Math.min(maxW / w, 640 / h));
}

let drawToken = 0;
async function drawFrame() {
  if (!ui.state) return;
  const token = ++drawToken;
  const f = ui.frame, v = ui.version;
  try {
    const [fr, ov] = await Promise.all([loadImage(`/api/frame/${f}.png`), loadImage(`/api/overlay/${f}.png?v=${v}`)]);
    if (token !== drawToken) return;
    ui.imgs = { frame: fr, overlay: ov };
    paint();
  } catch (e) { showError(e.message); }
}

function paint() {
  const s = ui.state, c = $("view");
  if (!s || !ui.imgs.frame) return;
  const [h, w] = s.size, k = viewScale();
  c.width = Math.round(w * k); c.height = Math.round(h * k);
  const g = c.getContext("2d");
  g.imageSmoothingEnabled = k < 2;
  g.drawImage(ui.imgs.frame, 0, 0, c.width, c.height);
  g.drawImage(ui.imgs.overlay, 0, 0, c.width, c.height);
  const pts = s.doc.points[String(ui.frame)] || {};
  for (const layer of s.doc.layers) {
    if (!layer.visible) continue;
    for (const [x, y, lab] of pts[layer.id] || []) drawPoint(g, x * k, y * k, lab, layer.color, layer.id === ui.layer);
  }
}

function drawPoint(g, x, y, lab, color, current) {
  const r = current ? 6 : 4.5;
  g.lineWidth = 2;
  g.strokeStyle = "#fff";
  if (lab === 1) {
    g.fillStyle = color;
    g.beginPath(); g.arc(x, y, r, 0, 2 * Math.PI); g.fill(); g.stroke();
    g.strokeStyle = "#000"; g.lineWidth = 1.5;
    g.beginPath(); g.moveTo(x - 3, y); g.lineTo(x + 3, y); g.moveTo(x, y - 3); g.lineTo(x, y + 3); g.stroke();
  } else {
    g.fillStyle = "#111";
    g.beginPath(); g.arc(x, y, r, 0, 2 * Math.PI); g.fill();
    g.strokeStyle = "#ff5a5a"; g.stroke();
    g.beginPath(); g.moveTo(x - 3, y - 3); g.lineTo(x + 3, y + 3); g.moveTo(x + 3, y - 3); g.lineTo(x - 3, y + 3); g.stroke();
  }
}

function render() {
  const s = ui.state;
  if (!s) return;
  $("source-name").textContent = `${s.scenario} / ${s.episode} · ${s.n_frames} frames · ${s.size[1]}×${s.size[0]}`;
  $("backend").textContent = `segment: ${s.backends.segmenter} · propagate: ${s.backends.propagator}`;
  const sc = $("scrubber");
  sc.max = s.n_frames - 1; sc.value = ui.frame;
  $("frame-label").textContent = `${ui.frame} / ${s.n_frames - 1}`;
  const ticks = $("ticks");
  ticks.replaceChildren();
  for (const kf of s.key_frames) {
    const t = document.createElement("span");
    t.style.left = `${s.n_frames > 1 ? (100 * kf) / (s.n_frames - 1) : 0}%`;
    t.title = `key frame ${kf}`;
    ticks.appendChild(t);
  }
  $("undo").disabled = !s.can_undo; $("redo").disabled = !s.can_redo;
  $("stale").classList.toggle("hidden", !s.propagation_stale);
  $("store-wrap").classList.toggle("hidden", !s.mask_store);
  const ins = $("instruction");
  if (document.activeElement !== ins) ins.value = s.doc.instruction;
  renderLayers();
  $("merged-thumb").src = `/api/mask/${ui.frame}.png?layer=merged&v=${ui.version}`;
  drawFrame();
}

function renderLayers() {
  const ul = $("layers"), s = ui.state;
  ul.replaceChildren();
  s.doc.layers.forEach((layer, i) => {
    const li = document.createElement("li");
    li.dataset.layer = layer.id;
    li.className = layer.id === ui.layer ? "current" : "";
    const radio = document.createElement("input");
    radio.type = "radio"; radio.name = "layer"; radio.checked = layer.id === ui.layer;
    radio.title = `select (${i + 1})`;
    radio.addEventListener("change", () => { ui.layer = layer.id; render(); });
    const sw = document.createElement("span");
    sw.className = "swatch"; sw.style.background = layer.color;
    const name = document.createElement("input");
    name.className = "name"; name.value = layer.name; name.maxLength = 60; name.title = "rename";
    name.addEventListener("focus", () => { ui.layer = layer.id; });
    name.addEventListener("change", () => edit(() => api("/api/layers", { action: "rename", layer: layer.id, name: name.value })));
    name.addEventListener("keydown", (e) => { if (e.key === "Enter") name.blur(); e.stopPropagation(); });
    const vis = document.createElement("input");
    vis.type = "checkbox"; vis.checked = layer.visible; vis.title = "visible (H)"; vis.className = "visible";
    vis.addEventListener("change", () => edit(() => api("/api/layers", { action: "visible", layer: layer.id, visible: vis.checked })));
    const del = document.createElement("button");
    del.textContent = "✕"; del.title = "delete layer"; del.className = "delete";
    del.addEventListener("click", () => {
      if (confirm(`Delete layer "${layer.name}" and its points?`)) edit(() => api("/api/layers", { action: "delete", layer: layer.id }));
    });
    const thumb = document.createElement("img");
    thumb.alt = `${layer.name} mask`;
    thumb.src = `/api/mask/${ui.frame}.png?layer=${encodeURIComponent(layer.id)}&v=${ui.version}`;
    li.append(radio, sw, name, vis, del, thumb);
    ul.appendChild(li);
  });
}

// -- editing ------------------------------------------------------------------------------------
async function edit(fn) {
  try {
    const data = await fn();
    showError("");
    if (data && data.session) applySession(data.session);
    return data;
  } catch (e) { /* shown by api() */ }
}

function setFrame(f) {
  if (!ui.state) return;
  ui.frame = Math.max(0, Math.min(ui.state.n_frames - 1, f));
  render();
}

function toggleNegative(on) {
  ui.negative = on === undefined ? !ui.negative : on;
  const b = $("mode");
  b.classList.toggle("neg", ui.negative); b.classList.toggle("pos", !ui.negative);
  b.textContent = ui.negative ? "- negative" : "+ positive";
}

function onCanvasClick(e) {
  if (!ui.state || !ui.layer) return;
  const c = $("view"), r = c.getBoundingClientRect(), k = viewScale();
  const x = ((e.clientX - r.left) * (c.width / r.width)) / k;
  const y = ((e.clientY - r.top) * (c.height / r.height)) / k;
  const label = e.shiftKey || ui.negative ? 0 : 1;
  setStatus("segmenting…");
  edit(() => api("/api/points", { action: "add", frame: ui.frame, layer: ui.layer, x, y, label })).then(() => setStatus(""));
}

async function propagate() {
  if (ui.busy) return;
  ui.busy = true;
  $("propagate").disabled = true;
  const bar = $("progress"), label = $("progress-label");
  try {
    const data = await api("/api/propagate", {});
    let job = data.job;
    while (job.state === "running") {
      bar.max = job.total; bar.value = job.done;
      label.textContent = `${job.message} ${Math.round((100 * job.done) / Math.max(job.total, 1))}%`;
      await new Promise((r) => setTimeout(r, 200));
      job = await api(`/api/jobs/${job.id}`);
    }
    if (job.state === "error") { showError(`propagation failed: ${job.error}`); label.textContent = "failed"; }
    else { bar.max = 1; bar.value = 1; label.textContent = `propagated in ${job.seconds}s`; setStatus("propagated"); }
    await refresh();
  } catch (e) { label.textContent = ""; }
  finally { ui.busy = false; $("propagate").disabled = false; }
}

async function flushInstruction() {
  if (insTimer === null) return;
  clearTimeout(insTimer);
  insTimer = null;
  await edit(() => api("/api/instruction", { text: $("instruction").value }));
}

async function save() {
  await flushInstruction();  // text typed just before Save must be in the saved task_description.txt
  setStatus("saving…");
  const data = await edit(() => api("/api/save", { mask_store: $("to-store").checked }));
  if (data && data.saved) {
    const s = data.saved;
    setStatus(`saved ${s.frames} frames to ${s.folder}${s.mask_store ? " and " + s.mask_store : ""}${s.propagation_stale ? " (propagation was out of date)" : ""}`);
  } else setStatus("");
}

function addLayer(ev) {
  if (ev) ev.preventDefault();
  const name = $("new-layer").value.trim() || `layer ${ui.state.doc.layers.length + 1}`;
  edit(async () => {
    const d = await api("/api/layers", { action: "add", name });
    ui.layer = d.layer;
    $("new-layer").value = "";
    return d;
  });
}

let insTimer = null;
function onInstruction() {
  clearTimeout(insTimer);
  insTimer = setTimeout(() => { insTimer = null; edit(() => api("/api/instruction", { text: $("instruction").value })); }, 400);
}

function onKey(e) {
  const tag = (e.target.tagName || "").toLowerCase();
  if (tag === "input" || tag === "textarea" || tag === "select") return;
  const ctrl = e.ctrlKey || e.metaKey;
  const key = e.key;
  if (ctrl && (key === "z" || key === "Z")) { e.preventDefault(); edit(() => api(e.shiftKey ? "/api/redo" : "/api/undo", {})); }
  else if (ctrl && (key === "y" || key === "Y")) { e.preventDefault(); edit(() => api("/api/redo", {})); }
  else if (ctrl && (key === "s" || key === "S")) { e.preventDefault(); save(); }
  else if (ctrl) return;
  else if (key === "ArrowLeft") setFrame(ui.frame - 1);
  else if (key === "ArrowRight") setFrame(ui.frame + 1);
  else if (key === "Home") setFrame(0);
  else if (key === "End") setFrame(ui.state ? ui.state.n_frames - 1 : 0);
  else if (key === "n" || key === "N") toggleNegative();
  else if (key === "p" || key === "P") propagate();
  else if (key === "l" || key === "L") addLayer();
  else if (key === "h" || key === "H") {
    const l = ui.state && ui.state.doc.layers.find((x) => x.id === ui.layer);
    if (l) edit(() => api("/api/layers", { action: "visible", layer: l.id, visible: !l.visible }));
  }
  else if (key === "Delete" || key === "Backspace") { if (ui.layer) edit(() => api("/api/points", { action: "clear", frame: ui.frame, layer: ui.layer })); }
  else if (/^[1-9]$/.test(key) && ui.state) {
    const l = ui.state.doc.layers[Number(key) - 1];
    if (l) { ui.layer = l.id; render(); }
  }
}

window.addEventListener("DOMContentLoaded", () => {
  $("view").addEventListener("click", onCanvasClick);
  $("view").addEventListener("contextmenu", (e) => e.preventDefault());
  $("scrubber").addEventListener("input", (e) => setFrame(Number(e.target.value)));
  $("prev").addEventListener("click", () => setFrame(ui.frame - 1));
  $("next").addEventListener("click", () => setFrame(ui.frame + 1));
  $("mode").addEventListener("click", () => toggleNegative());
  $("clear").addEventListener("click", () => ui.layer && edit(() => api("/api/points", { action: "clear", frame: ui.frame, layer: ui.layer })));
  $("undo").addEventListener("click", () => edit(() => api("/api/undo", {})));
  $("redo").addEventListener("click", () => edit(() => api("/api/redo", {})));
  $("propagate").addEventListener("click", propagate);
  $("save").addEventListener("click", save);
  $("add-layer-form").addEventListener("submit", addLayer);
  $("new-layer").addEventListener("keydown", (e) => e.stopPropagation());
  $("instruction").addEventListener("input", onInstruction);
  $("open").addEventListener("click", () => edit(async () => {
    const d = await api("/api/open", { episode: Number($("ep").value), camera: $("cam").value });
    ui.frame = 0;
    if (!d.session) showError(d.error);
    return d;
  }));
  window.addEventListener("keydown", onKey);
  window.addEventListener("resize", paint);
  refresh().catch(() => {});
});
