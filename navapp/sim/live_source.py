"""The simulated rig as a live frame source at 30 frames per second on a 2-core machine.

Why a loop: the simulator needs 0.1-0.4 s per frame set, far from 30 fps. A child
process (on idle CPU only, so tracking keeps its cores) renders a short clip once, as JPEG
bytes like an MJPG webcam delivers; meanwhile, and forever after, the source plays what exists as a
palindrome (forwards, then backwards), so motion never jumps and tracking runs at the full
rate from the first frame. Once the clip is complete the renderer exits and the demo costs
only tracking. Each frame set is stamped with the session clock when it is released,
which is its capture time for every later stage.

``stall(camera)`` / ``resume(camera)`` make one camera stop delivering (a pulled cable),
which is what tests and the demo use to show degradation and recovery.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import pickle
import subprocess
import sys
import threading
from collections.abc import AsyncIterator
from pathlib import Path
from typing import BinaryIO

import cv2

from navapp.clock import now_s
from navapp.config import Rig
from navapp.frames import CameraFrame, FrameSet


def _yield_to_everything() -> None:
    """Run this process only when the CPU is otherwise idle: Linux's SCHED_IDLE for every
    thread it has (the maths libraries start theirs on import) and, inherited, every
    thread it starts; elsewhere the lowest nice.

    Why not nice alone: a niced renderer still takes its share of a busy machine (on two
    cores with a software-rendering browser, 36 % of one), and tracking, woken every
    33 ms, then waits behind it and drops frame sets; a SCHED_IDLE one gives way at once.
    """
    if hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_IDLE"):
        with contextlib.suppress(OSError):
            tasks = Path("/proc/self/task")
            for tid in [int(t.name) for t in tasks.iterdir()] if tasks.is_dir() else [0]:
                os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
            return
    with contextlib.suppress(OSError):
        os.nice(19)


def _render_clip(
    out: BinaryIO, preset: str, seed: int, scale: float, frames: int, q: int, handheld: bool
) -> None:
    """Child process: render ``frames`` frame sets, write them as pickled JPEG bytes."""
    _yield_to_everything()
    scene = _scene(preset, seed, scale, handheld)
    try:
        for f in range(frames):
            images = scene.render(f)
            enc = {}
            for cam, img in images.items():
                ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])
                enc[cam] = buf.tobytes() if ok else None
            pickle.dump((f, enc), out, protocol=pickle.HIGHEST_PROTOCOL)
            out.flush()
    except (BrokenPipeError, KeyboardInterrupt):
        return


def _scene(preset: str, seed: int, scale: float, handheld: bool):
    """The demo's scene; ``handheld``: with the simulated handheld's tag body in it
    (``sim/handheld.py``), where the device page's simulated camera is at each frame."""
    from navapp.sim import SimScene

    scene = SimScene(preset, seed, image_scale=scale)
    if handheld:
        from navapp.sim.handheld import DEMO_PATH, add_handheld

        add_handheld(scene, DEMO_PATH)
    return scene


