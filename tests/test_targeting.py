"""Targets (labels, cortex points, coordinates), guidance errors, on-target state,
uncertainty propagation and stimulation events."""

from __future__ import annotations

import json

import numpy as np
import pytest

from navapp.anatomy import Anatomy, AnatomyError
from navapp.geometry import make_T, so3_exp, transform_points
from navapp.targeting import (
    MNI305_TO_MNI152_MM,
    GuidanceErrors,
    OnTargetMonitor,
    OnTargetThresholds,
    StimulationEvent,
    Target,
    coil_pose_for_target,
    guidance_errors,
    stimulation_event,
    stimulation_jacobian,
    stimulation_point,
    stimulation_uncertainty,
    target_from_coordinates,
    target_from_cortex_point,
    target_from_label,
)

TEN_TWENTY = [
    "Fp1",
    "Fp2",
    "F7",
    "F3",
    "Fz",
    "F4",
    "F8",
    "T7",
    "C3",
    "Cz",
    "C4",
    "T8",
    "P7",
    "P3",
    "Pz",
    "P4",
    "P8",
    "O1",
    "O2",
]


@pytest.fixture(scope="module")
def template() -> Anatomy:
    return Anatomy.load_template()


def _nearest_label(template: Anatomy, p: np.ndarray) -> str:
    return min(TEN_TWENTY, key=lambda k: np.linalg.norm(template.eeg_position_mri(k) - p))


@pytest.mark.parametrize("label", ["F3", "C3"])
def test_label_targets_land_under_their_electrode(template: Anatomy, label: str) -> None:
    t = target_from_label(template, label)
    assert t.name == label and t.source == f"eeg:{label}"
    assert template.cortex_index.nearest(t.point_mri[None]).distance[0] < 1e-9  # on cortex
    assert template.cortex_index.nearest(t.point_mri[None]).face[0] < len(
        template.surfaces["lh"].faces
    )  # left hemisphere
    # Under its own electrode: no other 10-20 position is closer, and within 3 cm of it.
    assert _nearest_label(template, t.point_mri) == label
    assert np.linalg.norm(t.point_mri - template.eeg_position_mri(label)) < 0.03
    assert np.linalg.norm(t.entry_mri - template.eeg_position_mri(label)) < 0.015
    assert 0.010 < np.linalg.norm(t.point_mri - t.entry_mri) < 0.03  # scalp-to-cortex
    # Unit, orthogonal directions; the handle points back and out (left: -x).
    assert abs(t.axis_mri @ t.handle_mri) < 1e-9
    assert t.handle_mri[1] < -0.3 and t.handle_mri[0] < -0.3


def test_left_frontal_and_central(template: Anatomy) -> None:
    f3, c3 = target_from_label(template, "F3"), target_from_label(template, "C3")
    fz, cz = template.eeg_position_mri("Fz"), template.eeg_position_mri("Cz")
    assert f3.point_mri[0] < -0.02 and c3.point_mri[0] < -0.03
    assert f3.point_mri[1] > c3.point_mri[1] + 0.04  # frontal lies in front of central
    assert f3.point_mri[1] > cz[1] and abs(c3.point_mri[1] - cz[1]) < 0.015
    assert f3.point_mri[1] < fz[1] + 0.01


@pytest.mark.parametrize("label", ["F3", "C3", "C4", "Cz", "FC3", "P4", "Fp1", "O2"])
def test_coil_over_target_stimulates_it(template: Anatomy, label: str) -> None:
    t = target_from_label(template, label)
    T = coil_pose_for_target(t)
    stim = stimulation_point(template, T)
    assert stim.hit and np.linalg.norm(stim.point_head - t.point_mri) < 1e-3
    e = guidance_errors(t, T, stim)
    assert e.distance_mm < 1.0 and e.tilt_deg < 1e-6 and abs(e.handle_deg) < 1e-6
    assert abs(e.gap_mm) < 0.05 and e.coil_offset_mm < 1e-6
    lifted = stimulation_point(template, coil_pose_for_target(t, gap_m=0.004))
    assert lifted.coil_to_scalp_m == pytest.approx(0.004, abs=5e-5)


