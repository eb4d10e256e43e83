"""The 3D view's panel: tabs for guidance (with the pulse button and the view buttons),
targets, tracking, registration and calibration, and what each shows per state.

viser's buttons are 2em (28 px) high and its inputs 26 px, with no size option: a style
in the panel raises every control of the page to the 44 px a finger needs (WCAG 2.5.5).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from navapp.clock import now_s
from navapp.guidance import guidance_markdown
from navapp.motormap import last_mep
from navapp.pipeline import NavState
from navapp.server.scene.calibration_panel import CalibrationPanel
from navapp.server.scene.camera_views import CAMERA_VIEWS
from navapp.server.scene.motor_map import MotorPanel
from navapp.server.scene.notify import guarded, notify
from navapp.server.scene.targets_panel import TargetsPanel
from navapp.server.service.app import NavApp
from navapp.server.service.errors import AppError

GUI_PERIOD_S = 0.2  # the tracking and guidance text at most this often (markdown is big)
TOUCH_CSS = (
    "<style>.mantine-Button-root{min-height:44px;height:auto!important}"
    ".mantine-Input-input{min-height:44px!important}"
    ".mantine-Tabs-tab,[role=tab]{min-height:44px!important}"
    ".mantine-ActionIcon-root,.mantine-CloseButton-root{min-width:44px!important;"
    "min-height:44px!important}</style>"
)


class Panels:
    """The panel's tabs; ``on_view(name, client)`` answers the 3D view buttons."""

    def __init__(self, gui: Any, app: NavApp, on_view: Callable[[str, Any], None]) -> None:
        self.app = app
        self.gui = gui
        self._on_view = on_view
        self._last_gui = 0.0
        g = gui
        g.configure_theme(control_width="large")
        g.add_html(TOUCH_CSS)
        tabs = g.add_tab_group()
        with tabs.add_tab("Guidance"):
            g.add_markdown("[Treatment screen for the tablet: /guide](/guide)")
            self.gui_guidance = g.add_markdown("waiting for tracking")
            pulse = g.add_button("Log pulse (P)", color="orange")
            pulse.on_click(lambda e: self.app.call_soon(self._pulse, e.client))
            self._build_view_buttons()
        with tabs.add_tab("Targets"):
            self.targets = TargetsPanel(g, app)
        with tabs.add_tab("Tracking"):
            self.gui_tracking = g.add_markdown("starting")
        with tabs.add_tab("Registration"):
            self._build_registration()
        with tabs.add_tab("Calibration"):
            self.calibration = CalibrationPanel(g, app)
        with tabs.add_tab("Motor map"):
            self.motor = MotorPanel(g, app)
        self.targets.refresh_targets()
        self.targets.refresh_pending()
        self.refresh_registration()

    def _build_view_buttons(self) -> None:
        """Front, left, right, top and down-the-coil views, for the client that asks."""
        g = self.gui
        with g.add_folder("3D view"):
            for name in CAMERA_VIEWS[1:]:
                label = "Down the coil" if name == "coil" else name.capitalize()
                b = g.add_button(label)
                b.on_click(lambda e, n=name: self.app.call_soon(self._on_view, n, e.client))

    def _build_registration(self) -> None:
        g = self.gui
        self.gui_reg = g.add_markdown("")
        for fid in self.app.anatomy.fiducials_mri:
            b = g.add_button(f"Digitize {fid}")
            b.on_click(lambda e, f=fid: self.app.call_soon(self._reg, "fiducial", f, e.client))
        b = g.add_button("Collect scalp point")
        b.on_click(lambda e: self.app.call_soon(self._reg, "scalp", None, e.client))
        b = g.add_button("Compute")
        b.on_click(lambda e: self.app.call_soon(self._reg, "compute", None, e.client))
        b = g.add_button("Accept", color="green")
        b.on_click(lambda e: self.app.call_soon(self._reg, "accept", None, e.client))
        b = g.add_button("Clear digitized points", color="red")
        b.on_click(lambda e: self.app.call_soon(self._reg, "clear", None, e.client))

    # ---- buttons (app loop) ---------------------------------------------------------------
    def _pulse(self, client: Any) -> None:
        ev = self.app.log_pulse()
        err = ev.errors
        msg = (
            "coil not tracked"
            if ev.stim is None
            else (f"{err.distance_mm:.1f} mm from target" if err else "no active target")
        )
        notify(client, f"Pulse {len(self.app.pulses)} logged", msg)

    def _reg(self, action: str, arg: str | None, client: Any) -> None:
        if action == "compute":  # the ICP runs on a worker: the app's loop never waits
            self.app.spawn(self._compute_registration(client), "registration")
            return
        fn = {
            "fiducial": lambda: self.app.digitize_fiducial(arg),
            "scalp": self.app.collect_scalp_point,
            "accept": self.app.accept_registration,
            "clear": self.app.clear_points,
        }[action]
        guarded(client, fn)

    async def _compute_registration(self, client: Any) -> None:
        try:
            await self.app.compute_registration()
        except AppError as e:
            notify(client, "Not done", str(e), error=True)

    # ---- what the panel shows (app loop) --------------------------------------------------
    def refresh_registration(self) -> None:
        r = self.app.registration
        lines = [f"**Registration**: {r.source}"]
        if r.accepted_rms_mm is not None:
            lines.append(f"scalp fit RMS {r.accepted_rms_mm:.1f} mm")
        got = ", ".join(r.fiducials_head) or "none"
        lines.append(f"fiducials digitized: {got}; scalp points: {len(r.scalp_points_head)}")
        if r.candidate is not None:
            rms = "-" if r.candidate_rms_mm is None else f"{r.candidate_rms_mm:.1f} mm"
            fre = ", ".join(f"{k} {v:.1f}" for k, v in (r.candidate_fre_mm or {}).items())
            lines.append(f"candidate: RMS {rms}; FRE mm: {fre}")
        self.gui_reg.content = "  \n".join(lines)

    def tick(self, st: NavState) -> None:
        """After each scene update: the per-state text, at most every ``GUI_PERIOD_S``."""
        if now_s() - self._last_gui > GUI_PERIOD_S:
            self._last_gui = now_s()
            self._show_state(st)
            if self.app.calibration.intrinsics or self.app.calibration.extrinsics:
                self.calibration.refresh()

    def _show_state(self, st: NavState) -> None:
        rows = ["| camera | state | tags |", "|---|---|---|"]
        for c in st.cameras.values():
            state = c.state if c.error is None else f"⚠ {c.error}"
            rows.append(f"| {c.name} | {state} | {','.join(map(str, c.tags)) or '-'} |")
        rows += ["", "| body | tags | reproj px | σ mm | σ deg |", "|---|---|---|---|---|"]
        for b in st.bodies.values():
            if b.tracked:
                rows.append(
                    f"| {b.name} | {','.join(map(str, b.tags))} | {b.residual_px:.2f} | "
                    f"{b.sigma_mm:.2f} | {b.sigma_deg:.2f} |"
                )
            else:
                rows.append(f"| {b.name} | ⚠ not tracked | | | |")
        lost = [c.name for c in st.cameras.values() if c.state == "no frame"]
        if lost:
            rows.insert(0, f"**⚠ camera without frames: {', '.join(lost)}**\n")
        self.gui_tracking.content = "\n".join(rows)
        g = guidance_markdown(st.guidance)
        mep = last_mep(self.app.pulses)
        if mep is not None and mep["rejected"] is None and mep["amplitude_uv"] is not None:
            g += f"  \nlast MEP **{mep['amplitude_uv']:.0f} µV** (pulse {mep['pulse']})"
        elif mep is not None:
            g += f"  \nlast MEP (pulse {mep['pulse']}): {mep['rejected'] or 'no EMG'}"
        self.gui_guidance.content = g + f"  \npulses logged: {len(self.app.pulses)}"
