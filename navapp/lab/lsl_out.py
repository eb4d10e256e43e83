"""navapp's Lab Streaming Layer outlets, so LabRecorder writes the poses, the stimulation
point and the pulses into one XDF file beside the EEG and EMG.

Three streams (channel layouts in ``POSE_CHANNELS`` and ``STIM_CHANNELS``, also in each
stream's ``desc/channels`` with label, unit and type):

    navapp-poses        MoCap, 14 float32 channels, one sample per tracked frame set:
                        the head in the world (the camera rig's frame) and the coil in the
                        head, each position (mm) and quaternion (w, x, y, z)
    navapp-stimulation  TMS, 12 float32 channels, one sample per tracked frame set: the
                        stimulation point in the head and MRI frames (mm), the errors
                        against the active target (mm, deg), its 1-sigma (mm), on target 0/1
    navapp-pulses       Markers, one string channel: a JSON object per pulse

Untracked values are NaN (on target is then 0). Every sample is stamped with its frame's
capture time (a pulse: its own time), brought onto LSL's clock. Publishing runs on the
app's loop from a latest-value subscription of the tracked states, so it can never hold
up tracking; an outlet that fails is logged in the status and turned off, the others go on.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import socket
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from navapp.geometry import quat_wxyz_from_R, transform_points
from navapp.lab.lsl_in import session_to_lsl_s
from navapp.motormap import point_mri

if TYPE_CHECKING:
    from navapp.pipeline import NavState
    from navapp.server.service.app import NavApp
    from navapp.targeting import StimulationEvent

POSES, STIMULATION, PULSES = "navapp-poses", "navapp-stimulation", "navapp-pulses"

# (label, unit, type, object): MoCap channel types of the XDF meta-data (positions in mm,
# not the metres it prefers: millimetres are what TMS people read).
POSE_CHANNELS: tuple[tuple[str, str, str, str], ...] = tuple(
    (f"{who}_{axis}{suffix}", unit, kind, body)
    for who, body in (("head_world", "head"), ("coil_head", "coil"))
    for axis, suffix, unit, kind in (
        ("x", "_mm", "millimeters", "PositionX"),
        ("y", "_mm", "millimeters", "PositionY"),
        ("z", "_mm", "millimeters", "PositionZ"),
        ("qw", "", "normalized", "OrientationA"),
        ("qx", "", "normalized", "OrientationB"),
        ("qy", "", "normalized", "OrientationC"),
        ("qz", "", "normalized", "OrientationD"),
    )
)
STIM_CHANNELS: tuple[tuple[str, str, str, str], ...] = (
    ("stim_head_x_mm", "millimeters", "Position", "head"),
    ("stim_head_y_mm", "millimeters", "Position", "head"),
    ("stim_head_z_mm", "millimeters", "Position", "head"),
    ("stim_mri_x_mm", "millimeters", "Position", "mri"),
    ("stim_mri_y_mm", "millimeters", "Position", "mri"),
    ("stim_mri_z_mm", "millimeters", "Position", "mri"),
    ("distance_mm", "millimeters", "Error", "target"),
    ("tilt_deg", "degrees", "Error", "target"),
    ("handle_deg", "degrees", "Error", "target"),
    ("gap_mm", "millimeters", "Error", "target"),
    ("sigma_mm", "millimeters", "Uncertainty", "stimulation"),
    ("on_target", "boolean", "State", "target"),
)
NAN7 = [math.nan] * 7


def pose_mm_wxyz(T: np.ndarray | None) -> list[float]:
    """Position (mm) and quaternion (w, x, y, z) of a 4x4 pose; NaN when None."""
    if T is None:
        return list(NAN7)
    return [*(1000.0 * np.asarray(T[:3, 3], float)), *quat_wxyz_from_R(T[:3, :3])]


def pose_sample(st: NavState) -> list[float]:
    """The ``navapp-poses`` sample of a frame (``POSE_CHANNELS``)."""
    return pose_mm_wxyz(st.T_world_head) + pose_mm_wxyz(st.T_head_coil)


def stimulation_sample(st: NavState, T_mri_head: np.ndarray) -> list[float]:
    """The ``navapp-stimulation`` sample of a frame (``STIM_CHANNELS``); ``T_mri_head`` is
    ``inv(st.T_head_mri)`` (``Anatomy.mri_from_head``: cached, not inverted per frame)."""
    nan3 = [math.nan] * 3
    head = mri = nan3
    if st.stim is not None:
        p = np.asarray(st.stim.point_head, float)
        head = list(1000.0 * p)
        mri = list(1000.0 * transform_points(T_mri_head, p))
    e = st.errors
    errors = [math.nan] * 4 if e is None else [e.distance_mm, e.tilt_deg, e.handle_deg, e.gap_mm]
    sigma = math.nan if st.uncertainty is None else st.uncertainty.sigma_mm
    return [*head, *mri, *errors, sigma, 1.0 if st.on_target else 0.0]


def pulse_marker(ev: StimulationEvent, seq: int) -> str:
    """The ``navapp-pulses`` marker of a pulse: JSON, lengths in mm, angles in degrees."""
    e = ev.errors

    def mm(p: np.ndarray | None) -> list[float] | None:
        return None if p is None else [round(1000.0 * float(v), 3) for v in p]

    mri = None if ev.T_head_mri is None else point_mri(ev)
    return json.dumps(
        {
            "seq": seq,
            "source": ev.source,
            "time_s": round(ev.time_s, 6),
            "trigger_time_s": ev.trigger_time_s,
            "label": ev.label,
            "tracked": ev.T_head_coil is not None,
            "target": None if ev.target is None else ev.target.name,
            "on_target": ev.on_target,
            "distance_mm": None if e is None else round(e.distance_mm, 3),
            "tilt_deg": None if e is None else round(e.tilt_deg, 3),
            "stim_point_head_mm": mm(None if ev.stim is None else ev.stim.point_head),
            "stim_point_mri_mm": mm(mri),
        }
    )


def source_id(name: str, session: str) -> str:
    """The stream's unique id: its name, this host and the session (a restarted navapp in
    the same session folder is the same source, which lets LabRecorder pick it up again)."""
    return f"{name}@{socket.gethostname()}/{session}"


def stream_info(
    name: str,
    kind: str,
    channels: Sequence[tuple[str, str, str, str]] | None,
    fmt: str,
    session: str,
):
    """A ``pylsl.StreamInfo`` at an irregular rate (tracking skips frame sets when it falls
    behind), with its channels described; ``channels`` None: one string channel."""
    import pylsl

    count = 1 if channels is None else len(channels)
    info = pylsl.StreamInfo(name, kind, count, pylsl.IRREGULAR_RATE, fmt, source_id(name, session))
    desc = info.desc()
    desc.append_child_value("manufacturer", "navapp")
    if channels is not None:
        chans = desc.append_child("channels")
        for label, unit, ctype, obj in channels:
            ch = chans.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("unit", unit)
            ch.append_child_value("type", ctype)
            ch.append_child_value("object", obj)
    return info


class Outlet:
    """One LSL outlet that turns itself off at its first failure, saying why."""

    def __init__(self, name: str, make: Callable[[], object], report: Callable[[str], None]):
        self.name = name
        self.report = report
        self.samples = 0
        self.error: str | None = None
        self._outlet = None
        try:
            import pylsl

            self._outlet = pylsl.StreamOutlet(make())
        except Exception as e:
            self._fail(e)

    def _fail(self, e: Exception) -> None:
        self.error = f"{self.name}: outlet off ({e!r})"
        self._outlet = None
        self.report(self.error)

    def push(self, sample: list, lsl_time_s: float) -> None:
        if self._outlet is None:
            return
        try:
            self._outlet.push_sample(sample, lsl_time_s)
            self.samples += 1
        except Exception as e:  # this outlet stops; tracking and the other outlets go on
            self._fail(e)

    def status(self) -> dict:
        return {"on": self._outlet is not None, "samples": self.samples, "error": self.error}

    def close(self) -> None:
        self._outlet = None  # liblsl withdraws the stream when the outlet is freed


class LslOutlets:
    """navapp's three outlets, fed from the app's tracked states and pulses (on its loop)."""

    def __init__(self, app: NavApp) -> None:
        self.app = app
        report = app.errors.append
        folder = app.session.folder
        self.session = folder.name if folder is not None else f"pid{os.getpid()}"
        session = self.session
        self.poses = Outlet(
            POSES, lambda: stream_info(POSES, "MoCap", POSE_CHANNELS, "float32", session), report
        )
        self.stimulation = Outlet(
            STIMULATION,
            lambda: stream_info(STIMULATION, "TMS", STIM_CHANNELS, "float32", session),
            report,
        )
        self.pulses = Outlet(
            PULSES, lambda: stream_info(PULSES, "Markers", None, "string", session), report
        )
        self._task: asyncio.Task | None = None

    def start(self) -> None:
        self.app.pulse_listeners.append(self._on_pulse)  # restored pulses are not news
        self._task = self.app.spawn(self._run(), "lsl-out")

    async def _run(self) -> None:
        box = self.app.states.subscribe()
        try:
            while True:
                self.push_state(await box.get())
        finally:
            self.app.states.unsubscribe(box)

    def push_state(self, st: NavState) -> None:
        t = session_to_lsl_s(st.timestamp_s, self.app.clock)
        self.poses.push(pose_sample(st), t)
        self.stimulation.push(
            stimulation_sample(st, self.app.anatomy.mri_from_head(st.T_head_mri)), t
        )

    def _on_pulse(self, index: int, ev: StimulationEvent) -> None:
        t = session_to_lsl_s(ev.time_s, self.app.clock)
        self.pulses.push([pulse_marker(ev, index + 1)], t)

    def status(self) -> dict:
        return {o.name: o.status() for o in (self.poses, self.stimulation, self.pulses)}

    def close(self) -> None:
        if self._on_pulse in self.app.pulse_listeners:
            self.app.pulse_listeners.remove(self._on_pulse)
        if self._task is not None:
            self._task.cancel()
        for o in (self.poses, self.stimulation, self.pulses):
            o.close()
