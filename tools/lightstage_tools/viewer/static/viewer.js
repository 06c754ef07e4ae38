// lightstage view: the page. Every image comes from the server (the same stage, scene reader
// and renderer as `lightstage render`), as 8-bit RGBA drawn into the canvas unchanged.
// One request is in flight at a time; inputs that arrive meanwhile only update the wanted
// state, so the next request carries the latest drag position and stale ones are never sent.
"use strict";

const CLIENT = Math.random().toString(36).slice(2);
const $ = (id) => document.getElementById(id);

const ui = {
  view: $("view"), lightmap: $("lightmap"), status: $("status"), timing: $("timing"),
  env: $("env"), envPath: $("env-path"), envError: $("env-error"),
  camera: $("camera"), display: $("display"), viewTransform: $("view-transform"),
  looks: $("looks"), wipeOn: $("wipe-on"), wipeLight: $("wipe-light"), wipePos: $("wipe-pos"),
  exportPath: $("export-path"), exportResult: $("export-result"),
};

// What the page wants shown (sent whole with every request) and the A/B wipe.
const state = {
  env: "", rotation: 0, exposure: 0, intensity: 1, camera: "", orbit: null,
  display: "", view: "", looks: "", components: "both", output: "beauty",
};
const wipe = { on: false, light: 0, position: 0.5 };
let info = null;
let lastCapture = "";

// Bench and test hooks: input-to-image latencies, server timings, frames drawn.
const stats = { latencies: [], server: [], frames: 0, errors: 0, lastError: "" };

// -- the server ---------------------------------------------------------------------------------
async function api(path, body, raw) {
  // the session's token travels as the HttpOnly cookie the printed URL was traded for
  const opts = { method: body === undefined ? "GET" : "POST", headers: {},
                 credentials: "same-origin" };
  if (body !== undefined) {
    if (raw) { opts.body = body; opts.headers["Content-Type"] = "application/octet-stream"; }
    else { opts.body = JSON.stringify(body); opts.headers["Content-Type"] = "application/json"; }
  }
  const res = await fetch(path, opts);
  if (!res.ok) {
    let message = `${res.status} ${res.statusText}`;
    try { message = (await res.json()).error || message; } catch (e) { /* not JSON */ }
    throw new Error(message);
  }
  return res;
}

