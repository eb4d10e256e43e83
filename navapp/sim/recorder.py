"""Write a synthetic scene as a recording folder, with its ground truth under ``truth/``.

Layout (docs/design.md): ``rig.json`` (what a tracker may know: no extrinsics for
``noextrinsics``), ``frames.csv``, ``<camera>/<frame>.jpg``, and
``truth/rig.json`` (the true rig), ``truth/poses.jsonl``, ``truth/visibility.jsonl``,
``truth/scene.json``. A scene with a scripted digitization also writes ``session.json``
(the operator's digitization log: input a tracker may read), ``truth/registration.json``
(``T_head_mri_true``, the fiducials) and ``truth/pointer.json`` (``tip_pointer``). A
coil pivot (``coilpivot``, ``coilhandle``) writes ``truth/coil_pivot.json``: the pivot point
and the true coil frame in the frame rig.json declares (``truth/rig.json`` has the true one).
Encoding and writing overlap with rendering the next frame.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

from navapp import atomicio
from navapp.anatomy.digitize import digitization_log_to_json
from navapp.config import save_rig
from navapp.geometry import as_list, inv_T, transform_points
from navapp.recording import RecordingWriter
from navapp.sim.presets import SimParams
from navapp.sim.scene import SceneState, SimScene


def poses_line(st: SceneState, cameras: dict[str, SceneState] | None = None) -> dict:
    """One line of truth/poses.jsonl; every body other than the head also relative to it.

    The poses are at the frame set's time (``timestamp_s`` of ``frames.csv``): what a
    tracker's estimate is compared with. ``cameras`` (free-running cameras): each camera's
    capture time (its first image row, ``t_<camera>`` of ``frames.csv``) and the poses
    then, under ``"cameras"``."""
    d: dict = {"frame": st.frame, "timestamp_s": round(st.timestamp_s, 6)}
    for name, T in st.T_world_body.items():
        d[f"T_world_{name}"] = as_list(T)
    for name in st.T_world_body:
        if name != "head":
            d[f"T_head_{name}"] = as_list(st.T("head", name))
    if cameras:
        d["cameras"] = {}
        for cam, cs in cameras.items():
            c = poses_line(cs)
            del c["frame"]
            c["t_s"] = c.pop("timestamp_s")
            d["cameras"][cam] = c
    return d


def simulate(
    out_dir: Path,
    preset: str | SimParams,
    frames: int,
    seed: int,
    *,
    image_scale: float = 1.0,
    on_frame: Callable[[int], None] | None = None,
) -> None:
    """Render ``frames`` frames of ``preset`` into ``out_dir`` (which must not hold a recording);
    ``on_frame(f)`` after each frame is rendered (a progress bar: a render takes seconds)."""
    out_dir = Path(out_dir)
    if frames < 1:
        raise ValueError(f"frames must be at least 1, got {frames}")
    if (out_dir / "frames.csv").exists() or (out_dir / "truth").exists():
        raise FileExistsError(f"{out_dir}: already holds a recording; choose an empty folder")
    t0 = time.perf_counter()
    with SimScene(preset, seed, image_scale=image_scale) as scene:
        _write(scene, out_dir, frames, image_scale, t0, on_frame)


def _write(
    scene: SimScene,
    out_dir: Path,
    frames: int,
    image_scale: float,
    t0: float,
    on_frame: Callable[[int], None] | None = None,
) -> None:
    """Images, truth lines and scene.json; a frame is encoded while the next one renders."""
    t_setup = time.perf_counter() - t0
    truth_dir = out_dir / "truth"
    truth_dir.mkdir(parents=True, exist_ok=True)
    save_rig(scene.rig, truth_dir / "rig.json")
    render_s = 0.0
    with (
        RecordingWriter(
            out_dir,
            scene.rig_for_recording,
            ".jpg",
            scene.params.sensor.jpeg_quality,
            camera_times=not scene.clocks.synchronized,
        ) as writer,
        atomicio.atomic_open(truth_dir / "poses.jsonl") as poses_f,
        atomicio.atomic_open(truth_dir / "visibility.jsonl") as vis_f,
        ThreadPoolExecutor(max_workers=1) as pool,
    ):
        pending: Future | None = None
        for f in range(frames):
            t1 = time.perf_counter()
            images, truth = scene.render_with_truth(f)
            render_s += time.perf_counter() - t1
            st = scene.state(f)
            times, per_camera = None, None
            if not scene.clocks.synchronized:
                times = scene.camera_times_s(f)
                per_camera = {c: SceneState(f, t, scene.poses_at(t)) for c, t in times.items()}
            if pending is not None:
                pending.result()
            pending = pool.submit(writer.write_frame, f, st.timestamp_s, images, times)
            poses_f.write(json.dumps(poses_line(st, per_camera)) + "\n")
            cams = {name: tr.to_json() for name, tr in truth.items()}
            vis_f.write(json.dumps({"frame": f, "cameras": cams}) + "\n")
            if on_frame is not None:
                on_frame(f)
        if pending is not None:
            pending.result()
    names = scene.rig.camera_names
    info = {
        "preset": scene.preset,
        "seed": scene.seed,
        "frames": frames,
        "fps": scene.fps,
        "image_scale": image_scale,
        "world": "z up; head rest pose below; cameras levelled to the room",
        "T_world_head_rest": as_list(scene.T_world_head_rest),
        "head_model": scene.head.description,
        "coil_targets_T_head_coil": {k: as_list(T) for k, T in scene.coil_targets_head().items()},
        "events": [e.to_json(names) for e in scene.events.in_range(0, frames)],
        "timing_s": {
            "setup": round(t_setup, 3),
            "render_per_frame": round(render_s / frames, 4),
            "total": round(time.perf_counter() - t0, 3),
        },
        "params": asdict(scene.params),
    }
    if scene.script is not None:
        info["session_frames"] = scene.digitization_frames
    atomicio.write_text(truth_dir / "scene.json", json.dumps(info, indent=1))
    _write_registration_truth(scene, out_dir, frames)
    _write_coil_pivot_truth(scene, truth_dir)


def _write_coil_pivot_truth(scene: SimScene, truth_dir: Path) -> None:
    """Where the declared coil frame is wrong: what ``calibrate coil-centre`` should find."""
    if scene.coil_pivot is None:
        return
    T_declared_coil = inv_T(scene.T_coil_declared)
    point = scene.coil_pivot.point_coil
    d = {
        "body": "coil",
        "T_declared_coil": as_list(T_declared_coil),  # true coil frame in the declared one
        "centre_declared": as_list(T_declared_coil[:3, 3]),  # the true origin
        "pivot_coil": as_list(point),  # the point resting in the divot, true coil frame
        "pivot_declared": as_list(transform_points(T_declared_coil, point)),
        "divot_world": as_list(scene.coil_pivot.divot_world),
    }
    atomicio.write_text(truth_dir / "coil_pivot.json", json.dumps(d, indent=1))


def _write_registration_truth(scene: SimScene, out_dir: Path, frames: int) -> None:
    """session.json, truth/registration.json and truth/pointer.json, where they apply."""
    truth_dir = out_dir / "truth"
    if scene.head.description.get("kind") == "mesh":
        reg = {
            "T_head_mri_true": as_list(scene.T_head_mri_true),
            "scale": float(scene.params.head.mesh_scale),
            "mesh": scene.head.description["path"],
            "fiducials_head": {k: as_list(v) for k, v in scene.head.fiducials_head.items()},
        }
        if scene.script is not None:
            reg["touched_head"] = {k: as_list(v) for k, v in scene.script.touched_head.items()}
        atomicio.write_text(truth_dir / "registration.json", json.dumps(reg, indent=1))
    if scene.pointer_tip is not None:
        tags = [t.id for t in scene.rig.bodies["pointer"].tags]
        ptr = {"body": "pointer", "tip_pointer": as_list(scene.pointer_tip), "tag_ids": tags}
        atomicio.write_text(truth_dir / "pointer.json", json.dumps(ptr, indent=1))
    if scene.script is not None:
        steps = scene.digitization_steps(frames)
        atomicio.write_text(
            out_dir / "session.json", json.dumps(digitization_log_to_json(steps), indent=1)
        )
