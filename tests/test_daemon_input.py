"""Bad input to ``failsafe run`` and ``failsafe inject``.

This file plays the vehicle (system 1, component 1) with frames of the project's dialect,
against the daemon's sans-IO policy (fast, every case) and against the real process on a
free loopback port (the same test bodies, fewer cases: the socket's wiring):

* 100,000 fuzzed datagrams while a healthy vehicle flies (10,000 through the real socket):
  nothing engages, every bad frame is counted exactly as ``parse_datagram`` counts it, and a
  real ESC failure flag afterwards still gets an override at once;
* hostile but well-formed telemetry (non-finite values, foreign sources, replayed
  and duplicated timestamps, absurd values) is dropped and counted, never engages;
* a bad config, a bad ``--connect`` URL and bad ``failsafe inject`` arguments stop
  the command with exit status 2 and a message that names the value and what is
  allowed; ``failsafe inject`` against the real SITL is refused with
  ``SYS_FAILURE_EN = 0`` and succeeds with 1.

MAVLink 2 signing ("unsigned frames where signing is required") is not covered here:
the shipped config configures none (tests/test_daemon_signing.py sets a key).
"""

from __future__ import annotations

import collections
import json
import math
import random
import re
import socket
import struct
import subprocess
import sys
import threading
import time
import tomllib

import pytest
import tomli_w

from failsafe.core.settings import load_settings
from failsafe.daemon.tlog import read_tlog
from failsafe.mavlink import new_encoder, new_parser, parse_datagram
from sitl.harness.processes import free_udp_ports

from .daemon_proc import (
    DAEMON_CONFIG,
    DAEMON_ID,
    HANDLED,
    VEHICLE,
    CoreLink,
    Telemetry,
    Vehicle,
    assert_never_engaged,
    d,
    udp_socket_stats,
    wait_queue_below,
)
from .sitl_proc import ROOT, MavClient, SitlProcess

# ---- 1. fuzzing ------------------------------------------------------------------------------------
N_FUZZ = 100_000  # into the sans-IO policy
N_FUZZ_SOCKET = 10_000  # through the real process's socket (the wiring)


def _encode(msg, src, seq: int, v1: bool = False) -> bytes:
    enc = new_encoder(*src)
    enc.seq = seq % 256
    return bytes(msg.pack(enc, force_mavlink1=v1))


def fuzz_corpus() -> tuple[list[bytes], list[bytes], set[bytes]]:
    """(MAVLink 2 frames, MAVLink 1 frames, the vehicle's own MAVLink 2 frames), stamped at t = 1 s.

    The vehicle's own frames are healthy and older than the live stream; the foreign ones
    and the MAVLink 1 ones would engage the failsafe (or disarm it) if the daemon took them.
    """
    t = Telemetry(t0_s=1.0)
    own = [t.heartbeat(), t.landed(), t.attitude(), t.position(), t.esc_status(), t.outputs(), t.imu(), t.esc_info_msg()]
    flags = [d.ESC_FAILURE_GENERIC] * 4
    bad_esc = d.MAVLink_esc_info_message(0, t.t_us, 0, 4, d.ESC_CONNECTION_TYPE_DSHOT, 0, flags, [0] * 4, [35] * 4)
    failed_text = d.MAVLink_statustext_message(d.MAV_SEVERITY_CRITICAL, b"Motor 2 failure: ESC offline", 0, 0)
    foreign = [(bad_esc, (2, 1)), (bad_esc, (1, 2)), (bad_esc, DAEMON_ID), (failed_text, (2, 1)), (t.heartbeat(False), (3, 1))]
    nan_att = t.attitude(q=(math.nan, 0.0, 0.0, 0.0), rates=(math.inf, 0.0, 0.0))
    v1_own = [t.heartbeat(False), t.landed(d.MAV_LANDED_STATE_ON_GROUND), failed_text, nan_att, t.position()]
    v2 = [_encode(m, VEHICLE, i) for i, m in enumerate(own)] + [_encode(m, src, i) for i, (m, src) in enumerate(foreign)]
    v1 = [_encode(m, VEHICLE, i, v1=True) for i, m in enumerate(v1_own)]
    return v2, v1, set(v2[: len(own)])