function decodeFrame(buf) {
  const view = new DataView(buf);
  const n = view.getUint32(0, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  const size = header.width * header.height * 4;
  const image = new Uint8ClampedArray(buf, 4 + n, size);
  const [lw, lh] = header.lightmap;
  const lightmap = new Uint8ClampedArray(buf, 4 + n + size, lw * lh * 4);
  return { header, image, lightmap };
}

// -- rendering: one request in flight, always the latest state -------------------------------
let version = 0;               // bumped by every input that changes A
const inputTime = new Map();   // version -> performance.now() of that input
let wantA = 0, haveA = -1;
let seq = 0, inflight = false;
let frameA = null, frameB = null, keyB = "";
let idleWaiters = [];

function changed(t) {
  version += 1;
  inputTime.set(version, t === undefined ? performance.now() : t);
  wantA = version;
  pump();
}

function bState() {
  // the captured frame: only the camera, colour and components matter (the dome is replaced)
  return { ...state, output: "beauty" };
}

function bKey() {
  const s = bState();
  return JSON.stringify([wipe.light, s.camera, s.orbit, s.display, s.view, s.looks,
                         s.components]);
}

async function pump() {
  if (inflight) return;
  let job = null;
  if (wantA !== haveA) {
    job = { kind: "A", version: wantA, body: { state: { ...state } } };
  } else if (wipe.on && state.output === "beauty" && bKey() !== keyB) {
    job = { kind: "B", key: bKey(), body: { state: bState(), impulse: wipe.light } };
  }
  if (!job) {
    const waiters = idleWaiters; idleWaiters = [];
    waiters.forEach((w) => w());
    return;
  }
  inflight = true;
  seq += 1;
  job.body.client = CLIENT;
  job.body.seq = seq;
  try {
    const res = await api("/api/render", job.body);
    if (res.status === 200) {
      const frame = decodeFrame(await res.arrayBuffer());
      if (job.kind === "A") {
        frameA = frame; haveA = job.version;
        showLightmap(frame);
      } else {
        frameB = frame; keyB = job.key;
      }
      compose();
      if (job.kind === "A") {
        const t0 = inputTime.get(job.version);
        const dt = performance.now() - t0;
        for (const v of inputTime.keys()) if (v <= job.version) inputTime.delete(v);
        stats.latencies.push(dt);
        stats.server.push(frame.header.timings);
        const t = frame.header.timings;
        ui.timing.textContent = `input → image ${dt.toFixed(1)} ms · server ${t.server} ms ` +
          `(stage ${t.stage}, render ${t.render}, display ${t.display})`;
      }
      stats.frames += 1;
      setStatus("");
    } else if (job.kind === "A") {
      haveA = job.version;        // skipped as stale by the server; a newer one follows
    }
  } catch (e) {
    stats.errors += 1; stats.lastError = String(e.message || e);
    setStatus(stats.lastError, true);
    if (job.kind === "A") haveA = job.version; else keyB = job.key;
  } finally {
    inflight = false;
    pump();
  }
}

function compose() {
  if (!frameA) return;
  const { width: W, height: H } = frameA.header;
  if (ui.view.width !== W || ui.view.height !== H) { ui.view.width = W; ui.view.height = H; }
  const ctx = ui.view.getContext("2d");
  const useB = wipe.on && state.output === "beauty" && frameB &&
    frameB.header.width === W && frameB.header.height === H;
  let pixels = frameA.image;
  if (useB) {                         // B on the left of the split, A on the right: exact copies
    pixels = new Uint8ClampedArray(frameA.image);
    const split = Math.round(wipe.position * W) * 4;
    for (let y = 0; y < H; y++) pixels.set(frameB.image.subarray(y * W * 4, y * W * 4 + split), y * W * 4);
  }
  ctx.putImageData(new ImageData(pixels, W, H), 0, 0);
  const line = $("wipe-line"), labels = $("wipe-labels");
  line.hidden = labels.hidden = !useB;
  if (useB) {
    line.style.left = `${wipe.position * 100}%`;
    $("wipe-light-label").textContent = String(wipe.light);
  }
}

function showLightmap(frame) {
  const [lw, lh] = frame.header.lightmap;
  if (ui.lightmap.width !== lw || ui.lightmap.height !== lh) {
    ui.lightmap.width = lw; ui.lightmap.height = lh;
  }
  ui.lightmap.getContext("2d").putImageData(new ImageData(frame.lightmap, lw, lh), 0, 0);
  markLight();
}

function setStatus(text, error) {
  ui.status.textContent = text;
  ui.status.className = error ? "error" : "";
}

// -- the light basis (picking a light on the light map) ---------------------------------------
function lightUV(i) {
  // (u, v) in [0, 1) of light i in the light map's layout: theta to the right, phi down
  if (info.grid) {
    const [nt, np] = info.grid;
    return [((i % nt) + 0.5) / nt, (Math.floor(i / nt) + 0.5) / np];
  }
  const [x, y, z] = info.light_directions[i];
  let theta = Math.atan2(x, z); if (theta < 0) theta += 2 * Math.PI;
  return [theta / (2 * Math.PI), Math.acos(Math.max(-1, Math.min(1, y))) / Math.PI];
}

function lightAt(u, v) {
  if (info.grid) {
    const [nt, np] = info.grid;
    const j = Math.min(nt - 1, Math.floor(u * nt)), k = Math.min(np - 1, Math.floor(v * np));
    return k * nt + j;
  }
  const theta = u * 2 * Math.PI, phi = v * Math.PI;
  const w = [Math.sin(phi) * Math.sin(theta), Math.cos(phi), Math.sin(phi) * Math.cos(theta)];
  let best = 0, bestDot = -2;
  info.light_directions.forEach((d, i) => {
    const dot = d[0] * w[0] + d[1] * w[1] + d[2] * w[2];
    if (dot > bestDot) { bestDot = dot; best = i; }
  });
  return best;
}

function markLight() {
  const marker = $("light-marker");
  marker.hidden = !wipe.on;
  if (!wipe.on || !info) return;
  const [u, v] = lightUV(wipe.light);
  marker.style.left = `${u * 100}%`;
  marker.style.top = `${v * 100}%`;
}

// -- controls --------------------------------------------------------------------------------------
function option(select, value, label) {
  const o = document.createElement("option");
  o.value = value; o.textContent = label === undefined ? value : label;
  select.appendChild(o);
  return o;
}

function basename(p) { return p.split(/[\\/]/).pop(); }

function addEnv(path, label) {
  for (const o of ui.env.options) if (o.value === path) { ui.env.value = path; return; }
  option(ui.env, path, label || basename(path));
  ui.env.value = path;
}

function fillViews() {
  ui.viewTransform.innerHTML = "";
  for (const v of info.ocio.views[state.display]) option(ui.viewTransform, v);
  state.view = info.ocio.default_views[state.display];
  ui.viewTransform.value = state.view;
}

function bindSlider(name, parse, apply) {
  const range = $(name), num = $(`${name}-num`);
  const set = (value, source) => {
    state[name] = value;
    if (source !== range) range.value = value;
    if (source !== num) num.value = value;
    changed();
  };
  range.addEventListener("input", () => set(parse(range.value), range));
  num.addEventListener("change", () => {
    const v = parse(num.value);
    if (Number.isFinite(v)) set(apply ? apply(v) : v, num);
  });
  return set;
}

function wrapDegrees(a) {
  return a > 180 || a <= -180 ? ((a + 180) % 360 + 360) % 360 - 180 : a;
}

let setRotation = null;

function setOrbitFields() {
  // the orbit's values; at a capture camera, that camera's (where an orbit would start)
  const on = state.camera === "orbit";
  const cam = info.cameras.find((c) => c.name === state.camera);
  const orbit = on ? state.orbit : cam && cam.orbit;
  for (const k of ["azimuth", "elevation", "distance"]) {
    const el = $(`orbit-${k}`);
    el.disabled = !on;
    el.value = orbit ? Math.round(orbit[k] * 1000) / 1000 : "";
  }
}

function toOrbit() {
  if (state.camera === "orbit") return;
  const cam = info.cameras.find((c) => c.name === (lastCapture || state.camera)) || info.cameras[0];
  state.orbit = { ...cam.orbit };
  state.camera = "orbit";
  ui.camera.value = "orbit";
}

function setupControls() {
  setRotation = bindSlider("rotation", parseFloat, wrapDegrees);
  bindSlider("exposure", parseFloat);
  bindSlider("intensity", parseFloat, (v) => Math.max(0, v));

  ui.env.addEventListener("change", () => { state.env = ui.env.value; ui.envError.textContent = ""; changed(); });
  const loadTyped = async () => {
    const typed = ui.envPath.value.trim();
    if (!typed) return;
    try {
      const { path } = await (await api("/api/env", { path: typed })).json();
      ui.envError.textContent = "";
      addEnv(path);
      state.env = path;
      changed();
    } catch (e) {
      ui.envError.textContent = String(e.message || e);
    }
  };
  $("env-load").addEventListener("click", loadTyped);
  ui.envPath.addEventListener("keydown", (e) => { if (e.key === "Enter") loadTyped(); });

  ui.camera.addEventListener("change", () => {
    if (ui.camera.value === "orbit") {
      toOrbit();
    } else {
      state.camera = lastCapture = ui.camera.value;
      state.orbit = null;
    }
    setOrbitFields();
    changed();
  });
  for (const k of ["azimuth", "elevation", "distance"]) {
    $(`orbit-${k}`).addEventListener("change", (e) => {
      const v = parseFloat(e.target.value);
      if (!Number.isFinite(v) || state.camera !== "orbit") return;
      state.orbit = { ...state.orbit, [k]: k === "elevation" ? Math.max(-85, Math.min(85, v))
                                         : k === "distance" ? Math.max(0.05, v) : v };
      setOrbitFields();
      changed();
    });
  }

  document.querySelectorAll('input[name="components"]').forEach((r) =>
    r.addEventListener("change", () => { state.components = r.value; changed(); }));
  document.querySelectorAll('input[name="output"]').forEach((r) =>
    r.addEventListener("change", () => { state.output = r.value; changed(); }));

  ui.display.addEventListener("change", () => { state.display = ui.display.value; fillViews(); changed(); });
  ui.viewTransform.addEventListener("change", () => { state.view = ui.viewTransform.value; changed(); });
  ui.looks.addEventListener("change", () => { state.looks = ui.looks.value; changed(); });

  ui.wipeOn.addEventListener("change", () => { wipe.on = ui.wipeOn.checked; markLight(); compose(); pump(); });
  ui.wipeLight.addEventListener("change", () => {
    const i = parseInt(ui.wipeLight.value, 10);
    if (!Number.isFinite(i)) return;
    wipe.light = Math.max(0, Math.min(info.lights - 1, i));
    ui.wipeLight.value = wipe.light;
    markLight(); pump();
  });
  ui.wipePos.addEventListener("input", () => { wipe.position = parseFloat(ui.wipePos.value); compose(); });
  ui.lightmap.addEventListener("click", (e) => {
    const r = ui.lightmap.getBoundingClientRect();
    wipe.light = lightAt((e.clientX - r.left) / r.width, (e.clientY - r.top) / r.height);
    wipe.on = ui.wipeOn.checked = true;
    ui.wipeLight.value = wipe.light;
    markLight(); compose(); pump();
  });

  const doExport = async (kind) => {
    const base = ui.exportPath.value.trim();
    const ext = { exr: ".exr", png: ".png", layer: ".usda" }[kind];
    try {
      const res = await (await api("/api/export", { kind, path: base + ext, state: { ...state } })).json();
      ui.exportResult.textContent = `wrote ${res.written.join(", ")}` +
        (res.command ? ` · reproduce: ${res.command}` : "");
      ui.exportResult.className = "small";
      stats.exported = res;
    } catch (e) {
      ui.exportResult.textContent = String(e.message || e);
      ui.exportResult.className = "small error";
    }
  };
  $("export-exr").addEventListener("click", () => doExport("exr"));
  $("export-png").addEventListener("click", () => doExport("png"));
  $("export-layer").addEventListener("click", () => doExport("layer"));
}

// -- the image: drag turns the environment, shift/right-drag orbits, wheel dollies, drop loads --
function setupViewport() {
  const vp = $("viewport");
  let drag = null;
  vp.addEventListener("contextmenu", (e) => e.preventDefault());
  vp.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY, orbit: e.shiftKey || e.button === 2 };
    vp.setPointerCapture(e.pointerId);
    e.preventDefault();
  });
  vp.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const t = performance.now();
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    if (!dx && !dy) return;
    drag.x = e.clientX; drag.y = e.clientY;
    const scale = ui.view.width / ui.view.getBoundingClientRect().width;
    if (drag.orbit) {
      toOrbit();
      state.orbit = { ...state.orbit,
        azimuth: state.orbit.azimuth - 0.4 * dx * scale,
        elevation: Math.max(-85, Math.min(85, state.orbit.elevation + 0.4 * dy * scale)) };
      setOrbitFields();
      changed(t);
    } else {
      const a = wrapDegrees(state.rotation + 0.5 * dx * scale);
      state.rotation = a;
      $("rotation").value = a; $("rotation-num").value = Math.round(a * 100) / 100;
      changed(t);
    }
  });
  const end = (e) => { if (drag) { drag = null; try { vp.releasePointerCapture(e.pointerId); } catch (x) { /* gone */ } } };
  vp.addEventListener("pointerup", end);
  vp.addEventListener("pointercancel", end);
  vp.addEventListener("wheel", (e) => {
    e.preventDefault();
    const t = performance.now();
    toOrbit();
    state.orbit = { ...state.orbit, distance: Math.max(0.05, state.orbit.distance * Math.exp(0.001 * e.deltaY)) };
    setOrbitFields();
    changed(t);
  }, { passive: false });

  const hint = $("drop-hint");
  vp.addEventListener("dragover", (e) => { e.preventDefault(); hint.hidden = false; });
  vp.addEventListener("dragleave", () => { hint.hidden = true; });
  vp.addEventListener("drop", async (e) => {
    e.preventDefault();
    hint.hidden = true;
    const file = e.dataTransfer && e.dataTransfer.files[0];
    if (!file) return;
    setStatus(`uploading ${file.name} ...`);
    try {
      const res = await api(`/api/upload?name=${encodeURIComponent(file.name)}`, file, true);
      const { path } = await res.json();
      addEnv(path, `${file.name} (dropped)`);
      state.env = path;
      ui.envError.textContent = "";
      setStatus("");
      changed();
    } catch (err) {
      ui.envError.textContent = String(err.message || err);
      setStatus("");
    }
  });
}

