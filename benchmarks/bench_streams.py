"""Streams (issue 5): encode cost per message and end-to-end latency on loopback.

    /work/venv/bin/python benchmarks/bench_streams.py [--seconds 10] [--clients 3]

Runs the demo app in-process (simulated rig, front door included) with its ``StreamHub``,
``--clients`` JSON-lines clients and as many real ``pyigtl.OpenIGTLinkClient``s, plus one
client of each stream that never reads. Latencies use the machine's monotonic clock:

- capture -> client: the frame set's capture time to the line (or message) in the client;
- tracked -> client: the state being ready to the client (what the streams add);
- pyigtl is polled every 1 ms (it keeps only the newest message per device), which adds up
  to 1 ms to its figures.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import threading
import time

import numpy as np
import pyigtl

from navapp.server.launch import demo_app
from navapp.server.service.loop_thread import AppThread, wait_until
from navapp.server.web.server import Server
from navapp.streams import StreamHub, igtl, unity


def pct(a: list[float]) -> str:
    if not a:
        return "n/a"
    v = np.asarray(a)
    return f"median {np.median(v):7.2f}  p95 {np.percentile(v, 95):7.2f}  (n={len(v)})"


class Bench:
    def __init__(self) -> None:
        self.tracked_s: dict[int, float] = {}  # frame index -> state ready (session clock)
        self.by_capture: dict[float, float] = {}  # capture time (0.1 ms) -> state ready
        self.full = None  # a state with every part: head, coil, stimulation point, target

    async def start(self) -> Bench:
        self.app = demo_app(image_scale=0.5, loop_s=2.0)
        self.server = await Server(self.app, "127.0.0.1", 0).start()
        self.hub = await StreamHub(self.app, "127.0.0.1", 0, 0).start()
        self._task = asyncio.get_running_loop().create_task(self._record())
        return self

    async def _record(self) -> None:
        box = self.app.states.subscribe()
        while True:
            st = await box.get()
            self.tracked_s[st.index] = st.tracked_s
            self.by_capture[round(st.timestamp_s, 4)] = st.tracked_s
            if st.stim is not None and st.T_world_coil is not None and st.target is not None:
                self.full = st

    def ready_at(self, capture_s: float) -> float | None:
        for c in (capture_s, capture_s + 1e-4, capture_s - 1e-4):
            r = self.by_capture.get(round(c, 4))
            if r is not None:
                return r
        return None

    async def close(self) -> None:
        self._task.cancel()
        await self.hub.close()
        await self.server.close()


def encode_costs(state, n: int = 2000) -> None:
    """Per message, on one real state (head, coil, stimulation point and target present)."""
    t = []
    for i in range(n):
        t0 = time.perf_counter()
        line = unity.encode(unity.pose_message(state, i))
        t.append(1e6 * (time.perf_counter() - t0))
    live = igtl.frame_transforms(state)
    u = []
    for _ in range(n):
        t0 = time.perf_counter()
        blob = igtl.pack_frame(igtl.frame_transforms(state), 1.7e9)
        u.append(1e6 * (time.perf_counter() - t0))
    k = len(live)
    print("encode cost (us), app stopped, one state with head, coil, stimulation, target")
    print(f"  Unity pose line ({len(line)} bytes):           {pct(t)}")
    print(f"  OpenIGTLink frame ({k} TRANSFORMs, {len(blob)} bytes): {pct(u)}")
    print(f"  per TRANSFORM message:                  median {np.median(u) / k:7.2f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--clients", type=int, default=3)
    a = ap.parse_args()

    th = AppThread(Bench().start)
    b: Bench = th.start(120)
    app, hub = b.app, b.hub
    wait_until(lambda: b.full is not None and app.frames_tracked > 30, 60)
    json_lat: list[list[float]] = [[] for _ in range(a.clients)]
    json_stream: list[list[float]] = [[] for _ in range(a.clients)]
    stop = threading.Event()

    def read_json(i: int) -> None:
        s = socket.create_connection(("127.0.0.1", hub.unity.port))
        with s, s.makefile("rb") as f:
            for line in f:
                now = app.clock.now_s()
                if stop.is_set():
                    return
                if line.startswith(b'{"type":"pose"'):
                    m = json.loads(line)
                    json_lat[i].append(1000 * (now - m["timestamp_s"]))
                    ready = b.tracked_s.get(m["frame"])
                    if ready is not None:
                        json_stream[i].append(1000 * (now - ready))

    igc = [pyigtl.OpenIGTLinkClient("127.0.0.1", hub.igtl.port) for _ in range(a.clients)]
    igtl_lat: list[float] = []
    igtl_stream: list[float] = []

    def poll_igtl() -> None:
        while not stop.is_set():
            for c in igc:
                for m in c.get_latest_messages():
                    if m.device_name != "HeadToTracker":
                        continue
                    now = app.clock.now_s()
                    capture = m.timestamp - app.clock.zero_unix
                    igtl_lat.append(1000 * (now - capture))
                    ready = b.ready_at(capture)
                    if ready is not None:
                        igtl_stream.append(1000 * (now - ready))
            time.sleep(0.001)

    stuck = [socket.create_connection(("127.0.0.1", p)) for p in (hub.unity.port, hub.igtl.port)]
    threads = [threading.Thread(target=read_json, args=(i,), daemon=True) for i in range(a.clients)]
    threads.append(threading.Thread(target=poll_igtl, daemon=True))
    for t in threads:
        t.start()
    n0 = app.frames_tracked
    t0 = time.monotonic()
    time.sleep(a.seconds)
    rate = (app.frames_tracked - n0) / (time.monotonic() - t0)
    stop.set()
    stats = th.call(hub.stats)
    print(f"\nend-to-end on loopback, {a.seconds:.0f} s, tracking at {rate:.1f}/s,")
    print(f"{a.clients} JSON + {a.clients} pyigtl clients + 1 stuck client per stream (ms)")
    print(f"  Unity JSON  capture -> client: {pct([x for v in json_lat for x in v])}")
    print(f"  Unity JSON  tracked -> client: {pct([x for v in json_stream for x in v])}")
    print(f"  pyigtl      capture -> client: {pct(igtl_lat)}")
    print(f"  pyigtl      tracked -> client: {pct(igtl_stream)}")
    print(f"  tracked (capture -> state ready): {pct(list(app.latency.samples['tracked']))}")
    rates = [len(x) / a.seconds for x in json_lat]
    print(f"  JSON clients' rates: {', '.join(f'{r:.1f}' for r in rates)} /s;"
          f" pyigtl: {len(igtl_lat) / a.seconds / a.clients:.1f} /s each")  # fmt: skip
    held = max(c["buffered"] for k in ("unity", "igtl") for c in stats[k]["clients"])
    print(f"  most held for one client: {held / 1024:.0f} KiB")
    print(f"  dropped: {stats['unity']['dropped'] + stats['igtl']['dropped'] or 'none yet'}")
    enc = stats["encode"]
    for k, v in enc.items():
        if v:
            print(f"  encode in the running app, {k} (us): median {v['median_us']:.0f}"
                  f"  p95 {v['p95_us']:.0f}")  # fmt: skip
    state = b.full
    for s in stuck:
        s.close()
    for c in igc:
        c.stop()
    th.stop()
    print()
    encode_costs(state)


if __name__ == "__main__":
    main()
