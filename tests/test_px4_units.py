"""The pure parts of the PX4 path, without PX4: the simulator core's sensors and motor failure, and the DDS messages."""

import math
from dataclasses import replace

import numpy as np
import pytest
from numpy.testing import assert_allclose

from failsafe.core.events import Engaging
from failsafe.daemon.dds import DdsInputError, motors_message, topic_prefix
from failsafe.model.specs import ConfigError, from_dict, read_toml
from sitl.backends.px4_hil import (
    DEFAULT_CONFIG,
    FIELDS_BARO,
    Px4Physics,
    Px4SimConfig,
    load_px4_sim_config,
    pressure_hpa,
)
from sitl.model.physics import X_MOTOR, X_OMEGA, X_POS

from .conftest import FAILSAFE_DATA


@pytest.fixture(scope="module")
def cfg():
    return load_px4_sim_config()


def core_for(cfg, **sitl_changes):
    sitl = cfg.load_sitl()
    if sitl_changes:
        sitl = replace(sitl, **sitl_changes)
    return Px4Physics(cfg, sitl, cfg.load_airframe())


def test_at_rest_the_sensors_read_gravity_earth_field_isa_pressure_and_the_origin(cfg):
    core = core_for(cfg)
    acc, mag, baro, gps = [], [], [], []
    for _ in range(250):  # 1 s
        core.step()
        for m in core.messages():
            t = m.get_type()
            if t == "HIL_SENSOR":
                acc.append((m.xacc, m.yacc, m.zacc))
                mag.append((m.xmag, m.ymag, m.zmag))
                if m.fields_updated & FIELDS_BARO == FIELDS_BARO:
                    baro.append(m.abs_pressure)
                assert m.time_usec == core.time_usec and m.id == 0
            elif t == "HIL_GPS":
                gps.append(m)
    g = cfg.load_airframe().gravity_m_s2
    assert np.mean(acc, axis=0) == pytest.approx([0.0, 0.0, -g], abs=0.02)  # specific force, FRD, level
    assert np.mean(mag, axis=0) == pytest.approx(cfg.sensors.mag_ned_gauss, abs=0.002)  # heading north, level
    assert len(baro) == cfg.rates.baro_rate_hz and len(gps) == cfg.rates.gps_rate_hz
    v = cfg.load_sitl().vehicle
    alt = v.origin_alt_amsl_m - core.x[X_POS + 2]
    assert np.mean(baro) == pytest.approx(pressure_hpa(alt), abs=0.02)
    assert gps[-1].fix_type == 3
    assert gps[-1].lat * 1e-7 == pytest.approx(v.origin_lat_deg, abs=1e-6)
    assert gps[-1].lon * 1e-7 == pytest.approx(v.origin_lon_deg, abs=1e-6)
    assert gps[-1].alt * 1e-3 == pytest.approx(alt, abs=0.05)


def test_a_vehicle_on_the_ground_rests_with_four_substeps(cfg):
    # one 4 ms step per sensor period made the ground contact creep at 0.42 rad/s; four 1 ms substeps rest
    core = core_for(cfg)
    for _ in range(500):  # 2 s
        core.step()
    assert np.abs(core.x[X_OMEGA : X_OMEGA + 3]).max() < 1e-3
    assert np.abs(core.x[X_POS : X_POS + 2]).max() < 1e-3


def test_a_failed_motor_really_stops_while_the_others_spin(cfg):
    core = core_for(cfg)
    core.set_controls([0.3, 0.3, 0.3, 0.3] + [0.0] * 12, armed=True)  # 189 rad/s each, below lift-off
    for _ in range(250):
        core.step()
    spinning = core.x[X_MOTOR : X_MOTOR + 4].copy()
    assert spinning == pytest.approx([0.3 * 630.0] * 4, rel=0.01)
    core.set_failed(2, True)
    for _ in range(250):  # 1 s, > 10 spin-down time constants
        core.step()
    w = core.x[X_MOTOR : X_MOTOR + 4]
    assert abs(w[1]) < 1.0
    assert [w[0], w[2], w[3]] == pytest.approx([0.3 * 630.0] * 3, rel=0.01)
    assert core.status()["failed_motors"] == [2]


