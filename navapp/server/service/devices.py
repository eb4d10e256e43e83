"""Browser cameras as AR devices: each uploaded frame is tracked like any camera's and
answered with the overlay for that device's own view.

The device's pose is unknown and moves, so its tracker runs on a one-camera rig whose
world IS the device camera (``T_world_cam = I``): the same detection, edge refinement
and joint fit as the fixed cameras then give ``T_cam_head`` directly. The device's
world pose follows from the fixed rig's head pose, ``T_world_cam = T_world_head @
inv(T_cam_head)``; the overlay itself needs only ``T_cam_head`` and what the navigation
state holds in the head frame (stimulation point, target, coil axis), so it registers
to the device's image even while its world pose is approximate.

The answer also carries what the device page needs to draw the 3D scene on that same
frame itself (docs/design.md, *The device page*): the intrinsics the pose was fitted with
and the coil and stimulation point in the head frame (``device_scene``).

When rig.json has a ``device`` body (tags on the handheld that the fixed cameras see),
the rig gives the device's pose too, and the two are fused (``service/device_rig.py``,
``navapp/device_pose.py``): the overlay goes on while the device's own view of the head
tags is lost. The answer says which source the pose came from (``source``).

Device frames never enter the fixed rig's fusion (their pose comes from the head, so
their head views would be counted twice) and are tracked on their own worker thread:
a slow or flooding device cannot delay the fixed cameras' tracking. A frame that arrives
while the device's previous one is still being tracked is refused (429): the page sends
the next frame after each answer.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, TypeVar

import cv2
import numpy as np
import simplejpeg

from navapp.calibration.intrinsics import CameraIntrinsics
from navapp.cameras.browser import BrowserCameras, DeviceBusyError, DeviceCamera, UploadError
from navapp.clock import now_s
from navapp.config import Rig, is_device_body
from navapp.device_pose import PoseEstimate
from navapp.frames import CameraFrame, FrameError
from navapp.geometry import as_list, inv_T, project_points
from navapp.pipeline import NavState
from navapp.server.service.device_calibration import DeviceCalibrations
from navapp.server.service.device_rig import DeviceRigLink, RigPoses
from navapp.server.service.views import (
    BRAIN_ALPHA,
    STIM_BGR,
    TAG_BGR,
    TARGET_BGR,
    BrainOverlay,
    blend_layer,
    outline,
)
from navapp.tracking.body_pose import BodyPose
from navapp.tracking.tracker import Tracker

AXIS_BEHIND_M = 0.03  # the drawn coil axis starts this far behind the coil centre
FPS_WINDOW = 30  # answered frames the device's frame rate is measured over
FPS_STALE_S = 2.0  # a device that has sent nothing for this long has no frame rate
Result = TypeVar("Result")


def _pixel(dev: DeviceCamera, T_cam_head: np.ndarray, p_head: np.ndarray) -> list | None:
    """Pixel of a head-frame point in the device image, None behind the camera."""
    if (T_cam_head[:3, :3] @ p_head + T_cam_head[:3, 3])[2] <= 1e-3:
        return None
    m = dev.model
    return project_points(m.K, m.dist, T_cam_head, p_head).tolist()


def device_overlay(dev: DeviceCamera, T_cam_head: np.ndarray, st: NavState | None) -> dict:
    """Pixels (device image, OpenCV convention) of what navigation knows in the head frame."""
    out: dict[str, Any] = {"stim_px": None, "target_px": None, "coil_axis_px": None}
    if st is None:
        return out
    if st.stim is not None:
        out["stim_px"] = _pixel(dev, T_cam_head, st.stim.point_head)
        out["stim_hit"] = bool(st.stim.hit)
    if st.target is not None:
        out["target_px"] = _pixel(dev, T_cam_head, st.target.in_head(st.T_head_mri).point_head)
    if st.T_head_coil is not None and st.stim is not None:
        c, z = st.T_head_coil[:3, 3], st.T_head_coil[:3, 2]
        a, b = _pixel(dev, T_cam_head, c - AXIS_BEHIND_M * z), out["stim_px"]
        out["coil_axis_px"] = None if a is None or b is None else [a, b]
    out["on_target"] = bool(st.on_target)
    return out


def device_scene(st: NavState | None) -> dict:
    """What moves in the device's 3D scene, in the head frame, from the navigation state
    the answer is drawn with: the coil (its axis is its +z), the stimulation point, the
    active target. The page draws them with the frame's own ``T_cam_head``."""
    if st is None:
        return {"T_head_coil": None, "stim_head": None, "target_id": None, "on_target": False}
    return {
        "T_head_coil": as_list(st.T_head_coil),
        "stim_head": None if st.stim is None else st.stim.point_head.tolist(),
        "stim_hit": st.stim is not None and bool(st.stim.hit),
        "target_id": st.target_id,
        "on_target": bool(st.on_target),
    }


