"""``sitl run`` as a real process over loopback UDP, driven with pymavlink (the generated dialect):
identity and telemetry rates, commands and their ACKs, parameters, failure injection,
overrides and their timeout, ports, signals and CLI errors."""

import collections
import json
import math
import signal
import socket
import subprocess
import sys
import time

import pytest

from failsafe.mavlink import PX4_AUTO_SUB_MODE, PX4_MAIN_MODE, dialect, px4_custom_mode
from sitl import cli

from .sitl_proc import ROOT, MavClient, SitlProcess, ideal_config, statustexts

d = dialect
pytestmark = pytest.mark.slow

HOLD = px4_custom_mode(PX4_MAIN_MODE["AUTO"], PX4_AUTO_SUB_MODE["LOITER"])
OFFBOARD = px4_custom_mode(PX4_MAIN_MODE["OFFBOARD"])


@pytest.fixture(scope="module")
def ground_sitl():
    gcs, onboard = MavClient(245, 190), MavClient(1, 191)
    sitl = SitlProcess(onboard_remote=onboard.port, gcs_remote=gcs.port)
    try:
        sitl.start()
        gcs.connect(sitl.gcs_port)
        onboard.connect(sitl.onboard_port)
        yield sitl, gcs, onboard
    finally:
        rc = sitl.stop()
        gcs.close()
        onboard.close()
    assert rc == 0, sitl.log_text()


@pytest.mark.exclusive  # real time: its timing must not share the cores with another test
def test_identity_and_telemetry_rates(ground_sitl):
    sitl, gcs, onboard = ground_sitl
    gcs.drain()
    msgs = gcs.collect(3.0)
    by_type = collections.defaultdict(list)
    for m in msgs:
        by_type[m.get_type()].append(m)
    hb = by_type["HEARTBEAT"][-1]
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert (hb.type, hb.autopilot) == (d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_PX4)
    assert hb.base_mode & d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & d.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == HOLD
    # rates over the sim time covered (timestamps are sim time)
    imu = by_type["HIGHRES_IMU"]
    span_s = (imu[-1].time_usec - imu[0].time_usec) / 1e6
    assert span_s > 2.0
    assert all(m.time_usec % 10_000 == 0 for m in imu)
    for name, hz in [
        ("ATTITUDE", 100),
        ("ATTITUDE_QUATERNION", 100),
        ("LOCAL_POSITION_NED", 100),
        ("HIGHRES_IMU", 100),
        ("ESC_STATUS", 100),
        ("ESC_INFO", 10),
        ("GLOBAL_POSITION_INT", 10),
        ("ACTUATOR_OUTPUT_STATUS", 10),
        ("SYS_STATUS", 2),
        ("EXTENDED_SYS_STATE", 2),
        ("HEARTBEAT", 1),
        ("HOME_POSITION", 1),
    ]:
        n = len(by_type[name])
        assert abs(n - hz * span_s) <= max(2, 0.05 * hz * span_s), (name, n, span_s)
    ext = by_type["EXTENDED_SYS_STATE"][-1]
    assert ext.landed_state == d.MAV_LANDED_STATE_ON_GROUND
    esc = by_type["ESC_INFO"][-1]
    assert (esc.count, esc.info, esc.failure_flags) == (4, 0b1111, [0, 0, 0, 0])
    # resting on the ground: LOCAL_POSITION_NED z is the CoM height, GLOBAL_POSITION_INT relative altitude ~0
    assert by_type["LOCAL_POSITION_NED"][-1].z == pytest.approx(-0.095, abs=0.03)
    assert abs(by_type["GLOBAL_POSITION_INT"][-1].relative_alt) < 30
    # the onboard link streams too
    onboard.drain()
    assert {m.get_type() for m in onboard.collect(0.5)} >= {"HIGHRES_IMU", "ESC_STATUS", "ATTITUDE", "LOCAL_POSITION_NED"}


