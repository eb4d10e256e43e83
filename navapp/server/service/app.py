"""The live app: one asyncio process, its stages and its state.

Stages, each an asyncio task, joined by one-slot latest-value mailboxes (``mailbox.py``):

    capture (source.frames) -> [frames] -> track (worker thread) -> states (broadcast)
        -> scene (viser), views (AR / side-by-side encoders), status, streams (issue 5)

Blocking work (decoding, detection, fusion, ray casts, JPEG encoding, warps) runs in
worker threads; a stage that is busy when a new value arrives takes the newest one next,
so a slow viewer never delays tracking. All app state (targets, registration, pulses)
is changed on the app's loop only; viser's callbacks hand their events over with
``call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import contextlib
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from navapp.anatomy import Anatomy, AnatomyError, RegistrationError, refine_icp, register_fiducials
from navapp.calibration.pivot import digitize_point
from navapp.cameras.live_recording import LiveRecorder
from navapp.clock import SESSION_CLOCK, SessionClock
from navapp.config import CameraModel, Rig, RigError, load_rig, rig_to_dict
from navapp.frames import FrameSet
from navapp.geometry import inv_T
from navapp.memory import release_periodically
from navapp.motor import MepResult
from navapp.motormap import PulseMotorMap, pulse_motor_map
from navapp.pipeline import NavigationPipeline, NavState, mri_ray
from navapp.pose_history import PoseHistory, PoseSample
from navapp.server.service.calibrate import CalibrationSteps
from navapp.server.service.errors import AppError, NotFoundError
from navapp.server.service.latency import LatencyLog, LoopLag, TrackingRate
from navapp.server.service.mailbox import Broadcast, Mailbox
from navapp.session import (
    AcceptedRegistration,
    PendingTarget,
    PoseTarget,
    Session,
    SessionError,
    TargetImportError,
    mri_space_label,
    read_target_file,
)
from navapp.targeting import (
    FAR_M,
    MAX_NAME_CHARS,
    MAX_PULSE_LABEL_CHARS,
    MAX_TARGET_OFFSET_MM,
    OnTargetThresholds,
    StimulationEvent,
    Target,
    ThresholdsError,
    cortex_offset_problem,
    default_target_name,
    stimulation_event,
    target_from_axis,
    target_from_cortex_point,
    target_from_label,
    text_problem,
)

MAX_LABEL_CHARS = 16  # EEG positions: "C3", "FCC3h"
MAX_IMPORT_TARGETS = 500
MAX_NUDGE_MM = 20.0  # a pending target is adjusted in small steps; farther: click again
# A device's trigger waits this long (s) for the frame after it to be tracked, so its pose
# can be interpolated; then it is logged with what the history holds (no pose if none).
TRIGGER_WAIT_S = 1.0
MAX_INTENSITY_PCT_MSO = 100.0


class Source(Protocol):
    """A frame source: the simulated rig, webcams, browser uploads."""

    rig: Rig

    def frames(self) -> Any: ...  # async iterator of FrameSet

    def status(self) -> dict[str, dict]: ...

    def close(self) -> None: ...


@dataclass
class RegistrationFlow:
    """Digitized fiducials and scalp points, and the candidate registration from them."""

    fiducials_head: dict[str, np.ndarray] = field(default_factory=dict)
    scalp_points_head: list[np.ndarray] = field(default_factory=list)
    candidate: np.ndarray | None = None
    candidate_rms_mm: float | None = None
    candidate_fre_mm: dict[str, float] | None = None
    accepted_rms_mm: float | None = None
    source: str = "identity"

    def to_json(self) -> dict:
        return {
            "fiducials_head": {k: v.tolist() for k, v in self.fiducials_head.items()},
            "scalp_points": len(self.scalp_points_head),
            "candidate": None if self.candidate is None else self.candidate.tolist(),
            "candidate_rms_mm": self.candidate_rms_mm,
            "candidate_fre_mm": self.candidate_fre_mm,
            "accepted_rms_mm": self.accepted_rms_mm,
            "source": self.source,
        }


class NavApp:
    """The navigation process: source, tracking, targets, registration, pulses, publishing."""

    def __init__(
        self,
        source: Source,
        anatomy: Anatomy,
        *,
        T_head_mri: np.ndarray | None = None,
        session_dir: str | Path | None = None,
        rig_files: Iterable[str | Path] = (),
        workers: int = 3,
        max_target_offset_mm: float = MAX_TARGET_OFFSET_MM,
        clock: SessionClock = SESSION_CLOCK,
    ) -> None:
        # The one session clock: the source's frame stamps, pulses and the journal's wall
        # time all come from it (a test that passes its own also stamps its frames on it).
        self.clock = clock
        self.source = source
        self.max_target_offset_mm = max_target_offset_mm
        self.rig = source.rig
        self.anatomy = anatomy
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="navapp-work")
        self._track_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="navapp-track")
        # Views (warps, JPEG encoding) have their own workers: they can queue, tracking not.
        self.view_pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="navapp-view")
        # Requests' heavy work (imports, registration solves, exports): never on the loop.
        self.request_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="navapp-req")
        self.loop_lag = LoopLag()
        self.registration = RegistrationFlow(
            source="given" if T_head_mri is not None else "identity"
        )
        self.pulses: list[StimulationEvent] = []
        # The coil's recent poses, so a device's pulse gets the pose at its own time.
        self.pose_history = PoseHistory()
        self._waiting_triggers: list[tuple[float, str, str]] = []  # (time_s, source, label)
        # The stimulator output (% MSO) each pulse is logged with: typed, or received.
        self.intensity_pct_mso: float | None = None
        self.emg: Any = None  # the EMG inlet (navapp/lab/emg.py), when one is connected
        self.on_stop: list[Callable[[], None]] = []  # devices attached by the launcher
        self.frames: Mailbox[FrameSet] = Mailbox()
        self.states: Broadcast[NavState] = Broadcast()
        self.latency = LatencyLog()
        # "targets", "registration", "pulse", "mep", "intensity", ...
        self.listeners: list[Callable[[str], None]] = []
        # Told of each pulse as it is logged, with its index in ``pulses`` (a restored
        # session's pulses are not news): the EMG measurement and the LSL marker outlet.
        self.pulse_listeners: list[Callable[[int, StimulationEvent], None]] = []
        self.loop: asyncio.AbstractEventLoop | None = None
        self.frames_tracked = 0
        self.tracking_rate = TrackingRate()
        self.started_s = clock.now_s()
        self.errors: deque[str] = deque(maxlen=50)
        self.session_dir = Path(session_dir) if session_dir else None
        # The journal of targets, registration and pulses (in memory without a folder).
        self.session = Session(self.session_dir, clock=clock.now_unix)
        if self.session_dir is not None:
            self.rig = self._calibrated_rig() or self.rig
        self.navigator = NavigationPipeline(
            self.rig, anatomy, T_head_mri, executor=self.pool, clock=clock
        )
        if self.session_dir is not None:  # the folder keeps the rig and calibrations used
            warning = self.session.use_rig(rig_to_dict(self.rig), rig_files)
            if warning:  # said once on stderr at start (launch) and in the status errors
                self.session.state.problems.append(f"{self.session.folder}: {warning}")
        self._restore()
        self._tasks: list[asyncio.Task] = []
        self.recorder: LiveRecorder | None = None
        self.last_recording: dict | None = None
        self.devices: Any = None  # the browser cameras (devices.py), set by the front door
        self.lab: Any = None  # trigger inputs and LSL outlets (navapp/lab), set by launch
        self.calibration = CalibrationSteps(self)

    def _calibrated_rig(self) -> Rig | None:
        """The session's own rig when it was last changed by a calibration in the app (a
        restart keeps that calibration), if it still fits the cameras of the source."""
        st = self.session.state.rig
        if st is None or st.get("source") != "calibration":
            return None
        path = self.session.folder / "rig.json"
        try:
            rig = load_rig(path)
        except (RigError, OSError) as e:
            self.session.state.problems.append(f"{path}: calibrated rig not used ({e})")
            return None
        same = [(c.name, c.width, c.height) for c in rig.cameras] == [
            (c.name, c.width, c.height) for c in self.rig.cameras
        ]
        if not same or rig.tag_index().keys() != self.rig.tag_index().keys():
            self.session.state.problems.append(
                f"{path}: calibrated rig not used (its cameras or tags differ from the source's)"
            )
            return None
        return rig

    def _restore(self) -> None:
        """Take up what the session journal holds: a restart continues the session."""
        st = self.session.state
        self.pulses = [p.event for p in st.pulses]
        # The intensity goes on as the last pulse had it (until typed or received again).
        self.intensity_pct_mso = next(
            (ev.intensity_pct_mso for ev in reversed(self.pulses) if ev.intensity_pct_mso), None
        )
        if st.registration is not None:
            r = st.registration
            self.navigator.T_head_mri = np.asarray(r.T_head_mri, float)
            self.registration.accepted_rms_mm = r.rms_mm
            self.registration.source = r.source
        # Points digitized before a crash, accepted or not (unless cleared), are taken up.
        self.registration.fiducials_head = dict(st.fiducials_head)
        self.registration.scalp_points_head = list(st.scalp_points_head)
        self.errors.extend(st.problems)

    # ---- lifecycle ------------------------------------------------------------------
    async def start(self) -> None:
        """Start capture and tracking on the running loop."""
        self.loop = asyncio.get_running_loop()
        self._tasks = [
            asyncio.create_task(self._capture(), name="capture"),
            asyncio.create_task(self._track(), name="track"),
            asyncio.create_task(self.loop_lag.run(), name="loop-lag"),
        ]
        # Freed heap pages back to the OS once a minute (navapp/memory.py says why).
        self._tasks.append(asyncio.create_task(release_periodically(self.view_pool)))

    async def stop(self) -> None:
        if self.recorder is not None:
            self.stop_recording()
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self.source.close()
        self.pool.shutdown(wait=False, cancel_futures=True)
        self._track_pool.shutdown(wait=False, cancel_futures=True)
        self.view_pool.shutdown(wait=False, cancel_futures=True)
        self.request_pool.shutdown(wait=False, cancel_futures=True)
        self.calibration.close()
        for close in self.on_stop:
            with contextlib.suppress(Exception):
                close()
        self.session.close()

    def spawn(self, coro: Any, name: str) -> asyncio.Task:
        """A task of the app that logs its failure instead of ending the process."""
        task = asyncio.get_running_loop().create_task(coro, name=name)
        self._tasks.append(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task) -> None:
        if not task.cancelled() and task.exception() is not None:
            self.errors.append(f"{task.get_name()}: {task.exception()!r}")

    async def _capture(self) -> None:
        while True:
            try:
                async for fs in self.source.frames():
                    self.frames.put(fs)
                    self.calibration.offer(fs)  # never blocks: skips while it is busy
                    if self.recorder is not None:
                        self.recorder.offer(fs)  # never blocks: drops (counted) if it lags
            except asyncio.CancelledError:
                raise
            except Exception as e:  # a source that fails is restarted, never the process
                self.errors.append(f"source: {e!r}")
                await asyncio.sleep(1.0)

    async def _track(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            fs = await self.frames.get()
            target = self.targets.get(self.active_id) if self.active_id else None
            try:
                state = await loop.run_in_executor(
                    self._track_pool, self.navigator.step, fs, target, self.active_id
                )
            except Exception as e:  # one bad frame set must not stop tracking
                self.errors.append(f"tracking frame {fs.index}: {e!r}")
                continue
            self.frames_tracked += 1
            self.tracking_rate.tracked(self.clock.now_s())
            self.latency.add("tracked", state.latency_ms)
            self.remember_pose(
                PoseSample(
                    state.timestamp_s, state.T_head_coil, state.cov_head_coil, state.on_target
                )
            )
            self.states.publish(state)
            if self.devices is not None:  # the handhelds' tag bodies, as the rig saw them
                self.devices.remember(state)
            if self.recorder is not None:
                self.recorder.offer_state(state)  # its poses.jsonl line; never blocks

    # ---- thread hand-off --------------------------------------------------------------
    def call_soon(self, fn: Callable, *args: Any) -> None:
        """Run ``fn`` on the app loop (from viser's threads)."""
        if self.loop is not None and not self.loop.is_closed():
            self.loop.call_soon_threadsafe(fn, *args)

    def changed(self, what: str) -> None:
        """Tell the listeners (scene, GUI) that ``what`` changed."""
        self._changed(what)

    def _changed(self, what: str) -> None:
        for cb in list(self.listeners):
            try:
                cb(what)
            except Exception as e:
                self.errors.append(f"listener {what}: {e!r}")

    # ---- targets ----------------------------------------------------------------------
    @property
    def state(self) -> NavState | None:
        return self.states.latest

    @property
    def targets(self) -> dict[str, Target]:
        """The targets as the journal holds them: one source of truth, so what a restart
        replays is what the app shows."""
        return self.session.state.targets

    @property
    def active_id(self) -> str | None:
        return self.session.state.active_id

    @property
    def pending(self) -> PendingTarget | None:
        """The clicked target awaiting confirmation (never listed, streamed nor active)."""
        return self.session.state.pending

    def _add(self, target: Target, activate: bool = False) -> str:
        """Add a target; it becomes active only when asked (an explicit choice)."""
        tid = f"t{self.session.state.next_id}"
        active = tid if activate else self.active_id
        self.session.target_added(tid, target, active)  # on disk before it is shown
        self._changed("targets")
        return tid

    def add_target_label(self, label: str, name: str | None = None) -> str:
        label = checked_text(str(label).strip(), "label", MAX_LABEL_CHARS)
        name = checked_text(name.strip(), "name") if name else None
        try:
            t = target_from_label(self.anatomy, label, name or None)
        except AnatomyError as e:
            raise AppError(str(e)) from None
        return self._add(t)

    def _cortex_target(self, point_mri: np.ndarray, name: str | None) -> Target:
        """A target at the cortex point nearest ``point_mri`` (metres, MRI frame); refused
        when that is more than ``max_target_offset_mm`` away (mistaken units or frame).
        Without a name: ``target N (near C3)``."""
        p = np.asarray(point_mri, float).reshape(3)
        if not np.all(np.isfinite(p)):
            raise AppError("point_mri: expected 3 finite numbers")
        problem = cortex_offset_problem(self.anatomy, p, self.max_target_offset_mm)
        if problem:
            raise AppError(problem)
        n = checked_text(name.strip(), "name") if name else ""
        t = target_from_cortex_point(self.anatomy, p, n)
        return t if n else t.renamed(self._default_name(t))

    def _default_name(self, t: Target) -> str:
        return default_target_name(self.session.state.next_id, self.near_label(t))

    def near_label(self, t: Target) -> str | None:
        """The 10-10 position nearest the target's scalp entry (where the coil sits)."""
        return self.anatomy.nearest_eeg_label(t.entry_mri)

    def add_target_mri(self, point_mri: np.ndarray, name: str | None = None) -> str:
        return self._add(self._cortex_target(point_mri, name))

    def pick_cortex(self, origin_world: np.ndarray, dir_world: np.ndarray) -> np.ndarray:
        """MRI-frame cortex point under a world ray (a click), or ``AppError``."""
        st = self.state
        o = np.asarray(origin_world, float).reshape(3)
        d = np.asarray(dir_world, float).reshape(3)
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d)) and np.any(d != 0)):
            raise AppError("click ray: origin and direction must be finite, direction non-zero")
        if np.max(np.abs(o)) > FAR_M:
            raise AppError(f"ray_origin: farther than {FAR_M:g} m; coordinates are in metres")
        d = d / np.max(np.abs(d))  # any finite direction, however long, without overflow
        ray = None if st is None else mri_ray(st, o, d)
        if ray is None:
            raise AppError("the head is not tracked: cannot place a target on the brain")
        hit = self.anatomy.cortex_index.cast_one(*ray)
        if hit is None:
            raise AppError("the click missed the brain: no target added")
        return ray[0] + hit[0] * ray[1]

    def add_target_ray(self, origin_world, dir_world, name: str | None = None) -> str:
        return self.add_target_mri(self.pick_cortex(origin_world, dir_world), name)

    # ---- the pending target (a click, awaiting the operator) ------------------------------
    def propose_target_mri(self, point_mri: np.ndarray) -> PendingTarget:
        """Make (or replace) the pending target at a cortex point; nothing else changes."""
        t = self._cortex_target(point_mri, None)
        pending = PendingTarget(t, self.near_label(t))
        self.session.target_pending(pending)
        self._changed("pending")
        return pending

    def propose_target_ray(self, origin_world, dir_world) -> PendingTarget:
        """A click on the brain: the pending target under the ray."""
        return self.propose_target_mri(self.pick_cortex(origin_world, dir_world))

    def _pending_or_error(self) -> PendingTarget:
        if self.pending is None:
            raise AppError("pending: there is no pending target (click on the brain first)")
        return self.pending

    def nudge_pending(self, nudge_mri_m: np.ndarray) -> PendingTarget:
        """Move the pending target by a small step (MRI frame), back onto the cortex."""
        step = np.asarray(nudge_mri_m, float).reshape(3)
        if float(np.linalg.norm(step)) * 1e3 > MAX_NUDGE_MM:
            raise AppError(f"nudge_mm: at most {MAX_NUDGE_MM:g} mm; click again to move farther")
        return self.propose_target_mri(self._pending_or_error().target.point_mri + step)

    def confirm_pending(self, name: str | None = None) -> str:
        """The pending target becomes a target (not the active one: that is chosen)."""
        p = self._pending_or_error()
        n = checked_text(name.strip(), "name") if name else ""
        t = p.target.renamed(n or default_target_name(self.session.state.next_id, p.near))
        tid = f"t{self.session.state.next_id}"
        self.session.target_confirmed(tid, t, self.active_id)
        self._changed("pending")
        self._changed("targets")
        return tid

    def cancel_pending(self) -> None:
        self._pending_or_error()
        self.session.pending_cancelled()
        self._changed("pending")

    def pending_json(self) -> dict | None:
        p = self.pending
        if p is None:
            return None
        th = p.target.in_head(self.navigator.T_head_mri)
        return {"near": p.near, "point_head": th.point_head.tolist(), **p.target.to_json()}

    # ---- changes to targets ---------------------------------------------------------------
    def get_target(self, tid: str) -> Target:
        if tid not in self.targets:
            raise NotFoundError(
                f"unknown target id {tid!r:.40} (known: {', '.join(self.targets) or 'none'})"
            )
        return self.targets[tid]

    def rename_target(self, tid: str, name: str) -> None:
        self.get_target(tid)
        name = checked_text(str(name).strip(), "name")
        if not name:
            raise AppError("name: a target name cannot be empty")
        self.session.target_renamed(tid, name)
        self._changed("targets")

    def set_thresholds(self, tid: str, patch: dict | None) -> Target:
        """A target's own on-target limits: ``patch`` changes the given fields of what it
        uses now (its own, else the defaults); None goes back to the defaults."""
        t = self.get_target(tid)
        th = None
        if patch is not None:
            try:
                th = OnTargetThresholds.from_json(patch, self.thresholds_for(t))
            except ThresholdsError as e:
                raise AppError(str(e)) from None
        self.session.target_thresholds(tid, th)
        self._changed("targets")
        return self.targets[tid]

    def thresholds_for(self, target: Target | None) -> OnTargetThresholds:
        """The limits guidance uses for ``target``: its own, else the navigator's."""
        return self.navigator.thresholds_for(target)

    def delete_target(self, tid: str) -> None:
        """Delete a target; deleting the active one leaves none active (never another
        target chosen for the operator)."""
        self.get_target(tid)
        active = None if self.active_id == tid else self.active_id
        self.session.target_deleted(tid, active)
        self._changed("targets")

    def set_active(self, tid: str | None) -> None:
        if tid is not None:
            self.get_target(tid)
        self.session.target_activated(tid)
        self._changed("targets")

    def undo(self) -> dict:
        """Undo the last rename, delete or thresholds edit (journalled, replayed alike). A
        target restored from deletion is active again only if it was and none is now."""
        stack = self.session.state.undo_stack
        if not stack:
            raise AppError("undo: nothing to undo")
        u = stack[-1]
        active = self.active_id
        if u.kind == "target_deleted" and active is None and u.restore.get("active") == u.tid:
            active = u.tid
        try:
            self.session.undo(active)
        except SessionError as e:
            raise AppError(f"undo: {e}") from None
        self._changed("targets")
        return {"undone": u.kind, "id": u.tid, **self.targets_json()}

    def undo_json(self) -> dict | None:
        """What ``undo`` would revert now, or None."""
        stack = self.session.state.undo_stack
        return None if not stack else {"kind": stack[-1].kind, "id": stack[-1].tid}

    def targets_json(self) -> dict:
        return {
            "active": self.active_id,
            "targets": [{"id": k, **t.to_json()} for k, t in self.targets.items()],
            "pending": self.pending_json(),
            "default_thresholds": self.navigator.default_thresholds.to_json(),
            "undo": self.undo_json(),
        }

    @property
    def mri_space(self) -> str:
        """The exports' label of the brain's MRI frame (``MNI305``: the template)."""
        return mri_space_label(self.anatomy.mri_space)

    async def import_target_file(self, text: str, where: str = "targets.csv") -> list[str]:
        """Add the targets of a file (navapp or MNI CSV, Brainsight text, Localite XML,
        ``session.read_target_file``); none if any is bad. Parsing and placing run on a
        worker: a file of hundreds of rows takes a while."""
        loop = asyncio.get_running_loop()
        targets = await loop.run_in_executor(self.request_pool, self.parse_target_file, text, where)
        return [self._add(t, activate=False) for t in targets]

    def parse_target_file(self, text: str, where: str = "targets.csv") -> list[Target]:
        """The targets of a file, each point checked against the cortex (any thread)."""

        def complete(name: str, point_mri: np.ndarray) -> Target:
            try:
                return target_from_cortex_point(self.anatomy, point_mri, name, source="import")
            except AnatomyError as e:
                raise ValueError(str(e)) from None

        def place(p: PoseTarget) -> Target:
            return target_from_axis(self.anatomy, p.origin, p.axis, p.handle, p.name)

        def check(point_mri: np.ndarray) -> str | None:
            return cortex_offset_problem(
                self.anatomy, point_mri, self.max_target_offset_mm, unit_m=1e-3
            )

        try:
            return read_target_file(
                text, where, complete, place, check, self.mri_space, MAX_IMPORT_TARGETS
            )
        except TargetImportError as e:
            raise AppError(str(e)) from None

    # ---- pulses -------------------------------------------------------------------------
    def log_pulse(
        self, label: str = "", *, source: str = "manual", time_s: float | None = None
    ) -> StimulationEvent:
        """Record a pulse; fsync'd to the journal before returning. Without ``time_s`` (a
        key or button): now, with this frame's poses. With ``time_s`` (a device's trigger,
        session clock): the coil pose interpolated at that time from the recent frames,
        none if the coil was not tracked then or the time is outside the history."""
        label = checked_text(label, "label", MAX_PULSE_LABEL_CHARS)
        target = self.targets.get(self.active_id) if self.active_id else None
        if time_s is None:
            st = self.state
            t_s = self.clock.now_s()
            T, cov = (None, None) if st is None else (st.T_head_coil, st.cov_head_coil)
            on = None if st is None else st.on_target
        else:
            t_s = float(time_s)
            at = self.pose_history.at(t_s)
            T, cov, on = (
                (None, None, None)
                if at is None
                else (at.T_head_coil, at.cov_head_coil, at.on_target)
            )
        try:
            ev = stimulation_event(
                t_s,
                self.anatomy,
                T,
                self.navigator.T_head_mri,
                target,
                cov,
                on_target=on,
                label=label,
                time_unix=self.clock.unix(t_s),
                source=source,
                trigger_time_s=time_s,
                intensity_pct_mso=self.intensity_pct_mso,
            )
        except ValueError as e:
            raise AppError(str(e)) from None
        self.session.pulse(ev)
        self.pulses.append(ev)
        for cb in list(self.pulse_listeners):
            try:
                cb(len(self.pulses) - 1, ev)
            except Exception as e:
                self.errors.append(f"pulse listener: {e!r}")
        self._changed("pulse")
        return ev

    def remember_pose(self, sample: PoseSample) -> None:
        """Keep a tracked frame's coil pose (on the loop), and log the device pulses that
        were waiting for a frame at or after their time."""
        self.pose_history.add(sample)
        self._log_waiting_triggers(sample.time_s)

    def trigger_pulse(self, time_s: float, source: str, label: str = "") -> None:
        """A device's pulse at ``time_s`` (session clock; call on the loop): logged once the
        frame after it is tracked, or after ``TRIGGER_WAIT_S`` without one."""
        latest = self.pose_history.latest_s
        if latest is not None and latest >= time_s:
            self._log_trigger(time_s, source, label)
            return
        self._waiting_triggers.append((time_s, source, label))
        if self.loop is not None:
            self.loop.call_later(TRIGGER_WAIT_S, self._log_waiting_triggers, time_s)

    def _log_waiting_triggers(self, up_to_s: float) -> None:
        """Log the waiting triggers at or before ``up_to_s``, in order."""
        due = [w for w in self._waiting_triggers if w[0] <= up_to_s]
        if not due:
            return
        self._waiting_triggers = [w for w in self._waiting_triggers if w[0] > up_to_s]
        for time_s, source, label in due:
            self._log_trigger(time_s, source, label)

    def _log_trigger(self, time_s: float, source: str, label: str) -> None:
        try:
            self.log_pulse(label[:MAX_PULSE_LABEL_CHARS], source=source, time_s=time_s)
        except Exception as e:  # a device's pulse never ends the loop's callback silently
            self.errors.append(f"{source} pulse at {time_s:.3f} s not logged: {e!r}")

    def record_mep(self, index: int, mep: MepResult) -> StimulationEvent:
        """Add the MEP measured after pulse ``index`` (0-based, in ``pulses``); journalled
        as its own record before the pulse shows it."""
        if not 0 <= index < len(self.pulses):
            raise NotFoundError(f"pulse: no pulse {index + 1} (there are {len(self.pulses)})")
        rec = self.session.mep(self.session.state.pulses[index].seq, mep)
        self.pulses[index] = rec.event
        self._changed("mep")
        return rec.event

    def set_intensity(self, pct_mso: float | None) -> None:
        """The stimulator output the next pulses are logged with (None: unknown)."""
        if pct_mso is not None:
            if isinstance(pct_mso, bool) or not isinstance(pct_mso, int | float):
                raise AppError(f"intensity_pct_mso: expected a number, got {pct_mso!r:.40}")
            if not 0.0 < pct_mso <= MAX_INTENSITY_PCT_MSO:
                raise AppError(
                    "intensity_pct_mso: expected a stimulator output of 1 to 100 % MSO, "
                    f"got {pct_mso:g}"
                )
            pct_mso = float(pct_mso)
        self.intensity_pct_mso = pct_mso
        self._changed("intensity")

    def motor_map(self, pulses: list[StimulationEvent] | None = None) -> PulseMotorMap:
        """The motor map of ``pulses`` (default: those so far; a worker thread passes a
        copy taken on the loop) and the Rossini count at the current intensity."""
        pulses = list(self.pulses) if pulses is None else pulses
        return pulse_motor_map(pulses, self.anatomy, self.intensity_pct_mso)

    # ---- registration -------------------------------------------------------------------
    def _tool_in_head(self) -> np.ndarray:
        """The digitizer tip in the head frame: a tracked "pointer" body, else the coil
        centre (the coil touching the scalp digitizes where it touches)."""
        st = self.state
        if st is None or st.T_world_head is None:
            raise AppError("the head is not tracked")
        res = st.result
        pointer = res.T_world("pointer")
        if pointer is not None:
            tip = self.rig.extra.get("pointer_tip_m")
            return digitize_point(inv_T(st.T_world_head) @ pointer, tip)
        if st.T_head_coil is None:
            raise AppError("neither a pointer nor the coil is tracked")
        return digitize_point(st.T_head_coil)

    def digitize_fiducial(self, name: str) -> np.ndarray:
        if name not in self.anatomy.fiducials_mri:
            known = ", ".join(self.anatomy.fiducials_mri)
            raise AppError(f"name: unknown fiducial {name!r:.40} (known: {known})")
        p = self._tool_in_head()
        self.session.fiducial(name, p)  # on disk before it is shown
        self.registration.fiducials_head[name] = p
        self._changed("registration")
        return p

    def collect_scalp_point(self) -> np.ndarray:
        p = self._tool_in_head()
        self.session.scalp_point(p)
        self.registration.scalp_points_head.append(p)
        self._changed("registration")
        return p

    def clear_points(self) -> None:
        """Start digitizing again: forget the fiducials, scalp points and candidate (an
        accepted registration stays in use until another is accepted)."""
        self.session.points_cleared()
        r = self.registration
        r.fiducials_head, r.scalp_points_head = {}, []
        r.candidate = r.candidate_rms_mm = r.candidate_fre_mm = None
        self._changed("registration")

    def _registration_points(self) -> tuple[dict[str, np.ndarray], list[np.ndarray]]:
        r = self.registration
        missing = [k for k in self.anatomy.fiducials_mri if k not in r.fiducials_head]
        if missing:
            raise AppError(f"digitize the fiducials first: {', '.join(missing)} missing")
        return dict(r.fiducials_head), list(r.scalp_points_head)

    def _solve_registration(
        self, fids: dict[str, np.ndarray], scalp: list[np.ndarray]
    ) -> tuple[np.ndarray, float | None, dict[str, float]]:
        """Fiducials, then ICP on the scalp points (any thread: it touches no app state)."""
        try:
            reg = register_fiducials(self.anatomy.fiducials_mri, fids, "isotropic")
            T, rms = reg.T_head_mri, None
            if len(scalp) >= 10:
                icp = refine_icp(
                    self.anatomy.scalp_index,
                    np.array(scalp),
                    reg,
                    scaling="anisotropic",
                    landmarks=(self.anatomy.fiducials_mri, fids),
                )
                T, rms = icp.T_head_mri, icp.rms_mm
        except RegistrationError as e:
            raise AppError(str(e)) from None
        return T, rms, reg.fre_by_name()

    def _set_candidate(self, solved: tuple[np.ndarray, float | None, dict[str, float]]) -> dict:
        r = self.registration
        r.candidate, r.candidate_rms_mm, r.candidate_fre_mm = solved
        self._changed("registration")
        return r.to_json()

    async def compute_registration(self) -> dict:
        """The candidate registration from the digitized points: the ICP runs on a worker,
        so the app's loop (tracking hand-offs, requests) never waits for it."""
        points = self._registration_points()
        loop = asyncio.get_running_loop()
        solved = await loop.run_in_executor(self.request_pool, self._solve_registration, *points)
        return self._set_candidate(solved)

    def accept_registration(self) -> None:
        r = self.registration
        if r.candidate is None:
            raise AppError("compute a registration before accepting it")
        self.set_registration(r.candidate, r.candidate_rms_mm, "digitized")

    def set_registration(self, T_head_mri: np.ndarray, rms_mm: float | None, source: str) -> None:
        fids = dict(self.registration.fiducials_head)
        self.session.registration_set(AcceptedRegistration(T_head_mri, rms_mm, source, fids))
        self.navigator.T_head_mri = np.asarray(T_head_mri, float)
        self.registration.accepted_rms_mm = rms_mm
        self.registration.source = source
        self._changed("registration")

    # ---- rig -----------------------------------------------------------------------------
    def camera_model(self, name: str) -> CameraModel:
        if name not in self.rig.camera_names:
            known = ", ".join(self.rig.camera_names)
            raise NotFoundError(f"camera: unknown camera {name!r:.40} (known: {known})")
        return self.rig.camera(name)

    def scratch_folder(self) -> Path:
        """The session folder (one is made in the temp folder if the app runs without)."""
        if self.session_dir is None:
            self.session_dir = Path(tempfile.mkdtemp(prefix="navapp-session-"))
        return self.session_dir

    async def use_rig(self, rig: Rig, files: Iterable[str | Path] = ()) -> None:
        """Track with ``rig`` from the next frame set on (a calibration was applied): the
        tracker is swapped between frame sets, and the session keeps the rig and files."""
        if rig.camera_names != self.rig.camera_names:
            raise AppError("a new rig must keep the cameras of the running one")
        await asyncio.get_running_loop().run_in_executor(
            self._track_pool, self.navigator.use_rig, rig
        )
        self.rig = rig  # browser devices use only the bodies, which calibration keeps
        self.session.use_rig(rig_to_dict(rig), files, source="calibration")
        self._changed("rig")

    # ---- recording ----------------------------------------------------------------------
    def start_recording(self, name: str | None = None) -> dict:
        """Record the live frames to ``<session>/recordings/<name>`` (re-track: navapp track)."""
        if self.recorder is not None:
            raise AppError(f"already recording to {self.recorder.path}")
        name = name or time.strftime("rec-%Y%m%d-%H%M%S")
        if not name.replace("-", "").replace("_", "").isalnum() or len(name) > 64:
            raise AppError("recording name: letters, digits, '-' and '_' only")
        base = self.scratch_folder()
        try:
            self.recorder = LiveRecorder(base / "recordings" / name, self.rig)
        except (FileExistsError, OSError) as e:
            raise AppError(f"cannot record: {e}") from None
        self._changed("recording")
        return self.recording_json()

    def stop_recording(self) -> dict:
        if self.recorder is None:
            raise AppError("not recording")
        rec, self.recorder = self.recorder, None
        self.last_recording = rec.stop().to_json()
        self._changed("recording")
        return self.recording_json()

    def recording_json(self) -> dict:
        if self.recorder is not None:
            return self.recorder.status().to_json()
        return {"recording": False, "last": self.last_recording}

    # ---- status -------------------------------------------------------------------------
    def _navigation_json(self, st: NavState) -> dict:
        """The frame's status with the limits its on-target state was judged by."""
        th = self.thresholds_for(st.target).to_json() if st.target is not None else None
        return st.status_json() | {"thresholds": th}

    def status_json(self) -> dict:
        st = self.state
        src = self.source.status()
        cams = {}
        for name in self.rig.camera_names:
            c = {"source": src.get(name, {})}
            if st is not None:
                c.update(st.cameras[name].to_json())
            else:
                c["state"] = "starting"
            cams[name] = c
        bodies = (
            {k: v.to_json() for k, v in st.bodies.items()}
            if st is not None
            else {b: {"name": b, "tracked": False} for b in self.rig.bodies}
        )
        uptime = self.clock.now_s() - self.started_s
        return {
            "ok": True,
            "source": getattr(self.source, "kind", type(self.source).__name__),
            "uptime_s": uptime,
            "frames_tracked": self.frames_tracked,
            "frames_dropped": self.frames.dropped,
            "tracking_hz": round(self.tracking_rate.hz(self.clock.now_s()), 2),
            "cameras": cams,
            "bodies": bodies,
            "navigation": None if st is None else self._navigation_json(st),
            "registration": self.registration.to_json()
            | {"T_head_mri": self.navigator.T_head_mri.tolist()},
            "targets": self.targets_json(),
            "pulses": len(self.pulses),
            "intensity_pct_mso": self.intensity_pct_mso,
            "emg": None if self.emg is None else self.emg.status(),
            "recording": self.recording_json(),
            "devices": {} if self.devices is None else self.devices.status(),
            "lab": {} if self.lab is None else self.lab.status(),
            "calibration": self.calibration.to_json(),
            "latency": self.latency.summary(),
            "loop_lag_ms": self.loop_lag.summary(),
            "errors": list(self.errors)[-10:],
        }


def checked_text(text: str, field: str, max_chars: int = MAX_NAME_CHARS) -> str:
    """``text`` if it can be a name or label, else an ``AppError`` naming ``field``."""
    problem = text_problem(text, field, max_chars)
    if problem:
        raise AppError(problem)
    return text