def test_outputs_map_linearly_onto_rotor_speed_and_nan_is_stopped(cfg):
    core = core_for(cfg)
    cmd = core.motor_commands([0.5, 1.2, -0.1, math.nan] + [0.0] * 12)
    assert list(cmd) == pytest.approx([315.0, 630.0, 0.0, 0.0])


def test_rates_that_do_not_divide_the_sensor_rate_are_refused():
    data = read_toml(DEFAULT_CONFIG)
    data["rates"]["gps_rate_hz"] = 7
    data["base_dir"] = str(DEFAULT_CONFIG.parent)
    with pytest.raises(ConfigError, match="gps_rate_hz"):
        from_dict(Px4SimConfig, data, "test")


def test_motors_message_pads_with_nan_and_refuses_out_of_range():
    m = motors_message([0.5, None, float("nan"), 1.0], timestamp_us=7)
    assert m.timestamp == 7 and len(m.control) == 12
    assert m.control[0] == 0.5 and m.control[3] == 1.0
    assert all(math.isnan(c) for c in m.control[1:3] + m.control[4:])
    with pytest.raises(DdsInputError, match=r"controls\[1\] = 1.5"):
        motors_message([0.5, 1.5])
    with pytest.raises(DdsInputError, match="13 entries"):
        motors_message([0.1] * 13)


def test_topic_names_follow_px4_namespaces():
    assert topic_prefix(0) == ("rt/fmu/in/", "rt/fmu/out/")
    assert topic_prefix(3) == ("rt/px4_3/fmu/in/", "rt/px4_3/fmu/out/")
    assert topic_prefix(namespace="uav1") == ("rt/uav1/fmu/in/", "rt/uav1/fmu/out/")


def test_wind_changes_at_run_time_and_bad_wind_is_refused(cfg):
    core = core_for(cfg)
    core.set_wind([3.0, 2.0, 0.0], 1.0)
    assert list(core.physics.wind.mean_ned_m_s) == [3.0, 2.0, 0.0] and core.physics.wind.gust_sd_m_s == 1.0
    assert core.physics.sitl.wind.gust_sd_m_s == 1.0  # a reset keeps it
    core.step()
    assert np.linalg.norm(core.physics.wind.gust_ned_m_s) > 0.0  # gusts are drawn from now on
    with pytest.raises(ValueError, match="wind_ned_m_s"):
        core.set_wind([3.0, 2.0], 0.0)
    with pytest.raises(ValueError, match="gust_sd_m_s"):
        core.set_wind([0.0, 0.0, 0.0], -1.0)
    with pytest.raises(ValueError, match=r"gust_seed = -1 \(allowed: an integer >= 0\)"):
        core.set_wind([0.0, 0.0, 0.0], 1.0, -1)


def test_a_seeded_gust_is_the_same_gust_whenever_it_is_asked_for(cfg):
    """gust_seed: the gusts start again from calm on that seed, so a windy window does not depend on how far the
    stream had got (the PX4 hover test's wind)."""
    runs = []
    for steps_before in (0, 137):
        core = core_for(cfg)
        core.set_wind([0.0, 0.0, 0.0], 1.0)
        for _ in range(steps_before):
            core.step()
        core.set_wind([3.0, 2.0, 0.0], 1.0, 1)
        gusts = []
        for _ in range(50):
            core.step()
            gusts.append(core.physics.wind.gust_ned_m_s.copy())
        runs.append(np.array(gusts))
    assert_allclose(runs[0], runs[1], rtol=0, atol=0)
    assert np.abs(runs[0]).max() > 0.0


@pytest.mark.parametrize("sub", ["px4-sim", "px4-run"])
def test_px4_commands_have_help(sub):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "sitl", sub, "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "usage:" in r.stdout


def test_px4_sim_refuses_a_bad_fail_at_naming_the_flag():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "sitl", "px4-sim", "--fail-at", "5@10"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--fail-at" in r.stderr and "5@10" in r.stderr