def mutate(rng: random.Random, frame: bytes, corpus: list[bytes]) -> bytes:
    b = bytearray(frame)
    kind = rng.randrange(7)
    if kind == 0:  # flip bits
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    elif kind == 1:  # truncate
        b = b[: rng.randrange(0, len(b))]
    elif kind == 2:  # trailing garbage
        b += rng.randbytes(rng.randint(1, 40))
    elif kind == 3:  # a header byte (length, flags, seq, ids, msgid) replaced
        b[rng.randrange(1, min(10, len(b)))] = rng.randrange(256)
    elif kind == 4:  # duplicated, possibly cut short
        b = b * rng.randint(2, 3) if rng.random() < 0.5 else b + b[: rng.randrange(1, len(b))]
    elif kind == 5:  # several frames of the corpus in one datagram
        b = b + b"".join(rng.choice(corpus) for _ in range(rng.randint(1, 3)))
    else:  # random bytes overwritten inside the payload
        for _ in range(rng.randint(1, 8)):
            b[rng.randrange(min(10, len(b) - 1), len(b))] = rng.randrange(256)
    return bytes(b)


def random_frame(rng: random.Random) -> bytes:
    """A well-formed-looking MAVLink 2 frame: random message id, payload and source.

    Known ids mostly get the right CRC (so the payload is decoded), unknown ids and
    the rest a random one.  The vehicle's id is used only for messages the daemon
    does not act on.
    """
    known = rng.random() < 0.7
    if known:
        msgid = rng.choice(list(d.mavlink_map))
    else:
        msgid = rng.randrange(1 << 24)
        while msgid in d.mavlink_map:
            msgid = rng.randrange(1 << 24)
    src = (rng.randrange(256), rng.randrange(256))
    if msgid in HANDLED and src == VEHICLE:
        src = (2, 1)
    if rng.random() < 0.2 and msgid not in HANDLED:
        src = VEHICLE
    n = rng.randrange(0, 256) if rng.random() < 0.3 else rng.randrange(0, 60)
    payload = rng.randbytes(n)
    header = struct.pack("<BBBBBBBHB", 0xFD, n, 0, 0, rng.randrange(256), *src, msgid & 0xFFFF, msgid >> 16)
    if known and rng.random() < 0.85:
        crc = d.x25crc(header[1:] + payload + bytes([d.mavlink_map[msgid].crc_extra])).crc
    else:
        crc = rng.randrange(1 << 16)
    return header + payload + struct.pack("<H", crc)


def random_v1_frame(rng: random.Random) -> bytes:
    msgid = rng.choice([i for i in d.mavlink_map if i < 256])
    n = rng.randrange(0, 80)
    payload = rng.randbytes(n)
    header = struct.pack("<BBBBBB", 0xFE, n, rng.randrange(256), *VEHICLE, msgid)
    crc = d.x25crc(header[1:] + payload + bytes([d.mavlink_map[msgid].crc_extra])).crc
    return header + payload + struct.pack("<H", crc)


def fuzz_payloads(rng: random.Random, n: int):
    """``n`` datagrams, and what the daemon must make of them.

    The expectation is the daemon's own ``parse_datagram`` on each datagram, plus the
    rules below.  A datagram is redrawn if it would be a real input: a MAVLink 2 frame
    from the vehicle of a type the daemon acts on that is not one of the vehicle's own
    healthy frames (a mutation that happens to keep a valid CRC), or an override in the
    daemon's name (the flight-log check below relies on there being none).
    """
    v2, v1, own = fuzz_corpus()
    corpus = v2 + v1
    parser = new_parser()
    expect: collections.Counter = collections.Counter()
    payloads: list[bytes] = []
    while len(payloads) < n:
        r = rng.random()
        kind = "random" if r < 0.3 else "mutated" if r < 0.65 else "msgid" if r < 0.85 else "v1"
        if kind == "random":
            p = bytearray(rng.randbytes(rng.randrange(0, 301)))
            if p and rng.random() < 0.6:
                p[0] = rng.choice((d.PROTOCOL_MARKER_V2, d.PROTOCOL_MARKER_V1))
            p = bytes(p)
        elif kind == "mutated":
            p = mutate(rng, rng.choice(corpus), corpus)
        elif kind == "msgid":
            p = random_frame(rng)
        else:
            p = rng.choice(v1) if rng.random() < 0.5 else random_v1_frame(rng)
        res = parse_datagram(parser, p)
        real = False
        for m in res.messages:
            src = (m.get_srcSystem(), m.get_srcComponent())
            if src == VEHICLE and m.get_msgId() in HANDLED and bytes(m.get_msgbuf()) not in own:
                real = True
            if src == DAEMON_ID and m.get_type() == "SET_ACTUATOR_CONTROL_TARGET":
                real = True
        if real:
            expect["redrawn"] += 1
            continue
        payloads.append(p)
        expect[kind] += 1
        expect["bad_frames"] += res.bad
        expect["unknown_frames"] += res.unknown
        for m in res.messages:
            if (m.get_srcSystem(), m.get_srcComponent()) != VEHICLE:
                expect["foreign_source"] += 1
            else:
                # the vehicle's id from the fuzzer's address while the real vehicle's address is live:
                # ignored at the link, whatever the frame (the corpus samples would also be stale)
                expect["vehicle_id_other_address"] += 1
        # independent of the parser: a valid MAVLink 1 frame, or a valid frame cut short, is a bad frame
        if p in v1 or (p and p not in corpus and any(len(c) > len(p) and c.startswith(p) for c in corpus)):
            expect["must_be_bad"] += 1
    return payloads, expect