def test_commands_are_acked_to_the_sender(ground_sitl):
    _, gcs, _ = ground_sitl
    seen = []
    ack = gcs.command(d.MAV_CMD_REQUEST_MESSAGE, d.MAVLINK_MSG_ID_AUTOPILOT_VERSION, seen=seen)
    assert ack.result == d.MAV_RESULT_ACCEPTED
    assert (ack.target_system, ack.target_component) == (245, 190)
    av = gcs.wait("AUTOPILOT_VERSION", timeout=1.0)
    assert av.capabilities & d.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert gcs.command(d.MAV_CMD_REQUEST_MESSAGE, d.MAVLINK_MSG_ID_HOME_POSITION).result == d.MAV_RESULT_ACCEPTED
    home = gcs.wait("HOME_POSITION", timeout=1.0)
    assert home.latitude == pytest.approx(473977420, abs=2) and home.longitude == pytest.approx(85455940, abs=2)
    # COMMAND_INT is handled too
    gcs.send(drain=True, msg=d.MAVLink_command_int_message(1, 1, 0, d.MAV_CMD_REQUEST_MESSAGE, 0, 0, 242, 0, 0, 0, 0, 0, 0))
    assert gcs.wait("COMMAND_ACK", lambda m: m.command == d.MAV_CMD_REQUEST_MESSAGE).result == d.MAV_RESULT_ACCEPTED
    # a command for another system is not ours: no ACK
    gcs.send(d.MAVLink_command_long_message(7, 1, d.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    with pytest.raises(AssertionError):
        gcs.wait("COMMAND_ACK", lambda m: m.command == d.MAV_CMD_COMPONENT_ARM_DISARM, timeout=0.5)


@pytest.mark.parametrize(
    "command, params, result, text",
    [
        (d.MAV_CMD_COMPONENT_ARM_DISARM, (0.5,), d.MAV_RESULT_DENIED, "param1 = 0.5"),
        (d.MAV_CMD_INJECT_FAILURE, (101, 1, 1), d.MAV_RESULT_DENIED, "SYS_FAILURE_EN = 0"),
        (d.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 5000.0), d.MAV_RESULT_DENIED, "Takeoff denied"),
        (d.MAV_CMD_DO_SET_MODE, (1, 2, 0), d.MAV_RESULT_DENIED, "not supported"),
        (d.MAV_CMD_DO_SET_MODE, (1, 6, 0), d.MAV_RESULT_DENIED, "OFFBOARD denied"),
        (d.MAV_CMD_SET_MESSAGE_INTERVAL, (30, -5), d.MAV_RESULT_DENIED, "Message interval denied"),
        (d.MAV_CMD_SET_MESSAGE_INTERVAL, (9999, 1e5), d.MAV_RESULT_UNSUPPORTED, "not streamed"),
        (d.MAV_CMD_REQUEST_MESSAGE, (-3,), d.MAV_RESULT_DENIED, "Request message denied"),
        (d.MAV_CMD_REQUEST_MESSAGE, (9999,), d.MAV_RESULT_UNSUPPORTED, "Request message 9999 unsupported"),
        (31000, (), d.MAV_RESULT_UNSUPPORTED, "Command 31000 unsupported"),
    ],
)
def test_bad_commands_are_refused_with_a_reason(ground_sitl, command, params, result, text):
    _, gcs, _ = ground_sitl
    seen = []
    ack = gcs.command(command, *params, seen=seen)
    assert ack.result == result
    seen += gcs.collect(0.3)
    assert any(text in t for t in statustexts(seen)), statustexts(seen)


def param_value(msg):
    if msg.param_type == d.MAV_PARAM_TYPE_INT32:  # PX4 bytewise encoding
        import struct

        return struct.unpack("<i", struct.pack("<f", msg.param_value))[0]
    return msg.param_value


def test_parameter_protocol(ground_sitl):
    _, gcs, _ = ground_sitl
    gcs.send(drain=True, msg=d.MAVLink_param_request_list_message(1, 1))
    values = {}
    end = time.monotonic() + 2.0
    while len(values) < 10 and time.monotonic() < end:
        for m in gcs.recv(0.2):
            if m.get_type() == "PARAM_VALUE":
                values[m.param_id] = (param_value(m), m.param_count)
    assert {k: v[0] for k, v in values.items()} == pytest.approx(
        {"SYS_FAILURE_EN": 0, "MIS_TAKEOFF_ALT": 2.5, "COM_OF_LOSS_T": 1.0, "MPC_TKO_SPEED": 1.5, "MPC_LAND_SPEED": 0.7,
         "COM_DISARM_LAND": 2.0, **{f"SIM_MOT{n}_THRUST": 1.0 for n in range(1, 5)}}
    )  # fmt: skip
    assert {v[1] for v in values.values()} == {10}
    gcs.send(drain=True, msg=d.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 4.0, d.MAV_PARAM_TYPE_REAL32))
    assert gcs.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT").param_value == 4.0
    seen = []
    gcs.send(drain=True, msg=d.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 500.0, d.MAV_PARAM_TYPE_REAL32))
    assert gcs.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", seen=seen).param_value == 4.0  # unchanged
    seen += gcs.collect(0.2)
    assert any("MIS_TAKEOFF_ALT = 500.0 out of range (allowed: 0.5..100 m)" in t for t in statustexts(seen))
    gcs.send(drain=True, msg=d.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))
    assert gcs.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT").param_value == 4.0
    gcs.send(drain=True, msg=d.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 2.5, d.MAV_PARAM_TYPE_REAL32))
    gcs.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT" and m.param_value == 2.5)


