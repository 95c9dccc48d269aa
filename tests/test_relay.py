"""The impairment relay (sitl/harness/relay.py) with real UDP sockets on loopback.

A "vehicle" socket sends numbered datagrams to the relay's listen port, a "daemon"
socket receives them at the target and answers; the tests check what arrives, when,
and in which order, and that the same seed gives the same fate to every datagram.
"""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import struct
import subprocess
import sys
import time

import pytest

from failsafe.model.specs import ConfigError
from sitl.harness.relay import Impairment, Relay, parse_impairment

from .conftest import SITL_DATA
from .sitl_proc import ROOT


def _sock() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


async def _drain(loop, sock, until_quiet_s=0.15, limit_s=10.0):
    """(arrival time, payload, source) of every datagram until ``until_quiet_s`` of silence."""
    got = []
    end = time.monotonic() + limit_s
    while time.monotonic() < end:
        try:
            data, addr = await asyncio.wait_for(loop.sock_recvfrom(sock, 2048), until_quiet_s)
        except TimeoutError:
            break
        got.append((time.monotonic(), data, addr))
    return got


CLEAN = Impairment()


def _run(forward=CLEAN, back=CLEAN, seed=0, n=500, period_s=0.0005, answer=False, blackout_at=None):
    """Send ``n`` numbered datagrams through a relay; returns (sent times, received at the
    target, received back at the vehicle, relay stats)."""

    async def main():
        loop = asyncio.get_running_loop()
        vehicle, daemon = _sock(), _sock()
        relay = await Relay(("127.0.0.1", 0), daemon.getsockname(), forward, back, seed).start()
        sent = {}
        try:
            recv_task = asyncio.create_task(_drain(loop, daemon, until_quiet_s=0.5))
            for i in range(n):
                if blackout_at is not None and i == blackout_at[0]:
                    relay.blackout(blackout_at[1])
                sent[i] = time.monotonic()
                vehicle.sendto(struct.pack("<I", i), relay.listen)
                await asyncio.sleep(period_s)
            at_daemon = await recv_task
            back_got = []
            if answer:
                for _, data, addr in at_daemon:
                    daemon.sendto(b"ack" + data, addr)
                back_got = await _drain(loop, vehicle, until_quiet_s=0.5)
            return sent, at_daemon, back_got, relay.stats(), relay.target_side_addr
        finally:
            relay.close()
            vehicle.close()
            daemon.close()

    return asyncio.run(main())


def _seqs(got):
    return [struct.unpack("<I", data[-4:])[0] for _, data, _ in got]


def test_transparent_relay_forwards_both_ways_from_its_own_socket():
    sent, at_daemon, back, stats, target_side = _run(n=50, answer=True)
    assert _seqs(at_daemon) == list(range(50))
    assert all(addr == target_side for _, _, addr in at_daemon)  # the daemon sees the relay, not the vehicle
    assert _seqs(back) == list(range(50)) and all(data.startswith(b"ack") for _, data, _ in back)
    assert stats["forward_sent"] == 50 and stats["back_sent"] == 50


def test_loss_is_seeded_and_near_its_probability():
    n = 600
    imp = Impairment(loss=0.2)
    a = set(_seqs(_run(forward=imp, seed=7, n=n, period_s=0.0002)[1]))
    b = set(_seqs(_run(forward=imp, seed=7, n=n, period_s=0.0002)[1]))
    c = set(_seqs(_run(forward=imp, seed=8, n=n, period_s=0.0002)[1]))
    assert a == b  # the same seed drops the same datagrams
    assert a != c
    lost = 1.0 - len(a) / n
    assert 0.127 < lost < 0.273  # 0.2 +- 4.5 sigma of a binomial of 600


