"""The guidance view model: what every screen says about the coil and the target.

One pure function, ``guidance_view``, turns one frame's navigation quantities and the
on-target monitor into the numbers, state and reason the guide page, the viser panel,
the index pill, ``/side`` and ``/camera`` show, so they can never disagree (they all read
the same ``GuidanceView`` of the same frame). ``LostClock`` remembers since when the coil
or head has been missing, for "coil not seen by any camera for 1.2 s".

Bullseye frame: looking down the target axis into the head, the planned handle direction
points up the screen and ``axis x handle`` to the right (so a positive twist turns the
handle clockwise on the screen). ``stim_xy_mm`` is the stimulation point's offset from the
target point in that plane; ``tilt_xy_deg`` is where the coil axis leans, in degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from navapp.motormap import last_mep, threshold_count
from navapp.targeting import (
    GuidanceErrors,
    OnTargetMonitor,
    OnTargetThresholds,
    StimulationEvent,
    StimulationPoint,
    Target,
)

GuideState = Literal["on", "off", "not-tracked"]
FRESH_S = 0.2  # a number older than this is never shown as current (the pages grey it)


@dataclass(frozen=True)
class Lost:
    """What is missing ("coil", "head", "head and coil", "frames") and since when."""

    what: str
    since_s: float  # session clock
    for_s: float

    @property
    def reason(self) -> str:
        if self.what == "frames":
            text = "no camera delivers frames"
        else:
            text = f"{self.what} not seen by any camera"
        return f"{text} for {self.for_s:.1f} s"


class LostClock:
    """Since when the same thing has been missing; forgets as soon as all is tracked."""

    def __init__(self) -> None:
        self._what: str | None = None
        self._since = 0.0

    def update(self, what: str | None, time_s: float) -> Lost | None:
        if what is None:
            self._what = None
            return None
        if what != self._what:
            self._what, self._since = what, time_s
        return Lost(what, self._since, time_s - self._since)


def missing(head: bool, coil: bool, any_frames: bool) -> str | None:
    """Which of the tracked things is missing this frame, in the words of ``Lost``."""
    if not any_frames:
        return "frames"
    if not head and not coil:
        return "head and coil"
    if not head:
        return "head"
    if not coil:
        return "coil"
    return None


def thresholds_json(th: OnTargetThresholds) -> dict:
    """The limits in force, as [enter, leave] pairs (the gap as [low, high] ranges)."""
    return {
        "distance_mm": list(th.distance_mm),
        "tilt_deg": list(th.tilt_deg),
        "handle_deg": list(th.handle_deg),
        "gap_on_mm": list(th.gap_on_mm),
        "gap_off_mm": list(th.gap_off_mm),
        "dwell_on_s": th.dwell_on_s,
        "dwell_off_s": th.dwell_off_s,
    }


def bullseye_xy(
    target: Target,
    T_head_coil: np.ndarray,
    stim: StimulationPoint,
    T_head_mri: np.ndarray | None,
) -> tuple[list[float], list[float]]:
    """(stimulation point offset [right, up] mm, coil axis lean [right, up] deg) in the
    bullseye frame of the module docstring."""
    t = target.in_head(T_head_mri)
    up = t.handle_head - (t.handle_head @ t.axis_head) * t.axis_head
    up = up / np.linalg.norm(up)
    right = np.cross(t.axis_head, up)
    d = (stim.point_head - t.point_head) * 1e3
    z = np.asarray(T_head_coil, float)[:3, 2]
    z = z / np.linalg.norm(z)
    lean = np.array([z @ right, z @ up])
    n = float(np.linalg.norm(lean))
    tilt = math.degrees(math.atan2(n, float(z @ t.axis_head)))
    tilt_xy = [0.0, 0.0] if n < 1e-12 else (lean / n * tilt).tolist()
    return [float(d @ right), float(d @ up)], tilt_xy


@dataclass(frozen=True)
class GuidanceView:
    """One frame's guidance as every screen shows it (``to_json`` is the push channel's
    ``state`` message body, docs/live.md)."""

    frame: int
    timestamp_s: float  # capture, session clock
    time_unix: float  # capture, wall clock of the server
    tracked_unix: float  # state ready, wall clock of the server
    state: GuideState
    reasons: tuple[str, ...]
    entering: bool
    dwell: float | None  # 0-1 while entering
    target_id: str | None
    target_name: str | None
    errors: GuidanceErrors | None
    sigma_mm: float | None
    stim_xy_mm: list[float] | None
    tilt_xy_deg: list[float] | None
    thresholds: dict
    lost: Lost | None
    cameras: dict[str, str]
    bodies: dict[str, bool]

    @property
    def reason(self) -> str:
        return "; ".join(self.reasons)

    def to_json(self) -> dict:
        e = self.errors
        return {
            "frame": self.frame,
            "timestamp_s": self.timestamp_s,
            "time_unix": self.time_unix,
            "tracked_unix": self.tracked_unix,
            "state": self.state,
            "reason": self.reason,
            "reasons": list(self.reasons),
            "entering": self.entering,
            "dwell": self.dwell,
            "target": None
            if self.target_id is None
            else {"id": self.target_id, "name": self.target_name},
            "distance_mm": None if e is None else e.distance_mm,
            "tilt_deg": None if e is None else e.tilt_deg,
            "handle_deg": None if e is None else e.handle_deg,
            "gap_mm": None if e is None else e.gap_mm,
            "hit": None if e is None else e.hit,
            "sigma_mm": self.sigma_mm,
            "stim_xy_mm": self.stim_xy_mm,
            "tilt_xy_deg": self.tilt_xy_deg,
            "thresholds": self.thresholds,
            "lost": None
            if self.lost is None
            else {"what": self.lost.what, "since_s": self.lost.since_s, "for_s": self.lost.for_s},
            "cameras": self.cameras,
            "bodies": self.bodies,
        }


def guidance_view(
    *,
    frame: int,
    timestamp_s: float,
    time_unix: float,
    tracked_unix: float,
    target: Target | None,
    target_id: str | None,
    errors: GuidanceErrors | None,
    monitor: OnTargetMonitor,
    lost: Lost | None,
    T_head_coil: np.ndarray | None = None,
    stim: StimulationPoint | None = None,
    T_head_mri: np.ndarray | None = None,
    sigma_mm: float | None = None,
    cameras: dict[str, str] | None = None,
    bodies: dict[str, bool] | None = None,
) -> GuidanceView:
    """The view of one frame, after ``monitor.update`` has seen that frame's errors."""
    th = monitor.thresholds  # read each frame: the thresholds may change per target
    xy = tilt = None
    if target is None:
        state: GuideState = "off"
        reasons: list[str] = ["no active target: choose one in the Targets panel"]
    elif errors is None:
        state = "not-tracked"
        reasons = [lost.reason if lost is not None else "no stimulation point"]
    else:
        state = "on" if monitor.on else "off"
        reasons = monitor.explain(errors)
        if T_head_coil is not None and stim is not None:
            xy, tilt = bullseye_xy(target, T_head_coil, stim, T_head_mri)
    entering = state == "off" and monitor.entering
    dwell = monitor.dwell_progress(timestamp_s) if entering else None
    if state == "off" and not reasons:  # within the enter limits: the dwell is the reason
        reasons = [f"hold still: {th.dwell_on_s * (1 - (dwell or 0)):.1f} s to go"]
    return GuidanceView(
        frame,
        timestamp_s,
        time_unix,
        tracked_unix,
        state,
        tuple(reasons),
        entering,
        dwell,
        target_id,
        None if target is None else target.name,
        errors,
        sigma_mm,
        xy,
        tilt,
        thresholds_json(th),
        lost,
        cameras or {},
        bodies or {},
    )


