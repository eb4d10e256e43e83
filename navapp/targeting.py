"""Coil model, stimulation point, targets, guidance errors, on-target state, pulses.

Coil frame (docs/design.md): origin at the centre of the coil's scalp-facing surface, +z along
the coil axis INTO the head (the stimulation direction), +x along the handle, y = z x x.
The stimulation point is the first hit of ``origin + s * z`` (s > 0) on the cortex (the
union of the cortex surfaces); when the axis misses, the cortex point nearest the coil
centre (``hit=False``).

Targets live in the MRI frame (so they move with the brain when the registration is
redone) and are mapped to the head frame with ``T_head_mri`` at guidance time. A target is
a cortex point, its entry point on the scalp, the desired coil axis (from the entry to the
point) and the desired handle direction (by default 45 degrees from the midline, pointing
back and out: the posterior-anterior current convention for motor cortex).

Uncertainty convention: the 6x6 covariance of ``T_head_coil`` is over the tangent vector
``delta = [rotation vector (rad), translation (m)]``. ``perturbation="right"`` (default)
means ``T = T_hat @ Exp(delta)`` (delta in the coil frame); ``"left"`` means
``T = Exp(delta) @ T_hat`` (delta in the head frame), with
``Exp(delta) = [[so3_exp(w), v], [0, 1]]``. To first order this equals the SE(3)
exponential, which is all the linear propagation uses.
"""

from __future__ import annotations

import math
import unicodedata
from dataclasses import asdict, dataclass, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from navapp.anatomy.errors import AnatomyError
from navapp.errors import UserError
from navapp.geometry import as_list, make_T, skew, transform_points
from navapp.motor import MepResult

if TYPE_CHECKING:
    from navapp.anatomy.model import Anatomy

Perturbation = Literal["right", "left"]
CoordinateFrame = Literal["mri", "head", "mni305", "mni152"]