def test_delay_and_fifo_order_without_reorder():
    imp = Impairment(delay_s=0.03, jitter_s=0.01, reorder=False)
    sent, got, _, _, _ = _run(forward=imp, n=200, period_s=0.001)
    seqs = _seqs(got)
    assert seqs == list(range(200))  # jitter without reordering keeps the order
    lat = [t - sent[s] for (t, _, _), s in zip(got, seqs)]
    assert min(lat) >= 0.019  # 30 - 10 ms, less clock granularity
    assert sorted(lat)[len(lat) // 2] < 0.06


def test_jitter_with_reorder_lets_datagrams_overtake():
    imp = Impairment(delay_s=0.02, jitter_s=0.01, reorder=True)
    sent, got, _, _, _ = _run(forward=imp, n=200, period_s=0.001)
    seqs = _seqs(got)
    assert sorted(seqs) == list(range(200))  # nothing lost
    overtaken = sum(1 for x, y in zip(seqs, seqs[1:]) if y < x)
    assert overtaken >= 20


def test_duplication_and_per_direction_settings():
    sent, got, back, stats, _ = _run(forward=Impairment(duplicate=1.0), back=Impairment(loss=1.0), n=40, answer=True)
    seqs = _seqs(got)
    assert sorted(seqs) == sorted(list(range(40)) * 2)
    assert back == [] and stats["back_dropped"] == 80


def test_blackout_drops_everything_for_its_duration():
    # 400 datagrams 1 ms apart (at least 0.4 s); a 0.1 s blackout from the 100th
    _, got, _, stats, _ = _run(n=400, period_s=0.001, blackout_at=(100, 0.1))
    seqs = set(_seqs(got))
    missing = sorted(set(range(400)) - seqs)
    assert missing and missing[0] == 100
    assert missing == list(range(100, 100 + len(missing)))  # one contiguous gap
    assert 40 <= len(missing) <= 110  # 0.1 s at <= 1 datagram/ms (sleep overshoots make it fewer)
    assert stats["forward_blackout_dropped"] == len(missing)


def test_bad_settings_are_refused_by_name():
    with pytest.raises(ConfigError, match=r"loss = 1.5 is out of range \(allowed: >= 0.0 and <= 1.0\)"):
        parse_impairment("loss=1.5", "--forward")
    with pytest.raises(ConfigError, match="lose .* is an unknown key"):
        parse_impairment("lose=0.1", "--forward")
    with pytest.raises(ConfigError, match="not a loopback address"):
        Relay(("0.0.0.0", 0), ("127.0.0.1", 9))
    with pytest.raises(ConfigError, match="not a loopback address"):
        Relay(("127.0.0.1", 0), ("192.0.2.1", 9))


def test_sitl_relay_command():
    """``sitl relay``: forwards with its impairment, blacks out on SIGUSR1, exits 0 on SIGTERM with its counters."""
    vehicle, daemon = _sock(), _sock()
    vehicle.setblocking(True)
    daemon.setblocking(True)
    daemon.settimeout(0.3)
    lp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    lp.bind(("127.0.0.1", 0))
    port = lp.getsockname()[1]
    lp.close()
    p = subprocess.Popen(
        [sys.executable, "-m", "sitl", "relay", "--listen", f"127.0.0.1:{port}", "--target", f"127.0.0.1:{daemon.getsockname()[1]}",
         "--forward", "duplicate=1", "--blackout", "5"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        started = json.loads(p.stdout.readline())
        assert started["event"] == "relay_started" and started["forward"]["duplicate"] == 1.0
        vehicle.sendto(b"one", ("127.0.0.1", port))
        assert [daemon.recv(100), daemon.recv(100)] == [b"one", b"one"]
        p.send_signal(signal.SIGUSR1)
        assert json.loads(p.stdout.readline())["event"] == "blackout"
        vehicle.sendto(b"two", ("127.0.0.1", port))
        with pytest.raises(TimeoutError):
            daemon.recv(100)
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=10)
        assert p.returncode == 0
        stopped = json.loads(out.strip().splitlines()[-1])
        assert stopped["forward_received"] == 2 and stopped["forward_sent"] == 2 and stopped["forward_blackout_dropped"] == 1
    finally:
        if p.poll() is None:
            p.kill()
        vehicle.close()
        daemon.close()


# ---- [loopback.link]: the relay on the onboard link of real loopback runs ---------------------------
HOVER = SITL_DATA / "scenarios" / "hover_failure.toml"


def _with_link(tmp_path, table: str):
    from sitl.harness.scenario import load_scenario

    path = tmp_path / "scenario.toml"
    path.write_text(HOVER.read_text() + "\n" + table)  # its airframe and gains are shipped files (failsafe:...)
    return load_scenario(path)


def test_loopback_link_table_is_strict(tmp_path):
    sc = _with_link(
        tmp_path,
        "[loopback.link]\nseed = 3\nto_daemon = { loss = 0.2 }\nto_vehicle = { delay_s = 0.02, jitter_s = 0.01, reorder = true }\n",
    )
    assert sc.loopback.link.to_daemon == Impairment(loss=0.2) and sc.loopback.link.to_vehicle.reorder
    with pytest.raises(ConfigError, match=r"loopback.link.to_daemon.los = 0.2 is an unknown key"):
        _with_link(tmp_path, "[loopback.link]\nto_daemon = { los = 0.2 }\n")
    with pytest.raises(ConfigError, match=r"loopback.link.to_vehicle.loss = 2.0 is out of range \(allowed: >= 0.0 and <= 1.0\)"):
        _with_link(tmp_path, "[loopback.link]\nto_vehicle = { loss = 2.0 }\n")
    with pytest.raises(ConfigError, match=r"loopback.link.blackout = 1 is an unknown key"):
        _with_link(tmp_path, "[loopback.link]\nblackout = 1\n")


@pytest.mark.slow
def test_hover_failure_lands_through_duplicating_delaying_relay_lockstep(tmp_path):
    """Lockstep, the relay on the onboard link duplicating 20 % of the datagrams and delaying all by 1 ms, both ways.
    (Reordering is for real-time runs: in lockstep a sample whose closing HIGHRES_IMU overtakes its
    attitude is never answered, and every such tick waits out the lockstep timeout.)"""
    import dataclasses

    from sitl.harness.loopback import run_loopback
    from sitl.harness.scenario import LinkSpec, load_scenario

    imp = Impairment(duplicate=0.2, delay_s=0.001)
    sc = load_scenario(HOVER)
    sc = dataclasses.replace(sc, loopback=dataclasses.replace(sc.loopback, link=LinkSpec(to_daemon=imp, to_vehicle=imp, seed=5)))
    report, _ = run_loopback(sc, tmp_path, progress=lambda *a: None)
    assert report["outcome"] == "landed", report
    relay = report["link"]["relay"]
    assert relay["forward_duplicated"] > 100 and relay["back_duplicated"] > 100


@pytest.mark.exclusive  # real time: its timing must not share the cores with another test
@pytest.mark.slow
def test_the_daemon_measures_a_slow_link_and_redesigns_its_loop_before_the_failure(tmp_path):
    """Issue 8: the loop delay is measured online (TIMESYNC round trips through the relay's
    10 +- 2 ms each way) and the controllers are designed again for it while monitoring;
    then the hover failure ('+' frame, instant motors) lands in real time on that link."""
    import dataclasses

    from sitl.harness.loopback import EventTail, run_loopback
    from sitl.harness.scenario import LinkSpec, load_scenario

    imp = Impairment(delay_s=0.01, jitter_s=0.002)
    sc = load_scenario(HOVER)
    lb = dataclasses.replace(
        sc.loopback, link=LinkSpec(to_daemon=imp, to_vehicle=imp, seed=4), failsafe={"control": {"link_probe_period_s": 0.2}}
    )
    report, _ = run_loopback(dataclasses.replace(sc, loopback=lb), tmp_path, lockstep=False, progress=lambda *a: None)
    tail = EventTail(tmp_path / "failsafe.jsonl")
    tail.poll()
    over = tail.first("link_delay_exceeds_design")
    assert over and 19.0 <= over["rtt_median_ms"] <= 40.0, over
    redesigned = tail.first("loop_redesigned")
    assert redesigned and redesigned["loop_delay_ms"] >= 30.0, redesigned
    detected = tail.first("detected")
    assert detected and detected["ts"] > redesigned["ts"]  # designed for the link before the failure came (ISO times sort)
    assert report["outcome"] == "landed", report
