"""Rig and scene parameters of the synthetic presets, as frozen dataclasses.

Everything a preset changes lives here, so ``truth/scene.json`` can record it and a
test can derive a variant with ``dataclasses.replace`` instead of a new code path.
Camera placements are given around the resting head (azimuth from the nose towards the
right ear, elevation above the head's horizontal plane) because that is how a rig is
set up in the room; ``scene.py`` turns them into world poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from navapp.anatomy.model import TEMPLATE_DIR
from navapp.coilmesh import MULTI_TAG_COIL, CoilSpec

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class CameraSpec:
    """One webcam: intrinsics plus where it stands relative to the resting head."""

    name: str
    distance_m: float  # camera centre to the head centre
    azimuth_deg: float  # 0 = in front of the nose, +90 = at the right ear
    elevation_deg: float  # above the head's horizontal plane
    roll_deg: float = 0.0  # about the optical axis, a camera is never mounted perfectly level
    look_offset_head: Vec3 = (0.0, 0.0, 0.0)  # aim point relative to the head centre, head frame
    width: int = 1920
    height: int = 1080
    hfov_deg: float = 65.0
    principal_offset_px: tuple[float, float] = (0.0, 0.0)  # from the image centre
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)  # OpenCV k1 k2 p1 p2 k3

    @property
    def fx(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)


@dataclass(frozen=True)
class HeadTagSpec:
    """A head tag stuck where the ray from the head centre along ``direction_head`` exits."""

    id: int
    name: str
    direction_head: Vec3
    size_m: float = 0.024
    proud_m: float = 0.002  # gap between the surface and the tag plane (sticker on a mount)


@dataclass(frozen=True)
class PointerSpec:
    """A tracked stylus: tags on a roof-shaped mount above the grip, a thin shaft to the tip.

    Pointer frame: origin on the shaft axis at the top of the grip, +z along the shaft
    towards the tip, x across the roof. Two tags splayed by ``splay_deg`` either side of
    -z (back along the shaft) stay readable over a wider range of poses than one.
    """

    tag_ids: tuple[int, ...] = (5, 6)
    tag_size_m: float = 0.030
    splay_deg: float = 35.0
    plate_m: float = 0.040
    plate_thickness_m: float = 0.003
    grip_length_m: float = 0.060
    grip_radius_m: float = 0.008
    shaft_radius_m: float = 0.002
    tip_length_m: float = 0.125  # from the top of the grip to the tip


@dataclass(frozen=True)
class DigitizationSpec:
    """The operator's scripted digitization before the coil is used (frames).

    Pivot calibration with the tip in a divot (fixed to the world, or to the head) while
    the stylus swings about two axes; the fiducials touched one by one, each held still;
    a sweep of the tip over the upper head; then the coil is used. ``fiducial_error_m``
    is the operator's placement error on the skin (per fiducial, random along the skin);
    ``sweep_lifts`` moments where the tip leaves the skin by up to ``sweep_lift_m``
    (outliers a robust ICP must reject).
    """

    divot: str = "world"  # "world" | "head"
    divot_head: Vec3 = (0.02, 0.17, -0.07)  # resting-head frame: a block before the chin
    pivot_frames: int = 90
    pivot_amplitude_deg: float = 25.0
    pivot_cycles: tuple[float, float] = (2.0, 1.5)  # swings about x and y in the step
    move_frames: int = 24
    hold_frames: int = 20
    early_press_frames: int = 3  # the button is pressed while the tip still settles
    fiducials: tuple[str, ...] = ("nasion", "lpa", "rpa")
    fiducial_error_m: float = 0.001
    hold_tremor_deg: float = 0.6  # the stylus wobbles about its tip on the skin
    sweep_frames: int = 120
    sweep_keyframes: int = 60
    sweep_turns: float = 4.5
    sweep_max_polar_deg: float = 100.0  # from the vertex: the upper head, above the ears
    sweep_lifts: int = 3
    sweep_lift_m: float = 0.006
    gap_frames: int = 15  # pointer put down, coil picked up


# A few frames of each step (pivot, fiducials, sweep): the session of the registration
# tests and of the tiny benchmark runs, which check the chain rather than its figures.
SHORT_DIGITIZATION = DigitizationSpec(
    pivot_frames=20, pivot_cycles=(1.0, 1.5), move_frames=6, hold_frames=5, early_press_frames=2,
    sweep_frames=30, sweep_keyframes=16, sweep_turns=2.0, sweep_lifts=1, gap_frames=1,
)  # fmt: skip


@dataclass(frozen=True)
class CoilPivotSpec:
    """The coil rocked on a divot fixed to the world: the recording ``calibrate coil-centre`` reads.

    ``point_coil`` (true coil frame) rests in the divot: the centre of the scalp-facing
    surface (the origin), or a mark along the handle for the ``--handle`` recording. The
    coil starts as if on the scalp at ``direction_head`` (handle ``handle_head``, raised by
    ``height_m`` so its wings clear the head) and tilts by up to ``tilt_deg`` about its x
    and y axes and ``spin_deg`` about its z axis, ``cycles`` swings of each over
    ``period_frames``. rig.json declares the coil frame as a hand-measured mount would:
    origin at ``declared_offset_m`` and axes turned by ``declared_rpy_deg`` (z*y*x), both
    in the true coil frame; ``truth/coil_pivot.json`` says where the truth is in it.
    """

    point_coil: Vec3 = (0.0, 0.0, 0.0)
    direction_head: Vec3 = (0.0, 0.5, 0.85)  # above the forehead: both front cameras see the tag
    handle_head: Vec3 = (0.0, -1.0, 0.0)
    height_m: float = 0.03
    tilt_deg: tuple[float, float] = (22.0, 20.0)
    spin_deg: float = 15.0
    cycles: tuple[float, float, float] = (2.0, 2.0, 1.0)  # about x, y, z
    period_frames: int = 60  # navapp simulate's default length
    declared_offset_m: Vec3 = (0.012, -0.018, -0.025)
    declared_rpy_deg: Vec3 = (2.0, -3.0, 4.0)


@dataclass(frozen=True)
class CoilTargetSpec:
    """A stimulation target: the surface point along ``direction_head`` and a handle direction."""

    name: str
    direction_head: Vec3
    handle_head: Vec3  # seen from above; "backwards at 45 deg to the midline"


@dataclass(frozen=True)
class HeadSpec:
    """The head surface. ``mesh_path`` (a mesh in metres) replaces the ellipsoid.

    The mesh is given in its own frame (for the template scalp: the MRI frame) and placed
    in the head frame by ``T_head_mesh = [R(rpy) * scale | offset]``: a real head is
    neither fsaverage's size nor aligned with its axes, and this is the transform a
    registration must recover. ``landmarks_path`` (JSON like assets/brain/landmarks.json,
    mesh frame) gives the head's anatomical fiducials for a scripted digitization.
    """

    semi_axes_m: Vec3 = (0.075, 0.095, 0.105)
    subdivisions: int = 4
    mesh_path: str | None = None
    landmarks_path: str | None = None
    mesh_scale: float = 1.0
    mesh_rpy_deg: Vec3 = (0.0, 0.0, 0.0)  # about the mesh's x, y, z, applied z*y*x
    mesh_offset_m: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Lighting:
    """Scene light and the camera's uneven response: tags are never uniformly lit."""

    exposure: float = 1.0  # global brightness factor
    ambient: float = 0.45
    diffuse: float = 0.6
    light_dir_head: Vec3 = (-0.45, 0.55, 0.75)  # towards the light, resting-head frame
    vignetting: float = 0.25  # relative gain loss at the image corners
    gain_field: float = 0.15  # amplitude of the smooth, large-scale gain field (log units)
    gain_detail: float = 0.06  # amplitude of the mid-scale component (varies across one tag)


