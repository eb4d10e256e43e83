"""Geometry of the simulated bodies: the head surface, the stylus and their tags.

The head is any closed triangle mesh in the head frame (``HeadModel.from_mesh``): an
ellipsoid, or a scalp mesh such as the template's (assets/brain/scalp.ply) placed by a
known ``T_head_mesh`` (``HeadModel.from_file``). Bodies are lists of ``MeshPart``: the
renderer draws each part as one depth layer (exact for convex parts) and resolves
overlaps between parts per pixel; the stylus (``stylus``) is built from convex parts. The
figure-8 coil is ``navapp.coilmesh``'s, the one the live scene draws.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from navapp.coilmesh import MeshPart
from navapp.config import TagSpec
from navapp.geometry import make_T, so3_exp, transform_points
from navapp.sim.presets import HeadSpec, HeadTagSpec, PointerSpec

Array = np.ndarray

SKIN_BGR = (0.52, 0.62, 0.80)
HAIR_BGR = (0.08, 0.10, 0.13)


class HeadModel:
    """A closed head surface in the head frame, with the origin inside it.

    ``surface`` answers "where does the ray from the origin along d leave the head, and
    which way is out": tags and coil targets are placed with it, whatever the mesh.
    """

    def __init__(self, mesh: trimesh.Trimesh, part: MeshPart, description: dict):
        self.mesh = mesh
        self.part = part
        self.description = description
        self._vertex_normals = np.asarray(mesh.vertex_normals, float)
        self.T_head_mesh = np.eye(4)  # where the source mesh's own frame sits in the head
        self.fiducials_head: dict[str, Array] = {}  # anatomical, on the skin (head frame)

    @classmethod
    def from_mesh(
        cls, vertices: Array, faces: Array, rng: np.random.Generator, description: dict
    ) -> HeadModel:
        mesh = trimesh.Trimesh(np.asarray(vertices, float), np.asarray(faces), process=True)
        if mesh.is_watertight and not mesh.contains([[0.0, 0.0, 0.0]])[0]:
            raise ValueError("head mesh: the head-frame origin must lie inside the surface")
        part = MeshPart.from_trimesh("head", mesh, paint_head(mesh, rng))
        return cls(mesh, part, description)

    @classmethod
    def ellipsoid(cls, semi_axes_m: Array, subdivisions: int, rng: np.random.Generator):
        sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
        v = np.asarray(sphere.vertices) * np.asarray(semi_axes_m, float)
        desc = {"kind": "ellipsoid", "semi_axes_m": list(map(float, semi_axes_m))}
        desc["subdivisions"] = subdivisions
        return cls.from_mesh(v, sphere.faces, rng, desc)

    @classmethod
    def from_file(
        cls, path: str | Path, rng: np.random.Generator, T_head_mesh: Array | None = None
    ) -> HeadModel:
        """A scalp mesh file (any format trimesh reads, metres) placed by ``T_head_mesh``
        (a similarity transform; None: the mesh is already in the head frame)."""
        mesh = trimesh.load(path, force="mesh")
        if float(np.max(mesh.extents)) > 1.0:
            raise ValueError(f"{path}: mesh extent {np.max(mesh.extents):.1f} is not in metres")
        T = np.eye(4) if T_head_mesh is None else np.asarray(T_head_mesh, float)
        desc = {"kind": "mesh", "path": str(path), "T_head_mesh": T.tolist()}
        head = cls.from_mesh(transform_points(T, mesh.vertices), mesh.faces, rng, desc)
        head.T_head_mesh = T
        return head

    @classmethod
    def from_spec(cls, spec: HeadSpec, rng: np.random.Generator) -> HeadModel:
        if not spec.mesh_path:
            return cls.ellipsoid(spec.semi_axes_m, spec.subdivisions, rng)
        head = cls.from_file(spec.mesh_path, rng, T_head_mesh(spec))
        if spec.landmarks_path:
            head.fiducials_head = skin_fiducials(head, spec.landmarks_path)
        return head

    def closest(self, points_head: Array) -> tuple[Array, Array]:
        """Closest surface points (n, 3) and their smooth outward normals (n, 3)."""
        pts = np.atleast_2d(np.asarray(points_head, float))
        near, _, tris = trimesh.proximity.closest_point(self.mesh, pts)
        corners = self.mesh.vertices[self.mesh.faces[tris]]
        bary = trimesh.triangles.points_to_barycentric(corners, near)
        n = np.einsum("ni,nij->nj", bary, self._vertex_normals[self.mesh.faces[tris]])
        return near, n / np.linalg.norm(n, axis=1, keepdims=True)

    def surface(self, direction_head: Array) -> tuple[Array, Array]:
        """Outermost exit point of the ray from the origin and the smooth outward normal."""
        d = np.asarray(direction_head, float)
        d = d / np.linalg.norm(d)
        locs, _, tris = self.mesh.ray.intersects_location([np.zeros(3)], [d], multiple_hits=True)
        if len(locs) == 0:
            raise ValueError(f"no head surface along direction {d.round(3).tolist()}")
        k = int(np.argmax(locs @ d))
        p, tri = locs[k], int(tris[k])
        corners = self.mesh.vertices[self.mesh.faces[tri]]
        bary = trimesh.triangles.points_to_barycentric(corners[None], p[None])[0]
        n = bary @ self._vertex_normals[self.mesh.faces[tri]]
        return p.astype(float), n / np.linalg.norm(n)

    def height_above_plane(self, origin: Array, normal: Array, points_plane: Array) -> Array:
        """Signed height of the surface over points of a plane (along its normal), (n,)."""
        starts = points_plane + 0.05 * normal
        dirs = np.broadcast_to(-normal, starts.shape)
        locs, idx, _ = self.mesh.ray.intersects_location(starts, dirs, multiple_hits=False)
        h = np.full(len(points_plane), -np.inf)
        h[idx] = (locs - origin) @ normal
        return h


def T_head_mesh(spec: HeadSpec) -> Array:
    """``[R(rpy) * scale | offset]``: the source mesh's frame in the head frame."""
    rx, ry, rz = np.radians(spec.mesh_rpy_deg)
    R = so3_exp([0, 0, rz]) @ so3_exp([0, ry, 0]) @ so3_exp([rx, 0, 0])
    return make_T(spec.mesh_scale * R, spec.mesh_offset_m)