def _check_draws(expect, n: int) -> None:
    assert expect["redrawn"] < 0.01 * n, expect
    assert min(expect[k] for k in ("random", "mutated", "msgid", "v1")) > 0.1 * n, expect
    assert expect["bad_frames"] >= expect["must_be_bad"] > 0.1 * n, expect
    assert min(expect[k] for k in ("foreign_source", "unknown_frames", "vehicle_id_other_address")) > n / 100, expect


@pytest.mark.slow  # about 7 s
def test_fuzzed_datagrams_are_counted_never_engage_and_monitoring_goes_on():
    """The sans-IO policy: 100,000 fuzzed datagrams from another address, 16 per 10 ms tick of a healthy flight."""
    payloads, expect = fuzz_payloads(random.Random(20261214), N_FUZZ)
    _check_draws(expect, N_FUZZ)
    link = CoreLink()
    link.take_off()
    fuzzer = link.other(system=66, component=66)
    per_tick = 16
    it = iter(payloads)

    def hook(k):
        for _ in range(per_tick):
            p = next(it, None)
            if p is not None:
                fuzzer.send_raw(p)

    link.fly(N_FUZZ / per_tick / 100 + 0.1, hook=hook)
    assert next(it, None) is None
    assert_never_engaged(link, link)
    # the next periodic counters report shows every bad frame of the fuzz, exactly
    before = len(link.events("counters"))
    link.fly(10.1)
    counters = link.events("counters")[before]
    for key in ("bad_frames", "unknown_frames", "foreign_source", "vehicle_id_other_address"):
        assert counters[key] == expect[key], (key, counters, expect)
    # still monitoring: a real failure flag is answered at once, for the latest live sample
    m = link.fail_motor_and_expect_override(motor=2)
    assert m.time_usec == link.t_us, (m.time_usec, link.t_us)
    stopped = link.stopped()
    c = stopped["counters"]
    assert c["datagrams"] == N_FUZZ + link.sent, (c, link.sent)
    assert c.get("handler_errors", 0) == 0 and stopped["dropped"] == {}


@pytest.fixture
def fuzz_set():
    """Drawn before the daemon starts, so that the fuzz fits between its 10 s counter reports."""
    t0 = time.monotonic()
    payloads, expect = fuzz_payloads(random.Random(20261214), N_FUZZ_SOCKET)
    return payloads, expect, time.monotonic() - t0


