"""The Unity boundary: navapp's frames to Unity's, and the JSON-lines message schema.

This module is the one place where a navapp pose becomes a Unity pose (docs/design.md).

navapp frames are right-handed, metres; the head frame is RAS (x right ear, y nose, z up)
and the simulated rig's world is z up. Unity is left-handed, y up, x right, z forward.
Every frame F maps to a Unity frame whose axes are F's (x, z, y):

    p_unity = C @ p_navapp,   R_unity = C @ R_navapp @ C,   C = [[1,0,0],[0,0,1],[0,1,0]]

C swaps y and z; it is a reflection (det -1), which is what turns right-handed into
left-handed, and its own inverse. On quaternions (Unity's numeric convention is the usual
Hamilton one, so its matrix formula is ours): navapp (w, x, y, z) becomes Unity
(x, y, z, w) = (-x, -z, -y, w). Positions stay in metres. Meshes take the same C on their
vertices and reversed triangle winding (``mesh_to_unity``).

Messages are dataclasses made only of what Unity's ``JsonUtility`` reads into plain
``[Serializable]`` classes: numbers, bools, strings, ``Vec3`` as ``{"x","y","z"}``
(``Vector3``), ``Quat`` as ``{"x","y","z","w"}`` (``Quaternion``), arrays of those as
fields, never a top-level array, a dictionary or null. "Not tracked" is therefore a
``tracked: false`` flag with a zero position and an identity rotation, never a stale pose.
``unity/NavappMessages.cs`` mirrors these classes; a test compares their field names.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields, is_dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from navapp import __version__
from navapp.errors import UserError
from navapp.geometry import R_from_quat_wxyz, pose_sigma_mm_deg, quat_wxyz_from_R

if TYPE_CHECKING:
    from navapp.pipeline import NavState
    from navapp.targeting import GuidanceErrors, StimulationEvent, StimulationPoint, Target

SCHEMA = 1
C_UNITY = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
DIGITS = 7  # 0.1 um and 1e-7 in quaternions: below float32, which Unity reads them into
MAX_LINE_BYTES = 4096
COMMANDS = ("set_target", "log_pulse", "set_rate", "auth")
COMMAND_FIELDS = ("command", "ref", "id", "label", "hz", "token")  # what clients may send


# ---- conversions ------------------------------------------------------------------------
@dataclass(slots=True, frozen=True)
class Vec3:
    """Unity ``Vector3``."""

    x: float
    y: float
    z: float


@dataclass(slots=True, frozen=True)
class Quat:
    """Unity ``Quaternion`` (x, y, z, w)."""

    x: float
    y: float
    z: float
    w: float


ZERO = Vec3(0.0, 0.0, 0.0)
IDENTITY = Quat(0.0, 0.0, 0.0, 1.0)


def _r(v: float) -> float:
    return round(float(v), DIGITS)


def vec_to_unity(p: np.ndarray) -> Vec3:
    """A navapp point or direction (metres) in Unity axes: (x, z, y)."""
    x, y, z = np.asarray(p, float).tolist()
    return Vec3(round(x, DIGITS), round(z, DIGITS), round(y, DIGITS))


def rotation_to_unity(R: np.ndarray) -> Quat:
    """A navapp rotation matrix as a Unity quaternion: ``C @ R @ C`` = (-x, -z, -y, w)."""
    w, x, y, z = quat_wxyz_from_R(R).tolist()
    return Quat(round(-x, DIGITS), round(-z, DIGITS), round(-y, DIGITS), round(w, DIGITS))


def vec_from_unity(v: Vec3 | dict) -> np.ndarray:
    """The inverse of ``vec_to_unity`` (clients and tests)."""
    d = _as_dict(v)
    return np.array([d["x"], d["z"], d["y"]], float)


def rotation_from_unity(q: Quat | dict) -> np.ndarray:
    """The navapp rotation matrix of a Unity quaternion (inverse of ``rotation_to_unity``)."""
    d = _as_dict(q)
    return R_from_quat_wxyz(np.array([d["w"], -d["x"], -d["z"], -d["y"]], float))


def T_from_unity(position: Vec3 | dict, rotation: Quat | dict) -> np.ndarray:
    """navapp 4x4 ``T_a_b`` from a Unity position and rotation of frame b in frame a."""
    T = np.eye(4)
    T[:3, :3] = rotation_from_unity(rotation)
    T[:3, 3] = vec_from_unity(position)
    return T


def mesh_to_unity(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (n, 3) and triangles (m, 3) for a Unity ``Mesh``: C on every vertex and
    reversed winding, so the faces that were outward (counter-clockwise) stay front faces
    (Unity: clockwise seen from the front)."""
    v = np.asarray(vertices, float)[:, [0, 2, 1]]
    f = np.asarray(faces, np.int64)[:, [0, 2, 1]]
    return v, f