def test_set_message_interval_is_per_link(ground_sitl):
    _, gcs, onboard = ground_sitl
    assert gcs.command(d.MAV_CMD_SET_MESSAGE_INTERVAL, d.MAVLINK_MSG_ID_ATTITUDE, 1e5).result == d.MAV_RESULT_ACCEPTED
    try:
        gcs.drain()
        onboard.drain()
        g = [m for m in gcs.collect(1.0) if m.get_type() == "ATTITUDE"]
        o = [m for m in onboard.collect(1.0) if m.get_type() == "ATTITUDE"]
        assert 8 <= len(g) <= 12
        assert len(o) >= 90
    finally:
        assert gcs.command(d.MAV_CMD_SET_MESSAGE_INTERVAL, d.MAVLINK_MSG_ID_ATTITUDE, 0).result == d.MAV_RESULT_ACCEPTED


def test_failure_injection_esc_info_at_once_and_arming_refused(ground_sitl):
    _, gcs, _ = ground_sitl
    gcs.send(
        drain=True, msg=d.MAVLink_param_set_message(1, 1, b"SYS_FAILURE_EN", 1.4e-45, d.MAV_PARAM_TYPE_INT32)
    )  # int 1, bytewise
    gcs.wait("PARAM_VALUE", lambda m: m.param_id == "SYS_FAILURE_EN" and param_value(m) == 1)
    try:
        seen = []
        ack = gcs.command(d.MAV_CMD_INJECT_FAILURE, 101, 1, 2, seen=seen)
        assert ack.result == d.MAV_RESULT_ACCEPTED
        after = []
        gcs.wait("ESC_STATUS", seen=after)
        flagged = [m for m in after if m.get_type() == "ESC_INFO" and m.failure_flags[1] == d.ESC_FAILURE_GENERIC]
        assert flagged, "ESC_INFO did not come before the next ESC_STATUS"
        assert flagged[0].info == 0b1101
        status = gcs.wait("ESC_STATUS", timeout=1.0)
        assert status.rpm[1] == 0
        seen = []
        ack = gcs.command(d.MAV_CMD_COMPONENT_ARM_DISARM, 1, seen=seen)
        assert ack.result == d.MAV_RESULT_DENIED
        seen += gcs.collect(0.2)
        assert any("Arming denied: motor 2 failed" in t for t in statustexts(seen))
    finally:
        assert gcs.command(d.MAV_CMD_INJECT_FAILURE, 101, 0, 0).result == d.MAV_RESULT_ACCEPTED
        gcs.send(drain=True, msg=d.MAVLink_param_set_message(1, 1, b"SYS_FAILURE_EN", 0.0, d.MAV_PARAM_TYPE_INT32))
        gcs.wait("PARAM_VALUE", lambda m: m.param_id == "SYS_FAILURE_EN" and param_value(m) == 0)