@pytest.mark.slow
def test_fuzzed_datagrams_through_the_real_socket_are_counted_never_engage_and_monitoring_goes_on(fuzz_set, daemon, tmp_path):
    payloads, expect, gen_s = fuzz_set
    proc, vehicle = daemon
    _check_draws(expect, N_FUZZ_SOCKET)
    stats = udp_socket_stats(proc.port)
    if stats is None:
        pytest.skip("needs Linux /proc/net/udp to pace the fuzzer by the daemon's receive queue")
    drops_before = stats[1]

    stop = threading.Event()
    errors: list[BaseException] = []

    def fly():
        try:
            vehicle.fly(stop=stop)
        except BaseException as exc:  # noqa: BLE001 - reported by the test thread
            errors.append(exc)

    flying = threading.Thread(target=fly, name="vehicle", daemon=True)
    fuzzer = MavClient(66, 66)
    try:
        flying.start()
        t0 = time.monotonic()
        dst = ("127.0.0.1", proc.port)
        for i, p in enumerate(payloads):
            if i % 16 == 0:  # as fast as the daemon reads: a short receive queue, so that the kernel drops nothing
                wait_queue_below(proc.port, 48_000)
            fuzzer.sock.sendto(p, dst)
        wait_queue_below(proc.port, 0)
        fuzz_s = time.monotonic() - t0
        time.sleep(0.1)
        assert_never_engaged(proc, vehicle)
        # the next periodic counters report shows every bad frame of the fuzz, exactly
        counters = proc.wait_event("counters", after=len(proc.events("counters")), timeout=12.0)
        for key in ("bad_frames", "unknown_frames", "foreign_source", "vehicle_id_other_address"):
            assert counters[key] == expect[key], (key, counters, expect)
        assert counters["datagrams"] > N_FUZZ_SOCKET and "handler_errors" not in counters, counters
        stop.set()
        flying.join(5.0)
        assert not errors, errors
        fuzzer.drain()
        vehicle.poll(0.05)
        assert_never_engaged(proc, vehicle)
        # still monitoring: a real failure flag is answered at once, for the latest live sample
        t_fail_us = int(time.time() * 1e6)
        m = vehicle.fail_motor_and_expect_override(proc, motor=2)
        assert m.time_usec == vehicle.t_us, (m.time_usec, vehicle.t_us)
        late = udp_socket_stats(proc.port)
        stopped = proc.stopped()
    finally:
        stop.set()
        flying.join(5.0)
        fuzzer.close()
    kernel_drops = late[1] - drops_before
    assert kernel_drops == 0, f"the kernel dropped {kernel_drops} datagrams: the pacing did not keep up"
    c = stopped["counters"]
    assert c["datagrams"] == N_FUZZ_SOCKET + vehicle.sent, (c, vehicle.sent)
    for key in ("bad_frames", "unknown_frames", "foreign_source"):
        assert c[key] == expect[key], (key, c, expect)
    assert c.get("handler_errors", 0) == 0, c
    assert c["vehicle_id_other_address"] == expect["vehicle_id_other_address"], (c, expect)
    assert stopped["dropped"] == {}, stopped["dropped"]  # nothing from the fuzzer reached the state assembly
    # the flight log holds every frame the daemon sent: no override before the real failure
    sent_overrides = [
        ts
        for ts, msg in read_tlog(tmp_path / "x.tlog")
        if msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET" and (msg.get_srcSystem(), msg.get_srcComponent()) == DAEMON_ID
    ]
    assert sent_overrides and min(sent_overrides) >= t_fail_us
    print(
        f"fuzz: {N_FUZZ_SOCKET} datagrams drawn in {gen_s:.1f} s, sent in {fuzz_s:.1f} s ({N_FUZZ_SOCKET / fuzz_s:.0f}/s); {dict(expect)}"
    )


# ---- 2. hostile, well-formed telemetry ------------------------------------------------------------
def _non_finite(v: Vehicle, other: MavClient):
    nan, inf = math.nan, math.inf
    attitudes = [dict(q=(nan, 0, 0, 0)), dict(q=(inf, inf, inf, inf)), dict(rates=(nan, 0, 0)), dict(rates=(0, 0, -inf))]
    positions = [dict(pos=(nan, 0, -5)), dict(pos=(0, 0, inf)), dict(vel=(nan, 0, 0)), dict(vel=(0, 0, -inf))]

    def hook(k):
        if k < len(attitudes):
            v.t_us += 10_000
            v.send(v.attitude(**attitudes[k]))
            v.send(v.position())
            v.send(v.esc_status(current=(nan, inf, -inf, nan)))
            v.send(v.outputs(fractions=(nan, inf, 0.5, 0.5)))
            v.send(v.imu())
        elif k < len(attitudes) + len(positions):
            v.t_us += 10_000
            v.send(v.attitude())
            v.send(v.position(**positions[k - len(attitudes)]))
            v.send(v.esc_status(current=(inf,) * 4))
            v.send(v.imu())

    return hook, {"attitude_non_finite": 4, "position_non_finite": 4}, 0


