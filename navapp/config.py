"""The rig: cameras and tagged rigid bodies, as frozen dataclasses validated at load.

``rig.json`` is the contract with outside tools (docs/design.md). Every validation
error names the file and the exact field, e.g.
``rig.json: cameras[1].K: expected shape (3, 3), got (3,)``.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from navapp import atomicio
from navapp.errors import UserError
from navapp.jsonio import read_json

SUPPORTED_FAMILIES = ("tag36h11",)
DIST_LENGTHS = (0, 4, 5, 8, 12, 14)
ORTHONORMAL_TOL = 1e-14  # |R R^T - I| below which a rotation is taken as exact
MAX_ROW_TIME_S = 1e-3  # a 1080-row readout of over a second is no webcam: a unit mistake
# A handheld (browser device) carrying tags that the fixed cameras see: the body ``device``
# serves any one device, ``device:<name>`` the device of that name (several handhelds).
DEVICE_BODY = "device"
DEVICE_NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")  # a browser device's name
# rig.json's optional ``device_offsets``: per device body, ``T_devicebody_cam`` (where the
# device's camera sits in its tag body), when known instead of learned
DEVICE_OFFSETS_KEY = "device_offsets"


class RigError(UserError):
    """A rig description that cannot be used; the message names file and field."""


@dataclass(frozen=True)
class CameraModel:
    """One calibrated camera. ``T_world_cam`` is None while its pose is unknown."""

    name: str
    width: int
    height: int
    K: np.ndarray  # (3, 3)
    dist: np.ndarray  # (n,), OpenCV order k1 k2 p1 p2 k3 ...
    T_world_cam: np.ndarray | None = None  # (4, 4)
    # Rolling shutter: seconds between the exposures of consecutive image rows (row v is
    # exposed v * row_time_s after row 0); 0 for a global shutter.
    row_time_s: float = 0.0

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    def with_pose(self, T_world_cam: np.ndarray | None) -> CameraModel:
        return replace(self, T_world_cam=None if T_world_cam is None else np.array(T_world_cam))


@dataclass(frozen=True)
class TagSpec:
    """A printed tag fixed to a body: ``T_body_tag`` places the tag frame in the body."""

    id: int
    size_m: float
    T_body_tag: np.ndarray  # (4, 4)


@dataclass(frozen=True)
class BodySpec:
    name: str
    tags: tuple[TagSpec, ...]


@dataclass(frozen=True)
class Rig:
    tag_family: str
    cameras: tuple[CameraModel, ...]
    bodies: dict[str, BodySpec]
    extra: dict[str, Any] = field(default_factory=dict)  # unknown top-level keys, kept

    def camera(self, name: str) -> CameraModel:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(name)

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @property
    def has_extrinsics(self) -> bool:
        return all(c.T_world_cam is not None for c in self.cameras)

    def tag_index(self) -> dict[int, tuple[str, TagSpec]]:
        """Tag id -> (body name, tag spec)."""
        return {t.id: (b.name, t) for b in self.bodies.values() for t in b.tags}

    def device_body(self, device: str) -> str | None:
        """The body that carries ``device``'s tags: ``device:<device>``, else ``device``,
        else None (the device is tracked from its own view only)."""
        for name in (f"{DEVICE_BODY}:{device}", DEVICE_BODY):
            if name in self.bodies:
                return name
        return None

    def device_offset(self, body: str) -> np.ndarray | None:
        """``T_devicebody_cam`` given for a device body in rig.json, or None (learned)."""
        T = self.extra.get(DEVICE_OFFSETS_KEY, {}).get(body)
        return None if T is None else np.array(T, float)

    def with_camera_poses(self, T_world_cam: dict[str, np.ndarray]) -> Rig:
        cams = tuple(c.with_pose(T_world_cam.get(c.name, c.T_world_cam)) for c in self.cameras)
        return replace(self, cameras=cams)


def _matrix(value: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise RigError(f"{where}: expected numbers of shape {shape}, got {value!r:.60}") from None
    if arr.shape != shape:
        raise RigError(f"{where}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise RigError(f"{where}: contains non-finite values")
    return arr


def _rigid(value: Any, where: str) -> np.ndarray:
    T = _matrix(value, (4, 4), where)
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise RigError(f"{where}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise RigError(f"{where}: rotation part is not a proper rotation (R R^T != I or det < 0)")
    # Re-orthonormalise so downstream maths sees an exact rotation; one exact to double
    # precision is kept as written, so a rig saved and loaded again (a live recording's
    # rig.json) is the same to the bit and tracks the same.
    if not np.allclose(R @ R.T, np.eye(3), atol=ORTHONORMAL_TOL, rtol=0):
        U, _, Vt = np.linalg.svd(R)
        T[:3, :3] = U @ Vt
    return T


def _require(obj: dict, key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if not isinstance(obj, dict):
        raise RigError(f"{where}: expected an object, got {type(obj).__name__}")
    if key not in obj:
        raise RigError(f"{where}.{key}: missing")
    val = obj[key]
    if kind is int and isinstance(val, bool):
        raise RigError(f"{where}.{key}: expected int, got bool")
    if not isinstance(val, kind):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise RigError(f"{where}.{key}: expected {names}, got {type(val).__name__}")
    return val


def rig_from_dict(data: Any, source: str = "rig.json") -> Rig:
    """Validate a parsed rig.json and build the rig; errors name ``source`` and the field."""
    if not isinstance(data, dict):
        raise RigError(f"{source}: expected a JSON object at the top level")
    family = data.get("tag_family", "tag36h11")
    if family not in SUPPORTED_FAMILIES:
        raise RigError(f"{source}: tag_family: unsupported {family!r} (supported: tag36h11)")
    cams_raw = _require(data, "cameras", list, source)
    if not cams_raw:
        raise RigError(f"{source}: cameras: at least one camera is required")
    cameras = []
    seen_names: set[str] = set()
    for i, c in enumerate(cams_raw):
        w = f"{source}: cameras[{i}]"
        name = _require(c, "name", str, w)
        if not name or "/" in name or name in (".", ".."):
            raise RigError(f"{w}.name: {name!r} is not a usable folder name")
        if name in seen_names:
            raise RigError(f"{w}.name: camera {name!r} declared twice")
        seen_names.add(name)
        width = _require(c, "width", int, w)
        height = _require(c, "height", int, w)
        if width <= 0 or height <= 0:
            raise RigError(f"{w}: width and height must be positive, got {width}x{height}")
        K = _matrix(_require(c, "K", list, w), (3, 3), f"{w}.K")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
            raise RigError(f"{w}.K: expected [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
        if K[0, 1] != 0:
            raise RigError(f"{w}.K: skew K[0][1] = {K[0, 1]} is not supported (OpenCV ignores it)")
        dist_raw = c.get("dist", [])
        dist = np.array(dist_raw, dtype=float) if isinstance(dist_raw, list) else None
        if dist is None or dist.ndim != 1 or len(dist) not in DIST_LENGTHS:
            got = "not a list" if dist is None else f"shape {dist.shape}"
            raise RigError(f"{w}.dist: expected a list of 4, 5, 8, 12 or 14 numbers, got {got}")
        if len(dist) == 14 and (dist[12] != 0 or dist[13] != 0):
            raise RigError(f"{w}.dist: tilted-sensor terms (tauX, tauY) are not supported")
        T_raw = c.get("T_world_cam")
        T = None if T_raw is None else _rigid(T_raw, f"{w}.T_world_cam")
        row_time = c.get("row_time_s", 0.0)
        if (
            isinstance(row_time, bool)
            or not isinstance(row_time, (int, float))
            or not 0.0 <= row_time <= MAX_ROW_TIME_S
        ):
            raise RigError(
                f"{w}.row_time_s: expected seconds per image row (0..{MAX_ROW_TIME_S}), "
                f"got {row_time!r}"
            )
        cameras.append(CameraModel(name, width, height, K, dist, T, float(row_time)))
    poses_known = [c.T_world_cam is not None for c in cameras]
    if any(poses_known) and not all(poses_known):
        raise RigError(f"{source}: cameras: T_world_cam must be given for all cameras or for none")

    bodies_raw = _require(data, "bodies", dict, source)
    bodies: dict[str, BodySpec] = {}
    seen_ids: dict[int, str] = {}
    for bname, b in bodies_raw.items():
        w = f"{source}: bodies.{bname}"
        tags_raw = _require(b, "tags", list, w)
        if not tags_raw:
            raise RigError(f"{w}.tags: a body needs at least one tag")
        tags = []
        for j, t in enumerate(tags_raw):
            tw = f"{w}.tags[{j}]"
            tid = _require(t, "id", int, tw)
            if not 0 <= tid < 587:
                raise RigError(f"{tw}.id: {tid} is not a tag36h11 id (0..586)")
            if tid in seen_ids:
                raise RigError(f"{tw}.id: tag {tid} is already declared in {seen_ids[tid]}")
            seen_ids[tid] = f"bodies.{bname}"
            size = _require(t, "size_m", (int, float), tw)
            if not (math.isfinite(size) and 0.001 <= size <= 1.0):
                raise RigError(f"{tw}.size_m: {size} is not a plausible tag size in metres")
            T_bt = _rigid(_require(t, "T_body_tag", list, tw), f"{tw}.T_body_tag")
            tags.append(TagSpec(tid, float(size), T_bt))
        bodies[bname] = BodySpec(bname, tuple(tags))
        _check_device_body_name(bname, w)
    extra = {k: v for k, v in data.items() if k not in ("tag_family", "cameras", "bodies")}
    if DEVICE_OFFSETS_KEY in extra:
        _check_device_offsets(extra[DEVICE_OFFSETS_KEY], bodies, f"{source}: {DEVICE_OFFSETS_KEY}")
    return Rig(family, tuple(cameras), bodies, extra)


def is_device_body(name: str) -> bool:
    """``device`` or ``device:<name>``: a handheld's tags, not part of head/coil navigation."""
    return name == DEVICE_BODY or name.startswith(DEVICE_BODY + ":")


