"""The autopilot seam (failsafe/adapters/): each adapter's decoding of real MAVLink frames, its
stream requests and output frames (encoded and parsed back with the project's dialect), the
strict ``link.autopilot`` key, and the real ``failsafe run`` choosing the adapter from the first
HEARTBEAT (``auto``) or keeping a forced one (``--autopilot``)."""

from __future__ import annotations

import socket
import time
import tomllib

import pytest
import tomli_w

from failsafe.adapters import make_adapter, name_for_heartbeat
from failsafe.adapters.ardupilot import ArduPilotAdapter
from failsafe.adapters.px4_mavlink import Px4MavlinkAdapter
from failsafe.core.messages import ActuatorOutputs, EscStatus, Imu, Status, Text
from failsafe.core.settings import load_settings
from failsafe.mavlink import dialect as d
from failsafe.mavlink import new_encoder, new_parser, parse_datagram, px4_custom_mode
from failsafe.mavlink.codec import Codec
from failsafe.model.specs import ConfigError
from sitl.harness.processes import free_udp_ports

from .conftest import FAILSAFE_DATA
from .daemon_proc import DaemonProcess

SETTINGS = load_settings(FAILSAFE_DATA / "failsafe.toml")
AP_SETTINGS = load_settings(FAILSAFE_DATA / "failsafe_ardupilot.toml")
VEHICLE = new_encoder(1, 1)


def wire(msg):
    """``msg`` packed by the vehicle and parsed back: the frame the adapter sees."""
    (m,) = parse_datagram(new_parser(), msg.pack(VEHICLE)).messages
    return m


def parse(frames: list[bytes]) -> list:
    return parse_datagram(new_parser(), b"".join(frames)).messages


def codec() -> Codec:
    return Codec(1, 191, 1, 1)


def test_the_heartbeat_picks_the_adapter():
    assert name_for_heartbeat(d.MAV_AUTOPILOT_ARDUPILOTMEGA) == "ardupilot"
    assert name_for_heartbeat(d.MAV_AUTOPILOT_PX4) == "px4"
    assert name_for_heartbeat(d.MAV_AUTOPILOT_GENERIC) == "px4"  # today's path stays the default
    assert ArduPilotAdapter.recognises(d.MAV_AUTOPILOT_ARDUPILOTMEGA) and not ArduPilotAdapter.recognises(d.MAV_AUTOPILOT_PX4)
    assert Px4MavlinkAdapter.recognises(d.MAV_AUTOPILOT_PX4)
    with pytest.raises(ValueError, match="'inav'.*allowed: auto, px4, ardupilot"):
        make_adapter("inav", SETTINGS)


