"""The live demo's rate (issue 14, item 4): frame sets tracked and dropped per second.

    python benchmarks/bench_live_rate.py [--seconds 60] [--viewers 1] [--json FILE]

Starts ``navapp demo`` as a subprocess, as a user does (a fresh process, its simulated
clip not yet rendered), opens ``--viewers`` headless Chromium viewers on the 3D view, and
reads ``/api/status`` once a second. It prints the share of frame sets dropped (the
source's frame sets that tracking never took, ``frames_dropped``) over the first 23 s,
over the whole run and once the demo's clip is rendered, and the tracking rate per second
(median, p5), with the machine's load average, which on a shared machine decides much of
the figure.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
from soak import CHROMIUM, Demo, Viewer, clip_complete, free_port

FIRST_S = 23.0  # the window in which issue 14 counted 35 of 303 frame sets dropped


def sample(demo: Demo, seconds: float) -> list[dict]:
    """One ``{t_s, tracked, dropped}`` per second from the first tracked frame set."""
    out: list[dict] = []
    t0 = None
    while t0 is None or time.monotonic() - t0 < seconds:
        st = demo.status()
        now = time.monotonic()
        if st is not None and st.get("frames_tracked", 0) > 0:
            t0 = now if t0 is None else t0
            out.append(
                {
                    "t_s": now - t0,
                    "tracked": st["frames_tracked"],
                    "dropped": st["frames_dropped"],
                    "clip_complete": clip_complete(st),
                }
            )
        time.sleep(max(0.0, 1.0 - (time.monotonic() - now)))
    return out


def window(samples: list[dict], until_s: float, from_s: float = 0.0) -> dict | None:
    """Tracked, dropped and the dropped share from ``from_s`` up to ``until_s``."""
    inside = [s for s in samples if from_s <= s["t_s"] <= until_s]
    if len(inside) < 2:
        return None
    first, last = inside[0], inside[-1]
    tracked = last["tracked"] - first["tracked"]
    dropped = last["dropped"] - first["dropped"]
    offered = tracked + dropped
    return {
        "seconds": round(last["t_s"] - first["t_s"], 1),
        "tracked": tracked,
        "dropped": dropped,
        "dropped_pct": round(100 * dropped / offered, 2) if offered else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--viewers", type=int, default=1, help="headless Chromium 3D viewers")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    a = ap.parse_args()
    if a.viewers and not CHROMIUM.exists():
        raise SystemExit(f"{CHROMIUM}: not found (apt-get install chromium)")
    demo = Demo(free_port(), free_port(), free_port(), {})
    viewers: list[Viewer] = []
    load_before = os.getloadavg()[0]
    try:
        demo.start()
        base = demo.url.split("?")[0].rstrip("/")
        query = demo.url[len(base) :].lstrip("/")
        viewers = [Viewer(f"{base}/viser/{query}") for _ in range(a.viewers)]
        samples = sample(demo, a.seconds)
    finally:
        for v in viewers:
            v.close()
        demo.stop()
    rates = np.diff([s["tracked"] for s in samples]) / np.diff([s["t_s"] for s in samples])
    fig = {
        "viewers": a.viewers,
        "load_average_1min": {"before": round(load_before, 2), "after": os.getloadavg()[0]},
        "first_23s": window(samples, FIRST_S),
        "whole_run": window(samples, a.seconds + 1),
        # Once the simulated clip is rendered its renderer exits: what a demo costs after.
        "clip_complete_s": next((s["t_s"] for s in samples if s["clip_complete"]), None),
        "tracking_hz": {
            "median": round(float(np.median(rates)), 1),
            "p5": round(float(np.percentile(rates, 5)), 1),
        },
    }
    f, w = fig["first_23s"], fig["whole_run"]
    print(
        f"first {f['seconds']} s: {f['dropped']} of {f['tracked'] + f['dropped']} frame sets "
        f"dropped ({f['dropped_pct']} %)"
    )
    print(
        f"whole run {w['seconds']} s: {w['dropped']} of {w['tracked'] + w['dropped']} "
        f"dropped ({w['dropped_pct']} %)"
    )
    print(
        f"tracking rate per second: median {fig['tracking_hz']['median']}, "
        f"p5 {fig['tracking_hz']['p5']} frame sets/s; load {fig['load_average_1min']}"
    )
    done = fig["clip_complete_s"]
    after = None if done is None else window(samples, a.seconds + 1, done)
    fig["after_clip"] = after
    if after is not None:
        print(
            f"after the clip was rendered ({done:.0f} s on): {after['dropped']} of "
            f"{after['tracked'] + after['dropped']} dropped ({after['dropped_pct']} %)"
        )
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(fig, fh, indent=1)


if __name__ == "__main__":
    main()
