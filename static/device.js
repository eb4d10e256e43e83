// The device page: this browser's camera as one more navapp camera, with the 3D scene
// drawn by the page itself (three.js) on the very frame each pose belongs to.
//
// Each captured frame is kept, uploaded as JPEG and answered with its pose T_cam_head
// and the intrinsics it was fitted with; the page then draws that frame and the scene
// seen through that pose in one animation frame, so the brain cannot swim over the
// video (the video is held until its pose arrives). docs/design.md, "The device page".
import * as THREE from "three";
import {GLTFLoader} from "/static/vendor/three/addons/loaders/GLTFLoader.js";
import {columnMajor, projectionMatrix, viewMatrix} from "/static/device_camera.js";
import {Calibration} from "/static/device_calibration.js";
import {UndistortedVideo, hasLens} from "/static/device_video.js";

const $ = (id) => document.getElementById(id);
const video = $("video");
const params = new URLSearchParams(location.search);
const STATS_N = 60;  // frames the latencies and the frame rate are measured over
const REPROJECTION_WARN_PX = 2;
const STIM_RADIUS_M = 0.0035;  // as the 3D view's
const TARGET_RADIUS_M = 0.003;
const QUIET_MS = 2000;  // no message on the live channel for this long: poll the scene state
const SCENE_EVENTS = new Set(["targets", "registration", "pending"]);  // what changes it

// ---- secure context ---------------------------------------------------------------------
function needsHttps(why) {
  const url = `https://${location.host}${location.pathname}`;
  $("https-why").textContent = why;
  const a = $("https-link");
  a.href = url;
  a.textContent = url;
  $("needs-https").hidden = false;
}

// ---- the scene ----------------------------------------------------------------------------
// navapp's colours are sRGB bytes, as on every other page.
function rgb(c) { return new THREE.Color().setRGB(c[0] / 255, c[1] / 255, c[2] / 255, THREE.SRGBColorSpace); }
function bytes(colour) { return colour.getRGB(new THREE.Color(), THREE.SRGBColorSpace).toArray().map((v) => Math.round(255 * v)); }

class DeviceScene {
  constructor() {
    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera();
    this.camera.matrixAutoUpdate = false;
    this.scene.add(new THREE.AmbientLight(0xffffff, 0.7));
    this.light = new THREE.DirectionalLight(0xffffff, 1.4);  // at the device: lit as seen
    this.scene.add(this.light, this.light.target);
    this.mri = new THREE.Group();  // cortex and scalp: T_head_mri
    this.coil = new THREE.Group();  // coil and its axis: T_head_coil
    this.targets = new THREE.Group();
    for (const g of [this.mri, this.coil]) { g.matrixAutoUpdate = false; g.visible = false; }
    this.scene.add(this.mri, this.coil, this.targets);
    this.stim = this.marker(STIM_RADIUS_M);
    this.pending = this.marker(TARGET_RADIUS_M);
    this.axis = new THREE.Line(new THREE.BufferGeometry(), new THREE.LineBasicMaterial());
    this.coil.add(this.axis);
    this.style = null;  // the 3D view's palette (GET /api/scene/state): every colour below
  }

  marker(radius) {
    // Marks are drawn last (transparent pass), over the cortex they lie on and over the
    // see-through scalp and coil: the stimulation point under the wings stays visible.
    const m = new THREE.Mesh(new THREE.SphereGeometry(radius, 20, 12),
      new THREE.MeshBasicMaterial({depthTest: false, transparent: true}));
    m.renderOrder = 10;
    m.visible = false;
    this.scene.add(m);
    return m;
  }

  async load() {
    const gltf = await new GLTFLoader().loadAsync("/api/scene/head.glb");
    const nodes = [];
    gltf.scene.traverse((o) => { if (o.isMesh) nodes.push(o); });
    for (const o of nodes) {
      o.updateMatrixWorld(true);
      const geom = o.geometry.clone().applyMatrix4(o.matrixWorld);
      const mesh = new THREE.Mesh(geom, this.material(o.name));
      mesh.name = o.name;
      if (o.name === "scalp") mesh.renderOrder = 2;
      (o.name.startsWith("coil_") ? this.coil : this.mri).add(mesh);
    }
    return this;
  }