def skin_fiducials(head: HeadModel, landmarks_path: str | Path) -> dict[str, Array]:
    """The landmark file's fiducials moved onto the skin (closest point, mesh frame), in the
    head frame: where a pointer tip touching them is (shipped fiducials float 1-3 mm off)."""
    from navapp.anatomy.meshio import load_landmarks

    fids, _ = load_landmarks(landmarks_path)
    names = list(fids)
    T = head.T_head_mesh
    src = trimesh.Trimesh(
        transform_points(np.linalg.inv(T), head.mesh.vertices), head.mesh.faces, process=False
    )
    on_skin, _, _ = trimesh.proximity.closest_point(src, np.array([fids[k] for k in names]))
    return {k: p for k, p in zip(names, transform_points(T, on_skin), strict=True)}


def paint_head(mesh: trimesh.Trimesh, rng: np.random.Generator) -> Array:
    """Skin below a hairline, hair above and behind, with a little per-face variation."""
    lo, hi = mesh.bounds
    c = (lo + hi) / 2
    half = (hi - lo) / 2
    xn, yn, zn = ((np.asarray(mesh.triangles_center) - c) / half).T
    hair = (zn > 0.55 - 0.1 * np.abs(xn)) | ((yn < 0.1) & (zn > -0.25))
    albedo = np.where(hair[:, None], HAIR_BGR, SKIN_BGR)
    jitter = 1.0 + 0.035 * rng.standard_normal((len(albedo), 1))
    return np.clip(albedo * jitter, 0.0, 1.0)