# ---- the px4-dds adapter (failsafe/adapters/px4_dds.py) --------------------------------------------

DDS_CONFIG = FAILSAFE_DATA / "failsafe_px4_dds.toml"


def _dds_settings(**px4_dds):
    from failsafe.core.settings import load_settings

    s = load_settings(DDS_CONFIG)
    return replace(s, px4_dds=replace(s.px4_dds, **px4_dds)) if px4_dds else s


def test_px4_dds_adapter_sends_thrust_fractions_that_px4_maps_back_onto_the_rotor_speed_fraction():
    from failsafe.adapters import make_adapter

    for f in (1.0, 0.5, 0.0):
        a = make_adapter("px4-dds", _dds_settings(thr_mdl_fac=f))
        t = a.motor_values([0.64, 0.3, 1.0, 0.0])
        # PX4's inverse of its thrust model (tests/test_px4_sitl.py output_of_thrust) gives the speed fraction back
        back = [t_ if f == 0.0 else (-(1 - f) + math.sqrt((1 - f) ** 2 + 4 * f * t_)) / (2 * f) for t_ in t]
        assert back == pytest.approx([0.64, 0.3, 1.0, 0.0], abs=1e-12)
    a = make_adapter("px4-dds", _dds_settings())
    assert a.motor_values([0.5, 0.5, 0.5, 0.5]) == pytest.approx([0.25] * 4)  # (w/w_max)^2 with THR_MDL_FAC 1
    a.on_event(Engaging([1, 2], [4, 3], "reduced_attitude"))
    v = a.motor_values([0.0, 0.0, 0.9, 0.8])
    assert math.isnan(v[0]) and math.isnan(v[1]) and v[2:] == pytest.approx([0.81, 0.64])  # NaN = stopped
    from failsafe.mavlink.codec import Codec

    assert a.release(Codec(1, 191, 1, 1, None))  # HOLD over MAVLink
    assert not a.off_motors  # released: no motor is forced off any more


def test_px4_dds_adapter_refuses_autopilots_without_direct_actuator_and_needs_its_config_table():
    from failsafe.adapters import make_adapter
    from failsafe.adapters.px4_dds import Px4DdsAdapterError
    from failsafe.mavlink import dialect as d

    a = make_adapter("px4-dds", _dds_settings())
    v = lambda major, minor, patch: major << 24 | minor << 16 | patch << 8  # noqa: E731 - AUTOPILOT_VERSION packing
    assert a.refuses(d.MAV_AUTOPILOT_PX4, v(1, 16, 1)) is None
    assert a.refuses(d.MAV_AUTOPILOT_PX4, v(1, 14, 0)) is None
    assert "v1.13.3" in a.refuses(d.MAV_AUTOPILOT_PX4, v(1, 13, 3))
    assert "not PX4" in a.refuses(d.MAV_AUTOPILOT_ARDUPILOTMEGA, v(4, 5, 0))
    with pytest.raises(Px4DdsAdapterError, match=r"\[px4_dds\]"):
        make_adapter("px4-dds", replace(_dds_settings(), px4_dds=None))
    with pytest.raises(ConfigError, match="offboard_rate_hz"):
        from failsafe.core.settings import Px4DdsSettings

        from_dict(
            Px4DdsSettings, {"domain_id": 0, "namespace": "", "thr_mdl_fac": 1.0, "offboard_rate_hz": 2.0, "loopback_only": True}
        )