@pytest.mark.exclusive  # real time: its timing must not share the cores with another test
def test_overrides_only_from_the_companion_in_offboard_and_timeout(tmp_path):
    gcs, comp, intruder = MavClient(245, 190), MavClient(1, 191), MavClient(1, 200)
    report = tmp_path / "report.json"
    sitl = SitlProcess(
        "--start",
        "sitl/data/starts/hover.toml",
        "--report",
        str(report),
        onboard_remote=comp.port,
        gcs_remote=gcs.port,
        config=ideal_config(tmp_path),  # ESC_STATUS rpm checked exactly
    )
    try:
        sitl.start()
        for c, port in ((gcs, sitl.gcs_port), (comp, sitl.onboard_port), (intruder, sitl.onboard_port)):
            c.connect(port)
        comp.heartbeat()
        sitl.wait_for(r"companion 1/191 accepted", 5.0)
        intruder.heartbeat()
        # hover with a little yaw torque: opposite motors (1, 2) and (3, 4) of the X frame share a value
        u = 404.5 / 630.0
        hi, lo = round(u + 0.01, 4), round(u - 0.01, 4)

        def override(client, values, t_us=0):
            client.send(d.MAVLink_set_actuator_control_target_message(t_us, 0, 1, 1, list(values) + [0.0] * 4))

        # not in OFFBOARD: stored, not applied; from others: rejected
        for _ in range(5):
            override(comp, [hi, hi, lo, lo])
            override(gcs, [0.9] * 4)
            override(intruder, [0.8] * 4)
            time.sleep(0.02)
        assert comp.command(d.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == d.MAV_RESULT_ACCEPTED
        bad_values = ([math.nan, u, u, u], [u, 1.5, u, u], [u, u, -0.2, u])
        esc_rpm = []
        outputs = []
        modes = []
        t_end = time.monotonic() + 1.5
        k = 0
        while time.monotonic() < t_end:
            override(comp, [hi, hi, lo, lo])
            override(comp, bad_values[k % 3])
            override(gcs, [0.9] * 4)
            override(intruder, [0.8] * 4)
            k += 1
            for m in comp.collect(0.02):
                if m.get_type() == "ACTUATOR_OUTPUT_STATUS":
                    outputs.append(tuple(round(a, 5) for a in m.actuator[:4]))
                elif m.get_type() == "HEARTBEAT":
                    modes.append(m.custom_mode)
                elif m.get_type() == "ESC_STATUS":
                    esc_rpm.append(m.rpm)
        assert OFFBOARD in modes
        assert outputs and set(outputs[2:]) == {(hi, hi, lo, lo)}  # the invalid values were never applied
        rpm = [round(f * 630.0 * 60 / (2 * math.pi)) for f in (hi, hi, lo, lo)]
        assert esc_rpm[-1] == rpm
        # the stream stops: motors cut, OFFBOARD left, both reported
        seen = []
        comp.wait("STATUSTEXT", lambda m: m.text.startswith("Offboard override stream lost"), timeout=2.0, seen=seen)
        hb = comp.wait("HEARTBEAT", timeout=2.0)
        assert hb.custom_mode != OFFBOARD and not hb.base_mode & d.MAV_MODE_FLAG_SAFETY_ARMED
        comp.wait("STATUSTEXT", lambda m: m.text.startswith("Touchdown: crashed"), timeout=5.0)
    finally:
        rc = sitl.stop()
        for c in (gcs, comp, intruder):
            c.close()
    assert rc == 0
    rep = json.loads(report.read_text())
    # every override was counted: k valid ones applied, k invalid ones rejected, 5 stored before OFFBOARD
    assert rep["overrides"] == {"overrides_applied": k, "overrides_stored": 5, "overrides_invalid": k}
    assert rep["runtime"]["overrides_rejected_source"] == 2 * (5 + k)
    assert rep["outcome"] == "crashed"
    assert "stopped (SIGTERM)" in sitl.log_text()


def test_in_air_failed_start_is_frozen_until_the_companion_overrides():
    """Real time: the companion's HEARTBEAT alone does not release a frozen in-air start (the
    vehicle would fall while the daemon has not yet seen a sample); its first override does."""
    comp = MavClient(1, 191)
    sitl = SitlProcess("--start", "sitl/data/starts/motor1_failed.toml", onboard_remote=comp.port, gcs_remote=1)
    try:
        sitl.start()
        comp.connect(sitl.onboard_port)
        frozen = [m for m in comp.collect(0.6) if m.get_type() == "HIGHRES_IMU"]
        assert len(frozen) >= 3 and {m.time_usec for m in frozen} == {0}
        info = comp.wait("ESC_INFO", timeout=1.0)
        assert info.failure_flags[0] == d.ESC_FAILURE_GENERIC and info.info == 0b1110
        comp.heartbeat()
        still = [m for m in comp.collect(0.4) if m.get_type() == "HIGHRES_IMU"]
        assert still and {m.time_usec for m in still} == {0}  # heard, not released
        comp.send(d.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.0, 0.6, 0.0, 0.6, 0.0, 0.0, 0.0, 0.0]))
        sitl.wait_for("frozen start released", 5.0)
        comp.drain()
        running = [m.time_usec for m in comp.collect(0.5) if m.get_type() == "HIGHRES_IMU"]
        assert len(running) > 30 and running == sorted(running) and running[-1] > 0
    finally:
        rc = sitl.stop()
        comp.close()
    assert rc == 0


