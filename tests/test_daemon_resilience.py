"""``failsafe run`` through a tumble, a vehicle reboot, a reordering link, lost samples and its own kill -9 (issue 11).

This file plays the vehicle with the same frames as tests/test_daemon_input.py (a PX4
quadrotor hovering at 5 m, system 1, component 1), against the daemon's sans-IO policy
(tests/daemon_proc.py CoreLink) and, where the wiring matters, the real process:

* a tumble at 100 rad/s keeps every attitude sample (only rates beyond any gyro's range
  are refused), and a failure during it is answered against the live sample;
* a vehicle whose clock restarts (a reboot) is asked again for every stream;
* ``kill -9`` of a daemon that is flying the vehicle, restarted at once: the new process
  streams the saved command well within PX4's default override timeout (1 s) and then
  re-detects the failure and engages from telemetry alone.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib

import pytest
import tomli_w

from failsafe.core.settings import load_settings
from failsafe.mavlink import PX4_MAIN_MODE, px4_custom_mode
from sitl.harness.processes import free_udp_ports

from .daemon_proc import DAEMON_CONFIG, CoreLink, DaemonProcess, Vehicle, d
from .sitl_proc import ROOT

OFFBOARD = px4_custom_mode(PX4_MAIN_MODE["OFFBOARD"], 0)
PX4_DEFAULT_COM_OF_LOSS_T_S = 1.0  # PX4 commander_params.c


@pytest.fixture
def link():
    """The sans-IO daemon and a healthy vehicle it has found."""
    v = CoreLink()
    v.take_off()
    return v


@pytest.fixture(params=["core", pytest.param("process", marks=pytest.mark.slow)])
def daemon_vehicle(request):
    """(daemon, vehicle): the sans-IO policy, then the real process on a free loopback port."""
    if request.param == "core":
        v = CoreLink()
        v.take_off()
        return v, v
    return request.getfixturevalue("daemon")


def test_tumble_at_100_rad_s_keeps_its_samples(link):
    proc, vehicle = link, link
    tumble = (100.0, -30.0, 8.0)
    vehicle.fly(0.3, hook=lambda k: vehicle.send(vehicle.attitude(rates=tumble)))  # each sample's attitude again, tumbling
    m = vehicle.fail_motor_and_expect_override(proc, motor=2)
    assert m.time_usec == vehicle.t_us  # it answers the live, tumbling sample
    for _ in range(3):  # beyond any gyro's range (350 rad/s): refused and counted
        vehicle.send(vehicle.attitude(t_us=vehicle.t_us + 1000, rates=(400.0, 0.0, 0.0)))
        vehicle.t_us += 10_000
    stopped = proc.stopped()
    assert stopped["dropped"].get("attitude_out_of_range") == 3, stopped


def test_reboot_asks_for_every_stream_again(link):
    proc, vehicle = link, link
    vehicle.fly(0.3)
    before = _requests(vehicle)
    assert before[d.MAV_CMD_SET_MESSAGE_INTERVAL] >= 1 and before[d.MAV_CMD_REQUEST_MESSAGE] >= 3
    vehicle.advance(0.5)  # the reboot: silence, then a clock that starts again near zero
    vehicle.t_us = 2_000_000
    vehicle.fly(0.5)
    proc.wait_event("vehicle_clock_resync")
    vehicle.poll(0.2)
    after = _requests(vehicle)
    assert after[d.MAV_CMD_SET_MESSAGE_INTERVAL] > before[d.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert after[d.MAV_CMD_REQUEST_MESSAGE] > before[d.MAV_CMD_REQUEST_MESSAGE]
    assert proc.stopped()["counters"].get("handler_errors", 0) == 0


def _requests(vehicle) -> dict:
    out = {d.MAV_CMD_SET_MESSAGE_INTERVAL: 0, d.MAV_CMD_REQUEST_MESSAGE: 0}
    for m in vehicle.received:
        if m.get_type() == "COMMAND_LONG" and m.command in out:
            out[m.command] += 1
    return out


class FailedVehicle(Vehicle):
    """In OFFBOARD with ``failed`` motor dead: its ESC_INFO keeps flagging it."""

    failed: int | None = None

    def heartbeat(self, armed: bool = True):
        if self.failed is None:
            return super().heartbeat(armed)
        base = d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | d.MAV_MODE_FLAG_SAFETY_ARMED
        return d.MAVLink_heartbeat_message(d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_PX4, base, OFFBOARD, d.MAV_STATE_CRITICAL, 3)

    def esc_info_msg(self, failed_motor=None, index=0):
        return super().esc_info_msg(failed_motor or self.failed, index)


@pytest.mark.exclusive  # real time: its timing must not share the cores with another test
@pytest.mark.slow
def test_kill_9_restarted_at_once_streams_within_the_override_timeout(tmp_path):
    """Daemon 1 flies the vehicle and is killed; daemon 2, started at once without --connect,
    streams the saved command within PX4's COM_OF_LOSS_T and then engages from telemetry."""
    (port,) = free_udp_ports(1)
    cfg = tomllib.loads(DAEMON_CONFIG.read_text())
    base = DAEMON_CONFIG.parent
    cfg["airframe"] = str(base / cfg["airframe"])
    cfg["control"]["gains"] = str(base / cfg["control"]["gains"])
    cfg["log"]["tlog_dir"] = str(tmp_path)
    cfg["link"]["listen_port"] = port
    cfg["resume"]["state_file"] = str(tmp_path / "state.json")
    config = tmp_path / "failsafe.toml"
    config.write_text(tomli_w.dumps(cfg))

    def daemon(k: int) -> DaemonProcess:
        p = DaemonProcess(port, tmp_path / f"d{k}.tlog", config=config)
        p.cmd = [a for a in p.cmd if not a.startswith("--connect") and not a.startswith("udpin://")]
        return p

    d1, d2, vehicle = daemon(1).start(), None, FailedVehicle(port)
    try:
        vehicle.take_off(d1)
        vehicle.failed = 2
        vehicle.fail_motor_and_expect_override(d1, motor=2)
        vehicle.fly(0.8)  # streams and writes its state file
        state = json.loads((tmp_path / "state.json").read_text())
        assert state["phase"] in ("ENGAGING", "LANDING") and state["failed_motor"] == 2 and state["off_motors"] == [2, 1]
        os.killpg(d1.proc.pid, signal.SIGKILL)
        d1.proc.wait(5)
        vehicle.received.clear()
        killed = time.monotonic()
        d2 = daemon(2)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        d2.proc = subprocess.Popen(d2.cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                                   start_new_session=True)  # fmt: skip
        threading.Thread(target=d2._reader, daemon=True).start()
        first = None
        while first is None:
            vehicle.fly(0.01)
            first = next((m for m in vehicle.overrides()), None)
            assert time.monotonic() - killed < 10.0, "no override from the restarted daemon"
        gap = time.monotonic() - killed
        assert gap < PX4_DEFAULT_COM_OF_LOSS_T_S, gap
        c = list(first.controls[:4])
        assert c[1] == c[0] == 0.0 and c[2] == c[3] > 0.5  # the saved command: the running pair equal, X-frame motors 2, 1 off
        res = d2.wait_event("resuming", timeout=20)
        assert res["fast_path"] and res["failed_motor"] == 2 and res["fast_path_first_frame_since_exec_ms"] < 1000
        vehicle.fly(1.5)  # its 1 Hz HEARTBEAT says armed and flying: the new daemon engages from telemetry
        det = d2.wait_event("detected", timeout=10)
        assert det["motor"] == 2
        d2.wait_event("fast_path_stopped")
        print(f"kill -> first override of the new process {gap * 1e3:.0f} ms; exec -> first frame "
              f"{res['fast_path_first_frame_since_exec_ms']} ms; exec -> its own first override "
              f"{d2.wait_event('first_override')['since_exec_ms']} ms", file=sys.stderr)  # fmt: skip
    finally:
        for p in (d1, d2):
            if p is not None and p.proc is not None and p.proc.poll() is None:
                os.killpg(p.proc.pid, signal.SIGKILL)
        vehicle.close()