def _as_dict(v: Any) -> dict:
    return v if isinstance(v, dict) else {f.name: getattr(v, f.name) for f in fields(v)}


# ---- schema -----------------------------------------------------------------------------
@dataclass(slots=True)
class BodyPose:
    """A tracked body in the world (tracker) frame. ``sigma_*``: 1-sigma pose uncertainty."""

    name: str
    tracked: bool
    position: Vec3
    rotation: Quat
    sigma_mm: float
    sigma_deg: float
    tags: int  # tags used in this frame
    cameras: int  # cameras that saw them


@dataclass(slots=True)
class RelativePose:
    """A pose in the head frame (the coil, filtered like the stimulation point)."""

    tracked: bool
    position: Vec3
    rotation: Quat
    sigma_mm: float
    sigma_deg: float


@dataclass(slots=True)
class ScaledPose:
    """The registration ``T_head_mri`` as Unity's T*R*S: ``scale`` is per MRI axis, in the
    brain object's local (Unity) axes; the brain mesh's vertices are in MRI metres."""

    position: Vec3
    rotation: Quat
    scale: Vec3


@dataclass(slots=True)
class Stimulation:
    """Where the coil axis meets the cortex, head frame. ``hit`` false: nearest point."""

    valid: bool
    hit: bool
    point: Vec3
    normal: Vec3  # outward cortex normal
    coil_to_cortex_mm: float
    coil_to_scalp_mm: float
    sigma_mm: float  # largest 1-sigma semi-axis from tracking noise (0: unknown)


@dataclass(slots=True)
class TargetInfo:
    """A target in the head frame: cortex point, desired coil axis (+z, into the head) and
    handle (+x), outward normal."""

    id: str
    name: str
    source: str
    point: Vec3
    axis: Vec3
    handle: Vec3
    normal: Vec3


@dataclass(slots=True)
class Guidance:
    """Errors of the coil against the active target (navapp's definitions, docs/design.md)."""

    valid: bool
    distance_mm: float
    tilt_deg: float
    handle_deg: float  # right-handed about the target axis in navapp's (not Unity's) sense
    gap_mm: float
    coil_offset_mm: float
    hit: bool


@dataclass(slots=True)
class HelloMessage:
    """First line on every connection: what the stream is and how to talk to it."""

    type: str = "hello"
    schema: int = SCHEMA
    app: str = "navapp"
    version: str = __version__
    units: str = "m"
    frame: str = "unity: left-handed, y up; unity (x, y, z) = navapp (x, z, y)"
    max_hz: float = 60.0
    auth_required: bool = False
    bodies: list[str] = field(default_factory=list)
    commands: list[str] = field(default_factory=lambda: list(COMMANDS))


@dataclass(slots=True)
class PoseMessage:
    """One tracking update. World poses are in the tracker (world) frame; ``coil_in_head``,
    ``mri_in_head``, ``stim`` and ``target`` are in the head frame."""

    type: str
    schema: int
    seq: int  # per stream, counts every published update (gaps: this client skipped)
    frame: int  # navapp's frame-set index
    timestamp_s: float  # capture time on navapp's session clock (navapp/clock.py, seconds)
    time_unix: float  # the same instant as Unix time
    latency_ms: float  # capture to tracked
    head: BodyPose
    coil: BodyPose
    coil_in_head: RelativePose
    mri_in_head: ScaledPose
    stim: Stimulation
    has_target: bool
    target: TargetInfo
    guidance: Guidance
    on_target: bool


