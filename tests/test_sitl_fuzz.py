"""Bad input: 10,000 random datagrams and 10,000 mutated valid frames at each port (plus
valid frames with random field values) leave the SITL serving telemetry at the
configured rates, and every bad frame is counted, never acted on."""

import collections
import json
import math
import random
import time

import pytest

from failsafe.mavlink import dialect

from .sitl_proc import MavClient, SitlProcess

d = dialect
pytestmark = pytest.mark.slow

N_RANDOM = 10_000
N_MUTATED = 10_000
N_FIELDS = 2_000


def valid_frames(rng: random.Random) -> list[bytes]:
    """A corpus of well-formed MAVLink 2 frames of the kinds the SITL handles."""
    enc = d.MAVLink(None, srcSystem=1, srcComponent=191)
    msgs = [
        d.MAVLink_heartbeat_message(d.MAV_TYPE_ONBOARD_CONTROLLER, d.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3),
        d.MAVLink_command_long_message(1, 1, d.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
        d.MAVLink_command_long_message(1, 1, d.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0),
        d.MAVLink_command_long_message(1, 1, d.MAV_CMD_INJECT_FAILURE, 0, 101, 1, 1, 0, 0, 0, 0),
        d.MAVLink_command_int_message(1, 1, 0, d.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0, 5.0),
        d.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 3.0, d.MAV_PARAM_TYPE_REAL32),
        d.MAVLink_param_request_read_message(1, 1, b"SYS_FAILURE_EN", -1),
        d.MAVLink_param_request_list_message(1, 1),
        d.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.5] * 8),
        d.MAVLink_timesync_message(0, 12345),
        d.MAVLink_statustext_message(6, b"hello", 0, 0),
    ]
    out = []
    for m in msgs:
        out.append(bytes(m.pack(enc)))
        enc.seq = (enc.seq + 1) % 256
    return out


def mutate(rng: random.Random, frame: bytes) -> bytes:
    b = bytearray(frame)
    kind = rng.randrange(5)
    if kind == 0:  # flip some bytes
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
    elif kind == 1:  # truncate
        b = b[: rng.randrange(1, len(b))]
    elif kind == 2:  # trailing garbage or a second, broken frame
        b += bytes(rng.randrange(256) for _ in range(rng.randint(1, 40)))
    elif kind == 3:  # corrupt the header (length, flags, ids)
        b[rng.randrange(1, min(10, len(b)))] = rng.randrange(256)
    else:  # two frames, one cut short
        b = b + b[: rng.randrange(1, len(b))]
    return bytes(b)


def random_field_frames(rng: random.Random, n: int) -> list[bytes]:
    """Valid frames (good CRC) with random values: every one must be validated, none may crash the SITL."""
    enc = d.MAVLink(None, srcSystem=rng.randrange(256), srcComponent=rng.randrange(256))

    def f():
        return rng.choice([math.nan, math.inf, -math.inf, 0.0, -1.0, 1e30, rng.uniform(-1e6, 1e6), rng.uniform(-2, 2)])

    out = []
    for _ in range(n):
        k = rng.randrange(6)
        if k == 0:
            cmd = rng.choice([rng.randrange(65536), 400, 22, 21, 176, 420, 512, 520])
            if cmd == d.MAV_CMD_SET_MESSAGE_INTERVAL:
                cmd = 31000  # random stream-rate changes would legitimately change the rates
            m = d.MAVLink_command_long_message(rng.choice([0, 1]), rng.choice([0, 1]), cmd, 0, f(), f(), f(), f(), f(), f(), f())
        elif k == 1:
            m = d.MAVLink_set_actuator_control_target_message(
                rng.randrange(2**40), rng.randrange(4), 1, 1, [f() for _ in range(8)]
            )
        elif k == 2:
            name = rng.choice([b"SYS_FAILURE_EN", b"COM_OF_LOSS_T", b"X" * 16, bytes(rng.randrange(256) for _ in range(16))])
            m = d.MAVLink_param_set_message(1, 1, name, f(), rng.randrange(12))
        elif k == 3:
            m = d.MAVLink_timesync_message(rng.choice([0, rng.randrange(-(2**62), 2**62)]), rng.randrange(-(2**62), 2**62))
        elif k == 4:
            m = d.MAVLink_param_request_read_message(
                1, 1, bytes(rng.randrange(256) for _ in range(16)), rng.randrange(-32768, 32767)
            )
        else:
            m = d.MAVLink_command_int_message(
                1, 1, rng.randrange(256), rng.randrange(65536) or 22, 0, 0, f(), f(), f(), f(), 0, 0, f()
            )
        out.append(bytes(m.pack(enc)))
        enc.seq = (enc.seq + 1) % 256
    return out


