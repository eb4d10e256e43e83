"""Seeded random requests over every route of the front door: no 5xx, ever.

Valid-ish and hostile bodies (wrong types, huge and non-finite numbers, deep nesting, long
strings, control characters, JPEGs cut short or corrupt, chunked bodies over the limit,
wrong content types, unknown ids), sent as the app's pages send them (same Origin and
Host). Afterwards the app still tracks, and its status holds no internal error.
"""

from __future__ import annotations

import itertools
import json
import random
import re
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import simplejpeg
from apiclient import JSON, Answer, send

from navapp.devtools import demo_server
from navapp.server.service.loop_thread import wait_until
from navapp.server.web.server import Server
from navapp.session import WEB_FILES

SEED = 20250110
REQUESTS = 400
DEVICE = {"name": "fuzzpad", "width": 64, "height": 48}
HUGE_INT = "9" * 5000


@pytest.fixture(scope="module")
def service():
    with demo_server(image_scale=1 / 4, min_frames=11) as running:
        yield running


def device_jpeg(seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, (DEVICE["height"], DEVICE["width"], 3), np.uint8)
    return simplejpeg.encode_jpeg(img, quality=85)


def deep(n: int) -> Any:
    v: Any = 1
    for _ in range(n):
        v = [v]
    return v


def hostile_value(rng: random.Random) -> Any:
    return rng.choice(
        [
            None,
            True,
            False,
            0,
            -1,
            2**63,
            1e308,
            -1e308,
            5e-324,
            float("nan"),
            float("inf"),
            "NaN",
            "1e308",
            "",
            " ",
            "C3",
            "t1",
            "cam0",
            "x" * rng.choice([65, 300, 20000]),
            "\x00\x1b[31m\u202e\n",
            "\ud800",
            '=HYPERLINK("x")',
            [1, 2, 3],
            [True, False, True],
            ["0.03", "-0.02", "0.06"],
            [0.03, -0.02],
            [1e308, 1e308, 1e308],
            {},
            {"a": {"b": [1]}},
            deep(20),
            deep(40),
        ]
    )


# ---- what each route is sent -------------------------------------------------------------
def valid_bodies(server: Server) -> dict[str, list[dict]]:
    t = next(iter(server.app.targets.values()), None)
    near = [0.0, 0.0, 0.0] if t is None else (t.point_mri + 0.002 * t.normal_mri).tolist()
    board = {"camera": "cam0", "board": "chessboard", "cols": 9, "rows": 6, "square_m": 0.025}
    charuco = {**board, "board": "charuco", "cols": 5, "rows": 7, "marker_m": 0.018}
    return {
        "targets": [
            {"label": "C3", "name": "fuzz"},
            {"point_mri": near},
            {"ray_origin": [0.0, 0.0, 0.5], "ray_direction": [0.0, 0.0, -1.0]},
        ],
        "target": [
            {"name": "renamed"},
            {"active": True},
            {"thresholds": {"tilt_deg": [4, 6], "dwell_on_s": 0.3}},
            {"thresholds": {"gap_on_mm": [-3, 5], "gap_off_mm": [-5, 7]}},
            {"thresholds": None},
        ],
        "pending": [
            {"point_mri": near},
            {"ray_origin": [0.0, 0.0, 0.5], "ray_direction": [0.0, 0.0, -1.0]},
            {"nudge_mm": [0.0, 2.0, 0.0]},
        ],
        "confirm": [{"name": "fuzz pending"}, {}],
        "active": [{"id": "t1"}, {"id": None}],
        "pulse": [{"label": "fuzz"}, {}],
        "intensity": [{"intensity_pct_mso": 55}, {"intensity_pct_mso": None}],
        "registration": [{"name": "nasion"}, {"name": "lpa"}, {}],
        "devices": [DEVICE, {**DEVICE, "hfov_deg": 70}],
        "recording": [{"name": "fuzzrec"}, {}],
        "calibration": [board, charuco, {"frames": 5}, {}],
        "device_calibration": [{}, {}, board, {**board, "cols": 7}],
    }


