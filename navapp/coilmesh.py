"""The figure-8 coil as triangle meshes in the coil frame, and where its tags sit.

Why here and not in the simulator: the live scene draws this coil, the simulator renders
it and the print kit says where its stickers go, and neither of the others imports the
simulator (docs/design.md, *Layers*). The coil carries one tag on a post (``CoilSpec``),
or, with ``wing_tags`` (``MULTI_TAG_COIL``), one more on each wing, tilted outward: a
side camera then sees a tag of its own, so the coil's pose is fused from several cameras
instead of hanging on one oblique view of one small tag.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh

from navapp.geometry import make_T, rotation_error_deg, so3_exp, tag_corners_tag, transform_points

Array = np.ndarray


@dataclass(frozen=True)
class MeshPart:
    """A triangle mesh in its body's frame with a flat albedo per face (BGR, 0..1)."""

    name: str
    vertices: Array  # (n, 3) metres, body frame
    faces: Array  # (m, 3) int
    albedo_bgr: Array  # (m, 3)
    face_normals: Array  # (m, 3) unit, outward, body frame

    @classmethod
    def from_trimesh(cls, name: str, mesh: trimesh.Trimesh, albedo_bgr: Array) -> MeshPart:
        albedo = np.broadcast_to(np.asarray(albedo_bgr, float), (len(mesh.faces), 3)).copy()
        return cls(
            name,
            np.asarray(mesh.vertices, float),
            np.asarray(mesh.faces, np.int64),
            albedo,
            np.asarray(mesh.face_normals, float),
        )


@dataclass(frozen=True)
class WingTag:
    """A tag on a wedge glued to one wing's top face, its face turned outward (to that side's
    camera) and back (away from the handle, to the front camera)."""

    id: int
    side: int  # +1: the left wing (+y), -1: the right wing (-y)
    size_m: float = 0.028
    outward_deg: float = 35.0  # face normal tilted from -z towards the wing's side
    back_deg: float = 15.0  # and towards -x
    x_m: float = -0.004  # tag centre along the handle axis
    # tag centre from the coil's midline (|y|): far enough out that the wedge stays below
    # the post tag's line of sight from the front
    y_m: float = 0.050
    plate_m: float = 0.036  # the wedge's top: the tag with its white border


@dataclass(frozen=True)
class CoilTag:
    """One tag of the coil: what rig.json declares and where the sticker goes."""

    id: int
    size_m: float
    T_coil_tag: Array  # (4, 4)
    where: str  # for the print kit


@dataclass(frozen=True)
class CoilSpec:
    """Figure-8 coil body and its tag mounts, in the coil frame (see docs/design.md)."""

    wing_radius_m: float = 0.035
    wing_gap_m: float = 0.002  # between the two wings along y
    thickness_m: float = 0.015
    handle_length_m: float = 0.17
    handle_width_m: float = 0.034
    handle_height_m: float = 0.024
    handle_rise_deg: float = 12.0  # the handle rises away from the head
    tag_id: int = 4
    tag_size_m: float = 0.030
    mount_height_m: float = 0.045  # tag mount plate centre above the scalp-facing surface
    mount_x_m: float = 0.0  # along the handle axis
    mount_tilt_deg: float = 35.0  # tag normal tilted from -z towards -x (away from the handle)
    mount_plate_m: float = 0.044  # edge of the square plate carrying the tag
    mount_plate_thickness_m: float = 0.003
    wing_tags: tuple[WingTag, ...] = ()  # more tags, on the wings (MULTI_TAG_COIL)


# The multi-tag coil: the post tag and 28 mm tags 7 and 8 on the left and right wings.
MULTI_TAG_COIL = CoilSpec(wing_tags=(WingTag(7, +1), WingTag(8, -1)))


def _box(extents: Array, T: Array) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=T)


def _face_frame(normal: Array, up: Array) -> Array:
    """``R`` of a tag whose face points along ``normal`` with ``up`` (projected) up its image."""
    z = normal / np.linalg.norm(normal)
    y = up - (up @ z) * z
    y /= np.linalg.norm(y)
    return np.column_stack([np.cross(y, z), y, z])