def is_calibrated(dev: DeviceCamera) -> bool:
    """Intrinsics from a calibration file, not guessed from a field of view."""
    return dev.intrinsics.startswith("calibration")


@dataclass(frozen=True, eq=False)
class DeviceView:
    """One tracked device frame: its pose, what it saw, and its overlay."""

    device: str
    index: int
    timestamp_s: float
    frame: CameraFrame
    T_cam_head: np.ndarray | None
    T_world_cam: np.ndarray | None  # None while the fixed rig has no head pose
    T_cam_coil: np.ndarray | None
    tags: tuple[int, ...]
    corners_px: tuple[np.ndarray, ...]  # each (4, 2): the detected tags
    residual_px: float | None
    overlay: dict
    state_frame: int | None  # the navigation state the overlay was drawn from
    state_source_frame: int | None
    track_ms: float
    # The brain seen from this device's pose (BGR layer, coverage mask), painted by
    # ``annotate_device`` under the marks; None while the head is not tracked.
    brain: tuple[np.ndarray, np.ndarray] | None = None
    brain_ms: float | None = None
    camera: DeviceCamera | None = None  # the intrinsics the pose was fitted with
    scene: dict = field(default_factory=dict)  # device_scene of the same state
    source: str = "own"  # of T_cam_head: "own", "rig", "fused" or "none" (device_pose.fuse)

    def to_json(self) -> dict:
        cam = self.camera
        return {
            "device": self.device,
            "camera": None if cam is None else {**cam.to_json(), "calibrated": is_calibrated(cam)},
            "frame": self.index,
            "timestamp_s": self.timestamp_s,
            "tracked": self.T_cam_head is not None,
            "source": self.source,
            "T_cam_head": as_list(self.T_cam_head),
            "T_world_cam": as_list(self.T_world_cam),
            "T_cam_coil": as_list(self.T_cam_coil),
            "tags": list(self.tags),
            "tags_px": [c.tolist() for c in self.corners_px],
            "residual_px": self.residual_px,
            "reprojection_px": self.residual_px,
            "overlay": self.overlay,
            "scene": self.scene,
            "state_frame": self.state_frame,
            "state_source_frame": self.state_source_frame,
            "track_ms": self.track_ms,
            "brain_ms": self.brain_ms,
        }