  material(name) {
    if (name === "cortex") return new THREE.MeshLambertMaterial({vertexColors: true});
    const m = new THREE.MeshLambertMaterial({transparent: true, side: THREE.DoubleSide, depthWrite: false});
    if (this.style) this.paint(m, name === "scalp" ? this.style.scalp : this.style.coil);
    return m;
  }

  paint(material, part) {
    material.color.copy(rgb(part.rgb));
    material.opacity = part.opacity;
  }

  // The 3D view's colours and opacities on every part (they come with the scene state, so
  // the page never keeps colours of its own).
  applyStyle(style) {
    this.style = style;
    for (const m of this.mri.children) if (m.name === "scalp") this.paint(m.material, style.scalp);
    for (const m of this.coil.children) if (m.name.startsWith("coil_")) this.paint(m.material, style.coil);
    this.stim.material.color.copy(rgb(style.stim));
    this.pending.material.color.copy(rgb(style.pending));
    this.axis.material.color.copy(rgb(style.axis));
  }

  // The colours drawn now, as sRGB bytes (for the tests and a look from the console).
  palette() {
    const part = (g, test) => g.children.find((m) => test(m.name));
    return {
      scalp: bytes(part(this.mri, (n) => n === "scalp").material.color),
      coil: bytes(part(this.coil, (n) => n.startsWith("coil_")).material.color),
      stim: bytes(this.stim.material.color), pending: bytes(this.pending.material.color),
      axis: bytes(this.axis.material.color),
      targets: this.targets.children.map((m) => bytes(m.material.color)),
    };
  }

  // The slow state (GET /api/scene/state): registration, targets, pending target, colours.
  setState(st) {
    this.applyStyle(st.style);
    this.mri.matrix.fromArray(columnMajor(st.T_head_mri));
    this.mri.matrixWorldNeedsUpdate = true;
    this.mri.visible = true;
    const [a, b] = st.axis_m;
    if (!this.axis.geometry.attributes.position) {
      this.axis.geometry.setFromPoints([new THREE.Vector3(0, 0, a), new THREE.Vector3(0, 0, b)]);
    }
    // Free the old spheres' buffers on each change, or the GPU memory of a tablet left on
    // for a session grows with every target edit.
    for (const m of this.targets.children) { m.geometry.dispose(); m.material.dispose(); }
    this.targets.clear();
    this.targetList = st.targets;
    for (const t of st.targets) {
      const m = new THREE.Mesh(new THREE.SphereGeometry(TARGET_RADIUS_M, 16, 10),
        new THREE.MeshBasicMaterial({color: rgb(t.active ? st.style.active : st.style.target), depthTest: false, transparent: true}));
      m.renderOrder = 9;
      m.position.fromArray(t.point_head);
      this.targets.add(m);
    }
    this.pending.visible = st.pending_head !== null;
    if (st.pending_head) this.pending.position.fromArray(st.pending_head);
  }

  // One frame's moving parts (the upload's answer), in the head frame.
  setFrame(scene) {
    this.coil.visible = Boolean(scene.T_head_coil);
    if (scene.T_head_coil) {
      this.coil.matrix.fromArray(columnMajor(scene.T_head_coil));
      this.coil.matrixWorldNeedsUpdate = true;
    }
    this.stim.visible = Boolean(scene.stim_head);
    if (scene.stim_head) this.stim.position.fromArray(scene.stim_head);
  }

