// The device page's camera calibration (docs/design.md, "The device page"): while it is
// on, the page's frames go to /api/devices/<name>/calibration/frame instead of tracking,
// and each answer says where the printed board was found, which cells of the image its
// corners have covered and how many views were kept. The server runs the same view
// selection and OpenCV calibration as `navapp calibrate intrinsics`; the page only shows
// the coverage over its own frame and offers Calibrate, then Accept, in thumb-sized buttons.

const $ = (id) => document.getElementById(id);

export class Calibration {
  constructor(onAccepted, onLayout) {
    this.onAccepted = onAccepted;  // (camera) => void: the device's new intrinsics
    this.onLayout = onLayout;  // () => void: the panel came or went, the image's room changed
    this.device = null;  // the device name while calibrating, else null
    this.status = null;  // the last answer
    this.busy = false;  // a calibrate or accept request under way
    $("calib-go").onclick = () => this.calibrate();
    $("calib-accept").onclick = () => this.accept();
    $("calib-again").onclick = () => this.begin(this.device);
    $("calib-cancel").onclick = () => this.end(true);
  }

  get active() { return this.device !== null; }

  async begin(name) {
    this.message(null);
    if (!name) return;
    try {
      this.status = await navapp.json(`${this.url(name)}/start`, {method: "POST", body: "{}"});
    } catch (e) {
      this.message(`calibration not started: ${e.message}`);
      return;
    }
    this.device = name;
    document.body.classList.add("calibrating");
    this.show(this.status);
    this.onLayout();
  }

  url(name) { return `/api/devices/${encodeURIComponent(name || this.device)}/calibration`; }

  // One frame (JPEG blob): the server looks for the board; its answer is shown with it.
  async upload(blob) {
    const r = await fetch(`${this.url()}/frame`, {method: "POST", body: blob, headers: {"Content-Type": "image/jpeg"}});
    const answer = await r.json();
    if (r.status === 429) return null;
    if (!r.ok) {  // said in the panel, with a way to start again; the page's loop backs off
      this.message(answer.error);
      $("calib-again").hidden = false;
      throw new Error(answer.error);
    }
    this.status = answer;
    return answer;
  }

  async calibrate() {
    if (this.busy) return;
    this.busy = true;
    this.message(null);
    $("calib-go").disabled = true;
    $("calib-count").textContent = "Calibrating…";
    try {
      this.status = await navapp.json(`${this.url()}/calibrate`, {method: "POST", body: "{}"});
    } catch (e) {
      this.message(e.message);
    } finally {
      this.busy = false;
      if (this.status) this.show(this.status);
    }
  }

  async accept() {
    if (this.busy) return;
    this.busy = true;
    try {
      const out = await navapp.json(`${this.url()}/accept`, {method: "POST", body: "{}"});
      const r = this.status.result;
      navapp.say(`camera calibrated: RMS ${r.rms_px.toFixed(2)} px, fx ${r.fx.toFixed(1)} px; saved in the session (${out.file})`);
      this.onAccepted(out.camera);
      this.end(false);
    } catch (e) {
      this.message(e.message);
    } finally {
      this.busy = false;
    }
  }

  async end(tellServer) {
    const name = this.device;
    this.device = null;
    this.status = null;
    document.body.classList.remove("calibrating");
    this.message(null);
    this.onLayout();
    if (tellServer && name) {
      try { await navapp.json(`${this.url(name)}/cancel`, {method: "POST", body: "{}"}); } catch (e) { /* said on start again */ }
    }
  }

  // A problem in the panel, in large type, until the next one or a fresh start.
  message(text) {
    const m = $("calib-error");
    m.textContent = text || "";
    m.hidden = !text;
  }

  show(st) {
    const r = st.result;
    $("calib").dataset.state = r ? "result" : st.ready ? "ready" : "capturing";
    $("calib-board").textContent = `Show the printed board: ${st.board}`;
    $("calib-print").textContent = st.print;
    $("calib-count").textContent = st.ready ? `Views ${st.views_kept} ✓` : `Views ${st.views_kept} / ${st.views_needed}`;
    $("calib-coverage").textContent = `coverage ${Math.round(100 * st.coverage)} % · board in ${st.frames_with_board} of ${st.frames_seen} frames`;
    const hint = $("calib-hint");
    hint.textContent = st.hint || (st.error && st.capturing ? st.error : "");
    hint.hidden = !hint.textContent;
    $("calib-go").hidden = Boolean(r) || !st.capturing;
    $("calib-go").disabled = !st.ready || this.busy;
    $("calib-accept").hidden = !r;
    $("calib-again").hidden = !r;
    const res = $("calib-result");
    res.hidden = !r;
    if (r) {
      res.replaceChildren(
        Object.assign(document.createElement("div"), {className: "big", textContent: `RMS ${r.rms_px.toFixed(2)} px over ${r.views} views`}),
        Object.assign(document.createElement("div"), {textContent: `fx ${r.fx.toFixed(1)} · fy ${r.fy.toFixed(1)} · cx ${r.cx.toFixed(1)} · cy ${r.cy.toFixed(1)} px`}),
        ...r.warnings.map((w) => Object.assign(document.createElement("div"), {className: "warn", textContent: `⚠ ${w}`})),
      );
    }
  }

  // Over the frame: the covered cells in green, the grid, the board's corners in this frame.
  draw(canvas, st) {
    const g = canvas.getContext("2d");
    const W = canvas.width, H = canvas.height;
    g.clearRect(0, 0, W, H);
    const [nx, ny] = st.grid;
    g.fillStyle = "rgba(40, 200, 80, 0.42)";
    st.cells.forEach((row, i) => row.forEach((c, j) => {
      if (c) g.fillRect((j * W) / nx, (i * H) / ny, W / nx, H / ny);
    }));
    g.strokeStyle = "rgba(255, 255, 255, 0.55)";
    g.lineWidth = Math.max(1, W / 640);
    g.beginPath();
    for (let j = 1; j < nx; j++) { g.moveTo((j * W) / nx, 0); g.lineTo((j * W) / nx, H); }
    for (let i = 1; i < ny; i++) { g.moveTo(0, (i * H) / ny); g.lineTo(W, (i * H) / ny); }
    g.stroke();
    if (st.corners_px && st.capturing) {  // not looked for once the capture has stopped
      g.fillStyle = "rgb(255, 200, 0)";
      const rad = Math.max(3, W / 200);
      for (const [x, y] of st.corners_px) { g.beginPath(); g.arc(x, y, rad, 0, 2 * Math.PI); g.fill(); }
    }
    this.show(st);
  }
}
