"""Tag layouts learned from a short recording: where the stickers sit on a body.

Nobody should measure sticker positions with a ruler. A few seconds of the body
moving in front of the cameras fix every tag's ``T_body_tag`` by the same bundle
adjustment that places the cameras (``calibration.bundle``), with one more
unknown pose per learned tag.

The body frame is the reference tag's ``T_body_tag`` as rig.json gives it, kept
unchanged: identity makes the body frame that tag's frame (acceptable for the head,
whose registration re-estimates ``T_head_mri``); a measured ``T_body_tag`` of that
one tag keeps a meaningful frame (the coil's, whose centre then comes from
``coil_centre_from_pivot``). Other bodies keep their layouts and help to place the
cameras.

Initialisation, before the adjustment, chains what is known outwards:

1. per camera and frame, every body tag's IPPE pose; per tag pair seen together in
   one image, a robust mean of their relative pose; tags placed from the reference
   tag along a maximum spanning tree of that co-visibility graph;
2. cameras (unless rig.json has them, then they stay fixed) from the placed tags
   and the other bodies, as ``solve_extrinsics`` does;
3. then, until nothing changes: a tag seen by a placed camera while the body's pose
   is known from others; a camera that sees a body whose pose is known; and, for a
   camera that sees only unplaced tags (a camera behind the head seeing one sticker),
   a hand-eye calibration (OpenCV's ``calibrateHandEye``) of that tag and camera from
   the body's motion.

World = the first camera when the cameras are solved (as in ``calibration.extrinsics``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from navapp.calibration.bundle import (
    FEW_VIEWS,
    HUBER_PX,
    MIN_SHARED_VIEWS,
    ExtrinsicsError,
    FrameDetections,
    adjust_bundle,
    build_bundle,
    linked_pairs,
    orthonormal,
    per_camera_body_poses,
    reindex_poses,
    robust_mean_pose,
    spanning_tree,
)
from navapp.calibration.extrinsics import collect_detections
from navapp.calibration.pivot import PivotError, pivot_calibration
from navapp.config import BodySpec, Rig, TagSpec
from navapp.geometry import (
    inv_T,
    make_T,
    rotation_angle_rad,
    so3_log,
    tag_corners_tag,
)
from navapp.recording import Recording
from navapp.tracking.detect import TagDetector
from navapp.tracking.tag_pose import estimate_tag_pose

MIN_HANDEYE_FRAMES = 10  # frames of a body's motion that a hand-eye initialisation needs

_TagViews = dict[tuple[int, int], dict[int, np.ndarray]]  # (frame, camera) -> tag -> T_cam_tag


class LayoutError(ExtrinsicsError):
    """A layout that cannot be learned; the one-line message names the body and the tag."""


@dataclass(frozen=True)
class LayoutResult:
    """A learned tag layout (and camera poses) and how well they explain the detections."""

    rig: Rig  # the body's T_body_tag learned; every camera posed
    body: str
    reference_tag: int
    cameras_solved: bool  # False: the rig's camera poses were kept fixed
    rms_px: float  # over all corners after BA
    initial_rms_px: float
    residual_px: dict[str, float]  # per camera
    tag_residual_px: dict[int, float]  # per tag of the body
    n_views: dict[int, int]  # per tag of the body: tag views in the BA
    frames_used: tuple[int, ...]
    n_rejected: int
    timings_s: dict[str, float]
    warnings: tuple[str, ...] = ()

    def T_body_tag(self) -> dict[int, np.ndarray]:
        return {t.id: t.T_body_tag for t in self.rig.bodies[self.body].tags}

    def summary_lines(self) -> list[str]:
        """A short human-readable report (mm and degrees)."""
        how = "solved (world = " + self.rig.cameras[0].name + ")" if self.cameras_solved else "kept"
        out = [
            f"layout of {self.body!r} (frame of tag {self.reference_tag}): {len(self.frames_used)}"
            f" frames, BA residual {self.rms_px:.3f} px RMS (before BA "
            f"{self.initial_rms_px:.2f} px), {self.n_rejected} tag views rejected; cameras {how}"
        ]
        for tid, T in self.T_body_tag().items():
            t_mm = 1000.0 * T[:3, 3]
            out.append(
                f"  tag {tid}: {self.n_views[tid]} views, {self.tag_residual_px[tid]:.3f} px RMS; "
                f"position [{t_mm[0]:.1f}, {t_mm[1]:.1f}, {t_mm[2]:.1f}] mm"
            )
        out.extend(
            f"  {name}: {r:.3f} px RMS" + (f", T_world_cam t = {_mm(c.T_world_cam)}" if c else "")
            for name, r in self.residual_px.items()
            for c in [self.rig.camera(name) if self.cameras_solved else None]
        )
        out.append("  time: " + ", ".join(f"{k} {v:.2f} s" for k, v in self.timings_s.items()))
        return out


def _mm(T: np.ndarray) -> str:
    t = 1000.0 * T[:3, 3]
    return f"[{t[0]:.1f}, {t[1]:.1f}, {t[2]:.1f}] mm"


def _with_layout(rig: Rig, body: str, T_body_tag: dict[int, np.ndarray]) -> Rig:
    """The rig with ``body`` reduced to the tags in ``T_body_tag``, placed there."""
    tags = tuple(
        replace(t, T_body_tag=T_body_tag[t.id]) for t in rig.bodies[body].tags if t.id in T_body_tag
    )
    return replace(rig, bodies={**rig.bodies, body: BodySpec(body, tags)})


def _tag_views(
    rig: Rig, detections: Sequence[FrameDetections], tags: dict[int, TagSpec]
) -> _TagViews:
    """Every IPPE pose (best solution) of the body's tags, per frame and camera."""
    index = {c.name: i for i, c in enumerate(rig.cameras)}
    out: _TagViews = {}
    for fd in detections:
        for name, dets in fd.cameras.items():
            if name not in index:
                continue
            cam = rig.cameras[index[name]]
            for d in dets:
                t = tags.get(d.tag_id)
                if t is None:
                    continue
                v = estimate_tag_pose(name, d.tag_id, d.corners_px, t.size_m, cam.K, cam.dist)
                if v is not None:
                    out.setdefault((fd.frame, index[name]), {})[d.tag_id] = v.T_cam_tag
    return out


