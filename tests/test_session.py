"""Sessions: the crash-safe journal, its replay, the exports and the import of targets;
and the acceptance check: SIGKILL a real process while pulses are logged, restart it on
the same folder, and find targets, registration and every acknowledged pulse again."""

from __future__ import annotations

import csv
import io
import json
import os
import queue
import random
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from navapp.geometry import make_T
from navapp.motor import MepResult
from navapp.session import (
    JOURNAL,
    PULSE_COLUMNS,
    TARGET_COLUMNS,
    TORN,
    AcceptedRegistration,
    Session,
    TargetImportError,
    decode_record,
    encode_record,
    open_session,
    pulses_csv,
    pulses_json,
    read_targets_csv,
    targets_csv,
)
from navapp.targeting import GuidanceErrors, StimulationEvent, StimulationPoint, Target


def target(name: str, x: float = 0.03) -> Target:
    return Target(
        name,
        np.array([x, 0.01, 0.06]),
        np.array([x + 0.01, 0.01, 0.085]),
        np.array([-0.37139068, 0.0, -0.92847669]),
        np.array([0.0, -1.0, 0.0]),
        np.array([0.37139068, 0.0, 0.92847669]),
        "test",
    )


def event(i: int, tgt: Target | None) -> StimulationEvent:
    T = make_T(np.eye(3), np.array([0.04, 0.01, 0.09 + 1e-3 * i]))
    stim = StimulationPoint(
        np.array([0.031, 0.01, 0.06]), np.array([0.0, 0.0, 1.0]), 0.002, 0.02, True, 0.03,
        np.array([0.04, 0.01, 0.085]), "lh",
    )  # fmt: skip
    errors = GuidanceErrors(1.0 + i, 21.8, -3.5, 2.0, 4.0, True)
    return StimulationEvent(float(i), T, np.eye(4), stim, tgt, errors, None, None, True, f"p{i}")


def fill(s: Session, pulses: int = 5) -> None:
    s.target_added("t1", target("M1"), "t1")
    s.target_added("t2", target("DLPFC", 0.05), "t1")
    s.target_added("t3", target("extra"), "t3")
    s.target_renamed("t2", "left DLPFC")
    s.target_deleted("t3", "t1")
    s.target_activated("t2")
    s.registration_set(AcceptedRegistration(np.diag([1.0, 1.0, 1.0, 1.0]) * 1.0, 1.5, "test", {}))
    for i in range(pulses):
        s.pulse(event(i, s.state.targets["t2"]))


# ---- the journal ------------------------------------------------------------------------
def test_records_carry_a_checksum_of_their_own_bytes() -> None:
    line = encode_record(3, "target_activated", {"id": "t1"}, 1700000000.5)
    assert line.endswith("\n") and json.loads(line)["crc32"]
    rec = decode_record(line)
    assert rec["seq"] == 3 and rec["data"] == {"id": "t1"}
    for bad, why in [
        (line.replace('"t1"', '"t2"'), "checksum mismatch"),
        (line[:40], "no checksum"),
        ('{"seq": 1}\n', "no checksum"),
        (encode_record(1, "nonsense", {}, 0.0), "unknown record kind"),
    ]:
        with pytest.raises(ValueError, match=why):
            decode_record(bad)


def test_replay_restores_targets_registration_and_pulses(tmp_path: Path) -> None:
    s = Session(tmp_path)
    fill(s)
    s.close()
    st = Session(tmp_path).state
    assert st.problems == []
    assert list(st.targets) == ["t1", "t2"] and st.targets["t2"].name == "left DLPFC"
    assert st.active_id == "t2" and st.next_id == 4  # deleted ids are never reused
    assert st.registration is not None and st.registration.rms_mm == 1.5
    assert [p.event.label for p in st.pulses] == [f"p{i}" for i in range(5)]
    np.testing.assert_allclose(st.pulses[2].event.T_head_coil, event(2, None).T_head_coil)
    assert st.pulses[0].event.target.name == "left DLPFC"
    assert st.last_seq == 1 + 7 + 4  # header, 7 changes, 5 pulses from 0


