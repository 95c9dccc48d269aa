"""The state predicted to when a command acts (failsafe.core.prediction), checked against the SITL's own
rigid-body physics (sitl.model.physics, numba RK) and exact solutions; the arrival-lag tracker
(failsafe.core.linkdelay.ArrivalLag)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from failsafe.control.controllers.base import VehicleState
from failsafe.core.linkdelay import ArrivalLag
from failsafe.core.prediction import StatePredictor
from failsafe.model.airframe import load_airframe
from failsafe.model.rotation import quat_from_euler
from sitl.model.physics import Plant, State

from .conftest import FAILSAFE_DATA

ROOT = Path(__file__).resolve().parents[1]
PAPER = load_airframe(FAILSAFE_DATA / "airframes" / "paper.toml")
PAPER_X = load_airframe(FAILSAFE_DATA / "airframes" / "paper_x.toml")


def spinning_state():
    return VehicleState((1.0, -2.0, -5.0), (0.3, -0.2, 0.8), quat_from_euler(0.3, -0.2, 1.0), (2.0, -1.5, -12.0))


@pytest.mark.parametrize("airframe", [PAPER, PAPER_X], ids=["paper (no lag)", "paper_x (30/50 ms lag)"])
def test_prediction_matches_the_sitl_physics_over_the_commands_in_flight(airframe):
    """A tilted, spinning birotor (motors 2 and 4 off) under six different commands over 60 ms:
    the prediction agrees with the SITL's plant (physical gyroscopics, no ground, no wind)."""
    st = spinning_state()
    rng = np.random.default_rng(3)
    w_hover = airframe.hover_motor_speed_birotor_rad_s
    wmax = airframe.motor_speed_max_rad_s
    cmds = [(min(wmax, w_hover * (1 + 0.3 * rng.standard_normal())), 0.0, min(wmax, w_hover * (1 + 0.3 * rng.standard_normal())), 0.0)
            for _ in range(6)]  # fmt: skip
    w0 = (cmds[0][0], 0.0, cmds[0][2], 0.0)
    pred = StatePredictor(airframe, step_s=0.001)
    pred.record(-1.0, w0)  # long enough ago that the rotors are at it
    for k, c in enumerate(cmds):
        pred.record(0.01 * k, c)
    got = pred.predict(st, 0.0, 0.06)
    plant = Plant(airframe, State(np.array(st.pos_ned_m), np.array(st.vel_ned_m_s), np.array(st.quat_wxyz),
                                  np.array(st.omega_frd_rad_s), np.array(w0)), gyroscopics="physical", dt_s=0.001)  # fmt: skip
    for c in cmds:
        plant.advance(c, 10)
    truth = plant.state
    assert_allclose(got.pos_ned_m, truth.pos_ned_m, atol=1e-4)
    assert_allclose(got.vel_ned_m_s, truth.vel_ned_m_s, atol=2e-3)
    assert_allclose(got.omega_frd_rad_s, truth.omega_frd_rad_s, atol=0.1)  # of a 10 rad/s change: 1 %
    q, qt = np.array(got.quat_wxyz), np.array(truth.quat_wxyz)
    assert min(np.abs(q - qt).max(), np.abs(q + qt).max()) < 2e-3
    # and the prediction moved the state: the check is not of an unchanged one
    assert abs(truth.omega_frd_rad_s[0] - st.omega_frd_rad_s[0]) > 0.5