def test_refuses_to_start_on_a_taken_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        res = subprocess.run(
            [sys.executable, "-m", "sitl", "run", "--gcs-bind", f"127.0.0.1:{port}", "--onboard-bind", "127.0.0.1:0"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert res.returncode == 2
    assert f"gcs link: UDP port 127.0.0.1:{port} is already in use" in res.stderr


def test_sigint_stops_cleanly(tmp_path):
    report = tmp_path / "r.json"
    sitl = SitlProcess("--report", str(report), onboard_remote=1, gcs_remote=1)
    try:
        sitl.start()
        time.sleep(0.3)
        sitl.proc.send_signal(signal.SIGINT)
        sitl.proc.wait(10)
    finally:
        rc = sitl.stop()
    assert rc == 130  # Ctrl-C: the shell's convention (128 + SIGINT); SIGTERM exits 0
    assert "stopped (SIGINT)" in sitl.log_text()
    assert json.loads(report.read_text())["runtime"]["stop_reason"] == "SIGINT"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--speed", "0"], "--speed: speed = 0.0 is out of range (allowed: > 0 and <= 1000)"),
        (["--speed", "fast"], "--speed: speed = 'fast' is not a number"),
        (["--lockstep", "--speed", "2"], "real-time mode only"),
        (["--seed", "-1"], "argument --seed: -1 is out of range (allowed: 0..4294967295)"),
        (["--duration", "-3"], "--duration: duration = -3.0 is out of range"),
        (["--gcs-bind", "127.0.0.1:70000"], "--gcs-bind = '127.0.0.1:70000': port 70000 is out of range (allowed: 0..65535)"),
        (["--param", "COM_OF_LOSS_T=100"], "params.COM_OF_LOSS_T = 100.0 is out of range (allowed: >= 0.0 and <= 60.0, in s)"),
        (["--config", "nope.toml"], "nope.toml: <file> = 'nope.toml' does not exist"),
    ],
)
def test_cli_errors_name_the_value_and_range(argv, message, capsys):
    try:
        rc = cli.main(["run", *argv])
    except SystemExit as exc:  # argparse itself refuses a flag's type (--seed)
        rc = exc.code
    assert rc == 2
    assert message in capsys.readouterr().err


