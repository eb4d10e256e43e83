"""Long runs (issue 10, item 12): the demo's resident memory and tracking rate over time.

    python benchmarks/soak.py --minutes 60 [--warmup 2] [--json FILE] [--env KEY=VALUE]

Runs ``python -m navapp.cli demo`` as a subprocess with what a clinic keeps connected for
hours: two headless Chromium viewers (the 3D view ``/viser/`` and the side-by-side page
``/side`` with its MJPEG camera images), one Unity JSON-lines client and one OpenIGTLink
client (pyigtl). It samples the demo's VmRSS (``/proc/<pid>/status``) every ``--sample-s``
and its ``/api/status`` every minute, then prints the RSS at the end of the warm-up, a
least-squares growth after the warm-up (MB/h and MB/min), the end RSS, and per minute the
tracking rate (frame sets/s) and the frames dropped. ``--env`` passes variables to the
demo only (e.g. ``MALLOC_ARENA_MAX=2``, or ``PYTHONTRACEMALLOC`` for a diagnosis).
It stops exactly the processes it started.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyigtl

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # this checkout's navapp
from navapp import devtools  # noqa: E402

CHROMIUM = devtools.CHROMIUM
CHROMIUM_FLAGS = ["--headless", *devtools.CHROMIUM_FLAGS, "--window-size=1024,768"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float | None:
    """VmRSS of ``pid`` in MB (None once it has exited)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def linear_fit(t_s: list[float], y: list[float]) -> float:
    """Slope (units per second) of the least-squares line; 0 for fewer than two points."""
    if len(t_s) < 2:
        return 0.0
    return float(np.polyfit(np.asarray(t_s), np.asarray(y), 1)[0])