def _foreign_source(v: Vehicle, other: MavClient):
    flags = [d.ESC_FAILURE_GENERIC | d.ESC_FAILURE_OVER_CURRENT] * 4
    sources = [(2, 1), (1, 2), DAEMON_ID, (255, 1), (1, 0), (0, 1)]
    disarmed = v.heartbeat(armed=False)
    sent = 0

    def hook(k):
        nonlocal sent
        if k >= 20:
            return
        for i, src in enumerate(sources):
            msgs = [d.MAVLink_esc_info_message(0, v.t_us, 0, 4, d.ESC_CONNECTION_TYPE_DSHOT, 0, flags, [0] * 4, [35] * 4)]
            if k % 5 == 0:
                msgs += [
                    d.MAVLink_statustext_message(d.MAV_SEVERITY_CRITICAL, b"Motor 3 failure: ESC offline", 0, 0),
                    disarmed,
                    d.MAVLink_extended_sys_state_message(0, d.MAV_LANDED_STATE_ON_GROUND),
                    v.attitude(v.t_us + 5_000, q=(0.0, 1.0, 0.0, 0.0)),  # upside down, from someone else
                ]
            for m in msgs:
                frame = _encode(m, src, k)
                if i % 2:
                    other.send_raw(frame)  # from another address
                else:
                    v.send_raw(frame)  # spoofed from the vehicle's own address
                sent += 1

    def expected_foreign():
        return sent

    return hook, {}, expected_foreign


def _timestamps(v: Vehicle, other: MavClient):
    expect = collections.Counter()

    def hook(k):
        if 5 <= k < 15:  # a replay of an old sample (out of order)
            old = v.t_us - 50_000
            for m in (v.attitude(old, q=(0.0, 1.0, 0.0, 0.0)), v.position(old, pos=(50.0, 0.0, -5.0)), v.imu(old)):
                v.send(m)
            expect["attitude_out_of_order"] += 1
            expect["position_out_of_order"] += 1
        elif 15 <= k < 25:  # the current sample again, with other values (duplicate time)
            for m in (v.attitude(q=(0.0, 0.0, 0.0, 1.0)), v.position(pos=(0.0, 50.0, -5.0)), v.imu(), v.esc_status()):
                v.send(m)
            expect["attitude_duplicate"] += 1
            expect["position_duplicate"] += 1
        elif k == 25:  # the very first sample of the flight, replayed whole
            t = 1_000_000_000 + 10_000
            for m in (v.attitude(t), v.position(t), v.esc_status(t), v.outputs(t), v.imu(t), v.esc_info_msg()):
                v.send(m)
            expect["attitude_out_of_order"] += 1
            expect["position_out_of_order"] += 1
        elif 26 <= k < 30:  # time going backwards on the ESC and IMU streams only
            v.send(v.esc_status(v.t_us - 1_000_000))
            v.send(v.imu(v.t_us - 1_000_000))

    return hook, expect, 0


def _absurd(v: Vehicle, other: MavClient):
    bad_att = [dict(q=(2.0, 0, 0, 0)), dict(q=(0.0, 0, 0, 0)), dict(rates=(1e3, 0, 0)), dict(rates=(0, 0, -3e38))]
    bad_pos = [dict(pos=(1e5, 0, -5)), dict(pos=(0, 0, -1e9)), dict(vel=(0, 500.0, 0)), dict(vel=(3e38, 0, 0))]
    flags = [0xFFFF] * 4  # every failure bit
    arm = d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | d.MAV_MODE_FLAG_SAFETY_ARMED

    def hook(k):
        if k < 4:
            v.t_us += 10_000
            for m in (v.attitude(**bad_att[k]), v.position(), v.imu()):
                v.send(m)
        elif k < 8:
            v.t_us += 10_000
            for m in (v.attitude(), v.position(**bad_pos[k - 4]), v.imu()):
                v.send(m)
        elif k < 20:
            # ESCs a quadrotor does not have, failing; a HEARTBEAT with an unknown mode; an IMU from the far future
            for index in (4, 8, 200, 255):
                v.send(d.MAVLink_esc_info_message(index, v.t_us, 0, 4, d.ESC_CONNECTION_TYPE_DSHOT, 0, flags, [0] * 4, [35] * 4))
                v.send(d.MAVLink_esc_status_message(index, v.t_us, [0] * 4, [0.0] * 4, [0.0] * 4))
            v.send(d.MAVLink_heartbeat_message(d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_PX4, arm, 0xFFFFFFFF, 255, 3))
            v.send(v.imu(2**64 - 1))
        elif k == 20:  # texts the detector must not take for a failure: motor 9, cleared, and invalid UTF-8
            for text in (b"Motor 9 failure", b"Motor 1 failure cleared", b"\xff\xfe motor \xc3 1 \x80 fail"):
                v.send(d.MAVLink_statustext_message(d.MAV_SEVERITY_CRITICAL, text, 0, 0))

    return hook, {"attitude_out_of_range": 4, "position_out_of_range": 4}, 0