def test_an_mep_is_its_own_record_and_replays_onto_its_pulse(tmp_path: Path) -> None:
    s = Session(tmp_path)
    fill(s, pulses=3)
    size = (tmp_path / JOURNAL).stat().st_size
    mep = MepResult(812.5, 21.25, 12.0, 2.5, None, (15.0, 50.0))
    rec = s.mep(s.state.pulses[1].seq, mep)
    assert rec.event.mep == mep and rec.event.label == "p1"
    rejected = MepResult(300.0, 22.0, 80.0, 20.0, "background 80 uV", (15.0, 50.0))
    s.mep(s.state.pulses[2].seq, rejected)
    with pytest.raises(ValueError, match="no pulse was journalled as record 2"):
        s.mep(2, mep)  # record 2 is a target, not a pulse: refused, nothing written
    s.close()
    text = (tmp_path / JOURNAL).read_text()
    assert text.startswith(text[:size]) and text.count('"kind":"mep"') == 2  # appended only
    st = Session(tmp_path).state
    assert st.problems == []
    assert [p.event.mep for p in st.pulses] == [None, mep, rejected]
    assert st.pulses[2].event.mep.accepted_uv is None
    # a journal written before MEPs (no mep, no intensity keys) loads as pulses without them
    old = event(0, None).to_json()
    del old["mep"], old["intensity_pct_mso"]
    ev = StimulationEvent.from_json(old)
    assert ev.mep is None and ev.intensity_pct_mso is None


