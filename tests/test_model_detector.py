"""The model-based detector (failsafe/core/model_detector.py) on the physics' IMU (sitl/analysis/detector_study.py).

The full acceptance run (100 cases at 100 and 250 Hz, 600 s of healthy flight) is
bench/model_detector.py; these check a lean subset of the same cases."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from failsafe.core.detection import FailureDetector
from failsafe.core.messages import ActuatorOutputs, EscInfo
from failsafe.core.model_detector import FusedDetector, ModelDetector
from failsafe.core.settings import load_settings
from failsafe.model.airframe import load_airframe
from failsafe.model.specs import ConfigError
from sitl.analysis.detector_study import Flight, failure_case, healthy_flight
from sitl.model.config import load_sitl_config

from .conftest import FAILSAFE_DATA, SITL_DATA

ROOT = Path(__file__).resolve().parent.parent
SETTINGS = load_settings(FAILSAFE_DATA / "failsafe.toml")
MODEL = SETTINGS.detection.model
GAINS = load_sitl_config(SITL_DATA / "sitl.toml").autopilot
FRAMES = {n: load_airframe(FAILSAFE_DATA / "airframes" / f"{n}.toml") for n in ("paper", "paper_x")}
# the plant differs from the detector's model: heavier, more inertia, slower motors
MISMATCH = dict(mass_scale=1.08, inertia_scale=1.15, motor_time_constant_up_s=0.05, motor_time_constant_down_s=0.08)


@pytest.mark.parametrize("frame", ["paper", "paper_x"])
@pytest.mark.parametrize("kind", ["motor_off", "propeller_loss"])
def test_names_the_dead_motor_fast_at_100_hz(frame, kind):
    for motor in (1, 2, 3, 4):
        r = failure_case(
            FRAMES[frame],
            GAINS,
            MODEL,
            Flight(imu_hz=100.0, wind_ned_m_s=(4.0, 0.0, 0.0), gust_sd_m_s=1.0, **MISMATCH),
            seed=motor,
            motor=motor,
            kind=kind,
            vel_ned_m_s=(3.0, 0.0, 0.0),
        )
        assert r["false_alarms"] == 0
        assert r["detected"] and r["right"], (motor, r)
        assert 0.0 < r["latency_s"] <= 0.08, (motor, r["latency_s"])


def test_faster_at_250_hz():
    lat = []
    for motor in (1, 2, 3, 4):
        r = failure_case(FRAMES["paper_x"], GAINS, MODEL, Flight(imu_hz=250.0), seed=10 + motor, motor=motor, kind="motor_off")
        assert r["right"], r
        lat.append(r["latency_s"])
    assert sorted(lat)[1] <= 0.035, lat  # the coasting motor: its thrust fades with its spin-down lag


def test_no_false_alarm_in_aggressive_healthy_flight():
    fl = Flight(imu_hz=100.0, wind_ned_m_s=(5.0, 0.0, 0.0), gust_sd_m_s=1.5, **MISMATCH)
    r = healthy_flight(FRAMES["paper_x"], GAINS, MODEL, fl, seed=3, duration_s=60.0)
    assert r["full_speed_legs"] >= 5, r
    assert r["false_alarms"] == 0, r
    assert r["max_cusum_s"] < 0.5 * MODEL.cusum_threshold_s, r
    assert r["degraded"] == [], r  # nor a weak-motor warning on the heavier, slower plant


@pytest.mark.parametrize("imu_hz", [100.0, 250.0])
@pytest.mark.parametrize("motor, loss", [(1, 0.15), (2, 0.2)])
def test_a_weak_propeller_is_reported_and_not_engaged(imu_hz, motor, loss):
    """Degraded is not failed: a propeller 15-20 % short of its thrust is flown by the autopilot as a quad; the
    detector's residual baseline shows that motor's signature, reported within 3 s with the loss estimated to 0.02
    (measured 0.149-0.204), and nothing is detected.  A plant heavier or lighter than the model, with more or less
    inertia, warns of nothing."""
    from sitl.analysis.detector_study import Harness

    h = Harness(FRAMES["paper_x"], GAINS, MODEL, Flight(imu_hz=imu_hz, wind_ned_m_s=(5.0, 0.0, 0.0), gust_sd_m_s=1.5), seed=motor)
    h.degrade(motor, 1.0 - loss)
    for _ in range(int(round(4.0 / h.dt))):
        h.step((0.0, 0.0, -20.0), (0.0, 0.0, 0.0))
    assert h.detections == [], h.detections
    (d,) = h.degraded
    assert d.motor == motor and d.time_s <= 3.0 and abs(d.lost_thrust_fraction - loss) <= 0.02, d
    for mass, inertia in ((1.1, 1.2), (0.9, 0.8)):
        fl = Flight(imu_hz=imu_hz, wind_ned_m_s=(5.0, 0.0, 0.0), gust_sd_m_s=1.5, mass_scale=mass, inertia_scale=inertia)
        h = Harness(FRAMES["paper_x"], GAINS, MODEL, fl, seed=motor)
        for _ in range(int(round(4.0 / h.dt))):
            h.step((0.0, 0.0, -20.0), (0.0, 0.0, 0.0))
        assert h.degraded == [] and h.detections == [], (mass, inertia, h.degraded)


def test_bad_input_is_counted_not_raised():
    d = ModelDetector(MODEL, FRAMES["paper_x"])
    assert not d.on_outputs(0.0, (0.5, float("nan"), 0.5, 0.5))
    assert not d.on_outputs(0.0, (0.5, 2.0, 0.5, 0.5))
    assert d.on_outputs(0.0, (0.5, 0.5, 0.5, 0.5))
    assert d.on_imu(0.01, (math.inf, 0.0, 0.0), (0.0, 0.0, -9.8)) == []
    assert d.on_imu(0.01, (0.0, 0.0, 0.0), (0.0, 0.0, -9.8)) == []
    assert d.on_imu(0.005, (0.0, 0.0, 0.0), (0.0, 0.0, -9.8)) == []  # back in time
    assert d.rejected == 4


def _motor2_lost_imu(fused, af, wq, **kw) -> list:
    """70 ms of IMU at 100 Hz with motor 2's thrust gone (its lost thrust raises f_z and tilts the vehicle),
    the outputs held at hover; the detections the fused detector returns."""
    x2, y2, _ = af.motor(2).pos_frd_m
    t_lost = af.mass_kg * af.gravity_m_s2 / 4.0
    ix, iy, _ = af.inertia_diag_kg_m2
    alpha = (y2 * t_lost / ix, -x2 * t_lost / iy, 0.0)
    found = []
    for k in range(1, 8):
        found += fused.on_imu(0.01 * k, tuple(a * 0.01 * k for a in alpha), (0.0, 0.0, -af.gravity_m_s2 * 0.75), **kw)
        fused.on_outputs(ActuatorOutputs(0.01 * k, (wq,) * 4))
    return found


def test_fusion_first_source_wins_both_logged():
    af = FRAMES["paper_x"]
    fused = FusedDetector(FailureDetector(SETTINGS.detection, af.motor_speed_max_rad_s), ModelDetector(MODEL, af))
    wq = af.hover_motor_speed_quad_rad_s / af.motor_speed_max_rad_s
    fused.on_outputs(ActuatorOutputs(0.0, (wq,) * 4))
    first = fused.on_esc_info(EscInfo(0.01, 0, 0b1101, (0, 0, 0, 0)))  # motor 2 offline
    assert [(d.motor, d.source) for d in first] == [(2, "esc_offline")]
    later = _motor2_lost_imu(fused, af, wq)  # then the IMU shows it too
    assert later == []  # already acted on
    assert [(d.motor, d.source) for d in fused.log] == [(2, "esc_offline"), (2, "model")]


def test_unknown_model_key_is_rejected(tmp_path):
    text = (FAILSAFE_DATA / "failsafe.toml").read_text().replace("[detection.model]\n", "[detection.model]\nthreshold = 1\n")
    p = tmp_path / "failsafe.toml"
    p.write_text(text.replace('"airframes/', '"failsafe:airframes/').replace('"controllers/', '"failsafe:controllers/'))
    with pytest.raises(ConfigError, match="threshold"):
        load_settings(p)


@pytest.mark.slow
def test_loopback_hover_failure_lands_on_the_model_detector_alone(tmp_path):
    """The real sitl and failsafe processes; the SITL's PWM ESCs ([esc] telemetry = "none") send
    no ESC_INFO/ESC_STATUS and the autopilot knows of no failure.  Only the model detector can act."""
    import json

    from sitl.harness.loopback import run_loopback
    from sitl.harness.scenario import load_scenario

    sc = load_scenario(SITL_DATA / "scenarios" / "hover_failure.toml")
    lb = dataclasses.replace(
        sc.loopback,
        sitl={"esc": {"telemetry": "none"}},
    )
    r = run_loopback(dataclasses.replace(sc, loopback=lb), tmp_path, progress=lambda *a: None)[0]
    events = [json.loads(x) for x in (tmp_path / "failsafe.jsonl").read_text().splitlines() if x.startswith("{")]
    det = next(e for e in events if e["event"] == "detected")
    assert det["source"] == "model" and det["motor"] == sc.failed_motor, det
    assert r["outcome"] == "landed", r
    assert r["detection_latency_ms"] <= 80.0, r["detection_latency_ms"]


@pytest.mark.parametrize("judge", [True, False])
def test_near_the_ground_the_model_evidence_is_dropped_so_a_lift_off_is_not_a_lost_motor(judge):
    """The same lost-thrust IMU stream as above: judged, it names motor 2; with ``judge=False`` (the daemon below
    detection.model.min_height_m, where the gear's ground reaction is not in the model) nothing is reported and
    the baseline and CUSUMs stay empty, so the evidence does not carry over to the lift-off."""
    af = FRAMES["paper_x"]
    model = ModelDetector(MODEL, af)
    fused = FusedDetector(FailureDetector(SETTINGS.detection, af.motor_speed_max_rad_s), model)
    wq = af.hover_motor_speed_quad_rad_s / af.motor_speed_max_rad_s
    fused.on_outputs(ActuatorOutputs(0.0, (wq,) * 4))
    found = _motor2_lost_imu(fused, af, wq, judge=judge)
    if judge:
        assert [d.motor for d in found] == [2]
    else:
        assert found == [] and model.cusum == [0.0] * 4 and model.baseline == [0.0] * 4


def test_the_fused_detector_hands_on_the_weak_motor_report_once_and_its_gcs_text_is_a_warning():
    from failsafe.core import events as ev
    from failsafe.core.model_detector import Degradation

    fused = FusedDetector(
        FailureDetector(SETTINGS.detection, FRAMES["paper_x"].motor_speed_max_rad_s), ModelDetector(MODEL, FRAMES["paper_x"])
    )
    fused.model.degraded.append(Degradation(3, 12.5, 0.2, 0.98))
    (d,) = fused.take_degraded()
    assert fused.take_degraded() == []
    e = ev.MotorDegraded(d.motor, d.lost_thrust_fraction, d.explained, d.time_s)
    assert e.gcs_text() == (ev.SEVERITY_WARNING, "Failsafe: motor 3 weak, 20 % thrust short")
    assert FusedDetector(FailureDetector(SETTINGS.detection, FRAMES["paper_x"].motor_speed_max_rad_s), None).take_degraded() == []


@pytest.mark.parametrize("judge", [True, False])
def test_the_peak_cusum_is_the_highest_judged_and_taking_it_starts_again(judge):
    """The flight's margin the daemon logs (``detector_peak``): the highest CUSUM of the judged samples, its motor
    and the judged seconds; nothing of the samples below detection.model.min_height_m (``judge`` False)."""
    af = FRAMES["paper_x"]
    model = ModelDetector(MODEL, af)
    fused = FusedDetector(FailureDetector(SETTINGS.detection, af.motor_speed_max_rad_s), model)
    wq = af.hover_motor_speed_quad_rad_s / af.motor_speed_max_rad_s
    fused.on_outputs(ActuatorOutputs(0.0, (wq,) * 4))
    seen, lost = [], []
    orig = model.on_imu

    def spy(*a):
        out = orig(*a)
        if model.state.judged:
            seen.append((max(model.state.cusum_s), model.state.time_s))
            lost.append(max(model.state.lost_fraction))
        return out

    model.on_imu = spy
    _motor2_lost_imu(fused, af, wq, judge=judge)
    p = fused.take_peak()
    if judge:
        assert p.motor == 2 and (p.cusum_s, p.time_s) == max(seen) and p.cusum_s > MODEL.cusum_threshold_s
        assert p.judged_s == pytest.approx(0.01 * (len(seen) - 1))  # the intervals between the judged samples
        assert p.lost_fraction == max(lost) > MODEL.cusum_drift  # motor 2's whole thrust, sample by sample
    else:
        assert (p.cusum_s, p.motor, p.judged_s) == (0.0, 0, 0.0)
    assert fused.take_peak() == type(p)()
