"""Issue 11, the targets half: per-target on-target limits, pending targets confirmed by
the operator, undo, and the journal that replays all of it after a restart. No server
here: the journal, the thresholds and the navigator's monitor on real guidance errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_session import target  # one test target for the journal tests

from navapp.anatomy import Anatomy
from navapp.config import rig_from_dict
from navapp.pipeline import NavigationPipeline
from navapp.session import JOURNAL, PendingTarget, Session, encode_record, open_session
from navapp.targeting import (
    OnTargetThresholds,
    Target,
    ThresholdsError,
    coil_pose_for_target,
    default_target_name,
    guidance_errors,
    stimulation_point,
    target_from_label,
)


@pytest.fixture(scope="module")
def anatomy() -> Anatomy:
    return Anatomy.load_template()


def same_targets(a: dict[str, Target], b: dict[str, Target]) -> None:
    assert list(a) == list(b)
    for k in a:
        assert a[k].to_json() == b[k].to_json()


# ---- thresholds ------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("patch", "message"),
    [
        ({"tilt_deg": [6, 5]}, "thresholds.tilt_deg: enter 6 must not exceed leave 5"),
        ({"distance_mm": [-1, 3]}, "thresholds.distance_mm: enter -1 must be >= 0"),
        ({"distance_mm": [2, 80]}, "thresholds.distance_mm: leave 80 is above the 30 mm"),
        ({"handle_deg": "wide"}, "thresholds.handle_deg: expected two finite numbers"),
        ({"handle_deg": [1, True]}, "thresholds.handle_deg: expected two finite numbers"),
        ({"gap_on_mm": [3, 1]}, "thresholds.gap_on_mm: low 3 must not exceed high 1"),
        ({"gap_on_mm": [-5, 4]}, "thresholds.gap_on_mm: [-5, 4] must lie inside gap_off_mm"),
        ({"gap_off_mm": [-40, 6]}, "thresholds.gap_off_mm: [-40, 6] reaches beyond +-30 mm"),
        ({"dwell_on_s": -0.5}, "thresholds.dwell_on_s: expected seconds from 0 to 10"),
        ({"dwell_off_s": "1"}, "thresholds.dwell_off_s: expected seconds"),
        ({"twist_deg": [1, 2]}, "thresholds.twist_deg: unknown field"),
        ([1, 2], "thresholds: expected an object"),
    ],
)
def test_bad_thresholds_are_one_line_naming_the_field(patch, message: str) -> None:
    with pytest.raises(ThresholdsError) as e:
        OnTargetThresholds.from_json(patch)
    assert str(e.value).startswith(message) and "\n" not in str(e.value)


def test_a_partial_update_keeps_the_other_fields_and_round_trips() -> None:
    base = OnTargetThresholds(gap_on_mm=(-4.0, 4.0), gap_off_mm=(-6.0, 6.0))
    th = OnTargetThresholds.from_json({"tilt_deg": [4, 7], "dwell_on_s": 1}, base)
    assert th.tilt_deg == (4.0, 7.0) and th.dwell_on_s == 1.0
    assert th.gap_on_mm == (-4.0, 4.0) and th.distance_mm == (2.0, 3.0)
    assert OnTargetThresholds.from_json(json.loads(json.dumps(th.to_json()))) == th
    t = target("M1").with_thresholds(th)
    assert Target.from_json(t.to_json()).thresholds == th
    old = target("M1").to_json()
    del old["thresholds"]  # a target journalled before per-target limits existed
    assert Target.from_json(old).thresholds is None


def test_a_wider_limit_of_the_active_target_turns_a_coil_on(anatomy: Anatomy, rig_dict) -> None:
    """The coil 5 mm off the scalp over C3: off with the default gap band (up to 4 mm),
    on with a target of its own band (up to 7 mm); the monitor follows the active one."""
    nav = NavigationPipeline(rig_from_dict(rig_dict), anatomy)
    c3 = target_from_label(anatomy, "C3")
    wide = c3.with_thresholds(
        OnTargetThresholds.from_json({"gap_on_mm": [-2, 7], "gap_off_mm": [-4, 9]})
    )
    pose = coil_pose_for_target(c3, gap_m=0.005)
    stim = stimulation_point(anatomy, pose)
    errors = guidance_errors(c3, pose, stim)
    assert errors is not None and 4.0 < errors.gap_mm < 6.0 and errors.distance_mm < 1.0

    def held(t: Target, tid: str, t0: float) -> bool:
        on = False
        for k in range(40):  # 30 Hz for 1.3 s
            nav.follow(t, tid)
            on = nav.monitor.update(errors, t0 + k / 30)
        return on

    assert not held(c3, "t1", 0.0)
    assert nav.monitor.thresholds == OnTargetThresholds()
    assert held(wide, "t2", 10.0)
    assert nav.monitor.thresholds is wide.thresholds
    nav.follow(c3, "t2")  # the same target with its limits reset: the defaults from now
    assert nav.monitor.thresholds == OnTargetThresholds()


# ---- pending targets, undo, replay -------------------------------------------------------
def test_pending_targets_confirm_and_cancel_replay(tmp_path: Path) -> None:
    s = Session(tmp_path)
    s.target_added("t1", target("M1"), "t1")
    s.target_pending(PendingTarget(target(default_target_name(2, "C3")), "C3"))
    assert s.state.pending is not None and list(s.state.targets) == ["t1"]
    s.target_pending(PendingTarget(target("moved", 0.035), "C1"))  # a new click replaces it
    s.target_confirmed("t2", s.state.pending.target.renamed("left M1"), "t1")
    assert s.state.pending is None and s.state.active_id == "t1"
    s.target_pending(PendingTarget(target("again", 0.04), "CP3"))
    s.pending_cancelled()
    s.target_pending(PendingTarget(target("left open", 0.045), "FC3"))
    s.close()
    st = Session(tmp_path).state
    assert st.problems == []
    assert [t.name for t in st.targets.values()] == ["M1", "left M1"]
    assert st.active_id == "t1" and st.next_id == 3
    assert st.pending is not None and st.pending.near == "FC3"
    assert st.pending.target.name == "left open"


def test_undo_of_delete_rename_and_thresholds_replays_the_same(tmp_path: Path) -> None:
    s = Session(tmp_path)
    for i, name in enumerate(("a", "b", "c"), 1):
        s.target_added(f"t{i}", target(name, 0.01 * i), None)
    s.target_activated("t2")
    wide = OnTargetThresholds.from_json({"distance_mm": [4, 6]})
    s.target_thresholds("t1", wide)
    s.target_renamed("t3", "c renamed")
    s.target_deleted("t2", None)  # the active one: none is active after
    assert list(s.state.targets) == ["t1", "t3"] and s.state.active_id is None
    assert s.undo("t2").kind == "target_deleted"  # back in its place, active again
    assert list(s.state.targets) == ["t1", "t2", "t3"] and s.state.active_id == "t2"
    assert s.undo(None).kind == "target_renamed"
    assert s.state.targets["t3"].name == "c"
    assert s.undo(None).kind == "target_thresholds"
    assert s.state.targets["t1"].thresholds is None
    assert s.state.undo_stack == []
    s.target_thresholds("t3", wide)
    s.close()
    again = Session(tmp_path)
    assert again.state.problems == []
    same_targets(again.state.targets, s.state.targets)
    assert again.state.active_id == "t2"
    assert [u.kind for u in again.state.undo_stack] == ["target_thresholds"]
    assert again.undo("t2").tid == "t3"  # the stack survives the restart
    assert again.state.targets["t3"].thresholds is None
    with pytest.raises(ValueError, match="nothing to undo"):
        again.undo(None)
    again.close()
    kinds = [json.loads(ln)["kind"] for ln in (tmp_path / JOURNAL).read_text().splitlines()]
    assert kinds.count("undo") == 4


def test_a_journal_from_before_issue_11_replays_as_before(tmp_path: Path) -> None:
    old = target("M1").to_json()
    del old["thresholds"]
    lines = [
        encode_record(0, "session", {"format": "navapp-session/1"}, 1.0),
        encode_record(1, "target_added", {"id": "t1", "target": old, "active": "t1"}, 2.0),
        encode_record(2, "target_renamed", {"id": "t1", "name": "hotspot"}, 3.0),
    ]
    (tmp_path / JOURNAL).write_text("".join(lines))
    st = open_session(tmp_path)
    assert [p for p in st.problems if "line" in p] == []
    assert st.targets["t1"].name == "hotspot" and st.targets["t1"].thresholds is None
    assert st.pending is None and [u.kind for u in st.undo_stack] == ["target_renamed"]


def test_default_names_are_not_electrode_names(anatomy: Anatomy) -> None:
    t = target_from_label(anatomy, "C3")
    near = anatomy.nearest_eeg_label(t.entry_mri)
    assert near in {"C3", "C5", "C1", "FC3", "CP3"}
    name = default_target_name(4, near)
    assert name == f"target 4 (near {near})"
    labels = {k.lower() for k in anatomy.eeg_mri} | {"t3", "t4", "t5", "t6"}
    assert name.lower() not in labels and name.split()[0] not in labels


def test_own_limits_travel_through_the_csv_export_and_import() -> None:
    from navapp.session import read_targets_csv, targets_csv, targets_json

    wide = OnTargetThresholds.from_json({"distance_mm": [4, 6], "dwell_on_s": 1.5})
    targets = {"t1": target("own").with_thresholds(wide), "t2": target("defaults", 0.05)}
    text = targets_csv(targets, "t1")
    back = read_targets_csv(text)
    assert [t.thresholds for t in back] == [wide, None]
    rows = targets_json(targets, "t1")["targets"]
    assert rows[0]["th_distance_enter_mm"] == 4.0 and rows[1]["th_distance_enter_mm"] is None
    bad = text.replace(",4.0,6.0,", ",7.0,6.0,", 1)
    with pytest.raises(ValueError, match=r"line 2: thresholds\.distance_mm: enter 7 must not"):
        read_targets_csv(bad)