def json_body(rng: random.Random, valid: list[dict]) -> tuple[bytes, str | None, bool]:
    """(raw body, Content-Type, chunked): a valid body or one of many ways to spoil it."""
    v = dict(rng.choice(valid))
    kind = rng.randrange(14)
    if kind <= 3:
        raw = json.dumps(v).encode()
    elif kind == 4:
        key = rng.choice([*v, "name", "label", "point_mri"]) if v else "name"
        raw = json.dumps({**v, key: hostile_value(rng)}).encode()
    elif kind == 5:
        keys = list(v)
        raw = json.dumps({k: v[k] for k in keys if rng.random() < 0.5}).encode()
    elif kind == 6:
        key = rng.choice([*v, "cols", "frames", "width"]) if v else "cols"
        raw = json.dumps({**v, key: 0}).replace(f'"{key}": 0', f'"{key}": {HUGE_INT}').encode()
    elif kind == 7:
        raw = b'{"point_mri": ' + b"[" * 30000 + b"]" * 30000 + b"}"
    elif kind == 8:
        raw = rng.choice(
            [b"{not json", b"[1, 2]", b"NaN", b'{"a": Infinity}', b"\xff\xfe{}", b"null", b'"x"']
        )
    elif kind == 9:
        raw = json.dumps({**v, "name": "y" * 70000}).encode()  # over the 64 kB limit
    elif kind == 10:
        return json.dumps(v).encode(), rng.choice(["text/plain", "text/csv", None]), False
    elif kind == 11:
        return json.dumps(v).encode(), JSON, True
    elif kind == 12:
        raw = b'{"label": "' + b"z" * rng.choice([70000, 7 * 1024 * 1024]) + b'"}'
        return raw, JSON, True
    else:
        raw = b""
    return raw, JSON, False


