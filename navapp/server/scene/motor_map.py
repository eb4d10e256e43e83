"""The motor map in the 3D view: each pulse's stimulation point on the cortex coloured by
its MEP, the hotspot and the centre of gravity; and the panel's "Motor map" tab (colour
bar, last MEP, the Rossini count, the intensity to log pulses with).

The map is ``NavApp.motor_map`` (``navapp/motormap.py``), drawn in the head frame by the
current registration and rebuilt when a pulse, an MEP, the intensity or the registration
changes (a few hundred points: well under a millisecond on the loop).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import viser

from navapp.geometry import transform_points
from navapp.motor import RESPONSE_UV
from navapp.motormap import PulseMotorMap
from navapp.server.scene.notify import guarded
from navapp.server.service.app import NavApp

# Viridis at five stops (perceptually even, colour-blind safe); below 50 uV: grey.
RAMP = np.array([(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)])
NO_RESPONSE = (150, 150, 150)
HOTSPOT = (255, 40, 160)
COG = (255, 255, 255)
LIFT_M = 0.0035  # outside the cortex: neither the mesh nor a target's 3 mm sphere hides them


def scale_max_uv(amplitudes_uv: np.ndarray) -> float:
    """The colour bar's top: the largest MEP rounded up to 500 uV steps (at least 500)."""
    top = float(np.max(amplitudes_uv)) if len(amplitudes_uv) else 0.0
    return max(500.0, 500.0 * np.ceil(top / 500.0))


def colours(amplitudes_uv: np.ndarray, top_uv: float) -> np.ndarray:
    """(N, 3) uint8: viridis from 50 uV to ``top_uv``, grey below 50 uV."""
    a = np.asarray(amplitudes_uv, float)
    f = np.clip((a - RESPONSE_UV) / (top_uv - RESPONSE_UV), 0.0, 1.0) * (len(RAMP) - 1)
    i = np.minimum(f.astype(int), len(RAMP) - 2)
    w = (f - i)[:, None]
    out = (1 - w) * RAMP[i] + w * RAMP[i + 1]
    out[a < RESPONSE_UV] = NO_RESPONSE
    return np.round(out).astype(np.uint8).reshape(-1, 3)


def legend_html(top_uv: float) -> str:
    """The colour bar with its scale, the grey of no response and the two marks."""
    stops = ", ".join(f"rgb{tuple(int(c) for c in rgb)}" for rgb in RAMP)
    grey = f"rgb{NO_RESPONSE}"
    return (
        '<div style="font-size:15px;line-height:1.35">'
        "<b>MEP peak-to-peak (µV)</b>"
        f'<div style="height:20px;margin:4px 0;border-radius:4px;'
        f'background:linear-gradient(to right, {stops})"></div>'
        '<div style="display:flex;justify-content:space-between">'
        f"<span>50</span><span>{(top_uv + 50) / 2:.0f}</span><span>{top_uv:.0f}</span></div>"
        f'<div><span style="color:{grey}">●</span> under 50 µV (no response) · '
        f'<span style="color:rgb{HOTSPOT}">●</span> hotspot · '
        f'<span style="color:rgb{COG}">●</span> CoG</div></div>'
    )


def mep_markdown(view: PulseMotorMap) -> str:
    """The last MEP and the threshold count, as the panel's text."""
    e, t = view.last, view.threshold
    if e is None:
        last = "**Last MEP**: none yet"
    elif e["rejected"] is not None:
        last = f"**Last MEP** (pulse {e['pulse']}): rejected, {e['rejected']}"
    elif e["amplitude_uv"] is None:
        last = f"**Last MEP** (pulse {e['pulse']}): no EMG"
    else:
        lat = "no onset" if e["latency_ms"] is None else f"{e['latency_ms']:.1f} ms"
        last = f"**Last MEP** (pulse {e['pulse']}): **{e['amplitude_uv']:.0f} µV**, {lat}"
    at = "no intensity set" if t.intensity_pct_mso is None else f"{t.intensity_pct_mso:g} % MSO"
    verdict = " ✓ threshold met" if t.meets else ""
    m = view.map
    spots = f"{len(m.points)} pulses on the map"
    if m.hotspot_uv is not None:
        spots += f"; hotspot {m.hotspot_uv:.0f} µV (median near it)"
    if m.cog is not None:
        spots += f"; CoG from {m.responses} responses"
    return (
        f"{last}  \n**Rossini** at {at}: {t.responses} of the last {t.trials} "
        f"pulses ≥ 50 µV (5 of 10 needed){verdict}  \n{spots}"
    )


class MotorMapNodes:
    """The map's nodes under ``/head/motor`` (head frame)."""

    def __init__(self, server: viser.ViserServer, app: NavApp) -> None:
        self.server = server
        self.app = app
        self.h: dict[str, Any] = {}
        self.top_uv = 500.0

    def rebuild(self, view: PulseMotorMap) -> None:
        for h in reversed(self.h.values()):  # labels before their parents
            h.remove()
        self.h = {}
        m = view.map
        if not len(m.points):
            return
        s = self.server.scene
        T = self.app.navigator.T_head_mri
        centre = self.app.anatomy.cortex.vertices.mean(axis=0)

        def lifted(p_mri: np.ndarray) -> np.ndarray:
            out = p_mri - centre
            out = p_mri + LIFT_M * out / np.linalg.norm(out, axis=-1, keepdims=True)
            return transform_points(T, out)

        self.top_uv = scale_max_uv(m.amplitudes_uv)
        self.h["/head/motor/points"] = s.add_point_cloud(
            "/head/motor/points",
            lifted(m.points).astype(np.float32),
            colours(m.amplitudes_uv, self.top_uv),
            point_size=0.005,
            point_shape="circle",
            point_shading="flat",
        )
        for name, p, colour in (("hotspot", m.hotspot, HOTSPOT), ("cog", m.cog, COG)):
            if p is None:
                continue
            node = f"/head/motor/{name}"
            self.h[node] = s.add_icosphere(node, radius=0.0032, color=colour, position=lifted(p))
            up = name == "hotspot"  # the two are often close: one label above, one below
            self.h[node + "/label"] = s.add_label(
                node + "/label",
                "hotspot" if up else "CoG",
                position=(0.0, 0.0, 0.006 if up else -0.006),
                anchor="bottom-center" if up else "top-center",
                font_screen_scale=1.3,
            )


class MotorPanel:
    """The "Motor map" tab: colour bar, last MEP and threshold count, intensity input."""

    def __init__(self, gui: Any, app: NavApp) -> None:
        self.app = app
        self.legend = gui.add_html(legend_html(500.0))
        self.text = gui.add_markdown("**Last MEP**: none yet")
        pct = app.intensity_pct_mso
        self.intensity = gui.add_number(
            "Intensity % MSO", initial_value=0 if pct is None else pct, min=0, max=100, step=1
        )
        self.intensity.on_update(lambda e: app.call_soon(self._typed, e.client))

    def _typed(self, client: Any) -> None:
        value = float(self.intensity.value)
        guarded(client, self.app.set_intensity, value if value > 0 else None)

    def refresh(self, view: PulseMotorMap, top_uv: float) -> None:
        self.legend.content = legend_html(top_uv)
        self.text.content = mep_markdown(view)
        pct = self.app.intensity_pct_mso
        if pct is not None and self.intensity.value != pct:
            self.intensity.value = pct  # received, or restored: the input shows it
