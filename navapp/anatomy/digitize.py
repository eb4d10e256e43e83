"""Registration from a digitization: pivot, fiducials, scalp sweep -> ``T_head_mri``.

A digitization is the pointer (or coil) work before navigation; its steps are logged in a
recording's ``session.json`` (the file keeps that name; it is not the clinical session of
``navapp.session``). Why a module of its own: the app (button presses) and a recording
run the same steps and must give the same answers and the same errors. Pure: tracked
poses per frame and the operator's digitization log in, a result out. Nothing is set
anywhere until the whole chain has succeeded, so a step that fails (a pointer never seen
while pivoting) loses nothing the app already had.

The digitization log, ``session.json`` at a recording's root (operator input, not truth)::

    {"steps": [{"kind": "pivot", "name": "pivot", "frames": [0, 89], "divot": "world"},
               {"kind": "fiducial", "name": "nasion", "frames": [113, 135]},
               {"kind": "scalp", "name": "scalp", "frames": [200, 319]},
               {"kind": "coil", "name": "coil", "frames": [335, 899]}]}

``frames`` are inclusive. A pivot's ``divot`` says what the divot is fixed to: "world"
(a block in the room; the pivot is solved from ``T_world_pointer``) or "head" (a divot
on the head reference; solved from ``T_head_pointer``). Fiducial names are the
anatomy's fiducials (nasion, lpa, rpa) or 10-20 labels. The tool is a pointer body
(its tip from the pivot) or the coil, whose centre (the coil frame's origin) is the tip.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from navapp import atomicio
from navapp.anatomy.errors import AnatomyError, RegistrationError
from navapp.anatomy.meshio import FIDUCIALS
from navapp.anatomy.model import Anatomy
from navapp.anatomy.registration import (
    IcpResult,
    Registration,
    Scaling,
    refine_icp,
    register_fiducials,
)
from navapp.calibration.pivot import PivotError, pivot_calibration
from navapp.errors import UserError
from navapp.geometry import as_list, inv_T, transform_points
from navapp.jsonio import read_json

STEP_KINDS = ("pivot", "fiducial", "scalp", "coil")
DIVOTS = ("world", "head")
COIL = "coil"
MAX_SCALP_POINTS = 300  # ICP cost grows with the points; more than this adds nothing

# frame -> body -> T_world_body (None: not tracked in that frame)
PoseTable = Mapping[int, Mapping[str, np.ndarray | None]]


class DigitizationLogError(UserError):
    """A digitization log that cannot be used; the message names the file and the field."""


class DigitizationError(RegistrationError):
    """A digitization step that gives no usable answer; the message names the step."""


@dataclass(frozen=True)
class DigitizationStep:
    """One logged operator step over frames ``first``..``last`` (inclusive)."""

    kind: str
    name: str
    first: int
    last: int
    divot: str | None = None  # pivot steps: "world" or "head"

    @property
    def frames(self) -> range:
        return range(self.first, self.last + 1)

    @property
    def label(self) -> str:
        return f"{self.kind} step {self.name!r} (frames {self.first}-{self.last})"

    def to_json(self) -> dict:
        d: dict = {"kind": self.kind, "name": self.name, "frames": [self.first, self.last]}
        if self.divot is not None:
            d["divot"] = self.divot
        return d


def parse_digitization_log(
    data: object, source: str = "session.json"
) -> tuple[DigitizationStep, ...]:
    """Steps from the JSON form; errors name the field, e.g. ``steps[2].frames``."""
    if not isinstance(data, Mapping) or not isinstance(data.get("steps"), list):
        raise DigitizationLogError(f"{source}: expected an object with a list 'steps'")
    steps = []
    for i, s in enumerate(data["steps"]):
        where = f"{source}: steps[{i}]"
        if not isinstance(s, Mapping):
            raise DigitizationLogError(f"{where}: expected an object")
        kind = s.get("kind")
        if kind not in STEP_KINDS:
            raise DigitizationLogError(
                f"{where}.kind: expected one of {', '.join(STEP_KINDS)}, got {kind!r}"
            )
        name = s.get("name", kind)
        if not isinstance(name, str) or not name:
            raise DigitizationLogError(f"{where}.name: expected a non-empty string")
        fr = s.get("frames")
        if (
            not isinstance(fr, list)
            or len(fr) != 2
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in fr)
        ):
            raise DigitizationLogError(
                f"{where}.frames: expected [first, last] frame numbers, got {fr!r}"
            )
        if fr[0] < 0 or fr[1] < fr[0]:
            raise DigitizationLogError(f"{where}.frames: expected 0 <= first <= last, got {fr}")
        divot = s.get("divot", "world" if kind == "pivot" else None)
        if kind == "pivot" and divot not in DIVOTS:
            raise DigitizationLogError(f"{where}.divot: expected 'world' or 'head', got {divot!r}")
        steps.append(DigitizationStep(kind, name, fr[0], fr[1], divot if kind == "pivot" else None))
    return tuple(steps)


def load_digitization_log(path: str | Path) -> tuple[DigitizationStep, ...]:
    return parse_digitization_log(read_json(path, DigitizationLogError), str(path))


def digitization_log_to_json(steps: Sequence[DigitizationStep]) -> dict:
    return {"steps": [s.to_json() for s in steps]}


# --------------------------------------------------------------------------- poses


def poses_from_results(results: Iterable) -> dict[int, dict[str, np.ndarray | None]]:
    """A pose table from tracking results (``FrameResult``: ``.frame``, ``.bodies``)."""
    return {
        r.frame: {n: None if p is None else p.T_world_body for n, p in r.bodies.items()}
        for r in results
    }


def poses_from_jsonl(path: str | Path) -> dict[int, dict[str, np.ndarray | None]]:
    """A pose table from a ``navapp track`` output (its ``T_world_<body>`` keys)."""
    path = Path(path)
    table: dict[int, dict[str, np.ndarray | None]] = {}
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise DigitizationLogError(f"{path}: cannot read ({e.strerror})") from None
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            frame = int(d["frame"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            raise DigitizationLogError(
                f"{path}: line {i}: expected a JSON object with 'frame'"
            ) from None
        row = {}
        for k, v in d.items():
            if k.startswith("T_world_") and not k.endswith("_raw"):
                row[k[len("T_world_") :]] = None if v is None else np.asarray(v, dtype=float)
        table[frame] = row
    return table


def _tool_poses(
    poses: PoseTable, step: DigitizationStep, tool: str, in_head: bool
) -> tuple[list[int], np.ndarray]:
    """Frames of the step where the tool (and the head, if needed) is tracked, and its poses
    (``T_head_tool`` or ``T_world_tool``), (n, 4, 4)."""
    frames, out = [], []
    for f in step.frames:
        row = poses.get(f)
        if row is None:
            continue
        T_tool = row.get(tool)
        if T_tool is None:
            continue
        if in_head:
            T_head = row.get("head")
            if T_head is None:
                continue
            T_tool = inv_T(np.asarray(T_head)) @ np.asarray(T_tool)
        frames.append(f)
        out.append(np.asarray(T_tool, dtype=float))
    return frames, np.array(out).reshape(-1, 4, 4)


def _not_seen(step: DigitizationStep, tool: str, n: int, need: int, in_head: bool) -> str:
    what = f"the {tool!r} body" + (" and the head" if in_head else "")
    seen = step.last - step.first + 1
    return (
        f"{step.label}: {what} tracked in {n} of {seen} frames, need at least {need} "
        f"(was the {tool} in view of the cameras, and is it a body in rig.json?)"
    )


# --------------------------------------------------------------------------- steps


@dataclass(frozen=True, eq=False)
class PivotCalibration:
    """Tip of the tool in its own frame from one pivot step."""

    step: DigitizationStep
    tip_tool: np.ndarray  # (3,) m
    pivot_point: np.ndarray  # (3,) m, in the divot's frame (world or head)
    rms_mm: float
    frames_used: int
    frames_tracked: int


def calibrate_pivot(
    poses: PoseTable,
    step: DigitizationStep,
    tool: str = "pointer",
    *,
    min_frames: int = 10,
    min_fraction: float = 0.3,
    max_rms_mm: float = 3.0,
) -> PivotCalibration:
    """Pivot calibration over a step's frames, with frames off by > 3 sigma dropped.

    Raises ``DigitizationError`` naming the step when the tool is seen in fewer than
    ``max(min_frames, min_fraction * frames)`` frames, when it hardly rotated, or when the
    residual RMS exceeds ``max_rms_mm`` (the tip slipped out of the divot).
    """
    in_head = step.divot == "head"
    frames, T = _tool_poses(poses, step, tool, in_head)
    need = max(min_frames, int(np.ceil(min_fraction * len(step.frames))))
    if len(frames) < need:
        raise DigitizationError(_not_seen(step, tool, len(frames), need, in_head))
    try:
        res = pivot_calibration(T)
        r = np.linalg.norm(
            np.einsum("nij,j->ni", T[:, :3, :3], res.tip_pointer) + T[:, :3, 3] - res.pivot_tracker,
            axis=1,
        )
        keep = r <= max(3.0 * 1.4826 * float(np.median(r)), 0.5e-3)
        if not keep.all():
            res = pivot_calibration(T[keep])
    except PivotError as e:
        raise DigitizationError(f"{step.label}: {e}") from None
    if res.rms_mm > max_rms_mm:
        raise DigitizationError(
            f"{step.label}: pivot RMS {res.rms_mm:.2f} mm exceeds {max_rms_mm:.1f} mm "
            "(did the tip slip in the divot?); repeat the pivot"
        )
    return PivotCalibration(
        step, res.tip_pointer, res.pivot_tracker, res.rms_mm, int(keep.sum()), len(frames)
    )


@dataclass(frozen=True, eq=False)
class DigitizedPoint:
    """A landmark touched with the tool: the tip in the head frame over the still frames."""

    step: DigitizationStep
    point_head: np.ndarray  # (3,) m
    frames_used: int
    frames_tracked: int
    spread_mm: float  # RMS distance of the used frames' tips from their mean


def digitize_fiducial(
    poses: PoseTable,
    step: DigitizationStep,
    tool: str,
    tip_tool: np.ndarray,
    *,
    still_mm: float = 1.0,
    min_frames: int = 3,
) -> DigitizedPoint:
    """Mean tip (head frame) over the step's still frames.

    Still: within ``max(still_mm, 2.5 sigma)`` of the median tip (sigma robust from the
    median distance), which drops the frames where the tip still slides into place
    after an early button press.
    """
    frames, T = _tool_poses(poses, step, tool, in_head=True)
    if len(frames) < min_frames:
        raise DigitizationError(_not_seen(step, tool, len(frames), min_frames, True))
    tips = np.einsum("nij,j->ni", T[:, :3, :3], tip_tool) + T[:, :3, 3]
    d = np.linalg.norm(tips - np.median(tips, axis=0), axis=1)
    still = d <= max(still_mm * 1e-3, 2.5 * 1.4826 * float(np.median(d)))
    if still.sum() < min_frames:
        raise DigitizationError(
            f"{step.label}: the tip was still in only {int(still.sum())} frames "
            f"(need {min_frames}); hold the tip on the point"
        )
    p = tips[still].mean(axis=0)
    spread = float(np.sqrt(np.mean(np.sum((tips[still] - p) ** 2, axis=1)))) * 1000.0
    return DigitizedPoint(step, p, int(still.sum()), len(frames), spread)


def scalp_points(
    poses: PoseTable, steps: Sequence[DigitizationStep], tool: str, tip_tool: np.ndarray
) -> np.ndarray:
    """Tip (head frame) in every frame of the scalp steps where tool and head are tracked."""
    pts = []
    for step in steps:
        _, T = _tool_poses(poses, step, tool, in_head=True)
        if len(T):
            pts.append(np.einsum("nij,j->ni", T[:, :3, :3], tip_tool) + T[:, :3, 3])
    return np.concatenate(pts) if pts else np.zeros((0, 3))


# --------------------------------------------------------------------------- registration


@dataclass(frozen=True, eq=False)
class DigitizationResult:
    """Everything a digitization produced; ``to_json`` is the registration file."""

    T_head_mri: np.ndarray
    scaling: Scaling
    scale: np.ndarray  # (3,)
    tool: str
    tip_tool: np.ndarray  # (3,) m, tool frame
    pivot: PivotCalibration | None  # None: coil, or a tip given from an earlier calibration
    fiducials: dict[str, DigitizedPoint]
    fiducial_registration: Registration
    fiducial_error_mm: dict[str, float]  # after ICP: template landmark to digitized point
    icp: IcpResult | None
    scalp_points_head: np.ndarray  # (N, 3)
    anatomy: str
    warnings: list[str] = field(default_factory=list)

    @property
    def fre_mm(self) -> dict[str, float]:
        return self.fiducial_registration.fre_by_name()

    def to_json(self) -> dict:
        icp = self.icp
        return {
            "T_head_mri": as_list(self.T_head_mri),
            "scaling": self.scaling,
            "scale": [float(s) for s in self.scale],
            "anatomy": self.anatomy,
            "tool": self.tool,
            "tip_pointer": [float(x) for x in self.tip_tool],
            "pivot_rms_mm": None if self.pivot is None else self.pivot.rms_mm,
            "pivot_frames": None if self.pivot is None else self.pivot.frames_used,
            "fiducials_head": {k: as_list(v.point_head) for k, v in self.fiducials.items()},
            "fiducial_frames": {k: v.frames_used for k, v in self.fiducials.items()},
            "fre_mm": self.fre_mm,
            "fre_rms_mm": self.fiducial_registration.fre_rms_mm,
            "fiducial_error_mm": self.fiducial_error_mm,
            "icp_rms_mm": None if icp is None else icp.rms_mm,
            "icp_outliers": None if icp is None else icp.n_outliers,
            "icp_converged": None if icp is None else icp.converged,
            "n_scalp_points": len(self.scalp_points_head),
            "warnings": list(self.warnings),
        }

    def write(self, path: str | Path) -> None:
        """Write ``to_json`` atomically: an existing file is replaced only by a whole one."""
        atomicio.write_text(path, json.dumps(self.to_json(), indent=1))

    def summary_lines(self) -> list[str]:
        out = []
        if self.pivot is not None:
            p = self.pivot
            out.append(
                f"pivot: tip {np.round(self.tip_tool * 1000, 2).tolist()} mm, RMS "
                f"{p.rms_mm:.2f} mm over {p.frames_used}/{p.frames_tracked} frames"
            )
        elif self.tool == COIL:
            out.append("tool: the coil's centre")
        for k, v in self.fiducials.items():
            out.append(
                f"{k}: {v.frames_used}/{v.frames_tracked} still frames, spread "
                f"{v.spread_mm:.2f} mm, FRE {self.fre_mm[k]:.2f} mm, after ICP "
                f"{self.fiducial_error_mm[k]:.2f} mm"
            )
        if self.icp is not None:
            out.append(
                f"scalp: {len(self.scalp_points_head)} points, ICP RMS {self.icp.rms_mm:.2f} mm, "
                f"{self.icp.n_outliers} outliers, scale {np.round(self.scale, 4).tolist()}"
            )
        out.extend(f"warning: {w}" for w in self.warnings)
        return out


def _landmark_mri(anatomy: Anatomy, step: DigitizationStep) -> tuple[str, np.ndarray]:
    key = step.name.lower()
    if key in anatomy.fiducials_mri:
        return key, anatomy.fiducials_mri[key]
    try:
        return step.name, anatomy.eeg_position_mri(step.name)
    except AnatomyError:
        raise DigitizationError(
            f"{step.label}: {anatomy.name} has no landmark {step.name!r} "
            f"(fiducials {', '.join(sorted(anatomy.fiducials_mri))} or a 10-20 label)"
        ) from None


def _tool_tip(
    poses: PoseTable, steps: Sequence[DigitizationStep], tool: str, warnings: list[str]
) -> PivotCalibration:
    """The latest pivot step that works; a failed redo falls back to an earlier one."""
    pivots = [s for s in steps if s.kind == "pivot"]
    if not pivots:
        raise DigitizationError(
            f"the digitization has no pivot step: the tip of {tool!r} is unknown (pivot it, "
            "give the tip of an earlier calibration, or digitize with the coil)"
        )
    errors = []
    for step in reversed(pivots):
        try:
            cal = calibrate_pivot(poses, step, tool)
        except DigitizationError as e:
            errors.append(str(e))
            continue
        warnings.extend(f"ignored: {e}" for e in errors)
        return cal
    raise DigitizationError(errors[0])


def register_digitization(
    poses: PoseTable,
    steps: Sequence[DigitizationStep],
    anatomy: Anatomy,
    *,
    tool: str = "pointer",
    scaling: Scaling = "isotropic",
    tip_tool: np.ndarray | None = None,
    landmark_weight: float = 0.3,
) -> DigitizationResult:
    """``T_head_mri`` from a digitization: tip (pivot), fiducials, then ICP on the scalp points.

    ``tool="coil"`` digitizes with the coil's centre (no pivot). ``tip_tool`` skips the
    pivot with a tip from an earlier calibration. With ``scaling="anisotropic"`` the
    fiducials give an isotropic start (three points fix no per-axis scale) and the ICP
    the per-axis scale.
    """
    warnings: list[str] = []
    pivot = None
    if tip_tool is not None:
        tip = np.asarray(tip_tool, dtype=float).reshape(3)
    elif tool == COIL:
        tip = np.zeros(3)
    else:
        pivot = _tool_tip(poses, steps, tool, warnings)
        tip = pivot.tip_tool

    fid_steps = [s for s in steps if s.kind == "fiducial"]
    digitized: dict[str, DigitizedPoint] = {}
    fid_mri: dict[str, np.ndarray] = {}
    for step in fid_steps:
        name, p_mri = _landmark_mri(anatomy, step)
        if name in digitized:
            warnings.append(f"{name} digitized again in {step.label}: the later one is used")
        digitized[name] = digitize_fiducial(poses, step, tool, tip)
        fid_mri[name] = p_mri
    missing = [k for k in FIDUCIALS if k not in digitized]
    if len(digitized) < 3:
        raise DigitizationError(
            f"the digitization has {len(digitized)} landmarks, need at least 3 "
            f"(missing fiducial steps: {', '.join(missing)})"
        )
    fid_head = {k: v.point_head for k, v in digitized.items()}
    start_scaling: Scaling = "isotropic" if scaling == "anisotropic" else scaling
    try:
        reg = register_fiducials(fid_mri, fid_head, start_scaling)
    except RegistrationError as e:
        raise DigitizationError(f"fiducial registration: {e}") from None

    scalp_steps = [s for s in steps if s.kind == "scalp"]
    pts = scalp_points(poses, scalp_steps, tool, tip)
    if len(pts) > MAX_SCALP_POINTS:
        pts = pts[np.linspace(0, len(pts) - 1, MAX_SCALP_POINTS).round().astype(int)]
    icp = None
    T = reg.T_head_mri
    if not scalp_steps:
        warnings.append("no scalp step: registration from the fiducials alone")
    else:
        n_min = {"none": 6, "isotropic": 7, "anisotropic": 9}[scaling]
        if len(pts) < n_min:
            where = ", ".join(s.label for s in scalp_steps)
            raise DigitizationError(
                f"{where}: {len(pts)} scalp points with {tool!r} and the head tracked, "
                f"need at least {n_min} for scaling={scaling!r}"
            )
        icp = refine_icp(
            anatomy.scalp_index,
            pts,
            reg,
            scaling,
            landmarks=(fid_mri, fid_head),
            landmark_weight=landmark_weight,
        )
        T = icp.T_head_mri
        if not icp.converged:
            warnings.append(f"ICP did not converge in {icp.iterations} iterations")
    names = list(fid_mri)
    moved = transform_points(T, np.array([fid_mri[k] for k in names]))
    fid_err = {
        k: float(np.linalg.norm(moved[i] - fid_head[k]) * 1000.0) for i, k in enumerate(names)
    }
    scale = np.linalg.norm(T[:3, :3], axis=0)
    return DigitizationResult(
        T,
        scaling,
        scale,
        tool,
        tip,
        pivot,
        digitized,
        reg,
        fid_err,
        icp,
        pts,
        anatomy.name,
        warnings,
    )