@dataclass(slots=True)
class TargetsMessage:
    """The target list, on connect and whenever it changes."""

    type: str
    schema: int
    active: str  # "" when no target is active
    targets: list[TargetInfo]


@dataclass(slots=True)
class PulseMessage:
    """A stimulation pulse was logged (by any client or the web UI), with its poses."""

    type: str
    schema: int
    seq: int  # 1 for the session's first pulse
    time_s: float  # session clock, the clock of the poses' timestamp_s
    time_unix: float  # the same instant as Unix time (0.0 for a pulse journalled without it)
    label: str
    on_target: bool
    coil_in_head: RelativePose
    stim: Stimulation
    has_target: bool
    target: TargetInfo
    guidance: Guidance


@dataclass(slots=True)
class AckMessage:
    """A command was carried out."""

    type: str
    schema: int
    command: str
    ref: str  # the command's "ref", echoed
    detail: str


@dataclass(slots=True)
class ErrorMessage:
    """A line was refused; the connection stays open."""

    type: str
    schema: int
    error: str
    command: str
    ref: str
    line: str  # the start of the offending line


@dataclass(slots=True)
class MeshFile:
    """A mesh in Unity axes for ``Mesh.vertices`` / ``Mesh.triangles`` (flat arrays)."""

    name: str
    frame: str
    vertices: list[float]
    triangles: list[int]


MESSAGE_CLASSES = (
    HelloMessage,
    PoseMessage,
    TargetsMessage,
    PulseMessage,
    AckMessage,
    ErrorMessage,
)
SCHEMA_CLASSES = (
    Vec3,
    Quat,
    BodyPose,
    RelativePose,
    ScaledPose,
    Stimulation,
    TargetInfo,
    Guidance,
    *MESSAGE_CLASSES,
    MeshFile,
)


_FIELDS: dict[type, tuple[str, ...]] = {}
_SCALARS = (float, int, str, bool, type(None))


def plain(obj: Any) -> Any:
    """A schema object as JSON-ready dicts and lists (faster than ``dataclasses.asdict``)."""
    t = type(obj)
    if t in _SCALARS:
        return obj
    names = _FIELDS.get(t)
    if names is not None:
        return {k: plain(getattr(obj, k)) for k in names}
    if isinstance(obj, list | tuple):
        return [plain(v) for v in obj]
    if is_dataclass(obj):
        _FIELDS[t] = tuple(f.name for f in fields(obj))
        return plain(obj)
    return obj


def encode(msg: Any) -> bytes:
    """One JSON line (UTF-8, ``\\n``-terminated); "type" is always the first key."""
    return (json.dumps(plain(msg), separators=(",", ":"), allow_nan=False) + "\n").encode()


# ---- from navapp state ------------------------------------------------------------------
def _fin(v: float | None) -> float:
    return 0.0 if v is None or not math.isfinite(v) else _r(v)


def _sigmas(cov: np.ndarray | None) -> tuple[float, float]:
    """RMS translation (mm) and rotation (deg) sigma of a 6x6 [rotation, translation] cov."""
    if cov is None:
        return 0.0, 0.0
    t, r = pose_sigma_mm_deg(cov)
    return _fin(t), _fin(r)


def body_pose(name: str, T: np.ndarray | None, status: Any = None) -> BodyPose:
    if T is None:
        return BodyPose(name, False, ZERO, IDENTITY, 0.0, 0.0, 0, 0)
    s = status
    return BodyPose(
        name,
        True,
        vec_to_unity(T[:3, 3]),
        rotation_to_unity(T[:3, :3]),
        _fin(getattr(s, "sigma_mm", None)),
        _fin(getattr(s, "sigma_deg", None)),
        len(getattr(s, "tags", ())),
        len(getattr(s, "cameras", ())),
    )


