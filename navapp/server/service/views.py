"""The camera images people look at: tag outlines, projected stimulation point and target.

Drawn on the real (distorted) frame with the calibrated camera model, so what is drawn is
what the tracker believes; used by the side-by-side page's stream.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from navapp.geometry import inv_T, project_points
from navapp.pipeline import NavState

STIM_BGR = (0, 120, 255)
TARGET_BGR = (255, 140, 60)
TAG_BGR = (90, 200, 40)


def annotate(st: NavState, rig_camera, image_bgr: np.ndarray) -> np.ndarray:
    """A copy of the frame with the detected tags, the stimulation point and the target."""
    img = image_bgr.copy()
    scale = max(1, round(img.shape[1] / 640))
    cr = st.result.cameras.get(rig_camera.name)
    if cr is not None:
        for d in cr.detections:
            pts = np.round(d.corners_px * 16).astype(np.int32)
            cv2.polylines(img, [pts], True, TAG_BGR, scale, cv2.LINE_AA, shift=4)
            c = d.corners_px.mean(axis=0)
            cv2.putText(img, str(d.tag_id), (int(c[0]), int(c[1])), 0, 0.4 * scale, TAG_BGR, scale)
    if st.T_world_head is not None:
        T_cam_head = inv_T(rig_camera.T_world_cam) @ st.T_world_head
        marks = []
        if st.stim is not None:
            marks.append((st.stim.point_head, STIM_BGR, "stim"))
        if st.target is not None:
            marks.append((st.target.in_head(st.T_head_mri).point_head, TARGET_BGR, "target"))
        for p, col, label in marks:
            if (T_cam_head[:3, :3] @ p + T_cam_head[:3, 3])[2] <= 0:
                continue
            uv = project_points(rig_camera.K, rig_camera.dist, T_cam_head, p)
            q = (int(round(uv[0] * 16)), int(round(uv[1] * 16)))
            cv2.circle(img, q, 6 * scale * 16, col, scale, cv2.LINE_AA, shift=4)
            cv2.drawMarker(
                img, (int(round(uv[0])), int(round(uv[1]))), col, cv2.MARKER_CROSS, 8 * scale, scale
            )
            cv2.putText(
                img, label, (q[0] // 16 + 8 * scale, q[1] // 16), 0, 0.4 * scale, col, scale
            )
    return img


BRAIN_FACES = 4000  # the overlay's cortex: enough for sulci, cheap to paint (~2k front faces)
BRAIN_ALPHA = 0.45


def cluster_decimate(
    vertices: np.ndarray, faces: np.ndarray, values: np.ndarray, target_faces: int = BRAIN_FACES
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex clustering on a grid sized for ~``target_faces``: no extra dependency, keeps
    the outline to within a cell (a few mm) and the faces' orientation."""
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    cell = float(np.ptp(v, axis=0).max()) / 40.0
    best = None
    for _ in range(6):
        keys = np.floor((v - v.min(axis=0)) / cell).astype(np.int64)
        _, inv = np.unique(keys, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        g = inv[f]
        g = g[(g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 0] != g[:, 2])]
        _, first = np.unique(np.sort(g, axis=1), axis=0, return_index=True)
        g = g[np.sort(first)]
        best = (inv, g)
        if abs(len(g) - target_faces) < 0.15 * target_faces:
            break
        cell *= math.sqrt(len(g) / target_faces)
    inv, g = best
    n = int(inv.max()) + 1
    count = np.bincount(inv, minlength=n).astype(float)
    verts = np.column_stack([np.bincount(inv, v[:, k], n) for k in range(3)]) / count[:, None]
    vals = np.bincount(inv, np.asarray(values, float), n) / count
    return verts, g, vals


