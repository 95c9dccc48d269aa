"""The daemon's pure core: state assembly, detection, landing plans and the state machine."""

import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from failsafe.control.controllers import load_gains
from failsafe.control.controllers.base import VehicleState
from failsafe.control.planner import PlanError
from failsafe.core import events as ev
from failsafe.core.detection import FailureDetector
from failsafe.core.landing import plan_landing
from failsafe.core.machine import Disarm, FailsafeMachine, Override, Phase, Release, RequestControl
from failsafe.core.messages import ActuatorOutputs, Attitude, EscInfo, EscStatus, Position
from failsafe.core.settings import load_settings
from failsafe.core.telemetry import Sample, StateAssembler
from failsafe.model.airframe import load_airframe

from .conftest import FAILSAFE_DATA

SETTINGS = load_settings(FAILSAFE_DATA / "failsafe.toml")
AIRFRAME = load_airframe(FAILSAFE_DATA / "airframes" / "paper_x.toml")
GAINS = load_gains("reduced_attitude", FAILSAFE_DATA / "controllers" / "reduced_attitude.toml")
LEVEL = (1.0, 0.0, 0.0, 0.0)


def assembler():
    t = SETTINGS.telemetry
    return StateAssembler(t.max_sample_skew_s, t.max_position_m, t.max_speed_m_s, t.max_rate_rad_s)


# ---- state assembly -----------------------------------------------------------------------


def test_assembler_pairs_and_emits_once():
    a = assembler()
    assert a.add_attitude(Attitude(1.0, LEVEL, (0.0, 0.0, 0.1)), 0.0)
    assert a.take() is None  # no position yet
    assert a.add_position(Position(1.0, (1.0, 2.0, -5.0), (0.0, 0.0, 0.0)), 0.0)
    s = a.take()
    assert s.time_s == 1.0 and s.time_usec == 1_000_000 and s.state.pos_ned_m == (1.0, 2.0, -5.0)
    assert a.take() is None


@pytest.mark.parametrize(
    "att, reason",
    [
        (Attitude(2.0, (math.nan, 0, 0, 0), (0, 0, 0)), "attitude_non_finite"),
        (Attitude(2.0, LEVEL, (0, math.inf, 0)), "attitude_non_finite"),
        (Attitude(2.0, (3.0, 0, 0, 0), (0, 0, 0)), "attitude_out_of_range"),
        (Attitude(2.0, LEVEL, (0, 0, 500.0)), "attitude_out_of_range"),
        (Attitude(1.0, LEVEL, (0, 0, 0)), "attitude_duplicate"),
        (Attitude(0.5, LEVEL, (0, 0, 0)), "attitude_out_of_order"),
    ],
)
def test_assembler_drops_and_counts_bad_attitude(att, reason):
    a = assembler()
    a.add_attitude(Attitude(1.0, LEVEL, (0, 0, 0)), 0.0)
    assert not a.add_attitude(att, 0.0)
    assert a.dropped[reason] == 1
    assert a.attitude.time_s == 1.0


def test_assembler_drops_bad_position_and_never_pairs_stale():
    a = assembler()
    assert not a.add_position(Position(1.0, (math.nan, 0, 0), (0, 0, 0)), 0.0)
    assert not a.add_position(Position(1.0, (0, 0, 1e9), (0, 0, 0)), 0.0)
    assert a.dropped["position_non_finite"] == 1 and a.dropped["position_out_of_range"] == 1
    a.add_position(Position(1.0, (0, 0, -5), (0, 0, 0)), 0.0)
    a.add_attitude(Attitude(1.5, LEVEL, (0, 0, 0)), 0.0)  # position 0.5 s older: stale pair
    assert a.take() is None


def test_one_corrupt_timestamp_is_dropped():
    a = assembler()
    a.add_attitude(Attitude(1.0, LEVEL, (0, 0, 0)), 0.0)
    assert not a.add_attitude(Attitude(4294967.295, LEVEL, (0, 0, 0)), 0.005)  # a jump of 49 days
    assert a.dropped["attitude_time_jump"] == 1
    assert all(a.add_attitude(Attitude(1.0 + 0.01 * k, LEVEL, (0, 0, 0)), 0.005 + 0.01 * k) for k in range(1, 20))


def test_a_corrupt_first_timestamp_blinds_only_briefly():
    a = assembler()
    assert a.add_attitude(Attitude(4294967.295, LEVEL, (0, 0, 0)), 0.005)  # the very first sample is corrupt
    accepted = []
    for k in range(1, 60):
        t = 1.0 + 0.01 * k
        accepted.append(a.add_attitude(Attitude(t, LEVEL, (0, 0, 0)), 0.005 + 0.01 * k))
    # dropped until the corrupt timeline has been silent 0.3 s and 5 live samples agree, then followed
    first = accepted.index(True)
    assert 29 <= first <= 31 and all(accepted[first:])
    assert a.resyncs == 1 and a.dropped["attitude_out_of_order"] == first


def test_reboot_is_followed_and_replays_never_take_over():
    a = assembler()
    for k in range(100):
        a.add_attitude(Attitude(100.0 + 0.01 * k, LEVEL, (0, 0, 0)), 0.01 * k)
    # an interleaved replay of old samples, many per live sample: never adopted
    wall = 1.0
    for k in range(50):
        wall += 0.01
        assert a.add_attitude(Attitude(101.0 + 0.01 * k, LEVEL, (0, 0, 0)), wall)
        for j in range(10):
            assert not a.add_attitude(Attitude(50.0 + 0.001 * (10 * k + j), LEVEL, (0, 0, 0)), wall + 0.0001 * j)
    assert a.resyncs == 0
    # the vehicle reboots: its clock restarts near zero and the old one falls silent
    wall += 0.5
    got = [a.add_attitude(Attitude(0.01 * k, LEVEL, (0, 0, 0)), wall + 0.01 * k) for k in range(1, 10)]
    assert got == [False] * 4 + [True] * 5 and a.resyncs == 1


