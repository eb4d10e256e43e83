"""The one writer of ``poses.jsonl`` lines (format: docs/design.md), from a ``NavState``.

``navapp track`` writes one per frame of a recording, and the app's recorder one per
recorded frame set it tracked, so the file that comes out of a live session and the file
that re-tracking its recording gives are the same format and, frame for frame, the same
numbers.
"""

from __future__ import annotations

import json

import numpy as np

from navapp.geometry import as_list, pose_sigma_mm_deg
from navapp.pipeline import NavState


def _sigma(cov: np.ndarray | None) -> dict | None:
    """1-sigma of a pose covariance over [w (rad), v (m)], in mm and deg."""
    if cov is None:
        return None
    translation_mm, rotation_deg = pose_sigma_mm_deg(cov)
    return {"translation_mm": translation_mm, "rotation_deg": rotation_deg}


def pose_record(st: NavState, frame: int | None = None, timestamp_s: float | None = None) -> dict:
    """One line's object; ``frame`` and ``timestamp_s`` default to the state's own (the
    recorder gives the recording's numbering instead)."""
    r = st.result
    out: dict = {
        "frame": st.index if frame is None else frame,
        "timestamp_s": st.timestamp_s if timestamp_s is None else timestamp_s,
    }
    for name, pose in r.bodies.items():
        T = st.T_world_coil if name == "coil" else None if pose is None else pose.T_world_body
        out[f"T_world_{name}"] = as_list(T)
    out["T_head_coil"] = as_list(st.T_head_coil)
    out["T_head_coil_sigma"] = _sigma(st.cov_head_coil)
    out["bodies"] = {
        name: None
        if p is None
        else {
            "sigma_translation_mm": p.sigma_translation_mm,
            "sigma_rotation_deg": p.sigma_rotation_deg,
            "residual_px": p.residual_px,
            "cameras": list(p.cameras),
            "tags": list(p.tags),
            "rejected": [{"camera": c, "tag": t, "reason": why} for c, t, why in p.rejected],
            "method": p.method,
        }
        for name, p in r.bodies.items()
    }
    out["cameras"] = {
        name: {
            "tags": [d.tag_id for d in c.detections],
            "search": c.search,
            "error": c.error,
            "detect_ms": round(c.detect_ms, 2),
        }
        for name, c in r.cameras.items()
    }
    u = st.uncertainty
    out["stim_point_head"] = None if st.stim is None else as_list(st.stim.point_head)
    out["stim"] = None if st.stim is None else st.stim.to_json()
    out["stim_sigma_mm"] = None if u is None else float(u.sigma_mm)
    out["frames_averaged"] = st.frames_averaged
    out["T_head_coil_raw"] = as_list(st.T_head_coil_raw)
    if st.T_head_coil is not None:
        out["T_world_coil_raw"] = as_list(r.T_world("coil"))
    return out


def pose_line(st: NavState, frame: int | None = None, timestamp_s: float | None = None) -> str:
    """One line of ``poses.jsonl``, with its newline."""
    return json.dumps(pose_record(st, frame, timestamp_s)) + "\n"
