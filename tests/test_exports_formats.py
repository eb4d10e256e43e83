"""Exports other tools read (Brainsight, Localite, BIDS) and the target imports, on the
real template brain: round trips, the MRI-space matrix by hand, one-line errors."""

from __future__ import annotations

import csv
import io
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from navapp.anatomy import Anatomy
from navapp.geometry import make_T, so3_exp
from navapp.motor import MepResult
from navapp.session import (
    PULSE_COLUMNS,
    AcceptedRegistration,
    PoseTarget,
    Session,
    TargetImportError,
    export_files,
    pulses_csv,
    read_target_file,
    targets_json,
    write_session_exports,
)
from navapp.session.brainsight import brainsight_text, read_brainsight_samples
from navapp.session.localite import (
    instrument_markers_xml,
    read_trigger_markers,
    trigger_markers_xml,
)
from navapp.targeting import (
    Target,
    coil_pose_for_target,
    stimulation_event,
    target_from_axis,
    target_from_cortex_point,
    target_from_label,
)

# A rigid registration written out by hand: 90 deg about z, then (10, -5, 20) mm.
R_HEAD_MRI = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
T_HEAD_MRI = make_T(R_HEAD_MRI, np.array([0.010, -0.005, 0.020]))


@pytest.fixture(scope="module")
def anatomy() -> Anatomy:
    return Anatomy.load_template()


def turned(t: Target, deg: float) -> Target:
    """The target with its handle turned ``deg`` about its axis."""
    R = so3_exp(t.axis_mri * np.radians(deg))
    return replace(t, name=f"{t.name} turned", handle_mri=R @ t.handle_mri)


@pytest.fixture(scope="module")
def targets(anatomy: Anatomy) -> list[Target]:
    c3 = target_from_label(anatomy, "C3", "left M1")
    f4 = target_from_label(anatomy, "F4", "right DLPFC")
    return [c3, f4, turned(c3, 70.0)]


def place(anatomy: Anatomy):
    def make(p: PoseTarget) -> Target:
        return target_from_axis(anatomy, p.origin, p.axis, p.handle, p.name)

    return make


def complete(anatomy: Anatomy):
    def make(name: str, point_m: np.ndarray) -> Target:
        return target_from_cortex_point(anatomy, point_m, name, source="import")

    return make


def session(tmp_path: Path, anatomy: Anatomy, targets: list[Target]) -> Session:
    """Targets, the hand-made registration, and pulses: on target, with the coil tilted
    and turned, and one untracked."""
    s = Session(tmp_path)
    for i, t in enumerate(targets, 1):
        s.target_added(f"t{i}", t, "t1")
    s.registration_set(AcceptedRegistration(T_HEAD_MRI, 1.0, "test", {}))
    on = coil_pose_for_target(targets[0], T_HEAD_MRI, 0.004)
    tilt = make_T(so3_exp(np.array([0.2, -0.1, 0.6])), np.zeros(3))
    off = on.copy()
    off[:3, :3] = on[:3, :3] @ tilt[:3, :3]
    for k, T in enumerate([on, off, None]):
        ev = stimulation_event(
            float(k), anatomy, T, T_HEAD_MRI, targets[0], None, label=f"p{k}", time_unix=1e9 + k
        )
        s.pulse(ev)
    return s


def assert_same_targets(got: list[Target], want: list[Target]) -> None:
    assert [t.name for t in got] == [t.name for t in want]
    for a, b in zip(got, want, strict=True):
        for k in ("point_mri", "entry_mri"):
            np.testing.assert_allclose(getattr(a, k), getattr(b, k), atol=1e-6, err_msg=k)
        for k in ("axis_mri", "handle_mri", "normal_mri"):
            np.testing.assert_allclose(getattr(a, k), getattr(b, k), atol=1e-6, err_msg=k)