# ---- detection ----------------------------------------------------------------------------


def detector(**changes):
    return FailureDetector(dataclasses.replace(SETTINGS.detection, **changes), AIRFRAME.motor_speed_max_rad_s)


def esc_info(t, flags=(0, 0, 0, 0), online=0b1111):
    return EscInfo(t, 0, online, flags)


def test_flag_detection_with_persistence():
    d = detector(flag_persistence=2)
    assert d.on_esc_info(esc_info(1.0, flags=(0, 64, 0, 0), online=0b1101)) == []  # one bad sample is not enough
    assert d.on_esc_info(esc_info(1.01)) == []  # and it recovered
    assert d.on_esc_info(esc_info(1.02, flags=(0, 64, 0, 0), online=0b1101)) == []
    (det,) = d.on_esc_info(esc_info(1.03, flags=(0, 64, 0, 0), online=0b1101))
    assert (det.motor, det.kind, det.source, det.time_s) == (2, "motor_off", "esc_failure_flags", 1.03)
    assert det.evidence["failure_flags"] == 64
    assert d.on_esc_info(esc_info(1.04, flags=(0, 64, 0, 0), online=0b1101)) == []  # reported once


def test_offline_bit_alone_detects():
    (det,) = detector().on_esc_info(esc_info(1.0, online=0b0111))
    assert det.motor == 4 and det.source == "esc_offline"


def full_speed_rpm(fraction):
    return int(fraction * AIRFRAME.motor_speed_max_rad_s * 60 / (2 * math.pi))


def test_propeller_loss_from_rpm_against_command():
    d = detector(rpm_persistence=5)
    d.on_outputs(ActuatorOutputs(1.0, (0.64, 0.64, 0.64, 0.64)))
    normal = tuple(full_speed_rpm(0.64) for _ in range(4))
    for k in range(20):
        assert d.on_esc_status(EscStatus(1.0 + k * 0.01, 0, normal, (5.0,) * 4)) == []
    spun_up = (normal[0], normal[1], int(normal[2] * 1.4), normal[3])
    results = [d.on_esc_status(EscStatus(1.2 + k * 0.01, 0, spun_up, (5.0, 5.0, 0.4, 5.0))) for k in range(6)]
    assert [len(r) for r in results] == [0, 0, 0, 0, 1, 0]
    det = results[4][0]
    assert (det.motor, det.kind, det.source) == (3, "propeller_loss", "rpm_high")
    assert det.evidence["samples"] == 5


def lagging_rotors(cmd_of_t, t_end_s, dt_s=0.001, up_s=0.03, down_s=0.05):
    """A first-order rotor per motor, integrated finely: the rpm an ESC would report."""
    w = list(cmd_of_t(0.0))
    out = []
    for k in range(int(round(t_end_s / dt_s))):
        t = k * dt_s
        c = cmd_of_t(t)
        w = [wi + (ci - wi) * dt_s / (up_s if ci > wi else down_s) for wi, ci in zip(w, c)]
        out.append((t + dt_s, tuple(w)))
    return out


@pytest.mark.parametrize("lag_aware, latency_s, false_alarm", [(False, 0.0, True), (True, 0.0, False), (True, 0.02, False)])
def test_a_rotor_coasting_down_is_not_a_lost_propeller(lag_aware, latency_s, false_alarm):
    """The touchdown ramp drops the command faster than 50 ms rotors follow: judged against the
    raw command, the rpm looks 'too high' (the loopback demo reported it); against the lagged
    command it does not."""
    taus = (AIRFRAME.motor_time_constant_up_s, AIRFRAME.motor_time_constant_down_s) if lag_aware else (0.0, 0.0)
    settings = SETTINGS.detection if lag_aware else dataclasses.replace(SETTINGS.detection, rpm_window_s=0.0)
    d = FailureDetector(settings, AIRFRAME.motor_speed_max_rad_s, 4, *taus)

    def cmd(t):  # hover, then a 0.5 s ramp to zero from t = 0.2 s
        return (0.0, 0.0, 0.9, 0.9) if t < 0.2 else tuple(v * max(0.0, 1.0 - (t - 0.2) / 0.5) ** 0.5 for v in (0, 0, 0.9, 0.9))

    rotors = lagging_rotors(cmd, 0.8, up_s=AIRFRAME.motor_time_constant_up_s, down_s=AIRFRAME.motor_time_constant_down_s)
    found = []
    late = int(round(latency_s / 0.001))  # the rpm is this old when it arrives (output + ESC telemetry latency)
    for k in range(9 + late, len(rotors), 10):  # 100 Hz telemetry
        t = rotors[k][0]
        d.on_outputs(ActuatorOutputs(t, cmd(t)))
        found += d.on_esc_status(EscStatus(t, 0, tuple(full_speed_rpm(v) for v in rotors[k - late][1]), (5.0,) * 4))
    assert bool(found) == false_alarm


def test_a_lost_propeller_is_still_found_with_lagging_rotors():
    d = FailureDetector(SETTINGS.detection, AIRFRAME.motor_speed_max_rad_s, 4, 0.03, 0.05)
    found = []
    for k in range(40):
        t = k * 0.01
        d.on_outputs(ActuatorOutputs(t, (0.64,) * 4))
        rpm = tuple(full_speed_rpm(0.64 * (1.4 if (i == 2 and t >= 0.1) else 1.0)) for i in range(4))
        found += d.on_esc_status(EscStatus(t, 0, rpm, (5.0,) * 4))
    assert [(x.motor, x.source) for x in found] == [(3, "rpm_high")]