def guidance_markdown(v: GuidanceView) -> str:
    """The viser panel's guidance text: the same words and numbers as the guide page."""
    if v.target_id is None:
        return f"{v.reason}  \n(frame {v.frame})"
    name = f"**{v.target_name}**"
    if v.state == "not-tracked":
        return f"{name} ⚠ NOT TRACKED  \n{v.reason}  \n(frame {v.frame})"
    e = v.errors
    assert e is not None
    light = "🟢 **ON TARGET**" if v.state == "on" else "🔴 off target"
    sigma = "" if v.sigma_mm is None else f" (±{v.sigma_mm:.1f} mm)"
    why = f"  \n{v.reason}" if v.reason else ""
    if v.dwell is not None:
        why += f"  \nentering: {round(100 * v.dwell)} %"
    return (
        f"{name} {light}{why}  \ndistance {e.distance_mm:.1f} mm{sigma}  \n"
        f"tilt {e.tilt_deg:.1f}°  \ntwist {e.handle_deg:+.1f}°  \n"
        f"gap {e.gap_mm:+.1f} mm  \n(frame {v.frame})"
    )


def pulse_summary(pulses: list[StimulationEvent], intensity_pct_mso: float | None = None) -> dict:
    """The pulse count and the last pulse's errors, as the guide shows them; with EMG or
    an intensity, the last MEP and the Rossini count at that intensity (``motor``)."""
    motor = None
    mep = last_mep(pulses)
    if mep is not None or intensity_pct_mso is not None:
        count = threshold_count(pulses, intensity_pct_mso).to_json()
        motor = {"last_mep": mep, "threshold": count, "intensity_pct_mso": intensity_pct_mso}
    if not pulses:
        return {"count": 0, "last": None, "motor": motor}
    ev = pulses[-1]
    e = ev.errors
    last = {
        "time_s": ev.time_s,
        "time_unix": ev.time_unix,
        "label": ev.label,
        "on_target": ev.on_target,
        "target": None if ev.target is None else ev.target.name,
        "distance_mm": None if e is None else e.distance_mm,
        "tilt_deg": None if e is None else e.tilt_deg,
        "handle_deg": None if e is None else e.handle_deg,
        "gap_mm": None if e is None else e.gap_mm,
    }
    return {"count": len(pulses), "last": last, "motor": motor}