HOSTILE = {"non_finite": _non_finite, "foreign_source": _foreign_source, "timestamps": _timestamps, "absurd": _absurd}


def _hostile(proc, vehicle, other, case: str) -> None:
    hook, dropped, foreign = HOSTILE[case](vehicle, other)
    vehicle.fly(0.5, hook=hook)
    vehicle.fly(0.3)  # healthy again
    assert_never_engaged(proc, vehicle)
    other.drain()
    m = vehicle.fail_motor_and_expect_override(proc, motor=1)
    # the hostile samples never became the state: the override answers the latest healthy sample
    assert m.time_usec == vehicle.t_us, (m.time_usec, vehicle.t_us)
    stopped = proc.stopped()
    assert stopped["dropped"] == dict(dropped), stopped
    c = stopped["counters"]
    assert c.get("foreign_source", 0) == (foreign() if callable(foreign) else foreign), c
    assert c.get("bad_frames", 0) == 0 and c.get("handler_errors", 0) == 0, c
    if case == "absurd":  # the texts were read (and logged), not taken for a failure
        texts = [ev["text"] for ev in proc.events("vehicle_statustext")]
        assert "Motor 9 failure" in texts and "Motor 1 failure cleared" in texts and len(texts) == 3, texts
    if case == "foreign_source":
        assert not proc.events("vehicle_statustext")  # the foreign failure text was not even read


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_telemetry_never_engages_and_is_counted(case):
    link = CoreLink()
    link.take_off()
    _hostile(link, link, link.other(), case)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["foreign_source", "absurd"])
def test_hostile_telemetry_through_the_real_socket(daemon, case):
    proc, vehicle = daemon
    other = MavClient(2, 1).connect(proc.port)
    try:
        _hostile(proc, vehicle, other, case)
    finally:
        other.close()


def _far_future(proc, vehicle) -> None:
    def hook(k):
        if k == 10:
            t = (2**32 - 1) * 1000
            for m in (vehicle.attitude(t), vehicle.position(t), vehicle.imu(t)):
                vehicle.send(m)

    vehicle.fly(0.5, hook=hook)
    assert_never_engaged(proc, vehicle)
    m = vehicle.fail_motor_and_expect_override(proc, motor=3)
    # the corrupt timestamp did not blind it: after a short resync it answers the live sample
    assert m.time_usec == vehicle.t_us, (m.time_usec, vehicle.t_us)
    stopped = proc.stopped()
    assert stopped["counters"].get("handler_errors", 0) == 0


def test_far_future_timestamp_never_engages():
    """One sample stamped at the end of the uint32 ms clock (or a vehicle that reboots): safe, and failures still act."""
    link = CoreLink()
    link.take_off()
    _far_future(link, link)


# ---- 3. configuration and --connect -----------------------------------------------------------------
def run_cli(*argv: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "failsafe", *argv], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def config_copy(tmp_path):
    """``write(edit)``: a copy of failsafe/data/failsafe.toml, edited by ``edit(data)``, with its paths made absolute."""
    data = tomllib.loads(DAEMON_CONFIG.read_text())
    base = DAEMON_CONFIG.parent
    data["airframe"] = str(base / data["airframe"])
    data["control"]["gains"] = str(base / data["control"]["gains"])
    data["log"]["tlog_dir"] = str(tmp_path / "logs")

    def write(edit=None):
        copy = json.loads(json.dumps(data))
        if edit is not None:
            edit(copy)
        path = tmp_path / "failsafe.toml"
        path.write_text(tomli_w.dumps(copy))
        return path

    load_settings(write())  # the unedited copy is a valid config: each test's edit is the only fault
    return write


def _set(table, key, value):
    def edit(data):
        (data[table] if table else data)[key] = value

    return edit