  // The device camera: its pose and its intrinsics, exactly (device_camera.js).
  setCamera(T_cam_head, K, width, height) {
    const view = new THREE.Matrix4().fromArray(viewMatrix(T_cam_head));
    this.camera.matrix.copy(view).invert();
    this.camera.matrixWorldNeedsUpdate = true;
    this.camera.projectionMatrix.fromArray(projectionMatrix(K, width, height));
    this.camera.projectionMatrixInverse.copy(this.camera.projectionMatrix).invert();
    this.light.position.setFromMatrixPosition(this.camera.matrix);
    this.light.target.position.set(0, 0, 0);
  }
}

// ---- latencies and rate -------------------------------------------------------------------
class Samples {
  constructor(n) { this.n = n; this.v = []; }
  add(x) { this.v.push(x); if (this.v.length > this.n) this.v.shift(); }
  quantile(q) {
    if (!this.v.length) return null;
    const s = [...this.v].sort((a, b) => a - b);
    return s[Math.min(s.length - 1, Math.floor(q * s.length))];
  }
}

// ---- the page -----------------------------------------------------------------------------
const page = {
  mode: params.get("mode") === "side" ? "side" : "overlay",
  device: null,  // the answer of POST /api/devices
  shown: null,  // {bitmap, answer, arrived}: the frame drawn now
  next: null,  // the newest answered frame, drawn at the next animation frame
  lastPose: null,  // the last answered frame whose head was tracked
  video: null,  // the undistorting video layer (device_video.js), made when a lens needs it
  paused: false,
  uploadToPose: new Samples(STATS_N),
  poseToDraw: new Samples(STATS_N),
  drawTimes: [],
};
window.navappDevice = page;  // for the tests and for a look from the console

function fitFrames() {
  const w = page.shown ? page.shown.bitmap.width : 16, h = page.shown ? page.shown.bitmap.height : 9;
  for (const [pane, frame] of [["video-pane", "video-frame"], ["scene-pane", "scene-frame"]]) {
    const box = $(pane).getBoundingClientRect();
    const s = Math.min(box.width / w, box.height / h);
    $(frame).style.width = `${Math.floor(w * s)}px`;
    $(frame).style.height = `${Math.floor(h * s)}px`;
  }
}

function setMode(mode) {
  page.mode = mode;
  document.body.classList.toggle("overlay", mode === "overlay");
  document.body.classList.toggle("side", mode === "side");
  const b = $("mode");
  b.textContent = mode === "overlay" ? "Side by side" : "Overlay";
  b.setAttribute("aria-pressed", String(mode === "side"));
  requestAnimationFrame(() => { fitFrames(); if (page.redraw) page.redraw(); });
}

function warnings(answer) {
  const out = [];
  const cam = answer && answer.camera;
  if (cam && !cam.calibrated) {
    const sizes = (cam.calibrated_at || []).join(", ");
    const at = sizes ? ` at ${cam.width}x${cam.height} (calibrated at ${sizes} only)` : "";
    out.push(["caution", `UNCALIBRATED camera${at}: field-of-view guess · tap "Calibrate camera"`]);
  }
  if (answer && !answer.tracked) {
    const lost = page.lastPose ? ((performance.now() - page.lastPose.arrived) / 1000).toFixed(0) : null;
    out.push(["bad", lost === null ? "HEAD TAGS NOT IN VIEW" : `HEAD TAGS LOST ${lost} s: last pose shown in grey`]);
  } else if (answer && answer.reprojection_px !== null && answer.reprojection_px > REPROJECTION_WARN_PX) {
    out.push(["caution", `head tags reprojection ${answer.reprojection_px.toFixed(1)} px (> ${REPROJECTION_WARN_PX} px)`]);
  }
  const box = $("warnings");
  box.replaceChildren(...out.map(([cls, text]) => Object.assign(document.createElement("div"), {className: cls, textContent: text})));
  box.dataset.warnings = out.map(([cls]) => cls).join(" ");
}