async function main() {
  info = await (await api("/api/info")).json();
  $("asset").textContent = `${info.asset} · ${info.lights} lights · ${info.color_space}`;
  for (const p of info.environments) option(ui.env, p, basename(p));
  addEnv(info.env);
  state.env = info.env;
  for (const c of info.cameras) option(ui.camera, c.name, `${c.name} (capture)`);
  option(ui.camera, "orbit", "orbit (new view)");
  state.camera = lastCapture = info.cameras[0].name;
  ui.camera.value = state.camera;
  setOrbitFields();
  $("ocio-config").textContent = `config: ${info.ocio.config}`;
  for (const d of info.ocio.displays) option(ui.display, d);
  state.display = info.ocio.display;
  ui.display.value = state.display;
  fillViews();
  option(ui.looks, "", "(none)");
  for (const l of info.ocio.looks) option(ui.looks, l);
  ui.wipeLight.max = info.lights - 1;
  ui.exportPath.value = info.export_base;
  ui.view.width = info.resolution[0]; ui.view.height = info.resolution[1];
  setupControls();
  setupViewport();
  changed();
}

window.lightstage = {
  state, wipe, stats,
  get info() { return info; },
  get busy() { return inflight || wantA !== haveA; },
  // resolves when every wanted image (A, and B when wiping) is drawn
  idle() { return new Promise((resolve) => { idleWaiters.push(resolve); pump(); }); },
};
window.lightstage.ready = main().catch((e) => { setStatus(String(e.message || e), true); throw e; });