def test_brainsight_and_localite_round_trip_targets_and_poses(
    tmp_path: Path, anatomy: Anatomy, targets: list[Target]
) -> None:
    st = session(tmp_path, anatomy, targets).state
    text = brainsight_text(st, "MNI305")
    assert text.startswith("# Version: 14\n# Coordinate system: NIfTI:Q:Other-Template\n")
    back = read_target_file(text, "b.txt", complete(anatomy), place(anatomy))
    assert_same_targets(back, targets)
    xml = instrument_markers_xml(st, "MNI305")
    back = read_target_file(xml, "im.xml", complete(anatomy), place(anatomy))
    assert_same_targets(back, targets)

    want = [p.event for p in st.pulses]
    for read, body in (
        (read_brainsight_samples, brainsight_text(st, "MNI305")),
        (read_trigger_markers, trigger_markers_xml(st, "MNI305")),
    ):
        space, rows = read(body, "pulses")
        assert space == "mri" and len(rows) == 3
        for ev, row in zip(want, rows, strict=True):
            T = row[-1]
            if ev.T_head_coil is None:
                assert T is None
                continue
            np.testing.assert_allclose(T_HEAD_MRI @ T, ev.T_head_coil, atol=1e-6)


def test_vendor_axes_match_their_documented_conventions(
    tmp_path: Path, anatomy: Anatomy, targets: list[Target]
) -> None:
    """Brainsight z points out of the head and y along the handle; Localite x into the
    head and y away from the handle (simnibs/utils/nnav.py)."""
    st = session(tmp_path, anatomy, targets).state
    t = targets[0]
    row = next(ln for ln in brainsight_text(st, "MNI305").splitlines() if ln.startswith("left"))
    v = [float(c) for c in row.split("\t")[1:]]
    np.testing.assert_allclose(v[:3], t.point_mri * 1e3, atol=1e-5)
    np.testing.assert_allclose(v[3:6], np.cross(t.axis_mri, t.handle_mri), atol=1e-6)  # m0
    np.testing.assert_allclose(v[6:9], t.handle_mri, atol=1e-6)  # m1: the handle
    np.testing.assert_allclose(v[9:12], -t.axis_mri, atol=1e-6)  # m2: out of the head
    xml = instrument_markers_xml(st, "MNI305")
    first = xml[xml.index("<Matrix4D") : xml.index("/>", xml.index("<Matrix4D"))]
    d = {k: float(v) for k, v in (a.split("=") for a in first.replace('"', "").split()[1:])}
    M = np.array([[d[f"data{r}{c}"] for c in range(4)] for r in range(4)])
    np.testing.assert_allclose(M[:3, 0], t.axis_mri, atol=1e-9)  # x into the head
    np.testing.assert_allclose(M[:3, 1], -t.handle_mri, atol=1e-9)
    np.testing.assert_allclose(M[:3, 3], t.entry_mri * 1e3, atol=1e-9)


def test_pulses_csv_has_mri_matrix_computed_by_hand(
    tmp_path: Path, anatomy: Anatomy, targets: list[Target]
) -> None:
    st = session(tmp_path, anatomy, targets).state
    text = pulses_csv(st)
    rows = list(csv.DictReader(io.StringIO(text)))
    assert list(rows[0]) == PULSE_COLUMNS and rows[0]["mri_space"] == "MNI305"
    T_hc = st.pulses[1].event.T_head_coil
    # inv(T_head_mri): rotation R^T (-90 deg about z), translation -R^T t.
    R_t = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t_mm = -R_t @ np.array([10.0, -5.0, 20.0])
    want_R = R_t @ T_hc[:3, :3]
    want_t = R_t @ (T_hc[:3, 3] * 1e3) + t_mm
    got = np.array([[float(rows[1][f"T_mri_coil_{r}{c}"]) for c in range(4)] for r in range(4)])
    np.testing.assert_allclose(got[:3, :3], want_R, atol=1e-6)
    np.testing.assert_allclose(got[:3, 3], want_t, atol=1e-4)
    np.testing.assert_allclose(got[3], [0, 0, 0, 1])
    head = [[float(rows[1][f"T_head_coil_{r}{c}"]) for c in range(3)] for r in range(3)]
    np.testing.assert_allclose(head, T_hc[:3, :3], atol=1e-6)
    assert rows[2]["T_mri_coil_00"] == "" and rows[2]["mep_amplitude_uv"] == ""
    js = targets_json(st.targets, st.active_id)
    assert js["mri_space"] == "MNI305" and "MNI305" in js["frames"]["mri"]