def test_torn_last_line_is_moved_aside_and_appends_continue(tmp_path: Path) -> None:
    s = Session(tmp_path)
    fill(s, pulses=3)
    s.close()
    path = tmp_path / JOURNAL
    n_lines = len(path.read_text().splitlines())
    whole = encode_record(99, "pulse", {"event": event(3, None).to_json()}, 1.0)
    with open(path, "a") as f:
        f.write(whole[: len(whole) // 2])  # the write the kill interrupted
    s = Session(tmp_path)
    assert len(s.state.problems) == 1
    assert f"{JOURNAL}: line {n_lines + 1}: torn last record" in s.state.problems[0]
    assert len(s.state.pulses) == 3 and (tmp_path / TORN).exists()
    s.pulse(event(4, None))
    s.close()
    st = Session(tmp_path).state
    assert st.problems == [] and [p.event.label for p in st.pulses] == ["p0", "p1", "p2", "p4"]


def test_corrupted_middle_line_is_reported_and_the_rest_recovered(tmp_path: Path) -> None:
    s = Session(tmp_path)
    fill(s, pulses=6)
    s.close()
    path = tmp_path / JOURNAL
    lines = path.read_text().splitlines(keepends=True)
    k = next(i for i, ln in enumerate(lines) if '"label":"p2"' in ln)
    lines[k] = lines[k].replace('"label":"p2"', '"label":"pX"')
    lines.insert(k + 2, "garbage \x00\x01 not a record\n")
    path.write_text("".join(lines))
    st = open_session(tmp_path)  # read-only view gives the same report
    s = Session(tmp_path)
    assert s.state.problems == st.problems and len(st.problems) == 2
    assert f"{path}: line {k + 1}: checksum mismatch" in st.problems[0]
    assert f"line {k + 3}: no checksum" in st.problems[1]
    assert [p.event.label for p in s.state.pulses] == ["p0", "p1", "p3", "p4", "p5"]
    assert list(s.state.targets) == ["t1", "t2"] and s.state.registration is not None
    s.pulse(event(6, None))  # continues after the highest sequence seen
    assert s.state.pulses[-1].seq == s.state.last_seq > st.last_seq


def test_records_that_do_not_fit_and_gaps_are_reported(tmp_path: Path) -> None:
    lines = [
        encode_record(0, "session", {"format": "navapp-session/1"}, 1.0),
        encode_record(1, "target_added", {"id": "t1", "target": target("a").to_json()}, 2.0),
        encode_record(2, "target_renamed", {"id": "t9", "name": "b"}, 3.0),
        encode_record(5, "target_activated", {"id": "t1"}, 4.0),
        encode_record(4, "target_activated", {"id": None}, 5.0),
    ]
    (tmp_path / JOURNAL).write_text("".join(lines))
    st = open_session(tmp_path)
    assert "line 3: target_renamed record does not apply (unknown target 't9')" in st.problems[0]
    assert "line 4: sequence jumps from 2 to 5" in st.problems[1]
    assert "line 5: sequence 4 after 5; skipped" in st.problems[2]
    assert st.active_id == "t1" and list(st.targets) == ["t1"]


# ---- exports and import -----------------------------------------------------------------
def test_pulse_exports_have_brainsight_like_columns_with_units(tmp_path: Path) -> None:
    s = Session(tmp_path)
    fill(s, pulses=2)
    rows = list(csv.DictReader(io.StringIO(pulses_csv(s.state))))
    assert list(rows[0]) == PULSE_COLUMNS and len(rows) == 2
    for col in ("time", "target", "coil_head_x_mm", "coil_head_qw", "distance_to_target_mm"):
        assert col in PULSE_COLUMNS
    assert "angle_error_deg" in PULSE_COLUMNS and "twist_error_deg" in PULSE_COLUMNS
    r = rows[1]
    assert r["target"] == "left DLPFC" and r["label"] == "p1" and r["on_target"] == "1"
    assert float(r["distance_to_target_mm"]) == 2.0 and float(r["angle_error_deg"]) == 21.8
    assert float(r["coil_head_z_mm"]) == pytest.approx(91.0) and float(r["coil_head_qw"]) == 1
    assert float(r["stim_mri_x_mm"]) == pytest.approx(31.0)
    assert float(r["session_time_s"]) >= 0 and r["time"][:4].isdigit()
    js = pulses_json(s.state)
    assert js["pulses"][1]["event"]["label"] == "p1" and js["pulses"][1]["index"] == 2
    paths = s.write_exports()
    assert sorted(p.name for p in paths) == [
        "pulses.csv", "pulses.json", "targets.csv", "targets.json"
    ]  # fmt: skip


def test_targets_round_trip_through_csv() -> None:
    targets = {"t1": target("M1"), "t2": target("DLPFC, left", 0.05)}
    text = targets_csv(targets, "t2")
    assert text.splitlines()[0].split(",") == TARGET_COLUMNS
    back = read_targets_csv(text)
    assert [t.name for t in back] == ["M1", "DLPFC, left"]
    for a, b in zip(targets.values(), back, strict=True):
        for k in ("point_mri", "entry_mri", "axis_mri", "handle_mri", "normal_mri"):
            np.testing.assert_allclose(getattr(b, k), getattr(a, k), atol=1e-6)
        assert b.source == "test"


def test_target_import_completes_bare_points_and_names_bad_cells() -> None:
    made = []

    def complete(name: str, point_m: np.ndarray) -> Target:
        made.append(point_m)
        return target(name, float(point_m[0]))

    got = read_targets_csv(
        "name,point_mri_x_mm,point_mri_y_mm,point_mri_z_mm\nA,30,10,60\n\n", complete=complete
    )
    assert [t.name for t in got] == ["A"]
    np.testing.assert_allclose(made[0], [0.03, 0.01, 0.06])
    head = "name,point_mri_x_mm,point_mri_y_mm,point_mri_z_mm\n"
    cases = [
        ("", "empty file"),
        ("name,x\nA,1\n", "line 1: missing column(s) point_mri_x_mm"),
        (head + "A,30,1O,60\n", "line 2, column point_mri_y_mm: expected a number, got '1O'"),
        (head + "A,30,10,60\n,1,2,3\n", "line 3, column name: empty"),
        (head + "A,30,nan,60\n", "line 2, column point_mri_y_mm: not finite"),
        (head.rstrip() + ",axis_mri_x\nA,1,2,3,1\n", "orientation columns incomplete"),
        (head + "A,30,10,60\n", "no orientation columns and no anatomy"),
    ]
    for text, msg in cases:
        with pytest.raises(TargetImportError, match=msg.replace("(", r"\(").replace(")", r"\)")):
            read_targets_csv(text, "in.csv", None if "anatomy" in msg else complete)
    full = targets_csv({"t1": target("M1")}, None).replace(",-1.0,", ",-3.0,")
    with pytest.raises(
        TargetImportError, match=r"line 2, columns handle_mri_x\.\.z: expected a unit"
    ):
        read_targets_csv(full)


# ---- acceptance: SIGKILL a real process --------------------------------------------------
class Demo:
    """``navapp demo --session DIR`` in a subprocess; its URL read from its output."""

    def __init__(self, session: Path) -> None:
        cmd = [sys.executable, "-u", "-m", "navapp.cli", "demo", "--host", "127.0.0.1",
               "--port", "0", "--unity-port", "0", "--igtl-port", "0", "--image-scale", "0.25",
               "--session", str(session)]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1
        )
        self.stderr: list[str] = []
        lines: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._pump, args=(self.proc.stdout, lines.put), daemon=True).start()
        self._heard = threading.Condition()
        threading.Thread(
            target=self._pump, args=(self.proc.stderr, self._keep), daemon=True
        ).start()
        self.url = ""
        while not self.url:  # however long a loaded machine takes, until it says or exits
            line = lines.get()
            if line is None:
                self.proc.wait(10)
                raise AssertionError(f"demo did not start: {''.join(self.stderr)[-2000:]}")
            if line.startswith("navapp: open "):
                self.url = line.split()[-1].rstrip("/")

    def _keep(self, line: str | None) -> None:
        if line is not None:
            with self._heard:
                self.stderr.append(line)
                self._heard.notify_all()

    def said(self, fragment: str, timeout_s: float = 60.0) -> bool:
        """Whether stderr has, or gets, a line with ``fragment``: it is read apart from
        stdout, so what the app printed before its URL may be read after it."""
        with self._heard:
            return self._heard.wait_for(
                lambda: any(fragment in ln for ln in self.stderr), timeout_s
            )

    @staticmethod
    def _pump(stream, put) -> None:
        for line in stream:
            put(line)
        put(None)  # end of output: the process has exited

    def call(self, path: str, body: bytes | dict | None = None, method: str = "GET"):
        data = json.dumps(body).encode() if isinstance(body, dict) else body
        headers = {"Content-Type": "application/json"} if isinstance(body, dict) else {}
        req = urllib.request.Request(self.url + path, data=data, headers=headers, method=method)
        try:
            with urllib.request.urlopen(req, timeout=10) as r:
                raw = r.read()
                return r.status, json.loads(raw) if r.headers.get_content_type().endswith(
                    "json"
                ) else raw.decode()
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read())

    def kill(self) -> None:
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)


