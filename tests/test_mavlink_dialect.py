"""The project dialect (common + upstream's ESC_INFO / ESC_STATUS) and the small MAVLink helpers."""

import os
import random
import socket
import subprocess
import sys
from pathlib import Path

import pytest

import failsafe.mavlink as fm
from failsafe.mavlink import dialect as d

ROOT = Path(__file__).resolve().parents[1]


def test_esc_info_is_upstreams_field_for_field():
    m = d.MAVLink_esc_info_message
    assert m.id == d.MAVLINK_MSG_ID_ESC_INFO == 290
    assert m.fieldnames == [
        "index",
        "time_usec",
        "counter",
        "count",
        "connection_type",
        "info",
        "failure_flags",
        "error_count",
        "temperature",
    ]
    assert m.fieldtypes == ["uint8_t", "uint64_t", "uint16_t", "uint8_t", "uint8_t", "uint8_t", "uint16_t", "uint32_t", "int16_t"]
    arrays = dict(zip(m.ordered_fieldnames, m.array_lengths))
    assert {k: n for k, n in arrays.items() if n} == {"failure_flags": 4, "error_count": 4, "temperature": 4}
    assert m.fieldenums_by_name == {"connection_type": "ESC_CONNECTION_TYPE", "failure_flags": "ESC_FAILURE_FLAGS"}
    assert m.fieldunits_by_name == {"time_usec": "us", "temperature": "cdegC"}
    assert m.crc_extra == 251  # MAVLINK_MSG_ID_ESC_INFO_CRC in upstream's generated C headers


def test_esc_status_is_upstreams_field_for_field():
    m = d.MAVLink_esc_status_message
    assert m.id == d.MAVLINK_MSG_ID_ESC_STATUS == 291
    assert m.fieldnames == ["index", "time_usec", "rpm", "voltage", "current"]
    assert m.fieldtypes == ["uint8_t", "uint64_t", "int32_t", "float", "float"]
    assert m.fieldunits_by_name == {"time_usec": "us", "rpm": "rpm", "voltage": "V", "current": "A"}
    arrays = dict(zip(m.ordered_fieldnames, m.array_lengths))
    assert {k: n for k, n in arrays.items() if n} == {"rpm": 4, "voltage": 4, "current": 4}
    assert m.crc_extra == 10  # MAVLINK_MSG_ID_ESC_STATUS_CRC upstream


def test_esc_enums_are_upstreams():
    flags = {e.name: v for v, e in d.enums["ESC_FAILURE_FLAGS"].items() if not e.name.endswith("_ENUM_END")}
    assert flags == {
        "ESC_FAILURE_NONE": 0,
        "ESC_FAILURE_OVER_CURRENT": 1,
        "ESC_FAILURE_OVER_VOLTAGE": 2,
        "ESC_FAILURE_OVER_TEMPERATURE": 4,
        "ESC_FAILURE_OVER_RPM": 8,
        "ESC_FAILURE_INCONSISTENT_CMD": 16,
        "ESC_FAILURE_MOTOR_STUCK": 32,
        "ESC_FAILURE_GENERIC": 64,
    }
    conn = {e.name: v for v, e in d.enums["ESC_CONNECTION_TYPE"].items() if not e.name.endswith("_ENUM_END")}
    assert conn == {
        "ESC_CONNECTION_TYPE_PPM": 0,
        "ESC_CONNECTION_TYPE_SERIAL": 1,
        "ESC_CONNECTION_TYPE_ONESHOT": 2,
        "ESC_CONNECTION_TYPE_I2C": 3,
        "ESC_CONNECTION_TYPE_CAN": 4,
        "ESC_CONNECTION_TYPE_DSHOT": 5,
    }


def test_round_trip_and_common_messages_present():
    enc, parser = fm.new_encoder(1, 1), fm.new_parser()
    msg = d.MAVLink_esc_info_message(0, 123456, 7, 4, 5, 0b1101, [0, 64, 0, 0], [0, 1, 0, 0], [3500, 3500, 32767, -100])
    res = fm.parse_datagram(parser, bytes(msg.pack(enc)))
    (got,) = res.messages
    assert (got.info, got.failure_flags, got.error_count, got.temperature) == (
        0b1101,
        [0, 64, 0, 0],
        [0, 1, 0, 0],
        [3500, 3500, 32767, -100],
    )
    for name in ("HEARTBEAT", "SET_ACTUATOR_CONTROL_TARGET", "HIGHRES_IMU", "ACTUATOR_OUTPUT_STATUS", "EXTENDED_SYS_STATE"):
        assert hasattr(d, f"MAVLINK_MSG_ID_{name}")


