"""Issue 10, items 5-8: sizes bounded, bad input a one-line 4xx naming the field, targets
plausible, names clean, CSV exports safe in a spreadsheet; and the loop never stalled.

One small simulated service for the module; requests are sent as its pages send them.
"""

from __future__ import annotations

import csv
import io
import re
import time

import numpy as np
import pytest
import simplejpeg
from apiclient import send

from navapp.devtools import demo_server
from navapp.server.service.latency import LoopLag
from navapp.server.service.loop_thread import wait_until
from navapp.server.web.request import MAX_JSON_BYTES
from navapp.server.web.server import Server
from navapp.session import csv_text_cell, csv_text_value, read_targets_csv
from navapp.targeting import cortex_offset_problem, text_problem


@pytest.fixture(scope="module")
def service():
    with demo_server(image_scale=1 / 4, min_frames=11) as running:
        yield running


def post(server: Server, path: str, body=None, **kw):
    return send(server.port, "POST", path, body, **kw)


def cortex_point(server: Server, offset_mm: float) -> np.ndarray:
    """A point ``offset_mm`` outside the cortex, along its normal at the C3 target."""
    t = next(t for t in server.app.targets.values())
    return t.point_mri + offset_mm * 1e-3 * t.normal_mri


def one_line(answer) -> str:
    assert 400 <= answer.status < 500, (answer.status, answer.body[:200])
    assert answer.content_type.startswith("application/json")
    err = answer.error
    assert "\n" not in err and len(err) < 300, err
    return err


def small_jpeg(w: int = 64, h: int = 48) -> bytes:
    rng = np.random.default_rng(0)
    return simplejpeg.encode_jpeg(rng.integers(0, 255, (h, w, 3), np.uint8), quality=90)


# ---- item 5: sizes bounded, the loop never stalled ---------------------------------------
def test_huge_board_is_refused_while_tracking_goes_on(service) -> None:
    """cols 1e9 froze the app for 81 s: now a 400, and tracking goes on while such requests
    keep coming (frames are tracked in the 2 s of requests, as in the 2 s before; a frozen
    loop tracks none). Counters, not their ratio: a loaded machine tracks fewer frames in
    either window, and unevenly."""
    _, server = service
    app = server.app
    body = {"camera": "cam0", "board": "chessboard", "cols": 1_000_000_000, "rows": 6}
    body["square_m"] = 0.025

    def frames_in(window_s: float, work) -> int:
        f0, end = app.frames_tracked, time.monotonic() + window_s
        while time.monotonic() < end:
            work()
        return app.frames_tracked - f0

    before = frames_in(2.0, lambda: time.sleep(0.05))
    answers = []

    def ask() -> None:  # paced like the quiet window: one request, then the same pause
        answers.append(post(server, "/api/calibration/intrinsics/start", body, timeout_s=30.0))
        time.sleep(0.05)

    during = frames_in(2.0, ask)
    assert answers and all(a.status == 400 for a in answers)
    assert "cols: expected a whole number 2-50, got 1000000000" in answers[0].error
    assert before > 0 and during > 0, (before, during)
    assert app.calibration.intrinsics is None


def test_loop_lag_is_in_the_status_and_sees_a_stall(service) -> None:
    th, server = service
    st = send(server.port, "GET", "/api/status").json
    lag = st["loop_lag_ms"]
    assert set(lag) >= {"median", "p95"} and lag["n"] > 0 and lag["p95"] >= lag["median"] >= 0
    th.call(time.sleep, 0.6)  # a handler that blocks the loop: the monitor wakes late
    lag = send(server.port, "GET", "/api/status").json["loop_lag_ms"]
    assert lag["max"] >= 400.0


def test_loop_lag_weighs_a_stall_by_its_length() -> None:
    lag = LoopLag(every_s=0.1, window_s=60.0)
    for k in range(20):
        lag.woke(k * 0.1, 0.002)
    assert lag.summary(now_s=2.0)["median"] == pytest.approx(2.0)
    lag.woke(10.0, 5.0)  # one wake-up 5 s late: 50 ticks were missed
    s = lag.summary(now_s=10.0)
    assert s["n"] == 20 + 51 and s["max"] == pytest.approx(5000.0)
    assert s["median"] > 1000.0  # most of the last seconds were a stall
    assert lag.summary(now_s=100.0)["n"] == 0  # older than the window