# MNI305 (fsaverage surface RAS) -> MNI152, millimetres; FreeSurfer's CoordinateSystems
# page (V152 inv(T152) R T305 inv(V305), R from average/mni152.register.dat).
MNI305_TO_MNI152_MM = np.array(
    [
        [0.9975, -0.0073, 0.0176, -0.0429],
        [0.0146, 1.0009, -0.0024, 1.5496],
        [-0.0130, -0.0093, 0.9971, 1.1840],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
MNI152_TO_MNI305_MM = np.linalg.inv(MNI305_TO_MNI152_MM)
_SCALP_PROBE_M = 1e-3  # scalp rays start 1 mm along the axis so a coil resting on it is safe
_MIDLINE_BAND_M = 0.010


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        raise ValueError("zero-length direction")
    return v / n


def _scalp_distance(scalp: Any, o: np.ndarray, d: np.ndarray, probe: float) -> float | None:
    """Signed distance along the unit ``d`` from ``o`` to where the line crosses the scalp
    (None if it misses), probed from ``o + probe * d``: the backward ray leaving the head
    means the probe is inside the scalp, else the forward ray finds the crossing."""
    q = o + probe * d
    back = scalp.cast_one(q, -d)
    if back is not None and float(scalp.face_normals[back[1]] @ d) < 0.0:
        return probe - back[0]
    fwd = scalp.cast_one(q, d)
    return None if fwd is None else probe + fwd[0]


def _opt_array(value: object) -> np.ndarray | None:
    return None if value is None else np.asarray(value, dtype=float)


# --------------------------------------------------------------------------- coil model


def coil_pose(
    origin_head: np.ndarray, axis_head: np.ndarray, handle_head: np.ndarray
) -> np.ndarray:
    """``T_head_coil`` with its origin at ``origin_head``, +z along ``axis_head`` (into the
    head) and +x along ``handle_head`` (made orthogonal to the axis)."""
    z = _unit(axis_head)
    x = _unit(np.asarray(handle_head, float) - np.dot(handle_head, z) * z)
    return make_T(np.column_stack([x, np.cross(z, x), z]), origin_head)


@dataclass(frozen=True, eq=False)
class StimulationPoint:
    """Where the coil axis meets the cortex, in the head frame (metres).

    ``coil_to_scalp_m``: along the axis from the coil centre to the scalp, negative when
    the centre is inside the scalp (where the axis misses the scalp: the distance to the
    nearest scalp point). ``scalp_to_cortex_m``: along the axis from that scalp crossing to
    the point (fallback: the point's distance to the nearest scalp point).
    ``normal_head``: outward unit cortex normal, interpolated from the vertex normals.
    ``hit``: False when the axis missed and the point is the cortex point nearest the coil.
    ``coil_to_cortex_m``: coil centre to the point; ``scalp_point_head``: where the axis
    crosses the scalp (None if it does not); ``surface``: which cortex surface ("lh", "rh").
    """

    point_head: np.ndarray
    normal_head: np.ndarray
    coil_to_scalp_m: float
    scalp_to_cortex_m: float
    hit: bool
    coil_to_cortex_m: float
    scalp_point_head: np.ndarray | None
    surface: str

    def to_json(self) -> dict:
        return {
            "point_head": as_list(self.point_head),
            "normal_head": as_list(self.normal_head),
            "coil_to_scalp_m": self.coil_to_scalp_m,
            "scalp_to_cortex_m": self.scalp_to_cortex_m,
            "hit": self.hit,
            "coil_to_cortex_m": self.coil_to_cortex_m,
            "scalp_point_head": as_list(self.scalp_point_head),
            "surface": self.surface,
        }

    @classmethod
    def from_json(cls, d: dict) -> StimulationPoint:
        return cls(
            np.asarray(d["point_head"], float),
            np.asarray(d["normal_head"], float),
            float(d["coil_to_scalp_m"]),
            float(d["scalp_to_cortex_m"]),
            bool(d["hit"]),
            float(d["coil_to_cortex_m"]),
            _opt_array(d.get("scalp_point_head")),
            str(d.get("surface", "")),
        )


def stimulation_point(
    anatomy: Anatomy, T_head_coil: np.ndarray | None, T_head_mri: np.ndarray | None = None
) -> StimulationPoint | None:
    """The stimulation point of a coil pose; None when the coil is not tracked.

    ``T_head_mri`` (None = identity) may include a scale. Three rays: the cortex along the
    axis, the scalp forwards and backwards from 1 mm ahead of the coil centre (so a coil
    resting on the skin, or pressed into it, gets the right signed gap).
    """
    if T_head_coil is None:
        return None
    T_hc = np.asarray(T_head_coil, dtype=float)
    o_h = T_hc[:3, 3]
    z_h = T_hc[:3, 2]
    z_h = z_h / math.sqrt(z_h @ z_h)
    if T_head_mri is None:
        A = A_inv = None
        o_m = o_h
        d_m = z_h
        lam = 1.0
    else:
        A = np.asarray(T_head_mri, dtype=float)
        A_inv = anatomy.mri_from_head(A)
        o_m = A_inv[:3, :3] @ o_h + A_inv[:3, 3]
        d_raw = A_inv[:3, :3] @ z_h
        lam = math.sqrt(d_raw @ d_raw)  # MRI metres per head metre along the axis
        d_m = d_raw / lam

    def to_head(p: np.ndarray) -> np.ndarray:
        return p if A is None else A[:3, :3] @ p + A[:3, 3]

    def normal_to_head(n: np.ndarray) -> np.ndarray:
        return n if A_inv is None else _unit(A_inv[:3, :3].T @ n)

    ctx = anatomy.cortex_index
    scalp = anatomy.scalp_index

    s_scalp_m = _scalp_distance(scalp, o_m, d_m, _SCALP_PROBE_M * lam)

    hit = ctx.cast_one(o_m, d_m)
    if hit is not None:
        t, face, bary = hit
        p_m = o_m + t * d_m
        n_m = ctx.normal_at(face, bary)
        s_cortex = t / lam
    else:
        near = ctx.nearest(o_m[None, :])
        face = int(near.face[0])
        p_m = near.point[0]
        n_m = ctx.normal_at(face, near.bary[0])
        s_cortex = float(np.linalg.norm(to_head(p_m) - o_h))

    # Nearest-scalp distances where no axis crossing can be used, in one query: for the
    # coil centre when the axis misses the scalp, for the point when it is a fallback too.
    coil_needs = s_scalp_m is None
    point_needs = hit is None or s_scalp_m is None
    queries = [q for q, needed in ((o_m, coil_needs), (p_m, point_needs)) if needed]
    dists = []
    if queries:
        q_m = np.array(queries)
        near_s = scalp.nearest(q_m)
        dists = [
            float(np.linalg.norm(to_head(a) - to_head(b)))
            for a, b in zip(near_s.point, q_m, strict=True)
        ]
    if coil_needs:
        coil_to_scalp = dists.pop(0)
        scalp_point_h = None
    else:
        coil_to_scalp = s_scalp_m / lam
        scalp_point_h = to_head(o_m + s_scalp_m * d_m)
    depth = dists.pop(0) if point_needs else s_cortex - coil_to_scalp
    surface = anatomy.surface_names[anatomy.cortex_surface_of_face[face]]
    return StimulationPoint(
        to_head(p_m),
        normal_to_head(n_m),
        float(coil_to_scalp),
        float(depth),
        hit is not None,
        float(s_cortex),
        scalp_point_h,
        surface,
    )


# --------------------------------------------------------------------------- targets


@dataclass(frozen=True, eq=False)
class TargetInHead:
    """A target mapped to the head frame: points (m) and unit directions."""

    point_head: np.ndarray
    entry_head: np.ndarray
    axis_head: np.ndarray
    handle_head: np.ndarray
    normal_head: np.ndarray


@dataclass(frozen=True, eq=False)
class Target:
    """A cortex target in the MRI frame (metres).

    ``axis_mri``: desired coil +z (unit, from ``entry_mri`` towards ``point_mri``);
    ``handle_mri``: desired coil +x (unit, orthogonal to the axis); ``normal_mri``: outward
    cortex normal at the point; ``source``: how it was made ("eeg:F3", "cortex", ...);
    ``thresholds``: its own on-target limits (None: the navigator's defaults), e.g. wider
    for a target under thick hair or a deep one.
    """

    name: str
    point_mri: np.ndarray
    entry_mri: np.ndarray
    axis_mri: np.ndarray
    handle_mri: np.ndarray
    normal_mri: np.ndarray
    source: str = "cortex"
    thresholds: OnTargetThresholds | None = None

    def renamed(self, name: str) -> Target:
        return replace(self, name=name)

    def with_thresholds(self, thresholds: OnTargetThresholds | None) -> Target:
        return replace(self, thresholds=thresholds)

    def in_head(self, T_head_mri: np.ndarray | None = None) -> TargetInHead:
        """The target in the head frame; directions follow a scaled registration too."""
        if T_head_mri is None:
            return TargetInHead(
                self.point_mri, self.entry_mri, self.axis_mri, self.handle_mri, self.normal_mri
            )
        A = np.asarray(T_head_mri, dtype=float)
        L = A[:3, :3]
        point = transform_points(A, self.point_mri)
        entry = transform_points(A, self.entry_mri)
        axis = _unit(L @ self.axis_mri)
        handle = L @ self.handle_mri
        handle = _unit(handle - np.dot(handle, axis) * axis)
        normal = _unit(np.linalg.inv(L).T @ self.normal_mri)
        return TargetInHead(point, entry, axis, handle, normal)

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "point_mri": as_list(self.point_mri),
            "entry_mri": as_list(self.entry_mri),
            "axis_mri": as_list(self.axis_mri),
            "handle_mri": as_list(self.handle_mri),
            "normal_mri": as_list(self.normal_mri),
            "source": self.source,
            "thresholds": None if self.thresholds is None else self.thresholds.to_json(),
        }

    @classmethod
    def from_json(cls, d: dict) -> Target:
        th = d.get("thresholds")
        return cls(
            str(d["name"]),
            *(
                np.asarray(d[k], float)
                for k in ("point_mri", "entry_mri", "axis_mri", "handle_mri", "normal_mri")
            ),
            source=str(d.get("source", "cortex")),
            thresholds=None if th is None else OnTargetThresholds.from_json(th),
        )


def default_handle(
    axis: np.ndarray, point: np.ndarray, midline_x: float = 0.0, angle_deg: float = 45.0
) -> np.ndarray:
    """Handle direction orthogonal to ``axis``: backwards (-y), turned ``angle_deg`` towards
    the lateral side of ``point`` (RAS). Within 10 mm of the midline: straight back."""
    z = _unit(axis)
    back = np.array([0.0, -1.0, 0.0]) - (-z[1]) * z
    if np.linalg.norm(back) < 1e-6:  # axis along y: fall back to "down"
        back = np.array([0.0, 0.0, -1.0]) + z[2] * z
    back = _unit(back)
    offset = float(point[0]) - midline_x
    if abs(offset) < _MIDLINE_BAND_M:
        return back
    side = np.cross(z, back)  # unit, orthogonal to both
    if np.dot(side, [np.sign(offset), 0.0, 0.0]) < 0:
        side = -side
    a = np.radians(angle_deg)
    return _unit(np.cos(a) * back + np.sin(a) * side)


def _midline_x(anatomy: Anatomy) -> float:
    f = anatomy.fiducials_mri
    if "lpa" in f and "rpa" in f:
        return float((f["lpa"][0] + f["rpa"][0]) / 2.0)
    lo, hi = anatomy.cortex.bounds
    return float((lo[0] + hi[0]) / 2.0)


def _make_target(
    anatomy: Anatomy,
    name: str,
    point: np.ndarray,
    normal: np.ndarray,
    entry: np.ndarray,
    handle_angle_deg: float,
    source: str,
) -> Target:
    axis = _unit(point - entry)
    handle = default_handle(axis, point, _midline_x(anatomy), handle_angle_deg)
    return Target(name, point, entry, axis, handle, _unit(normal), source)


def target_from_cortex_point(
    anatomy: Anatomy,
    point_mri: np.ndarray,
    name: str = "target",
    *,
    handle_angle_deg: float = 45.0,
    project: bool = True,
    source: str = "cortex",
) -> Target:
    """A target at a cortex point (MRI frame), e.g. one clicked on the brain.

    ``project`` moves the point to the nearest cortex point first. The entry is the scalp
    point nearest the target, so the coil axis runs along the shortest path through the
    head (perpendicular to the scalp there).
    """
    p = np.asarray(point_mri, dtype=float).reshape(3)
    near = anatomy.cortex_index.nearest(p[None, :])
    normal = anatomy.cortex_index.smooth_normals(near.face, near.bary)[0]
    if project:
        p = near.point[0]
    entry = anatomy.scalp_index.nearest(p[None, :]).point[0]
    return _make_target(anatomy, name, p, normal, entry, handle_angle_deg, source)


MAX_TARGET_OFFSET_MM = 15.0  # a target point farther from the cortex is a mistake (units, frame)
FAR_M = 1e3  # beyond this, a point's distance to the cortex is its distance from the origin
MAX_NAME_CHARS = 64
_CONTROL = {"Cc", "Cf", "Cs", "Zl", "Zp"}  # controls, bidi/zero-width, surrogates, separators


def cortex_distance_m(anatomy: Anatomy, point_mri: np.ndarray) -> float:
    """Distance (m) from a point (MRI frame) to the cortex; finite for any finite point
    (a far point is measured from the origin: the head is small beside the distance)."""
    p = np.asarray(point_mri, dtype=float).reshape(3)
    r = float(np.max(np.abs(p)))
    if r > FAR_M:
        return r * float(np.linalg.norm(p / r))
    return float(anatomy.cortex_index.nearest(p[None, :]).distance[0])


def _metres_text(d: float) -> str:
    if not math.isfinite(d):
        return "farther than 1e308 m"
    return f"{d:.3g} m" if d >= 1.0 else f"{d * 1e3:.1f} mm"


def cortex_offset_problem(
    anatomy: Anatomy,
    point_mri: np.ndarray,
    max_offset_mm: float,
    field: str = "point_mri",
    unit_m: float = 1.0,
) -> str | None:
    """Why a target point is implausible, naming the likely mistake, or None.

    A point more than ``max_offset_mm`` from the cortex would be moved far to the nearest
    cortex point: mistaken units or frame, not a target. ``unit_m`` is the unit the user
    wrote the coordinates in (1: metres, 1e-3: millimetres), to recognise the other unit."""
    given = float(np.max(np.abs(np.asarray(point_mri, float)))) / unit_m
    if unit_m != 1.0 and given < 1.0:  # millimetres expected: metres put it at the origin
        return f"{field} is within 1 mm of the MRI origin; coordinates are in millimetres"
    d = cortex_distance_m(anatomy, point_mri)
    if d * 1e3 <= max_offset_mm:
        return None
    if unit_m == 1.0 and given > 1.0:  # metres expected, millimetre-sized numbers
        hint = "coordinates are in metres"
    else:
        hint = f"at most {max_offset_mm:g} mm is accepted (are the coordinates in the MRI frame?)"
    return f"{field} is {_metres_text(d)} from the cortex; {hint}"


def text_problem(text: str, field: str, max_chars: int = MAX_NAME_CHARS) -> str | None:
    """Why ``text`` cannot be a name or label (it is shown in lists, exports and the
    journal), or None: too long, or holding a control character."""
    if len(text) > max_chars:
        return f"{field}: {len(text)} characters, at most {max_chars}"
    for i, ch in enumerate(text):
        if unicodedata.category(ch) in _CONTROL:
            return f"{field}: control character {ch!a} at position {i + 1}"
    return None


def default_target_name(number: int, near_label: str | None) -> str:
    """``target 3 (near C3)``: says roughly where it is, and cannot be taken for an
    electrode the way ``T5`` (the old 10-20 name of P7) could."""
    return f"target {number}" + (f" (near {near_label})" if near_label else "")


def target_from_label(
    anatomy: Anatomy, label: str, name: str | None = None, *, handle_angle_deg: float = 45.0
) -> Target:
    """A target under a 10-20 / 10-10 / 10-05 position ('F3': left DLPFC, 'C3': left motor
    hotspot): the cortex point nearest the electrode's scalp point, entered from the scalp
    point nearest to it (so the coil axis is close to the scalp normal).

    Why not along the scalp normal: on the template that ray dives into the interhemispheric
    fissure near the midline and into sulci elsewhere (median 5 mm deeper, 90th percentile
    40 mm), while the nearest cortex point is the gyral crown a coil there stimulates most.
    """
    e = anatomy.eeg_position_mri(label)
    on_scalp = anatomy.scalp_index.nearest(e[None, :]).point
    point = anatomy.cortex_index.nearest(on_scalp).point[0]
    return target_from_cortex_point(
        anatomy, point, name or label, handle_angle_deg=handle_angle_deg, source=f"eeg:{label}"
    )


def target_from_coordinates(
    anatomy: Anatomy,
    xyz: np.ndarray,
    frame: CoordinateFrame = "mri",
    name: str = "target",
    *,
    units: Literal["m", "mm"] = "m",
    T_head_mri: np.ndarray | None = None,
    project: bool = True,
    handle_angle_deg: float = 45.0,
) -> Target:
    """A target from coordinates: the MRI frame, the head frame (needs ``T_head_mri``), or
    MNI305 / MNI152 (template only: its MRI frame is MNI305). Published TMS coordinates
    are mostly MNI152 millimetres, e.g. left DLPFC (-38, 44, 26): pass ``units="mm"``."""
    p = np.asarray(xyz, dtype=float).reshape(3) * (1e-3 if units == "mm" else 1.0)
    if frame == "head":
        if T_head_mri is None:
            raise ValueError("head-frame coordinates need T_head_mri")
        p = transform_points(np.linalg.inv(np.asarray(T_head_mri, float)), p)
    elif frame in ("mni305", "mni152"):
        if anatomy.mri_space != "mni305":
            raise AnatomyError(
                f"{anatomy.name}: MNI coordinates need the template (no MNI transform known)"
            )
        if frame == "mni152":
            p = transform_points(MNI152_TO_MNI305_MM, p * 1e3) * 1e-3
    elif frame != "mri":
        raise ValueError(f"frame: expected mri, head, mni305 or mni152, got {frame!r}")
    return target_from_cortex_point(
        anatomy, p, name, handle_angle_deg=handle_angle_deg, project=project, source=frame
    )


MAX_LINE_TO_SCALP_M = 0.05  # a pose farther along its axis from the scalp is a mistake


def target_from_axis(
    anatomy: Anatomy,
    origin_mri: np.ndarray,
    axis_mri: np.ndarray,
    handle_mri: np.ndarray,
    name: str = "target",
    *,
    source: str = "import",
) -> Target:
    """A target from a line and a handle, as other navigators store one (a coil pose, or
    a trajectory through a target point), MRI frame, metres.

    The line through ``origin_mri`` along ``axis_mri`` (into the head) enters the scalp at
    the entry point (found backwards when the origin is inside the scalp, forwards when it
    is a coil above it); the target point is the line's first cortex crossing after the
    entry, so a target made by ``target_from_cortex_point`` comes back as it was (unless its
    line crosses the cortex earlier, deep in a sulcus). The handle is made orthogonal to
    the axis. ``AnatomyError`` when the line misses the scalp or the cortex, or the origin
    lies more than ``MAX_LINE_TO_SCALP_M`` from the scalp along it.
    """
    o = np.asarray(origin_mri, dtype=float).reshape(3)
    z = _unit(axis_mri)
    h = np.asarray(handle_mri, dtype=float) - np.dot(handle_mri, z) * z
    if np.linalg.norm(h) < 1e-6:
        raise AnatomyError("the handle is parallel to the coil axis")
    # probed 1 mm back, so an origin on the scalp is found either way
    s = _scalp_distance(anatomy.scalp_index, o, z, -_SCALP_PROBE_M)
    if s is None:
        raise AnatomyError("its axis misses the scalp (wrong space or units?)")
    if abs(s) > MAX_LINE_TO_SCALP_M:
        raise AnatomyError(
            f"{abs(s) * 1e3:.0f} mm from the scalp along its axis, at most "
            f"{MAX_LINE_TO_SCALP_M * 1e3:.0f} mm is accepted (wrong space or units?)"
        )
    entry = o + s * z
    hit = anatomy.cortex_index.cast_one(entry, z)
    if hit is None:
        raise AnatomyError("its axis misses the cortex")
    t, face, bary = hit
    normal = anatomy.cortex_index.normal_at(face, bary)
    return Target(name, entry + t * z, entry, z, _unit(h), _unit(normal), source)


def coil_pose_for_target(
    target: Target, T_head_mri: np.ndarray | None = None, gap_m: float = 0.0
) -> np.ndarray:
    """``T_head_coil`` of a coil on target: centre ``gap_m`` above the entry point along the
    target axis, +z along the axis into the head, handle along the target's handle."""
    t = target.in_head(T_head_mri)
    return coil_pose(t.entry_head - gap_m * t.axis_head, t.axis_head, t.handle_head)


# --------------------------------------------------------------------------- guidance


@dataclass(frozen=True)
class GuidanceErrors:
    """Per-frame errors of a coil against a target (millimetres, degrees).

    ``distance_mm``: stimulation point to target point. ``tilt_deg``: coil axis against
    the target axis. ``handle_deg``: signed rotation of the handle about the target axis
    (right hand about +z into the head), in (-180, 180]. ``gap_mm``: coil-to-scalp along
    the axis (negative: inside the scalp). ``coil_offset_mm``: coil centre to the target
    axis line. ``hit``: the axis meets the cortex (False: nearest-point fallback).
    """

    distance_mm: float
    tilt_deg: float
    handle_deg: float
    gap_mm: float
    coil_offset_mm: float
    hit: bool

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> GuidanceErrors:
        return cls(**{k: (bool(v) if k == "hit" else float(v)) for k, v in d.items()})


def guidance_errors(
    target: Target,
    T_head_coil: np.ndarray | None,
    stim: StimulationPoint | None,
    T_head_mri: np.ndarray | None = None,
) -> GuidanceErrors | None:
    """Errors of this frame, or None when the coil is not tracked."""
    if T_head_coil is None or stim is None:
        return None
    T = np.asarray(T_head_coil, dtype=float)
    t = target.in_head(T_head_mri)
    z = _unit(T[:3, 2])
    tilt = float(np.degrees(np.arctan2(np.linalg.norm(np.cross(z, t.axis_head)), z @ t.axis_head)))
    x = T[:3, 0] - (T[:3, 0] @ t.axis_head) * t.axis_head
    handle = 180.0
    if np.linalg.norm(x) > 1e-9:
        x = x / np.linalg.norm(x)
        handle = float(
            np.degrees(np.arctan2(np.cross(t.handle_head, x) @ t.axis_head, t.handle_head @ x))
        )
    rel = T[:3, 3] - t.entry_head
    offset = float(np.linalg.norm(rel - (rel @ t.axis_head) * t.axis_head))
    return GuidanceErrors(
        float(np.linalg.norm(stim.point_head - t.point_head)) * 1e3,
        tilt,
        handle,
        stim.coil_to_scalp_m * 1e3,
        offset * 1e3,
        stim.hit,
    )


class ThresholdsError(UserError):
    """On-target thresholds that cannot be used; one line naming the field."""


# Largest limits accepted: beyond them "on target" would say nothing (a coil 30 mm or 45
# degrees off stimulates elsewhere). 180 degrees of twist ignores the handle (round coils).
THRESHOLD_MAX = {"distance_mm": 30.0, "tilt_deg": 45.0, "handle_deg": 180.0}
GAP_MAX_MM = 30.0  # a coil 30 mm off the scalp (or "inside" it) is a registration problem
DWELL_MAX_S = 10.0
THRESHOLD_PAIRS = ("distance_mm", "tilt_deg", "handle_deg")
THRESHOLD_GAPS = ("gap_on_mm", "gap_off_mm")
THRESHOLD_DWELLS = ("dwell_on_s", "dwell_off_s")
THRESHOLD_FIELDS = THRESHOLD_PAIRS + THRESHOLD_GAPS + THRESHOLD_DWELLS


def _real(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _pair(v: object, field: str) -> tuple[float, float]:
    if not isinstance(v, list | tuple) or len(v) != 2 or not all(_real(x) for x in v):
        shown = repr(v)
        shown = shown if len(shown) <= 40 else shown[:37] + "..."
        raise ThresholdsError(f"thresholds.{field}: expected two finite numbers, got {shown}")
    return float(v[0]), float(v[1])


@dataclass(frozen=True)
class OnTargetThresholds:
    """Enter/leave limits of the on-target state (hysteresis) and dwell times.

    Each pair is (enter when within, leave when beyond): the gap between them keeps the
    state from flickering with tracking noise. Why the defaults:

    - ``distance_mm`` (2, 3): between NaviNIBS (1 / 1.5 mm) and InVesalius (3 mm); the
      webcam tracking is good to a few tenths of a millimetre to a millimetre, so a
      1 mm limit would be noise, and the motor hotspot is ~5-10 mm across.
    - ``tilt_deg`` (3, 5): NaviNIBS uses 2-4 / 3-6, InVesalius 3; a few degrees of tilt
      moves the field's peak by about a millimetre at cortex depth.
    - ``handle_deg`` (5, 8): the induced current's direction matters less than its place
      (MEPs change little within ~10 degrees of the optimum).
    - ``gap_on_mm`` (-2, 4) / ``gap_off_mm`` (-4, 6): the coil-to-scalp range allowed for
      hair and the registration's ~2 mm scalp fit; negative is "inside" the scalp.
    - ``dwell_on_s`` 0.5 / ``dwell_off_s`` 0.1 (NaviNIBS): on only once held still, off
      at once when the coil leaves.

    Errors are one line naming the field (``thresholds.tilt_deg: ...``): they answer
    ``PATCH /api/targets/{id}`` as they are.
    """

    distance_mm: tuple[float, float] = (2.0, 3.0)
    tilt_deg: tuple[float, float] = (3.0, 5.0)
    handle_deg: tuple[float, float] = (5.0, 8.0)
    gap_on_mm: tuple[float, float] = (-2.0, 4.0)
    gap_off_mm: tuple[float, float] = (-4.0, 6.0)
    dwell_on_s: float = 0.5
    dwell_off_s: float = 0.1

    def __post_init__(self) -> None:
        for name in THRESHOLD_PAIRS:
            self._check_pair(name, *_pair(getattr(self, name), name))
        for name in THRESHOLD_GAPS:
            lo, hi = _pair(getattr(self, name), name)
            if lo > hi:
                raise ThresholdsError(f"thresholds.{name}: low {lo:g} must not exceed high {hi:g}")
            if max(abs(lo), abs(hi)) > GAP_MAX_MM:
                raise ThresholdsError(
                    f"thresholds.{name}: [{lo:g}, {hi:g}] reaches beyond +-{GAP_MAX_MM:g} mm"
                )
        (on_lo, on_hi), (off_lo, off_hi) = self.gap_on_mm, self.gap_off_mm
        if not (off_lo <= on_lo and on_hi <= off_hi):
            raise ThresholdsError(
                f"thresholds.gap_on_mm: [{on_lo:g}, {on_hi:g}] must lie inside "
                f"gap_off_mm [{off_lo:g}, {off_hi:g}]"
            )
        for name in THRESHOLD_DWELLS:
            v = getattr(self, name)
            if not _real(v) or not 0.0 <= v <= DWELL_MAX_S:
                raise ThresholdsError(
                    f"thresholds.{name}: expected seconds from 0 to {DWELL_MAX_S:g}, got {v!r:.40}"
                )

    @staticmethod
    def _check_pair(name: str, enter: float, leave: float) -> None:
        unit = name.rsplit("_", 1)[1]
        if enter < 0:
            raise ThresholdsError(f"thresholds.{name}: enter {enter:g} must be >= 0")
        if enter > leave:
            raise ThresholdsError(
                f"thresholds.{name}: enter {enter:g} must not exceed leave {leave:g}"
            )
        if leave > THRESHOLD_MAX[name]:
            raise ThresholdsError(
                f"thresholds.{name}: leave {leave:g} is above the {THRESHOLD_MAX[name]:g} "
                f"{unit} allowed"
            )

    def to_json(self) -> dict:
        return {k: list(v) if k not in THRESHOLD_DWELLS else v for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, d: object, base: OnTargetThresholds | None = None) -> OnTargetThresholds:
        """Thresholds from JSON, each field optional (taken from ``base``, else the
        defaults): a partial update. ``ThresholdsError`` names the first bad field."""
        if not isinstance(d, dict):
            raise ThresholdsError('thresholds: expected an object such as {"tilt_deg": [3, 5]}')
        unknown = [k for k in d if k not in THRESHOLD_FIELDS]
        if unknown:
            raise ThresholdsError(
                f"thresholds.{str(unknown[0])[:40]}: unknown field (known: "
                f"{', '.join(THRESHOLD_FIELDS)})"
            )
        values = asdict(base or cls())
        for k, v in d.items():
            if k in THRESHOLD_DWELLS:
                if not _real(v):
                    raise ThresholdsError(f"thresholds.{k}: expected seconds, got {v!r:.40}")
                values[k] = float(v)
            else:
                values[k] = _pair(v, k)
        return cls(**values)

    def inside(self, e: GuidanceErrors) -> bool:
        return (
            e.hit
            and e.distance_mm <= self.distance_mm[0]
            and e.tilt_deg <= self.tilt_deg[0]
            and abs(e.handle_deg) <= self.handle_deg[0]
            and self.gap_on_mm[0] <= e.gap_mm <= self.gap_on_mm[1]
        )

    def outside(self, e: GuidanceErrors) -> bool:
        return (
            not e.hit
            or e.distance_mm > self.distance_mm[1]
            or e.tilt_deg > self.tilt_deg[1]
            or abs(e.handle_deg) > self.handle_deg[1]
            or not self.gap_off_mm[0] <= e.gap_mm <= self.gap_off_mm[1]
        )

    def exceeded(self, e: GuidanceErrors, limits: Literal["enter", "leave"] = "enter") -> list[str]:
        """Each limit ``e`` is beyond, with its number and the limit ("tilt 6.1 deg > 5 deg"):
        the "enter" limits say why the coil is not on target yet, "leave" why it left."""
        k = 0 if limits == "enter" else 1
        gap_lo, gap_hi = self.gap_on_mm if k == 0 else self.gap_off_mm
        out = []
        if not e.hit:
            out.append("coil axis misses the cortex")
        if e.distance_mm > self.distance_mm[k]:
            out.append(f"distance {e.distance_mm:.1f} mm > {self.distance_mm[k]:g} mm")
        if e.tilt_deg > self.tilt_deg[k]:
            out.append(f"tilt {e.tilt_deg:.1f} deg > {self.tilt_deg[k]:g} deg")
        if abs(e.handle_deg) > self.handle_deg[k]:
            out.append(f"twist {abs(e.handle_deg):.1f} deg > {self.handle_deg[k]:g} deg")
        if e.gap_mm > gap_hi:
            out.append(f"coil {e.gap_mm:.1f} mm off the scalp > {gap_hi:g} mm")
        elif e.gap_mm < gap_lo:
            if gap_lo <= 0:
                out.append(f"coil {-e.gap_mm:.1f} mm into the scalp > {-gap_lo:g} mm")
            else:
                out.append(f"coil {e.gap_mm:.1f} mm off the scalp < {gap_lo:g} mm")
        return out


class OnTargetMonitor:
    """On-target state that does not flicker: it turns on after the errors have stayed
    within the enter limits for ``dwell_on_s``, and off after they have stayed beyond the
    leave limits (or the coil untracked) for ``dwell_off_s``; in between it holds."""

    def __init__(self, thresholds: OnTargetThresholds | None = None) -> None:
        self.thresholds = thresholds or OnTargetThresholds()
        self.on = False
        self._since: float | None = None
        self._dwell_s = 0.0  # the dwell of the crossing under way (thresholds may change)

    def reset(self) -> None:
        self.on = False
        self._since = None

    @property
    def entering(self) -> bool:
        """Within the enter limits, waiting out the dwell before turning on."""
        return not self.on and self._since is not None

    def dwell_progress(self, time_s: float) -> float | None:
        """How far the crossing under way is through its dwell (0-1); None when none is."""
        if self._since is None:
            return None
        if self._dwell_s <= 0:
            return 1.0
        return min(1.0, max(0.0, (time_s - self._since) / self._dwell_s))

    def explain(self, errors: GuidanceErrors | None) -> list[str]:
        """Why the state is off (or about to turn off), in the words of ``exceeded``; empty
        while on and within the leave limits, or while entering."""
        if errors is None:
            return []
        return self.thresholds.exceeded(errors, "leave" if self.on else "enter")

    def update(self, errors: GuidanceErrors | None, time_s: float) -> bool:
        th = self.thresholds
        if self.on:
            crossing = errors is None or th.outside(errors)
            dwell = th.dwell_off_s
        else:
            crossing = errors is not None and th.inside(errors)
            dwell = th.dwell_on_s
        if not crossing:
            self._since = None
            return self.on
        if self._since is None:
            self._since = time_s
        self._dwell_s = dwell
        if time_s - self._since >= dwell:
            self.on = not self.on
            self._since = None
        return self.on


# --------------------------------------------------------------------------- uncertainty


@dataclass(frozen=True, eq=False)
class StimulationUncertainty:
    """Covariance of the stimulation point from tracking noise, head frame.

    ``cov_head`` (3, 3) m^2; ``axes_mm`` (3,) 1-sigma semi-axes of the error ellipsoid,
    largest first, along the columns of ``axes_head`` (3, 3); ``sigma_mm`` = ``axes_mm[0]``.
    For an axis hit the ellipsoid is flat (the point stays on the cortex).
    """

    cov_head: np.ndarray
    sigma_mm: float
    axes_mm: np.ndarray
    axes_head: np.ndarray

    def to_json(self) -> dict:
        return {
            "cov_head": as_list(self.cov_head),
            "sigma_mm": self.sigma_mm,
            "axes_mm": as_list(self.axes_mm),
            "axes_head": as_list(self.axes_head),
        }

    @classmethod
    def from_json(cls, d: dict) -> StimulationUncertainty:
        return cls(
            np.asarray(d["cov_head"], float),
            float(d["sigma_mm"]),
            np.asarray(d["axes_mm"], float),
            np.asarray(d["axes_head"], float),
        )


def stimulation_jacobian(
    stim: StimulationPoint,
    T_head_coil: np.ndarray,
    perturbation: Perturbation = "right",
    min_cos: float = 0.1,
) -> np.ndarray:
    """d(point_head)/d(delta), shape (3, 6), with delta = [rotation vector, translation].

    An axis hit moves like the intersection of the perturbed ray with the cortex's tangent
    plane, ``dp = (I - d n^T / (n.d)) (do + s dd)``; ``|n.d|`` is floored at ``min_cos`` so
    a grazing axis gives a large but finite sigma. A fallback point slides with the coil
    centre within the tangent plane.
    """
    T = np.asarray(T_head_coil, dtype=float)
    R, o = T[:3, :3], T[:3, 3]
    d = R[:, 2]
    n = stim.normal_head
    s = stim.coil_to_cortex_m
    if perturbation == "right":
        do_dw = np.zeros((3, 3))
        dd_dw = -R @ skew(np.array([0.0, 0.0, 1.0]))
        do_dv = R
    elif perturbation == "left":
        do_dw = -skew(o)
        dd_dw = -skew(d)
        do_dv = np.eye(3)
    else:
        raise ValueError(f"perturbation: expected 'right' or 'left', got {perturbation!r}")
    if stim.hit:
        c = float(n @ d)
        c = np.copysign(max(abs(c), min_cos), c if c != 0 else 1.0)
        P = np.eye(3) - np.outer(d, n) / c
        return P @ np.hstack([do_dw + s * dd_dw, do_dv])
    P = np.eye(3) - np.outer(n, n)
    return P @ np.hstack([do_dw, do_dv])


def stimulation_uncertainty(
    stim: StimulationPoint | None,
    T_head_coil: np.ndarray | None,
    cov_head_coil: np.ndarray | None,
    perturbation: Perturbation = "right",
) -> StimulationUncertainty | None:
    """Propagate the 6x6 pose covariance (see the module docstring) to the point."""
    if stim is None or T_head_coil is None or cov_head_coil is None:
        return None
    cov6 = np.asarray(cov_head_coil, dtype=float)
    if cov6.shape != (6, 6):
        raise ValueError(f"cov_head_coil: expected shape (6, 6), got {cov6.shape}")
    J = stimulation_jacobian(stim, T_head_coil, perturbation)
    cov = J @ cov6 @ J.T
    cov = 0.5 * (cov + cov.T)
    w, V = np.linalg.eigh(cov)
    order = np.argsort(w)[::-1]
    axes = np.sqrt(np.clip(w[order], 0.0, None)) * 1e3
    return StimulationUncertainty(cov, float(axes[0]), axes, V[:, order])


# --------------------------------------------------------------------------- pulses


# What fires a pulse: a key or button, a serial trigger box, an LSL marker, the simulator.
PULSE_SOURCES = ("manual", "serial", "lsl", "sim")
MAX_PULSE_LABEL_CHARS = 200  # a pulse label typed or sent by a device


@dataclass(frozen=True, eq=False)
class StimulationEvent:
    """One TMS pulse: when, where the coil was, what it hit, against which target, and how
    sure the tracking was. ``time_s`` is on the session clock of the poses
    (``navapp.clock``), ``time_unix`` the same instant as Unix time (None in journals
    written before it was recorded). ``source`` says what fired it (``PULSE_SOURCES``);
    ``trigger_time_s`` is a device's own time of the pulse on the same clock (None for a
    key or button), and ``time_s`` the time the pose refers to: for a trigger, the pose
    interpolated at the trigger's time (``navapp.pose_history``), no pose when the coil
    was not tracked then. ``mep`` is the EMG's answer, known only after the MEP window has
    passed (journalled as its own ``mep`` record, ``with_mep``); ``intensity_pct_mso`` the
    stimulator output typed or received when it fired."""

    time_s: float
    T_head_coil: np.ndarray | None
    T_head_mri: np.ndarray | None
    stim: StimulationPoint | None
    target: Target | None
    errors: GuidanceErrors | None
    cov_head_coil: np.ndarray | None
    uncertainty: StimulationUncertainty | None
    on_target: bool | None = None
    label: str = ""
    time_unix: float | None = None
    source: str = "manual"
    trigger_time_s: float | None = None
    mep: MepResult | None = None
    intensity_pct_mso: float | None = None

    def with_mep(self, mep: MepResult | None) -> StimulationEvent:
        return replace(self, mep=mep)

    def to_json(self) -> dict:
        return {
            "time_s": self.time_s,
            "time_unix": self.time_unix,
            "source": self.source,
            "trigger_time_s": self.trigger_time_s,
            "T_head_coil": as_list(self.T_head_coil),
            "T_head_mri": as_list(self.T_head_mri),
            "stim": None if self.stim is None else self.stim.to_json(),
            "target": None if self.target is None else self.target.to_json(),
            "errors": None if self.errors is None else self.errors.to_json(),
            "cov_head_coil": as_list(self.cov_head_coil),
            "uncertainty": None if self.uncertainty is None else self.uncertainty.to_json(),
            "on_target": self.on_target,
            "label": self.label,
            "mep": None if self.mep is None else self.mep.to_json(),
            "intensity_pct_mso": self.intensity_pct_mso,
        }

    @classmethod
    def from_json(cls, d: dict) -> StimulationEvent:
        def sub(key: str, kind: type) -> object:
            return None if d.get(key) is None else kind.from_json(d[key])

        return cls(
            float(d["time_s"]),
            _opt_array(d.get("T_head_coil")),
            _opt_array(d.get("T_head_mri")),
            sub("stim", StimulationPoint),
            sub("target", Target),
            sub("errors", GuidanceErrors),
            _opt_array(d.get("cov_head_coil")),
            sub("uncertainty", StimulationUncertainty),
            d.get("on_target"),
            str(d.get("label", "")),
            None if d.get("time_unix") is None else float(d["time_unix"]),
            pulse_source(d.get("source", "manual")),
            None if d.get("trigger_time_s") is None else float(d["trigger_time_s"]),
            sub("mep", MepResult),
            None if d.get("intensity_pct_mso") is None else float(d["intensity_pct_mso"]),
        )


def pulse_source(value: object) -> str:
    """``value`` if it names a pulse source, else a ``ValueError`` saying which are."""
    if value not in PULSE_SOURCES:
        raise ValueError(f"source: expected one of {', '.join(PULSE_SOURCES)}, got {value!r:.40}")
    return str(value)


def stimulation_event(
    time_s: float,
    anatomy: Anatomy,
    T_head_coil: np.ndarray | None,
    T_head_mri: np.ndarray | None = None,
    target: Target | None = None,
    cov_head_coil: np.ndarray | None = None,
    *,
    perturbation: Perturbation = "right",
    on_target: bool | None = None,
    label: str = "",
    time_unix: float | None = None,
    source: str = "manual",
    trigger_time_s: float | None = None,
    intensity_pct_mso: float | None = None,
) -> StimulationEvent:
    """Record a pulse from this frame's poses (or those interpolated at a trigger's time):
    computes the point, errors and uncertainty."""
    stim = stimulation_point(anatomy, T_head_coil, T_head_mri)
    errors = None if target is None else guidance_errors(target, T_head_coil, stim, T_head_mri)
    unc = stimulation_uncertainty(stim, T_head_coil, cov_head_coil, perturbation)
    return StimulationEvent(
        float(time_s),
        None if T_head_coil is None else np.asarray(T_head_coil, float),
        None if T_head_mri is None else np.asarray(T_head_mri, float),
        stim,
        target,
        errors,
        None if cov_head_coil is None else np.asarray(cov_head_coil, float),
        unc,
        on_target,
        label,
        None if time_unix is None else float(time_unix),
        pulse_source(source),
        None if trigger_time_s is None else float(trigger_time_s),
        intensity_pct_mso=None if intensity_pct_mso is None else float(intensity_pct_mso),
    )