@pytest.mark.parametrize("scale", [1.0, 1.07])
def test_targets_follow_the_registration(template: Anatomy, scale: float) -> None:
    T_head_mri = make_T(so3_exp([0.4, -0.2, 2.0]) * scale, [0.3, 0.1, -0.2])
    t = target_from_label(template, "F3")
    T = coil_pose_for_target(t, T_head_mri)
    stim = stimulation_point(template, T, T_head_mri)
    th = t.in_head(T_head_mri)
    assert np.allclose(th.point_head, transform_points(T_head_mri, t.point_mri))
    assert stim.hit and np.linalg.norm(stim.point_head - th.point_head) < 1e-3
    assert guidance_errors(t, T, stim, T_head_mri).distance_mm < 1.0


def test_handle_default_is_45_degrees_to_the_midline(template: Anatomy) -> None:
    for label, side in [("C3", -1.0), ("C4", 1.0)]:
        t = target_from_label(template, label)
        h = t.handle_mri
        horizontal = np.degrees(np.arctan2(abs(h[0]), -h[1]))
        assert np.sign(h[0]) == side and 30.0 < horizontal < 60.0
    straight = target_from_label(template, "C3", handle_angle_deg=0.0).handle_mri
    assert abs(straight[0]) < 0.35 and straight[1] < -0.9
    mid = target_from_cortex_point(template, [0.002, -0.01, 0.08])
    assert abs(mid.handle_mri[0]) < 0.2  # on the midline: straight back


def test_targets_from_cortex_point_and_coordinates(template: Anatomy) -> None:
    near_motor = np.array([-0.037, -0.021, 0.058])
    t = target_from_cortex_point(template, near_motor, "M1")
    assert np.linalg.norm(t.point_mri - near_motor) < 0.01 and t.source == "cortex"
    stim = stimulation_point(template, coil_pose_for_target(t))
    assert np.linalg.norm(stim.point_head - t.point_mri) < 1e-3
    # MNI152 (mm) goes through FreeSurfer's MNI305 matrix; MNI305 is the template frame.
    dlpfc152 = np.array([-38.0, 44.0, 26.0])
    a = target_from_coordinates(template, dlpfc152, "mni152", units="mm")
    p305 = transform_points(np.linalg.inv(MNI305_TO_MNI152_MM), dlpfc152) * 1e-3
    b = target_from_coordinates(template, p305, "mni305")
    assert np.allclose(a.point_mri, b.point_mri) and a.point_mri[0] < 0 < a.point_mri[1]
    assert 1e-3 < np.linalg.norm(p305 - dlpfc152 * 1e-3) < 5e-3
    unprojected = target_from_coordinates(template, p305, "mri", project=False)
    assert np.allclose(unprojected.point_mri, p305)
    T_head_mri = make_T(so3_exp([0.0, 0.0, 0.5]), [0.01, 0.02, 0.03])
    head = target_from_coordinates(
        template, transform_points(T_head_mri, p305), "head", T_head_mri=T_head_mri
    )
    assert np.allclose(head.point_mri, b.point_mri, atol=1e-9)
    with pytest.raises(ValueError, match="T_head_mri"):
        target_from_coordinates(template, p305, "head")


def test_mni_needs_the_template(template: Anatomy) -> None:
    subject = Anatomy(template.surfaces, template.scalp.copy(), name="sub-01")
    with pytest.raises(AnatomyError, match="sub-01: MNI coordinates need the template"):
        target_from_coordinates(subject, [0.0, 0.0, 0.0], "mni152")


def test_guidance_errors_measure_each_deviation(template: Anatomy) -> None:
    t = target_from_label(template, "C3")
    T = coil_pose_for_target(t)

    def errors(T_: np.ndarray) -> GuidanceErrors:
        return guidance_errors(t, T_, stimulation_point(template, T_))

    rotated = T @ make_T(so3_exp([0.0, 0.0, np.radians(10.0)]), np.zeros(3))
    e = errors(rotated)
    assert e.handle_deg == pytest.approx(10.0, abs=1e-6) and e.tilt_deg < 1e-6
    assert e.distance_mm < 1e-3
    e = errors(T @ make_T(so3_exp([-0.0, 0.0, np.radians(-20.0)]), np.zeros(3)))
    assert e.handle_deg == pytest.approx(-20.0, abs=1e-6)
    e = errors(T @ make_T(so3_exp([np.radians(5.0), 0.0, 0.0]), np.zeros(3)))
    assert e.tilt_deg == pytest.approx(5.0, abs=1e-6) and e.coil_offset_mm < 1e-6
    assert 0.5 < e.distance_mm < 5.0  # 5 deg at about 2 cm depth moves the point ~2 mm
    e = errors(T @ make_T(np.eye(3), [0.0, 0.0, -0.003]))
    assert e.gap_mm == pytest.approx(3.0, abs=0.05) and e.coil_offset_mm < 1e-6
    e = errors(T @ make_T(np.eye(3), [0.004, 0.0, 0.0]))
    assert e.coil_offset_mm == pytest.approx(4.0, abs=1e-6) and 2.0 < e.distance_mm < 8.0
    assert guidance_errors(t, None, None) is None