function statsText() {
  const f = (s, q) => { const v = s.quantile(q); return v === null ? "—" : v.toFixed(0); };
  const t = page.drawTimes;
  const fps = t.length > 1 ? (1000 * (t.length - 1)) / (t[t.length - 1] - t[0]) : 0;
  const a = page.shown && page.shown.answer;
  const rep = a && a.reprojection_px !== null ? `reprojection ${a.reprojection_px.toFixed(2)} px` : "reprojection —";
  const src = a && a.source ? ` · pose: ${a.source}` : "";  // own view, rig, or both fused
  return `upload→pose ${f(page.uploadToPose, 0.5)} ms (p95 ${f(page.uploadToPose, 0.95)}) · ` +
    `pose→draw ${f(page.poseToDraw, 0.5)} ms (p95 ${f(page.poseToDraw, 0.95)}) · ${fps.toFixed(1)} fps · ${rep}${src}`;
}

function drawImage(bitmap) {
  const c = $("image");
  if (c.width !== bitmap.width || c.height !== bitmap.height) {
    c.width = bitmap.width; c.height = bitmap.height;
    $("marks").width = bitmap.width; $("marks").height = bitmap.height;
    fitFrames();
  }
  c.getContext("2d").drawImage(bitmap, 0, 0);
}

// The side-by-side image's marks: tag outlines, stimulation point and target (the server's
// projection of the same state with the device's full lens model).
function drawMarks(a) {
  const c = $("marks");
  const g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const lw = Math.max(2, c.width / 320);
  g.lineWidth = lw;
  g.strokeStyle = "rgb(40,200,90)";
  for (const q of a.tags_px) {
    g.beginPath(); q.forEach(([x, y], i) => (i ? g.lineTo(x, y) : g.moveTo(x, y))); g.closePath(); g.stroke();
  }
  const o = a.overlay || {};
  for (const [key, col] of [["stim_px", "rgb(255,120,0)"], ["target_px", "rgb(60,140,255)"]]) {
    if (!o[key]) continue;
    const [x, y] = o[key];
    g.strokeStyle = col;
    g.beginPath(); g.arc(x, y, 5 * lw, 0, 2 * Math.PI); g.stroke();
    g.beginPath(); g.moveTo(x - 8 * lw, y); g.lineTo(x + 8 * lw, y); g.moveTo(x, y - 8 * lw); g.lineTo(x, y + 8 * lw); g.stroke();
  }
}

function makeRenderer(canvas, transparent) {
  const r = new THREE.WebGLRenderer({canvas, alpha: transparent, antialias: true, preserveDrawingBuffer: true});
  r.setPixelRatio(1);
  r.setClearColor(transparent ? 0x000000 : 0x111111, transparent ? 0 : 1);
  return r;
}

// A calibration frame: the image with the board's coverage over it, no 3D scene.
function renderCalibration(next) {
  drawImage(next.bitmap);
  $("image-gl").style.visibility = "hidden";  // the board's own image, as captured
  page.calibration.draw($("marks"), next.calib);
  page.drawn = {calibrating: true, frame: next.calib.frames_seen, views_kept: next.calib.views_kept};
  $("stats").textContent = "";
}