def test_outputs_outside_the_scale_are_not_judged():
    d = detector(rpm_persistence=2)
    assert not d.on_outputs(ActuatorOutputs(1.0, (1500.0, 1500.0, 1500.0, 1500.0)))  # PWM values, fraction scale
    healthy = tuple(full_speed_rpm(0.64) for _ in range(4))
    assert all(d.on_esc_status(EscStatus(1.0 + k * 0.01, 0, healthy, (5.0,) * 4)) == [] for k in range(10))
    assert d.rejected_outputs == 1
    pwm = detector(rpm_persistence=2, output_scale="pwm")
    assert pwm.on_outputs(ActuatorOutputs(1.0, (1640.0, 1640.0, 1640.0, 1640.0)))  # 0.64 of 1000..2000 us
    assert all(pwm.on_esc_status(EscStatus(1.0 + k * 0.01, 0, healthy, (5.0,) * 4)) == [] for k in range(10))
    spun = (healthy[0], int(healthy[1] * 1.4), healthy[2], healthy[3])
    out = [pwm.on_esc_status(EscStatus(1.2 + k * 0.01, 0, spun, (5.0,) * 4)) for k in range(2)]
    assert out[1][0].motor == 2 and out[1][0].kind == "propeller_loss"


def test_dead_motor_from_rpm_and_low_command_ignored():
    d = detector(rpm_persistence=3)
    d.on_outputs(ActuatorOutputs(1.0, (0.05, 0.6, 0.6, 0.6)))
    dead = (0, full_speed_rpm(0.6), 0, full_speed_rpm(0.6))
    out = [d.on_esc_status(EscStatus(1.0 + k * 0.01, 0, dead, (0.0,) * 4)) for k in range(3)]
    assert out[2][0].motor == 3 and out[2][0].source == "rpm_low"
    assert all(det.motor != 1 for r in out for det in r)  # motor 1 is commanded idle: not judged


@pytest.mark.parametrize(
    "text, motor",
    [
        ("ESC 2 failure: motor 2 offline", 2),
        ("Motor 3 failed", 3),
        ("motor 1 lost", 1),
        ("Failure injected: motor 4 OFF (motor_off)", 4),
    ],
)
def test_statustext_detection(text, motor):
    (det,) = detector().on_statustext(text, 5.0)
    assert det.motor == motor and det.source == "statustext"


@pytest.mark.parametrize(
    "text", ["Motor 2: failure cleared", "Arming denied: motor 2 failed", "Takeoff complete", "motor 9 failed"]
)
def test_statustext_non_detection(text):
    assert detector().on_statustext(text, 5.0) == []


# ---- landing plans --------------------------------------------------------------------------


def test_plan_from_moving_start_to_site_below():
    s = SETTINGS.planning
    lp = plan_landing(s, (2.0, 1.0, -5.0), (1.5, -0.5, 0.2), AIRFRAME.landing_gear_height_m)
    p0 = lp.plan.update(0.0)
    assert_allclose(p0.pos_ned_m, (2.0, 1.0, -5.0), atol=1e-12)
    assert_allclose(p0.vel_ned_m_s, (1.5, -0.5, 0.2), atol=1e-12)
    assert lp.site_ned_m == (2.0, 1.0, s.ground_down_m)
    end = lp.plan.update(lp.plan.duration_s)
    assert_allclose(end.pos_ned_m, (2.0, 1.0, lp.contact_down_m + s.touchdown_overshoot_m), atol=1e-9)
    assert lp.plan.peak_acceleration_m_s2() <= s.max_acceleration_m_s2 * (1 + 1e-6)
    for seg in lp.plan.segments:
        assert seg.peak_descent_rate_m_s() <= s.max_descent_rate_m_s + 1e-6


@pytest.mark.parametrize(
    "vel",
    [(3.0, 0.0, 0.0), (8.0, 0.0, 0.0), (0.0, 0.0, 1.5), (0.0, 0.0, 3.0), (0.0, 0.0, -3.0), (5.0, 3.0, 2.0)],
    ids=["fwd3", "fwd8", "sink1.5", "sink3", "climb3", "mixed"],
)
def test_a_plan_from_any_flight_state_brakes_first(vel):
    """Beyond the speed or descent bound there is still a plan: brake to rest, then land below the stop."""
    s = SETTINGS.planning
    lp = plan_landing(s, (0.0, 0.0, -10.0), vel, AIRFRAME.landing_gear_height_m)
    assert lp.brake_s > 0.0 and lp.brake_within_bound
    p0 = lp.plan.update(0.0)
    assert_allclose(p0.vel_ned_m_s, vel, atol=1e-12)
    brake_end = lp.plan.update(lp.brake_s)
    assert_allclose(brake_end.vel_ned_m_s, (0.0, 0.0, 0.0), atol=1e-9)
    assert_allclose(lp.site_ned_m[:2], brake_end.pos_ned_m[:2], atol=1e-9)  # below where it stopped
    assert lp.plan.peak_acceleration_m_s2() <= s.max_braking_acceleration_m_s2 * (1 + 1e-6)
    for seg in lp.plan.segments[1:]:
        assert seg.peak_speed_m_s() <= s.max_speed_m_s + 1e-6
        assert seg.peak_descent_rate_m_s() <= s.max_descent_rate_m_s + 1e-6
    # it never goes below first gear contact before the touchdown descent
    for t in np.linspace(0.0, lp.descent_start_s, 400):
        assert lp.plan.update(t).pos_ned_m[2] <= lp.contact_down_m + 1e-9


def test_the_machine_says_it_brakes_first():
    m = FailsafeMachine(SETTINGS, AIRFRAME, GAINS)
    events = [a for a in m._make_plan(sample(0.0, pos=(0.0, 0.0, -10.0), vel=(6.0, 0.0, 0.0))) if isinstance(a, ev.Event)]
    assert [type(e) for e in events] == [ev.BrakesFirst, ev.Planned]
    assert events[0].within_bound is True and events[0].speed_m_s == 6.0


def test_fixed_and_offset_sites():
    s = dataclasses.replace(SETTINGS.planning, site="fixed", site_ne_m=(10.0, -3.0))
    assert plan_landing(s, (0, 0, -5.0), (0, 0, 0), 0.1).site_ned_m[:2] == (10.0, -3.0)
    s = dataclasses.replace(SETTINGS.planning, site="offset", offset_ne_m=(1.0, 2.0))
    assert plan_landing(s, (3.0, 4.0, -5.0), (0, 0, 0), 0.1).site_ned_m[:2] == (4.0, 6.0)


