"""`navapp demo` (terminal): the tracking pipeline live on the simulated rig.

Renders the `paper` preset frame by frame, runs each frame set through the pipeline of
`navapp track` and the app (`NavigationPipeline.step`), and prints each frame's
coil-in-head pose next to the simulator's truth, so what the tracker claims can be
checked by eye.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from navapp.frames import CameraFrame, FrameSet
from navapp.geometry import inv_T, pose_sigma_mm_deg, rotation_error_deg, transform_points
from navapp.pipeline import NavigationPipeline

POINT_20MM_COIL = np.array([0.0, 0.0, 0.02])


def run_terminal_demo(frames: int = 90, seed: int = 1, preset: str = "paper") -> int:
    from navapp.sim import SimScene

    scene = SimScene(preset, seed)
    cams = ", ".join(f"{c.name} {c.width}x{c.height}" for c in scene.rig.cameras)
    print(f"navapp demo: simulated '{preset}' rig ({cams}); tracking {frames} frames\n")
    print(
        "frame | head tags | coil cams | coil-in-head xyz mm         | err mm | rot err deg "
        "| sigma mm | track ms"
    )
    errors = []
    with ThreadPoolExecutor(max_workers=3, thread_name_prefix="navapp-demo") as pool:
        pipeline = NavigationPipeline(scene.rig, executor=pool)
        for f in range(frames):
            t_s = f / scene.fps
            images = {c: CameraFrame(c, t_s, image_bgr=im) for c, im in scene.render(f).items()}
            t0 = time.perf_counter()
            st = pipeline.step(FrameSet(f, t_s, images, source_frame=f))
            ms = 1000 * (time.perf_counter() - t0)
            head = st.result.bodies.get("head")
            coil = st.result.bodies.get("coil")
            head_tags = ",".join(map(str, head.tags)) if head else "-"
            coil_cams = ",".join(coil.cameras) if coil else "-"
            if st.T_head_coil is None:
                print(f"{f:5d} | {head_tags:9} | {coil_cams:9} | {'not tracked':27} |")
                continue
            truth = scene.state(f).T_world_body
            T_true = inv_T(truth["head"]) @ truth["coil"]
            T = st.T_head_coil
            err = 1000 * np.linalg.norm(
                transform_points(T, POINT_20MM_COIL) - transform_points(T_true, POINT_20MM_COIL)
            )
            errors.append(err)
            xyz = " ".join(f"{v:8.2f}" for v in 1000 * T[:3, 3])
            sigma = pose_sigma_mm_deg(st.cov_head_coil)[0]
            print(
                f"{f:5d} | {head_tags:9} | {coil_cams:9} | {xyz} | {err:6.3f} | "
                f"{rotation_error_deg(T[:3, :3], T_true[:3, :3]):11.3f} | {sigma:8.3f} | {ms:8.1f}"
            )
    if errors:
        print(
            f"\nerror of the point 20 mm along coil +z (head frame): median "
            f"{np.median(errors):.3f} mm, p95 {np.percentile(errors, 95):.3f} mm "
            f"over {len(errors)} tracked frames"
        )
    return 0