function render(sc, renderers, next) {
  const old = page.shown;
  page.shown = next;
  if (old && old.bitmap !== next.bitmap) old.bitmap.close();
  if (next.calib) { renderCalibration(next); return; }
  const a = next.answer;
  const cam = a.camera;
  drawImage(next.bitmap);
  // Overlay: the image through the pinhole the 3D layer is drawn with (device_video.js).
  const undistorted = page.mode === "overlay" && hasLens(cam.dist);
  if (undistorted) {  // its own WebGL context, made the first time a lens needs it
    page.video = page.video || new UndistortedVideo($("image-gl"));
    page.video.draw(next.bitmap, cam);
  }
  $("image-gl").style.visibility = undistorted ? "visible" : "hidden";
  if (a.tracked) page.lastPose = next;
  const posed = a.tracked ? next : page.lastPose;
  $("views").classList.toggle("lost", !a.tracked);
  if (posed && sc) {
    const pa = posed.answer;
    sc.setFrame(pa.scene);
    sc.setCamera(pa.T_cam_head, pa.camera.K, pa.camera.width, pa.camera.height);
  }
  const r = page.mode === "overlay" ? renderers.overlay : renderers.side;
  r.setSize(cam.width, cam.height, false);
  if (posed && sc) r.render(sc.scene, sc.camera); else r.clear();
  if (page.mode === "side") drawMarks(a); else $("marks").getContext("2d").clearRect(0, 0, 1e5, 1e5);
  if (next !== old) {  // a new frame, not a redraw
    const now = performance.now();
    page.poseToDraw.add(now - next.arrived);
    page.drawTimes.push(now);
    if (page.drawTimes.length > STATS_N) page.drawTimes.shift();
  }
  page.drawn = {frame: a.frame, tracked: a.tracked, posed_frame: posed ? posed.answer.frame : null,
    T_cam_head: posed ? posed.answer.T_cam_head : null, scene: posed ? posed.answer.scene : null,
    camera: cam, mode: page.mode, reprojection_px: a.reprojection_px, undistorted};
  warnings(a);
  $("stats").textContent = statsText();
}

// This page's id: a second device opened with the same name is told so, not merged.
const PAGE_ID = Array.from(crypto.getRandomValues(new Uint8Array(9)), (b) => b.toString(16).padStart(2, "0")).join("");

async function setUp(width, height) {
  const body = {name: $("name").value.trim(), width, height, hfov_deg: Number($("hfov").value), page: PAGE_ID};
  page.device = await navapp.json("/api/devices", {method: "POST", body: JSON.stringify(body)});
  navapp.say(`device ${page.device.name}: ${page.device.width}x${page.device.height}, intrinsics ${page.device.intrinsics}`);
}

// The demo's simulated handheld (navapp demo --device sim) instead of this device's camera.
const SIM = params.get("source") === "sim";

async function capture() {
  if (!SIM) return createImageBitmap(video);
  const r = await fetch("/api/sim/handheld.jpg");
  if (!r.ok) throw new Error((await r.json()).error);
  return createImageBitmap(await r.blob());
}

// One frame: capture, upload, keep it with its answer for the next animation frame.
async function step(encoder) {
  const bitmap = await capture();
  const {width, height} = bitmap;
  if (!page.device || page.device.width !== width || page.device.height !== height) {
    await setUp(width, height);  // the fake camera's real size, or a rotated device
  }
  encoder.width = width; encoder.height = height;
  encoder.getContext("2d").drawImage(bitmap, 0, 0);
  const blob = await new Promise((done) => encoder.toBlob(done, "image/jpeg", 0.85));
  if (page.calibration.active) {  // the frame goes to the calibration, not to tracking
    const calib = await page.calibration.upload(blob).catch((e) => { bitmap.close(); throw e; });
    if (!calib) { bitmap.close(); return; }
    if (page.next) page.next.bitmap.close();
    page.next = {bitmap, calib, arrived: performance.now()};
    return;
  }
  const t0 = performance.now();
  const r = await fetch(`/api/cameras/${encodeURIComponent(page.device.name)}/upload`,
    {method: "POST", body: blob, headers: {"Content-Type": "image/jpeg"}});
  const answer = await r.json();
  const arrived = performance.now();
  if (!r.ok) {
    bitmap.close();
    if (r.status !== 429) navapp.say(`refused: ${answer.error}`, true);
    if (r.status === 400 && /set up for/.test(answer.error)) page.device = null;
    return;
  }
  page.uploadToPose.add(arrived - t0);
  if (page.next) page.next.bitmap.close();  // never drawn: a newer frame replaces it
  page.next = {bitmap, answer, arrived};
}