def relative_pose(T: np.ndarray | None, cov: np.ndarray | None) -> RelativePose:
    if T is None:
        return RelativePose(False, ZERO, IDENTITY, 0.0, 0.0)
    smm, sdeg = _sigmas(cov)
    return RelativePose(True, vec_to_unity(T[:3, 3]), rotation_to_unity(T[:3, :3]), smm, sdeg)


def scaled_pose(T_head_mri: np.ndarray) -> ScaledPose:
    """``T_head_mri = [R @ diag(s) | t]`` as Unity TRS (scale axes follow C too)."""
    L = np.asarray(T_head_mri, float)[:3, :3]
    s = np.linalg.norm(L, axis=0)
    return ScaledPose(vec_to_unity(T_head_mri[:3, 3]), rotation_to_unity(L / s), vec_to_unity(s))


def stimulation(stim: StimulationPoint | None, sigma_mm: float | None) -> Stimulation:
    if stim is None:
        return Stimulation(False, False, ZERO, ZERO, 0.0, 0.0, 0.0)
    return Stimulation(
        True,
        bool(stim.hit),
        vec_to_unity(stim.point_head),
        vec_to_unity(stim.normal_head),
        _fin(1000.0 * stim.coil_to_cortex_m),
        _fin(1000.0 * stim.coil_to_scalp_m),
        _fin(sigma_mm),
    )


NO_TARGET = TargetInfo("", "", "", ZERO, ZERO, ZERO, ZERO)


def target_info(tid: str | None, target: Target | None, T_head_mri: np.ndarray) -> TargetInfo:
    if target is None:
        return NO_TARGET
    t = target.in_head(T_head_mri)
    return TargetInfo(
        tid or "",
        target.name,
        target.source,
        vec_to_unity(t.point_head),
        vec_to_unity(t.axis_head),
        vec_to_unity(t.handle_head),
        vec_to_unity(t.normal_head),
    )


def guidance(e: GuidanceErrors | None) -> Guidance:
    if e is None:
        return Guidance(False, 0.0, 0.0, 0.0, 0.0, 0.0, False)
    return Guidance(
        True,
        _fin(e.distance_mm),
        _fin(e.tilt_deg),
        _fin(e.handle_deg),
        _fin(e.gap_mm),
        _fin(e.coil_offset_mm),
        bool(e.hit),
    )


def pose_message(st: NavState, seq: int) -> PoseMessage:
    """The Unity update of one ``NavState``."""
    bodies = st.bodies
    sigma = None if st.uncertainty is None else st.uncertainty.sigma_mm
    return PoseMessage(
        "pose",
        SCHEMA,
        seq,
        int(st.index),
        round(st.timestamp_s, 6),
        round(st.time_unix, 6),
        round(st.latency_ms, 3),
        body_pose("head", st.T_world_head, bodies.get("head")),
        body_pose("coil", st.T_world_coil, bodies.get("coil")),
        relative_pose(st.T_head_coil, st.cov_head_coil),
        scaled_pose(st.T_head_mri),
        stimulation(st.stim, sigma),
        st.target is not None,
        target_info(st.target_id, st.target, st.T_head_mri),
        guidance(st.errors),
        bool(st.on_target),
    )


def targets_message(
    targets: dict[str, Target], active: str | None, T_head_mri: np.ndarray
) -> TargetsMessage:
    items = [target_info(k, t, T_head_mri) for k, t in targets.items()]
    return TargetsMessage("targets", SCHEMA, active or "", items)