def test_a_reordered_old_heartbeat_is_not_acted_on(link):
    """A HEARTBEAT that arrives after newer frames (a reordering link) carries a stale mode: it is counted, not used."""
    proc, vehicle = link, link
    vehicle.fly(0.2)
    enc = vehicle.enc
    enc.seq = (enc.seq - 5) % 256  # as if sent five frames ago
    vehicle.send(vehicle.heartbeat(armed=False))
    enc.seq = (enc.seq + 5) % 256
    vehicle.fly(0.2)
    vehicle.fail_motor_and_expect_override(proc, motor=2)  # and a failure is still acted on
    assert proc.stopped()["counters"].get("heartbeat_out_of_order") == 1


def test_every_request_to_fly_the_vehicle_travels_behind_an_override_in_one_datagram(link):
    """The policy's datagrams, exactly: the first request to fly the vehicle (PX4: OFFBOARD) goes in the first
    override's datagram, behind it, engage.request_datagrams times, and so does every retry until the vehicle
    confirms (here it never does: it stays in HOLD)."""
    copies = load_settings(DAEMON_CONFIG).engage.request_datagrams
    assert copies >= 2
    link.datagrams.clear()
    link.send(link.esc_info_msg(failed_motor=2))
    link.fly(0.3)
    kinds = [([_kind(m) for m in link.parser_of(frames)], n) for frames, n in link.datagrams]
    first = next(i for i, (g, _) in enumerate(kinds) if "SET_ACTUATOR_CONTROL_TARGET" in g)
    requests = [(g, n) for g, n in kinds if "COMMAND_LONG:176" in g]
    assert kinds[first][0].index("SET_ACTUATOR_CONTROL_TARGET") < kinds[first][0].index("COMMAND_LONG:176")  # at once
    assert all(n == copies and g.index("SET_ACTUATOR_CONTROL_TARGET") < g.index("COMMAND_LONG:176") for g, n in requests)
    assert len(requests) >= 25, len(requests)  # retried about every 10 ms sample over 0.3 s
    assert link.events("engaging") and not link.events("control_confirmed")