@dataclass
class Demo:
    """The demo as a subprocess; ``url`` is the link it prints."""

    port: int
    unity_port: int
    igtl_port: int
    env: dict[str, str]
    proc: subprocess.Popen | None = None
    url: str = ""
    log: list[str] = field(default_factory=list)

    def start(self, timeout_s: float = 120) -> Demo:
        cmd = [sys.executable, "-m", "navapp.cli", "demo", "--host", "127.0.0.1"]
        cmd += ["--port", str(self.port), "--unity-port", str(self.unity_port)]
        cmd += ["--igtl-port", str(self.igtl_port)]
        env = {**os.environ, **self.env}
        self.proc = subprocess.Popen(
            cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        ready = threading.Event()
        threading.Thread(target=self._read, args=(ready,), daemon=True).start()
        if not ready.wait(timeout_s):
            self.stop()
            raise RuntimeError("demo did not start:\n" + "\n".join(self.log[-20:]))
        return self

    def _read(self, ready: threading.Event) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            self.log.append(line.rstrip())
            if "navapp: open " in line and not self.url:
                self.url = line.split("navapp: open ", 1)[1].split()[0]
                ready.set()

    def status(self) -> dict | None:
        base = f"http://127.0.0.1:{self.port}"
        try:
            with urllib.request.urlopen(f"{base}/api/status", timeout=10) as r:
                return json.load(r)
        except (OSError, ValueError):
            return None

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()  # the demo stops cleanly on SIGTERM as on SIGINT
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


class Viewer:
    """One headless Chromium on one page, in a profile of its own that ``close`` removes."""

    def __init__(self, url: str) -> None:
        self.profile = tempfile.mkdtemp(prefix="navapp-soak-")
        args = [str(CHROMIUM), *CHROMIUM_FLAGS, f"--user-data-dir={self.profile}", url]
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        shutil.rmtree(self.profile, ignore_errors=True)


class Clients:
    """A Unity JSON-lines reader and a pyigtl client; each reconnects if dropped. With a
    token (off loopback) the Unity client authenticates first, as docs/streams.md says."""

    def __init__(self, unity_port: int, igtl_port: int, token: str | None = None) -> None:
        self.unity_port, self.igtl_port, self.token = unity_port, igtl_port, token
        self.stop = threading.Event()
        self.unity_lines = 0
        self.igtl_messages = 0
        self.reconnects = 0
        self.threads = [
            threading.Thread(target=self._unity, daemon=True),
            threading.Thread(target=self._igtl, daemon=True),
        ]

    def start(self) -> Clients:
        for t in self.threads:
            t.start()
        return self

    def _unity(self) -> None:
        while not self.stop.is_set():
            try:
                with socket.create_connection(("127.0.0.1", self.unity_port), 10) as s:
                    s.settimeout(10)
                    if self.token:
                        s.sendall(json.dumps({"command": "auth", "token": self.token}).encode())
                        s.sendall(b"\n")
                    with s.makefile("rb") as f:
                        for _ in f:
                            self.unity_lines += 1
                            if self.stop.is_set():
                                return
            except OSError:
                pass
            self.reconnects += 1
            self.stop.wait(1)

    def _igtl(self) -> None:
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", self.igtl_port)
        try:
            while not self.stop.is_set():
                self.igtl_messages += len(client.get_latest_messages())
                self.stop.wait(0.02)
        finally:
            client.stop()

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(15)


@dataclass
class Figures:
    """What the soak measured: RSS samples and per-minute status samples."""

    rss: list[tuple[float, float]] = field(default_factory=list)  # (s since start, MB)
    status: list[tuple[float, int, int]] = field(default_factory=list)  # (s, tracked, dropped)
    clip_done_s: float | None = None  # when the simulated clip was all in memory

    def warmup_end(self, warmup_s: float) -> float:
        """The warm-up, made longer if the renderer was still sending the clip (loaded once,
        a few tens of MB: not growth; on a busy machine it can take minutes)."""
        return max(warmup_s, self.clip_done_s or 0.0)

    def minutes(self) -> list[dict]:
        rows = []
        for (t0, n0, d0), (t1, n1, d1) in zip(self.status, self.status[1:], strict=False):
            rss = [m for t, m in self.rss if t <= t1]
            rows.append(
                {
                    "minute": round(t1 / 60),
                    "rate_per_s": (n1 - n0) / (t1 - t0),
                    "dropped": d1 - d0,
                    "rss_mb": rss[-1] if rss else float("nan"),
                }
            )
        return rows

    def summary(self, warmup_s: float) -> dict:
        warmup_s = self.warmup_end(warmup_s)
        after = [(t, m) for t, m in self.rss if t >= warmup_s]
        slope = linear_fit([t for t, _ in after], [m for _, m in after])
        rates = [r["rate_per_s"] for r in self.minutes()]
        drops = [r["dropped"] for r in self.minutes()]
        return {
            "warmup_end_min": warmup_s / 60,
            "clip_done_min": None if self.clip_done_s is None else self.clip_done_s / 60,
            "warmup_rss_mb": after[0][1] if after else float("nan"),
            "end_rss_mb": self.rss[-1][1] if self.rss else float("nan"),
            "growth_mb_per_h": 3600 * slope,
            "growth_mb_per_min": 60 * slope,
            "rate_min": min(rates, default=float("nan")),
            "rate_median": float(np.median(rates)) if rates else float("nan"),
            "dropped_total": sum(drops),
            "dropped_per_min_median": float(np.median(drops)) if drops else float("nan"),
        }


def print_figures(fig: Figures, warmup_s: float, minutes: float) -> dict:
    print(f"\n{'minute':>6} {'frame sets/s':>12} {'dropped':>8} {'RSS MB':>8}")
    for r in fig.minutes():
        print(f"{r['minute']:6d} {r['rate_per_s']:12.2f} {r['dropped']:8d} {r['rss_mb']:8.1f}")
    s = fig.summary(warmup_s)
    clip = "never" if s["clip_done_min"] is None else f"at {s['clip_done_min']:.1f} min"
    print(f"\nsoak {minutes:g} min, warm-up {s['warmup_end_min']:.1f} min (clip in memory {clip})")
    print(f"  RSS after warm-up {s['warmup_rss_mb']:.1f} MB, at the end {s['end_rss_mb']:.1f} MB")
    print(
        f"  growth after warm-up (least squares): {s['growth_mb_per_h']:.2f} MB/h"
        f" ({s['growth_mb_per_min']:.3f} MB/min)"
    )
    print(
        f"  tracking rate per minute: min {s['rate_min']:.2f}  median {s['rate_median']:.2f}"
        f" frame sets/s; dropped {s['dropped_total']} (median {s['dropped_per_min_median']:g}/min)"
    )
    return s


def clip_complete(status: dict) -> bool:
    """Has the simulated rig received its whole clip (``clip_frames`` "n/n")?"""
    for cam in status.get("cameras", {}).values():
        n, _, total = str(cam.get("source", {}).get("clip_frames", "1/1")).partition("/")
        if n != total:
            return False
    return True


def soak(demo: Demo, minutes: float, sample_s: float, fig: Figures) -> None:
    """Sample RSS every ``sample_s`` and the status every minute until ``minutes`` are up."""
    assert demo.proc is not None
    t0 = time.monotonic()
    next_status = 0.0
    while (t := time.monotonic() - t0) < 60 * minutes:
        m = rss_mb(demo.proc.pid)
        if m is None or demo.proc.poll() is not None:
            raise RuntimeError("the demo exited:\n" + "\n".join(demo.log[-20:]))
        fig.rss.append((t, m))
        if t >= next_status or fig.clip_done_s is None:
            st = demo.status()
            if st is not None and fig.clip_done_s is None and clip_complete(st):
                fig.clip_done_s = t
            if st is not None and t >= next_status:
                fig.status.append((t, int(st["frames_tracked"]), int(st["frames_dropped"])))
        if t >= next_status:
            next_status += 60
            print(f"  {t / 60:5.1f} min  RSS {m:7.1f} MB", flush=True)
        time.sleep(max(0.0, min(sample_s, 60 * minutes - (time.monotonic() - t0))))
    st = demo.status()
    if st is not None:
        fig.status.append((time.monotonic() - t0, st["frames_tracked"], st["frames_dropped"]))
    m = rss_mb(demo.proc.pid)
    if m is not None:
        fig.rss.append((time.monotonic() - t0, m))


def parse_env(items: list[str]) -> dict[str, str]:
    env = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--env {item}: expected KEY=VALUE")
        env[key] = value
    return env


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--warmup", type=float, default=2.0, help="minutes left out of the fit")
    ap.add_argument("--sample-s", type=float, default=10.0, help="RSS sampling period")
    ap.add_argument("--env", action="append", default=[], help="KEY=VALUE for the demo")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    a = ap.parse_args()
    # Run in the background, SIGINT is ignored: SIGTERM must still stop what was started.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if not CHROMIUM.exists():
        raise SystemExit(f"{CHROMIUM}: not found (apt-get install chromium)")

    demo = Demo(free_port(), free_port(), free_port(), parse_env(a.env))
    viewers: list[Viewer] = []
    clients: Clients | None = None
    fig = Figures()
    try:
        demo.start()
        base = demo.url.split("?")[0].rstrip("/")
        query = demo.url[len(base) :].lstrip("/")
        print(f"demo pid {demo.proc.pid} at {base}; env {demo.env or '{}'}", flush=True)
        viewers = [Viewer(f"{base}/viser/{query}"), Viewer(f"{base}/side{query}")]
        token = urllib.parse.parse_qs(urllib.parse.urlsplit(demo.url).query).get("token")
        clients = Clients(demo.unity_port, demo.igtl_port, token[0] if token else None).start()
        soak(demo, a.minutes, a.sample_s, fig)
    finally:
        if clients is not None:
            clients.close()
        for v in viewers:
            v.close()
        demo.stop()
    s = print_figures(fig, 60 * a.warmup, a.minutes)
    if clients is not None:
        print(
            f"  clients: {clients.unity_lines} Unity lines, {clients.igtl_messages} OpenIGTLink"
            f" messages, {clients.reconnects} reconnects"
        )
    if a.json:
        out = {"minutes": a.minutes, "warmup_min": a.warmup, "env": demo.env, **s}
        out |= {"per_minute": fig.minutes(), "rss": fig.rss}
        Path(a.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