@dataclass(frozen=True)
class Sensor:
    blur_sigma_px: float = 0.75  # optics, at the focus distance
    background_blur_sigma_px: float = 1.4  # the room behind is out of focus
    read_noise_dn: float = 2.0
    shot_noise_gain: float = 0.06  # noise variance per DN of signal
    motion_blur_exposure_s: float = 0.0  # 0: no motion blur
    jpeg_quality: int = 90


@dataclass(frozen=True)
class Motion:
    sway_rotation_deg: float = 2.5  # peak per axis, about a pivot in the neck
    sway_translation_m: float = 0.008  # peak per axis
    sway_freq_scale: float = 1.0
    pivot_head: Vec3 = (0.0, -0.02, -0.12)
    coil_static: bool = False  # coil stays on the first target
    dwell_frames: tuple[int, int] = (30, 70)
    move_frames: tuple[int, int] = (25, 40)
    first_dwell_frames: int = 30
    lift_m: float = 0.012  # height above the scalp in the middle of a move
    tremor_m: float = 0.0003  # slow hand drift in the tangent plane, peak
    tremor_deg: float = 0.2  # about the coil axis, peak


@dataclass(frozen=True)
class CameraClocks:
    """When each camera captures. Webcams are not synchronized: each runs on its own clock
    (a phase within the frame period, a few ms of jitter) and most expose their rows one
    after another (rolling shutter). The default is the ideal synchronized global shutter."""

    free_running: bool = False  # each camera at a random phase within the frame period
    jitter_ms: tuple[float, float] = (0.0, 0.0)  # per camera, a bound drawn in this range;
    # each frame's capture time is off by up to that bound (uniform)
    readout_ms: tuple[float, float] = (0.0, 0.0)  # per camera, drawn in this range: the
    # time from the first image row's exposure to the last's (0: global shutter)