def test_free_fall_is_exact_and_no_history_or_no_horizon_is_the_measured_state():
    st = VehicleState((0.0, 0.0, -5.0), (1.0, 0.0, -2.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    pred = StatePredictor(PAPER)
    assert pred.predict(st, 0.0, 0.1) is st  # nothing known in flight
    pred.record(0.0, (0.0, 0.0, 0.0, 0.0))
    assert pred.predict(st, 0.0, 0.0) is st and pred.predict(st, 0.0, -0.01) is st
    got = pred.predict(st, 0.0, 0.1)
    g = PAPER.gravity_m_s2
    assert_allclose(got.vel_ned_m_s, (1.0, 0.0, -2.0 + g * 0.1), atol=1e-12)
    assert_allclose(got.pos_ned_m, (0.1, 0.0, -5.0 - 0.2 + 0.5 * g * 0.01), atol=1e-12)


def test_commands_are_kept_by_when_they_act_not_by_step():
    pred = StatePredictor(PAPER)
    a, b, c, d = ((float(k), 0.0, float(k), 0.0) for k in (100, 200, 300, 400))
    pred.record(0.00, a)
    pred.record(0.01, b)
    pred.record(0.03, c)  # a gap: b held for two periods
    pred.record(0.03, d)  # a burst: sent together, the vehicle applies only the last
    assert pred.command_at(-0.5) == a  # before the first: the first
    assert [pred.command_at(t)[0] for t in (0.005, 0.015, 0.025, 0.035)] == [100, 200, 200, 400]
    pred.record(0.02, c)  # one that acts before a command kept overtakes it from then on
    assert [pred.command_at(t)[0] for t in (0.015, 0.025, 0.035)] == [200, 300, 300]
    with pytest.raises(ValueError, match="effect_time_s = nan is not finite"):
        pred.record(math.nan, a)


def test_rotor_speeds_follow_the_lag_up_and_down():
    af = dataclasses.replace(PAPER, motor_time_constant_up_s=0.03, motor_time_constant_down_s=0.05)
    pred = StatePredictor(af)
    pred.record(-1.0, (0.0, 0.0, 400.0, 0.0))
    pred.record(0.0, (400.0, 0.0, 0.0, 0.0))
    w = pred.rotor_speeds_at(0.03)
    assert_allclose(w, (400.0 * (1 - math.exp(-1.0)), 0.0, 400.0 * math.exp(-0.6), 0.0), rtol=1e-12)


def test_yaw_spin_decays_with_the_body_friction():
    st = VehicleState((0.0, 0.0, -5.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 20.0))
    pred = StatePredictor(PAPER, step_s=0.001)
    pred.record(0.0, (0.0, 0.0, 0.0, 0.0))
    got = pred.predict(st, 0.0, 0.1)
    iz, foz = PAPER.inertia_diag_kg_m2[2], PAPER.body_friction_diag_n_m_s[2]
    assert_allclose(got.omega_frd_rad_s[2], 20.0 * math.exp(-foz * 0.1 / iz), rtol=2e-2)  # Euler rates: first order in the step


def test_step_out_of_range_is_refused():
    with pytest.raises(ValueError, match=r"step_s = 0 is out of range \(allowed: 0 < step_s <= 0.02 s\)"):
        StatePredictor(PAPER, step_s=0)


def test_arrival_lateness_is_measured_against_the_median_lag():
    lag = ArrivalLag(window=5)
    offset = 1000.0  # wall clock minus vehicle clock
    assert lag.lateness_s(offset + 0.03, 0.0) == 0.0  # the first sets the nominal
    for k in range(1, 5):
        assert lag.lateness_s(offset + 0.01 * k + 0.03, 0.01 * k) == pytest.approx(0.0)
    assert lag.lateness_s(offset + 0.05 + 0.05, 0.05) == pytest.approx(0.02)  # held up 20 ms
    assert lag.lateness_s(offset + 0.06 + 0.02, 0.06) == pytest.approx(-0.01)  # came early
    # a vehicle reboot (its clock restarts): a new window, not a 1000 s lateness
    assert lag.lateness_s(offset + 5.0, 0.01) == 0.0
    assert lag.median_s == pytest.approx(offset + 4.99)


def _machine():
    from failsafe.control.controllers import load_gains
    from failsafe.core.machine import FailsafeMachine
    from failsafe.core.settings import load_settings

    s = load_settings(FAILSAFE_DATA / "failsafe.toml")
    assert s.control.predict_state and not s.link.lockstep
    af = load_airframe(s.path(s.airframe))
    return FailsafeMachine(s, af, load_gains(s.control.controller, s.path(s.control.gains)))


def test_effect_times_lie_on_the_output_grid_and_the_vehicles_echo_corrects_them():
    """The command answering a sample acts at the vehicle's output tick nearest to sample time +
    loop delay + the sample's lateness; the vehicle's ACTUATOR_OUTPUT_STATUS echo of our commands
    says when they really acted, and the median error moves the next effect times."""
    from failsafe.core.telemetry import Sample

    m = _machine()
    grid = m.s.control.output_period_s
    m.loop_delay_s = 0.06
    st = spinning_state()
    for k in range(5):  # a nominal lag of 25 ms
        m.lateness_s = m.arrival.lateness_s(100.025 + 0.01 * k, 8.0 + 0.01 * k)
    assert m.lateness_s == pytest.approx(0.0)
    t_eff, raw = m._effect_times(Sample(8.04, 8_040_000, st))
    assert raw == pytest.approx(8.10) and t_eff == pytest.approx(8.10)
    m.lateness_s = m.arrival.lateness_s(100.0316, 8.0)  # 6.6 ms late: the next tick but one
    assert m._effect_times(Sample(8.0, 8_000_000, st))[0] == pytest.approx(8.07)
    assert abs(m._effect_times(Sample(8.0, 8_000_000, st))[0] / grid - round(8.07 / grid)) < 1e-9
    # our commands, and the vehicle's echo: each acted 10 ms earlier than assumed
    m.own_commands = True
    wmax = m.airframe.motor_speed_max_rad_s
    for k in range(9):
        t_b = 8.10 + 0.01 * k
        cmd = (wmax * (0.5 + 0.01 * k), 0.0, wmax * 0.7, 0.0)
        m.predictor.record(t_b, cmd)
        m._raw_effect[t_b] = t_b
        m.on_outputs(t_b - 0.01 - m.s.detection.model.command_delay_s, [c / wmax for c in cmd])
    assert m.effect_offset_s == pytest.approx(-0.01)
    m.lateness_s = 0.0
    assert m._effect_times(Sample(8.04, 8_040_000, st))[0] == pytest.approx(8.09)
    # an echo that matches none of our commands changes nothing
    m.on_outputs(8.3, [0.123, 0.0, 0.456, 0.0])
    assert m.effect_offset_s == pytest.approx(-0.01)


def test_the_vehicles_own_outputs_before_engagement_are_what_the_prediction_starts_from():
    m = _machine()
    wmax = m.airframe.motor_speed_max_rad_s
    m.on_outputs(5.0, [0.5, 0.6, 0.7, 0.8])
    m.on_outputs(5.01, [0.5, 0.6, 0.7, math.nan])  # not finite: ignored
    delay = m.s.detection.model.command_delay_s
    assert m.predictor.command_at(5.0 + delay) == pytest.approx((0.5 * wmax, 0.6 * wmax, 0.7 * wmax, 0.8 * wmax))
    m.predictor.set_failed([2])  # at engagement: the failed motor gives nothing, before and after
    assert m.predictor.command_at(5.0 + delay)[1] == 0.0


def test_a_telemetry_gap_is_flown_on_the_prediction_and_said_once():
    """control.predict_state: a gap is announced once (telemetry_stale, action 'state prediction'),
    predicted samples keep the loop stepping, and the next real sample resumes without a reset."""
    from failsafe.core.detection import Detection
    from failsafe.core.events import Event, TelemetryResumed, TelemetryStale
    from failsafe.core.machine import MAV_LANDED_STATE_IN_AIR
    from failsafe.core.telemetry import Sample

    m = _machine()
    m.on_sample(Sample(8.99, 8_990_000, spinning_state()), 99.99)
    m.on_landed_state(MAV_LANDED_STATE_IN_AIR)
    m.on_detection(Detection(2, "motor_off", "esc_failure_flags", 8.99), 99.99)
    acts = m.on_blind(0.12)
    assert [(type(a), a.action) for a in acts if isinstance(a, Event)] == [(TelemetryStale, "state prediction")]
    assert m.on_blind(0.5) == [] and m.blind
    st = spinning_state()
    m.on_sample(Sample(9.0, 9_000_000, st), 100.0, real=False)
    assert m.blind  # a predicted sample does not end the gap
    said = [a for a in m.on_sample(Sample(9.3, 9_300_000, st), 100.3) if isinstance(a, Event)]
    assert any(isinstance(a, TelemetryResumed) for a in said) and not m.blind
