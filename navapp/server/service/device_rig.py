"""The fixed rig's view of the handhelds: each device body's ``T_devicebody_head`` over the
last seconds, and per device the learned camera offset and the fused pose
(``navapp/device_pose.py``).

The rig's frame sets and a device's frames are captured at different instants, so a
device frame takes the rig's pose at its own time, interpolated between the two frame
sets around it (``pose_history``), never extrapolated. A device frame is usually newer
than the newest tracked frame set (it was tracked at once, the rig's next set is still
in the tracker), so the device thread waits up to ``RIG_WAIT_S`` for the set after it.
The rig's tracking never waits for a device: the app hands each state over on its loop
(``remember``), which only appends.
"""

from __future__ import annotations

import threading

import numpy as np

from navapp.config import Rig, is_device_body
from navapp.device_pose import (
    OffsetLearner,
    PoseEstimate,
    RigGap,
    RigOffset,
    RigSample,
    fuse,
    rig_sample,
    rig_sample_at,
    rig_T_cam_head,
)
from navapp.pipeline import NavState
from navapp.pose_history import PoseHistory

RIG_WAIT_S = 0.4  # at most this long a device frame waits for the rig's next frame set
# Rig frame sets further apart than this (s) bracket no device frame: a hand turns a tablet
# a few degrees in that time. Wider than the coil's MAX_GAP_S: a loaded machine tracks the
# rig at 5 frame sets/s, and an interpolated pose beats none for the overlay.
RIG_MAX_GAP_S = 0.4


class RigPoses:
    """``T_devicebody_head`` of every device body of the rig, in capture order. The app
    adds on its loop; device threads ask (a lock, a condition for the waiting)."""

    def __init__(self, rig: Rig) -> None:
        self.bodies = tuple(b for b in rig.bodies if is_device_body(b))
        self._history = {
            b: PoseHistory(max_gap_s=RIG_MAX_GAP_S, lookup=rig_sample_at) for b in self.bodies
        }
        self._cond = threading.Condition()

    def remember(self, st: NavState) -> None:
        """Keep a tracked frame set's device bodies in the head (the app's loop)."""
        if not self.bodies:
            return
        head = st.result.bodies.get("head")
        with self._cond:
            for b in self.bodies:
                pose = st.result.bodies.get(b)
                sample: RigSample | RigGap = rig_sample(st.timestamp_s, pose, head)
                self._history[b].add(sample)
            self._cond.notify_all()

    def at(self, body: str, t_s: float, wait_s: float = RIG_WAIT_S) -> RigSample | None:
        """The rig's ``T_devicebody_head`` at ``t_s`` (a device thread), waiting up to
        ``wait_s`` for a frame set at or after ``t_s``; None when there is none."""
        h = self._history.get(body)
        if h is None:
            return None
        with self._cond:
            self._cond.wait_for(lambda: (h.latest_s or -np.inf) >= t_s, timeout=wait_s)
            return h.at(t_s)


class DeviceRigLink:
    """One device's link to the rig: its tag body, the offset (given or learned) and the
    fusion of its own pose with the rig's. Used by that device's tracking only."""

    def __init__(self, poses: RigPoses, rig: Rig, device: str) -> None:
        self.poses = poses
        self.body = rig.device_body(device)
        self.learner = OffsetLearner()
        given = None if self.body is None else rig.device_offset(self.body)
        # A given offset is as good as a long learned one: 1 mm, 0.3 deg (1 sigma).
        cov = np.diag([np.radians(0.3) ** 2] * 3 + [1e-3**2] * 3)
        self.given = None if given is None else RigOffset(given, cov, 0, None, None)

    @property
    def offset(self) -> RigOffset | None:
        return self.given or self.learner.estimate

    def pose(self, own: PoseEstimate | None, t_s: float) -> tuple[PoseEstimate | None, str]:
        """The device's ``T_cam_head`` at its frame's time ``t_s`` and its source (``own``,
        ``rig``, ``fused``, ``none``); learns the offset from frames with both."""
        sample = None if self.body is None else self.poses.at(self.body, t_s)
        if sample is None:
            return fuse(own, None)
        if own is not None and self.given is None:
            self.learner.add(sample.T_body_head, own.T)
        offset = self.offset
        rig = None if offset is None else rig_T_cam_head(sample, offset)
        return fuse(own, rig)

    def status(self) -> dict | None:
        """``rig_offset`` of ``/api/status``: None without a device body."""
        if self.body is None:
            return None
        off = self.offset
        if off is None:
            return {"body": self.body, "frames": len(self.learner), "spread_mm": None}
        return {"body": self.body, **off.to_json()}