def test_the_daemon_opens_the_dds_transport_for_px4_dds_and_streams_offboard_control_mode_from_start(tmp_path):
    """A real Cyclone participant on loopback (no PX4): the daemon's start opens the DDS transport for the
    px4-dds adapter, whose OffboardControlMode heartbeat begins at once; the adapter's command goes on DDS."""
    import io
    import time

    from failsafe.adapters.base import DdsMotors
    from failsafe.daemon import policy as p
    from failsafe.daemon.eventlog import EventLog
    from failsafe.daemon.service import FailsafeService
    from failsafe.daemon.tlog import TlogWriter

    svc = FailsafeService(_dds_settings(domain_id=231, namespace="px4_99", offboard_rate_hz=50.0), connect="udpin://127.0.0.1:9",
                          log=EventLog("json", io.StringIO()), tlog_path=tmp_path / "t.tlog")  # fmt: skip
    svc.tlog = TlogWriter(tmp_path / "t.tlog")
    try:
        acts = svc.core.start(0.0)
        assert p.UseTransport("dds") in acts
        svc.execute(acts)
        assert svc.dds.prefix_in == "rt/px4_99/fmu/in/"
        time.sleep(0.2)
        assert svc.dds.counters["offboard_mode"] >= 3
        (out,) = svc.core.adapter.output(None, 0, (0.5, 0.5, 0.5, 0.5))  # nothing for the MAVLink link
        assert out == DdsMotors((0.25, 0.25, 0.25, 0.25))
        svc.execute([p.Publish(out.values)])
        assert svc.dds.counters["motors"] == 1 and svc.counters["actuator_motors_sent"] == 1
    finally:
        svc._use_transport("mavlink")
        svc.tlog.close()
    assert svc.dds is None


def test_the_offboard_heartbeat_stands_off_while_another_controller_flies_offboard_and_returns_at_the_engagement(tmp_path):
    """px4-dds: PX4 takes the latest OffboardControlMode of any source, so our direct_actuator heartbeat beside a
    GCS's or an offboard node's setpoints took PX4's attitude control away (measured in `sitl firmware-soak`: the
    healthy PX4 flipped in offboard manoeuvres).  While the vehicle is in OFFBOARD and we only monitor, the
    heartbeat pauses (the GCS hears why); it streams again when the vehicle leaves OFFBOARD or when we engage.
    A real Cyclone participant on loopback (no PX4); the vehicle's HEARTBEATs through the policy."""
    import io
    import time

    from pymavlink.dialects.v20 import common

    from failsafe.core.machine import RequestControl
    from failsafe.daemon import policy as p
    from failsafe.daemon.eventlog import EventLog
    from failsafe.daemon.service import FailsafeService
    from failsafe.daemon.tlog import TlogWriter
    from failsafe.mavlink import PX4_MAIN_MODE, dialect, new_encoder, px4_custom_mode

    enc = new_encoder(1, 1)
    armed = dialect.MAV_MODE_FLAG_SAFETY_ARMED | dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

    def heartbeat(main: str) -> bytes:
        mode = px4_custom_mode(PX4_MAIN_MODE[main], 0)
        return dialect.MAVLink_heartbeat_message(dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_PX4, armed, mode,
                                                 dialect.MAV_STATE_ACTIVE, 3).pack(enc)  # fmt: skip

    svc = FailsafeService(_dds_settings(domain_id=225, namespace="px4_95", offboard_rate_hz=50.0), connect="udpin://127.0.0.1:9",
                          log=EventLog("json", io.StringIO()), tlog_path=tmp_path / "t.tlog")  # fmt: skip
    svc.tlog = TlogWriter(tmp_path / "t.tlog")
    addr = ("127.0.0.1", 14580)
    try:
        svc.execute(svc.core.start(0.0))
        acts = svc.core.receive(heartbeat("POSCTL"), addr, 1.0)
        assert not [a for a in acts if isinstance(a, p.OffboardStream)]
        acts = svc.core.receive(heartbeat("OFFBOARD"), addr, 2.0)  # another controller's OFFBOARD
        assert p.OffboardStream(False) in acts
        (log,) = [a for a in acts if isinstance(a, p.Log) and a.name == "offboard_by_another"]
        assert log.fields["started"] is True
        mav = common.MAVLink(None)
        texts = [m.text for a in acts if isinstance(a, p.Send) for f in a.frames for m in (mav.parse_buffer(f) or [])
                 if m.get_type() == "STATUSTEXT"]  # fmt: skip
        assert texts == ["Failsafe: OFFBOARD by another, DDS stream paused"], texts
        svc.execute(acts)
        time.sleep(0.05)
        paused_at = svc.dds.counters["offboard_mode"]
        time.sleep(0.3)
        assert svc.dds.counters["offboard_mode"] == paused_at and svc.dds.counters["offboard_paused"] == 1
        assert not [a for a in svc.core.receive(heartbeat("OFFBOARD"), addr, 3.0) if isinstance(a, p.OffboardStream)]
        acts = svc.core.receive(heartbeat("POSCTL"), addr, 4.0)  # it left OFFBOARD: ours again
        assert p.OffboardStream(True) in acts
        svc.execute(acts)
        time.sleep(0.2)
        assert svc.dds.counters["offboard_mode"] >= paused_at + 5 and svc.dds.counters["offboard_paused"] == 0
        # standing off again, then a failure: the heartbeat is back before PX4 is asked for OFFBOARD
        svc.execute(svc.core.receive(heartbeat("OFFBOARD"), addr, 5.0))
        assert svc.core.standing_off
        svc.core._begin()  # the machine's request to fly the vehicle, as its engagement returns it
        svc.core._act([RequestControl()], 6.0)
        acts = svc.core._end()
        kinds = [type(a).__name__ for a in acts]
        assert kinds.index("OffboardStream") < kinds.index("Send"), kinds
        assert not svc.core.standing_off
    finally:
        svc._use_transport("mavlink")
        svc.tlog.close()