def csv_body(rng: random.Random, server: Server) -> tuple[bytes, str | None, bool]:
    head = "name,point_mri_x_mm,point_mri_y_mm,point_mri_z_mm\n"
    t = next(iter(server.app.targets.values()), None)
    p = [0.0, 0.0, 0.0] if t is None else (1e3 * t.point_mri).tolist()
    rows = [
        f"fuzz,{p[0]:.2f},{p[1]:.2f},{p[2]:.2f}",
        "=cmd|' /C calc'!A0,{:.2f},{:.2f},{:.2f}".format(*p),
        "far,1000,0,0",
        "metres,0.03,-0.02,0.06",
        "bad\x01,1,2,3",
        "x" * 1_000_000 + ",1,2,3",
        f"big,{HUGE_INT},0,0",
        "nan,NaN,1,2",
        ",1,2,3",
    ]
    kind = rng.randrange(7)
    if kind == 5:  # another tool's file, as exported, cut short or with a cell spoiled
        name = rng.choice(["brainsight.txt", "localite-instrument-markers.xml"])
        text = send(server.port, "GET", f"/api/session/{name}").body.decode()
        text = rng.choice([text, text[: len(text) // 2], text.replace("0", "x", 1)])
        return text.encode(), rng.choice(["text/plain", "application/xml", None]), False
    if kind == 6:
        text = "name,x,y,z\n" + rng.choice(["DLPFC,-38,44,26", "far,900,0,0", "bad,1,2"]) + "\n"
        return text.encode(), "text/csv", False
    if kind == 0:
        text = head + "\n".join(rng.sample(rows, rng.randrange(1, 4))) + "\n"
    elif kind == 1:
        text = "garbage\n\x00\x00\n"
    elif kind == 2:
        return b"\xff\xfe\x00bad", "text/csv", False
    elif kind == 3:
        text = head + rows[0] + "\n"
        return text.encode(), "text/csv", True
    else:
        text = head + rows[rng.randrange(len(rows))] + "\n"
    return text.encode(), "text/csv", False


def jpeg_body(rng: random.Random, seed: int) -> tuple[bytes, str | None, bool]:
    j = device_jpeg(seed)
    return (
        rng.choice(
            [
                j,
                j,
                j[: len(j) // 2],
                j[:200] + bytes(200) + j[400:],
                j[:150],
                b"\xff\xd8" + bytes(100),
                b"not a jpeg",
                b"",
            ]
        ),
        "image/jpeg",
        rng.random() < 0.2,
    )


Request = tuple[str, str, bytes | None, str | None, bool]
Maker = Callable[[random.Random], Request]


def makers(server: Server) -> dict[tuple[str, str], Maker]:
    """One request maker per route (method, canonical path) of ``build_web_app``."""
    valid = valid_bodies(server)

    def ids(rng: random.Random) -> str:
        known = list(server.app.targets) or ["t1"]
        return rng.choice([*known, *known, "t99999", "nope", "%00", "x" * 300])

    def get(path: Callable[[random.Random], str]) -> Maker:
        return lambda rng: ("GET", path(rng), None, None, False)

    def post(path: Callable[[random.Random], str], body: Callable) -> Maker:
        return lambda rng: ("POST", path(rng), *body(rng))

    def js(key: str) -> Callable:
        return lambda rng: json_body(rng, valid[key])

    pick = lambda *xs: lambda rng: rng.choice(xs)  # noqa: E731
    return {
        ("GET", "/"): get(pick("/")),
        ("GET", "/side"): get(pick("/side")),
        ("GET", "/camera"): get(pick("/camera")),
        ("GET", "/guide"): get(pick("/guide")),
        ("GET", "/api/live"): get(pick("/api/live")),  # not an upgrade: a 4xx
        ("GET", "/static"): get(
            pick("/static/navapp.js", "/static/nope.js", "/static/..%2f..%2fetc")
        ),
        ("GET", "/api/status"): get(pick("/api/status")),
        ("GET", "/api/targets"): get(pick("/api/targets")),
        ("POST", "/api/targets"): post(pick("/api/targets"), js("targets")),
        ("PATCH", "/api/targets/{tid}"): lambda rng: (
            "PATCH",
            f"/api/targets/{ids(rng)}",
            *json_body(rng, valid["target"]),
        ),
        ("DELETE", "/api/targets/{tid}"): lambda rng: (
            "DELETE",
            f"/api/targets/{ids(rng)}",
            None,
            None,
            False,
        ),
        ("GET", "/api/targets/pending"): get(pick("/api/targets/pending")),
        ("POST", "/api/targets/pending"): post(pick("/api/targets/pending"), js("pending")),
        ("POST", "/api/targets/pending/{action}"): post(
            lambda rng: "/api/targets/pending/" + rng.choice(["confirm", "cancel", "nope"]),
            js("confirm"),
        ),
        ("POST", "/api/targets/undo"): post(pick("/api/targets/undo"), js("pulse")),
        ("POST", "/api/active"): post(pick("/api/active"), js("active")),
        ("POST", "/api/pulse"): post(pick("/api/pulse"), js("pulse")),
        ("GET", "/api/pulses"): get(pick("/api/pulses")),
        ("GET", "/api/motor"): get(pick("/api/motor")),
        ("POST", "/api/intensity"): post(pick("/api/intensity"), js("intensity")),
        ("GET", "/api/registration"): get(pick("/api/registration")),
        ("POST", "/api/registration/{action}"): post(
            lambda rng: (
                "/api/registration/"
                + rng.choice(
                    ["fiducial", "fiducial", "scalp", "compute", "accept", "clear", "nope"]
                )
            ),
            js("registration"),
        ),
        ("GET", "/api/session"): get(pick("/api/session")),
        ("GET", "/api/session/{name}"): get(
            lambda rng: "/api/session/" + rng.choice([*WEB_FILES, "x.exe"])
        ),
        ("POST", "/api/targets/import"): post(
            lambda rng: (
                "/api/targets/import"
                + rng.choice(["", "?name=mine.csv", "?name=%1b%5b31m", "?name=" + "n" * 300])
            ),
            lambda rng: csv_body(rng, server),
        ),
        ("GET", "/api/cameras/{camera}/frame.jpg"): get(
            lambda rng: (
                f"/api/cameras/{rng.choice(['cam0', 'cam2', 'nope', DEVICE['name']])}/frame.jpg"
            )
        ),
        ("GET", "/api/cameras/{camera}/stream"): get(
            lambda rng: (
                f"/api/cameras/{rng.choice(['cam0', 'nope'])}/stream"
                + rng.choice(["", "?fps=5", "?fps=abc", "?fps=1e308", "?fps=nan"])
            )
        ),
        ("POST", "/api/cameras/{camera}/upload"): lambda rng: (
            "POST",
            f"/api/cameras/{rng.choice([DEVICE['name']] * 4 + ['cam0', 'ghost'])}/upload",
            *jpeg_body(rng, rng.randrange(1000)),
        ),
        ("GET", "/api/devices"): get(pick("/api/devices")),
        ("POST", "/api/devices"): post(pick("/api/devices"), js("devices")),
        ("GET", "/api/devices/{name}/frame.jpg"): get(
            lambda rng: f"/api/devices/{rng.choice([DEVICE['name'], 'ghost', 'cam0'])}/frame.jpg"
        ),
        ("GET", "/api/devices/{name}/calibration"): get(
            lambda rng: f"/api/devices/{rng.choice([DEVICE['name'], 'ghost'])}/calibration"
        ),
        ("POST", "/api/devices/{name}/calibration/{action}"): lambda rng: (
            (
                "POST",
                f"/api/devices/{rng.choice([DEVICE['name']] * 4 + ['ghost'])}/calibration/frame",
                *jpeg_body(rng, rng.randrange(1000)),
            )
            if rng.random() < 0.5
            else (
                "POST",
                f"/api/devices/{rng.choice([DEVICE['name']] * 4 + ['ghost'])}/calibration/"
                + rng.choice(["start", "start", "calibrate", "accept", "cancel", "nope"]),
                *json_body(rng, valid["device_calibration"]),
            )
        ),
        ("GET", "/api/sim/handheld.jpg"): get(pick("/api/sim/handheld.jpg")),
        ("GET", "/api/scene/head.glb"): get(pick("/api/scene/head.glb")),
        ("GET", "/api/scene/state"): get(pick("/api/scene/state", "/api/scene/state?x=1")),
        ("GET", "/api/recording"): get(pick("/api/recording")),
        ("POST", "/api/recording/{action}"): post(
            lambda rng: "/api/recording/" + rng.choice(["start", "stop", "stop", "pause"]),
            js("recording"),
        ),
        ("GET", "/api/calibration"): get(pick("/api/calibration")),
        ("POST", "/api/calibration/{kind}/{action}"): post(
            lambda rng: (
                "/api/calibration/"
                + rng.choice(["intrinsics", "intrinsics", "extrinsics", "nope"])
                + "/"
                + rng.choice(["start", "start", "calibrate", "check", "apply", "cancel", "x"])
            ),
            js("calibration"),
        ),
        ("GET", "/api/calibration/intrinsics/preview.jpg"): get(
            pick("/api/calibration/intrinsics/preview.jpg")
        ),
        ("GET", "/api/qr.png"): get(pick("/api/qr.png")),
        ("GET", "/viser"): get(pick("/viser")),
        ("GET", "/viser/{tail}"): get(
            pick("/viser/", "/viser/index.html", "/viser/v/fuzz/", "/viser/v/b@d/", "/viser/x.js")
        ),
    }


def routes(server: Server) -> set[tuple[str, str]]:
    app = server._runner.app  # type: ignore[union-attr]
    out = set()
    for r in app.router.routes():
        if r.method == "HEAD":  # added by aiohttp for every GET
            continue
        path = re.sub(r"\{tail:[^}]*\}", "{tail}", r.resource.canonical)
        out.add((r.method, path))
    return out


def check(req: Request, a: Answer) -> None:
    method, path, body, _, _ = req
    where = f"{method} {path[:80]} {(body or b'')[:60]!r}"
    assert a.status < 500, f"{where} -> {a.status} {a.body[:200]!r}"
    if path.startswith("/api/") and a.status >= 400 and "/stream" not in path:
        assert a.content_type.startswith("application/json"), where
        err = json.loads(a.body)["error"]
        assert isinstance(err, str) and "\n" not in err and len(err) < 400, (where, err)


@pytest.mark.slow
def test_random_requests_over_every_route_never_fail_the_app(service) -> None:
    th, server = service
    app = server.app
    table = makers(server)
    assert routes(server) == set(table), "a route without a request maker (or a stale one)"
    errors_before = list(app.errors)
    rng = random.Random(SEED)
    order = sorted(table)
    codes: Counter[int] = Counter()
    frames_at: list[int] = []
    for i in range(REQUESTS):
        key = order[i % len(order)] if i < len(order) else rng.choice(order)
        req = table[key](rng)
        method, path, body, ctype, chunked = req
        if chunked and body is not None:
            step = 65536
            parts = (body[k : k + step] for k in range(0, len(body), step))
            a = send(
                server.port, method, path, None, ctype, chunks=parts, read="/stream" not in path
            )
        else:
            a = send(server.port, method, path, body, ctype, read="/stream" not in path)
        check(req, a)
        codes[a.status] += 1
        if i % 50 == 0:
            frames_at.append(app.frames_tracked)
    th.call(lambda: app.stop_recording() if app.recorder is not None else None)
    # Most requests reached the handlers (a same-origin check may refuse some with 403).
    assert sum(n for c, n in codes.items() if c != 403) > 0.8 * REQUESTS, codes
    assert sum(n for c, n in codes.items() if c < 300) > 0.2 * REQUESTS, codes
    # Tracking went on throughout and goes on now; the status is healthy.
    assert all(b > a for a, b in itertools.pairwise(frames_at)), frames_at
    f0 = app.frames_tracked
    assert wait_until(lambda: app.frames_tracked > f0 + 10, 30)
    st = send(server.port, "GET", "/api/status")
    assert st.status == 200 and st.json["ok"] is True
    new = [e for e in app.errors if e not in errors_before]
    assert not new, new
    assert th.thread.is_alive()
    print(f"fuzz: {REQUESTS} requests, seed {SEED}, answers {dict(sorted(codes.items()))}")