def test_bids_events_parse_back_with_csv_and_json(
    tmp_path: Path, anatomy: Anatomy, targets: list[Target]
) -> None:
    st = session(tmp_path, anatomy, targets).state
    paths = write_session_exports(st, tmp_path / "out", ("bids",))
    assert sorted(p.name for p in paths) == ["events.json", "events.tsv"]
    rows = list(csv.DictReader((tmp_path / "out/events.tsv").open(), delimiter="\t"))
    side = json.loads((tmp_path / "out/events.json").read_text())
    assert list(rows[0])[:3] == ["onset", "duration", "trial_type"]
    assert all(c in side for c in rows[0])
    assert side["NIBSCoordinateSystem"] == "fsaverage" and side["onset"]["Units"] == "s"
    onsets = [float(r["onset"]) for r in rows]
    assert onsets == sorted(onsets) and onsets[1] - onsets[0] == pytest.approx(1.0, abs=1e-3)
    T = np.array(json.loads(rows[1]["coil_transform"]))
    np.testing.assert_allclose(T[:3, 3], [float(rows[1][f"coil_{a}"]) for a in "xyz"], atol=1e-3)
    assert rows[2]["coil_x"] == "n/a" and rows[2]["mep_amplitude_uv"] == "n/a"
    assert rows[0]["target"] == "left M1" and rows[0]["trial_type"] == "tms_pulse"


def test_every_format_writes_its_files(
    tmp_path: Path, anatomy: Anatomy, targets: list[Target]
) -> None:
    st = session(tmp_path, anatomy, targets).state
    names = {f: sorted(export_files(st, f)) for f in ("navapp", "brainsight", "localite")}
    assert names["navapp"] == ["pulses.csv", "pulses.json", "targets.csv", "targets.json"]
    assert names["brainsight"] == ["brainsight.txt"]
    im, tm = names["localite"]
    assert im.startswith("InstrumentMarker") and tm.startswith("TriggerMarkers_Coil0_")
    assert len(im) == len("InstrumentMarker.xml") + 17


def test_mni_csv_goes_through_the_template_and_refuses_a_subject(anatomy: Anatomy) -> None:
    text = "name,x,y,z\nleft DLPFC,-38,44,26\n"
    got = read_target_file(text, "mni.csv", complete(anatomy), place(anatomy))
    assert [t.name for t in got] == ["left DLPFC"] and got[0].source == "mni152"
    assert np.linalg.norm(got[0].point_mri * 1e3 - [-38, 44, 26]) < 15.0
    with pytest.raises(TargetImportError, match=r"^mni\.csv: MNI coordinates need the template"):
        read_target_file(text, "mni.csv", complete(anatomy), place(anatomy), mri_space="subject")