def _place_by_covisibility(
    tag_views: _TagViews, reference: int
) -> tuple[dict[int, np.ndarray], dict[tuple[int, int], int]]:
    """``T_ref_tag`` of the tags reachable from the reference through shared images."""
    samples: dict[tuple[int, int], list[np.ndarray]] = {}
    for per_tag in tag_views.values():
        ids = sorted(per_tag)
        for i, a in enumerate(ids):
            for b in ids[i + 1 :]:
                samples.setdefault((a, b), []).append(inv_T(per_tag[a]) @ per_tag[b])
    edges = linked_pairs(samples)
    placed = {reference: np.eye(4)}
    while True:  # Prim: the best-supported link from a placed tag to a new one
        best = max(
            ((n, a, b) for (a, b), (_, n) in edges.items() if a in placed and b not in placed),
            default=None,
        )
        if best is None:
            return placed, {k: len(v) for k, v in samples.items()}
        _, a, b = best
        placed[b] = placed[a] @ edges[(a, b)][0]


def _world_body_poses(rig: Rig, views: dict, T_wc: list[np.ndarray | None]) -> dict:
    """(frame, body) -> T_world_body from the placed camera that sees most of its tags."""
    out = {}
    for key, per_cam in views.items():
        known = [(len(s.tag_ids), k) for k, s in per_cam.items() if T_wc[k] is not None]
        if known:
            _, k = max(known)
            out[key] = T_wc[k] @ per_cam[k].T_cam_body
    return out


