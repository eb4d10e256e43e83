"""The Calibration tab: the lens (intrinsics) capture with its coverage view, and the
camera-pose (extrinsics) check, as steps of the running app (``service/calibrate.py``)."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np

from navapp.calibration.boards import DEFAULT_BOARD, BoardError, BoardSpec
from navapp.server.scene.notify import notify
from navapp.server.service.app import NavApp
from navapp.server.service.errors import AppError


class CalibrationPanel:
    """The Calibration tab's controls, built into the tab open at construction."""

    def __init__(self, gui: Any, app: NavApp) -> None:
        self.app = app
        g = gui
        g.add_markdown(
            "**Lens (intrinsics)**: hold a printed board (`navapp print-board`) before one "
            "camera, at many positions and tilts, until the green cells cover the image."
        )
        self.gui_cal = {
            "camera": g.add_dropdown("Camera", options=tuple(self.app.rig.camera_names)),
            "board": g.add_dropdown("Board", options=("chessboard", "charuco")),
            "cols": g.add_number("Columns", DEFAULT_BOARD.cols, min=2, max=60, step=1),
            "rows": g.add_number("Rows", DEFAULT_BOARD.rows, min=2, max=60, step=1),
            "square_mm": g.add_number(
                "Square (mm)", DEFAULT_BOARD.square_m * 1e3, min=1.0, max=500.0, step=0.1
            ),
            "marker_mm": g.add_number("Marker (mm, ChArUco)", 18.0, min=1.0, max=500.0, step=0.1),
        }
        for label, action, color in (
            ("Start capture", "intrinsics/start", None),
            ("Calibrate", "intrinsics/calibrate", None),
            ("Apply lens calibration", "intrinsics/apply", "green"),
            ("Cancel capture", "intrinsics/cancel", None),
        ):
            b = g.add_button(label, color=color)
            b.on_click(lambda e, a=action: self.app.call_soon(self.press, a, e.client))
        self.gui_cal_preview = g.add_image(
            np.zeros((54, 96, 3), np.uint8), label="Coverage", format="jpeg", visible=False
        )
        self.gui_cal_intr = g.add_markdown("")
        g.add_markdown(
            "**Camera poses (extrinsics)**: move the head and coil in view of every camera; "
            "the check says which camera moved and re-estimates it, the others keep theirs."
        )
        for label, action, color in (
            ("Check camera poses", "extrinsics/start", None),
            ("Apply re-estimated poses", "extrinsics/apply", "green"),
        ):
            b = g.add_button(label, color=color)
            b.on_click(lambda e, a=action: self.app.call_soon(self.press, a, e.client))
        self.gui_cal_ext = g.add_markdown("")

    def press(self, action: str, client: Any) -> None:
        """A calibration button (app loop; headless with ``client=None``): the slow steps
        run as tasks of the app."""
        steps = self.app.calibration
        v = {k: h.value for k, h in self.gui_cal.items()}

        async def run() -> None:
            try:
                if action == "intrinsics/start":
                    spec = BoardSpec(
                        str(v["board"]), int(v["cols"]), int(v["rows"]),
                        float(v["square_mm"]) / 1e3,
                        float(v["marker_mm"]) / 1e3 if v["board"] == "charuco" else None,
                    )  # fmt: skip
                    await steps.begin_intrinsics(str(v["camera"]), spec)
                elif action == "intrinsics/calibrate":
                    st = await steps.calibrate_intrinsics()
                    notify(client, "Calibrated", (st.result or [""])[-1])
                elif action == "intrinsics/apply":
                    got = await steps.apply_intrinsics()
                    notify(client, "Applied", f"{got['applied']}: saved {got['file']}")
                elif action == "intrinsics/cancel":
                    steps.cancel_intrinsics()
                elif action == "extrinsics/start":
                    steps.start_extrinsics()
                    self.app.spawn(self._check_when_collected(client), "camera check")
                elif action == "extrinsics/apply":
                    got = await steps.apply_extrinsics()
                    notify(client, "Applied", f"re-estimated: {', '.join(got['applied'])}")
            except (AppError, BoardError) as e:
                notify(client, "Not done", str(e), error=True)

        self.app.spawn(run(), f"calibration {action}")

    async def _check_when_collected(self, client: Any) -> None:
        step = self.app.calibration.extrinsics
        while step is not None and step.collecting:
            await asyncio.sleep(0.2)
            if self.app.calibration.extrinsics is not step:
                return  # cancelled or restarted
        try:
            got = await self.app.calibration.check_extrinsics()
        except AppError as e:
            notify(client, "Camera check failed", str(e), error=True)
            return
        moved = got["check"]["moved"]
        notify(
            client,
            "Camera check",
            f"moved: {', '.join(moved)}" if moved else "no camera has moved",
            error=bool(moved),
        )

    def refresh(self) -> None:
        """The steps' progress, results and the coverage view (app loop)."""
        cal = self.app.calibration
        intr, ext = cal.intrinsics, cal.extrinsics
        if intr is None:
            self.gui_cal_preview.visible = False
            self.gui_cal_intr.content = "  \n".join(f"applied: {a}" for a in cal.applied)
        else:
            st = intr.status()
            lines = [
                f"{st.camera}: {st.board}",
                f"{st.frames_seen} frames searched, board in {st.frames_with_board}, "
                f"{st.views_kept} views kept, coverage {100 * st.coverage:.0f} %",
            ]
            lines += st.result or []
            if st.error:
                lines.append(f"⚠ {st.error}")
            self.gui_cal_intr.content = "  \n".join(lines)
            rgb = intr.preview()
            if rgb is not None:
                self.gui_cal_preview.image = rgb
                self.gui_cal_preview.visible = True
        if ext is None:
            self.gui_cal_ext.content = ""
        else:
            j = ext.to_json()
            lines = [f"frames collected: {j['frames']} of {j['frames_wanted']}"]
            if j["check"] is not None:
                lines += j["check"]["lines"]
                moved = j["check"]["moved"]
                lines.append(f"**moved: {', '.join(moved)}**" if moved else "no camera moved")
            if j["error"]:
                lines.append(f"⚠ {j['error']}")
            self.gui_cal_ext.content = "  \n".join(lines)
