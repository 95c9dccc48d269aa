"""The real ``failsafe run`` for tests, and a vehicle to fly against it or against its sans-IO core.

:class:`DaemonProcess` is the real console entry point in a subprocess with its JSON event log
captured; :class:`Vehicle` plays a healthy PX4 quadrotor (system 1, component 1) on loopback UDP
with frames of the project's dialect; :class:`CoreLink` plays the same vehicle straight into a
:class:`~failsafe.daemon.policy.DaemonCore` on a simulated clock (no process, no socket), with the
same interface, so that a test body can run against either.
"""

from __future__ import annotations

import json
import math
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

from failsafe.control.controllers import load_gains
from failsafe.core.settings import load_settings
from failsafe.daemon import policy as p
from failsafe.mavlink import PX4_AUTO_SUB_MODE, PX4_MAIN_MODE, dialect, new_encoder, new_parser, parse_datagram, px4_custom_mode
from failsafe.model.airframe import load_airframe
from failsafe.model.resources import data_dir

from .sitl_proc import ROOT, MavClient, SitlProcess

FAILSAFE_DATA = data_dir("failsafe")

d = dialect
DAEMON_CONFIG = FAILSAFE_DATA / "failsafe.toml"
AIRFRAME = load_airframe(FAILSAFE_DATA / "airframes" / "paper_x.toml")  # the shipped config's airframe
VEHICLE = (1, 1)
DAEMON_ID = (1, 191)
HOLD = px4_custom_mode(PX4_MAIN_MODE["AUTO"], PX4_AUTO_SUB_MODE["LOITER"])
HOVER_FRACTION = AIRFRAME.hover_motor_speed_quad_rad_s / AIRFRAME.motor_speed_max_rad_s
HOVER_RPM = round(AIRFRAME.hover_motor_speed_quad_rad_s * 60.0 / (2.0 * math.pi))
# the daemon acts on these; a fuzzed frame of one of them from the vehicle would be a real input
HANDLED = {
    d.MAVLINK_MSG_ID_HEARTBEAT,
    d.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    d.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    d.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    d.MAVLINK_MSG_ID_HIGHRES_IMU,
    d.MAVLINK_MSG_ID_ESC_INFO,
    d.MAVLINK_MSG_ID_ESC_STATUS,
    d.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS,
    d.MAVLINK_MSG_ID_STATUSTEXT,
    d.MAVLINK_MSG_ID_COMMAND_ACK,
}
ENGAGED = ("detected", "engaging", "first_override")


# ---- the daemon process --------------------------------------------------------------------------
class DaemonProcess(SitlProcess):
    """``failsafe run`` in a subprocess with its JSON event log captured.

    Reuses :class:`SitlProcess`'s log reader, ``wait_for`` and ``stop`` (SIGTERM, then
    SIGKILL of the process group): only the command line and the ready line differ.
    """

    def __init__(self, port: int, tlog, config=DAEMON_CONFIG):
        super().__init__(onboard_remote=1, gcs_remote=1)
        self.port = port
        self.cmd = [sys.executable, "-m", "failsafe", "run", "--config", str(config),
                    "--connect", f"udpin://127.0.0.1:{port}", "--log-format", "json", "--tlog", str(tlog)]  # fmt: skip
        self._reader_thread: threading.Thread | None = None

    def start(self, timeout: float = 30.0) -> DaemonProcess:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            self.cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True
        )
        self._reader_thread = threading.Thread(target=self._reader, daemon=True)
        self._reader_thread.start()
        self.wait_for(r'"event": "started"', timeout)
        return self

    def stop(self, timeout: float = 10.0) -> int | None:
        rc = super().stop(timeout)
        if self._reader_thread is not None:
            self._reader_thread.join(5.0)  # every line the process wrote is in self.lines
        return rc

    def events(self, name: str | None = None) -> list[dict]:
        with self._cond:
            lines = list(self.lines)
        out = []
        for line in lines:
            if line.startswith("{"):
                ev = json.loads(line)
                if name is None or ev["event"] == name:
                    out.append(ev)
        return out

    def wait_event(self, name: str, pred=lambda ev: True, timeout: float = 5.0, after: int = 0) -> dict:
        """The first ``name`` event (from the ``after``-th on) that satisfies ``pred``, waiting up to ``timeout`` s."""
        end = time.monotonic() + timeout
        while True:
            for ev in self.events(name)[after:]:
                if pred(ev):
                    return ev
            assert self.proc.poll() is None, f"the daemon exited ({self.proc.returncode}):\n{self.log_text()[-3000:]}"
            if time.monotonic() > end:
                raise AssertionError(f"no {name!r} event within {timeout} s; log tail:\n{self.log_text()[-3000:]}")
            time.sleep(0.02)

    def stopped(self) -> dict:
        """SIGTERM; the exit status must be 0 and the last event ``stopped`` (counters and drops)."""
        rc = self.stop()
        assert rc == 0, self.log_text()[-3000:]
        assert "Traceback" not in self.log_text(), self.log_text()[-3000:]
        (ev,) = self.events("stopped")
        return ev