def test_semicircle_plan_passes_around():
    s = dataclasses.replace(
        SETTINGS.planning,
        path="semicircle",
        site="fixed",
        site_ne_m=(0.0, 0.0),
        via_direction_ned=(1.0, -1.0, 0.0),
        duration_s=20.0,
        descent_duration_s=25.0,
        hold_s=15.0,
    )
    lp = plan_landing(s, (0.5, 0.5, -1.0), (0.0, 0.0, 0.0), 0.1)
    assert_allclose(lp.plan.update(10.0).pos_ned_m, (0.5, 0.0, -1.0), atol=1e-9)
    assert_allclose(lp.plan.update(20.0).pos_ned_m[:2], (0.0, 0.0), atol=1e-9)
    assert lp.descent_start_s == pytest.approx(60.0)


def test_too_short_fixed_duration_rejected():
    s = dataclasses.replace(SETTINGS.planning, site="fixed", site_ne_m=(50.0, 0.0), duration_s=2.0)
    with pytest.raises(PlanError, match=r"planning.duration_s = 2.0 s is too short"):
        plan_landing(s, (0, 0, -5.0), (0, 0, 0), 0.1)


# ---- state machine ----------------------------------------------------------------------------


def sample(t, pos=(0.0, 0.0, -5.0), vel=(0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0)):
    return Sample(t, int(round(t * 1e6)), VehicleState(pos, vel, LEVEL, omega))


def flying_machine():
    m = FailsafeMachine(SETTINGS, AIRFRAME, GAINS)
    m.on_status(True, False, 3, 2, 0.0)  # armed, POSCTL, in air
    m.on_sample(sample(10.0), 0.0)
    return m


def detection(motor=2, t=10.0):
    return detector().on_esc_info(
        esc_info(t, flags=tuple(64 if i == motor - 1 else 0 for i in range(4)), online=0b1111 & ~(1 << (motor - 1)))
    )[0]


def kinds(actions):
    return [type(a).__name__ for a in actions]


def test_engage_sends_override_then_offboard():
    m = flying_machine()
    acts = m.on_detection(detection(2), 1.0)
    assert kinds(acts) == ["Detected", "Override", "RequestControl", "Engaging"]  # the request at once, behind the first override
    ov = acts[1]
    assert ov.time_usec == 10_000_000
    assert ov.controls[1] == 0.0 and ov.controls[0] == 0.0  # motor 2 and its X-frame opposite, motor 1
    assert ov.controls[2] > 0.5 and ov.controls[3] > 0.5
    assert m.phase is Phase.ENGAGING
    retry = SETTINGS.engage.mode_retry_s
    assert m.tick(1.0 + 0.5 * retry) == []
    again = m.tick(1.0 + retry)  # no samples came: the stream task's retry (the service puts the last override in front)
    assert again[0] == RequestControl() and isinstance(again[1], ev.ControlRetry)
    acts = m.on_sample(sample(10.01), 1.0 + 2.5 * retry)
    i = kinds(acts).index("Override")
    assert kinds(acts)[i + 1 :] == ["RequestControl", "ControlRetry"]  # a retry on a sample goes behind that sample's override
    assert m.on_sample(sample(10.02), 1.0 + 2.7 * retry)[-1] == Override(10_020_000, m.last_controls)  # not yet again


def test_lockstep_asks_for_offboard_with_the_first_override():
    lock = dataclasses.replace(SETTINGS, link=dataclasses.replace(SETTINGS.link, lockstep=True))
    m = FailsafeMachine(lock, AIRFRAME, GAINS)
    m.on_status(True, False, 3, 2, 0.0)
    m.on_sample(sample(10.0), 0.0)
    acts = m.on_detection(detection(2), 1.0)
    assert kinds(acts)[:3] == ["Detected", "Override", "RequestControl"]  # as on a real-time link


def test_accepted_ack_confirms_offboard_and_refusal_keeps_asking():
    m = flying_machine()
    m.on_detection(detection(2), 1.0)
    m.tick(1.1)
    acts = m.on_ack(176, 1, 1.11)  # MAV_RESULT_TEMPORARILY_REJECTED
    assert isinstance(acts[0], ev.ControlRefused) and m.phase is Phase.ENGAGING
    assert m.on_ack(400, 0, 1.12) == []  # another command's ACK confirms nothing
    acts = m.on_ack(176, 0, 1.13)
    assert m.phase is Phase.LANDING and isinstance(acts[0], ev.ControlConfirmed) and acts[0].by == "command_ack"
    assert acts[0].engage_time_ms == pytest.approx(130.0)
    # EXTENDED_SYS_STATE before the next HEARTBEAT: the machine's mode is OFFBOARD now, no abort
    assert m.on_status(m.status.armed, m.status.companion, m.status.mode, 2, 1.2) == [] and m.phase is Phase.LANDING


def test_not_flying_ignores_detection():
    m = FailsafeMachine(SETTINGS, AIRFRAME, GAINS)
    m.on_status(False, False, 3, 1, 0.0)
    acts = m.on_detection(detection(2), 0.0)
    assert kinds(acts) == ["DetectionIgnored"]
    assert m.phase is Phase.MONITORING


def test_offboard_confirmation_plan_and_streaming():
    m = flying_machine()
    m.on_detection(detection(2), 1.0)
    acts = m.on_sample(sample(10.01), 1.01)
    assert any(isinstance(a, ev.Planned) for a in acts)
    ov = [a for a in acts if isinstance(a, Override)]
    assert len(ov) == 1 and ov[0].time_usec == 10_010_000
    assert kinds(acts)[kinds(acts).index("Override") + 1 :] == [
        "RequestControl",
        "ControlRetry",
    ]  # not confirmed yet: a retry behind it
    acts = m.on_status(True, True, 6, None, 1.02)
    assert m.phase is Phase.LANDING and isinstance(acts[0], ev.ControlConfirmed)