def test_a_daemon_restarted_mid_landing_keeps_its_own_offboard_heartbeat():
    """The stand-off above must not take a restarted daemon's own OFFBOARD for another controller's: with a state
    file (``resume``) the OFFBOARD HEARTBEATs before its engagement are ours, and the heartbeat goes on (PX4 would
    leave OFFBOARD after COM_OF_LOSS_T without it); once the vehicle has left OFFBOARD the rule is the usual one."""
    from failsafe.control.controllers import load_gains
    from failsafe.daemon import policy as p
    from failsafe.mavlink import PX4_MAIN_MODE, dialect, new_encoder, px4_custom_mode
    from failsafe.model.airframe import load_airframe

    s = _dds_settings()
    enc, addr = new_encoder(1, 1), ("127.0.0.1", 14580)
    armed = dialect.MAV_MODE_FLAG_SAFETY_ARMED | dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

    def heartbeat(main: str) -> bytes:
        return dialect.MAVLink_heartbeat_message(dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_PX4, armed,
                                                 px4_custom_mode(PX4_MAIN_MODE[main], 0), 3, 3).pack(enc)  # fmt: skip

    core = p.DaemonCore(s, load_airframe(s.path(s.airframe)), load_gains(s.control.controller, s.path(s.control.gains)),
                        now_s=0.0, connect="udpin://127.0.0.1:14540", resume={"peer": list(addr)})  # fmt: skip
    core.start(0.0)
    for t in (0.1, 0.2, 0.3):
        assert not [a for a in core.receive(heartbeat("OFFBOARD"), addr, t) if isinstance(a, p.OffboardStream)]
    assert not core.standing_off
    core.receive(heartbeat("POSCTL"), addr, 0.4)  # it left OFFBOARD: from here an OFFBOARD is another's
    assert p.OffboardStream(False) in core.receive(heartbeat("OFFBOARD"), addr, 0.5)


