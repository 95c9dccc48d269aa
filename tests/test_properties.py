"""Property tests (hypothesis): the pure cores and the daemon's datagram path, for any input.

* the landing planner, both controllers, the detector and the telemetry assembler give a
  finite, bounded output or a clear error (PlanError / NonFiniteInput / ValueError) for
  any finite input;
* no sequence of datagrams that reports no failure (ESC flags clear, rpm matching the
  command, no STATUSTEXT naming a failed motor; anything else goes: garbage, foreign
  sources, NaN, absurd values, modes, landed states, ACKs) makes the daemon engage.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from failsafe.control.controllers import NonFiniteInput, VehicleState, load_gains, make_controller
from failsafe.control.planner import PlanError, Setpoint
from failsafe.core.detection import STATUSTEXT_RE, FailureDetector
from failsafe.core.landing import plan_landing
from failsafe.core.machine import Phase
from failsafe.core.messages import ActuatorOutputs, Attitude, EscInfo, EscStatus, Position
from failsafe.core.settings import load_settings
from failsafe.core.telemetry import StateAssembler
from failsafe.daemon.policy import DaemonCore, Log
from failsafe.mavlink import dialect as d
from failsafe.mavlink import new_encoder
from failsafe.model.airframe import load_airframe

from .conftest import FAILSAFE_DATA

SETTINGS = load_settings(FAILSAFE_DATA / "failsafe.toml")
AIRFRAME_X = load_airframe(FAILSAFE_DATA / "airframes" / "paper_x.toml")
GAINS_RA = load_gains("reduced_attitude", FAILSAFE_DATA / "controllers" / "reduced_attitude.toml")
AIRFRAME = load_airframe(FAILSAFE_DATA / "airframes" / "paper_x.toml")
WMAX = AIRFRAME.motor_speed_max_rad_s
PROP = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def fl(lo: float, hi: float):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


vec3 = st.tuples(fl(-1e4, 1e4), fl(-1e4, 1e4), fl(-1e4, 1e4))
vel3 = st.tuples(fl(-100, 100), fl(-100, 100), fl(-100, 100))
quat = st.tuples(fl(-1, 1), fl(-1, 1), fl(-1, 1), fl(-1, 1)).filter(lambda q: sum(c * c for c in q) > 1e-6)
rates = st.tuples(fl(-350, 350), fl(-350, 350), fl(-350, 350))


def _finite(values) -> bool:
    return all(math.isfinite(v) for v in values)


# ---- planner ---------------------------------------------------------------------------------
@PROP
@given(pos=vec3, vel=vel3, t=fl(-10, 1e4))
def test_planner_is_finite_and_bounded_or_says_why(pos, vel, t):
    try:
        lp = plan_landing(SETTINGS.planning, pos, vel, AIRFRAME.landing_gear_height_m)
    except PlanError as exc:
        assert str(exc)  # a clear error
        return
    sp = lp.plan.update(t)
    assert _finite((*sp.pos_ned_m, *sp.vel_ned_m_s, *sp.acc_ned_m_s2)), sp
    assert math.isfinite(lp.plan.duration_s) and lp.plan.duration_s >= 0.0
    # bounded: no farther than the start's speed carries it over the plan, plus a margin
    span = max(abs(v) for v in pos) + math.hypot(*vel) * lp.plan.duration_s + 1e3
    assert all(abs(v) <= span for v in sp.pos_ned_m), (sp.pos_ned_m, span)


# ---- controllers -------------------------------------------------------------------------------
CONTROLLERS = {
    name: make_controller(name, AIRFRAME, 2, load_gains(name, FAILSAFE_DATA / "controllers" / f"{name}.toml"), 0.01)
    for name in ("reduced_attitude", "paper_pid")
}


@PROP
@pytest.mark.parametrize("name", sorted(CONTROLLERS))
@given(pos=vec3, vel=vel3, q=quat, w=rates, ref=vec3, steps=st.integers(1, 5))
def test_controllers_give_bounded_motor_speeds(name, pos, vel, q, w, ref, steps):
    c = CONTROLLERS[name]
    c.reset()
    n = math.sqrt(sum(v * v for v in q))
    state = VehicleState(pos, vel, tuple(v / n for v in q), w)
    sp = Setpoint(0.0, ref, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    for k in range(steps):
        try:
            out = c.update(0.01 * k, state, sp)
        except (NonFiniteInput, ValueError) as exc:
            assert str(exc)
            return
        speeds = out.motor_speed_cmd_rad_s
        assert _finite(speeds) and all(0.0 <= s <= WMAX * (1 + 1e-9) for s in speeds), speeds
        assert math.isfinite(out.thrust_cmd_n)


# ---- detector ----------------------------------------------------------------------------------
detector_input = st.one_of(
    st.builds(EscInfo, fl(0, 1e6), st.integers(0, 3), st.integers(0, 255), st.tuples(*[st.integers(0, 2**16 - 1)] * 4)),
    st.builds(
        EscStatus,
        fl(0, 1e6),
        st.integers(0, 3),
        st.tuples(*[st.integers(-(2**31), 2**31 - 1)] * 4),
        st.tuples(*[fl(-1e3, 1e3)] * 4),
    ),  # fmt: skip
    st.builds(ActuatorOutputs, fl(0, 1e6), st.tuples(*[fl(-1e4, 1e4)] * 4)),
    st.tuples(st.text(max_size=60), fl(0, 1e6)),
)


@PROP
@given(inputs=st.lists(detector_input, max_size=40))
def test_detector_reports_only_real_motors(inputs):
    det = FailureDetector(SETTINGS.detection, WMAX)
    for x in inputs:
        if isinstance(x, EscInfo):
            found = det.on_esc_info(x)
        elif isinstance(x, EscStatus):
            found = det.on_esc_status(x)
        elif isinstance(x, ActuatorOutputs):
            det.on_outputs(x)
            found = []
        else:
            found = det.on_statustext(*x)
        for f in found:
            assert 1 <= f.motor <= 4 and f.kind and f.source


# ---- telemetry assembler -----------------------------------------------------------------------
anyf = st.floats(allow_nan=True, allow_infinity=True, width=32)
telemetry_input = st.one_of(
    st.builds(Attitude, fl(0, 4.3e6), st.tuples(anyf, anyf, anyf, anyf), st.tuples(anyf, anyf, anyf)),
    st.builds(Position, fl(0, 4.3e6), st.tuples(anyf, anyf, anyf), st.tuples(anyf, anyf, anyf)),
)


@PROP
@given(inputs=st.lists(st.tuples(telemetry_input, fl(0, 0.05)), max_size=60))
def test_assembler_emits_only_finite_in_range_ordered_samples(inputs):
    t = SETTINGS.telemetry
    a = StateAssembler(t.max_sample_skew_s, t.max_position_m, t.max_speed_m_s, t.max_rate_rad_s, t.max_time_jump_s,
                       t.resync_samples, t.resync_silence_s)  # fmt: skip
    wall, last = 0.0, None
    for x, dt in inputs:
        wall += dt
        (a.add_attitude if isinstance(x, Attitude) else a.add_position)(x, wall)
        s = a.take()
        if s is None:
            continue
        v = s.state
        assert _finite((*v.pos_ned_m, *v.vel_ned_m_s, *v.quat_wxyz, *v.omega_frd_rad_s))
        assert max(abs(p) for p in v.pos_ned_m) <= t.max_position_m
        assert max(abs(p) for p in v.omega_frd_rad_s) <= t.max_rate_rad_s
        if last is not None and s.time_s < last:
            assert a.resyncs > 0  # only a new timeline (a reboot) may go back in time
        last = s.time_s


# ---- the daemon's datagram path: no engagement without a failure -------------------------------
u32 = st.integers(0, 2**32 - 1)
f32 = st.floats(width=32)  # NaN and infinities included


def _frame(kind, v, enc_vehicle, enc_other, last_fraction):
    m = None
    if kind == "heartbeat":
        m = d.MAVLink_heartbeat_message(d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_PX4, v[0] % 256, v[1], d.MAV_STATE_ACTIVE, 3)
    elif kind == "landed":
        m = d.MAVLink_extended_sys_state_message(0, v[0] % 5)
    elif kind == "attitude":
        m = d.MAVLink_attitude_quaternion_message(v[1], *v[2][:7])
    elif kind == "position":
        m = d.MAVLink_local_position_ned_message(v[1], *v[2][:6])
    elif kind == "imu":
        m = d.MAVLink_highres_imu_message(v[1] * 1000, *v[2][:13], 0)
    elif kind == "esc_info":  # healthy: every ESC online, no failure flag
        m = d.MAVLink_esc_info_message(0, v[1], 0, 4, d.ESC_CONNECTION_TYPE_DSHOT, 0b1111, [0] * 4, [0] * 4, [35] * 4)
    elif kind == "outputs":
        m = d.MAVLink_actuator_output_status_message(v[1], 0b1111, [last_fraction[0]] * 4 + [0.0] * 28)
    elif kind == "esc_status":  # rpm matching the last command
        rpm = round(last_fraction[0] * WMAX * 60.0 / (2.0 * math.pi))
        m = d.MAVLink_esc_status_message(0, v[1], [rpm] * 4, [12.6] * 4, [5.0] * 4)
    elif kind == "statustext":
        m = d.MAVLink_statustext_message(v[0] % 8, v[3].encode()[:50], 0, 0)
    elif kind == "ack":
        m = d.MAVLink_command_ack_message(v[0] % 1000, v[0] % 10, 0, 0, 1, 191)
    if m is None:
        return v[3].encode()  # garbage
    enc = enc_other if v[0] % 7 == 0 else enc_vehicle  # some from another system: dropped
    return bytes(m.pack(enc))


datagram = st.tuples(
    st.sampled_from(
        [
            "heartbeat",
            "landed",
            "attitude",
            "position",
            "imu",
            "esc_info",
            "outputs",
            "esc_status",
            "statustext",
            "ack",
            "garbage",
        ]
    ),  # fmt: skip
    st.tuples(
        u32,
        u32,
        st.lists(f32, min_size=13, max_size=13),
        st.text(max_size=50).filter(lambda s: not STATUSTEXT_RE.search(s)),
        fl(0.0, 1.0),
    ),  # fmt: skip
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(seq=st.lists(datagram, max_size=80))
def test_no_datagram_sequence_without_a_failure_engages(seq):
    """The daemon's whole policy (sans-IO: the datagrams straight in) never engages on telemetry without a
    failure, whatever the fields hold, and no handler ever raises."""
    core = DaemonCore(SETTINGS, AIRFRAME_X, GAINS_RA, now_s=0.0, connect="udpin://127.0.0.1:9")
    enc_v, enc_o = new_encoder(1, 1), new_encoder(7, 1)
    last_fraction = [0.5]
    for k, (kind, v) in enumerate(seq):
        if kind == "outputs":
            last_fraction[0] = v[4]
        acts = core.receive(_frame(kind, v, enc_v, enc_o, last_fraction), ("127.0.0.1", 14580), 0.01 * k)
        assert core.machine.phase is Phase.MONITORING and not core.streaming
        assert not any(isinstance(a, Log) and a.name == "first_override" for a in acts)
    assert core.counters["handler_errors"] == 0