def pulse_message(ev: StimulationEvent, seq: int, target_id: str | None) -> PulseMessage:
    T_head_mri = ev.T_head_mri if ev.T_head_mri is not None else np.eye(4)
    sigma = None if ev.uncertainty is None else ev.uncertainty.sigma_mm
    return PulseMessage(
        "pulse",
        SCHEMA,
        seq,
        round(ev.time_s, 6),
        0.0 if ev.time_unix is None else round(ev.time_unix, 6),
        ev.label,
        bool(ev.on_target),
        relative_pose(ev.T_head_coil, ev.cov_head_coil),
        stimulation(ev.stim, sigma),
        ev.target is not None,
        target_info(target_id, ev.target, T_head_mri),
        guidance(ev.errors),
    )


def ack(command: str, ref: str, detail: str = "") -> AckMessage:
    return AckMessage("ack", SCHEMA, command, ref, detail)


def error(message: str, command: str = "", ref: str = "", line: bytes | str = b"") -> ErrorMessage:
    text = line.decode("utf-8", "replace") if isinstance(line, bytes) else line
    return ErrorMessage("error", SCHEMA, message, command, ref, text[:200])


def mesh_file(name: str, vertices_mri: np.ndarray, faces: np.ndarray) -> MeshFile:
    """A mesh (MRI frame, metres) for the Unity example's runtime loader."""
    v, f = mesh_to_unity(vertices_mri, faces)
    return MeshFile(
        name,
        "MRI, metres, unity axes: (x, z, y) of RAS; winding reversed",
        [round(float(a), 6) for a in v.ravel()],
        [int(i) for i in f.ravel()],
    )


# ---- commands ---------------------------------------------------------------------------
class CommandError(UserError):
    """A client line that is not a valid command; the message says what was expected."""

    def __init__(self, message: str, command: str = "", ref: str = "") -> None:
        super().__init__(message)
        self.command = command
        self.ref = ref


@dataclass(frozen=True)
class Command:
    """A parsed client command. Unused fields keep their defaults."""

    name: str
    ref: str = ""
    target_id: str | None = None
    label: str = ""
    hz: float = 0.0
    token: str = ""


def parse_command(line: bytes) -> Command:
    """One client line -> ``Command``, or ``CommandError`` naming the field at fault.

    Unknown keys are ignored (Unity's ``JsonUtility.ToJson`` writes every field of a
    command class, so "hz": 0 may come with a pulse); an empty "id" clears the target
    (``JsonUtility`` cannot write null).
    """
    if len(line) > MAX_LINE_BYTES:
        raise CommandError(f"line too long ({len(line)} bytes, limit {MAX_LINE_BYTES})")
    try:
        data = json.loads(line)
    except (UnicodeDecodeError, ValueError) as e:
        raise CommandError(f"malformed JSON: {e}") from None
    if not isinstance(data, dict):
        raise CommandError(f"expected a JSON object, got {type(data).__name__}")
    ref = data.get("ref", "")
    if not isinstance(ref, str | int) or isinstance(ref, bool):
        raise CommandError("ref: expected a string")
    ref = str(ref)[:64]
    name = data.get("command")
    if not isinstance(name, str):
        raise CommandError(
            f"command: expected one of {', '.join(COMMANDS)}, got {name!r:.40}", ref=ref
        )
    if name not in COMMANDS:
        raise CommandError(
            f"command: unknown {name!r:.40} (known: {', '.join(COMMANDS)})", name[:40], ref
        )
    if name == "set_target":
        tid = data.get("id")
        if tid is not None and not isinstance(tid, str):
            raise CommandError('id: expected a target id string, "" or null', name, ref)
        return Command(name, ref, target_id=tid or None)
    if name == "log_pulse":
        label = data.get("label", "")
        if not isinstance(label, str):
            raise CommandError("label: expected a string", name, ref)
        return Command(name, ref, label=label[:200])
    if name == "set_rate":
        hz = data.get("hz")
        if isinstance(hz, bool) or not isinstance(hz, int | float) or not 0 < hz <= 1000:
            raise CommandError(f"hz: expected a number in (0, 1000], got {hz!r:.40}", name, ref)
        return Command(name, ref, hz=float(hz))
    token = data.get("token")
    if not isinstance(token, str):
        raise CommandError("token: expected a string", name, ref)
    return Command(name, ref, token=token)