def rates(msgs, names):
    by = collections.Counter(m.get_type() for m in msgs)
    imu = [m.time_usec for m in msgs if m.get_type() == "HIGHRES_IMU"]
    span = (imu[-1] - imu[0]) / 1e6 if len(imu) > 1 else 0.0
    return {n: by[n] / span for n in names}, span


@pytest.mark.exclusive  # real time: its timing must not share the cores with another test
def test_hostile_input_leaves_telemetry_at_configured_rates(tmp_path):
    rng = random.Random(20260101)
    gcs = MavClient(245, 190)
    onboard = MavClient(1, 191)
    fuzzer = MavClient(66, 66)
    report = tmp_path / "report.json"
    sitl = SitlProcess("--report", str(report), onboard_remote=onboard.port, gcs_remote=gcs.port)
    corpus = valid_frames(rng)
    payloads = []
    for _ in range(N_RANDOM):
        n = rng.randrange(0, 300)
        head = rng.choice([b"", b"\xfd", b"\xfe"])
        payloads.append(head + bytes(rng.randrange(256) for _ in range(n)))
    for _ in range(N_MUTATED):
        payloads.append(mutate(rng, rng.choice(corpus)))
    payloads += random_field_frames(rng, N_FIELDS)
    rng.shuffle(payloads)
    expected = {"HIGHRES_IMU": 100, "ATTITUDE": 100, "ESC_STATUS": 100, "ESC_INFO": 10, "SYS_STATUS": 2, "HEARTBEAT": 1}
    try:
        sitl.start()
        gcs.connect(sitl.gcs_port)
        onboard.connect(sitl.onboard_port)
        t0 = time.monotonic()
        for i, p in enumerate(payloads):
            for port in (sitl.onboard_port, sitl.gcs_port):
                fuzzer.send_raw(p, port)
            if i % 100 == 99:
                time.sleep(0.01)  # ~10,000 datagrams/s per port, so that the SITL reads them rather than the kernel dropping them
        fuzz_s = time.monotonic() - t0
        assert sitl.proc.poll() is None, sitl.log_text()
        time.sleep(0.3)
        gcs.drain()
        got, span = rates(gcs.collect(3.0), expected)
        assert span > 2.5
        for name, hz in expected.items():
            tol = max(0.1 * hz, 1.5 / span)
            assert abs(got[name] - hz) <= tol, (name, got[name], hz, got)
        onboard.drain()
        got_onboard, _ = rates(onboard.collect(1.0), ["HIGHRES_IMU"])
        assert got_onboard["HIGHRES_IMU"] == pytest.approx(100, rel=0.1)
    finally:
        rc = sitl.stop()
        for c in (gcs, onboard, fuzzer):
            c.close()
    assert rc == 0, sitl.log_text()
    rep = json.loads(report.read_text())["runtime"]
    for link in ("onboard", "gcs"):
        s = rep["links"][link]
        # most datagrams were read (not dropped by the kernel), most of them were bad and counted
        assert s["datagrams"] > 0.5 * len(payloads), (link, s, fuzz_s)
        assert s["bad"] > 0.6 * (N_RANDOM + N_MUTATED) * s["datagrams"] / len(payloads)
    assert rep["handler_errors"] == 0, sitl.log_text()
    log = sitl.log_text()
    assert "stats: onboard rx" in log and "Traceback" not in log