@dataclass(frozen=True)
class EventTemplate:
    """An event repeated every period: a hand passing in front of a camera, or a covered lens."""

    kind: str  # "hand" | "blocked"
    camera: int  # index into the rig's cameras
    start: int  # frame within the period
    length: int


@dataclass(frozen=True)
class Events:
    period_frames: int = 300
    jitter_frames: int = 3
    templates: tuple[EventTemplate, ...] = ()


# The rig most presets were tuned on: front-left, front-right and behind right of the head.
OBLIQUE_CAMERAS = (
    CameraSpec(
        "cam0",
        distance_m=0.45,
        azimuth_deg=-40.0,
        elevation_deg=30.0,
        roll_deg=1.5,
        look_offset_head=(0.01, 0.0, 0.015),
        principal_offset_px=(3.2, -2.1),
        dist=(-0.118, 0.092, 0.0009, -0.0006, -0.021),
    ),
    CameraSpec(
        "cam1",
        distance_m=0.55,
        azimuth_deg=45.0,
        elevation_deg=25.0,
        roll_deg=-2.0,
        look_offset_head=(-0.01, 0.01, 0.01),
        principal_offset_px=(-2.4, 3.6),
        dist=(-0.095, 0.071, -0.0007, 0.0011, -0.012),
    ),
    CameraSpec(
        "cam2",
        distance_m=0.75,
        azimuth_deg=140.0,
        elevation_deg=32.0,
        roll_deg=0.8,
        look_offset_head=(0.0, -0.01, 0.02),
        principal_offset_px=(1.7, 2.8),
        dist=(-0.132, 0.118, 0.0004, 0.0008, -0.035),
    ),
)

# The paper's placement (Hu et al.): one camera in front of the patient and one at each
# side, 0.45-0.50 m from the head centre (the paper's 300-750 mm), with the same lenses.
# The side cameras stand 10 deg forward of the ears and 20 deg up, where they see the cheek
# tags at about 50 deg (at the ears and 30 deg up: 63 deg, and often not detected); a side
# camera sees one head tag, so it stands nearer than the front one.
PAPER_CAMERAS = (
    replace(OBLIQUE_CAMERAS[0], distance_m=0.50, azimuth_deg=0.0, elevation_deg=25.0),
    replace(OBLIQUE_CAMERAS[1], distance_m=0.45, azimuth_deg=80.0, elevation_deg=20.0),
    replace(OBLIQUE_CAMERAS[2], distance_m=0.50, azimuth_deg=-80.0, elevation_deg=20.0),
)

# Six cameras (issue 14, the cost of more cameras): the paper's three, plus one above and
# behind each shoulder and one behind the head, 0.55-0.65 m from it, where they see the back
# tag and a coil on the crown or the back of the head; lenses like the others', each its own.
_ADDED_CAMERAS = (
    # name, lens and sensor of, distance m, azimuth deg, elevation deg, roll deg,
    # principal point offset px, distortion k1 k2 p1 p2 k3
    ("cam3", 2, 0.60, 135.0, 40.0, -1.2, (-1.9, 2.2), (-0.105, 0.083, -0.0005, 0.0007, -0.018)),
    ("cam4", 0, 0.60, -135.0, 40.0, 0.6, (2.6, -1.4), (-0.121, 0.097, 0.0006, -0.0009, -0.024)),
    ("cam5", 1, 0.65, 180.0, 30.0, 1.1, (-3.1, -2.7), (-0.099, 0.076, 0.0010, 0.0004, -0.015)),
)
SIX_CAMERAS = PAPER_CAMERAS + tuple(
    replace(
        OBLIQUE_CAMERAS[like],
        name=name,
        distance_m=distance,
        azimuth_deg=azimuth,
        elevation_deg=elevation,
        roll_deg=roll,
        principal_offset_px=offset,
        dist=dist,
    )
    for name, like, distance, azimuth, elevation, roll, offset, dist in _ADDED_CAMERAS
)

