"""Image formation for one simulated camera: inverse-mapped tags over a z-tested scene.

Why this shape:

- Tags are rendered by inverse mapping: every sub-sample of every pixel in a tag's
  bounding box is turned into an undistorted ray (exact OpenCV model, cached per tile),
  intersected with the tag plane and looked up in the tag texture. Corner positions are
  therefore exactly those of ``geometry.project_points``, whatever the distortion.
- Bodies (head, coil) are triangle meshes rasterised per convex part with OpenCV's
  polygon fill (fast), into a buffer of face indices; overlaps between parts are decided
  per pixel by the depth of the face planes along that pixel's ray. Tags are z-tested
  against the same buffer, so the occlusion truth is what the image shows, by
  construction.
- Everything that does not move (background, gain field, ray tiles) is cached, so a
  frame costs the moving parts, one blur of their region and the sensor noise.

Image values are in DN (0..255) as float32 until the final conversion to uint8.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from navapp.config import CameraModel
from navapp.geometry import inv_T, project_points, tag_corners_tag, undistort_pixels
from navapp.sim.background import make_background, make_gain
from navapp.sim.bodies import MeshPart
from navapp.sim.events import CameraEvent
from navapp.sim.presets import Sensor, SimParams

Array = np.ndarray

FACING_LIMIT_DEG = 80.0  # "full" needs the tag normal within this angle of the camera
CORNER_MARGIN_PX = 2.0  # "full" needs the corners this far inside the image edge
ROLLING_MARGIN_PX = 4  # a rolling-shutter tag's box grows by this (its image is sheared)
HAND_ALPHA_OCCLUDES = 1.0 / 255.0  # a hand this opaque over a pixel hides what is behind
PRINT_BLACK = 0.05  # albedo of the printed black cells
PRINT_WHITE = 0.86
PRINTED_HALF = 0.625  # half the printed square (10 cells) in units of size_m (8 cells)
LIGHT_TINT_BGR = np.array([0.93, 1.0, 1.05], np.float32)  # warm room light


def tag_texture(tag_id: int) -> Array:
    """Albedo of the printed tag, 10x10 cells, row 0 at tag y = +5 cells (top).

    The 8x8 black-bordered code of OpenCV's tag36h11 dictionary with one white cell
    around it, which is what the user prints.
    """
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    code = d.generateImageMarker(int(tag_id), 8)
    cells = np.pad(code > 127, 1, constant_values=True)
    return np.where(cells, PRINT_WHITE, PRINT_BLACK).astype(np.float32)


class RayCache:
    """Undistorted normalised image coordinates of pixel corners, computed per tile on use.

    Corner (j, i) is the pixel-coordinate point (i - 0.5, j - 0.5), OpenCV's convention
    (pixel centres at integers). Computing on demand keeps start-up cheap: only tiles the
    scene ever covers are undistorted (``cv2.undistortPointsIter``, exact to 1e-12).
    """

    TILE = 64

    def __init__(self, K: Array, dist: Array, width: int, height: int):
        self.K, self.dist = K, dist
        self.grid = np.zeros((height + 1, width + 1, 2), np.float32)
        t = self.TILE
        self.done = np.zeros(((height + t) // t, (width + t) // t), bool)

    def _ensure(self, j0: int, j1: int, i0: int, i1: int) -> None:
        """Corners of rows j0..j1 and columns i0..i1 (inclusive)."""
        t = self.TILE
        for ty in range(j0 // t, j1 // t + 1):
            for tx in range(i0 // t, i1 // t + 1):
                if self.done[ty, tx]:
                    continue
                js = np.arange(ty * t, min((ty + 1) * t, self.grid.shape[0]))
                is_ = np.arange(tx * t, min((tx + 1) * t, self.grid.shape[1]))
                jj, ii = np.meshgrid(js, is_, indexing="ij")
                uv = np.column_stack([ii.ravel() - 0.5, jj.ravel() - 0.5])
                xy = undistort_pixels(self.K, self.dist, uv)
                self.grid[js[0] : js[-1] + 1, is_[0] : is_[-1] + 1] = xy.reshape(*jj.shape, 2)
                self.done[ty, tx] = True

    def corners(self, v0: int, v1: int, u0: int, u1: int) -> Array:
        """Corner grid of the pixels [v0, v1) x [u0, u1): shape (v1 - v0 + 1, u1 - u0 + 1, 2)."""
        self._ensure(v0, v1, u0, u1)
        return self.grid[v0 : v1 + 1, u0 : u1 + 1]

    def centres(self, v0: int, v1: int, u0: int, u1: int) -> Array:
        """Rays (x, y) through the centres of pixels [v0, v1) x [u0, u1): (h, w, 2).

        The mean of the four corners: exact to ~1e-4 px for any realistic lens.
        """
        g = self.corners(v0, v1, u0, u1)
        return 0.25 * (g[:-1, :-1] + g[1:, :-1] + g[:-1, 1:] + g[1:, 1:])


def valid_radius(K: Array, dist: Array, width: int, height: int) -> float:
    """Largest undistorted radius (normalised) where the lens model is still one-to-one.

    Beyond it the polynomial folds back and far-off points would land inside the image;
    points past it are treated as outside. It exceeds the image corners' radius.
    """
    edge = np.array(
        [[-0.5, -0.5], [width - 0.5, -0.5], [-0.5, height - 0.5], [width - 0.5, height - 0.5]]
        + [
            [width / 2, -0.5],
            [width / 2, height - 0.5],
            [-0.5, height / 2],
            [width - 0.5, height / 2],
        ]
    )
    r_img = float(np.max(np.linalg.norm(undistort_pixels(K, dist, edge), axis=1)))
    d = np.zeros(5)
    d[: min(5, len(dist))] = np.asarray(dist, float)[:5]
    r = np.linspace(0.0, 3.0, 3001)
    rd = r * (1 + d[0] * r**2 + d[1] * r**4 + d[4] * r**6)
    bad = np.nonzero(np.diff(rd) <= 1e-4)[0]
    r_fold = r[bad[0]] if len(bad) else 3.0
    if r_fold <= r_img:
        raise ValueError("lens distortion folds back inside the image: unrealistic coefficients")
    return min(1.2 * r_img, r_fold)


@dataclass(frozen=True)
class RollingShutter:
    """A tag seen by a rolling-shutter camera: image row v is exposed at
    ``t_row0_s + v * row_time_s``, when the tag was at ``T_world_tag_at(t)``."""

    t_row0_s: float
    row_time_s: float
    T_world_tag_at: Callable[[float], Array]


@dataclass(frozen=True)
class TagInstance:
    """A tag in one frame: pose(s) in the world and its printed albedo."""

    id: int
    body: str
    size_m: float
    texture: Array  # (10, 10) float32
    T_world_tag: Array
    shade_dn: float  # DN of a white-albedo-1 surface lit like this tag
    T_world_tag_open: Array | None = None  # at shutter open/close, for motion blur
    T_world_tag_close: Array | None = None
    rolling: RollingShutter | None = None  # per-row poses (T_world_tag: the middle row's)


@dataclass(frozen=True)
class PartInstance:
    part: MeshPart
    T_world_body: Array
    base: int  # index of its first face in the frame's face table


@dataclass(frozen=True)
class FrameScene:
    """What all cameras of one frame share: posed parts, their face colours, tags."""

    frame: int
    parts: list[PartInstance]
    face_dn: Array  # (n_faces, 3) float32 BGR DN after shading
    tags: list[TagInstance]
    head_centre_world: Array


@dataclass(frozen=True)
class TagTruth:
    """What one camera really sees of one tag (frozen, JSON via ``to_json``)."""

    id: int
    body: str
    state: str  # "full" | "partial" | "hidden"
    corners_px: Array | None  # (4, 2) OpenCV order and pixel convention, when in the image
    angle_deg: float  # between the tag normal and the direction to the camera
    visible_fraction: float  # of the printed square's in-image samples
    motion_blur_px: float = 0.0  # image path of the tag centre while the shutter is open

    def to_json(self) -> dict:
        d: dict = {"state": self.state}
        if self.corners_px is not None:
            d["corners_px"] = np.round(self.corners_px, 6).tolist()
        d["angle_deg"] = round(self.angle_deg, 3)
        d["visible_fraction"] = round(self.visible_fraction, 4)
        if self.motion_blur_px:
            d["motion_blur_px"] = round(self.motion_blur_px, 2)
        return d


@dataclass(frozen=True)
class CameraTruth:
    camera: str
    blocked: bool
    tags: dict[int, TagTruth]
    hand: bool = False  # an operator's hand is in front of this camera

    def to_json(self) -> dict:
        return {
            "blocked": self.blocked,
            "hand": self.hand,
            "tags": {str(i): t.to_json() for i, t in sorted(self.tags.items())},
        }


@dataclass(frozen=True)
class _TagGeo:
    """One tag seen from one camera: pose in the camera frame and where it falls."""

    inst: TagInstance
    R: Array  # R_cam_tag
    p0: Array  # tag centre, camera frame
    angle_deg: float
    facing: bool
    corners_px: Array | None
    corners_in_image: bool
    corners_in_margin: bool
    box: tuple[int, int, int, int] | None  # printed square's pixel box (half-open)
    motion_px: Array | None  # image displacement of the centre during the exposure
    # Rolling shutter: R and p0 of every row of ``box`` ((h, 3, 3), (h, 3)); R and p0
    # above are those at the tag centre's row.
    rows: tuple[Array, Array] | None = None


@dataclass
class _TagRaster:
    inst: TagInstance
    box: tuple[int, int, int, int]  # v0, v1, u0, u1 (half-open)
    coverage: Array  # (h, w) visible fraction of each pixel
    value: Array  # (h, w) DN contributed by the visible samples
    depth: float  # of the tag centre, for the compositing order
    motion_px: Array | None  # image displacement during the exposure


@dataclass
class _Hand:
    alpha: Array  # (H, W) float32
    premult: Array  # (H, W, 3) float32, colour * alpha
    box: tuple[int, int, int, int]


@dataclass
class CameraLayout:
    """Per-frame geometry of one camera: enough for the truth and for the image."""

    blocked: bool
    truth: CameraTruth
    roi: tuple[int, int, int, int] | None = None  # body canvas
    canvas: Array | None = None  # (h, w) int32 face index or -1
    tags: list[_TagRaster] = field(default_factory=list)
    hand: _Hand | None = None
    blocked_event: CameraEvent | None = None


class CameraRenderer:
    """Renders one camera; holds what never changes for it (rays, background, gain)."""

    def __init__(self, cam: CameraModel, index: int, params: SimParams, seed: int, head_world):
        if cam.T_world_cam is None:
            raise ValueError(f"{cam.name}: the simulator needs the true camera pose")
        self.cam = cam
        self.index = index
        self.params = params
        self.seed = seed
        self.W, self.H = cam.width, cam.height
        self.T_cam_world = inv_T(cam.T_world_cam)
        self.rays = RayCache(cam.K, cam.dist, self.W, self.H)
        self.r_valid = valid_radius(cam.K, cam.dist, self.W, self.H)
        rng = np.random.default_rng([seed, index, 4242])
        head_uv = self.project_world(np.asarray(head_world, float)[None])[0]
        head_r = cam.fx * 0.09 / np.linalg.norm(cam.T_world_cam[:3, 3] - head_world)
        self.background = make_background(self.W, self.H, rng, head_uv, head_r, params)
        self.gain = make_gain(self.W, self.H, rng, params)
        self._lit_background = self.background * self.gain
        self._sigma_background = _noise_sigma(self._lit_background, params.sensor)
        self._work = self.background.copy()  # compositing buffer, reset after each frame
        s = params.supersample
        self._w = ((np.arange(s, dtype=np.float32) + 0.5) / s).astype(np.float32)

    def moved(self, T_world_cam: Array) -> CameraRenderer:
        """This camera at another pose (a handheld's, each frame): the rays, background and
        gain are the lens's and stay; the compositing buffer is shared, so render the
        moved copies on one thread."""
        out = copy.copy(self)
        out.cam = self.cam.with_pose(T_world_cam)
        out.T_cam_world = inv_T(out.cam.T_world_cam)
        return out

    # ---- projection helpers -------------------------------------------------------
    def valid_cam(self, p_cam: Array) -> Array:
        """Points (n, 3) in the camera frame that project correctly (in front, not folded)."""
        z = p_cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.hypot(p_cam[..., 0], p_cam[..., 1]) / z
        return (z > 1e-3) & (r < self.r_valid)

    def project_cam(self, p_cam: Array) -> Array:
        return project_points(self.cam.K, self.cam.dist, np.eye(4), p_cam)

    def project_world(self, p_world: Array) -> Array:
        return project_points(self.cam.K, self.cam.dist, self.T_cam_world, p_world)

    # ---- layout -------------------------------------------------------------------
    def layout(self, fs: FrameScene, events: list[CameraEvent]) -> CameraLayout:
        """Geometry of one frame for this camera: body canvas, tag samples and the truth.

        Cheaper than the image, and the image is made from it, so truth and pixels agree.
        """
        blocked = next((e for e in events if e.kind == "blocked"), None)
        hand_evs = [e for e in events if e.kind == "hand"]
        if blocked is not None:
            tags = {t.id: self._hidden_truth(t) for t in fs.tags}
            truth = CameraTruth(self.cam.name, True, tags, bool(hand_evs))
            return CameraLayout(True, truth, blocked_event=blocked)
        hand = self._hand(fs, hand_evs[0]) if hand_evs else None
        roi, canvas, planes = self._rasterise(fs)
        rasters, truths = [], {}
        tag_geo = [self._tag_geometry(t) for t in fs.tags]
        occluders = [g for g in tag_geo if g.facing and g.box is not None]
        for inst, geo in zip(fs.tags, tag_geo, strict=True):
            if not geo.facing or geo.box is None:
                truths[inst.id] = self._truth_from(inst, geo, 0, 0)
                continue
            raster, n_in, n_vis = self._sample_tag(geo, roi, canvas, planes, hand, occluders)
            truths[inst.id] = self._truth_from(inst, geo, n_in, n_vis)
            if n_vis:
                rasters.append(raster)
        truth = CameraTruth(self.cam.name, False, truths, hand is not None)
        return CameraLayout(False, truth, roi, canvas, rasters, hand)

    def _hidden_truth(self, inst: TagInstance) -> TagTruth:
        geo = self._tag_geometry(inst)
        return self._truth_from(inst, geo, 0, 0)

    def _truth_from(self, inst: TagInstance, geo: _TagGeo, n_in: int, n_vis: int) -> TagTruth:
        """The state rule of truth/visibility.jsonl, from the sub-sample counts."""
        corners = geo.corners_px if geo.corners_in_image else None
        frac = n_vis / n_in if n_in else 0.0
        if n_vis == 0:
            state = "hidden"
        elif geo.angle_deg < FACING_LIMIT_DEG and geo.corners_in_margin and n_vis == n_in:
            state = "full"
        else:
            state = "partial"
        blur = 0.0 if geo.motion_px is None else float(np.hypot(*geo.motion_px))
        return TagTruth(inst.id, inst.body, state, corners, geo.angle_deg, frac, blur)

    def _rasterise(self, fs: FrameScene):
        """Face-index canvas of all parts, depth-resolved per pixel; plus face planes."""
        planes = []  # per part: (n_faces, 4) plane (n, d) in the camera frame, z = d / (n . ray)
        rasters = []
        for pi in fs.parts:
            T = self.T_cam_world @ pi.T_world_body
            part = pi.part
            v_cam = part.vertices @ T[:3, :3].T + T[:3, 3]
            n_cam = part.face_normals @ T[:3, :3].T
            d = np.einsum("ij,ij->i", n_cam, v_cam[part.faces[:, 0]])
            planes.append(np.column_stack([n_cam, d]))
            ok_v = self.valid_cam(v_cam)
            keep = (d < 0) & ok_v[part.faces].all(axis=1)
            if not keep.any():
                continue
            faces = part.faces[keep]
            ids = np.nonzero(keep)[0] + pi.base
            used = np.unique(faces)
            uv = np.zeros((len(v_cam), 2))
            uv[used] = self.project_cam(v_cam[used])
            tri = uv[faces]  # (k, 3, 2)
            u0 = max(int(np.floor(tri[..., 0].min())) - 1, 0)
            v0 = max(int(np.floor(tri[..., 1].min())) - 1, 0)
            u1 = min(int(np.ceil(tri[..., 0].max())) + 2, self.W)
            v1 = min(int(np.ceil(tri[..., 1].max())) + 2, self.H)
            if u1 <= u0 or v1 <= v0:
                continue
            order = np.argsort(-v_cam[faces].mean(axis=1)[:, 2])  # far first (non-convex meshes)
            fixed = np.round((tri - [u0, v0]) * 16).astype(np.int32)[order]
            buf = np.full((v1 - v0, u1 - u0), -1, np.int32)
            for poly, fid in zip(fixed, ids[order].tolist(), strict=True):
                cv2.fillConvexPoly(buf, poly, fid, lineType=cv2.LINE_8, shift=4)
            rasters.append(((v0, v1, u0, u1), buf))
        planes = np.concatenate(planes).astype(np.float32) if planes else np.zeros((0, 4))
        if not rasters:
            return None, None, planes
        rv0 = min(r[0][0] for r in rasters)
        rv1 = max(r[0][1] for r in rasters)
        ru0 = min(r[0][2] for r in rasters)
        ru1 = max(r[0][3] for r in rasters)
        canvas = np.full((rv1 - rv0, ru1 - ru0), -1, np.int32)
        for (v0, v1, u0, u1), buf in rasters:
            sub = canvas[v0 - rv0 : v1 - rv0, u0 - ru0 : u1 - ru0]
            new = buf >= 0
            both = new & (sub >= 0)
            free = new & ~both
            np.copyto(sub, buf, where=free)
            if both.any():
                vv, uu = np.nonzero(both)
                bv0, bv1, bu0, bu1 = vv.min(), vv.max() + 1, uu.min(), uu.max() + 1
                xy = self.rays.centres(bv0 + v0, bv1 + v0, bu0 + u0, bu1 + u0)
                xy = xy[vv - bv0, uu - bu0]
                z_new = _plane_depth(planes, buf[vv, uu], xy)
                z_old = _plane_depth(planes, sub[vv, uu], xy)
                closer = z_new < z_old
                sub[vv[closer], uu[closer]] = buf[vv[closer], uu[closer]]
        return (rv0, rv1, ru0, ru1), canvas, planes

    def _T_cam_tag_at_row(self, rs: RollingShutter, v: float) -> Array:
        return self.T_cam_world @ rs.T_world_tag_at(rs.t_row0_s + v * rs.row_time_s)

    def _rolling_point(self, rs: RollingShutter, p_tag: Array, v: float) -> tuple[Array, float]:
        """A tag point seen by a rolling shutter: the row it lands on is the row exposed
        while it is there (a fixed point, found in a few steps: the image moves a few px
        per ms and a row takes ~25 us). Returns (camera-frame point, row)."""
        for _ in range(4):
            T = self._T_cam_tag_at_row(rs, v)
            p = T[:3, :3] @ p_tag + T[:3, 3]
            if not self.valid_cam(p[None])[0]:
                return p, v
            v_new = float(self.project_cam(p[None])[0, 1])
            if abs(v_new - v) < 1e-4:
                return p, v_new
            v = v_new
        return p, v

    def _row_poses(self, rs: RollingShutter, v0: int, v1: int) -> tuple[Array, Array]:
        """R_cam_tag and the centre of rows v0..v1-1: exact at knots 16 rows apart and
        interpolated between them (the pose changes by micrometres over 16 rows)."""
        knots = np.unique(np.append(np.arange(v0, v1, 16), v1 - 1)).astype(float)
        Ts = np.array([self._T_cam_tag_at_row(rs, v) for v in knots])
        rows = np.arange(v0, v1, dtype=float)
        R = np.empty((len(rows), 3, 3))
        p = np.empty((len(rows), 3))
        for i in range(3):
            p[:, i] = np.interp(rows, knots, Ts[:, i, 3])
            for j in range(3):
                R[:, i, j] = np.interp(rows, knots, Ts[:, i, j])
        return R, p

    def _tag_geometry(self, inst: TagInstance) -> _TagGeo:
        rs = inst.rolling
        if rs is None:
            T = self.T_cam_world @ inst.T_world_tag
        else:  # the pose when the tag centre's row was exposed
            v_c = self._rolling_point(rs, np.zeros(3), self.H / 2)[1]
            T = self._T_cam_tag_at_row(rs, v_c)
        R, p0 = T[:3, :3], T[:3, 3]
        n = R[:, 2]
        dist0 = float(np.linalg.norm(p0))
        cos_a = float(-(n @ p0) / dist0)
        angle = math.degrees(math.acos(max(-1.0, min(1.0, cos_a))))
        corners_cam = tag_corners_tag(inst.size_m) @ R.T + p0
        if rs is not None:  # each corner where it was when its own row was exposed
            corners_cam = np.array(
                [self._rolling_point(rs, c, v_c)[0] for c in tag_corners_tag(inst.size_m)]
            )
        ok = self.valid_cam(corners_cam)
        corners_px = self.project_cam(corners_cam) if ok.all() else None
        in_img = in_margin = False
        if corners_px is not None:
            u, v = corners_px[:, 0], corners_px[:, 1]
            lo, m = -0.5, CORNER_MARGIN_PX
            in_img = bool(np.all((u >= lo) & (u <= self.W + lo) & (v >= lo) & (v <= self.H + lo)))
            in_margin = bool(
                np.all(
                    (u >= lo + m) & (u <= self.W + lo - m) & (v >= lo + m) & (v <= self.H + lo - m)
                )
            )
        box = self._tag_box(inst.size_m, R, p0) if cos_a > 0 else None
        motion = None
        if inst.T_world_tag_open is not None and inst.T_world_tag_close is not None:
            ends = np.array([inst.T_world_tag_open[:3, 3], inst.T_world_tag_close[:3, 3]])
            uv = self.project_world(ends)
            motion = uv[1] - uv[0]
        rows = None
        if rs is not None and box is not None:
            # The image of a moving tag is sheared by its motion over the box's rows: a few
            # pixels of margin hold it.
            v0, v1, u0, u1 = box
            m = ROLLING_MARGIN_PX
            box = (max(v0 - m, 0), min(v1 + m, self.H), max(u0 - m, 0), min(u1 + m, self.W))
            rows = self._row_poses(rs, box[0], box[1])
        return _TagGeo(
            inst, R, p0, angle, cos_a > 0, corners_px, in_img, in_margin, box, motion, rows
        )

    def _tag_box(self, size_m: float, R: Array, p0: Array) -> tuple[int, int, int, int] | None:
        """Pixel box of the printed square, from its densely sampled, distorted outline."""
        h = PRINTED_HALF * size_m
        g = np.linspace(-h, h, 9)
        e = np.full_like(g, h)
        outline = np.concatenate(
            [np.column_stack(c) for c in ((g, e), (g, -e), (e, g), (-e, g))]
        )  # (36, 2) in the tag plane
        pts = outline[:, :1] * R[:, 0] + outline[:, 1:] * R[:, 1] + p0
        ok = self.valid_cam(pts)
        if not ok.any():
            return None
        uv = self.project_cam(pts[ok])
        u0, v0 = np.floor(uv.min(axis=0)).astype(int) - 1
        u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 2
        if not ok.all():  # part of the tag lies beyond the lens model: reach the edges it faces
            x = pts[~ok, 0] / np.maximum(pts[~ok, 2], 1e-9)
            y = pts[~ok, 1] / np.maximum(pts[~ok, 2], 1e-9)
            u0, u1 = (0 if (x < 0).any() else u0), (self.W if (x > 0).any() else u1)
            v0, v1 = (0 if (y < 0).any() else v0), (self.H if (y > 0).any() else v1)
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, self.W), min(v1, self.H)
        if u1 <= u0 or v1 <= v0:
            return None
        return int(v0), int(v1), int(u0), int(u1)

    def _plane_coords(
        self, geo: _TagGeo, x: Array, y: Array, per_row: bool = False
    ) -> tuple[Array, Array, Array]:
        """Depth z and in-plane tag coordinates (a, b) where rays (x, y, 1) meet a tag.

        ``per_row``: x and y are the sub-samples (h, s, w, s) of ``geo.box`` and each row
        meets the tag where it was when that row was exposed (``geo.rows``)."""
        if per_row and geo.rows is not None:
            R, p0 = geo.rows
            n, c0, c1 = R[:, :, 2], R[:, :, 0], R[:, :, 1]  # (h, 3)

            def k(v: Array) -> Array:  # a per-row scalar, broadcast over (h, s, w, s)
                return v.astype(np.float32)[:, None, None, None]

            def dot(u: Array) -> Array:
                return k(np.einsum("hi,hi->h", u, p0))

            with np.errstate(divide="ignore", invalid="ignore"):
                z = dot(n) / (k(n[:, 0]) * x + k(n[:, 1]) * y + k(n[:, 2]))
            a = z * (k(c0[:, 0]) * x + k(c0[:, 1]) * y + k(c0[:, 2])) - dot(c0)
            b = z * (k(c1[:, 0]) * x + k(c1[:, 1]) * y + k(c1[:, 2])) - dot(c1)
            return z, a, b
        R, p0 = geo.R, geo.p0
        n = R[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.float32(n @ p0) / (
                np.float32(n[0]) * x + np.float32(n[1]) * y + np.float32(n[2])
            )
        c0, c1 = R[:, 0], R[:, 1]
        a = z * (np.float32(c0[0]) * x + np.float32(c0[1]) * y + np.float32(c0[2])) - np.float32(
            c0 @ p0
        )
        b = z * (np.float32(c1[0]) * x + np.float32(c1[1]) * y + np.float32(c1[2])) - np.float32(
            c1 @ p0
        )
        return z, a, b

    def _sample_tag(self, geo: _TagGeo, roi, canvas, planes, hand, occluders):
        """Sub-sample the tag's box: visibility counts for the truth, coverage for the image."""
        inst = geo.inst
        v0, v1, u0, u1 = geo.box
        s = self.params.supersample
        G = self.rays.corners(v0, v1, u0, u1)
        wv = self._w[None, :, None, None]
        A = G[:-1, None] * (1 - wv) + G[1:, None] * wv  # (h, s, w + 1, 2)
        wu = self._w[None, None, None, :]
        x = A[:, :, :-1, 0, None] * (1 - wu) + A[:, :, 1:, 0, None] * wu  # (h, s, w, s)
        y = A[:, :, :-1, 1, None] * (1 - wu) + A[:, :, 1:, 1, None] * wu
        z, a, b = self._plane_coords(geo, x, y, per_row=True)
        half = np.float32(PRINTED_HALF * inst.size_m)
        inside = (np.abs(a) < half) & (np.abs(b) < half) & (z > 0)
        n_in = int(np.count_nonzero(inside))
        if n_in == 0:
            return None, 0, 0
        vis = inside.copy()
        zf = self._front_depth(roi, canvas, planes, geo.box)
        if zf is not None:
            vis &= z < zf[:, None, :, None]
        if hand is not None:
            hv0, hv1, hu0, hu1 = hand.box
            if hv0 < v1 and v0 < hv1 and hu0 < u1 and u0 < hu1:
                hidden = hand.alpha[v0:v1, u0:u1] > HAND_ALPHA_OCCLUDES
                vis &= ~hidden[:, None, :, None]
        for other in occluders:
            if other.inst.id == inst.id:
                continue
            ov0, ov1, ou0, ou1 = other.box
            if not (ov0 < v1 and v0 < ov1 and ou0 < u1 and u0 < ou1):
                continue
            zo, ao, bo = self._plane_coords(other, x, y)
            ho = np.float32(PRINTED_HALF * other.inst.size_m)
            vis &= ~((np.abs(ao) < ho) & (np.abs(bo) < ho) & (zo > 0) & (zo < z))
        n_vis = int(np.count_nonzero(vis))
        # Cell index; truncation is the floor for every inside sample, which are all that count.
        inv_c = np.float32(8.0 / inst.size_m)
        with np.errstate(invalid="ignore"):  # rays parallel to the tag: never inside
            cell = (np.float32(5.0) - b * inv_c).astype(np.int32) * 10
            cell += (a * inv_c + np.float32(5.0)).astype(np.int32)
        albedo = np.take(inst.texture.ravel(), cell, mode="clip")
        albedo *= vis
        inv = np.float32(1.0 / (s * s))
        coverage = _pool(vis.view(np.uint8)).astype(np.float32) * inv
        value = _pool(albedo) * np.float32(inv * inst.shade_dn)
        depth = float(np.linalg.norm(geo.p0))
        raster = _TagRaster(inst, geo.box, coverage, value, depth, geo.motion_px)
        return raster, n_in, n_vis

    def _front_depth(self, roi, canvas, planes, box) -> Array | None:
        """Depth (h, w) of the nearest body surface in a box, +inf where none."""
        if roi is None:
            return None
        v0, v1, u0, u1 = box
        rv0, rv1, ru0, ru1 = roi
        iv0, iv1, iu0, iu1 = max(v0, rv0), min(v1, rv1), max(u0, ru0), min(u1, ru1)
        if iv1 <= iv0 or iu1 <= iu0:
            return None
        sub = canvas[iv0 - rv0 : iv1 - rv0, iu0 - ru0 : iu1 - ru0]
        vv, uu = np.nonzero(sub >= 0)
        if len(vv) == 0:
            return None
        zf = np.full((v1 - v0, u1 - u0), np.inf, np.float32)
        xy = self.rays.centres(iv0, iv1, iu0, iu1)[vv, uu]
        zf[vv + iv0 - v0, uu + iu0 - u0] = _plane_depth(planes, sub[vv, uu], xy)
        return zf

    # ---- the operator's hand ------------------------------------------------------
    def _hand(self, fs: FrameScene, ev: CameraEvent) -> _Hand:
        """A defocused arm and hand close to the lens, sweeping past the head's image."""
        W, H = self.W, self.H
        q = 4  # drawn at a quarter of the resolution: it is blurred anyway
        w, h = (W + q - 1) // q, (H + q - 1) // q
        head_uv = self.project_world(fs.head_centre_world[None])[0]
        through = head_uv + np.array(ev.offset) * [W, H]
        d = np.array([math.cos(ev.angle_rad), math.sin(ev.angle_rad)])
        diag = math.hypot(W, H)
        r = ev.size * W
        g = (2 * ev.progress(fs.frame) - 1) ** 3
        c = through + d * (diag + 2 * r) * g
        perp = np.array([-d[1], d[0]])
        alpha = np.zeros((h, w), np.float32)
        colour = np.zeros((h, w, 3), np.float32)
        sleeve = np.array([70.0, 52.0, 45.0], np.float32)
        skin = np.array([75.0, 95.0, 130.0], np.float32)

        def pt(p):
            return (int(round(p[0] / q * 16)), int(round(p[1] / q * 16)))

        def thick(px):
            return max(1, int(round(px / q)))

        shapes = [
            ("line", c - d * 0.4 * r, c - d * 3 * diag, 1.3 * r, sleeve),
            ("ellipse", c, None, r, skin),
        ]
        for k in range(4):
            off = (k - 1.5) * 0.3 * r
            shapes.append(
                (
                    "line",
                    c + perp * off + d * 0.5 * r,
                    c + perp * off * 1.2 + d * 1.55 * r,
                    0.26 * r,
                    skin,
                )
            )
        shapes.append(
            ("line", c + perp * 0.7 * r, c + perp * 1.35 * r + d * 0.5 * r, 0.3 * r, skin)
        )
        for kind, p1, p2, size, col in shapes:
            mask = np.zeros((h, w), np.uint8)
            if kind == "line":
                cv2.line(mask, pt(p1), pt(p2), 255, thick(size), cv2.LINE_AA, 4)
            else:
                axes = (int(size / q * 16), int(0.8 * size / q * 16))
                ang = math.degrees(ev.angle_rad)
                cv2.ellipse(mask, pt(p1), axes, ang, 0, 360, 255, -1, cv2.LINE_AA, 4)
            m = mask.astype(np.float32) / 255.0
            colour = colour * (1 - m[..., None]) + col * m[..., None]
            alpha = np.maximum(alpha, m)
        sigma = max(0.06 * r / q, 0.8)
        premult = cv2.GaussianBlur(colour * alpha[..., None], (0, 0), sigma)
        alpha = cv2.GaussianBlur(alpha, (0, 0), sigma)
        alpha = cv2.resize(alpha, (w * q, h * q), interpolation=cv2.INTER_LINEAR)[:H, :W]
        premult = cv2.resize(premult, (w * q, h * q), interpolation=cv2.INTER_LINEAR)[:H, :W]
        vv, uu = np.nonzero(alpha > 1e-3)
        if len(vv) == 0:
            box = (0, 0, 0, 0)
        else:
            box = (int(vv.min()), int(vv.max()) + 1, int(uu.min()), int(uu.max()) + 1)
        return _Hand(np.ascontiguousarray(alpha), np.ascontiguousarray(premult), box)

    # ---- image --------------------------------------------------------------------
    def compose(self, lay: CameraLayout, fs: FrameScene, seed: int) -> Array:
        """The camera's uint8 BGR image for a layout computed by ``layout``.

        Only the region the moving things touch is composed, lit and re-noised from
        scratch; the rest comes from the cached, pre-lit background.
        """
        sensor = self.params.sensor
        if lay.blocked:
            return self._sensor(self._blocked_image(lay.blocked_event), None, seed, fresh=True)
        work = self._work  # equals the background outside the region dirtied below
        dirty = None
        if lay.canvas is not None:
            v0, v1, u0, u1 = lay.roi
            m = lay.canvas >= 0
            work[v0:v1, u0:u1][m] = fs.face_dn[lay.canvas[m]]
            dirty = lay.roi
        for t in sorted(lay.tags, key=lambda t: -t.depth):
            v0, v1, u0, u1 = t.box
            sub = work[v0:v1, u0:u1]
            sub *= (1.0 - t.coverage)[..., None]
            sub += t.value[..., None] * LIGHT_TINT_BGR
            dirty = _union(dirty, t.box)
        if sensor.motion_blur_exposure_s > 0:
            for t in lay.tags:
                dirty = _union(dirty, self._motion_blur(work, t))
        if dirty is not None and sensor.blur_sigma_px > 0:
            self._blur_region(work, dirty, sensor.blur_sigma_px)
        if lay.hand is not None and lay.hand.box[1] > lay.hand.box[0]:
            v0, v1, u0, u1 = lay.hand.box
            a = lay.hand.alpha[v0:v1, u0:u1, None]
            work[v0:v1, u0:u1] = work[v0:v1, u0:u1] * (1 - a) + lay.hand.premult[v0:v1, u0:u1]
            dirty = _union(dirty, lay.hand.box)
        out = self._lit_background.copy()
        if dirty is not None:
            v0, v1, u0, u1 = dirty
            np.multiply(work[v0:v1, u0:u1], self.gain[v0:v1, u0:u1], out=out[v0:v1, u0:u1])
            work[v0:v1, u0:u1] = self.background[v0:v1, u0:u1]
        return self._sensor(out, dirty, seed)

    def _sensor(self, img: Array, dirty, seed: int, fresh: bool = False) -> Array:
        """Shot and read noise (variance a + b * signal), then 8-bit quantisation.

        ``img`` is the lit background (whose noise sigma is cached) except in the box
        ``dirty``, or, when ``fresh``, an entirely new image.
        """
        s = self.params.sensor
        noise = np.empty_like(img)
        cv2.setRNGSeed(seed)
        cv2.randn(noise, 0.0, 1.0)
        if fresh:
            np.maximum(img, 0, out=img)
            cv2.multiply(noise, _noise_sigma(img, s), dst=noise)
        else:
            cv2.multiply(noise, self._sigma_background, dst=noise)
            if dirty is not None:
                v0, v1, u0, u1 = dirty  # within it the signal, hence the sigma, differs
                sub = img[v0:v1, u0:u1]
                np.maximum(sub, 0, out=sub)
                noise[v0:v1, u0:u1] *= _noise_sigma(sub, s) / self._sigma_background[v0:v1, u0:u1]
        return cv2.add(img, noise, dtype=cv2.CV_8U)

    def _blur_region(self, img: Array, box, sigma: float) -> None:
        pad = int(math.ceil(4 * sigma)) + 1
        v0, v1, u0, u1 = box
        pv0, pv1 = max(v0 - pad, 0), min(v1 + pad, self.H)
        pu0, pu1 = max(u0 - pad, 0), min(u1 + pad, self.W)
        blurred = cv2.GaussianBlur(img[pv0:pv1, pu0:pu1], (0, 0), sigma)
        img[v0:v1, u0:u1] = blurred[v0 - pv0 : v1 - pv0, u0 - pu0 : u1 - pu0]

    def _motion_blur(self, img: Array, t: _TagRaster) -> tuple[int, int, int, int] | None:
        """Smear a tag's neighbourhood along its image motion during the exposure."""
        if t.motion_px is None:
            return None
        delta = t.motion_px
        length = float(np.hypot(*delta))
        if length < 0.3:
            return None
        k = int(math.ceil(length)) | 1
        k += 2
        kern = np.zeros((k * 8, k * 8), np.float32)
        c = (k * 8 - 1) / 2.0
        half = delta * 4.0
        p1 = (int(round((c - half[0]) * 16)), int(round((c - half[1]) * 16)))
        p2 = (int(round((c + half[0]) * 16)), int(round((c + half[1]) * 16)))
        cv2.line(kern, p1, p2, 1.0, 8, cv2.LINE_AA, 4)
        kern = cv2.resize(kern, (k, k), interpolation=cv2.INTER_AREA)
        kern /= kern.sum()
        v0, v1, u0, u1 = t.box
        pad = k
        pv0, pv1 = max(v0 - pad, 0), min(v1 + pad, self.H)
        pu0, pu1 = max(u0 - pad, 0), min(u1 + pad, self.W)
        patch = cv2.filter2D(img[pv0:pv1, pu0:pu1], -1, kern, borderType=cv2.BORDER_REPLICATE)
        iv0, iv1 = max(v0 - pad // 2, 0), min(v1 + pad // 2, self.H)
        iu0, iu1 = max(u0 - pad // 2, 0), min(u1 + pad // 2, self.W)
        img[iv0:iv1, iu0:iu1] = patch[iv0 - pv0 : iv1 - pv0, iu0 - pu0 : iu1 - pu0]
        return iv0, iv1, iu0, iu1

    def _blocked_image(self, ev: CameraEvent | None) -> Array:
        """A lens covered by a finger: dark, reddish, smooth, light leaking at one edge."""
        start = ev.start if ev is not None else 0
        rng = np.random.default_rng([self.seed, self.index, start, 991])
        lw, lh = 16, 9
        field_ = rng.normal(0, 0.25, (lh, lw)).astype(np.float32)
        field_ = cv2.resize(field_, (self.W, self.H), interpolation=cv2.INTER_CUBIC)
        base = np.array([9.0, 12.0, 24.0], np.float32) * rng.uniform(0.7, 1.3)
        img = base * np.exp(field_)[..., None]
        side = int(rng.integers(4))
        coord = [np.arange(self.W), np.arange(self.H)][side % 2].astype(np.float32)
        dist = coord if side < 2 else coord[::-1]
        leak = 35.0 * np.exp(-dist / (0.08 * (self.W if side % 2 == 0 else self.H)))
        leak = leak[None, :, None] if side % 2 == 0 else leak[:, None, None]
        return np.ascontiguousarray(img + leak * np.array([0.6, 0.8, 1.0], np.float32))


def _noise_sigma(img: Array, s: Sensor) -> Array:
    """Per-pixel noise sigma (DN): read noise plus shot noise growing with the signal."""
    return cv2.sqrt(cv2.addWeighted(img, s.shot_noise_gain, img, 0.0, s.read_noise_dn**2))


def _pool(x: Array) -> Array:
    """Sum of (h, s, w, s) sub-samples per pixel, (h, w): slice adds beat a multi-axis sum."""
    y = x[:, 0].copy()
    for k in range(1, x.shape[1]):
        y += x[:, k]
    out = y[..., 0].copy()
    for k in range(1, x.shape[3]):
        out += y[..., k]
    return out


def _plane_depth(planes: Array, face: Array, xy: Array) -> Array:
    """Depth z along rays (x, y, 1) to the planes of the given faces."""
    p = planes[face]  # (n, 4) float32
    den = p[:, 0] * xy[:, 0] + p[:, 1] * xy[:, 1] + p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = p[:, 3] / den
    z[~(z > 0)] = np.inf
    return z


def _union(a, b):
    if a is None:
        return b
    if b is None:
        return a
    return (min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3]))