def test_a_vehicle_that_falls_behind_its_plan_is_planned_again_from_where_it_is():
    m = flying_machine()
    m.on_detection(detection(2), 1.0)
    m.on_sample(sample(10.01), 1.01)  # planned from the 5 m hover
    m.on_status(True, True, 6, None, 1.02)
    s = SETTINGS.planning
    # 0.5 s in, 4 m below the setpoint: not yet (planning.replan_interval_s), then once the interval is over
    assert not any(isinstance(a, ev.Replanned) for a in m.on_sample(sample(10.5, pos=(0.0, 0.0, -1.0)), 1.5))
    t = 10.01 + s.replan_interval_s + 0.01
    # 1.2 m up and sinking at 4 m/s: no plan brakes that within its bound, the old one's error keeps the thrust up
    assert not any(isinstance(a, ev.Replanned) for a in m.on_sample(sample(t, pos=(2.0, 0.0, -1.2), vel=(0.0, 0.0, 4.0)), 2.1))
    assert m.replan_tried_s == t and m.plans == 1
    t2 = t + 0.5  # within the interval of that try: not tried again
    assert not any(isinstance(a, ev.Replanned) for a in m.on_sample(sample(t2, pos=(3.0, 0.0, -3.0), vel=(0.0, 0.0, 1.0)), 2.6))
    t3 = t + s.replan_interval_s + 0.01
    acts = m.on_sample(sample(t3, pos=(3.0, 0.0, -3.0), vel=(0.0, 0.0, 1.0)), 3.2)
    (re,) = [a for a in acts if isinstance(a, ev.Replanned)]
    assert re.error_m > s.replan_error_m and re.plans == 2
    assert re.start_pos_ned_m == [3.0, 0.0, -3.0] and re.site_ned_m == [3.0, 0.0, 0.0]  # site below where it is now
    assert m.plan_origin_s == t3 and m.engage_time_s == 10.01  # the first plan's time stays the engagement's
    assert_allclose(m._setpoint(sample(t3)).pos_ned_m, (3.0, 0.0, -3.0))  # the new plan starts where the vehicle is
    assert re.gcs_text()[1].startswith("Failsafe 3.") and "behind" in re.gcs_text()[1]
    # on the new plan and within the error: no further plan
    assert not any(isinstance(a, ev.Replanned) for a in m.on_sample(sample(t3 + 2.0, pos=(3.0, 0.0, -2.5)), 5.2))
    off = dataclasses.replace(SETTINGS, planning=dataclasses.replace(s, replan_error_m=0.0))
    m = FailsafeMachine(off, AIRFRAME, GAINS)
    m.on_status(True, False, 3, 2, 0.0)
    m.on_sample(sample(10.0), 0.0)
    m.on_detection(detection(2), 1.0)
    m.on_sample(sample(10.01), 1.01)
    assert not any(isinstance(a, ev.Replanned) for a in m.on_sample(sample(12.0, pos=(9.0, 0.0, -1.0)), 3.0))  # 0: never


def test_offboard_retries_then_aborts():
    m = flying_machine()
    acts = m.on_detection(detection(2), 0.0)
    t, wall = 10.0, 0.0
    retries = sum(isinstance(a, RequestControl) for a in acts)  # the first request, with the first override
    while m.phase is Phase.ENGAGING:
        t += 0.01
        wall += 0.1
        acts = m.on_sample(sample(t), wall)
        retries += sum(isinstance(a, RequestControl) for a in acts)
        assert wall < 60
    assert m.phase is Phase.ABORTED and retries == SETTINGS.engage.mode_retries
    assert wall <= (SETTINGS.engage.mode_retries + 2) * max(0.1, SETTINGS.engage.mode_retry_s)
    assert isinstance(acts[-1], Release)


def test_stale_telemetry_holds_safe_descent():
    m = flying_machine()
    m.on_detection(detection(2), 0.0)
    acts = m.on_stale(0.2, 0.3)
    assert isinstance(acts[0], ev.TelemetryStale)
    ov = acts[1]
    w = math.sqrt(
        SETTINGS.control.safe_descent_thrust_fraction
        * AIRFRAME.mass_kg
        * AIRFRAME.gravity_m_s2
        / (2 * AIRFRAME.thrust_coeff_n_s2)
    )
    assert_allclose(sorted(ov.controls), [0.0, 0.0, w / AIRFRAME.motor_speed_max_rad_s, w / AIRFRAME.motor_speed_max_rad_s])
    acts = m.on_sample(sample(10.5), 0.4)
    assert isinstance(acts[0], ev.TelemetryResumed)


def test_second_failure_out_of_scope_keeps_descending():
    m = flying_machine()
    m.on_detection(detection(2), 0.0)
    m.on_status(True, True, 6, None, 0.1)
    acts = m.on_detection(detection(3), 0.2)
    assert isinstance(acts[0], ev.SecondFailureOutOfScope) and m.phase is Phase.LANDING
    assert acts[0].gcs_text() == (ev.SEVERITY_EMERGENCY, "Failsafe: motor 3 failed too: cannot be flown")
    assert isinstance(m.on_sample(sample(10.02), 0.3)[-1], Override)


def tilted(t, tilt_deg):
    """A sample rolled by ``tilt_deg`` about body x."""
    h = math.radians(tilt_deg) / 2.0
    return Sample(
        t,
        int(round(t * 1e6)),
        VehicleState((0.0, 0.0, -5.0), (0.0, 0.0, 0.0), (math.cos(h), math.sin(h), 0.0, 0.0), (0.0, 0.0, 0.0)),
    )


