// The guide: each tracked frame's guidance (docs/live.md, the same view model as every
// other screen), read at a glance from two metres. Bullseye: looking down the target axis,
// the planned handle up; the ring labels are millimetres for the point and degrees for
// the tilt bubble. A state older than navapp.FRESH_MS is never shown as current.
(() => {
  const $ = (id) => document.getElementById(id);
  const hook = (k) => document.querySelector(`[data-guide="${k}"]`);
  const SVG = "http://www.w3.org/2000/svg";
  const SCALE = 100 / 12;  // svg units per mm (and per degree for the tilt bubble)
  const EDGE = 108;  // markers further out are pinned to this radius, with an arrow
  const TWIST_R = 112;
  const GAP_RANGE = [-10, 15];  // mm shown by the gap bar
  const root = document.documentElement;
  const log = [];  // one entry per update, for the tests and the benchmark
  window.guideLog = log;
  let last = null;  // {msg, arrivedMs}
  let shownOn = false;

  for (const mm of [2, 5, 10]) {
    const c = document.createElementNS(SVG, "circle");
    c.setAttribute("r", mm * SCALE); c.setAttribute("class", "ring");
    const t = document.createElementNS(SVG, "text");
    t.setAttribute("x", mm * SCALE * 0.72 + 2); t.setAttribute("y", -mm * SCALE * 0.72 - 2);
    t.setAttribute("class", "ring-label"); t.textContent = mm;
    $("rings").append(c, t);
  }

  const place = (xy) => {
    let x = xy[0] * SCALE, y = -xy[1] * SCALE;
    const r = Math.hypot(x, y);
    const pinned = r > EDGE;
    if (pinned) { x *= EDGE / r; y *= EDGE / r; }
    return {x, y, pinned};
  };
  const arc = (deg) => {  // from the top (planned handle), clockwise for a positive twist
    const a = Math.max(-179.9, Math.min(179.9, deg)) * Math.PI / 180;
    const x = TWIST_R * Math.sin(a), y = -TWIST_R * Math.cos(a);
    return {d: `M 0 ${-TWIST_R} A ${TWIST_R} ${TWIST_R} 0 0 ${deg > 0 ? 1 : 0} ${x.toFixed(2)} ${y.toFixed(2)}`, x, y};
  };
  const setText = (el, text) => { if (el.textContent !== text) el.textContent = text; };
  const NUMS = [["distance_mm", 1, false], ["tilt_deg", 1, false], ["handle_deg", 1, true], ["gap_mm", 1, true]];

  let showingFresh = false;
  function show(msg, fresh, reason) {
    showingFresh = fresh;
    const state = fresh ? msg.state : "not-tracked";
    document.body.className = {on: "on", off: "off", "not-tracked": "nt"}[state];
    setText(hook("state"), state);
    setText(hook("reason"), reason);
    for (const [k, digits, signed] of NUMS) {
      setText(hook(k), fresh ? navapp.fmt(msg[k], digits, signed) : "—");
    }
    const th = msg.thresholds;
    const eye = fresh && msg.stim_xy_mm;
    $("stim").style.display = eye ? "" : "none";
    $("tilt").style.display = eye ? "" : "none";
    $("twist").style.display = eye ? "" : "none";
    $("twist-end").style.display = eye ? "" : "none";
    $("zone").setAttribute("r", th.distance_mm[0] * SCALE);
    if (eye) {
      const p = place(msg.stim_xy_mm);
      $("stim").setAttribute("transform", `translate(${p.x.toFixed(2)} ${p.y.toFixed(2)})`);
      const ang = Math.atan2(p.y, p.x);
      $("stim-arrow").setAttribute("d", p.pinned
        ? `M ${(10 * Math.cos(ang)).toFixed(1)} ${(10 * Math.sin(ang)).toFixed(1)} l ${(-9 * Math.cos(ang - 0.5)).toFixed(1)} ${(-9 * Math.sin(ang - 0.5)).toFixed(1)} M ${(10 * Math.cos(ang)).toFixed(1)} ${(10 * Math.sin(ang)).toFixed(1)} l ${(-9 * Math.cos(ang + 0.5)).toFixed(1)} ${(-9 * Math.sin(ang + 0.5)).toFixed(1)}`
        : "");
      const t = place(msg.tilt_xy_deg);
      $("tilt").setAttribute("cx", t.x.toFixed(2)); $("tilt").setAttribute("cy", t.y.toFixed(2));
      $("tilt").classList.toggle("bad", msg.tilt_deg > th.tilt_deg[0]);
      const a = arc(msg.handle_deg);
      $("twist").setAttribute("d", a.d);
      $("twist-end").setAttribute("cx", a.x.toFixed(2)); $("twist-end").setAttribute("cy", a.y.toFixed(2));
      const twistOk = Math.abs(msg.handle_deg) <= th.handle_deg[0];
      $("twist").classList.toggle("bad", !twistOk); $("twist-end").classList.toggle("bad", !twistOk);
    }
    const dwell = fresh && msg.dwell !== null;
    $("dwell").hidden = !dwell;
    if (dwell) {
      $("dwell-bar").style.width = `${Math.round(100 * msg.dwell)}%`;
      setText($("dwell-text"), `entering · hold still · ${Math.round(100 * msg.dwell)} %`);
    }
    const gapShown = fresh && msg.gap_mm !== null;
    const pct = (mm) => 100 * (Math.max(GAP_RANGE[0], Math.min(GAP_RANGE[1], mm)) - GAP_RANGE[0]) / (GAP_RANGE[1] - GAP_RANGE[0]);
    $("gap-band").style.left = `${pct(th.gap_on_mm[0])}%`;
    $("gap-band").style.width = `${pct(th.gap_on_mm[1]) - pct(th.gap_on_mm[0])}%`;
    $("gap-mark").style.display = gapShown ? "" : "none";
    if (gapShown) $("gap-mark").style.left = `${pct(msg.gap_mm)}%`;
    setText($("target"), msg.target ? msg.target.name : "none");
    const pl = msg.pulses;
    setText($("pulse-count"), String(pl.count));
    if (pl.last) {
      const l = pl.last;
      const errs = l.distance_mm === null ? "coil not tracked"
        : `${navapp.fmt(l.distance_mm)} mm · tilt ${navapp.fmt(l.tilt_deg)}° · twist ${navapp.fmt(l.handle_deg, 1, true)}° · gap ${navapp.fmt(l.gap_mm, 1, true)} mm`;
      setText($("pulse-last"), `last: ${errs}${l.on_target ? " · on target" : ""}`);
    }
    showMotor(pl.motor);
    if (state === "on" && !shownOn) sound.chime();
    shownOn = state === "on";
  }

  // The last MEP and the Rossini count (5 of the last 10 pulses at this intensity with
  // MEPs of at least 50 uV), shown once there is EMG or an intensity.
  function showMotor(m) {
    $("mep").hidden = !m;
    if (!m) return;
    const e = m.last_mep;
    const ok = e && e.rejected === null && e.amplitude_uv !== null;
    setText($("mep-uv"), ok ? String(Math.round(e.amplitude_uv)) : (e ? "✕" : "—"));
    setText($("mep-ms"), ok && e.latency_ms !== null ? navapp.fmt(e.latency_ms) : "—");
    $("mep-uv").classList.toggle("resp", !!ok && e.amplitude_uv >= 50);
    setText($("mep-why"), e && e.rejected ? `pulse ${e.pulse} rejected: ${e.rejected}` : (e ? `pulse ${e.pulse}` : "no MEP yet"));
    const t = m.threshold;
    setText($("rmt-at"), m.intensity_pct_mso === null ? "RMT: intensity?" : `RMT at ${navapp.fmt(m.intensity_pct_mso, 0)} %`);
    setText($("rmt"), `${t.responses}/${t.trials}${t.meets ? " ✓" : ""}`);
    $("rmt").classList.toggle("resp", t.meets);
  }

  let expiry = null;
  const expire = () => { if (last) show(last.msg, false, staleReason()); };
  // Checked again before every paint: a timer can run late on a starved page, a paint
  // must still never show a number past FRESH_MS.
  const beforePaint = () => {
    if (showingFresh && navapp.ageMs(last.msg, last.arrivedMs) > navapp.FRESH_MS) expire();
    requestAnimationFrame(beforePaint);
  };
  requestAnimationFrame(beforePaint);

  function update(msg, arrivedMs) {
    last = {msg, arrivedMs};
    const age = navapp.ageMs(msg, arrivedMs);
    const fresh = age <= navapp.FRESH_MS;
    clearTimeout(expiry);  // the numbers go the moment they turn FRESH_MS old
    if (fresh) expiry = setTimeout(expire, navapp.FRESH_MS - age + 1);
    const reason = fresh ? msg.reason : staleReason();
    show(msg, fresh, reason);
    root.setAttribute("data-guide-frame", msg.frame);
    const entry = {frame: msg.frame, state: fresh ? msg.state : "not-tracked", reason, fresh,
                   distance: hook("distance_mm").textContent, captureUnix: msg.time_unix,
                   trackedUnix: msg.tracked_unix, sentUnix: msg.sent_unix,
                   shownUnixMs: performance.timeOrigin + performance.now(), paintedUnixMs: null};
    requestAnimationFrame(() => { entry.paintedUnixMs = performance.timeOrigin + performance.now(); });
    log.push(entry);
    if (log.length > 20000) log.splice(0, 10000);
  }

  function staleReason() {  // updates that stopped, or that come but late (a loaded server)
    if (!last) return "connecting…";
    const quiet = (performance.now() - last.arrivedMs) / 1000;
    const age = navapp.ageMs(last.msg, last.arrivedMs) / 1000;
    return quiet * 1000 > navapp.FRESH_MS ? `no update from navapp for ${quiet.toFixed(1)} s`
                                          : `tracking late: newest frame ${age.toFixed(1)} s old`;
  }

  // Nothing new for FRESH_MS: the numbers have gone (``expire``); the reason keeps
  // counting how long (a stopped tracker, a dropped connection).
  setInterval(() => {
    $("age").textContent = last ? `frame ${last.msg.frame}` : "";
    if (!last || navapp.ageMs(last.msg, last.arrivedMs) <= navapp.FRESH_MS) return;
    show(last.msg, false, staleReason());
  }, 50);

  // ---- sound: armed by the first tap (browsers allow audio only after one) -------------
  const sound = {
    ctx: null, muted: false, next: 0,
    start() {
      if (!sound.ctx) sound.ctx = new AudioContext();
      sound.ctx.resume();
      sound.label();
    },
    label() {
      const b = $("mute");
      b.textContent = !sound.ctx ? "sound: tap to start" : sound.muted ? "sound: OFF" : "sound: on";
      b.setAttribute("aria-pressed", String(sound.muted));
      b.classList.toggle("muted", sound.muted || !sound.ctx);
    },
    tone(freq, at, dur, gain) {
      const c = sound.ctx, o = c.createOscillator(), g = c.createGain();
      o.frequency.value = freq; o.type = "sine";
      g.gain.setValueAtTime(0, at); g.gain.linearRampToValueAtTime(gain, at + 0.005);
      g.gain.exponentialRampToValueAtTime(0.0001, at + dur);
      o.connect(g).connect(c.destination); o.start(at); o.stop(at + dur + 0.02);
    },
    chime() {
      if (!sound.ctx || sound.muted) return;
      const t = sound.ctx.currentTime;
      sound.tone(880, t, 0.25, 0.3); sound.tone(1320, t + 0.12, 0.4, 0.3);
    },
    // Off target: ticks that come faster and higher the nearer the point is to the target.
    tick() {
      if (!sound.ctx || sound.muted || !last) return;
      const m = last.msg;
      if (m.state !== "off" || m.distance_mm === null || navapp.ageMs(m, last.arrivedMs) > navapp.FRESH_MS) return;
      const now = performance.now();
      if (now < sound.next) return;
      const d = Math.min(30, m.distance_mm);
      sound.next = now + 80 + 30 * d;
      sound.tone(400 + 1000 / (1 + d / 3), sound.ctx.currentTime, 0.05, 0.2);
    },
  };
  document.addEventListener("pointerdown", (e) => {
    if (!sound.ctx && e.target !== $("mute")) sound.start();
  }, {capture: true});
  $("mute").addEventListener("click", () => {
    if (!sound.ctx) { sound.start(); return; }
    sound.muted = !sound.muted; sound.label();
  });
  setInterval(sound.tick, 25);

  navapp.live((msg, at) => {
    if (msg.type === "state") update(msg, at);
    else if (msg.type === "event" && msg.pulses) showMotor(msg.pulses.motor);
  });
})();