BS_HEAD = (
    "# Version: 14\n# Coordinate system: NIfTI:Q:Aligned\n# Units: millimetres\n"
    "# Target Name\tLoc. X\tLoc. Y\tLoc. Z\tm0n0\tm0n1\tm0n2\tm1n0\tm1n1\tm1n2\tm2n0\tm2n1\tm2n2\n"
)
BS_ROW = "T1\t-37.5\t-12.0\t57.5\t1\t0\t0\t0\t1\t0\t0\t0\t1\n"
LO_HEAD = '<?xml version="1.0"?>\n<InstrumentMarkerList coordinateSpace="RAS">\n'
LO_MARKER = (
    '  <InstrumentMarker index="0">\n    <Marker description="M1">\n'
    '      <Matrix4D data00="{a}" data01="0" data02="0" data03="-40" data10="0" data11="1" '
    'data12="0" data13="-12" data20="0" data21="0" data22="1" data23="70" data30="0" '
    'data31="0" data32="0" data33="1"/>\n    </Marker>\n  </InstrumentMarker>\n'
)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("hello\n", r"^f: unknown target file format \(expected a navapp targets CSV"),
        (BS_HEAD + BS_ROW.replace("57.5", "(null)"), r"^f: line 5, column Loc\. Z: expected a "
         r"number, no value$"),
        (BS_HEAD + BS_ROW.replace("\t1\t0\t0\t0\t1", "\t2\t0\t0\t0\t1", 1),
         r"^f: line 5, columns m0n0\.\.m2n2: the 3x3 block is not orthonormal"),
        (BS_HEAD.replace("NIfTI:Q:Aligned", "Brainsight") + BS_ROW,
         r"^f: line with '# Coordinate system': Brainsight's own voxel space"),
        (BS_HEAD.replace("Loc. Y\t", "") + BS_ROW, r"^f: line 4: missing column\(s\) Loc\. Y"),
        (LO_HEAD + LO_MARKER.format(a="x") + "</InstrumentMarkerList>\n",
         r"^f: line 3, InstrumentMarker 1, Matrix4D data00: expected a number, got 'x'$"),
        (LO_HEAD + LO_MARKER.format(a="1") + "</InstrumentMarker>\n",
         r"^f: line 8: not well-formed XML \(mismatched tag\)$"),
        ('<?xml version="1.0"?>\n<!DOCTYPE x [<!ENTITY a "b">]>\n<x/>',
         r"^f: line 2: a DTD or entity declaration \(not accepted\)$"),
        ('<?xml version="1.0"?>\n<TriggerMarkerList coordinateSpace="RAS"/>\n',
         r"^f: line 2: trigger markers \(pulses\); expected <InstrumentMarkerList>$"),
        (LO_HEAD.replace("RAS", "XYZ") + "</InstrumentMarkerList>\n",
         r"^f: line 2, InstrumentMarkerList coordinateSpace: expected RAS, LPS or MNI"),
        ("name,x,y,z\nA,1,2\n", r"^f: line 2, column z: expected a number \(MNI mm\), got ''$"),
    ],
)  # fmt: skip
def test_malformed_files_give_one_line_errors(anatomy: Anatomy, text: str, message: str) -> None:
    with pytest.raises(TargetImportError, match=message) as e:
        read_target_file(text, "f", complete(anatomy), place(anatomy))
    assert "\n" not in str(e.value)


def test_a_pose_off_the_head_names_the_marker(anatomy: Anatomy) -> None:
    far = LO_HEAD + LO_MARKER.format(a="1").replace('"-40"', '"-400"') + "</InstrumentMarkerList>"
    with pytest.raises(
        TargetImportError,
        match=r"^f: line 3, InstrumentMarker 1: cannot place 'M1': 340 mm from the scalp",
    ):
        read_target_file(far, "f", complete(anatomy), place(anatomy))