def test_autopilot_key_is_strict(tmp_path):
    data = tomllib.loads((FAILSAFE_DATA / "failsafe.toml").read_text())
    data["link"]["autopilot"] = "betaflight"
    data["airframe"] = str(FAILSAFE_DATA / "airframes" / "paper_x.toml")
    data["control"]["gains"] = str(FAILSAFE_DATA / "controllers" / "reduced_attitude.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text(tomli_w.dumps(data))
    with pytest.raises(ConfigError, match=r"link\.autopilot.*betaflight"):
        load_settings(bad)
    assert SETTINGS.link.autopilot == "auto" and AP_SETTINGS.link.autopilot == "ardupilot"


def test_ardupilot_heartbeat_and_the_scripts_texts_say_whether_the_companion_flies():
    ap = ArduPilotAdapter(AP_SETTINGS)
    armed = d.MAV_MODE_FLAG_SAFETY_ARMED | d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    # ArduCopter RTL is custom_mode 6, PX4's OFFBOARD number: it must never read as the companion flying
    (st,) = ap.decode(wire(d.MAVLink_heartbeat_message(d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_ARDUPILOTMEGA, armed, 6, 4, 3)))
    assert st == Status(True, False, 6, d.MAV_AUTOPILOT_ARDUPILOTMEGA)
    text, st = ap.decode(wire(d.MAVLink_statustext_message(2, b"BRF: engaged by 1/191, checks off", 0, 0)))
    assert isinstance(text, Text) and st == Status(True, True, 6, d.MAV_AUTOPILOT_ARDUPILOTMEGA)
    (st,) = ap.decode(wire(d.MAVLink_heartbeat_message(d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_ARDUPILOTMEGA, armed, 4, 4, 3)))
    assert st.companion and st.mode == 4  # engaged, whatever ArduCopter's own mode underneath
    _, st = ap.decode(wire(d.MAVLink_statustext_message(2, b"BRF: released after 104 ms silence", 0, 0)))
    assert st == Status(True, False, 4, d.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert len(ap.decode(wire(d.MAVLink_statustext_message(4, b"BRF: ignored 3, last from 2/191", 0, 0)))) == 1  # no change


def test_ardupilot_outputs_and_imu_in_si():
    ap = ArduPilotAdapter(AP_SETTINGS)
    (out,) = ap.decode(wire(d.MAVLink_servo_output_raw_message(123_456_789 % 2**32, 0, 1000, 1500, 1642, 2000, 0, 0, 0, 0)))
    assert out == ActuatorOutputs(123.456789, (0.0, 0.5, 0.642, 1.0))
    (imu,) = ap.decode(wire(d.MAVLink_raw_imu_message(54_269_950, 12, -34, -1000, 100, -200, 3000, 0, 0, 0, 0)))
    assert isinstance(imu, Imu) and imu.time_s == pytest.approx(54.26995)
    assert imu.gyro_frd_rad_s == pytest.approx((0.1, -0.2, 3.0))  # mrad/s
    assert imu.specific_force_frd_m_s2 == pytest.approx((0.1176798, -0.3334261, -9.80665))  # mG: at rest z = -g
    (imu,) = ap.decode(wire(d.MAVLink_scaled_imu_message(1500, 0, 0, -1000, 0, 0, 0, 0, 0, 0, 0)))
    assert imu.time_s == 1.5 and imu.specific_force_frd_m_s2[2] == pytest.approx(-9.80665)


def test_ardupilot_esc_telemetry_as_arducopter_sends_it_gives_rpm():
    """ESC_TELEMETRY_1_TO_4 packed by pymavlink's own ardupilotmega dialect (ArduPilot's definition,
    an implementation independent of ours) decodes in the daemon's dialect into the rpm check's
    EscStatus, stamped with the last SERVO_OUTPUT_RAW time; none before the first output."""
    from pymavlink.dialects.v20 import ardupilotmega as apm

    enc = apm.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = apm.MAVLink_esc_telemetry_1_to_4_message([40, 41, 42, 43], [1510, 1508, 1505, 1511], [520, 0, 515, 530],
                                                     [100, 90, 101, 99], [7012, 0, 6950, 7104], [9, 9, 9, 9]).pack(enc)  # fmt: skip
    (m,) = parse_datagram(new_parser(), frame).messages
    assert m.get_type() == "ESC_TELEMETRY_1_TO_4"
    ap = ArduPilotAdapter(AP_SETTINGS)
    assert ap.decode(m) == []  # no output to hold it against yet
    ap.decode(wire(d.MAVLink_servo_output_raw_message(2_000_000, 0, 1500, 1000, 1500, 1500, 0, 0, 0, 0)))
    (esc,) = ap.decode(m)
    assert esc == EscStatus(2.0, 0, (7012, 0, 6950, 7104), pytest.approx((5.2, 0.0, 5.15, 5.3)))
    requested = {f.param1 for f in parse(ap.stream_requests(codec())) if f.get_type() == "COMMAND_LONG" and f.command == 511}
    assert d.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4 in requested


def test_ardupilot_streams_outputs_and_control_request():
    ap, c = ArduPilotAdapter(AP_SETTINGS), codec()
    msgs = parse(ap.stream_requests(c))
    intervals = {
        int(m.param1): m.param2 for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == d.MAV_CMD_SET_MESSAGE_INTERVAL
    }
    rate_us = 1e6 / AP_SETTINGS.control.rate_hz
    for mid in (d.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, d.MAVLINK_MSG_ID_LOCAL_POSITION_NED, d.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
                d.MAVLINK_MSG_ID_RAW_IMU):  # fmt: skip
        assert intervals[mid] == pytest.approx(rate_us)
    assert intervals[d.MAVLINK_MSG_ID_EXTENDED_SYS_STATE] == pytest.approx(1e5)
    assert any(m.get_type() == "PARAM_REQUEST_READ" and m.param_id == "BRF_ENABLE" for m in msgs)  # is the script loaded?
    assert ap.request_control(c) == []  # the script engages on the first command
    (cmd,) = parse(ap.output(c, 54_269_000, (0.0, 0.0, 0.8045, 1.0)))
    # what birotor_failsafe.lua takes: #139 from 1/191, to 1/1, group 0, controls 0..3 = motors 1..4
    assert cmd.get_msgId() == 139 and (cmd.get_srcSystem(), cmd.get_srcComponent()) == (1, 191)
    assert (cmd.target_system, cmd.target_component, cmd.group_mlx) == (1, 1, 0)
    assert cmd.controls[:4] == pytest.approx([0.0, 0.0, 0.8045, 1.0])
    (disarm,) = parse(ap.disarm(c))
    assert disarm.command == d.MAV_CMD_COMPONENT_ARM_DISARM and (disarm.param1, disarm.param2) == (0, 21196)


def _param_value(name: str, value: float):
    return wire(d.MAVLink_param_value_message(name.encode("ascii"), value, d.MAV_PARAM_TYPE_REAL32, 20, 7))


def test_ardupilot_reflex_parameters_come_from_the_airframe_and_are_set_until_echoed():
    """detection.reflex on: the daemon sets the script's BRF_RFX_* from its airframe (paper_x: kT w_max^2 l / I =
    1.8e-5 x 630^2 x 0.21 / 3.4e-3 = 441.26 rad/s^2, 30/50 ms) and the settings, BRF_RFX_EN last; what the vehicle has
    not echoed is set again; once every value is echoed, one ``reflex_configured``.  Off, it only sets BRF_RFX_EN 0."""
    from dataclasses import replace

    from failsafe.model.airframe import load_airframe

    af = load_airframe(FAILSAFE_DATA / "airframes" / "paper_x.toml")
    on = replace(
        AP_SETTINGS, detection=replace(AP_SETTINGS.detection, reflex=replace(AP_SETTINGS.detection.reflex, enabled=True))
    )
    ap, c = make_adapter("ardupilot", on, af), codec()
    sets = [m for m in parse(ap.stream_requests(c)) if m.get_type() == "PARAM_SET"]
    values = {m.param_id: m.param_value for m in sets}
    assert [m.param_id for m in sets][-1] == "BRF_RFX_EN" and values["BRF_RFX_EN"] == 1.0
    assert values["BRF_RFX_ACC"] == pytest.approx(1.8e-5 * 630.0**2 * 0.21 / 3.4e-3, rel=1e-5)
    assert (values["BRF_RFX_TUP"], values["BRF_RFX_TDN"]) == pytest.approx((30.0, 50.0))
    assert values["BRF_RFX_THR"] == pytest.approx(on.detection.reflex.cusum_threshold_s * 1e3)
    assert values["BRF_RFX_DRIFT"] == pytest.approx(on.detection.reflex.cusum_drift)
    assert values["BRF_RFX_HOLD"] == pytest.approx(on.detection.reflex.hold_s * 1e3)
    assert values["BRF_RFX_MINH"] == on.detection.model.min_height_m == 0.5  # the gear's ground reaction is not in the model
    assert all((m.target_system, m.target_component, m.param_type) == (1, 1, d.MAV_PARAM_TYPE_REAL32) for m in sets)
    events = []
    for name, value in values.items():
        if name == "BRF_RFX_TUP":
            continue  # its echo was lost
        (obj,) = ap.decode(_param_value(name, value))  # float32 on the wire
        events += ap.on_param(obj.name, obj.value)
    assert events == []
    (again,) = parse(ap.pending_requests(c))
    assert (again.get_type(), again.param_id, again.param_value) == ("PARAM_SET", "BRF_RFX_TUP", pytest.approx(30.0))
    (obj,) = ap.decode(_param_value("BRF_RFX_TUP", 42.0))  # not the value set: still pending
    assert ap.on_param(obj.name, obj.value) == [] and len(ap.pending_requests(c)) == 1
    (obj,) = ap.decode(_param_value("BRF_RFX_TUP", 30.0))
    (done,) = ap.on_param(obj.name, obj.value)
    assert done.name == "reflex_configured" and done.params["BRF_RFX_ACC"] == pytest.approx(441.26, abs=0.01)
    assert ap.pending_requests(c) == [] and ap.on_param(obj.name, obj.value) == []  # said once
    assert AP_SETTINGS.detection.reflex.enabled is True  # failsafe_ardupilot.toml ships it on
    off = make_adapter(
        "ardupilot", replace(on, detection=replace(on.detection, reflex=replace(on.detection.reflex, enabled=False))), af
    )
    assert [(m.param_id, m.param_value) for m in parse(off.stream_requests(c)) if m.get_type() == "PARAM_SET"] == [
        ("BRF_RFX_EN", 0.0)
    ]
    assert ArduPilotAdapter(on).reflex == {"BRF_RFX_EN": 0.0}  # no airframe to derive the model from


def test_the_reflex_settings_are_checked_by_name(tmp_path):
    data = tomllib.loads((FAILSAFE_DATA / "failsafe_ardupilot.toml").read_text())
    data["airframe"] = str(FAILSAFE_DATA / "airframes" / "paper_x.toml")
    data["control"]["gains"] = str(FAILSAFE_DATA / "controllers" / "reduced_attitude.toml")
    data["detection"]["reflex"] = {"enabled": True, "hold_s": 5.0}
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(data))
    with pytest.raises(ConfigError, match=r"detection\.reflex\.hold_s.*5\.0"):
        load_settings(path)
    data["detection"]["reflex"] = {"enabled": True, "latency": 1}
    path.write_text(tomli_w.dumps(data))
    with pytest.raises(ConfigError, match=r"latency"):
        load_settings(path)


def test_px4_adapter_is_todays_path():
    px4, c = Px4MavlinkAdapter(SETTINGS), codec()
    (mode,) = parse(px4.request_control(c))
    assert mode.command == d.MAV_CMD_DO_SET_MODE and mode.param2 == 6  # PX4's main mode OFFBOARD
    hb = d.MAVLink_heartbeat_message(
        d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_PX4, d.MAV_MODE_FLAG_SAFETY_ARMED, px4_custom_mode(6), 4, 3
    )
    assert px4.decode(wire(hb)) == [Status(True, True, 6, d.MAV_AUTOPILOT_PX4)]
    hb = d.MAVLink_heartbeat_message(
        d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_PX4, d.MAV_MODE_FLAG_SAFETY_ARMED, px4_custom_mode(3), 4, 3
    )
    assert px4.decode(wire(hb)) == [Status(True, False, 3, d.MAV_AUTOPILOT_PX4)]  # POSCTL
    assert px4.refuses(d.MAV_AUTOPILOT_PX4, (1 << 24) | (13 << 16)) is None
    assert "v1.14" in px4.refuses(d.MAV_AUTOPILOT_PX4, (1 << 24) | (14 << 16))
    msgs = parse(px4.stream_requests(c))
    assert any(m.get_type() == "COMMAND_LONG" and m.command == d.MAV_CMD_SET_MESSAGE_INTERVAL
               and int(m.param1) == d.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS for m in msgs)  # fmt: skip


def _vehicle_heartbeats(port: int, autopilot: int, seconds: float, version: int | None = None) -> list:
    """Play an autopilot on loopback: HEARTBEATs to the daemon at 10 Hz (and AUTOPILOT_VERSION with
    ``flight_sw_version``, if given); every frame it sends back."""
    enc = new_encoder(1, 1)
    got = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        s.settimeout(0.05)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            hb = d.MAVLink_heartbeat_message(d.MAV_TYPE_QUADROTOR, autopilot, 0, 0, d.MAV_STATE_STANDBY, 3)
            s.sendto(hb.pack(enc), ("127.0.0.1", port))
            if version is not None:
                av = d.MAVLink_autopilot_version_message(0, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0, [0] * 18)
                s.sendto(av.pack(enc), ("127.0.0.1", port))
            try:
                while True:
                    got += parse_datagram(new_parser(), s.recv(65535)).messages
            except TimeoutError:
                pass
    return got


@pytest.mark.slow  # the real failsafe run process
@pytest.mark.parametrize(("autopilot", "forced", "adapter"), [
    (d.MAV_AUTOPILOT_ARDUPILOTMEGA, None, "ardupilot"),
    (d.MAV_AUTOPILOT_PX4, "ardupilot", "ardupilot"),
])  # fmt: skip
def test_the_daemon_picks_the_adapter_from_the_first_heartbeat_or_keeps_the_forced_one(tmp_path, autopilot, forced, adapter):
    (port,) = free_udp_ports(1)
    daemon = DaemonProcess(port, tmp_path / "d.tlog")
    if forced:
        daemon.cmd += ["--autopilot", forced]
    daemon.start()
    try:
        got = _vehicle_heartbeats(port, autopilot, 1.5)
        if forced is None:
            assert daemon.wait_event("autopilot_identified")["adapter"] == adapter
        else:
            assert daemon.events("started")[0]["autopilot"] == forced and not daemon.events("autopilot_identified")
        intervals = {int(m.param1) for m in got if m.get_type() == "COMMAND_LONG" and m.command == d.MAV_CMD_SET_MESSAGE_INTERVAL}
        assert {d.MAVLINK_MSG_ID_RAW_IMU, d.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, d.MAVLINK_MSG_ID_ATTITUDE_QUATERNION} <= intervals
        assert any(m.get_type() == "PARAM_REQUEST_READ" for m in got)
    finally:
        daemon.stopped()


@pytest.mark.slow  # the real failsafe run process
@pytest.mark.parametrize(("version", "adapter"), [((1, 16, 1), "px4-dds"), ((1, 13, 3), "px4")])
def test_auto_picks_px4_dds_for_a_px4_of_v1_14_or_later_from_its_autopilot_version(tmp_path, version, adapter):
    """link.autopilot = "auto" with a [px4_dds] table (the PX4-DDS config, --autopilot auto): a PX4 HEARTBEAT
    picks today's MAVLink path, then AUTOPILOT_VERSION v1.16.1 (no SET_ACTUATOR_CONTROL_TARGET since v1.14)
    switches to px4-dds, which asks for EKF2_DELAY_MAX; v1.13.3 stays on the MAVLink path."""
    (port,) = free_udp_ports(1)
    daemon = DaemonProcess(port, tmp_path / "d.tlog", config=FAILSAFE_DATA / "failsafe_px4_dds.toml")
    daemon.cmd += ["--autopilot", "auto", "--dds-domain", "231"]  # a domain no PX4 instance of the tests uses
    daemon.start()
    try:
        v = version[0] << 24 | version[1] << 16 | version[2] << 8
        got = _vehicle_heartbeats(port, d.MAV_AUTOPILOT_PX4, 2.0, version=v)
        ids = [e["adapter"] for e in daemon.events("autopilot_identified")]
        assert ids[0] == "px4" and ids[-1] == adapter, ids
        asked = [m for m in got if m.get_type() == "PARAM_REQUEST_READ"]
        if adapter == "px4-dds":
            assert daemon.events("autopilot_identified")[-1]["by"] == "AUTOPILOT_VERSION v1.16.1"
            assert any(str(m.param_id).rstrip("\x00") == "EKF2_DELAY_MAX" for m in asked)
        else:
            assert len(ids) == 1 and daemon.events("overrides_unsupported") == []
    finally:
        daemon.stopped()


def _random_ardupilot_frame(rng) -> object:
    """A well-formed frame of a type the ArduPilot adapter decodes, every field drawn over its whole range (floats
    with NaN and inf among them), STATUSTEXTs with the script's own prefixes among random text."""
    import math

    def u(bits):
        return rng.randrange(0, 2**bits)

    def i(bits):
        return rng.randrange(-(2 ** (bits - 1)), 2 ** (bits - 1))

    def f():
        return rng.choice((math.nan, math.inf, -math.inf, 0.0, 1e38, -1e38, rng.uniform(-1e6, 1e6)))

    kind = rng.randrange(8)
    if kind == 0:
        return d.MAVLink_heartbeat_message(rng.randrange(256), rng.randrange(256), u(8), u(32), u(8), 3)
    if kind == 1:
        return d.MAVLink_esc_telemetry_1_to_4_message(
            *([[u(8) for _ in range(4)]] + [[u(16) for _ in range(4)] for _ in range(5)])
        )
    if kind == 2:
        return d.MAVLink_servo_output_raw_message(u(32), u(8), *(u(16) for _ in range(8)))
    if kind == 3:
        return d.MAVLink_raw_imu_message(u(64), *(i(16) for _ in range(9)))
    if kind == 4:
        return d.MAVLink_scaled_imu_message(u(32), *(i(16) for _ in range(9)))
    if kind == 5:
        name = rng.choice((b"BRF_HZ", b"BRF_TIMEOUT_MS", bytes(rng.randrange(32, 127) for _ in range(rng.randrange(1, 17)))))
        return d.MAVLink_param_value_message(name, f(), d.MAV_PARAM_TYPE_REAL32, u(16), u(16))
    if kind == 6:
        text = rng.choice(("BRF: engaged by 1/191, checks off", "BRF: released after 100 ms silence", "BRF: ", "")) + "".join(
            chr(rng.randrange(32, 127)) for _ in range(rng.randrange(0, 40))
        )
        return d.MAVLink_statustext_message(rng.randrange(256), text[:50].encode())
    return d.MAVLink_attitude_quaternion_message(u(32), f(), f(), f(), f(), f(), f(), f())


@pytest.mark.slow  # about 20 s
def test_the_ardupilot_path_takes_100k_fuzzed_vehicle_frames_without_an_error():
    """Hostile input on the ArduPilot adapter (issue 20): 100,000 well-formed frames of every type it decodes, fields
    over their whole range, from the vehicle's own id into the daemon's policy with the adapter forced: no handler
    error, and every figure the adapter hands on is finite (the policy's own range checks take it from there)."""
    import math
    import random

    from failsafe.control.controllers import load_gains
    from failsafe.daemon import policy as pol
    from failsafe.model.airframe import load_airframe

    rng = random.Random(2020)
    ap = ArduPilotAdapter(AP_SETTINGS)
    s = AP_SETTINGS
    gains = load_gains(s.control.controller, s.path(s.control.gains))
    core = pol.DaemonCore(s, load_airframe(s.path(s.airframe)), gains, now_s=0.0, connect="udpin://127.0.0.1:14541")
    core.start(0.0)
    addr = ("127.0.0.1", 14555)
    n_decoded = 0
    for k in range(100_000):
        msg = _random_ardupilot_frame(rng)
        for obj in ap.decode(wire(msg)):
            n_decoded += 1
            for name in ("fractions", "gyro_frd_rad_s", "specific_force_frd_m_s2"):
                vals = getattr(obj, name, ())
                assert all(math.isfinite(v) for v in vals), (msg, obj)
        core.receive(msg.pack(VEHICLE), addr, k * 0.001)
        if k % 10 == 0:
            core.stream_tick(k * 0.001)
    assert core.counters.get("handler_errors", 0) == 0, core.counters
    assert core.counters["datagrams"] == 100_000 and n_decoded > 50_000