def _kind(m) -> str:
    return m.get_type() if m.get_type() != "COMMAND_LONG" else f"COMMAND_LONG:{m.command}"


@pytest.mark.slow
def test_every_mode_request_travels_behind_an_override_in_one_datagram_on_the_wire(daemon):
    """Issue 11: the OFFBOARD request goes with the first override, in the same datagram behind it
    (a datagram arrives whole or not at all, so no link can let the request overtake the stream),
    each such datagram engage.request_datagrams times, and the retries, until the vehicle
    confirms, likewise.  Here the vehicle never confirms (it stays in HOLD)."""
    proc, vehicle = daemon
    vehicle.send(vehicle.esc_info_msg(failed_motor=2))
    datagrams: list[list[str]] = []
    end = time.monotonic() + 0.3
    while time.monotonic() < end:
        vehicle.tick()
        tick_end = time.monotonic() + 0.01
        while (left := tick_end - time.monotonic()) > 0:
            msgs = vehicle.link.recv(left)
            if msgs:
                datagrams.append([_kind(m) for m in msgs])
    first_override = next(i for i, g in enumerate(datagrams) if "SET_ACTUATOR_CONTROL_TARGET" in g)
    requests = [i for i, g in enumerate(datagrams) if "COMMAND_LONG:176" in g]
    assert requests and requests[0] == first_override, datagrams[first_override : first_override + 3]  # at once
    copies = load_settings(DAEMON_CONFIG).engage.request_datagrams
    assert copies >= 2
    for k in range(1, copies):
        assert datagrams[first_override + k] == datagrams[first_override]  # the request's datagram, every copy
    for i in requests:
        g = datagrams[i]
        assert g.index("SET_ACTUATOR_CONTROL_TARGET") < g.index("COMMAND_LONG:176"), g
    assert len(requests) >= copies * 10, len(requests)  # retried about every 10 ms sample over 0.3 s, every copy
    proc.wait_event("engaging")


@pytest.mark.exclusive  # real time: the vehicle's 10 ms ticks; the CI run of 82d7445 answered 14 of 30 beside a solve
def test_a_lost_sample_is_dead_reckoned_and_its_step_taken_on_time(daemon_vehicle):
    """While flying the vehicle, a sample that does not come 1.5 periods after the last is
    predicted from the last real one (telemetry.predict_max_s): every other sample is lost
    here, and the daemon still answers the lost ones' instants (their time_usec, 10 ms after
    the real sample before) with an override; a late real sample after its prediction is not
    stepped twice."""
    proc, vehicle = daemon_vehicle
    vehicle.fail_motor_and_expect_override(proc)
    sent, lost = set(), set()
    next_t = time.monotonic()
    for k in range(60):
        vehicle.t_us += 10_000
        if k % 2 == 0:
            for msg in (vehicle.attitude(), vehicle.position(), vehicle.esc_status(), vehicle.outputs(), vehicle.imu()):
                vehicle.send(msg)
            sent.add(vehicle.t_us)
        else:
            lost.add(vehicle.t_us)
        next_t += 0.01
        vehicle.poll(0.01 if isinstance(vehicle, CoreLink) else next_t - time.monotonic())
    vehicle.poll(0.05)
    answered = {m.time_usec for m in vehicle.overrides()}
    # without prediction none of the lost instants is answered; this vehicle's own 10 ms ticks
    # jitter on a loaded machine (then a real sample may come before its prediction is due)
    assert len(answered & lost) >= 0.5 * len(lost), (len(answered & lost), len(lost))
    assert len(answered & sent) >= 0.5 * len(sent), (len(answered & sent), len(sent))
    if isinstance(vehicle, CoreLink):  # on the simulated clock there is no jitter: every instant is answered
        assert lost <= answered and sent <= answered, (sorted(lost - answered), sorted(sent - answered))
        assert vehicle.core.counters["samples_predicted"] >= len(lost)