def _errors(
    distance: float, tilt: float = 0.0, handle: float = 0.0, gap: float = 0.0, hit: bool = True
) -> GuidanceErrors:
    return GuidanceErrors(distance, tilt, handle, gap, 0.0, hit)


def test_on_target_needs_dwell_and_has_hysteresis() -> None:
    m = OnTargetMonitor()  # on < 2 mm, off > 3 mm; 0.5 s on, 0.1 s off
    t = 0.0
    for _ in range(12):  # 0.4 s inside: not yet
        assert not m.update(_errors(1.0), t)
        t += 1 / 30
    for _ in range(5):
        m.update(_errors(1.5), t)
        t += 1 / 30
    assert m.on  # past 0.5 s
    for _ in range(30):  # in the band between the limits: holds
        assert m.update(_errors(2.8, tilt=4.5, handle=7.0, gap=5.5), t)
        t += 1 / 30
    assert m.update(_errors(3.5), t) and m.update(_errors(3.5), t + 0.05)  # brief excursion
    assert m.update(_errors(2.5), t + 0.08)  # back in the band resets the off timer
    assert m.update(_errors(3.5), t + 0.10) and not m.update(_errors(3.5), t + 0.21)
    assert not m.update(_errors(2.5), t + 0.5)  # the band does not turn it on


def test_on_target_does_not_flicker_and_drops_when_untracked() -> None:
    m = OnTargetMonitor()
    for i in range(90):  # alternating in / out at 30 Hz for 3 s
        assert not m.update(_errors(1.0 if i % 2 else 4.0), i / 30)
    m = OnTargetMonitor(OnTargetThresholds(dwell_on_s=0.0, dwell_off_s=0.1))
    assert m.update(_errors(1.0), 0.0)
    assert m.update(None, 0.05) and not m.update(None, 0.16)
    assert not OnTargetMonitor(OnTargetThresholds(dwell_on_s=0)).update(
        _errors(1.0, hit=False), 0.0
    )  # nearest-point fallback is never on target
    for bad in [dict(distance_mm=(3.0, 2.0)), dict(gap_on_mm=(-5.0, 4.0)), dict(dwell_on_s=-1.0)]:
        with pytest.raises(ValueError, match="thresholds"):
            OnTargetThresholds(**bad)


def _exp(delta: np.ndarray) -> np.ndarray:
    return make_T(so3_exp(delta[:3]), delta[3:])


@pytest.mark.parametrize("perturbation", ["right", "left"])
def test_uncertainty_matches_monte_carlo(template: Anatomy, perturbation: str) -> None:
    t = target_from_label(template, "C3")
    T = coil_pose_for_target(t, gap_m=0.005)
    stim = stimulation_point(template, T)
    sd = np.array([np.radians(0.5)] * 3 + [0.5e-3] * 3)
    cov = np.diag(sd**2)
    unc = stimulation_uncertainty(stim, T, cov, perturbation)
    rng = np.random.default_rng(9)
    pts = []
    for delta in rng.multivariate_normal(np.zeros(6), cov, size=800):
        Tp = T @ _exp(delta) if perturbation == "right" else _exp(delta) @ T
        s = stimulation_point(template, Tp)
        if s.hit:
            pts.append(s.point_head)
    emp = np.cov(np.array(pts).T)
    assert np.sqrt(np.trace(emp)) * 1e3 == pytest.approx(
        np.sqrt(np.trace(unc.cov_head)) * 1e3, rel=0.15
    )
    w_emp = np.sqrt(np.linalg.eigvalsh(emp)[::-1]) * 1e3
    assert unc.sigma_mm == pytest.approx(w_emp[0], rel=0.2)
    assert unc.axes_mm[2] < 0.3 * unc.axes_mm[1]  # flat: the point stays on the cortex
    assert abs(unc.axes_head[:, 0] @ stim.normal_head) < 0.3
    assert np.allclose(unc.axes_head.T @ unc.axes_head, np.eye(3), atol=1e-9)