def test_without_esc_telemetry_no_esc_message_and_no_failure_told(tmp_path):
    """esc.telemetry = "none" (PWM ESCs): no ESC_INFO/ESC_STATUS, requests for them refused, and a
    dead motor goes unreported (no STATUSTEXT, SYS_STATUS keeps the motor outputs healthy)."""
    import tomllib

    import tomli_w

    cfg = tomllib.loads(ideal_config(tmp_path).read_text())
    cfg["esc"]["telemetry"] = "none"
    path = tmp_path / "no_esc.toml"
    path.write_text(tomli_w.dumps(cfg))
    gcs = MavClient(245, 190)
    sitl = SitlProcess(
        "--start",
        "sitl/data/starts/hover.toml",
        "--param",
        "SYS_FAILURE_EN=1",
        onboard_remote=1,
        gcs_remote=gcs.port,
        config=path,
    )
    try:
        sitl.start()
        gcs.connect(sitl.gcs_port)
        for mid in (d.MAVLINK_MSG_ID_ESC_STATUS, d.MAVLINK_MSG_ID_ESC_INFO):
            ack = gcs.command(d.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 10_000)
            assert ack.result == d.MAV_RESULT_UNSUPPORTED
            assert gcs.command(d.MAV_CMD_REQUEST_MESSAGE, mid).result == d.MAV_RESULT_UNSUPPORTED
        assert gcs.command(d.MAV_CMD_INJECT_FAILURE, 101, 1, 2).result == d.MAV_RESULT_ACCEPTED
        seen = gcs.collect(1.0)
        types = {m.get_type() for m in seen}
        assert "HIGHRES_IMU" in types and "SYS_STATUS" in types
        assert not types & {"ESC_STATUS", "ESC_INFO"}
        assert not any("ESC" in t for t in statustexts(seen))
        sys_status = [m for m in seen if m.get_type() == "SYS_STATUS"][-1]
        assert sys_status.onboard_control_sensors_health & d.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    finally:
        rc = sitl.stop()
        gcs.close()
    assert rc == 0
    assert "Motor 2: off (injected)" in sitl.log_text()


@pytest.mark.exclusive  # real time: its timing must not share the cores with another test
def test_real_time_catch_up_after_a_stall_keeps_the_override_stream(tmp_path):
    """A 0.22 s stall of the SITL (below realtime_max_lag_s, so it catches up in a burst) while the
    companion streams overrides: the burst serves the sockets between ticks and the stream's
    loss is judged on the wall clock, so OFFBOARD holds (before, the burst ran ~22 ticks on one
    stale override and its sim-time loss timer cut the motors)."""
    import os
    import signal as sig

    comp = MavClient(1, 191)
    sitl = SitlProcess(
        "--start", "sitl/data/starts/hover.toml", onboard_remote=comp.port, gcs_remote=1, config=ideal_config(tmp_path)
    )
    u = [404.5 / 630.0] * 4 + [0.0] * 4
    try:
        sitl.start()
        comp.connect(sitl.onboard_port)
        comp.heartbeat()
        sitl.wait_for(r"companion 1/191 accepted", 5.0)
        comp.send(d.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, u))
        assert comp.command(d.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == d.MAV_RESULT_ACCEPTED
        t0 = time.monotonic()
        stopped = resumed = False
        modes_after = []
        while (t := time.monotonic() - t0) < 2.5:
            comp.send(d.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, u))
            if t > 0.5 and not stopped:
                os.kill(sitl.proc.pid, sig.SIGSTOP)
                stopped = True
            elif t > 0.72 and not resumed:
                os.kill(sitl.proc.pid, sig.SIGCONT)
                resumed = True
            for m in comp.recv(0.01):
                if m.get_type() == "HEARTBEAT" and t > 1.0:
                    modes_after.append(m.custom_mode)
        log_while_streaming = sitl.log_text()
    finally:
        rc = sitl.stop()
        comp.close()
    assert rc == 0
    assert modes_after and set(modes_after) == {OFFBOARD}
    assert "override stream lost" not in log_while_streaming