def fly_birotor_in_physics(first, second=None, *, second_at_s=0.5, report_after_s=0.0, seconds=1.0, settings=SETTINGS,
                           vehicle_outputs=True):  # fmt: skip
    """sitl/harness/core_flight.py's flight of a machine on paper_x, each ESC report through the real
    FailureDetector: the machine, the actions after the engagement (with the s after it they came at), and the pair
    monitor's highest CUSUM of evidence (s)."""
    from sitl.harness.core_flight import fly_machine

    f = fly_machine(FailsafeMachine(settings, AIRFRAME, GAINS), first, second, second_at_s=second_at_s,
                    report_after_s=report_after_s, seconds=seconds, vehicle_outputs=vehicle_outputs,
                    report=lambda motor, t: detection(motor, t))  # fmt: skip
    return f.machine, f.log, f.peak_pair_cusum_s


NO_PREDICTION = dataclasses.replace(SETTINGS, control=dataclasses.replace(SETTINGS.control, predict_state=False))


@pytest.mark.parametrize(
    "settings, vehicle_outputs",
    [(SETTINGS, True), (SETTINGS, False), (NO_PREDICTION, True)],
    ids=["predicted", "no_vehicle_outputs", "no_prediction"],
)
def test_the_birotor_in_physics_lands_on_without_a_second_failure(settings, vehicle_outputs):
    """Our physics and the machine: the capture and the descent raise no second failure (the pair monitor, the model
    held against our own commands, stays quiet over the flying pair).  Where it does not know the rotors' speeds at
    the engagement (no outputs of the quad's heard, or no state prediction to keep them), it gathers no evidence
    until our commands have acted: assumed at our first command, the lagging rotors read as 0.0014 s of it."""
    m, log, peak = fly_birotor_in_physics(2, seconds=2.0, settings=settings, vehicle_outputs=vehicle_outputs)
    assert m.phase is Phase.LANDING, [a for _, a in log if not isinstance(a, Override)]
    assert not [a for _, a in log if isinstance(a, ev.SecondFailureOutOfScope | ev.Unflyable | ev.Aborted)]
    assert peak < 0.1 * SETTINGS.detection.model.second_failure_threshold_s, peak


@pytest.mark.parametrize("first, second", [(a, b) for a in range(1, 5) for b in range(1, 5) if a != b])
def test_a_second_failure_over_every_pair(first, second):
    """In our physics, a second propeller lost 0.5 s into the landing and reported by its ESC 20 ms later.  The
    opposite motor changes nothing (it is off already): the vehicle lands as a birotor.  A motor of the flying pair
    (one rotor left, or two adjacent lost): the GCS hears at the ESC's report, and the pair monitor's own report of
    the same motor confirms it within 100 ms of the loss: control goes back to the autopilot."""
    opposite = AIRFRAME.birotor(first).off_motors[1]
    m, log, _ = fly_birotor_in_physics(first, second, report_after_s=0.02, seconds=1.2 if second == opposite else 0.8)
    said = [(t, a) for t, a in log if isinstance(a, ev.SecondFailureSameAxis | ev.SecondFailureOutOfScope)]
    if second == opposite:
        assert [type(a).__name__ for _, a in said] == ["SecondFailureSameAxis"] and said[0][1].gcs_text() is None
        assert m.phase is Phase.LANDING
        return
    assert said[0][1].gcs_text()[0] == ev.SEVERITY_EMERGENCY and said[0][1].motor == second, said
    (unflyable,) = [(t, a) for t, a in log if isinstance(a, ev.Unflyable)]
    print(f"{first}+{second}: said {said[0][0] - 0.5:.2f} s, handed back {unflyable[0] - 0.5:.2f} s after the loss,",
          unflyable[1])  # fmt: skip
    assert unflyable[0] - 0.5 <= 0.1 and unflyable[1].motors == [first, second]
    assert unflyable[1].confirmed_by == "model and esc_failure_flags", unflyable
    assert m.phase is Phase.ABORTED
    aborted = next(a for _, a in log if isinstance(a, ev.Aborted))
    assert aborted.gcs_text()[0] == ev.SEVERITY_CRITICAL and "cannot be flown" in aborted.reason
    assert m.on_detection(detection(opposite, t=11.0), 1.0) == []  # handed back: nothing more is acted on


@pytest.mark.parametrize("second", [AIRFRAME.birotor(2).plus_motor, AIRFRAME.birotor(2).minus_motor])
def test_a_false_report_and_a_hard_capture_s_tilt_never_end_a_landing(second):
    """An ESC reports a motor of the flying pair that runs, and the capture tilts the thrust axis beyond
    engage.unflyable_tilt_deg (hard captures that land pass 150 deg): the GCS hears, the landing goes on, since the
    pair monitor, which must be one of the two sources, reported nothing."""
    m = flying_machine()
    m.on_detection(detection(2), 0.0)
    m.on_status(True, True, 6, None, 0.1)
    acts = m.on_detection(detection(second, t=10.01), 0.2)
    assert kinds(acts) == ["SecondFailureOutOfScope"] and acts[0].gcs_text()[0] == ev.SEVERITY_EMERGENCY
    for k, tilt in enumerate((20.0, 100.0, 150.0, 179.0)):
        assert isinstance(m.on_sample(tilted(10.02 + 0.01 * k, tilt), 0.3 + 0.01 * k)[-1], Override)
    assert m.phase is Phase.LANDING


def test_leaving_offboard_hands_back():
    m = flying_machine()
    m.on_detection(detection(2), 0.0)
    m.on_status(True, True, 6, None, 0.1)
    acts = m.on_status(True, False, 3, None, 0.2)
    assert m.phase is Phase.ABORTED and isinstance(acts[-1], Release) and "left the companion's mode" in acts[0].reason


