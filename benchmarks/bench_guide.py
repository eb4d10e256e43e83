"""Tracked state to guide update in a real browser: how long after the app has a frame's
state the guide page shows it (DOM written) and paints it (next animation frame), and
how many of the tracked frames the page shows.

    /work/main/.venv/bin/python benchmarks/bench_guide.py [--seconds 20] [--scale 0.5]

Clocks: the page stamps each update with ``performance.timeOrigin + performance.now()``
and the server stamps each state with ``time.time()``; both are this machine's wall
clock. The offset between them is measured (a page read bracketed by two server reads)
and printed. Measured after the simulated clip has finished rendering (the renderer has
exited), as in a demo that has run for a minute.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's navapp
from navapp.devtools import chromium, start_demo  # noqa: E402


def stats(name: str, ms: np.ndarray) -> str:
    return (
        f"{name:<28} median {np.median(ms):6.1f} ms   p95 {np.percentile(ms, 95):6.1f} ms"
        f"   n {len(ms)}"
    )


def clock_offset_ms(page) -> tuple[float, float]:
    """(page clock - server clock, its uncertainty), both ms."""
    best = None
    for _ in range(20):
        t0 = time.time()
        page_ms = page.evaluate("performance.timeOrigin + performance.now()")
        t1 = time.time()
        if best is None or t1 - t0 < best[1]:
            best = (page_ms - 500.0 * (t0 + t1), 500.0 * (t1 - t0))
    return best  # type: ignore[return-value]


def main() -> None:
    from playwright.sync_api import sync_playwright

    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--loop-s", type=float, default=4.0)
    a = ap.parse_args()

    th, server = start_demo(a.scale, a.loop_s, start_timeout_s=180, whole_clip=True)
    app = server.app
    try:
        with sync_playwright() as p:
            browser = chromium(p)
            page = browser.new_page(viewport={"width": 1024, "height": 768})
            page.set_default_timeout(120_000)
            page.goto(f"http://127.0.0.1:{server.port}/guide")
            page.wait_for_function("window.guideLog && window.guideLog.length > 30")
            page.wait_for_timeout(2000)
            skip = page.evaluate("window.guideLog.length")
            n0 = app.frames_tracked
            page.wait_for_timeout(1000 * a.seconds)
            n = app.frames_tracked - n0
            log = page.evaluate("window.guideLog")[skip:]
            offset, unc = clock_offset_ms(page)
            browser.close()
    finally:
        th.stop()
    log = [e for e in log if e["paintedUnixMs"] is not None]
    tracked = np.array([e["trackedUnix"] for e in log]) * 1000.0 + offset
    capture = np.array([e["captureUnix"] for e in log]) * 1000.0 + offset
    shown = np.array([e["shownUnixMs"] for e in log])
    painted = np.array([e["paintedUnixMs"] for e in log])
    frames = len({e["frame"] for e in log})
    print(f"guide at 1024x768, {a.seconds:.0f} s, image scale {a.scale}")
    print(f"clock offset page - server {offset:+.2f} ms (+-{unc:.2f} ms), corrected")
    rate = f"{n / a.seconds:.1f}/s"
    print(f"frames tracked {n} ({rate}), shown by the page {frames} ({frames / n:.0%})")
    print(stats("capture -> tracked", tracked - capture))
    print(stats("tracked -> guide DOM", shown - tracked))
    print(stats("tracked -> guide painted", painted - tracked))
    print(stats("capture -> guide painted", painted - capture))


if __name__ == "__main__":
    main()