# ---- item 6: each input that was a 500 is a 400 naming the field -------------------------
def test_json_inputs_that_were_500s(service) -> None:
    _, server = service
    n_targets = len(server.app.targets)
    huge_int = "1" * 5000
    cases = [
        (b'{"point_mri": [1e308, 0, 0]}', "/api/targets", "point_mri is 1e+308 m from the cortex"),
        (
            b'{"ray_origin": [1e308, 0, 0], "ray_direction": [0, 0, 1]}',
            "/api/targets",
            "ray_origin:",
        ),
        (
            b'{"ray_origin": [0, 0, 0.3], "ray_direction": [1e308, 1e308, 1e308]}',
            "/api/targets",
            "missed",
        ),
        (
            f'{{"point_mri": [{huge_int}, 0, 0]}}'.encode(),
            "/api/targets",
            "point_mri: expected 3 finite numbers",
        ),
        (
            f'{{"camera": "cam0", "cols": {huge_int}, "rows": 6, "square_m": 0.02}}'.encode(),
            "/api/calibration/intrinsics/start",
            "cols: expected a whole number",
        ),
        (
            f'{{"camera": "cam0", "cols": 9, "rows": 6, "square_m": {huge_int}}}'.encode(),
            "/api/calibration/intrinsics/start",
            "square_m: expected a size",
        ),
        (
            f'{{"frames": {huge_int}}}'.encode(),
            "/api/calibration/extrinsics/start",
            "frames: expected a whole number",
        ),
        (
            b'{"point_mri": ' + b"[" * 30000 + b"]" * 30000 + b"}",
            "/api/targets",
            "body: JSON nested deeper than 32 levels",
        ),
        (b"[" * 30000, "/api/pulse", "body: JSON nested deeper than 32 levels"),
        (
            b'{"name": "x", "width": 640, "height": 480, "hfov_deg": 1e308}',
            "/api/devices",
            "hfov_deg:",
        ),
    ]
    for raw, path, want in cases:
        err = one_line(post(server, path, raw))
        assert want in err, (path, raw[:80], err)
        if huge_int.encode() in raw:  # shown by its length, not echoed
            assert "<a number of 5000 characters>" in err and huge_int not in err, err
    assert len(server.app.targets) == n_targets