def test_uncertainty_conventions_and_edge_cases(template: Anatomy) -> None:
    t = target_from_label(template, "F3")
    T = coil_pose_for_target(t)
    stim = stimulation_point(template, T)
    J = stimulation_jacobian(stim, T, "right")
    # A pure translation along the coil axis does not move the point (it slides the ray).
    assert np.linalg.norm(J[:, 5]) < 1e-9
    # A tilt of the coil about its own x moves the point by depth * angle, more where the
    # cortex is inclined to the axis (up to depth / cos(incidence)).
    incidence = abs(stim.normal_head @ T[:3, 2])
    assert stim.coil_to_cortex_m <= np.linalg.norm(J[:, 0]) <= stim.coil_to_cortex_m / incidence
    assert stimulation_uncertainty(stim, T, None) is None
    assert stimulation_uncertainty(None, T, np.eye(6)) is None
    with pytest.raises(ValueError, match=r"\(6, 6\)"):
        stimulation_uncertainty(stim, T, np.eye(3))
    with pytest.raises(ValueError, match="perturbation"):
        stimulation_jacobian(stim, T, "middle")  # type: ignore[arg-type]
    away = T @ make_T(so3_exp([np.pi, 0.0, 0.0]), np.zeros(3))
    miss = stimulation_point(template, away)
    unc = stimulation_uncertainty(miss, away, np.diag([1e-6] * 3 + [1e-6] * 3))
    assert not miss.hit and unc.sigma_mm == pytest.approx(1.0, rel=0.01)  # slides with coil


def test_stimulation_event_json_round_trip(template: Anatomy) -> None:
    t = target_from_label(template, "F3")
    T_head_mri = make_T(so3_exp([0.0, 0.1, 0.0]), [0.0, 0.0, 0.01])
    T = coil_pose_for_target(t, T_head_mri, gap_m=0.002)
    cov = np.diag([1e-5] * 3 + [1e-7] * 3)
    ev = stimulation_event(12.5, template, T, T_head_mri, t, cov, on_target=True, label="pedal")
    assert ev.errors.distance_mm < 1.0 and ev.uncertainty.sigma_mm > 0 and ev.stim.hit
    text = json.dumps(ev.to_json())
    back = StimulationEvent.from_json(json.loads(text))
    assert back.to_json() == ev.to_json()
    assert np.allclose(back.stim.point_head, ev.stim.point_head)
    assert isinstance(back.target, Target) and back.target.name == "F3"
    with pytest.raises(AttributeError):
        ev.time_s = 0.0  # type: ignore[misc]
    lost = stimulation_event(13.0, template, None)
    assert lost.stim is None and lost.errors is None and lost.uncertainty is None
    assert StimulationEvent.from_json(json.loads(json.dumps(lost.to_json()))).stim is None


def test_a_pulse_says_what_fired_it_and_old_records_still_load(template: Anatomy) -> None:
    T = coil_pose_for_target(target_from_label(template, "C3"), None, gap_m=0.002)
    ev = stimulation_event(20.0, template, T, source="serial", trigger_time_s=19.995)
    d = json.loads(json.dumps(ev.to_json()))
    assert (d["source"], d["trigger_time_s"]) == ("serial", 19.995)
    back = StimulationEvent.from_json(d)
    assert (back.source, back.trigger_time_s) == ("serial", 19.995)
    # A journal written before pulses had a source: a key press, no device time.
    del d["source"], d["trigger_time_s"]
    old = StimulationEvent.from_json(d)
    assert (old.source, old.trigger_time_s) == ("manual", None)
    with pytest.raises(ValueError, match="source: expected one of manual, serial, lsl, sim"):
        stimulation_event(20.0, template, T, source="pedal")