def test_touchdown_ramp_disarm_done_and_new_flight():
    m = flying_machine()
    m.on_detection(detection(2), 0.0)
    m.on_status(True, True, 6, None, 0.1)
    t = 10.01
    m.on_sample(sample(t), 0.1)  # plans
    t += m.landing.descent_start_s + 0.1
    m.on_sample(sample(t, pos=(0.0, 0.0, -1.0)), 0.2)
    m.on_status(True, True, 6, 1, 0.3)  # the vehicle reports on-ground
    acts = m.on_sample(sample(t + 0.01, pos=(0.0, 0.0, m.landing.contact_down_m)), 0.3)
    assert m.phase is Phase.TOUCHDOWN and any(isinstance(a, ev.Touchdown) for a in acts)
    seen = []
    for k in range(1, 100):
        acts = m.on_sample(sample(t + 0.01 + k * 0.01, pos=(0.0, 0.0, m.landing.contact_down_m)), 0.3 + k * 0.01)
        seen += acts
        if m.phase is Phase.DONE:
            break
    overrides = [a for a in seen if isinstance(a, Override)]
    assert all(a.controls[2] >= b.controls[2] for a, b in zip(overrides, overrides[1:]))  # ramps down
    assert overrides[-1].controls == (0.0, 0.0, 0.0, 0.0)
    assert any(isinstance(a, Disarm) for a in seen) and isinstance(seen[-1], Release)
    m.on_status(False, False, 3, 1, 2.0)
    acts = m.on_status(True, False, 3, 1, 3.0)
    assert m.phase is Phase.MONITORING and isinstance(acts[0], ev.Monitoring)


def test_shutdown_mid_landing_says_what_it_hands_back():
    m = flying_machine()
    m.on_detection(detection(2), 0.0)
    acts = m.shutdown("SIGTERM")
    assert "handing control back" in acts[0].reason and "motors 2 and 1 off" in acts[0].reason
    assert isinstance(acts[1], Release)


@pytest.mark.parametrize(
    "pos, vel",
    [((0.0, 0.0, -200.0), (0.0, 0.0, 6.0)), ((0.0, 0.0, -3.0), (0.0, 0.0, 9.0)), ((0.0, 0.0, -120.0), (15.0, 5.0, -4.0))],
    ids=["falling-fast-high", "falling-fast-low", "fast-and-high"],
)
def test_there_is_always_a_plan(pos, vel):
    """Falling fast after a restart once left the daemon with no plan at all (the fallback raised
    too); now every state gets one, bounded by the braking limit or, when the ground is too near
    to stop within it, the hardest braking it needs, and it ends on the ground."""
    for site in ("below", "fixed"):
        s = dataclasses.replace(SETTINGS.planning, site=site, site_ne_m=(300.0, 0.0))
        lp = plan_landing(s, pos, vel, AIRFRAME.landing_gear_height_m)
        end = lp.plan.update(lp.plan.duration_s)
        assert end.pos_ned_m[2] == pytest.approx(lp.contact_down_m + s.touchdown_overshoot_m)
        assert all(math.isfinite(seg.duration_s) for seg in lp.plan.segments)
    m = FailsafeMachine(SETTINGS, AIRFRAME, GAINS)
    kinds_ = [type(a) for a in m._make_plan(sample(0.0, pos=pos, vel=vel)) if isinstance(a, ev.Event)]
    assert kinds_[-1] is ev.Planned and ev.PlanFallback not in kinds_


# ---- touchdown on an estimator that misreads the ground, and the model detector near the ground ----------

PX4_DDS_SETTINGS = load_settings(FAILSAFE_DATA / "failsafe_px4_dds.toml")


def _descending_px4_machine():
    """Engaged on the PX4-DDS settings (touchdown.contact_hold_s, spin_stop_fraction on), past the descent start."""
    m = FailsafeMachine(PX4_DDS_SETTINGS, AIRFRAME, GAINS)
    m.on_status(True, False, 3, 2, 0.0)
    m.on_sample(sample(10.0), 0.0)
    m.on_detection(detection(2), 0.0)
    m.on_status(True, True, 6, None, 0.1)
    m.on_sample(sample(10.01), 0.1)  # plans
    return m, 10.01 + m.landing.descent_start_s + 0.1


def _touchdowns(acts):
    return [a for a in acts if isinstance(a, ev.Touchdown)]


def test_the_spin_stopping_near_the_ground_under_thrust_is_a_touchdown():
    m, t = _descending_px4_machine()
    low = m.landing.contact_down_m - 0.1  # 10 cm above contact: inside spin_stop_height_m
    for k in range(20):
        assert not _touchdowns(m.on_sample(sample(t + 0.01 * k, pos=(0, 0, low), vel=(0, 0, 0.3), omega=(0, 0, 8.0)), 0.2))
    m.last_controls = (0.0, 0.0, 0.95, 0.95)  # the pair pushing near its hover speed (0.91 of w_max)
    (td,) = _touchdowns(m.on_sample(sample(t + 0.2, pos=(0, 0, low), vel=(0, 0, 0.3), omega=(0, 0, 3.0)), 0.3))
    assert td.by == "spin_stopped" and td.spin_peak_rad_s == 8.0 and m.phase is Phase.TOUCHDOWN


@pytest.mark.parametrize(
    ("height_above_contact_m", "controls", "why"),
    [(0.1, (0.0, 0.0, 0.5, 0.5), "thrust cut in the air: the spin follows the rotors' drag torque"),
     (1.0, (0.0, 0.0, 0.95, 0.95), "1 m up: above spin_stop_height_m")],
)  # fmt: skip
def test_a_spin_that_sags_with_the_thrust_or_high_up_is_not_a_touchdown(height_above_contact_m, controls, why):
    m, t = _descending_px4_machine()
    z = m.landing.contact_down_m - height_above_contact_m
    for k in range(20):
        m.on_sample(sample(t + 0.01 * k, pos=(0, 0, z), vel=(0, 0, 0.3), omega=(0, 0, 8.0)), 0.2)
    m.last_controls = controls
    assert not _touchdowns(m.on_sample(sample(t + 0.2, pos=(0, 0, z), vel=(0, 0, 0.3), omega=(0, 0, 3.0)), 0.3)), why
    assert m.phase is Phase.LANDING