def place_head_tag(head: HeadModel, spec: HeadTagSpec) -> Array:
    """``T_head_tag``: tangent to the surface, y up the head, ``proud_m`` clear of the skin.

    The gap is measured over the whole printed square, so a tag on a concave patch of a
    real scalp mesh floats above it rather than sinking in.
    """
    p, n = head.surface(spec.direction_head)
    up = np.array([0.0, 0.0, 1.0])
    y = up - np.dot(up, n) * n
    if np.linalg.norm(y) < 0.2:  # near the vertex: "up the printed image" points forward
        y = np.array([0.0, 1.0, 0.0]) - n[1] * n
    y /= np.linalg.norm(y)
    x = np.cross(y, n)
    half = 0.625 * spec.size_m  # printed square incl. the white border: 10 of 8 cells
    g = np.linspace(-half, half, 5)
    a, b = np.meshgrid(g, g)
    pts = p + a.reshape(-1, 1) * x + b.reshape(-1, 1) * y
    h = head.height_above_plane(p, n, pts)
    offset = max(0.0, float(np.max(h))) + spec.proud_m
    return make_T(np.column_stack([x, y, n]), p + offset * n)


def stylus(spec: PointerSpec) -> tuple[list[MeshPart], list[TagSpec], Array]:
    """Parts, tags and ``tip_pointer`` of a stylus, in the pointer frame (see PointerSpec).

    The tags sit on plates forming a roof whose ridge points back along the shaft, so
    they face away from the skin the tip touches; the grip and shaft are thin cylinders
    ending in a cone at the tip.
    """
    L = spec.tip_length_m
    parts: list[MeshPart] = []
    grip = trimesh.creation.cylinder(
        radius=spec.grip_radius_m,
        height=spec.grip_length_m,
        sections=20,
        transform=make_T(np.eye(3), [0.0, 0.0, spec.grip_length_m / 2]),
    )
    parts.append(MeshPart.from_trimesh("grip", grip, (0.20, 0.22, 0.24)))
    cone_h = 0.012
    shaft_len = L - cone_h - spec.grip_length_m
    shaft = trimesh.creation.cylinder(
        radius=spec.shaft_radius_m,
        height=shaft_len,
        sections=12,
        transform=make_T(np.eye(3), [0.0, 0.0, spec.grip_length_m + shaft_len / 2]),
    )
    parts.append(MeshPart.from_trimesh("shaft", shaft, (0.55, 0.55, 0.57)))
    cone = trimesh.creation.cone(
        radius=spec.shaft_radius_m,
        height=cone_h,
        sections=12,
        transform=make_T(np.eye(3), [0.0, 0.0, L - cone_h]),
    )
    parts.append(MeshPart.from_trimesh("tip", cone, (0.55, 0.55, 0.57)))

    n_tags = len(spec.tag_ids)
    if n_tags < 1:
        raise ValueError("pointer: needs at least one tag")
    splay = np.radians(spec.splay_deg)
    angles = np.linspace(-splay, splay, n_tags) if n_tags > 1 else np.zeros(1)
    t = spec.plate_thickness_m
    half = spec.plate_m / 2
    # Ridge height: the plates' lower edges rest on the top of the grip.
    ridge = np.array([0.0, 0.0, -(spec.plate_m * np.sin(splay) if n_tags > 1 else t)])
    tags = []
    for i, (tag_id, a) in enumerate(zip(spec.tag_ids, angles, strict=True)):
        z_tag = np.array([np.sin(a), 0.0, -np.cos(a)])  # outwards, back along the shaft
        y_tag = np.array([0.0, 1.0, 0.0])
        x_tag = np.cross(y_tag, z_tag)
        R = np.column_stack([x_tag, y_tag, z_tag])
        down_roof = np.array([np.cos(a), 0.0, np.sin(a)]) * np.sign(a) if a != 0 else np.zeros(3)
        face_centre = ridge + half * down_roof
        plate = trimesh.creation.box(
            extents=[spec.plate_m, spec.plate_m, t],
            transform=make_T(R, face_centre - (t / 2) * z_tag),
        )
        parts.append(MeshPart.from_trimesh(f"plate{i}", plate, (0.30, 0.30, 0.31)))
        tags.append(TagSpec(int(tag_id), spec.tag_size_m, make_T(R, face_centre + 0.0005 * z_tag)))
    return parts, tags, np.array([0.0, 0.0, L])