HEAD_TAGS = (
    HeadTagSpec(0, "cheek_left", (-0.60, 0.72, -0.30)),
    HeadTagSpec(1, "cheek_right", (0.60, 0.72, -0.30)),
    HeadTagSpec(2, "forehead", (0.0, 0.86, 0.45)),
    HeadTagSpec(3, "back", (0.28, -0.95, 0.18)),
)

_LEFT_BACK = (-1.0, -1.0, 0.0)
_RIGHT_BACK = (1.0, -1.0, 0.0)
COIL_TARGETS = (
    CoilTargetSpec("C3", (-0.643, 0.0, 0.766), _LEFT_BACK),
    CoilTargetSpec("F3", (-0.45, 0.55, 0.70), _LEFT_BACK),
    CoilTargetSpec("Cz", (0.0, -0.05, 1.0), _LEFT_BACK),
    CoilTargetSpec("C4", (0.643, 0.0, 0.766), _RIGHT_BACK),
)


@dataclass(frozen=True)
class SimParams:
    """All parameters of one synthetic scene (the seed only picks random details)."""

    name: str
    cameras: tuple[CameraSpec, ...] = OBLIQUE_CAMERAS
    head: HeadSpec = field(default_factory=HeadSpec)
    head_tags: tuple[HeadTagSpec, ...] = HEAD_TAGS
    coil: CoilSpec = field(default_factory=CoilSpec)
    coil_targets: tuple[CoilTargetSpec, ...] = COIL_TARGETS
    lighting: Lighting = field(default_factory=Lighting)
    sensor: Sensor = field(default_factory=Sensor)
    motion: Motion = field(default_factory=Motion)
    events: Events = field(default_factory=Events)
    pointer: PointerSpec | None = None  # a stylus body; with ``digitization``, it digitizes
    digitization: DigitizationSpec | None = None
    coil_pivot: CoilPivotSpec | None = None  # the coil rocked on a divot instead of targets
    fps: float = 30.0
    clocks: CameraClocks = field(default_factory=CameraClocks)
    # Resting head in the world (z up): a pose that is not the identity, so convention
    # mistakes in a tracker cannot hide behind it.
    head_rest_position_world: Vec3 = (0.05, -0.02, 1.15)
    head_rest_rpy_deg: Vec3 = (-4.0, 3.0, 12.0)  # about world x, y, z, applied z*y*x
    write_extrinsics: bool = True
    supersample: int = 4  # per axis, within tag bounding boxes

    def scaled(self, image_scale: float) -> SimParams:
        """The same scene seen by cameras with ``image_scale`` times the pixels (for tests)."""
        if image_scale == 1.0:
            return self
        cams = tuple(
            replace(
                c,
                width=round(c.width * image_scale),
                height=round(c.height * image_scale),
                principal_offset_px=tuple(o * image_scale for o in c.principal_offset_px),
            )
            for c in self.cameras
        )
        return replace(self, cameras=cams)


PAPER_EVENTS = Events(
    period_frames=300,
    jitter_frames=3,
    templates=(
        EventTemplate("hand", 0, 8, 30),
        EventTemplate("blocked", 1, 42, 14),
        EventTemplate("hand", 2, 120, 35),
        EventTemplate("hand", 1, 200, 30),
    ),
)

HARD_CAMERAS = (
    replace(
        OBLIQUE_CAMERAS[0],
        distance_m=0.62,
        elevation_deg=34.0,
        principal_offset_px=(6.1, -4.3),
        dist=(-0.34, 0.14, 0.0021, -0.0015, -0.025),
    ),
    replace(
        OBLIQUE_CAMERAS[1],
        distance_m=0.70,
        principal_offset_px=(-5.2, 6.4),
        dist=(-0.29, 0.10, -0.0018, 0.0024, -0.012),
    ),
    replace(
        OBLIQUE_CAMERAS[2],
        distance_m=0.80,
        principal_offset_px=(4.0, 5.5),
        dist=(-0.36, 0.16, 0.0012, 0.0019, -0.025),
    ),
)

# The template scalp as the head, placed by a known similarity transform (T_head_mri_true
# in the truth): the digitization has something to recover.
REGISTRATION_HEAD = HeadSpec(
    mesh_path=str(TEMPLATE_DIR / "scalp.ply"),
    landmarks_path=str(TEMPLATE_DIR / "landmarks.json"),
    mesh_scale=1.03,
    mesh_rpy_deg=(4.0, -3.0, 6.0),
    mesh_offset_m=(0.004, -0.006, 0.009),
)