class SimLoopSource:
    """Frames of ``SimScene(preset, seed, image_scale)`` at ``fps``, looped (see module doc);
    ``handheld``: the simulated handheld's tag body is in the scene and the rig."""

    kind = "simulated"

    def __init__(
        self,
        preset: str = "paper",
        seed: int = 1,
        *,
        image_scale: float = 0.5,
        loop_s: float = 12.0,
        fps: float | None = None,
        jpeg_quality: int = 85,
        handheld: bool = False,
    ) -> None:
        self.scene = _scene(preset, seed, image_scale, handheld)
        self.rig: Rig = self.scene.rig
        self.fps = float(fps or self.scene.fps)
        self.frames_total = max(2, round(loop_s * self.scene.fps))
        self._args = (preset, seed, image_scale, self.frames_total, jpeg_quality, handheld)
        self._clip: list[dict[str, bytes | None]] = []
        self._stalled: set[str] = set()
        self._proc: subprocess.Popen | None = None
        self._reader: threading.Thread | None = None
        self._have_frame = threading.Event()
        self.render_error: str | None = None

    # ---- rendering in the background ----------------------------------------------
    def start(self) -> None:
        if self._proc is not None:
            return
        preset, seed, scale, frames, q, handheld = self._args
        # A plain child interpreter (not multiprocessing): works whatever the main module is.
        cmd = [sys.executable, "-m", "navapp.sim.live_source"]
        cmd += [preset, str(seed), repr(scale), str(frames), str(q), str(int(handheld))]
        self._proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL)
        self._reader = threading.Thread(
            target=self._receive, args=(self._proc.stdout,), daemon=True, name="navapp-sim-rx"
        )
        self._reader.start()

    def _receive(self, stream: BinaryIO) -> None:
        try:
            while len(self._clip) < self.frames_total:
                f, enc = pickle.load(stream)
                if f == len(self._clip):
                    self._clip.append(enc)
                    self._have_frame.set()
        except (EOFError, OSError, pickle.UnpicklingError) as e:
            if len(self._clip) < self.frames_total:
                self.render_error = f"simulator stopped after {len(self._clip)} frames ({e!r})"
        finally:
            stream.close()

    @property
    def frames_rendered(self) -> int:
        return len(self._clip)

    def wait_frames(self, n: int, timeout_s: float = 60.0) -> bool:
        """Block until ``n`` frame sets exist (tests); False on timeout or renderer death."""
        deadline = now_s() + timeout_s
        while len(self._clip) < min(n, self.frames_total):
            if self.render_error or now_s() > deadline:
                return False
            self._have_frame.wait(0.05)
        return True

    # ---- failures -----------------------------------------------------------------
    def stall(self, camera: str) -> None:
        self.rig.camera(camera)
        self._stalled.add(camera)

    def resume(self, camera: str) -> None:
        self._stalled.discard(camera)

    def status(self) -> dict[str, dict]:
        return {
            c: {
                "kind": self.kind,
                "connected": c not in self._stalled,
                "error": "stalled: no frames" if c in self._stalled else None,
                "clip_frames": f"{len(self._clip)}/{self.frames_total}",
            }
            for c in self.rig.camera_names
        }

    # ---- playing ------------------------------------------------------------------
    async def frames(self) -> AsyncIterator[FrameSet]:
        """Frame sets at ``fps``; a late consumer skips ticks instead of building a backlog."""
        self.start()
        while not self._have_frame.is_set():
            if self.render_error:
                raise RuntimeError(self.render_error)
            await asyncio.sleep(0.02)
        period = 1.0 / self.fps
        pos, step, index = 0, 1, 0
        next_t = now_s()
        while True:
            enc = self._clip[pos]
            ts = now_s()
            frames = {}
            for cam in self.rig.camera_names:
                data = enc.get(cam)
                if cam in self._stalled:
                    frames[cam] = CameraFrame(cam, ts, error="stalled: no frames")
                elif data is None:
                    frames[cam] = CameraFrame(cam, ts, error="encoding failed")
                else:
                    frames[cam] = CameraFrame(cam, ts, jpeg=data)
            yield FrameSet(index, ts, frames, source_frame=pos)
            index += 1
            n = len(self._clip)
            if n > 1:
                if not 0 <= pos + step < n:
                    step = -step
                pos += step
            next_t += period
            delay = next_t - now_s()
            if delay < -period:  # fell behind by more than a frame: skip, do not catch up
                next_t = now_s()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))

    def close(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._proc.wait(timeout=2)
        self._proc = None


if __name__ == "__main__":
    _preset, _seed, _scale, _frames, _q, _handheld = sys.argv[1:7]
    _out = sys.stdout.buffer
    _render_clip(_out, _preset, int(_seed), float(_scale), int(_frames), int(_q), _handheld == "1")
