// Shared by the pages: status line, on-target light, pulse button and key, camera picker.
const navapp = {
  async json(url, options) {
    // A JSON body says so: the server takes JSON only as application/json (415 otherwise).
    if (options && typeof options.body === "string" && !(options.headers && options.headers["Content-Type"])) {
      options = {...options, headers: {...options.headers, "Content-Type": "application/json"}};
    }
    const r = await fetch(url, options);
    const text = await r.text();
    let body;
    try { body = JSON.parse(text); } catch (e) {  // an answer not from navapp (a proxy, a limit)
      throw new Error(r.ok ? `not JSON: ${text.slice(0, 80)}` : (text.trim().split("\n")[0] || r.statusText));
    }
    if (!r.ok) throw new Error(body.error || r.statusText);
    return body;
  },
  async pulse() {
    try {
      const ev = await navapp.json("/api/pulse", {method: "POST", body: "{}"});
      navapp.say(`pulse logged${ev.errors ? `: ${ev.errors.distance_mm.toFixed(1)} mm from target` : ""}`);
    } catch (e) { navapp.say(`pulse not logged: ${e.message}`, true); }
  },
  say(text, warn) {
    navapp.sayParts([text], warn);
  },
  // The status line in parts that wrap whole (a 390 px phone shows each on its own line).
  sayParts(parts, warn) {
    const s = document.getElementById("status");
    if (!s) return;
    s.replaceChildren(...parts.map((p) => Object.assign(document.createElement("span"), {textContent: p})));
    s.className = warn ? "warn" : "";
  },
  // Tracking rate and drops: "29.7 frame sets/s · 312 dropped (1.3 %)".
  rateText(msg) {
    const dropped = msg.frames_dropped || 0;
    const seen = msg.frames_tracked + dropped;
    const share = seen ? (100 * dropped) / seen : 0;
    return `${navapp.fmt(msg.tracking_hz)} frame sets/s · ${dropped} dropped (${navapp.fmt(share)} %)`;
  },
  DROPS_WARN_SHARE: 10,  // % of captured frame sets: the machine cannot keep up
  // The push channel (docs/live.md): every tracked frame's guidance and the app's events.
  // Reconnects by itself; ``onMessage(msg, arrivedMs)`` gets each message and the page's
  // performance.now() at its arrival.
  live(onMessage) {
    const open = () => {
      const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/api/live`);
      ws.onmessage = (e) => { try { onMessage(JSON.parse(e.data), performance.now()); } catch (err) { console.error(err); } };
      ws.onclose = () => setTimeout(open, 1000);
    };
    open();
  },
  // How old a state's capture is now (ms): its age when sent, on the server's clock, plus
  // the time since it arrived, on this page's clock (the two clocks need not agree).
  ageMs(msg, arrivedMs) {
    return 1000 * (msg.sent_unix - msg.time_unix) + (performance.now() - arrivedMs);
  },
  FRESH_MS: 200,
  // A state is stale past FRESH_MS; the status line says "stopped" only after this long
  // without any update (under load a few late frames are "tracking late", not a stop).
  STOPPED_MS: 1000,
  fmt(v, digits = 1, signed = false) {
    if (v === null || v === undefined) return "—";
    const t = v.toFixed(digits);
    if (Number(t) === 0) return (0).toFixed(digits);  // never "-0.0"
    return signed && v > 0 ? `+${t}` : t;
  },
  // The pill and the status line of the other pages, from the same state the guide shows.
  last: null,
  showState(msg, arrivedMs) {
    navapp.last = {msg, arrivedMs};
    clearTimeout(navapp.expiry);  // never an old number shown as current
    const age = navapp.ageMs(msg, arrivedMs);
    if (age > navapp.FRESH_MS) { navapp.showLine(); return; }
    navapp.expiry = setTimeout(navapp.showLine, navapp.FRESH_MS - age + 1);
    const light = document.getElementById("light");
    if (light) {
      light.className = `light ${msg.state}`;
      light.dataset.frame = msg.frame;
      const word = {on: "ON TARGET", off: "off target", "not-tracked": "NOT TRACKED"}[msg.state];
      const nums = msg.distance_mm === null ? "" : ` · ${navapp.fmt(msg.distance_mm)} mm · tilt ${navapp.fmt(msg.tilt_deg)}°`;
      light.textContent = `${word}${nums}${msg.reason ? ` · ${msg.reason}` : ""}`;
    }
  },
  showLine() {  // once a second, so a message from ``say`` stays readable meanwhile
    const l = navapp.last;
    if (!l) return;
    const light = document.getElementById("light");
    if (navapp.ageMs(l.msg, l.arrivedMs) > navapp.FRESH_MS) {
      const quietMs = performance.now() - l.arrivedMs;
      const stopped = quietMs > navapp.STOPPED_MS;
      if (light) { light.className = "light stale"; light.textContent = stopped ? "no update from navapp" : "tracking late"; }
      navapp.say(stopped ? `no update from navapp for ${(quietMs / 1000).toFixed(0)} s: connection or tracking stopped`
                         : "tracking late: the newest state is over 0.2 s old", true);
      return;
    }
    const cams = Object.entries(l.msg.cameras).map(([k, c]) => `${k}: ${c}`).join(" · ");
    const bodies = Object.entries(l.msg.bodies).map(([k, b]) => `${k}: ${b ? "tracked" : "⚠ lost"}`).join(" · ");
    const lost = Object.values(l.msg.cameras).some((c) => c === "no frame");
    const m = l.msg, seen = m.frames_tracked + (m.frames_dropped || 0);
    const dropping = seen > 0 && (100 * (m.frames_dropped || 0)) / seen > navapp.DROPS_WARN_SHARE;
    // The stimulator's trigger inputs: a lost one means pulses are not being logged.
    const triggers = (m.triggers || []).map((t) => `trigger ${t.source} ${t.where}: ${t.state === "connected" ? "ok" : `⚠ ${t.state}`}`);
    const triggerLost = (m.triggers || []).some((t) => t.state !== "connected");
    // Browser devices (/camera): one that stopped sending is said, not silently dropped.
    const devices = (m.devices || []).map((d) => d.state === "stopped"
      ? `⚠ device ${d.name}: no frame for ${d.last_frame_age_s.toFixed(0)} s` : `device ${d.name}: ${d.state}`);
    const deviceStopped = (m.devices || []).some((d) => d.state === "stopped");
    navapp.sayParts([cams, bodies, ...triggers, ...devices, navapp.rateText(m), `${m.frames_tracked} tracked · frame ${m.frame}`], lost || dropping || triggerLost || deviceStopped);
  },
  async cameraPicker(select, onChange) {
    const st = await navapp.json("/api/status");
    for (const name of Object.keys(st.cameras)) select.add(new Option(name, name));
    select.onchange = () => onChange(select.value);
    if (select.options.length) onChange(select.value);
  },
};
navapp.recordButton = async (button) => {
  const show = (r) => {
    button.textContent = r.recording ? `Stop recording (${r.frames_written})` : "Record";
    button.className = r.recording ? "rec" : "";
  };
  button.addEventListener("click", async () => {
    try {
      const now = await navapp.json("/api/recording");
      const r = await navapp.json(`/api/recording/${now.recording ? "stop" : "start"}`,
                                  {method: "POST", body: "{}"});
      show(r);
      navapp.say(r.recording ? `recording to ${r.path}`
                             : `recorded ${r.last.frames_written} frame sets (${r.last.frames_dropped} dropped) to ${r.last.path}`);
    } catch (e) { navapp.say(`recording: ${e.message}`, true); }
  });
  setInterval(async () => { try { show(await navapp.json("/api/recording")); } catch (e) { /* offline */ } }, 1000);
};
// Import targets from a file (navapp or MNI CSV, Brainsight text, Localite XML; the server
// tells the format from the content): all targets or none; its error line is shown as it is.
navapp.importTargets = (input, out) => {
  input.addEventListener("change", async () => {
    const file = input.files[0];
    if (!file) return;
    const show = (text, warn) => { out.textContent = text; out.className = warn ? "warn" : ""; navapp.say(text, warn); };
    try {
      const r = await navapp.json(`/api/targets/import?name=${encodeURIComponent(file.name)}`,
                                  {method: "POST", body: await file.text(), headers: {"Content-Type": "text/plain"}});
      show(`imported ${r.imported.length} target(s) from ${file.name}`);
    } catch (e) { show(`import failed: ${e.message}`, true); }
    input.value = "";  // the same file can be chosen again after a fix
  });
};
const importInput = document.getElementById("import-targets");
if (importInput) navapp.importTargets(importInput, document.getElementById("import-result"));
// The P key logs a pulse, also while the 3D view (a same-origin iframe) has the focus;
// never while typing in a field, never for a held key's repeats.
navapp.onKey = (e) => {
  const t = e.target;
  const typing = t && (t.isContentEditable || ["INPUT", "TEXTAREA", "SELECT"].includes(t.tagName));
  if ((e.key === "p" || e.key === "P") && !typing && !e.repeat && !e.ctrlKey && !e.metaKey && !e.altKey) {
    e.preventDefault();
    navapp.pulse();
  }
};
document.getElementById("pulse")?.addEventListener("click", navapp.pulse);
// Over https the certificate is self-signed: beside the QR code its SHA-256 fingerprint, for
// the tablet's user to compare before accepting it.
const fingerprint = document.getElementById("tls-fingerprint");
if (fingerprint) {
  navapp.json("/api/status").then((st) => {
    const fp = st.front_door && st.front_door.tls_fingerprint_sha256;
    if (fp) { fingerprint.textContent = `certificate SHA-256: ${fp}`; fingerprint.hidden = false; }
  }).catch(() => {});
}
const recordButton = document.getElementById("record");
if (recordButton) navapp.recordButton(recordButton);
document.addEventListener("keydown", navapp.onKey);
const viewer = document.getElementById("viewer");
// The 3D view's page carries a viewer key that this tab keeps (sessionStorage survives a
// reload): the server remembers the view chosen under that key and restores it.
navapp.viewerKey = () => {
  const name = `navapp-viewer${location.pathname}`;
  let key = null;
  try { key = sessionStorage.getItem(name); } catch (e) { /* storage disabled */ }
  if (!key || !/^[A-Za-z0-9_-]{1,40}$/.test(key)) {
    const bytes = crypto.getRandomValues(new Uint8Array(9));
    key = Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
    try { sessionStorage.setItem(name, key); } catch (e) { /* a new key per load then */ }
  }
  return key;
};
if (viewer && !viewer.getAttribute("src")) viewer.src = `/viser/v/${navapp.viewerKey()}/`;
const hookViewer = () => {
  try {  // capture phase: the viewer's own handlers cannot swallow the key first
    const w = viewer.contentWindow;
    if (w && !w.navappKeyHooked) { w.addEventListener("keydown", navapp.onKey, true); w.navappKeyHooked = true; }
  } catch (e) { /* another origin */ }
};
if (viewer) {  // the viewer's window is replaced while it loads and when it reloads
  viewer.addEventListener("load", hookViewer);
  setInterval(hookViewer, 500);
}
if (!window.navappOwnLive) {  // the guide page runs its own handler of the same channel
  navapp.live((msg, at) => { if (msg.type === "state") navapp.showState(msg, at); });
  setInterval(navapp.showLine, 1000);
}