def test_an_unanswered_ekf2_delay_max_request_is_sent_again_each_second_until_px4_answers():
    """px4-dds: the daemon asks PX4 for EKF2_DELAY_MAX once with its stream requests; a CI run lost that one answer
    and the check never ran.  The policy asks again at each second's check until the PARAM_VALUE comes, then stops."""
    from failsafe.control.controllers import load_gains
    from failsafe.daemon import policy as p
    from failsafe.mavlink import dialect, new_encoder, new_parser, parse_datagram
    from failsafe.model.airframe import load_airframe

    s = _dds_settings()
    core = p.DaemonCore(s, load_airframe(s.path(s.airframe)), load_gains(s.control.controller, s.path(s.control.gains)),
                        now_s=0.0, connect="udpin://127.0.0.1:14540")  # fmt: skip
    enc, addr = new_encoder(1, 1), ("127.0.0.1", 14580)

    def asked(acts) -> list[str]:
        frames = b"".join(f for a in acts if isinstance(a, p.Send) for f in a.frames)
        return [m.param_id for m in parse_datagram(new_parser(), frames).messages if m.get_type() == "PARAM_REQUEST_READ"]

    core.start(0.0)
    hb = dialect.MAVLink_heartbeat_message(dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_PX4, 0, 0, 3, 3).pack(enc)
    assert asked(core.receive(hb, addr, 0.5)) == ["EKF2_DELAY_MAX"]  # with the stream requests
    for t in (1.5, 2.5, 3.5):  # lost: asked again at each check
        core.receive(hb, addr, t - 0.1)
        assert asked(core.blind_check(t)) == ["EKF2_DELAY_MAX"], t
    acts = core.receive(dialect.MAVLink_param_value_message(b"EKF2_DELAY_MAX", 100.0, dialect.MAV_PARAM_TYPE_REAL32, 1, 0).pack(enc),
                        addr, 3.7)  # fmt: skip
    assert [a.name for a in acts if isinstance(a, p.Log)] == ["vehicle_config_checked"]
    core.receive(hb, addr, 4.4)
    assert asked(core.blind_check(4.5)) == [] and core.counters["requests_again"] == 3


def test_a_crash_impact_does_not_overflow_the_simulator_messages(cfg):
    """A touchdown at 8 m/s stops within one 4 ms period: ~2000 m/s^2, beyond HIL_STATE_QUATERNION's int16 mG.
    Unclamped, packing raised struct.error and ended `sitl px4-sim` mid-test (seen as 'Connection refused')."""
    from pymavlink.dialects.v20 import common as mavlink2

    core = core_for(cfg)
    core.accel_period_ned = np.array([2000.0, -2000.0, 2000.0])
    core.physics.plant.x[3:6] = [400.0, -400.0, 400.0]  # m/s, beyond the int16 cm/s fields too
    enc = mavlink2.MAVLink(None, srcSystem=1, srcComponent=51)
    for k in range(25):  # HIL_GPS and HIL_STATE_QUATERNION both due within 25 steps
        core.step_index = k
        for msg in core.messages():
            assert msg.pack(enc)


def test_a_closed_dds_transport_frees_its_domain_while_still_referenced():
    """A real Cyclone participant on loopback (no PX4): after close() another transport starts on the same
    domain id in this process, although the first object is still alive (a failed test's traceback keeps its
    locals: the CI run of 66859de lost a PX4 test to 'PRECONDITION_NOT_MET ... Domain' that way)."""
    from failsafe.daemon.dds import Px4DdsTransport

    first = Px4DdsTransport(domain_id=230, offboard_rate_hz=50.0)
    first.start_offboard_heartbeat()
    first.close()
    first.close()  # twice is harmless
    second = Px4DdsTransport(domain_id=230)
    try:
        second.publish_offboard_mode()
        assert second.counters["offboard_mode"] == 1
    finally:
        second.close()


