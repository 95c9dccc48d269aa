"""MAVLink 2 signing: with a key, the daemon acts only on correctly signed frames (its sans-IO policy, and the real process)."""

import dataclasses
import json
import select
import subprocess
import sys
import time
import tomllib

import pytest
import tomli_w

from failsafe.mavlink import new_parser, parse_datagram
from failsafe.mavlink.codec import sign
from sitl.harness.processes import free_udp_ports

from .conftest import FAILSAFE_DATA, ROOT
from .daemon_proc import CoreLink, load_settings

sys.path.insert(0, str(ROOT / "bench"))
from daemon import Vehicle  # noqa: E402  (the benchmark's vehicle stimulus)

KEY = bytes(range(32))
WRONG = bytes(32)


@pytest.fixture
def signed_daemon(tmp_path):
    cfg = tomllib.loads((FAILSAFE_DATA / "failsafe.toml").read_text())
    cfg["airframe"] = str(FAILSAFE_DATA / "airframes" / "paper_x.toml")
    cfg["control"]["gains"] = str(FAILSAFE_DATA / "controllers" / "reduced_attitude.toml")
    cfg["link"]["signing_key_hex"] = KEY.hex()
    path = tmp_path / "failsafe.toml"
    path.write_text(tomli_w.dumps(cfg))
    (port,) = free_udp_ports(1)
    log = tmp_path / "f.jsonl"
    proc = subprocess.Popen(
        [sys.executable, "-m", "failsafe", "run", "--config", str(path), "--connect", f"udpin://127.0.0.1:{port}",
         "--log-format", "json", "--tlog", str(tmp_path / "f.tlog")],
        stdout=subprocess.DEVNULL, stderr=log.open("w"),
    )  # fmt: skip
    try:
        yield port, proc, log
    finally:
        proc.terminate()
        proc.wait(10)


def events(log):
    return [json.loads(x) for x in log.read_text().splitlines() if x.startswith("{")]


def wait_started(log, timeout_s: float = 30.0) -> None:
    """Until the daemon logs ``started`` (a fixed sleep is too short on a loaded machine)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if any(e["event"] == "started" for e in events(log)):
            return
        time.sleep(0.05)
    raise AssertionError(f"the daemon did not start within {timeout_s} s: {log.read_text()[-500:]}")


def fly(v: Vehicle, samples: int = 30) -> list:
    got = []
    v.heartbeat()
    for _ in range(samples):
        v.sample()
        v.esc_info(None)
        got += v.drain(0.005)
    return got


def test_the_policy_drops_unsigned_and_wrongly_signed_frames_and_acts_on_signed_ones():
    s = load_settings(FAILSAFE_DATA / "failsafe.toml")
    signed = dataclasses.replace(s, link=dataclasses.replace(s.link, signing_key_hex=KEY.hex()))
    for key, acts in ((None, False), (WRONG, False), (KEY, True)):
        link = CoreLink(signed)
        if key is not None:
            sign(link.enc, key, outgoing=True)
        link.fly(0.3)
        link.send(link.esc_info_msg(failed_motor=2))
        assert bool(link.overrides()) is acts and bool(link.events("detected")) is acts, key
        if not acts:
            assert not link.events("vehicle_found") and link.core.counters["bad_frames"] >= 150  # every frame refused
    checker = new_parser()
    sign(checker, KEY, outgoing=False)
    res = parse_datagram(checker, b"".join(link.datagrams[0][0]))  # the daemon's own frames are signed
    assert res.messages and res.bad == 0 and res.messages[0]._signed


@pytest.mark.slow
def test_unsigned_and_wrongly_signed_telemetry_never_engages(signed_daemon):
    port, proc, log = signed_daemon
    wait_started(log)
    unsigned = Vehicle(port)
    wrong = Vehicle(port)
    sign(wrong.enc, WRONG, outgoing=True)
    for v in (unsigned, wrong):
        fly(v)
        v.esc_info(2)  # a failure flag, unsigned / with the wrong key
        replies = v.drain(0.5)
        assert not any(m.get_type() == "SET_ACTUATOR_CONTROL_TARGET" for m in replies)
    assert proc.poll() is None
    assert not any(e["event"] in ("detected", "engaging") for e in events(log))
    # the same stream correctly signed: the daemon answers (its frames are signed) and acts on the flag
    good = Vehicle(port)
    sign(good.enc, KEY, outgoing=True)
    fly(good)
    good.esc_info(3)
    t = good.wait_for("SET_ACTUATOR_CONTROL_TARGET", 2.0)
    assert t is not None
    proc.terminate()
    proc.wait(10)
    ev = events(log)
    assert any(e["event"] == "detected" and e["motor"] == 3 for e in ev)
    stopped = next(e for e in ev if e["event"] == "stopped")
    assert stopped["counters"]["bad_frames"] >= 60  # every unsigned and wrongly signed frame


@pytest.mark.slow
def test_daemon_frames_are_signed(signed_daemon):
    port, _, log = signed_daemon
    wait_started(log)
    v = Vehicle(port)
    sign(v.enc, KEY, outgoing=True)
    checker = new_parser()
    sign(checker, KEY, outgoing=False)
    raw = []
    v.heartbeat()
    end = time.monotonic() + 3.0
    while time.monotonic() < end and not raw:
        r, _, _ = select.select([v.sock], [], [], 0.2)
        if r:
            raw.append(v.sock.recvfrom(65535)[0])
        v.heartbeat()
    assert raw
    res = parse_datagram(checker, raw[0])
    assert res.messages and res.bad == 0 and res.messages[0]._signed
    # and a parser with the wrong key rejects them
    wrong = new_parser()
    sign(wrong, WRONG, outgoing=False)
    assert parse_datagram(wrong, raw[0]).bad == 1
