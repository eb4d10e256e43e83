"""Tag detection behind one interface, two backends, one corner convention.

Both backends return corners in OpenCV's pixel convention (pixel centres at
integers) and OpenCV's corner order, matching ``geometry.tag_corners_tag``:

- AprilTag 3 (pyapriltags, the AprilTag 3.4 C library) reports corners in the
  pixel-corner convention and in a different order: OpenCV = apriltag[[1, 0, 3, 2]] - 0.5.
- OpenCV's aruco puts its corners on the boundary pixels' centres, about half
  a pixel inside the true edge; we push each corner out along its two edge
  normals by ``ARUCO_EDGE_OFFSET_PX``.

Only ids declared in the rig are returned, and detections that needed more
bit corrections than ``max_hamming`` are dropped (a misread id costs more than
a missed tag, since another view usually sees it).
"""

from __future__ import annotations

import atexit
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np

APRILTAG_TO_OPENCV = [1, 0, 3, 2]
ARUCO_EDGE_OFFSET_PX = 0.5
# In a window around a predicted tag an exact decode needs only this decision margin
# (else 10): on `hard`, coil tags blurred by a quick move decode exactly at margins of 5.
EXPECTED_MIN_MARGIN = 4.0


@dataclass(frozen=True)
class TagDetection:
    """One tag seen in one image."""

    tag_id: int
    corners_px: np.ndarray  # (4, 2) float64, OpenCV order and pixel convention
    hamming: int  # bits corrected (-1: backend does not say)
    decision_margin: float  # backend's confidence; larger is better (nan if unknown)


@dataclass(frozen=True)
class Roi:
    """A window of an image, [x0, x1) x [y0, y1) in pixels; ``fine``: search undecimated.

    Windows are predicted from a tracked pose, so a tag found in one is where it was
    expected: an exact decode (no corrected bit) is accepted there at a lower decision
    margin (``EXPECTED_MIN_MARGIN``), which a blurred or dim tag needs.
    """

    x0: int
    y0: int
    x1: int
    y1: int
    fine: bool = False

    def clip(self, width: int, height: int) -> Roi | None:
        r = Roi(
            max(0, self.x0), max(0, self.y0), min(width, self.x1), min(height, self.y1), self.fine
        )
        return r if r.x1 - r.x0 >= 16 and r.y1 - r.y0 >= 16 else None

    @property
    def area(self) -> int:
        return (self.x1 - self.x0) * (self.y1 - self.y0)


def merge_rois(rois: Iterable[Roi]) -> list[Roi]:
    """Merge overlapping windows so no pixel is searched twice."""
    out: list[Roi] = []
    for r in sorted(rois, key=lambda r: (r.x0, r.y0)):
        merged = True
        while merged:
            merged = False
            for i, o in enumerate(out):
                if r.x0 <= o.x1 and o.x0 <= r.x1 and r.y0 <= o.y1 and o.y0 <= r.y1:
                    r = Roi(
                        min(r.x0, o.x0),
                        min(r.y0, o.y0),
                        max(r.x1, o.x1),
                        max(r.y1, o.y1),
                        r.fine or o.fine,
                    )
                    out.pop(i)
                    merged = True
                    break
        out.append(r)
    return out


class _PerThread:
    """One backend detector per thread and configuration, created on first use, never freed.

    Neither backend is safe to share between threads, and a detector is costly to
    make (the tag family's decode tables), so every detector made is kept in a
    process-wide registry and shared by all TagDetector objects with the same
    configuration. At exit they are disarmed rather than destroyed: the process is
    ending and the OS reclaims the memory, while a destructor run during interpreter
    shutdown can find its C library's bindings half torn down (the pupil-apriltags
    binding used before segfaulted there now and then).
    """

    _registry: ClassVar[list] = []  # every detector ever made: never garbage-collected
    _pools: ClassVar[dict[tuple, _PerThread]] = {}
    _lock = threading.Lock()

    def __init__(self, factory):
        self._factory = factory
        self._local = threading.local()

    @classmethod
    def shared(cls, key: tuple, factory) -> _PerThread:
        with cls._lock:
            pool = cls._pools.get(key)
            if pool is None:
                pool = cls._pools[key] = cls(factory)
            return pool

    def get(self):
        det = getattr(self._local, "det", None)
        if det is None:
            det = self._factory()
            self._local.det = det
            with self._lock:
                self._registry.append(det)
        return det

    @classmethod
    def disarm_all(cls) -> None:
        """Keep the binding's ``__del__`` from freeing anything (the OS reclaims it)."""
        with cls._lock:
            for det in cls._registry:
                if hasattr(det, "tag_detector_ptr"):
                    det.tag_detector_ptr = None


