"""Latency of the live demo: capture timestamp to tracked state, to scene update (viser
writes flushed), and to the AR frame sent to a viewer; plus the tracking rate while a
second viewer and an MJPEG client connect and never read.

    /work/venv/bin/python benchmarks/bench_server_latency.py [--seconds 20] [--scale 0.5]

Measured after the simulated clip has finished rendering (the renderer then exits), as
in a demo that has run for a minute.
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import time

import msgspec
import numpy as np
import viser
import websockets

from navapp.devtools import start_demo
from navapp.geometry import quat_wxyz_from_R
from navapp.server.service.loop_thread import wait_until


def camera_message(T: np.ndarray) -> bytes:
    R, p = T[:3, :3], T[:3, 3]
    return msgspec.msgpack.encode(
        {
            "type": "ViewerCameraMessage",
            "wxyz": quat_wxyz_from_R(R).tolist(),
            "position": p.tolist(),
            "fov": 0.8,
            "near": 0.01,
            "far": 100.0,
            "image_width": 1280,
            "image_height": 720,
            "look_at": (p + 0.4 * R[:, 2]).tolist(),
            "up_direction": (-R[:, 1]).tolist(),
        }
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--loop-s", type=float, default=4.0)
    a = ap.parse_args()

    t0 = time.monotonic()
    th, server = start_demo(a.scale, a.loop_s, start_timeout_s=120, whole_clip=True)
    app = server.app
    src = app.source
    print(f"clip of {src.frames_total} frame sets rendered in {time.monotonic() - t0:.0f} s")

    async def viewers() -> list:
        url = f"ws://127.0.0.1:{server.port}/viser/"
        proto = [f"viser-v{viser.__version__}"]
        T = app.rig.camera("cam0").T_world_cam
        reader = await websockets.connect(url, subprotocols=proto, max_size=None)
        await reader.send(camera_message(T))

        async def drain() -> None:
            async for _ in reader:
                pass

        asyncio.get_running_loop().create_task(drain())
        stuck = await websockets.connect(url, subprotocols=proto, max_size=None, max_queue=1)
        await stuck.send(camera_message(T))
        return [reader, stuck]

    conns = th.call(viewers)
    assert wait_until(lambda: len(server.scene.views) == 2, 10)
    ids = sorted(server.scene.views)
    for cid in ids:
        th.call(server.scene.set_view, cid, "AR cam0")
    # An MJPEG client that reads the headers and then never again.
    s = socket.create_connection(("127.0.0.1", server.port))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.sendall(b"GET /api/cameras/cam0/stream HTTP/1.1\r\nHost: x\r\n\r\n")
    time.sleep(2.0)
    for v in app.latency.samples.values():
        v.clear()
    n0, t0 = app.frames_tracked, time.monotonic()
    time.sleep(a.seconds)
    rate = (app.frames_tracked - n0) / (time.monotonic() - t0)
    summ = app.latency.summary()
    print(
        f"tracking rate with a reading AR viewer, a stuck AR viewer, a stuck MJPEG client: "
        f"{rate:.1f} frame sets/s (source {src.fps:.0f} fps)"
    )
    names = {
        "tracked": "capture -> tracked state",
        "scene": "capture -> scene update flushed",
        "ar_sent": "capture -> AR frame sent",
        "stream_sent": "capture -> MJPEG frame written",
    }
    for k, label in names.items():
        if k in summ:
            d = summ[k]
            print(
                f"{label:34s} median {d['median_ms']:5.1f} ms  p95 {d['p95_ms']:5.1f} ms"
                f"  (n={d['n']})"
            )
    s.close()
    th.call(lambda: asyncio.gather(*(c.close() for c in conns)))
    th.stop()


if __name__ == "__main__":
    main()