def _check_device_body_name(name: str, where: str) -> None:
    if not is_device_body(name):
        return
    device = name[len(DEVICE_BODY) + 1 :]
    if name != DEVICE_BODY and not DEVICE_NAME_RE.match(device):
        raise RigError(
            f"{where}: a device body is 'device' or 'device:<name>' with a device name of "
            f"1-32 letters, digits, '-' or '_', got {name!r}"
        )


def _check_device_offsets(value: Any, bodies: dict[str, BodySpec], where: str) -> None:
    if not isinstance(value, dict):
        raise RigError(f"{where}: expected an object of device body -> T_devicebody_cam")
    for body, T in value.items():
        if body not in bodies or not is_device_body(body):
            raise RigError(f"{where}.{body}: no device body {body!r} in bodies")
        _rigid(T, f"{where}.{body}")


def load_rig(path: str | Path) -> Rig:
    return rig_from_dict(read_json(path, RigError), str(path))


def rig_to_dict(rig: Rig) -> dict:
    return {
        "tag_family": rig.tag_family,
        "cameras": [
            {
                "name": c.name,
                "width": c.width,
                "height": c.height,
                "K": c.K.tolist(),
                "dist": c.dist.tolist(),
                "T_world_cam": None if c.T_world_cam is None else c.T_world_cam.tolist(),
                **({"row_time_s": c.row_time_s} if c.row_time_s else {}),
            }
            for c in rig.cameras
        ],
        "bodies": {
            b.name: {
                "tags": [
                    {"id": t.id, "size_m": t.size_m, "T_body_tag": t.T_body_tag.tolist()}
                    for t in b.tags
                ]
            }
            for b in rig.bodies.values()
        },
        **rig.extra,
    }


def save_rig(rig: Rig, path: str | Path) -> None:
    """Write ``rig.json`` atomically: safe over its own input (``--rig X --out X``)."""
    atomicio.write_text(path, json.dumps(rig_to_dict(rig), indent=1))