atexit.register(_PerThread.disarm_all)


class TagDetector:
    """Interface: ``detect(gray, rois=None) -> list[TagDetection]``."""

    name = "base"

    def __init__(self, allowed_ids: Iterable[int] | None = None, max_hamming: int = 1):
        self.allowed_ids = None if allowed_ids is None else frozenset(int(i) for i in allowed_ids)
        self.max_hamming = max_hamming

    def _detect_full(
        self, gray: np.ndarray, fine: bool, expected: bool = False
    ) -> list[TagDetection]:
        """All tags in ``gray``; ``fine``: no decimation (small tags in a window);
        ``expected``: a window around predicted tags (see ``Roi``)."""
        raise NotImplementedError

    def detect(self, gray: np.ndarray, rois: Sequence[Roi] | None = None) -> list[TagDetection]:
        """Detect tags in the whole image, or only inside ``rois`` (merged, clipped)."""
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(f"detector needs a 2-D uint8 image, got {gray.shape} {gray.dtype}")
        if rois is None:
            found = self._detect_full(gray, fine=False)
        else:
            found = []
            h, w = gray.shape
            for r in merge_rois(x for x in (r.clip(w, h) for r in rois) if x is not None):
                crop = np.ascontiguousarray(gray[r.y0 : r.y1, r.x0 : r.x1])
                offset = np.array([r.x0, r.y0], dtype=float)
                for d in self._detect_full(crop, fine=r.fine, expected=True):
                    found.append(
                        TagDetection(d.tag_id, d.corners_px + offset, d.hamming, d.decision_margin)
                    )
        return self._filter(found)

    def _filter(self, found: list[TagDetection]) -> list[TagDetection]:
        by_id: dict[int, TagDetection] = {}
        for d in found:
            if self.allowed_ids is not None and d.tag_id not in self.allowed_ids:
                continue
            if d.hamming > self.max_hamming:
                continue
            # The same id twice in one image: keep the more confident one.
            old = by_id.get(d.tag_id)
            if old is None or d.decision_margin > old.decision_margin:
                by_id[d.tag_id] = d
        return sorted(by_id.values(), key=lambda d: d.tag_id)


class AprilTagDetector(TagDetector):
    """AprilTag 3 via pyapriltags: edge-refined, the most accurate corners here.

    pyapriltags bundles AprilTag 3.4. pupil-apriltags 1.0.4, used before, bundles a C
    library from before upstream's fix #40 (2019): ``quad_segment_maxima`` leaked its
    maxima arrays on every candidate quad with fewer than four corners, which made a
    long demo grow 35 MB/h (README, "Long runs").
    """

    name = "apriltag"

    def __init__(
        self,
        allowed_ids: Iterable[int] | None = None,
        max_hamming: int = 1,
        quad_decimate: float | None = None,
        min_decision_margin: float = 10.0,
        refine_edges: bool = True,
    ):
        super().__init__(allowed_ids, max_hamming)
        import pyapriltags

        self.min_decision_margin = min_decision_margin

        def make(decimate: float):
            return lambda: pyapriltags.Detector(
                families="tag36h11",
                nthreads=1,
                quad_decimate=decimate,
                quad_sigma=0.0,
                refine_edges=int(refine_edges),
                decode_sharpening=0.25,
            )

        # Quads are found decimated (fast; 9 ms for a 1080p frame at 3) except in windows
        # around small tags; corners are edge-refined at full resolution either way, and
        # on the simulated rig decimation 1 to 4 gives the same corner accuracy. By
        # default the decimation follows the image width (1 per 640 px, at most 3: 9 ms
        # for 1080p), as the same stickers look larger to a camera with more pixels; 4
        # loses dark, low-contrast tags.
        self.quad_decimate = quad_decimate
        decimations = {1, 2, 3, 4} | ({quad_decimate} if quad_decimate is not None else set())
        self._by_decimation = {
            d: _PerThread.shared(("apriltag", float(d), bool(refine_edges)), make(float(d)))
            for d in decimations
        }

    def _detect_full(
        self, gray: np.ndarray, fine: bool, expected: bool = False
    ) -> list[TagDetection]:
        if fine:
            dec = 1
        elif self.quad_decimate is not None:
            dec = self.quad_decimate
        else:
            dec = int(np.clip(round(gray.shape[1] / 640), 1, 3))
        det = self._by_decimation[dec].get()
        out = []
        for r in det.detect(gray):
            # A corrected bit must be backed by a clear decode; an exact one may be faint
            # (a dark, noisy webcam image gives margins of 15 to 20 on real tags).
            need = self.min_decision_margin * (1 + 2 * int(r.hamming))
            if expected and r.hamming == 0:
                need = min(need, EXPECTED_MIN_MARGIN)
            if r.decision_margin < need:
                continue
            corners = np.asarray(r.corners, dtype=float)[APRILTAG_TO_OPENCV] - 0.5
            out.append(
                TagDetection(int(r.tag_id), corners, int(r.hamming), float(r.decision_margin))
            )
        return out