def _drop(table, key):
    def edit(data):
        del (data[table] if table else data)[key]

    return edit


BAD_CONFIGS = [
    ("unknown-key", _set("control", "bogus", 1), "control.bogus = 1 is an unknown key (allowed: keys arrival_window, controller, gains, link_probe_period_s, loop_delay_s,"),
    ("misspelt-key", _set("link", "listen_prot", 14540), "link.listen_prot = 14540 is an unknown key (allowed: keys "),
    ("rate-too-high", _set("control", "rate_hz", 1000), "control.rate_hz = 1000.0 is out of range (allowed: >= 10.0 and <= 500.0, in Hz)"),
    ("port-out-of-range", _set("link", "listen_port", 70000), "link.listen_port = 70000 is out of range (allowed: >= 1 and <= 65535)"),
    ("nan", _set("telemetry", "stale_after_s", math.nan), "telemetry.stale_after_s = nan is not finite (allowed: > 0.0 and <= 5.0, in s)"),
    ("wrong-type-bool", _set("link", "lockstep", "yes"), "link.lockstep = 'yes' is not a boolean (allowed: true or false)"),
    ("bad-choice", _set("control", "controller", "pid"), "control.controller = 'pid' is not an allowed choice (allowed: one of 'paper_pid', 'reduced_attitude')"),
    ("wrong-length", _set("planning", "site_ne_m", [0.0]), "planning.site_ne_m = [0.0] has 1 elements (allowed: >= -100000.0 and <= 100000.0 and exactly 2 elements, in m)"),
    ("missing-key", _drop("link", "heartbeat_hz"), "link.heartbeat_hz = None is missing (allowed: > 0.0 and <= 10.0, in Hz)"),
    ("missing-table", _drop(None, "engage"), "engage = None is missing"),
    ("missing-airframe-file", _set(None, "airframe", "/nonexistent/airframe.toml"),
     "/nonexistent/airframe.toml: <file> = '/nonexistent/airframe.toml' does not exist (allowed: an existing TOML file)"),
]  # fmt: skip


@pytest.mark.parametrize("edit, message", [pytest.param(e, m, id=i) for i, e, m in BAD_CONFIGS])
def test_bad_config_names_the_field_value_and_range(config_copy, tmp_path, edit, message):
    path = config_copy(edit)
    r = run_cli("run", "--config", str(path), "--connect", f"udpin://127.0.0.1:{free_udp_ports(1)[0]}", "--log-format", "json",
                "--tlog", str(tmp_path / "x.tlog"))  # fmt: skip
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert message in r.stderr, r.stderr
    if "<file>" not in message:
        assert r.stderr.startswith(f"error: {path}: "), r.stderr  # it names the file too
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "x.tlog").exists()  # it stopped before opening anything