@pytest.mark.parametrize(("settings", "lands"), [(PX4_DDS_SETTINGS, True), (SETTINGS, False)])
def test_standing_at_contact_height_with_a_noisy_vertical_speed_is_a_touchdown_where_configured(settings, lands):
    """EKF2's vertical speed on the ground after the spin read 0.3-0.9 m/s (measured): the speed check never
    holds, but contact height held for touchdown.contact_hold_s (0.2 s in the PX4-DDS config) does."""
    m = FailsafeMachine(settings, AIRFRAME, GAINS)
    m.on_status(True, False, 3, 2, 0.0)
    m.on_sample(sample(10.0), 0.0)
    m.on_detection(detection(2), 0.0)
    m.on_status(True, True, 6, None, 0.1)
    m.on_sample(sample(10.01), 0.1)
    t = 10.01 + m.landing.descent_start_s + 0.1
    found = []
    for k in range(40):
        vd = 0.6 if k % 2 else -0.4
        found += _touchdowns(
            m.on_sample(sample(t + 0.01 * k, pos=(0, 0, m.landing.contact_down_m), vel=(0, 0, vd), omega=(0, 0, 8.0)), 0.2)
        )
    assert bool(found) is lands
    if lands:
        assert found[0].by == "contact_height" and found[0].time_s == pytest.approx(t + 0.2, abs=0.011)


def _model_detection(motor=4, t=10.0):
    from failsafe.core.detection import Detection

    return Detection(motor, "unknown", "model", t, {"lost_thrust_fraction": 0.37})


@pytest.mark.parametrize(("down_m", "engages"), [(-0.035, False), (-2.0, True)])
def test_a_model_detection_below_min_height_is_ignored_and_judged_again_higher_up(down_m, engages):
    """A false 'motor 4' from the model detector at 0.13 m in one PX4 take-off of six (the gear's ground
    reaction is not in the model): below detection.model.min_height_m (0.5 m) it is ignored, by name."""
    m = FailsafeMachine(PX4_DDS_SETTINGS, AIRFRAME, GAINS)
    m.on_status(True, False, 3, 2, 0.0)  # armed and in the air
    m.on_sample(sample(10.0, pos=(0.0, 0.0, down_m)), 0.0)
    acts = m.on_detection(_model_detection(), 0.0)
    if engages:
        assert m.phase is Phase.ENGAGING
    else:
        (ignored,) = acts
        assert isinstance(ignored, ev.DetectionIgnored) and "min_height_m" in ignored.reason
        assert ignored.height_m == pytest.approx(0.125)
        assert m.phase is Phase.MONITORING
        esc = m.on_detection(detection(4), 0.0)  # ESC evidence is not the model's: acted on at any height
        assert m.phase is Phase.ENGAGING and kinds(esc)[0] == "Detected"


def test_a_heartbeat_with_the_old_mode_right_after_the_ack_is_asked_again_not_handed_back():
    """PX4 v1.16.1 acked OFFBOARD, then sent a HEARTBEAT still showing AUTO (main mode 4): the old code handed
    the birotor back and it crashed at 8.5 m/s.  Within engage.ack_heartbeat_grace_s, before any HEARTBEAT
    has shown OFFBOARD, that HEARTBEAT is PX4's older state: the machine asks again and keeps flying."""
    m = flying_machine()
    m.on_detection(detection(2), 1.0)
    m.on_ack(176, 0, 1.004)  # confirmed by the ACK
    assert m.phase is Phase.LANDING
    acts = m.on_status(True, False, 4, None, 1.010)
    assert m.phase is Phase.LANDING and isinstance(acts[0], ev.HeartbeatBeforeMode) and acts[1] == RequestControl()
    assert m.on_status(True, True, 6, None, 1.5) == [] and m.phase is Phase.LANDING  # the next one shows OFFBOARD
    acts = m.on_status(True, False, 3, None, 1.6)  # now a different mode is the pilot's: handed back at once
    assert m.phase is Phase.ABORTED and "left the companion's mode" in acts[0].reason


def test_the_old_mode_past_the_grace_is_handed_back():
    m = flying_machine()
    m.on_detection(detection(2), 1.0)
    m.on_ack(176, 0, 1.004)
    grace = SETTINGS.engage.ack_heartbeat_grace_s
    acts = m.on_status(True, False, 4, None, 1.004 + grace + 0.01)
    assert m.phase is Phase.ABORTED and isinstance(acts[-1], Release)


def test_an_engagement_acked_before_any_sample_still_plans_from_the_next_samples():
    """A restarted daemon (resume) detects the failure from ESC flags and has OFFBOARD acked before its first
    attitude/position sample; measured in a kill -9 run it then never planned and hovered for 80 s."""
    m = FailsafeMachine(SETTINGS, AIRFRAME, GAINS)
    m.on_status(True, False, 3, 2, 0.0)  # armed, in the air: no sample yet
    m.on_detection(detection(2), 0.0)
    m.on_ack(176, 0, 0.001)
    assert m.phase is Phase.LANDING and m.landing is None
    m.on_sample(sample(10.0), 0.01)
    acts = m.on_sample(sample(10.01), 0.02)
    assert m.landing is not None and any(isinstance(a, ev.Planned) for a in acts)


def test_without_esc_telemetry_the_pair_monitor_and_the_tilt_confirm_a_second_failure():
    """No ESC reports the second propeller lost: the pair monitor's report alone tells the GCS, and the thrust axis
    passing engage.unflyable_tilt_deg confirms it (the two sources)."""
    second = AIRFRAME.birotor(2).plus_motor
    m, log, _ = fly_birotor_in_physics(2, second, report_after_s=None, seconds=1.5)
    (said,) = [(t, a) for t, a in log if isinstance(a, ev.SecondFailureOutOfScope)]
    assert said[1].source == "model" and said[1].motor == second and said[0] - 0.5 <= 0.05, said
    (unflyable,) = [(t, a) for t, a in log if isinstance(a, ev.Unflyable)]
    assert unflyable[1].confirmed_by == f"model and tilt > {SETTINGS.engage.unflyable_tilt_deg:g} deg", unflyable
    assert unflyable[1].tilt_deg > SETTINGS.engage.unflyable_tilt_deg and unflyable[0] - 0.5 <= 0.3, unflyable
    assert m.phase is Phase.ABORTED