# Calibrating the coil (``navapp calibrate coil-centre``): no head sway, the coil rocked on
# a divot above the forehead, first on its centre, then (``--handle``) on a mark 60 mm along
# its x axis, the handle's direction.
STILL = Motion(
    sway_rotation_deg=0.0, sway_translation_m=0.0, coil_static=True, tremor_m=0.0, tremor_deg=0.0
)
HANDLE_MARK_COIL = (0.06, 0.0, 0.0)

# Free-running webcams on the rig most presets share: the coil moved between targets at 50-100 mm/s
# (mean speed of a move; 54-81 mm in 0.8-1.1 s), with short dwells, so a 150-frame
# recording is mostly motion. ``unsync-sync`` is the same motion seen by synchronized
# global-shutter cameras: what the unsynchronized tracking is compared with.
UNSYNC_MOTION = Motion(dwell_frames=(15, 25), move_frames=(24, 32), first_dwell_frames=15)
FREE_RUNNING = CameraClocks(free_running=True, jitter_ms=(1.0, 3.0), readout_ms=(20.0, 30.0))

PRESETS: dict[str, SimParams] = {
    "paper": SimParams("paper", cameras=PAPER_CAMERAS, events=PAPER_EVENTS),
    # The paper's rig with the multi-tag coil (a tag on each wing besides the post's).
    "paper-multitag": SimParams(
        "paper-multitag", cameras=PAPER_CAMERAS, coil=MULTI_TAG_COIL, events=PAPER_EVENTS
    ),
    # The paper's rig and motion seen by six cameras: what the cost per frame set grows by.
    "six": SimParams("six", cameras=SIX_CAMERAS, events=PAPER_EVENTS),
    "registration": SimParams(
        "registration",
        head=REGISTRATION_HEAD,
        pointer=PointerSpec(),
        digitization=DigitizationSpec(),
        events=PAPER_EVENTS,
    ),
    "noextrinsics": SimParams("noextrinsics", events=PAPER_EVENTS, write_extrinsics=False),
    "static": SimParams("static", motion=STILL),
    "unsync": SimParams("unsync", motion=UNSYNC_MOTION, events=PAPER_EVENTS, clocks=FREE_RUNNING),
    "unsync-sync": SimParams("unsync-sync", motion=UNSYNC_MOTION, events=PAPER_EVENTS),
    # 10 frames/s: a slow rocking (6 s for 60 frames) in few frames.
    "coilpivot": SimParams("coilpivot", motion=STILL, coil_pivot=CoilPivotSpec(), fps=10.0),
    "coilhandle": SimParams(
        "coilhandle",
        motion=STILL,
        coil_pivot=CoilPivotSpec(point_coil=HANDLE_MARK_COIL),
        fps=10.0,
    ),
    "hard": SimParams(
        "hard",
        cameras=HARD_CAMERAS,
        lighting=Lighting(
            exposure=0.62,
            ambient=0.25,
            diffuse=0.8,
            light_dir_head=(-0.8, 0.2, 0.55),
            vignetting=0.45,
            gain_field=0.3,
            gain_detail=0.12,
        ),
        sensor=Sensor(
            blur_sigma_px=1.2,
            background_blur_sigma_px=2.0,
            read_noise_dn=4.5,
            shot_noise_gain=0.15,
            motion_blur_exposure_s=0.02,
            jpeg_quality=80,
        ),
        motion=Motion(
            sway_rotation_deg=5.0,
            sway_translation_m=0.015,
            sway_freq_scale=2.5,
            dwell_frames=(15, 35),
            move_frames=(12, 22),
            first_dwell_frames=15,
            lift_m=0.02,
            tremor_m=0.001,
            tremor_deg=0.5,
        ),
        events=Events(
            period_frames=300,
            jitter_frames=4,
            templates=(
                EventTemplate("hand", 0, 6, 35),
                EventTemplate("hand", 1, 20, 40),
                EventTemplate("blocked", 2, 30, 20),
                EventTemplate("hand", 2, 80, 40),
                EventTemplate("blocked", 0, 150, 25),
                EventTemplate("hand", 0, 185, 40),
                EventTemplate("hand", 1, 220, 40),
            ),
        ),
    ),
}


def get_params(preset: str) -> SimParams:
    """Parameters of a named preset; the error lists the valid names."""
    try:
        return PRESETS[preset]
    except KeyError:
        raise ValueError(f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})") from None