def test_missing_and_unreadable_config_files(tmp_path):
    missing = tmp_path / "nope.toml"
    r = run_cli("run", "--config", str(missing), "--tlog", str(tmp_path / "x.tlog"))
    assert r.returncode == 2
    assert f"error: {missing}: <file> = '{missing}' does not exist (allowed: an existing TOML file)" in r.stderr
    broken = tmp_path / "broken.toml"
    broken.write_text("[link\nlisten_port = 1\n")
    r = run_cli("run", "--config", str(broken), "--tlog", str(tmp_path / "x.tlog"))
    assert r.returncode == 2
    assert f"error: {broken}: <file> = " in r.stderr and "is not valid TOML (allowed: valid TOML)" in r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize(
    "url, message",
    [
        ("nonsense://x", "--connect = 'nonsense://x' is not allowed (allowed: udpin://HOST:PORT or udpout://HOST:PORT)"),
        ("tcp://127.0.0.1:14540", "--connect = 'tcp://127.0.0.1:14540' is not allowed (allowed: udpin://HOST:PORT or udpout://HOST:PORT)"),
        ("udpin://127.0.0.1", "--connect = 'udpin://127.0.0.1' has no HOST:PORT (allowed: e.g. udpin://0.0.0.0:14540)"),
        ("udpin://127.0.0.1:abc", "--connect = 'udpin://127.0.0.1:abc': port 'abc' is not a number (allowed: 1..65535)"),
        ("udpout://127.0.0.1:0", "--connect = 'udpout://127.0.0.1:0': port 0 is out of range (allowed: 1..65535)"),
        ("udpin://127.0.0.1:99999", "--connect = 'udpin://127.0.0.1:99999': port 99999 is out of range (allowed: 1..65535)"),
    ],
    ids=["scheme", "tcp", "no-port", "port-not-a-number", "port-0", "port-too-high"],
)  # fmt: skip
def test_bad_connect_url_exits_2_with_a_clear_message(tmp_path, url, message):
    r = run_cli("run", "--connect", url, "--tlog", str(tmp_path / "x.tlog"))
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert f"error: {message}" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_taken_listen_port_is_named(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        r = run_cli("run", "--connect", f"udpin://127.0.0.1:{port}", "--tlog", str(tmp_path / "x.tlog"))
    # exit status and the exact form are not pinned (today: an uncaught PortInUseError, status 1)
    assert r.returncode != 0
    assert f"failsafe listen port: UDP port 127.0.0.1:{port} is already in use" in r.stderr, r.stderr


# ---- 4. failsafe inject -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "argv, message",
    [
        (["--motor", "9"], "error: --motor = 9 is out of range (allowed: 1..8, or 0 for all motors)"),
        (["--motor", "-1"], "error: --motor = -1 is out of range (allowed: 1..8, or 0 for all motors)"),
        (["--motor", "1", "--kind", "sideways"], "error: --kind = 'sideways' is not allowed (allowed: off, ok)"),
        (["--motor", "1", "--connect", "nonsense://x"], "error: --connect = 'nonsense://x' is not a MAVSDK connection URL (allowed: e.g. udpin://0.0.0.0:14550"),
        (["--motor", "one"], "argument --motor: invalid int value: 'one'"),
        (["--kind", "off"], "the following arguments are required: --motor"),
    ],
    ids=["motor-9", "motor-minus-1", "kind", "connect-scheme", "motor-not-int", "motor-missing"],
)  # fmt: skip
def test_inject_argument_errors_exit_2_naming_the_value(argv, message):
    t0 = time.monotonic()
    r = run_cli("inject", *argv, "--timeout", "1", timeout=30)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert message in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    assert time.monotonic() - t0 < 20  # refused before any connection attempt


def test_inject_without_a_vehicle_gives_up_after_its_timeout():
    (port,) = free_udp_ports(1)
    t0 = time.monotonic()
    r = run_cli("inject", "--motor", "1", "--connect", f"udpin://127.0.0.1:{port}", "--timeout", "1", timeout=30)
    assert r.returncode == 1, (r.returncode, r.stderr)
    assert f"error: no autopilot answered on udpin://127.0.0.1:{port} within 1 s" in r.stderr
    assert time.monotonic() - t0 < 20


@pytest.mark.slow
@pytest.mark.parametrize("enabled", [False, True], ids=["SYS_FAILURE_EN=0", "SYS_FAILURE_EN=1"])
def test_inject_against_the_sitl(enabled):
    gcs, onboard = free_udp_ports(2)
    sitl = SitlProcess(*(["--param", "SYS_FAILURE_EN=1"] if enabled else []), onboard_remote=onboard, gcs_remote=gcs)
    try:
        sitl.start()
        r = run_cli("inject", "--motor", "1", "--connect", f"udpin://127.0.0.1:{gcs}", "--timeout", "10", timeout=60)
        if enabled:
            sitl.wait_for("Failure injected: motor 1 OFF", 5.0)
    finally:
        rc = sitl.stop()
    assert rc == 0, sitl.log_text()
    log = sitl.log_text()
    if enabled:
        assert r.returncode == 0, (r.stdout, r.stderr)
        assert re.fullmatch(r"vehicle answered SUCCESS: motor 1 OFF \(\d+\.\d\d s\)\n", r.stdout), r.stdout
        assert "ESC 1 failure" in log
    else:
        # MAVSDK refuses by itself once it has read SYS_FAILURE_EN (DISABLED); before that the vehicle denies it
        assert r.returncode == 1, (r.stdout, r.stderr)
        assert re.search(r"error: vehicle answered (DISABLED|DENIED): ", r.stderr), r.stderr
        assert "SYS_FAILURE_EN = 0" in r.stderr or "Failure injection denied: SYS_FAILURE_EN = 0" in log, (r.stderr, log)
        assert "Failure injected" not in log and "ESC 1 failure" not in log