class DeviceTracker:
    """The tracker of one device: a one-camera rig with the camera at the world origin."""

    def __init__(
        self,
        dev: DeviceCamera,
        rig: Rig,
        brain: BrainOverlay | None,
        link: DeviceRigLink,
    ) -> None:
        self.dev = dev
        self.brain = brain
        self.link = link
        cam = dev.model.with_pose(np.eye(4))
        # Full frames, no windows around the last pose: a hand moves the device far between
        # its frames (a few a second), so windows predicted from the last pose miss tags.
        # The handhelds' own tags are the rig's to see, not the device's.
        bodies = {k: b for k, b in rig.bodies.items() if not is_device_body(k)}
        self.tracker = Tracker(Rig(rig.tag_family, (cam,), bodies), use_roi=False)
        self.index = 0

    def step(self, frame: CameraFrame, st: NavState | None) -> DeviceView:
        """Track one frame (worker thread): pose from the head tags, then the overlay."""
        t0 = time.perf_counter()
        try:  # the header was checked on arrival; a body cut short or corrupt fails here
            gray = frame.gray("body")  # the one decoder (navapp/frames.py), as for the rig
        except FrameError as e:
            raise UploadError(str(e)) from None
        name = self.dev.name
        res = self.tracker.process({name: gray}, self.index, frame.timestamp_s)
        head = res.bodies.get("head")
        T_cam_head, source = self._pose(head, frame.timestamp_s)
        T_world_cam = None
        if T_cam_head is not None and st is not None and st.T_world_head is not None:
            T_world_cam = st.T_world_head @ inv_T(T_cam_head)
        overlay = {} if T_cam_head is None else device_overlay(self.dev, T_cam_head, st)
        brain, brain_ms = None, None
        if self.brain is not None and T_cam_head is not None and st is not None:
            t1 = time.perf_counter()
            m = self.dev.model
            brain = self.brain.render(m.K, m.dist, T_cam_head @ st.T_head_mri, (m.width, m.height))
            overlay["brain_outline_px"] = outline(brain[1])
            brain_ms = 1000 * (time.perf_counter() - t1)
        dets = res.cameras[name].detections
        view = DeviceView(
            name,
            self.index,
            frame.timestamp_s,
            frame,
            T_cam_head,
            T_world_cam,
            res.T_world("coil"),
            tuple(sorted(d.tag_id for d in dets)),
            tuple(d.corners_px for d in dets),
            None if head is None else float(head.residual_px),
            overlay,
            None if st is None else st.index,
            None if st is None else st.frameset.source_frame,
            1000 * (time.perf_counter() - t0),
            brain,
            brain_ms,
            self.dev,
            device_scene(st),
            source,
        )
        self.index += 1
        return view

    def _pose(self, head: BodyPose | None, t_s: float) -> tuple[np.ndarray | None, str]:
        """``T_cam_head`` from the device's own view of the head, the rig's view of the
        device's tag body, or both fused, with its source."""
        own = None if head is None else PoseEstimate(head.T_world_body, head.cov)
        pose, source = self.link.pose(own, t_s)
        return (None if pose is None else pose.T), source


def annotate_device(view: DeviceView) -> np.ndarray:
    """The device frame with the brain from its pose, its detected tags, stimulation point,
    target and coil axis: the AR view of that device."""
    img = simplejpeg.decode_jpeg(view.frame.jpeg, colorspace="BGR").copy()
    scale = max(1, round(img.shape[1] / 640))
    if view.brain is not None:
        blend_layer(img, *view.brain, BRAIN_ALPHA)
    for c in view.corners_px:
        pts = [np.round(c * 16).astype(np.int32)]
        cv2.polylines(img, pts, True, TAG_BGR, scale, cv2.LINE_AA, shift=4)
    o = view.overlay
    if o.get("coil_axis_px"):
        a, b = (tuple(int(round(v)) for v in p) for p in o["coil_axis_px"])
        cv2.line(img, a, b, STIM_BGR, scale, cv2.LINE_AA)
    for key, col in (("stim_px", STIM_BGR), ("target_px", TARGET_BGR)):
        if o.get(key):
            q = tuple(int(round(v)) for v in o[key])
            cv2.circle(img, q, 6 * scale, col, scale, cv2.LINE_AA)
            cv2.drawMarker(img, q, col, cv2.MARKER_CROSS, 8 * scale, scale)
    if view.T_cam_head is None:
        cv2.putText(img, "head tags not seen", (10, 24 * scale), 0, 0.6 * scale, (0, 0, 255), scale)
    return img