# ---- reachable: the CLI and the web app --------------------------------------------------
def test_export_session_cli_writes_the_chosen_formats(
    tmp_path: Path, anatomy: Anatomy, targets: list[Target], capsys
) -> None:
    from navapp.cli import main

    s = session(tmp_path / "s", anatomy, targets)
    s.close()
    assert main(["export-session", str(tmp_path / "s"), "--out", str(tmp_path / "a")]) == 0
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == [
        "pulses.csv", "pulses.json", "targets.csv", "targets.json"
    ]  # fmt: skip
    out = tmp_path / "b"
    args = ["export-session", str(tmp_path / "s"), "--out", str(out), "--format", "brainsight"]
    assert main([*args, "--format", "bids"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["brainsight.txt", "events.json", "events.tsv"]
    assert main(["export-session", str(tmp_path / "s"), "--out", str(out), "--format", "all"]) == 0
    assert len(list(out.glob("InstrumentMarker*.xml"))) == 1 and (out / "targets.csv").exists()
    assert "wrote" in capsys.readouterr().out


def test_web_app_serves_the_exports_and_imports_vendor_files() -> None:
    from apiclient import send

    from navapp.devtools import demo_server

    with demo_server(image_scale=1 / 4, min_frames=3) as (_, server):
        app = server.app
        port = server.port
        assert send(port, "POST", "/api/targets", {"label": "C4", "name": "right M1"}).status == 201
        state = app.session.state
        for name in ("brainsight.txt", "localite-instrument-markers.xml", "events.tsv"):
            r = send(port, "GET", f"/api/session/{name}")
            assert r.status == 200, (name, r.body[:200])
        bs = send(port, "GET", "/api/session/brainsight.txt").body.decode()
        xml = send(port, "GET", "/api/session/localite-instrument-markers.xml").body.decode()
        n = len(state.targets)
        for body, ctype in ((bs, "text/plain"), (xml, "application/xml")):
            r = send(port, "POST", "/api/targets/import?name=f", body.encode(), content_type=ctype)
            assert r.status == 201, r.body[:300]
        assert len(app.session.state.targets) == 3 * n
        names = [t.name for t in app.session.state.targets.values()]
        assert names.count("right M1") == 3
        bad = send(port, "POST", "/api/targets/import?name=x.txt", b"what\n", content_type=None)
        assert bad.status == 400 and bad.error.startswith("x.txt: unknown target file format")
        assert len(app.session.state.targets) == 3 * n


def test_a_three_decimal_brainsight_file_is_read_as_a_rotation(
    anatomy: Anatomy, targets: list[Target]
) -> None:
    """Brainsight 8 writes 3 decimals: the block is a rotation only to ~1e-3, and is read
    as the nearest one."""
    t = targets[1]
    M = coil_pose_for_target(t)[:3, :3] @ np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])
    cells = [f"{v:.3f}" for v in (*(t.point_mri * 1e3), *M.T.reshape(-1))]
    text = BS_HEAD.replace("14", "8").replace("Q:", "") + "\t".join(["T", *cells]) + "\n"
    (got,) = read_target_file(text, "v8.txt", complete(anatomy), place(anatomy))
    np.testing.assert_allclose(got.axis_mri, t.axis_mri, atol=3e-3)
    np.testing.assert_allclose(got.point_mri, t.point_mri, atol=1e-3)
    assert abs(got.handle_mri @ got.axis_mri) < 1e-9


def test_mep_values_reach_every_export(
    tmp_path: Path, anatomy: Anatomy, targets: list[Target]
) -> None:
    st = session(tmp_path, anatomy, targets).state
    mep = MepResult(812.5, 22.4, 6.1, 1.5, None, (15.0, 50.0))
    p = st.pulses[0]
    st.pulses[0] = replace(p, event=replace(p.event, mep=mep, intensity_pct_mso=55.0))
    row = next(csv.DictReader(io.StringIO(pulses_csv(st))))
    assert (row["mep_amplitude_uv"], row["mep_latency_ms"], row["mep_rejected"]) == (
        "812.5",
        "22.4",
        "0",
    )
    assert row["intensity_pct_mso"] == "55.0"
    bs = brainsight_text(st, "MNI305").splitlines()
    head = next(ln for ln in bs if ln.startswith("# Sample Name"))[2:].split("\t")
    sample = dict(
        zip(head, next(ln for ln in bs if ln.startswith("Sample 1")).split("\t"), strict=True)
    )
    assert sample["EMG Peak-to-peak 1"] == "812.500000" and sample["Stim. Power A"] == "55.000000"
    xml = trigger_markers_xml(st, "MNI305")
    assert '<Value key="mepAmplitude" response="812.5"/>' in xml
    assert '<Value key="mepMaxTime" response="22400.0"/>' in xml
    ev_row = next(
        csv.DictReader(io.StringIO(export_files(st, "bids")["events.tsv"]), delimiter="\t")
    )
    assert ev_row["mep_amplitude_uv"] == "812.5" and ev_row["intensity_pct_mso"] == "55.0"