def test_another_publisher_on_our_dds_command_topic_is_said_to_the_gcs_and_its_end_logged(tmp_path):
    """A real Cyclone participant on loopback (no PX4): a second writer on fmu/in/actuator_motors (a second companion,
    a ROS 2 node, a replay) is matched within a second; the daemon's check logs dds_other_publisher and sends its
    CRITICAL STATUSTEXT once (again only after BLIND_REPEAT_S), and logs its end when the writer goes."""
    import gc
    import io
    import time

    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.topic import Topic
    from pymavlink.dialects.v20 import common

    from failsafe.daemon import policy as p
    from failsafe.daemon.dds import TOPICS_IN
    from failsafe.daemon.eventlog import EventLog
    from failsafe.daemon.service import FailsafeService
    from failsafe.daemon.tlog import TlogWriter

    svc = FailsafeService(_dds_settings(domain_id=228, namespace="px4_98"), connect="udpin://127.0.0.1:9",
                          log=EventLog("json", io.StringIO()), tlog_path=tmp_path / "t.tlog")  # fmt: skip
    svc.tlog = TlogWriter(tmp_path / "t.tlog")
    try:
        svc.execute(svc.core.start(0.0))
        svc.core.peer = ("127.0.0.1", 9)  # a vehicle link, so that the STATUSTEXT has somewhere to go
        assert svc._dds_publishers(1.0) == []  # alone on its topics
        other = DomainParticipant(228)
        writer = DataWriter(other, Topic(other, "rt/px4_98/fmu/in/actuator_motors", TOPICS_IN["actuator_motors"]))
        deadline = time.monotonic() + 5.0
        while not (found := svc.dds.other_publishers())["rt/px4_98/fmu/in/actuator_motors"]:
            assert time.monotonic() < deadline, found
            time.sleep(0.05)
        acts = svc._dds_publishers(2.0)
        (log,) = [a for a in acts if isinstance(a, p.Log)]
        assert log.name == "dds_other_publisher" and log.fields["topic"] == "rt/px4_98/fmu/in/actuator_motors"
        assert log.fields["publishers"] == 1
        mav = common.MAVLink(None)
        texts = [m.text for a in acts if isinstance(a, p.Send) for f in a.frames for m in (mav.parse_buffer(f) or [])
                 if m.get_type() == "STATUSTEXT"]  # fmt: skip
        assert texts == ["Failsafe: another DDS publisher on actuator_motors"], texts
        assert svc._dds_publishers(3.0) == []  # said once, not every second
        del writer, other
        gc.collect()
        deadline = time.monotonic() + 5.0
        while svc.dds.other_publishers()["rt/px4_98/fmu/in/actuator_motors"]:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        (log,) = [a for a in svc._dds_publishers(4.0) if isinstance(a, p.Log)]
        assert log.name == "dds_other_publisher_cleared"
    finally:
        svc._use_transport("mavlink")
        svc.tlog.close()