def test_jpeg_uploads_cut_short_or_corrupt(service) -> None:
    _, server = service
    a = post(server, "/api/devices", {"name": "tab", "width": 64, "height": 48})
    assert a.status == 201, a.body
    jpeg = small_jpeg()
    assert post(server, "/api/cameras/tab/upload", jpeg, content_type="image/jpeg").status == 200
    cut = jpeg[: len(jpeg) // 2]
    corrupt = jpeg[:200] + bytes(200) + jpeg[400:]
    for data in (cut, corrupt, jpeg[:180], b"\xff\xd8" + bytes(50)):
        err = one_line(post(server, "/api/cameras/tab/upload", data, content_type="image/jpeg"))
        assert "JPEG" in err, err
    assert re.search(
        r"body: truncated JPEG \(no end-of-image marker\)",
        one_line(post(server, "/api/cameras/tab/upload", cut, content_type="image/jpeg")),
    )


def test_csv_with_a_megabyte_field(service) -> None:
    _, server = service
    text = "name,point_mri_x_mm,point_mri_y_mm,point_mri_z_mm\n" + "x" * 1_000_000 + ",1,2,3\n"
    err = one_line(post(server, "/api/targets/import", text.encode(), content_type="text/csv"))
    assert err == "targets.csv: line 2, column name: a cell longer than 131072 characters"
    text = "name,point_mri_x_mm,point_mri_y_mm,point_mri_z_mm\nM1,1," + "5" * 1_000_000 + ",3\n"
    err = one_line(post(server, "/api/targets/import", text.encode(), content_type="text/csv"))
    assert "line 2, column point_mri_y_mm: a cell longer than" in err


def test_chunked_body_is_held_to_the_json_limit(service) -> None:
    _, server = service
    n = len(server.app.pulses)
    piece = b" " * 65536

    def chunks():
        yield b'{"label": "x"'
        for _ in range(7 * 16):  # 7 MB
            yield piece
        yield b"}"

    err = one_line(post(server, "/api/pulse", chunks=chunks()))
    assert err == f"body: larger than {MAX_JSON_BYTES} bytes"
    ok = post(server, "/api/pulse", chunks=iter([b'{"label": ', b'"chunked"}']))
    assert ok.status == 201 and ok.json["label"] == "chunked"
    assert len(server.app.pulses) == n + 1


def test_json_endpoints_want_application_json(service) -> None:
    _, server = service
    n = len(server.app.pulses)
    for ctype in ("text/plain", "application/x-www-form-urlencoded", None):
        a = post(server, "/api/pulse", b'{"label": "x"}', content_type=ctype)
        assert a.status == 415 and a.content_type.startswith("application/json")
        assert a.body.count(b"\n") == 0 and "application/json" in a.error
    assert post(server, "/api/pulse", b"", content_type="text/plain").status == 201
    a = post(
        server, "/api/pulse", b'{"label": "y"}', content_type="application/json; charset=utf-8"
    )
    assert a.status == 201
    assert len(server.app.pulses) == n + 2


# ---- item 7: clinical plausibility -----------------------------------------------------
def test_target_points_far_from_the_cortex_are_refused(service) -> None:
    th, server = service
    app = server.app
    n = len(app.targets)
    err = one_line(post(server, "/api/targets", {"point_mri": [10.0, 0.0, 0.0]}))
    assert re.fullmatch(r"point_mri is 9\.9\d m from the cortex; coordinates are in metres", err), (
        err
    )
    err = one_line(post(server, "/api/targets", {"point_mri": [35.0, -20.0, 60.0]}))
    assert err.endswith("from the cortex; coordinates are in metres"), err
    p20 = cortex_point(server, 20.0).tolist()
    err = one_line(post(server, "/api/targets", {"point_mri": p20}))
    assert re.fullmatch(
        r"point_mri is 1[5-9]\.\d mm from the cortex; at most 15 mm is accepted .*", err
    ), err
    for bad in (
        [True, False, True],
        ["0.03", "-0.02", "0.06"],
        [0.03, -0.02],
        [0.03, "NaN", 0.06],
        {"x": 1},
    ):
        err = one_line(post(server, "/api/targets", {"point_mri": bad}))
        assert err.startswith("point_mri: expected 3 finite numbers"), err
    assert len(app.targets) == n
    p5 = cortex_point(server, 5.0).tolist()
    assert post(server, "/api/targets", {"point_mri": p5, "name": "near"}).status == 201
    th.call(setattr, app, "max_target_offset_mm", 30.0)  # the NavApp setting is what decides
    try:
        assert post(server, "/api/targets", {"point_mri": p20, "name": "far"}).status == 201
    finally:
        th.call(setattr, app, "max_target_offset_mm", 15.0)


def test_csv_points_far_from_the_cortex_are_refused(service) -> None:
    _, server = service
    n = len(server.app.targets)
    head = "name,point_mri_x_mm,point_mri_y_mm,point_mri_z_mm\n"
    text = head + "ok,{:.3f},{:.3f},{:.3f}\nfar,1000,0,0\n".format(*(1e3 * cortex_point(server, 2)))
    err = one_line(post(server, "/api/targets/import", text.encode(), content_type="text/csv"))
    assert re.fullmatch(
        r"targets\.csv: line 3, columns point_mri_x\.\.z_mm: "
        r"point_mri is 9\d\d\.\d mm from the cortex; .*",
        err,
    ), err
    text = head + "metres,0.035,-0.02,0.06\n"
    err = one_line(post(server, "/api/targets/import", text.encode(), content_type="text/csv"))
    assert err.endswith(
        "point_mri is within 1 mm of the MRI origin; coordinates are in millimetres"
    ), err
    assert len(server.app.targets) == n  # all rows or none


def test_offset_message_is_finite_for_any_point(service) -> None:
    _, server = service
    anatomy = server.app.anatomy
    for p, want in (
        ([1.7e308, 1.7e308, 1.7e308], "point_mri is farther than 1e308 m from the cortex"),
        ([1e308, 1e308, 1e308], "point_mri is 1.73e+308 m from the cortex"),
        ([1e300, 0, 0], "point_mri is 1e+300 m from the cortex; coordinates are in metres"),
        ([-999.0, 0, 0], "coordinates are in metres"),
    ):
        assert want in cortex_offset_problem(anatomy, np.array(p), 15.0)
    assert cortex_offset_problem(anatomy, cortex_point(server, 1.0), 15.0) is None


# ---- item 8: names and CSV cells -----------------------------------------------------
def test_names_are_limited_and_clean(service) -> None:
    _, server = service
    app = server.app
    n = len(app.targets)
    p = cortex_point(server, 1.0).tolist()
    cases = [
        ("x" * 65, "name: 65 characters, at most 64"),
        ("\x1b[31mred", "name: control character '\\x1b' at position 1"),
        ("ok\x00", "name: control character '\\x00' at position 3"),
        ("rtl\u202eevil", "name: control character '\\u202e' at position 4"),
        ("line\nbreak", "name: control character '\\n' at position 5"),
    ]
    for name, want in cases:
        assert one_line(post(server, "/api/targets", {"point_mri": p, "name": name})) == want
        assert one_line(post(server, "/api/targets", {"label": "C3", "name": name})) == want
    tid = next(iter(app.targets))
    a = send(server.port, "PATCH", f"/api/targets/{tid}", {"name": "a\tb"})
    assert one_line(a) == "name: control character '\\t' at position 2"
    assert one_line(post(server, "/api/targets", {"label": "C3" * 20})).startswith(
        "label: 40 characters"
    )
    assert one_line(post(server, "/api/pulse", {"label": "\x07"})).startswith(
        "label: control character"
    )
    text = "name,point_mri_x_mm,point_mri_y_mm,point_mri_z_mm\nbad\x01name,1,2,3\n"
    err = one_line(post(server, "/api/targets/import", text.encode(), content_type="text/csv"))
    assert err == "targets.csv: line 2, column name: control character '\\x01' at position 4"
    assert len(app.targets) == n
    x65 = "x" * 65
    assert text_problem("y" * 64, "name") is None and text_problem(x65, "name") is not None


def test_csv_exports_neutralise_formulas_and_round_trip(service) -> None:
    _, server = service
    app = server.app
    names = ['=HYPERLINK("http://x","y")', "+1+1", "-2+3", "@SUM(A1)", "'=quoted", "plain -1"]
    p = cortex_point(server, 0.5).tolist()
    ids = [post(server, "/api/targets", {"point_mri": p, "name": nm}).json["id"] for nm in names]
    st = send(server.port, "GET", "/api/session/targets.csv")
    assert st.status == 200
    rows = {r["id"]: r for r in csv.DictReader(io.StringIO(st.body.decode()))}
    for tid, nm in zip(ids, names, strict=True):
        cell = rows[tid]["name"]
        assert not cell.startswith(("=", "+", "-", "@")), cell
        assert csv_text_value(cell) == nm
    negative = [r for r in rows.values() if r["point_mri_x_mm"].startswith("-")]
    assert negative and all(
        float(r["point_mri_x_mm"]) < 0 for r in negative
    )  # numbers stay numbers
    back = read_targets_csv(st.body.decode())
    mine = {t.name: t for t in back if t.name in names}
    assert set(mine) == set(names)
    for tid, nm in zip(ids, names, strict=True):
        assert np.allclose(mine[nm].point_mri, app.targets[tid].point_mri, atol=1e-7)
    n = len(app.targets)
    imp = post(server, "/api/targets/import", st.body, content_type="text/csv")
    assert imp.status == 201, imp.body
    added = [t["name"] for t in imp.json["targets"][n:]]
    assert set(names) <= set(added)
    post(server, "/api/pulse", {"label": "=cmd|' /C calc'!A0"})
    pulses = send(server.port, "GET", "/api/session/pulses.csv").body.decode()
    last = list(csv.DictReader(io.StringIO(pulses)))[-1]
    assert last["label"] == "'=cmd|' /C calc'!A0"


def test_csv_text_cells_invert() -> None:
    for text in ["", "abc", "=1", "'=1", "''=1", "'abc", "-", "@", "\t1", "+x", "a=b"]:
        cell = csv_text_cell(text)
        assert csv_text_value(cell) == text
        assert not cell.startswith(("=", "+", "-", "@", "\t"))


def test_status_stays_clean(service) -> None:
    """After this module's hostile requests: no internal error, tracking going on."""
    _, server = service
    st = send(server.port, "GET", "/api/status").json
    assert not [e for e in st["errors"] if re.match(r"(GET|POST|PATCH|DELETE) /", e)], st["errors"]
    f0 = server.app.frames_tracked
    assert wait_until(lambda: server.app.frames_tracked > f0 + 5, 20)
    assert st["ok"] is True