def udp_socket_stats(port: int) -> tuple[int, int] | None:
    """(bytes queued, datagrams dropped) of the UDP socket bound to 127.0.0.1:``port``, from Linux's /proc/net/udp."""
    try:
        rows = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return None
    addr = struct.unpack("=I", socket.inet_aton("127.0.0.1"))[0]  # the kernel prints it in host byte order
    want = f"{addr:08X}:{port:04X}"
    for row in rows:
        f = row.split()
        if f[1] == want:
            return int(f[4].split(":")[1], 16), int(f[-1])
    return None


def wait_queue_below(port: int, limit: int, timeout: float = 20.0) -> None:
    """Wait until the daemon has read its receive queue down to ``limit`` bytes (or its socket is gone)."""
    end = time.monotonic() + timeout
    while (s := udp_socket_stats(port)) is not None and s[0] > limit:
        assert time.monotonic() < end, f"the daemon did not read its socket for {timeout} s (queue {s[0]} bytes)"
        time.sleep(0.0005)


# ---- the vehicle ----------------------------------------------------------------------------------
class Telemetry:
    """Messages of a healthy PX4 quadrotor hovering at 5 m in HOLD; ``t_us`` is its clock (starts at 1000 s)."""

    def __init__(self, t0_s: float = 1000.0):
        self.t_us = int(t0_s * 1e6)
        self.sent = 0
        self.ticks = 0

    def send(self, msg) -> None:
        raise NotImplementedError  # a subclass puts the message on its link

    def status(self) -> None:
        self.send(self.heartbeat())
        self.send(self.landed())

    def sample(self) -> None:
        """The next 10 ms sample, HIGHRES_IMU last (it closes the sample)."""
        self.t_us += 10_000
        for msg in (self.attitude(), self.position(), self.esc_status(), self.outputs(), self.imu()):
            self.send(msg)

    def tick(self) -> None:
        """One 10 ms tick: the status at 1 Hz, the sample, ESC_INFO at 10 Hz."""
        if self.ticks % 100 == 0:
            self.status()
        self.sample()
        if self.ticks % 10 == 0:
            self.send(self.esc_info_msg())
        self.ticks += 1

    def heartbeat(self, armed: bool = True):
        base = d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (d.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        return d.MAVLink_heartbeat_message(d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_PX4, base, HOLD, d.MAV_STATE_ACTIVE, 3)

    def landed(self, state: int = d.MAV_LANDED_STATE_IN_AIR):
        return d.MAVLink_extended_sys_state_message(d.MAV_VTOL_STATE_UNDEFINED, state)

    def attitude(self, t_us=None, q=(1.0, 0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0)):
        return d.MAVLink_attitude_quaternion_message((self.t_us if t_us is None else t_us) // 1000, *q, *rates)

    def position(self, t_us=None, pos=(0.0, 0.0, -5.0), vel=(0.0, 0.0, 0.0)):
        return d.MAVLink_local_position_ned_message((self.t_us if t_us is None else t_us) // 1000, *pos, *vel)

    def esc_status(self, t_us=None, current=(5.0,) * 4, rpm=(HOVER_RPM,) * 4):
        return d.MAVLink_esc_status_message(0, self.t_us if t_us is None else t_us, list(rpm), [12.6] * 4, list(current))

    def outputs(self, t_us=None, fractions=(HOVER_FRACTION,) * 4):
        return d.MAVLink_actuator_output_status_message(self.t_us if t_us is None else t_us, 0b1111, list(fractions) + [0.0] * 28)

    def imu(self, t_us=None):
        return d.MAVLink_highres_imu_message(
            self.t_us if t_us is None else t_us, 0, 0, -9.81, 0, 0, 0, 0, 0, 0, 1013, 0, 0, 20, 0
        )

    def esc_info_msg(self, failed_motor: int | None = None, index: int = 0):
        flags, online = [0] * 4, 0b1111
        if failed_motor:
            flags[failed_motor - 1] = d.ESC_FAILURE_GENERIC
            online &= ~(1 << (failed_motor - 1))
        return d.MAVLink_esc_info_message(index, self.t_us, 0, 4, d.ESC_CONNECTION_TYPE_DSHOT, online, flags, [0] * 4, [35] * 4)


class Vehicle(Telemetry):
    """The healthy vehicle on the daemon's onboard link (system 1, component 1), in real time.

    Armed HEARTBEAT (1 Hz) with EXTENDED_SYS_STATE in air; every 10 ms a sample:
    ATTITUDE_QUATERNION, LOCAL_POSITION_NED, ESC_STATUS (hover rpm), ACTUATOR_OUTPUT_STATUS
    (the hover command, which the daemon requests for its rpm check) and HIGHRES_IMU
    last; ESC_INFO (all online, no flags) at 10 Hz.
    """

    def __init__(self, daemon_port: int, t0_s: float = 1000.0):
        super().__init__(t0_s)
        self.link = MavClient(*VEHICLE).connect(daemon_port)
        self.received: list = []

    # sending
    def send(self, msg) -> None:
        self.link.send(msg)
        self.sent += 1

    def send_raw(self, data: bytes) -> None:
        self.link.send_raw(data)
        self.sent += 1

    # receiving
    def poll(self, seconds: float) -> None:
        self.received += self.link.collect(seconds)

    def fly(self, seconds: float | None = None, stop: threading.Event | None = None, hook=None) -> None:
        """Healthy telemetry in real time for ``seconds`` (or until ``stop``); ``hook(k)`` runs after tick k."""
        n = None if seconds is None else round(seconds * 100)
        k = 0
        next_t = time.monotonic()
        while (n is None or k < n) and not (stop is not None and stop.is_set()):
            self.tick()
            if hook is not None:
                hook(k)
            k += 1
            next_t += 0.01
            self.poll(next_t - time.monotonic())

    def overrides(self) -> list:
        return [m for m in self.received if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET"]

    def take_off(self, proc: DaemonProcess) -> None:
        """Fly until the daemon has found us and answered with its HEARTBEAT."""
        self.fly(0.3)
        proc.wait_event("vehicle_found")
        end = time.monotonic() + 5.0
        while not any(
            m.get_type() == "HEARTBEAT" and (m.get_srcSystem(), m.get_srcComponent()) == DAEMON_ID for m in self.received
        ):
            assert time.monotonic() < end, "the daemon never sent its HEARTBEAT to the vehicle"
            self.fly(0.1)

    def fail_motor_and_expect_override(self, proc: DaemonProcess, motor: int = 2):
        """A real ESC failure flag: the daemon must answer with an override at once (it is still monitoring)."""
        assert not self.overrides(), "an override before any real failure"
        self.send(self.esc_info_msg(failed_motor=motor))
        m = self.link.wait("SET_ACTUATOR_CONTROL_TARGET", timeout=2.0, seen=self.received)
        assert (m.get_srcSystem(), m.get_srcComponent()) == DAEMON_ID
        assert (m.target_system, m.target_component, m.group_mlx) == (*VEHICLE, 0)
        b = AIRFRAME.birotor(motor)
        controls = list(m.controls[:4])
        assert all(math.isfinite(c) and 0.0 <= c <= 1.0 for c in controls), controls
        for off in b.off_motors:
            assert controls[off - 1] == 0.0, (off, controls)
        for on in (b.plus_motor, b.minus_motor):
            assert controls[on - 1] > 0.3, (on, controls)  # the running pair carries the vehicle
        det = proc.wait_event("detected")
        assert (det["motor"], det["source"]) == (motor, "esc_failure_flags")
        proc.wait_event("engaging")
        return m

    def close(self) -> None:
        self.link.close()


def assert_never_engaged(proc, vehicle) -> None:
    """Nothing engaged: no event of an engagement, no override, no handler error (and the process still runs)."""
    if isinstance(proc, DaemonProcess):
        assert proc.proc.poll() is None, proc.log_text()[-3000:]
    for name in ENGAGED:
        assert not proc.events(name), (name, proc.events(name))
    assert not vehicle.overrides()
    assert not proc.events("handler_error"), proc.events("handler_error")


# ---- the same vehicle, straight into the sans-IO core ------------------------------------------------
VEHICLE_ADDR = ("127.0.0.1", 14580)
OTHER_ADDR = ("127.0.0.1", 14581)


class _Address:
    """A second sender on the daemon's port (MavClient's ``send_raw``/``send`` for :class:`CoreLink`)."""

    def __init__(self, link: CoreLink, addr, system: int = 2, component: int = 1):
        self.link, self.addr, self.enc = link, addr, new_encoder(system, component)

    def send(self, msg) -> None:
        self.link.deliver(bytes(msg.pack(self.enc)), self.addr)

    def send_raw(self, data: bytes) -> None:
        self.link.deliver(data, self.addr)

    def drain(self) -> None:
        return None

    def close(self) -> None:
        return None


class CoreLink(Telemetry):
    """A healthy vehicle flying the daemon's sans-IO policy (:class:`~failsafe.daemon.policy.DaemonCore`) on a
    simulated clock: the interface of :class:`Vehicle` and :class:`DaemonProcess` in one object, with no process,
    no socket and no waiting.  Every tick of the real service (the override stream every control period, the
    heartbeat, the blind check, the counters, the prediction timer) runs at its simulated time."""

    def __init__(self, settings=None, *, t0_s: float = 1000.0, connect: str = "udpin://127.0.0.1:14540", wall0_s: float = 50.0):
        super().__init__(t0_s)
        self.s = settings or load_settings(DAEMON_CONFIG)
        gains = load_gains(self.s.control.controller, self.s.path(self.s.control.gains))
        self.now = wall0_s
        self.core = p.DaemonCore(self.s, load_airframe(self.s.path(self.s.airframe)), gains, now_s=self.now, connect=connect,
                                 clock=lambda: self.now)  # fmt: skip
        self.enc = new_encoder(*VEHICLE)
        self.parser = new_parser()
        self.actions: list = []
        self.received: list = []  # what the daemon sent to the vehicle's address, parsed
        self.datagrams: list[tuple] = []  # (frames, copies) of every datagram to the vehicle
        self._timer_due: float | None = None
        period = 1.0 / self.s.control.rate_hz
        self._periodic = [[period, self.now + period, self.core.stream_tick], [1.0 / self.s.link.heartbeat_hz, self.now + 1.0, self.core.heartbeat],
                          [1.0, self.now + 1.0, self.core.blind_check], [p.STATS_PERIOD_S, self.now + p.STATS_PERIOD_S, lambda now: self.core.stats()]]  # fmt: skip
        self._take(self.core.start(self.now))

    # the daemon's side
    def _take(self, acts: list) -> None:
        self.actions += acts
        for a in acts:
            if isinstance(a, p.Send) and a.to == VEHICLE_ADDR:
                self.datagrams.append((a.frames, a.copies))
                self.received += parse_datagram(self.parser, b"".join(a.frames)).messages
            elif isinstance(a, p.PredictionTimer):
                self._timer_due = None if a.after_s is None else self.now + a.after_s

    def parser_of(self, frames) -> list:
        """The messages of one datagram's ``frames``."""
        return parse_datagram(new_parser(), b"".join(frames)).messages

    def deliver(self, data: bytes, addr) -> None:
        self._take(self.core.receive(data, addr, self.now))

    def advance(self, seconds: float) -> None:
        """Let ``seconds`` of wall time pass: every timer and periodic task that falls due runs at its time."""
        end = self.now + seconds
        while True:
            due = [(t, i) for i, (_, t, _) in enumerate(self._periodic)]
            if self._timer_due is not None:
                due.append((self._timer_due, -1))
            t, i = min(due)
            if t > end + 1e-12:
                break
            self.now = t
            if i < 0:
                self._timer_due = None
                self._take(self.core.prediction_due(self.now))
            else:
                task = self._periodic[i]
                task[1] += task[0]
                self._take(task[2](self.now))
        self.now = end

    # the vehicle's side (Vehicle's interface)
    def send(self, msg) -> None:
        self.deliver(bytes(msg.pack(self.enc)), VEHICLE_ADDR)
        self.sent += 1

    def send_raw(self, data: bytes) -> None:
        self.deliver(data, VEHICLE_ADDR)
        self.sent += 1

    def other(self, addr=OTHER_ADDR, system: int = 2, component: int = 1) -> _Address:
        return _Address(self, addr, system, component)

    def fly(self, seconds: float, hook=None) -> None:
        """Healthy telemetry for ``seconds`` of simulated time; ``hook(k)`` runs after tick k."""
        for k in range(round(seconds * 100)):
            self.tick()
            if hook is not None:
                hook(k)
            self.advance(0.01)

    def poll(self, seconds: float) -> None:
        self.advance(seconds)

    def overrides(self) -> list:
        return [m for m in self.received if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET"]

    def take_off(self, proc=None) -> None:
        self.fly(0.3)
        assert self.events("vehicle_found") and any(m.get_type() == "HEARTBEAT" for m in self.received)

    def fail_motor_and_expect_override(self, proc=None, motor: int = 2):
        assert not self.overrides(), "an override before any real failure"
        self.send(self.esc_info_msg(failed_motor=motor))
        m = self.overrides()[0]
        assert (m.get_srcSystem(), m.get_srcComponent()) == DAEMON_ID
        assert (m.target_system, m.target_component, m.group_mlx) == (*VEHICLE, 0)
        b = AIRFRAME.birotor(motor)
        controls = list(m.controls[:4])
        for off in b.off_motors:
            assert controls[off - 1] == 0.0, (off, controls)
        for on in (b.plus_motor, b.minus_motor):
            assert controls[on - 1] > 0.3, (on, controls)
        (det,) = self.events("detected")
        assert (det["motor"], det["source"]) == (motor, "esc_failure_flags")
        assert self.events("engaging")
        return m

    def close(self) -> None:
        return None

    # the daemon's log (DaemonProcess's interface)
    def events(self, name: str | None = None) -> list[dict]:
        return [{"event": a.name, **a.fields} for a in self.actions if isinstance(a, p.Log) and (name is None or a.name == name)]

    def typed(self, cls) -> list:
        """The typed events of class ``cls`` the daemon logged."""
        return [a.event for a in self.actions if isinstance(a, p.Log) and isinstance(a.event, cls)]

    def wait_event(self, name: str, pred=lambda ev: True, timeout: float = 5.0, after: int = 0) -> dict:
        """The first ``name`` event (from the ``after``-th on) that satisfies ``pred``, within ``timeout`` s of simulated time."""
        end = self.now + timeout
        while True:
            for ev in self.events(name)[after:]:
                if pred(ev):
                    return ev
            assert self.now <= end, f"no {name!r} event within {timeout} s (simulated)"
            self.advance(0.01)

    def stopped(self, reason: str = "SIGTERM") -> dict:
        self._take(self.core.shutdown(reason, self.now))
        (ev,) = self.events("stopped")
        return ev

    def proc_alive(self) -> bool:
        return True