class BrainOverlay:
    """The cortex painted into a camera image: semi-transparent, shaded by sulcal depth and
    by the view angle, back to front (a painter's algorithm on a decimated mesh)."""

    def __init__(self, vertices_mri: np.ndarray, faces: np.ndarray, sulc: np.ndarray | None):
        s = np.zeros(len(vertices_mri)) if sulc is None else np.asarray(sulc, float)
        self.vertices, self.faces, sv = cluster_decimate(vertices_mri, faces, s)
        lim = max(float(np.percentile(np.abs(sv), 95)), 1e-9)
        level = 0.75 - 0.3 * np.clip(sv / lim, -1.0, 1.0)  # light gyri, dark sulci
        self.face_level = level[self.faces].mean(axis=1)

    @classmethod
    def from_anatomy(cls, anatomy) -> BrainOverlay:
        return cls(anatomy.cortex.vertices, anatomy.cortex.faces, anatomy.cortex_sulc)

    def render(
        self, K: np.ndarray, dist: np.ndarray, T_cam_mri: np.ndarray, size: tuple[int, int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """BGR layer and coverage mask (height, width) of the brain seen from ``T_cam_mri``."""
        w, h = size
        layer = np.zeros((h, w, 3), np.uint8)
        p = self.vertices @ T_cam_mri[:3, :3].T + T_cam_mri[:3, 3]
        tri = p[self.faces]  # (F, 3, 3) camera frame
        ok = (tri[..., 2] > 1e-3).all(axis=1)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        c = tri.mean(axis=1)
        facing = -(n * c).sum(axis=1) / (
            np.linalg.norm(n, axis=1) * np.linalg.norm(c, axis=1) + 1e-12
        )
        keep = np.flatnonzero(ok & (facing > 0))
        if len(keep) == 0:
            return layer, np.zeros((h, w), bool)
        uv = project_points(K, dist, np.eye(4), p)
        px = np.round(uv[self.faces[keep]] * 4).astype(np.int32)  # 2 fractional bits
        inside = ((px[..., 0] > -4 * w) & (px[..., 0] < 8 * w)).all(axis=1)
        inside &= ((px[..., 1] > -4 * h) & (px[..., 1] < 8 * h)).all(axis=1)
        keep, px = keep[inside], px[inside]
        shade = self.face_level[keep] * (0.35 + 0.65 * facing[keep])
        bgr = np.clip(np.outer(shade, (205.0, 190.0, 255.0)), 1, 255).astype(int).tolist()
        order = np.argsort(-c[keep, 2])  # far first
        for i in order.tolist():
            cv2.fillConvexPoly(layer, px[i], bgr[i], cv2.LINE_8, 2)
        return layer, layer[..., 2] != 0  # every face's red is >= 40

    def draw(
        self,
        img: np.ndarray,
        K: np.ndarray,
        dist: np.ndarray,
        T_cam_mri: np.ndarray,
        alpha: float = BRAIN_ALPHA,
    ) -> np.ndarray:
        """Blend the brain into ``img`` in place; returns its coverage mask."""
        layer, mask = self.render(K, dist, T_cam_mri, (img.shape[1], img.shape[0]))
        blend_layer(img, layer, mask, alpha)
        return mask


def blend_layer(img: np.ndarray, layer: np.ndarray, mask: np.ndarray, alpha: float) -> None:
    """``img`` takes ``alpha`` of ``layer`` where ``mask`` holds (in place, its bounding box
    only: the brain covers a small part of most frames)."""
    x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
    if w and h:
        roi = (slice(y, y + h), slice(x, x + w))
        blend = cv2.addWeighted(img[roi], 1.0 - alpha, layer[roi], alpha, 0.0)
        np.copyto(img[roi], blend, where=mask[roi][..., None])


def outline(mask: np.ndarray, min_area_px: float = 20.0, eps_px: float = 1.0) -> list[list]:
    """The mask's outer contours as pixel polygons (for a page to draw over its video)."""
    contours, _ = cv2.findContours(mask.view(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return [
        cv2.approxPolyDP(c, eps_px, True).reshape(-1, 2).tolist()
        for c in contours
        if cv2.contourArea(c) >= min_area_px
    ]