def pulse_until(demo: Demo, stop: threading.Event, r: int, acked: list[str]) -> None:
    """Log pulses one after the other; ``acked`` gets those the app acknowledged."""
    i = 0
    while not stop.is_set():
        try:
            code, ev = demo.call("/api/pulse", {"label": f"r{r}-{i}"}, "POST")
        except OSError:
            return  # the process is gone: this pulse was in flight
        assert code == 201
        acked.append(ev["label"])
        i += 1


@pytest.mark.slow  # navapp demo subprocesses, killed and restarted
def test_sigkill_while_pulsing_loses_at_most_the_pulse_in_flight(tmp_path: Path) -> None:
    rng = random.Random(6)
    folder = tmp_path / "session"
    demo = Demo(folder)
    try:
        code, body = demo.call("/api/targets", {"label": "C4", "name": "right M1"}, "POST")
        assert code == 201
        tid = body["id"]
        assert demo.call(f"/api/targets/{tid}", {"name": "right M1 (hotspot)"}, "PATCH")[0] == 200
        code, body = demo.call("/api/targets", {"label": "Fz", "name": "gone"}, "POST")
        assert code == 201
        gone = body["id"]  # adding a target does not make it active (an explicit choice)
        assert demo.call(f"/api/targets/{gone}", None, "DELETE")[0] == 200
        csv_text = "name,point_mri_x_mm,point_mri_y_mm,point_mri_z_mm\nimported,-40,-20,55\n"
        code, body = demo.call("/api/targets/import", csv_text.encode(), "POST")
        assert code == 201 and len(body["imported"]) == 1
        assert demo.call("/api/active", {"id": tid}, "POST")[0] == 200
        before = demo.call("/api/status")[1]
        acked: list[str] = []
        for round_ in range(3):
            stop = threading.Event()
            worker = threading.Thread(target=pulse_until, args=(demo, stop, round_, acked))
            worker.start()
            # Killed after a chosen number of acknowledged pulses (not after a time, which a
            # loaded machine stretches): at least two in all, so one can be damaged below.
            kill_after = len(acked) + rng.randint(2, 6)
            while len(acked) < kill_after and worker.is_alive():
                time.sleep(0.005)
            demo.kill()
            stop.set()
            worker.join(15)
            demo = Demo(folder)
            labels = [p["label"] for p in demo.call("/api/pulses")[1]]
            assert labels[: len(acked)] == acked  # every acknowledged pulse, in order
            assert len(labels) - len(acked) <= 1  # plus at most the one in flight
            acked = labels  # the in-flight one, if it made it, is now part of the log
        after = demo.call("/api/status")[1]
        assert after["targets"] == before["targets"]
        assert after["targets"]["active"] == tid
        names = [t["name"] for t in after["targets"]["targets"]]
        assert "right M1 (hotspot)" in names and "imported" in names and "gone" not in names
        reg_b, reg_a = before["registration"], after["registration"]
        np.testing.assert_allclose(reg_a["T_head_mri"], reg_b["T_head_mri"])
        assert reg_a["source"] == reg_b["source"] and reg_a["fiducials_head"]
        assert (
            demo.call("/api/session/pulses.csv")[1].count("\n") == len(acked) + 1
        )  # header + rows
        demo.kill()

        # Damage one pulse record in the middle: reported, the rest recovered.
        path = folder / JOURNAL
        lines = path.read_text().splitlines(keepends=True)
        k = next(i for i, ln in enumerate(lines) if f'"label":"{acked[1]}"' in ln)
        lines[k] = lines[k].replace(f'"label":"{acked[1]}"', '"label":"tampered"')
        path.write_text("".join(lines))
        demo = Demo(folder)
        labels = [p["label"] for p in demo.call("/api/pulses")[1]]
        assert labels == acked[:1] + acked[2:]
        assert demo.said(f"{path}: line {k + 1}: checksum mismatch")
        st = demo.call("/api/status")[1]
        assert st["targets"] == before["targets"]
        assert any("checksum mismatch" in e for e in st["errors"])
    finally:
        if demo.proc.poll() is None:
            demo.kill()