async function start() {
  if (SIM) { run(); return; }
  if (!window.isSecureContext || !navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
    needsHttps(`This page was opened over plain http (${location.origin}), so the browser gives it no camera.`);
    return;
  }
  try {
    video.srcObject = await navigator.mediaDevices.getUserMedia(
      {video: {facingMode: "environment", width: 1280, height: 720}, audio: false});
    await video.play();
  } catch (e) {
    if (e.name === "SecurityError") {
      needsHttps(`The browser refused the camera to this page (${e.message || e.name}).`);
    } else {
      navapp.say(`camera not started: ${e.name === "NotAllowedError" ? "permission refused: allow the camera for this site" : e.message || e}`, true);
    }
    return;
  }
  run();
}

function run() {
  document.body.classList.add("running");  // the set-up fields give their room to the view
  requestAnimationFrame(fitFrames);
  const encoder = document.createElement("canvas");
  const loop = async () => {
    let wait = page.paused ? 100 : 0;
    if (!page.paused) {
      try { await step(encoder); } catch (e) {
        const why = `${e.message || e}`;
        navapp.say(`upload failed: ${why}`, true);
        // Another page holds this name: say it on the view, large, until it is solved.
        if (/in use by another page/.test(why)) {
          const box = $("warnings");
          box.replaceChildren(Object.assign(document.createElement("div"), {className: "bad", textContent: why.replace(/^name: /, "")}));
          box.dataset.warnings = "bad";
        }
        wait = 500;
      }
    }
    setTimeout(loop, wait);
  };
  loop();
}

// The scene's slow state follows the app's live channel (docs/live.md): fetched again on
// each event that changes it, and when the channel (re)opens. Only while the channel has
// been quiet for QUIET_MS (dropped, or the server stalled) is it polled, once a second.
function followScene(refreshState) {
  page.live = {messages: 0, lastMs: -Infinity, refreshes: {hello: 0, event: 0, poll: 0}};
  const refresh = (why) => { page.live.refreshes[why] += 1; refreshState(); };
  navapp.live((msg, at) => {
    page.live.messages += 1;
    page.live.lastMs = at;
    if (msg.type === "state") navapp.showState(msg, at);
    else if (msg.type === "hello") refresh("hello");
    else if (msg.type === "event" && SCENE_EVENTS.has(msg.what)) refresh("event");
  });
  setInterval(navapp.showLine, 1000);
  setInterval(() => { if (performance.now() - page.live.lastMs > QUIET_MS) refresh("poll"); }, 1000);
}

async function main() {
  const sc = await new DeviceScene().load().catch((e) => { navapp.say(`3D scene not loaded: ${e.message}`, true); return null; });
  page.scene = sc;
  const renderers = {overlay: makeRenderer($("gl-overlay"), true), side: makeRenderer($("gl-side"), false)};
  const refreshState = async () => {
    try {
      if (sc) sc.setState(await navapp.json("/api/scene/state"));
      if (page.redraw) page.redraw();
    } catch (e) { /* shown by the status line */ }
  };
  followScene(refreshState);
  page.calibration = new Calibration((camera) => { page.device = camera; },
    () => requestAnimationFrame(fitFrames));
  $("calibrate").onclick = () => {
    if (page.calibration.active) page.calibration.end(true);
    else if (page.device) page.calibration.begin(page.device.name);
    else navapp.say("start the camera first", true);
  };
  page.redraw = () => {  // the shown frame again (after a change of mode or of the scene)
    if (page.shown) render(sc, renderers, page.shown);
  };
  const tick = () => {
    if (page.next && !page.paused) {
      const next = page.next;
      page.next = null;
      render(sc, renderers, next);
    }
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
  setMode(page.mode);
  $("mode").onclick = () => setMode(page.mode === "overlay" ? "side" : "overlay");
  addEventListener("resize", fitFrames);
  $("start").onclick = start;
  if (params.get("autostart") === "1") start();
}

if (SIM) $("name").value = "handheld";
else if (!window.isSecureContext || !navigator.mediaDevices) {
  needsHttps(`This page was opened over plain http (${location.origin}), so the browser gives it no camera.`);
}
main();