def test_the_dds_path_survives_100k_hostile_samples_and_datagrams_and_commands_nothing(tmp_path):
    """Hostile input on the PX4 DDS path (issue 20), a real Cyclone participant on loopback (no PX4): a second
    companion writes 60,000 samples on the daemon's own command topics (random and non-finite controls, timestamps
    out of order), 10,000 of a type that is not PX4's under the same type name, and 40,000 UDP datagrams of garbage
    and of RTPS headers with random submessages go to every participant port of the domain.  The daemon's checks
    run throughout: it never raises, says who else publishes, sends PX4 no command of its own, and its own motor
    stream reaches a reader afterwards exactly as sent."""
    import io
    import math
    import random
    import socket
    import struct
    import time
    from dataclasses import dataclass

    from cyclonedds.domain import DomainParticipant
    from cyclonedds.idl import IdlStruct
    from cyclonedds.idl.types import uint8, uint64
    from cyclonedds.pub import DataWriter
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    from failsafe.daemon import policy as p
    from failsafe.daemon.dds import TOPICS_IN
    from failsafe.daemon.dds_types import ActuatorMotors, OffboardControlMode
    from failsafe.daemon.eventlog import EventLog
    from failsafe.daemon.service import FailsafeService
    from failsafe.daemon.tlog import TlogWriter

    @dataclass
    class NotActuatorMotors(IdlStruct, typename="px4_msgs::msg::dds_::ActuatorMotors_"):
        timestamp: uint64
        junk: uint8

    domain, ns = 226, "px4_96"
    svc = FailsafeService(_dds_settings(domain_id=domain, namespace=ns), connect="udpin://127.0.0.1:9",
                          log=EventLog("json", io.StringIO()), tlog_path=tmp_path / "t.tlog")  # fmt: skip
    svc.tlog = TlogWriter(tmp_path / "t.tlog")
    rng = random.Random(26)
    logs: list = []
    now = [1.0]

    def check() -> None:  # the daemon's once-a-second check, as the service runs it
        now[0] += 1.0
        logs.extend(a.name for a in svc._dds_publishers(now[0]) if isinstance(a, p.Log))

    try:
        svc.execute(svc.core.start(0.0))
        other = DomainParticipant(domain)
        motors_topic = f"rt/{ns}/fmu/in/actuator_motors"
        w_motors = DataWriter(other, Topic(other, motors_topic, TOPICS_IN["actuator_motors"]))
        w_mode = DataWriter(other, Topic(other, f"rt/{ns}/fmu/in/offboard_control_mode", TOPICS_IN["offboard_control_mode"]))
        deadline = time.monotonic() + 5.0
        while not svc.dds.other_publishers()[motors_topic]:
            assert time.monotonic() < deadline, "the second writer was never matched"
            time.sleep(0.05)
        specials = (math.nan, math.inf, -math.inf, -1e30, 1e30, -1.0, 2.0)
        sent = 0
        for k in range(40_000):
            c = [rng.choice(specials) if rng.random() < 0.3 else rng.uniform(-1.0, 1.0) for _ in range(12)]
            w_motors.write(ActuatorMotors(rng.randrange(0, 2**64), rng.randrange(0, 2**64), rng.randrange(0, 2**16), c))
            if k % 2 == 0:
                w_mode.write(OffboardControlMode(rng.randrange(0, 2**64), *(rng.random() < 0.5 for _ in range(7))))
                sent += 1
            sent += 1
            if k % 2000 == 0:
                check()
        other_p = DomainParticipant(domain)  # a type that is not PX4's, under its type name
        try:
            w_wrong = DataWriter(other_p, Topic(other_p, motors_topic, NotActuatorMotors))
            for k in range(10_000):
                w_wrong.write(NotActuatorMotors(rng.randrange(0, 2**64), rng.randrange(0, 256)))
                if k % 2000 == 0:
                    check()
            wrong_type = "written"
        except Exception as exc:  # noqa: BLE001 - Cyclone may refuse the clashing type outright
            wrong_type = f"refused by Cyclone: {exc!r}"
        sent += 10_000
        # the domain's participant ports (DDSI: 7400 + 250 domain + 10/11 + 2 index), garbage and RTPS-shaped
        base = 7400 + 250 * domain
        ports = [base + 10 + 2 * i for i in range(31)] + [base + 11 + 2 * i for i in range(31)]
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for k in range(40_000):
            if k % 2:
                data = rng.randbytes(rng.randrange(0, 600))
            else:
                head = b"RTPS" + bytes((2, 3, 1, 16)) + rng.randbytes(12)
                subs = b"".join(struct.pack("<BBH", rng.randrange(0, 256), rng.randrange(0, 256), rng.randrange(0, 400))
                                + rng.randbytes(rng.randrange(0, 64)) for _ in range(rng.randrange(1, 5)))  # fmt: skip
                data = head + subs
            try:
                sock.sendto(data, ("127.0.0.1", ports[k % len(ports)]))
            except OSError:
                pass
            sent += 1
            if k % 2000 == 0:
                check()
                time.sleep(0.005)
        sock.close()
        check()
        assert sent >= 100_000
        assert "dds_other_publisher" in logs, logs
        assert svc.dds.counters["motors"] == 0 and svc.dds.counters["commands"] == 0  # it answered none of it
        assert svc.dds.counters.get("other_samples", 0) > 0
        # the daemon's own stream still goes out, as sent
        reader_p = DomainParticipant(domain)
        reader = DataReader(reader_p, Topic(reader_p, motors_topic, TOPICS_IN["actuator_motors"]))
        del w_motors, w_mode
        deadline = time.monotonic() + 5.0
        got = []
        while not got:
            assert time.monotonic() < deadline, "the daemon's ActuatorMotors never reached a reader after the fuzz"
            svc.dds.publish_motors([0.5, 0.25, math.nan, 0.75], timestamp_us=123)
            time.sleep(0.05)
            got = [s for s in reader.take(N=64) if s.timestamp == 123]
        assert got[-1].control[:2] == [0.5, 0.25] and math.isnan(got[-1].control[2]) and got[-1].control[3] == 0.75
        print(f"\nDDS fuzz: {sent} samples and datagrams, bad samples {svc.dds.counters['bad_samples']}, "
              f"others' samples taken {svc.dds.counters.get('other_samples')}, the clashing type {wrong_type}")  # fmt: skip
    finally:
        svc._use_transport("mavlink")
        svc.tlog.close()