# ---- the rig and the registration workflow in the session folder (the real NavApp) --------
class StillSource:
    """A source that never sends a frame: enough for NavApp to open and restore a session."""

    kind = "still"

    def __init__(self, rig) -> None:
        self.rig = rig

    async def frames(self):
        return
        yield

    def status(self) -> dict:
        return {}

    def close(self) -> None:
        pass


def test_session_folder_keeps_the_rig_and_warns_when_it_changes(tmp_path: Path) -> None:
    import dataclasses

    from navapp.anatomy import Anatomy
    from navapp.config import load_rig, rig_to_dict
    from navapp.server.service.app import NavApp
    from navapp.sim.scene import SimScene

    rig, anatomy, folder = SimScene("paper", 1).rig, Anatomy.load_template(), tmp_path / "session"
    cal = tmp_path / "tablet.yml"
    cal.write_text("%YAML:1.0\ncamera_matrix: 1\n")
    app = NavApp(StillSource(rig), anatomy, session_dir=folder, rig_files=[cal])
    app.session.close()
    assert json.loads((folder / "rig.json").read_text()) == rig_to_dict(rig)
    assert (folder / "calibrations" / "tablet.yml").read_bytes() == cal.read_bytes()
    assert not list(folder.glob("*.tmp")) and not list((folder / "calibrations").glob("*.tmp"))
    recs = [decode_record(ln) for ln in (folder / JOURNAL).read_text().splitlines()]
    (used,) = [r["data"] for r in recs if r["kind"] == "rig"]
    assert used["cameras"] == rig.camera_names and set(used["files"]) == {"tablet.yml"}

    app = NavApp(StillSource(rig), anatomy, session_dir=folder, rig_files=[cal])  # same rig
    app.session.close()
    assert not any("rig differs" in e for e in app.errors)
    lines = (folder / JOURNAL).read_text().splitlines()
    assert sum(decode_record(ln)["kind"] == "rig" for ln in lines) == 1

    moved = dataclasses.replace(rig, extra={**rig.extra, "note": "cam0 moved"})
    app = NavApp(StillSource(moved), anatomy, session_dir=folder, rig_files=[cal])
    app.session.close()
    (warning,) = [e for e in app.errors if "rig differs" in e]
    assert str(folder) in warning and "\n" not in warning and "continuing" in warning
    assert warning in app.session.state.problems  # printed to stderr at start (launch)
    assert load_rig(folder / "rig.json").extra["note"] == "cam0 moved"
    assert len(list(folder.glob("rig.*.json"))) == 1  # the session's former rig, kept