def _mount(
    spec: CoilSpec, R: Array, centre: Array, plate_m: float, name: str, drop: float | None = None
) -> list[MeshPart]:
    """A tag's plate (``R``, ``centre``: the plate's, coil frame) and, when the plate stands
    off a wing's top face (``drop`` above it, along -z), the wedge under it: a narrow
    block from halfway down to the face."""
    t = spec.mount_plate_thickness_m
    parts = [
        MeshPart.from_trimesh(
            f"{name}_wedge_top", _box([plate_m, plate_m, t], make_T(R, centre)), (0.30, 0.30, 0.31)
        )
    ]
    if drop is None:
        drop = -spec.thickness_m - float(centre[2])
    if drop > 0:
        block_c = centre + [0.0, 0.0, 0.75 * drop]
        block = _box([0.4 * plate_m, 0.4 * plate_m, 0.5 * drop], make_T(np.eye(3), block_c))
        parts.append(MeshPart.from_trimesh(f"{name}_wedge", block, (0.22, 0.22, 0.22)))
    return parts


def _tag_offset(spec: CoilSpec) -> float:
    """From a plate's centre to its tag's, along the plate's normal: the sticker on top."""
    return spec.mount_plate_thickness_m / 2 + 0.0005


def _wing_tag(spec: CoilSpec, w: WingTag) -> tuple[list[MeshPart], CoilTag]:
    """The wedge on one wing and its tag: the wedge's top rests on the wing's top face."""
    a, b = np.radians(w.outward_deg), np.radians(w.back_deg)
    R = _face_frame(
        np.array([-np.sin(b), w.side * np.sin(a) * np.cos(b), -np.cos(a) * np.cos(b)]),
        np.array([-1.0, 0.0, 0.0]),
    )
    t = spec.mount_plate_thickness_m
    half = w.plate_m / 2
    # lowest point of the top plate (largest z: nearest the head) on the wing's face
    drop = half * (abs(R[2, 0]) + abs(R[2, 1])) + t / 2 * abs(R[2, 2])
    centre = np.array([w.x_m, w.side * w.y_m, -spec.thickness_m - drop])
    name = "wing_left" if w.side > 0 else "wing_right"
    parts = _mount(spec, R, centre, w.plate_m, name, drop)
    side = "left (+y)" if w.side > 0 else "right (-y)"
    where = (
        f"{side} wing, on a wedge: face {w.outward_deg:g} deg outward and {w.back_deg:g} deg "
        "away from the handle; top edge away from the handle"
    )
    return parts, CoilTag(w.id, w.size_m, make_T(R, centre + _tag_offset(spec) * R[:, 2]), where)