def _aruco_corner_offset(corners: np.ndarray, offset_px: float) -> np.ndarray:
    """Move each corner of a quad outwards so it lies ``offset_px`` beyond both adjacent edges.

    The two edge normals are not orthogonal in a perspective quad, so the shift
    solves n1 . s = n2 . s = offset_px rather than adding the normals.
    """
    centre = corners.mean(axis=0)
    out = corners.copy()
    for i in range(4):
        A = np.array(
            [
                _outward_normal(corners, i, (i - 1) % 4, centre),
                _outward_normal(corners, i, (i + 1) % 4, centre),
            ]
        )
        if abs(np.linalg.det(A)) > 1e-3:
            out[i] = corners[i] + np.linalg.solve(A, np.array([offset_px, offset_px]))
    return out


def _outward_normal(c: np.ndarray, i: int, j: int, centre: np.ndarray) -> np.ndarray:
    e = c[j] - c[i]
    n = np.array([e[1], -e[0]]) / (np.linalg.norm(e) + 1e-12)
    return n if np.dot(n, c[i] - centre) >= 0 else -n


class ArucoDetector(TagDetector):
    """OpenCV's aruco module with DICT_APRILTAG_36h11."""

    name = "opencv"

    def __init__(self, allowed_ids: Iterable[int] | None = None, max_hamming: int = 1):
        super().__init__(allowed_ids, max_hamming)
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        params = cv2.aruco.DetectorParameters()
        # Contour-line refinement, then the half-pixel push outwards: on the ViSP photo
        # this lands 0.09 px (mean) from AprilTag 3's corners; cornerSubPix 0.19 px,
        # aruco's own AprilTag refinement 0.5 px.
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
        # aruco corrects floor(maxCorrectionBits * rate) bits; limit it to max_hamming.
        params.errorCorrectionRate = min(1.0, (max_hamming + 0.5) / dictionary.maxCorrectionBits)
        key = ("aruco", params.errorCorrectionRate)
        self._det = _PerThread.shared(key, lambda: cv2.aruco.ArucoDetector(dictionary, params))

    def _detect_full(
        self, gray: np.ndarray, fine: bool, expected: bool = False
    ) -> list[TagDetection]:
        corners, ids, _ = self._det.get().detectMarkers(gray)
        if ids is None:
            return []
        out = []  # aruco gives no bit count (hamming -1); errorCorrectionRate bounds it
        for c, i in zip(corners, ids.ravel(), strict=True):
            quad = _aruco_corner_offset(c.reshape(4, 2).astype(float), ARUCO_EDGE_OFFSET_PX)
            out.append(TagDetection(int(i), quad, -1, float("nan")))
        return out


def make_detector(
    name: str, allowed_ids: Iterable[int] | None = None, max_hamming: int = 1
) -> TagDetector:
    if name == "apriltag":
        return AprilTagDetector(allowed_ids, max_hamming)
    if name == "opencv":
        return ArucoDetector(allowed_ids, max_hamming)
    raise ValueError(f"unknown detector {name!r} (choose apriltag or opencv)")