def test_digitized_points_survive_a_restart_before_acceptance(tmp_path: Path) -> None:
    from navapp.server.launch import demo_app
    from navapp.server.service.loop_thread import AppThread, wait_until

    folder = tmp_path / "session"

    async def main():
        app = demo_app(image_scale=1 / 4, loop_s=1.0, session_dir=folder)
        await app.start()
        return app

    th = AppThread(main)
    app = th.start(timeout_s=60)
    try:
        assert wait_until(lambda: app.state is not None and app.state.T_head_coil is not None, 30)
        fids = {k: th.call(app.digitize_fiducial, k) for k in app.anatomy.fiducials_mri}
        scalp = [th.call(app.collect_scalp_point) for _ in range(3)]
    finally:
        th.call(app.stop)
        th.stop()
    # A new process on the folder (as after a crash: each point was fsync'd when digitized).
    again = demo_app(image_scale=1 / 4, loop_s=1.0, session_dir=folder)
    try:
        r = again.registration
        assert set(r.fiducials_head) == set(fids)
        for k, p in fids.items():
            np.testing.assert_array_equal(r.fiducials_head[k], p)
        np.testing.assert_array_equal(np.array(r.scalp_points_head), np.array(scalp))
        assert r.to_json()["scalp_points"] == 3
        assert not again.session.state.problems
        # Clearing starts the digitization again; the accepted registration stays.
        T_before = again.navigator.T_head_mri.copy()
        again.clear_points()
        assert not r.fiducials_head and not r.scalp_points_head and r.candidate is None
        np.testing.assert_array_equal(again.navigator.T_head_mri, T_before)
    finally:
        again.source.close()
        again.session.close()
    third = demo_app(image_scale=1 / 4, loop_s=1.0, session_dir=folder)
    try:  # ...and the clearing was journalled
        assert not third.registration.fiducials_head
        assert not third.registration.scalp_points_head
        np.testing.assert_array_equal(third.navigator.T_head_mri, T_before)
    finally:
        third.source.close()
        third.session.close()