def figure8_coil(spec: CoilSpec) -> tuple[list[MeshPart], tuple[CoilTag, ...]]:
    """Parts of a figure-8 coil and its tags (``T_coil_tag``), in the coil frame.

    Coil frame (docs/design.md): origin at the centre of the scalp-facing surface, +z into the
    head, +x along the handle. The wings lie side by side along y; everything else is at
    z < 0. The first tag sits on a plate raised on a post above the junction of the wings and
    tilted away from the handle (towards the patient's face when the handle points
    backwards), where front and side cameras see it in most coil poses; ``wing_tags`` add
    one on a wedge on each wing.
    """
    r, th = spec.wing_radius_m, spec.thickness_m
    parts: list[MeshPart] = []
    for side, name in ((1, "wing_left"), (-1, "wing_right")):
        cyl = trimesh.creation.cylinder(
            radius=r,
            height=th,
            sections=48,
            transform=make_T(np.eye(3), [0.0, side * (r + spec.wing_gap_m / 2), -th / 2]),
        )
        parts.append(MeshPart.from_trimesh(name, cyl, (0.17, 0.15, 0.14)))
    rise = np.radians(spec.handle_rise_deg)
    R_handle = so3_exp([0.0, rise, 0.0])  # +x -> (cos, 0, -sin): rises away from the head
    start = np.array([0.6 * r, 0.0, -th / 2 - 0.002])
    centre = start + R_handle[:, 0] * spec.handle_length_m / 2
    ext = [spec.handle_length_m, spec.handle_width_m, spec.handle_height_m]
    parts.append(MeshPart.from_trimesh("handle", _box(ext, make_T(R_handle, centre)), (0.12,) * 3))

    tilt = np.radians(spec.mount_tilt_deg)
    z_tag = np.array([-np.sin(tilt), 0.0, -np.cos(tilt)])  # away from the head, tilted to -x
    y_tag = np.array([-np.cos(tilt), 0.0, np.sin(tilt)])  # up the image: away from the handle
    x_tag = np.cross(y_tag, z_tag)
    R_tag = np.column_stack([x_tag, y_tag, z_tag])
    plate_centre = np.array([spec.mount_x_m, 0.0, -spec.mount_height_m])
    t = spec.mount_plate_thickness_m
    plate = _box([spec.mount_plate_m, spec.mount_plate_m, t], make_T(R_tag, plate_centre))
    parts.append(MeshPart.from_trimesh("mount_plate", plate, (0.30, 0.30, 0.31)))
    post_half = 0.006
    # The post's top stops at the plate's underside so it never pokes through the tag.
    z_top = -spec.mount_height_m + (t / 2 + post_half * np.sin(tilt)) / np.cos(tilt)
    post_c = [spec.mount_x_m, 0.0, (z_top - th) / 2]
    post = _box([2 * post_half, 2 * post_half, -th - z_top], make_T(np.eye(3), post_c))
    parts.append(MeshPart.from_trimesh("mount_post", post, (0.22, 0.22, 0.22)))
    post_where = (
        f"on the post over the wings' junction, {1000 * spec.mount_height_m:g} mm up, face "
        f"{spec.mount_tilt_deg:g} deg away from the handle; top edge away from the handle"
    )
    tags = [
        CoilTag(
            spec.tag_id,
            spec.tag_size_m,
            make_T(R_tag, plate_centre + _tag_offset(spec) * z_tag),
            post_where,
        )
    ]
    for w in spec.wing_tags:
        wing_parts, tag = _wing_tag(spec, w)
        parts += wing_parts
        tags.append(tag)
    return parts, tuple(tags)


# A tag this near the post tag's design pose is the post's: it needs no mount of its own.
SAME_MOUNT_M, SAME_MOUNT_DEG = 0.002, 2.0
POST_PARTS = ("mount_plate", "mount_post")  # figure8_coil's parts that carry the post tag
PLATE_PER_TAG = 36 / 28  # a wedge's top: the tag with its white border, as on MULTI_TAG_COIL


def tag_quad(tag_id: int, size_m: float, T_coil_tag: Array) -> MeshPart:
    """One tag's black square as two triangles facing +z of the tag (coil frame)."""
    corners = transform_points(T_coil_tag, tag_corners_tag(size_m))
    mesh = trimesh.Trimesh(corners, [[0, 2, 1], [0, 3, 2]], process=False)
    return MeshPart.from_trimesh(f"tag_{tag_id}", mesh, (0.05, 0.05, 0.05))


def coil_for_tags(
    tags: Sequence[tuple[int, float, Array]], spec: CoilSpec = CoilSpec()
) -> tuple[list[MeshPart], list[MeshPart]]:
    """The coil a rig declares: ``(parts, tag quads)`` for ``(id, size_m, T_coil_tag)`` tags.

    Why from the rig and not from a ``CoilSpec``: a hand-made mount is measured
    (``navapp calibrate layout``) and rig.json then says where each sticker really is, so
    the 3D view draws every tag there. The body is the figure-8 coil, with its post when a
    tag sits on the post's plate; a tag away from it gets a plate of its own and, above a
    wing, a wedge under it.
    """
    body, design = figure8_coil(spec)
    post = design[0].T_coil_tag
    quads, mounts, on_post = [], [], False
    for tag_id, size_m, T in tags:
        quads.append(tag_quad(tag_id, size_m, T))
        gap_m = float(np.linalg.norm(T[:3, 3] - post[:3, 3]))
        if gap_m <= SAME_MOUNT_M and rotation_error_deg(T[:3, :3], post[:3, :3]) <= SAME_MOUNT_DEG:
            on_post = True
            continue
        R = T[:3, :3]
        centre = T[:3, 3] - _tag_offset(spec) * R[:, 2]
        mounts += _mount(spec, R, centre, PLATE_PER_TAG * size_m, f"tag_{tag_id}_mount")
    if not on_post:  # no tag on the post (a coil frame recalibrated, another mount): no post
        body = [p for p in body if p.name not in POST_PARTS]
    return body + mounts, quads