def _hand_eye(
    T_world_body: Sequence[np.ndarray], T_cam_tag: Sequence[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """``T_body_tag`` and ``T_world_cam`` of a tag on a moving body seen by a fixed camera.

    OpenCV's gripper is the body, its base the world, its "camera" the tag and its
    target the camera: ``T_world_body @ T_body_tag = T_world_cam @ T_cam_tag``.
    """
    T_tc = [inv_T(T) for T in T_cam_tag]
    R, t = cv2.calibrateHandEye(
        [T[:3, :3] for T in T_world_body],
        [T[:3, 3] for T in T_world_body],
        [T[:3, :3] for T in T_tc],
        [T[:3, 3] for T in T_tc],
        method=cv2.CALIB_HAND_EYE_PARK,
    )
    T_bt = make_T(R, np.ravel(t))
    T_wc, _ = robust_mean_pose(
        np.array([Tw @ T_bt @ Ttc for Tw, Ttc in zip(T_world_body, T_tc, strict=True)])
    )
    return T_bt, T_wc


def _initial_layout(
    rig: Rig, body: str, reference: int, detections: Sequence[FrameDetections], solve_cams: bool
) -> tuple[dict[int, np.ndarray], list[np.ndarray], list[str]]:
    """``T_body_tag`` of every tag of ``body`` and ``T_world_cam`` of every camera (module doc)."""
    tags = {t.id: t for t in rig.bodies[body].tags}
    T_body_ref = tags[reference].T_body_tag
    tag_views = _tag_views(rig, detections, tags)
    T_ref_tag, shared = _place_by_covisibility(tag_views, reference)
    placed = {tid: T_body_ref @ T for tid, T in T_ref_tag.items()}
    notes = []
    if solve_cams:
        views, _ = per_camera_body_poses(_with_layout(rig, body, placed), detections)
        T_wc, _ = spanning_tree(_with_layout(rig, body, placed), views, require_all=False)
    else:
        T_wc = [c.T_world_cam for c in rig.cameras]
    progress = True
    while progress and (len(placed) < len(tags) or any(T is None for T in T_wc)):
        progress = False
        part = _with_layout(rig, body, placed)
        views, _ = per_camera_body_poses(part, detections)
        T_wb = _world_body_poses(part, views, T_wc)
        for tid in [t for t in tags if t not in placed]:
            samples = [
                inv_T(T_wb[(f, body)]) @ T_wc[k] @ per_tag[tid]
                for (f, k), per_tag in tag_views.items()
                if tid in per_tag and T_wc[k] is not None and (f, body) in T_wb
            ]
            if len(samples) >= MIN_SHARED_VIEWS:
                placed[tid], _ = robust_mean_pose(np.array(samples))
                progress = True
        for k in [k for k, T in enumerate(T_wc) if T is None]:
            samples = [
                T_wb[key] @ inv_T(per_cam[k].T_cam_body)
                for key, per_cam in views.items()
                if k in per_cam and key in T_wb
            ]
            if len(samples) >= MIN_SHARED_VIEWS:
                T_wc[k], _ = robust_mean_pose(np.array(samples))
                progress = True
        if progress:
            continue
        for k in [k for k, T in enumerate(T_wc) if T is None]:
            for tid in [t for t in tags if t not in placed]:
                pairs = [
                    (T_wb[(f, body)], per_tag[tid])
                    for (f, kk), per_tag in sorted(tag_views.items())
                    if kk == k and tid in per_tag and (f, body) in T_wb
                ]
                if len(pairs) >= MIN_HANDEYE_FRAMES:
                    placed[tid], T_wc[k] = _hand_eye(*zip(*pairs, strict=True))
                    notes.append(
                        f"{rig.cameras[k].name} and tag {tid} are placed by the head's motion "
                        f"alone ({len(pairs)} frames): move the body more, or show "
                        f"{rig.cameras[k].name} a second tag, for a firmer result"
                    )
                    progress = True
                    break
            if progress:
                break
    _check_complete(rig, body, tags, placed, tag_views, shared, T_wc)
    return placed, T_wc, notes


def _check_complete(
    rig: Rig,
    body: str,
    tags: dict[int, TagSpec],
    placed: dict[int, np.ndarray],
    tag_views: _TagViews,
    shared: dict[tuple[int, int], int],
    T_wc: list[np.ndarray | None],
) -> None:
    """Raise a one-line ``LayoutError`` naming the first tag (or camera) left unplaced."""
    for tid in tags:
        if tid in placed:
            continue
        seen = sum(tid in per_tag for per_tag in tag_views.values())
        if not seen:
            raise LayoutError(
                f"{body}: tag {tid} was not detected in any frame searched; its place on the "
                "body cannot be learned (is it in view? remove it from rig.json otherwise)"
            )
        n = max((v for (a, b), v in shared.items() if tid in (a, b)), default=0)
        others = ", ".join(str(t) for t in placed)
        raise LayoutError(
            f"{body}: tag {tid} is never seen together with tags {others} in one image "
            f"(at most {n} frames with one of them, needs {MIN_SHARED_VIEWS}) nor by a camera "
            "whose pose is known; its place on the body cannot be learned"
        )
    for k, T in enumerate(T_wc):
        if T is None:
            raise LayoutError(
                f"{rig.cameras[k].name}: never sees a tagged body together with the other "
                "cameras; its pose cannot be estimated"
            )


def learn_layout(
    rig: Rig,
    detections: Sequence[FrameDetections],
    body: str,
    reference_tag: int | None = None,
    huber_px: float = HUBER_PX,
) -> LayoutResult:
    """Every ``T_body_tag`` of ``body`` relative to its reference tag, by bundle adjustment.

    Camera poses are solved with the layout when rig.json has none, and kept fixed
    otherwise. ``reference_tag`` defaults to the body's first tag in rig.json.
    Raises ``LayoutError`` naming a tag never seen with the others.
    """
    if body not in rig.bodies:
        raise LayoutError(f"no body {body!r} in the rig (bodies: {', '.join(rig.bodies)})")
    ids = [t.id for t in rig.bodies[body].tags]
    reference = ids[0] if reference_tag is None else reference_tag
    if reference not in ids:
        raise LayoutError(
            f"{body}: reference tag {reference} is not one of its tags ({', '.join(map(str, ids))})"
        )
    solve_cams = not rig.has_extrinsics
    t0 = time.perf_counter()
    placed, T_wc, notes = _initial_layout(rig, body, reference, detections, solve_cams)
    rig0 = _with_layout(rig, body, placed)
    views, warnings = per_camera_body_poses(rig0, detections)
    T_wb, obs, keys = build_bundle(rig0, views, T_wc, min_cams=1)
    counts = np.bincount(obs.pose, minlength=len(T_wb))
    obs, T_wb, keys = reindex_poses(obs.take(counts[obs.pose] >= 2), T_wb, keys)
    learned = [t for t in ids if t != reference]
    slot = {tid: i for i, tid in enumerate(learned)}
    sizes = {t.id: t.size_m for t in rig.bodies[body].tags}
    in_body = np.array([keys[p][1] == body for p in obs.pose])
    obs = replace(
        obs,
        learned=np.array(
            [slot.get(int(t), -1) if b else -1 for t, b in zip(obs.tag, in_body, strict=True)]
        ),
        pts_tag=np.array([tag_corners_tag(sizes.get(int(t), 0.01)) for t in obs.tag]),
    )
    t1 = time.perf_counter()
    adj = adjust_bundle(
        rig.cameras,
        np.array(T_wc),
        T_wb,
        obs,
        keys,
        huber_px,
        T_body_tag=np.array([placed[t] for t in learned]).reshape(-1, 4, 4),
        fix_cameras=not solve_cams,
    )
    t2 = time.perf_counter()
    layout = {reference: placed[reference]} | {
        t: orthonormal(adj.T_body_tag[slot[t]]) for t in learned
    }
    out_rig = _with_layout(rig, body, layout)
    if solve_cams:
        out_rig = out_rig.with_camera_poses(
            {c.name: orthonormal(T) for c, T in zip(rig.cameras, adj.T_world_cam, strict=True)}
        )
    e2 = np.sum(adj.residuals**2, axis=-1)
    o = adj.obs
    body_view = np.array([adj.keys[p][1] == body for p in o.pose])

    def rms(mask: np.ndarray) -> float:
        return float(np.sqrt(np.mean(e2[mask]))) if np.any(mask) else float("inf")

    n_views = {t: int(np.sum(body_view & (o.tag == t))) for t in ids}
    warnings = list(warnings) + notes
    warnings.extend(
        f"{body}: tag {t}: only {n} tag views; its place is poorly constrained"
        for t, n in n_views.items()
        if n < FEW_VIEWS
    )
    return LayoutResult(
        rig=out_rig,
        body=body,
        reference_tag=reference,
        cameras_solved=solve_cams,
        rms_px=rms(np.ones(len(o.cam), bool)),
        initial_rms_px=adj.initial_rms_px,
        residual_px={c.name: rms(o.cam == i) for i, c in enumerate(rig.cameras)},
        tag_residual_px={t: rms(body_view & (o.tag == t)) for t in ids},
        n_views=n_views,
        frames_used=tuple(sorted({f for f, _ in adj.keys})),
        n_rejected=adj.n_rejected,
        timings_s={"init": t1 - t0, "bundle_adjust": t2 - t1},
        warnings=tuple(warnings),
    )


def estimate_layout(
    rec: Recording,
    body: str,
    rig: Rig | None = None,
    reference_tag: int | None = None,
    detector: str | TagDetector = "apriltag",
    max_frames: int = 200,
    workers: int | None = None,
    refine: bool = True,
    on_image: Callable[[], None] | None = None,
) -> LayoutResult:
    """``learn_layout`` on the detections of frames spread over a recording."""
    rig = rig or rec.rig
    t0 = time.perf_counter()
    dets = collect_detections(rec, rig, detector, max_frames, workers, refine, on_image)
    t_detect = time.perf_counter() - t0
    res = learn_layout(rig, dets, body, reference_tag)
    warnings = tuple(rec.warnings) + tuple(e for d in dets for e in d.errors.values())
    return replace(
        res, timings_s={"detect": t_detect, **res.timings_s}, warnings=warnings + res.warnings
    )


# ----------------------------------------------------------------------------- coil centre


@dataclass(frozen=True)
class CoilCentreResult:
    """The coil frame's origin found by pivoting, and the body's tags re-expressed in it."""

    rig: Rig  # every T_body_tag of the body moved to the new origin (and handle axis)
    centre_old: np.ndarray  # (3,) the pivot point in the body frame rig.json had, metres
    rms_mm: float  # pivot fit residual
    shift_mm: float  # how far the origin moved
    rotation_deg: float  # how far the axes turned (0 without a handle pivot)
    poses_used: int = 0  # of the centre pivot, after dropping poses off by > 3 sigma
    handle_rms_mm: float | None = None  # the handle pivot's residual, when there is one
    handle_poses_used: int = 0


def _robust_pivot(T: Sequence[np.ndarray] | np.ndarray, min_tilt_deg: float):
    """Pivot fit refitted once without poses off by > 3 sigma (MAD; as a digitization does).

    A single mistracked frame (a partly hidden tag read wrongly) is metres of leverage
    for a least-squares pivot: one 20 mm pose moved a handle mark 0.7 mm.
    """
    T = np.asarray(T, dtype=float)
    res = pivot_calibration(T, min_tilt_deg=min_tilt_deg)
    r = np.linalg.norm(
        np.einsum("nij,j->ni", T[:, :3, :3], res.tip_pointer) + T[:, :3, 3] - res.pivot_tracker,
        axis=1,
    )
    keep = r <= max(3.0 * 1.4826 * float(np.median(r)), 0.5e-3)
    if keep.all():
        return res, len(T)
    return pivot_calibration(T[keep], min_tilt_deg=min_tilt_deg), int(keep.sum())


def coil_centre_from_pivot(
    rig: Rig,
    T_world_coil: Sequence[np.ndarray] | np.ndarray,
    body: str = "coil",
    T_world_coil_handle: Sequence[np.ndarray] | np.ndarray | None = None,
    min_tilt_deg: float = 10.0,
) -> CoilCentreResult:
    """Move the coil frame's origin to its centre, found by rocking the coil on a fixed point.

    ``T_world_coil``: the body's poses (frame as rig.json has it: e.g. the mount's
    design, or the reference tag) while the centre of the scalp-facing surface rests
    in a divot and the coil is rocked about two axes. The axes are kept, since a
    pivot cannot see them; ``T_world_coil_handle`` (the same, pivoting on a mark on
    the handle's axis) turns +x towards that mark, keeping +z as close as it can.
    Either fit is made again without the poses it explains worse than 3 sigma.
    """
    mark, n_mark = None, 0
    try:
        centre, n_centre = _robust_pivot(T_world_coil, min_tilt_deg)
        R = np.eye(3)
        if T_world_coil_handle is not None:
            mark, n_mark = _robust_pivot(T_world_coil_handle, min_tilt_deg)
            x = mark.tip_pointer - centre.tip_pointer
            if np.linalg.norm(x) < 0.02:
                raise LayoutError(
                    f"{body}: the handle mark is {1000 * np.linalg.norm(x):.1f} mm from the "
                    "centre; pivot on a mark at least 20 mm along the handle"
                )
            x /= np.linalg.norm(x)
            y = np.cross(np.array([0.0, 0.0, 1.0]), x)
            y /= np.linalg.norm(y)
            R = np.column_stack([x, y, np.cross(x, y)])  # columns: new axes in the old frame
    except PivotError as e:
        raise LayoutError(f"{body}: {e}") from None
    T_new_old = inv_T(make_T(R, centre.tip_pointer))
    tags = tuple(replace(t, T_body_tag=T_new_old @ t.T_body_tag) for t in rig.bodies[body].tags)
    new_rig = replace(rig, bodies={**rig.bodies, body: BodySpec(body, tags)})
    return CoilCentreResult(
        new_rig,
        centre.tip_pointer,
        centre.rms_mm,
        1000.0 * float(np.linalg.norm(centre.tip_pointer)),
        float(np.degrees(rotation_angle_rad(R))),
        n_centre,
        None if mark is None else mark.rms_mm,
        n_mark,
    )


def layout_errors(
    learned: Rig, truth: Rig, body: str, reference_tag: int
) -> dict[int, tuple[float, float]]:
    """Per tag: (mm, deg) of the learned ``T_ref_tag`` against the true one (frame-invariant)."""
    L = {t.id: t.T_body_tag for t in learned.bodies[body].tags}
    G = {t.id: t.T_body_tag for t in truth.bodies[body].tags}
    out = {}
    for tid in L:
        T_l = inv_T(L[reference_tag]) @ L[tid]
        T_g = inv_T(G[reference_tag]) @ G[tid]
        d = inv_T(T_g) @ T_l
        out[tid] = (
            1000.0 * float(np.linalg.norm(T_l[:3, 3] - T_g[:3, 3])),
            float(np.degrees(np.linalg.norm(so3_log(d[:3, :3])))),
        )
    return out