class DeviceHub:
    """Browser devices of one app: set-up, uploads, their tracking and latest views."""

    def __init__(self, app: Any, calibrations: dict[str, str] | None = None) -> None:
        self.app = app
        self.cameras = BrowserCameras(calibrations, reserved=tuple(app.rig.camera_names))
        self.trackers: dict[str, DeviceTracker] = {}
        self.latest: dict[str, DeviceView] = {}
        self._busy: set[str] = set()
        self._answered: dict[str, deque[float]] = {}  # session-clock times of answers
        self._brain: BrainOverlay | None = None
        self.rig_poses = RigPoses(app.rig)  # the rig's view of the device bodies
        # One thread for every device: each tracker's detector is only ever used by it.
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="navapp-device")
        self.calibration = DeviceCalibrations(self)  # from their pages (device_calibration.py)
        self.calibration.restore()

    def register(self, name: str, width: int, height: int, **options: Any):
        """Set up a device (``options``: ``hfov_deg``, ``page``, as
        ``BrowserCameras.register``) with its own tracker."""
        dev = self.cameras.register(name, width, height, **options)
        self.calibration.registered(name, width, height)
        if self._brain is None:  # decimated once (~0.1 s), shared by every device
            self._brain = BrainOverlay.from_anatomy(self.app.anatomy)
        self.trackers[name] = self._tracker(dev)
        self.latest.pop(name, None)
        self._answered[name] = deque(maxlen=FPS_WINDOW)
        return dev

    def _tracker(self, dev: DeviceCamera) -> DeviceTracker:
        """A device's tracker with a fresh link to the rig: new intrinsics or a new frame
        size (a rotation) move the camera in its tag body, so the offset is learned anew."""
        link = DeviceRigLink(self.rig_poses, self.app.rig, dev.name)
        return DeviceTracker(dev, self.app.rig, self._brain, link)

    def use_calibration(self, name: str, cal: CameraIntrinsics, path: str) -> DeviceCamera:
        """Track ``name`` with calibrated intrinsics from its next frame on: a new tracker."""
        dev = self.cameras.remember(name, cal, path)
        if dev is None:
            raise UploadError(f"device {name!r} is not set up at {cal.width}x{cal.height}")
        self.trackers[name] = self._tracker(dev)
        self.latest.pop(name, None)
        return dev

    async def one_at_a_time(
        self, busy: set[str], name: str, doing: str, fn: Callable[..., Result], *args: Any
    ) -> Result:
        """``fn(*args)`` on the devices' thread for one frame of ``name``; a frame that
        arrives while the previous one is still being ``doing`` is refused (429): the page
        sends the next frame after each answer."""
        if name in busy:
            raise DeviceBusyError(
                f"device {name!r}: the previous frame is still being {doing}; "
                "send the next one after its answer"
            )
        busy.add(name)
        try:
            return await asyncio.get_running_loop().run_in_executor(self.pool, fn, *args)
        finally:
            busy.discard(name)

    async def upload(self, name: str, data: bytes, captured_s: float | None = None) -> DeviceView:
        """Check, track and answer one frame (app loop; the work runs on the device thread);
        ``captured_s``: its capture time when known (else its arrival)."""
        frame = self.cameras.accept(name, data, captured_s)
        tracker = self.trackers[name]
        view = await self.one_at_a_time(
            self._busy, name, "tracked", tracker.step, frame, self.app.state
        )
        if self.trackers.get(name) is tracker:
            self.latest[name] = view
            self._answered[name].append(now_s())
            self.app.latency.add("device_overlay", 1000.0 * (now_s() - frame.timestamp_s))
        return view

    def status(self) -> dict[str, dict]:
        out = self.cameras.status()
        for name, d in out.items():
            v = self.latest.get(name)
            d["tracked"] = v is not None and v.T_cam_head is not None
            d.update(self._rig_status(name, v))
            d["tags"] = [] if v is None else list(v.tags)
            d["residual_px"] = None if v is None else v.residual_px
            d["reprojection_px"] = d["residual_px"]
            d["calibrated"] = is_calibrated(self.cameras.device(name))
            d["fps"] = self.fps(name)
            d["calibrating"] = name in self.calibration.steps
        return out

    def remember(self, st: NavState) -> None:
        """A tracked frame set of the fixed rig (the app's loop): its device bodies."""
        self.rig_poses.remember(st)

    def _rig_status(self, name: str, v: DeviceView | None) -> dict:
        """``source`` of the latest pose and ``rig_offset`` (None without a device body)."""
        tracker = self.trackers.get(name)
        link = None if tracker is None else tracker.link
        return {
            "source": "none" if v is None else v.source,
            "rig_offset": None if link is None else link.status(),
        }

    def fps(self, name: str) -> float:
        """Tracked frames answered per second over the last ``FPS_WINDOW``; 0 when idle."""
        times = self._answered.get(name, ())
        if len(times) < 2 or now_s() - times[-1] > FPS_STALE_S:
            return 0.0
        return (len(times) - 1) / max(times[-1] - times[0], 1e-6)

    def close(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)