def test_generated_module_lives_in_the_repo_and_mavlink2_is_set():
    assert Path(d.__file__).resolve() == ROOT / "failsafe" / "mavlink" / "birotor.py"
    assert "site-packages" not in d.__file__
    assert os.environ.get("MAVLINK20") == "1"
    assert d.WIRE_PROTOCOL_VERSION == "2.0"
    head = (ROOT / "failsafe" / "mavlink" / "birotor.py").read_text()[:600]
    assert "python -m failsafe.mavlink.regen" in head


def test_checked_in_module_is_what_mavgen_generates():
    res = subprocess.run(
        [sys.executable, "-m", "failsafe.mavlink.regen", "--check"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert "up to date" in res.stdout


def test_parse_datagram_counts_what_it_drops():
    enc, parser = fm.new_encoder(1, 191), fm.new_parser()
    hb = bytes(d.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(enc))
    ts = bytes(d.MAVLink_timesync_message(0, 5).pack(enc))
    assert [m.get_type() for m in fm.parse_datagram(parser, hb + ts).messages] == ["HEARTBEAT", "TIMESYNC"]
    bad_crc = bytearray(hb)
    bad_crc[-1] ^= 0xFF
    r = fm.parse_datagram(parser, bytes(bad_crc))
    assert (r.messages, r.bad) == ([], 1)
    r = fm.parse_datagram(parser, hb[:-3])  # truncated: must not swallow the next datagram
    assert (r.messages, r.bad) == ([], 1)
    assert len(fm.parse_datagram(parser, ts).messages) == 1
    v1 = d.MAVLink(None, 1, 1)
    v1_frame = bytes(d.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(v1, force_mavlink1=True))
    r = fm.parse_datagram(parser, v1_frame)
    assert (r.messages, r.bad) == ([], 1)
    unknown = bytearray(ts)
    unknown[7] = 0xEE  # message id 0x0000EE... not in the dialect; the CRC cannot be checked
    r = fm.parse_datagram(parser, bytes(unknown))
    assert r.messages == [] and r.unknown + r.bad == 1
    rng = random.Random(1)
    for _ in range(3000):
        junk = bytes(rng.randrange(256) for _ in range(rng.randrange(300)))
        r = fm.parse_datagram(parser, rng.choice([b"", b"\xfd", b"\xfe"]) + junk)
        assert isinstance(r.messages, list)


def test_px4_custom_mode_encoding():
    assert fm.px4_custom_mode(fm.PX4_MAIN_MODE["OFFBOARD"]) == 6 << 16
    loiter = fm.px4_custom_mode(fm.PX4_MAIN_MODE["AUTO"], fm.PX4_AUTO_SUB_MODE["LOITER"])
    assert loiter == (4 << 16) | (3 << 24)
    assert fm.px4_mode_from_custom(loiter) == (4, 3)


def test_bind_udp_refuses_a_taken_port_and_never_reuses():
    a = fm.bind_udp("127.0.0.1", 0, "onboard link")
    try:
        assert a.getsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR) == 0
        port = a.getsockname()[1]
        with pytest.raises(fm.PortInUseError, match=f"onboard link: UDP port 127.0.0.1:{port} is already in use"):
            fm.bind_udp("127.0.0.1", port, "onboard link")
    finally:
        a.close()


@pytest.mark.parametrize(
    "text, expect",
    [("127.0.0.1:14540", ("127.0.0.1", 14540)), (":18570", ("127.0.0.1", 18570)), ("14550", ("127.0.0.1", 14550))],
)
def test_parse_host_port(text, expect):
    assert fm.parse_host_port(text, "--x") == expect


def test_parse_host_port_errors():
    with pytest.raises(ValueError, match=r"--gcs-remote = '127.0.0.1:0': port 0 is out of range \(allowed: 1..65535\)"):
        fm.parse_host_port("127.0.0.1:0", "--gcs-remote")
    with pytest.raises(ValueError, match=r"is not HOST:PORT"):
        fm.parse_host_port("localhost:abc", "--gcs-remote")
