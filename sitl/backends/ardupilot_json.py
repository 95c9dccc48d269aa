"""Our model-(1) physics as ArduPilot SITL's JSON physics backend (``sitl ardupilot-json``).

ArduPilot (``arducopter --model JSON:127.0.0.1``) sends one binary servo packet per
physics frame to UDP 9002 + 10 x instance and waits for one JSON sensor line back
(``libraries/SITL/SIM_JSON.cpp``; ``../shared/ardupilot/reference/``):

  servo packet, little-endian: uint16 magic 18458, uint16 frame_rate (Hz), uint32 frame_count,
  uint16 pwm[16]   (magic 29569 and pwm[32] when SERVO_32_ENABLE = 1)

  reply: ``\\n{"timestamp":T,"imu":{"gyro":[p,q,r],"accel_body":[x,y,z]},"position":[N,E,D],
  "velocity":[vN,vE,vD],"quaternion":[w,x,y,z]}\\n``

Lockstep, exactly as SIM_JSON.cpp expects it: ArduPilot increments its frame_count only
after it parsed a reply, so a repeated count (its resend after 1 s without a reply, and
once at start) gets the last reply again without a step; a count that goes backwards is
ArduPilot restarting, and the physics restarts too; a new count steps the physics by
1/frame_rate.  The parser skips ``strlen(key)+2`` characters after a key, so the line has
no spaces; ``accel_body`` is the specific force (-g on z at rest, level).

This module has a pure core (:func:`parse_servo_packet`, :class:`JsonPhysics`: no sockets,
no clock) and the UDP I/O (:func:`serve`).  The core uses the SITL's own pieces: the
:class:`sitl.model.physics.Plant` (physical gyroscopics, ground contact, the airframe's motor
lag), the noise and gusts of ``sitl/data/sitl.toml`` (as :class:`sitl.vehicle.core.Vehicle` applies
them, per sample) and the touchdown classification of :mod:`sitl.model.touchdown`.
"""

from __future__ import annotations

import json
import math
import select
import signal
import socket
import struct
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from failsafe.model.airframe import Airframe, load_airframe
from failsafe.model.resources import data_file, resolve
from failsafe.model.rotation import quat_from_rotvec, quat_multiply, quat_to_rotmat, tilt_deg
from failsafe.model.specs import ConfigError, load_with_base_dir, spec
from sitl.model.config import SitlConfig, load_sitl_config
from sitl.model.physics import E_WIND, H_LIMIT, H_SCALE, X_MOTOR, X_OMEGA, X_POS, X_QUAT, X_VEL, Environment, Plant, State
from sitl.model.touchdown import classify_touchdown, lowest_point_down_m

MAGIC_16 = 18458
MAGIC_32 = 29569
PACKET_16 = struct.Struct("<HHI16H")
PACKET_32 = struct.Struct("<HHI32H")
FRAME_RATE_MIN_HZ = 100  # the Plant's step must be <= 10 ms
FRAME_RATE_MAX_HZ = 20000
AIRBORNE_CLEARANCE_M = 0.05  # as sitl.vehicle.core
AIRBORNE_MIN_S = 0.1

DEFAULT_CONFIG = data_file("sitl", "ardupilot", "json_backend.toml")


# ---- configuration -----------------------------------------------------------------------


@dataclass(frozen=True)
class JsonLinkConfig:
    bind_host: str = spec()
    base_port: int = spec(ge=1, le=65535)


@dataclass(frozen=True)
class PwmConfig:
    min_us: int = spec(ge=500, le=2500, unit="us")
    max_us: int = spec(ge=500, le=2500, unit="us")

    def _validate(self, source: str, prefix: str) -> None:
        if self.max_us <= self.min_us:
            raise ConfigError(source, prefix + "max_us", self.max_us, f"> min_us = {self.min_us}", "is not above min_us")


@dataclass(frozen=True)
class ServoMotor:
    servo: int = spec(ge=1, le=32)
    angle_deg: float = spec(ge=-360.0, le=360.0, unit="deg")
    spin: str = spec(choices=("cw", "ccw"))


@dataclass(frozen=True)
class JsonBackendConfig:
    sitl: str = spec()
    airframe: str = spec()
    link: JsonLinkConfig = spec()
    pwm: PwmConfig = spec()
    motors: tuple[ServoMotor, ...] = spec(length=4)
    base_dir: str = spec(default=".")

    def _validate(self, source: str, prefix: str) -> None:
        servos = [m.servo for m in self.motors]
        if len(set(servos)) != 4:
            raise ConfigError(source, prefix + "motors", servos, "four different servo outputs", "repeats a servo")

    def load_sitl(self) -> SitlConfig:
        return load_sitl_config(resolve(self.sitl, self.base_dir))

    def load_airframe(self) -> Airframe:
        return load_airframe(resolve(self.airframe, self.base_dir))


def load_backend_config(path: str | Path = DEFAULT_CONFIG) -> JsonBackendConfig:
    return load_with_base_dir(JsonBackendConfig, path)


def servo_to_motor_map(cfg: JsonBackendConfig, airframe: Airframe, source: str = "json backend config") -> tuple[int, ...]:
    """0-based servo index driving each airframe motor (index i = motor i+1), matched by angle and spin."""
    out = []
    for m in airframe.motors_by_number:
        hits = [s for s in cfg.motors if abs((s.angle_deg - m.angle_deg + 180.0) % 360.0 - 180.0) < 1.0 and s.spin == m.spin]
        if len(hits) != 1:
            raise ConfigError(
                source,
                "motors",
                [(s.servo, s.angle_deg, s.spin) for s in cfg.motors],
                f"exactly one servo at airframe {airframe.name!r} motor {m.number}'s angle {m.angle_deg:g} deg, spin {m.spin}",
                f"matches {len(hits)}",
            )
        out.append(hits[0].servo - 1)
    return tuple(out)


# ---- the protocol ------------------------------------------------------------------------


class PacketError(ValueError):
    """A datagram that is not an ArduPilot servo packet."""


@dataclass(frozen=True)
class ServoPacket:
    frame_rate_hz: int
    frame_count: int
    pwm_us: tuple[int, ...]


def parse_servo_packet(data: bytes) -> ServoPacket:
    """Decode a servo packet (16 or 32 channels); :class:`PacketError` names what is wrong."""
    if len(data) < 2:
        raise PacketError(f"servo packet of {len(data)} bytes (allowed: {PACKET_16.size} or {PACKET_32.size})")
    magic = int.from_bytes(data[:2], "little")
    if magic == MAGIC_16:
        st = PACKET_16
    elif magic == MAGIC_32:
        st = PACKET_32
    else:
        raise PacketError(f"servo packet magic {magic} (allowed: {MAGIC_16} with 16 channels, {MAGIC_32} with 32)")
    if len(data) != st.size:
        raise PacketError(f"servo packet with magic {magic} has {len(data)} bytes (allowed: {st.size})")
    vals = st.unpack(data)
    rate = vals[1]
    if not FRAME_RATE_MIN_HZ <= rate <= FRAME_RATE_MAX_HZ:
        raise PacketError(f"servo packet frame_rate {rate} Hz (allowed: {FRAME_RATE_MIN_HZ}..{FRAME_RATE_MAX_HZ} Hz)")
    return ServoPacket(rate, vals[2], vals[3:])


def format_sensor_line(t_s: float, gyro_frd, accel_frd, pos_ned, vel_ned, quat_wxyz) -> bytes:
    """The JSON reply, preceded and terminated by a newline, with no spaces (SIM_JSON's parser)."""
    g, a, p, v, q = gyro_frd, accel_frd, pos_ned, vel_ned, quat_wxyz
    return (
        f'\n{{"timestamp":{t_s:.9f},"imu":{{"gyro":[{g[0]:.7f},{g[1]:.7f},{g[2]:.7f}],'
        f'"accel_body":[{a[0]:.6f},{a[1]:.6f},{a[2]:.6f}]}},'
        f'"position":[{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}],"velocity":[{v[0]:.6f},{v[1]:.6f},{v[2]:.6f}],'
        f'"quaternion":[{q[0]:.8f},{q[1]:.8f},{q[2]:.8f},{q[3]:.8f}]}}\n'
    ).encode()


# ---- the pure core -----------------------------------------------------------------------


class JsonPhysics:
    """The vehicle behind the JSON protocol: one :meth:`handle` per servo packet.

    Sim time is kept in integer nanoseconds (each frame adds round(1e9 / frame_rate)).
    ``failed`` motors (airframe numbering) are off in the physics: no thrust, no drag
    torque, the rotor stops (the backend-side failure; ArduPilot's own SIM_ENGINE_FAIL /
    SIM_ENGINE_MUL act on the PWM before it gets here).
    """

    def __init__(self, cfg: JsonBackendConfig, sitl: SitlConfig, airframe: Airframe, *, seed: int | None = None):
        self.cfg = cfg
        self.sitl = sitl
        self.af = airframe
        self.seed = sitl.seed if seed is None else seed
        self.servo_of_motor = servo_to_motor_map(cfg, airframe)
        self.pwm_min = float(cfg.pwm.min_us)
        self.pwm_span = float(cfg.pwm.max_us - cfg.pwm.min_us)
        self.w_max = airframe.motor_speed_max_rad_s
        self.ground_down_m = sitl.vehicle.ground_down_m
        w = sitl.wind
        self.env = Environment(
            wind_ned_m_s=tuple(w.wind_ned_m_s),
            linear_drag_n_s_m=w.linear_drag_n_s_m,
            ground=True,
            ground_down_m=self.ground_down_m,
        )
        n = sitl.noise
        self.noise_sd = n.sd
        self.failed = [False] * 4
        self.counters = {"frames": 0, "repeated": 0, "skipped": 0, "resets": 0}
        self.touchdowns: list[dict] = []
        self.events: list[str] = []
        self.reset()
        # compile (or load from numba's cache) the physics kernels now, not on ArduPilot's first frame
        Plant(airframe, State.at_rest(), gyroscopics=sitl.vehicle.gyroscopics, env=self.env).advance(np.zeros(4), 1)

    def reset(self) -> None:
        """The vehicle at rest on the ground at the origin, heading north, sim time 0."""
        af, sitl = self.af, self.sitl
        rest_down_m = (
            self.ground_down_m - af.landing_gear_height_m + af.mass_kg * af.gravity_m_s2 / (4 * self.env.contact_stiffness_n_m)
        )
        self.plant = Plant(
            af, State.at_rest(pos_ned_m=(0.0, 0.0, rest_down_m)), gyroscopics=sitl.vehicle.gyroscopics, env=self.env
        )
        self._apply_health()
        noise_seq, gust_seq = np.random.SeedSequence(self.seed).spawn(2)
        self.noise_rng = np.random.default_rng(noise_seq)
        self.gust_rng = np.random.default_rng(gust_seq)
        self.wind_ned = np.array(sitl.wind.wind_ned_m_s, float)
        self.gust_ned = np.zeros(3)
        self.t_ns = 0
        self.last_frame: int | None = None
        self.frame_rate_hz = 0
        self.pwm_us: tuple[int, ...] = ()
        self.motor_cmd_rad_s = np.zeros(4)
        self.accel_ned = np.zeros(3)
        self.airborne = False
        self.clear_time_s = 0.0
        self.max_altitude_m = 0.0
        self.last_reply = self._reply()

    @property
    def t_s(self) -> float:
        return self.t_ns * 1e-9

    @property
    def x(self) -> np.ndarray:
        return self.plant.x

    def set_failed(self, motor: int, failed: bool) -> None:
        if not (isinstance(motor, int) and 1 <= motor <= 4):
            raise ValueError(f"motor = {motor!r} out of range (allowed: 1..4)")
        if self.failed[motor - 1] != failed:
            self.failed[motor - 1] = failed
            self.events.append(f"t={self.t_s:.3f}s motor {motor} {'OFF (backend)' if failed else 'restored'}")
        self._apply_health()

    def _apply_health(self) -> None:
        h = self.plant.health
        for i, f in enumerate(self.failed):
            h[i, H_SCALE], h[i, H_LIMIT] = (0.0, 0.0) if f else (1.0, self.w_max)

    def motor_commands(self, pwm_us) -> np.ndarray:
        """Rotor speed commands (rad/s, airframe order) from the PWMs: linear from pwm.min_us..max_us to 0..w_max."""
        out = self.motor_cmd_rad_s
        for i, ch in enumerate(self.servo_of_motor):
            pwm = pwm_us[ch] if ch < len(pwm_us) else 0
            out[i] = self.w_max * min(max((pwm - self.pwm_min) / self.pwm_span, 0.0), 1.0)
        return out

    def handle(self, pkt: ServoPacket) -> bytes:
        """The reply to one servo packet (lockstep with ArduPilot's frame_count)."""
        last = self.last_frame
        if last is not None and pkt.frame_count == last:
            self.counters["repeated"] += 1
            return self.last_reply
        if last is not None and pkt.frame_count < last:
            self.counters["resets"] += 1
            self.events.append(f"frame_count went back from {last} to {pkt.frame_count}: ArduPilot restarted, physics reset")
            self.reset()
            last = None
        self.pwm_us = pkt.pwm_us
        self.frame_rate_hz = pkt.frame_rate_hz
        if last is not None:
            if pkt.frame_count > last + 1:
                self.counters["skipped"] += pkt.frame_count - last - 1
            self._step(pkt.frame_rate_hz)
            self.counters["frames"] += 1
        self.last_frame = pkt.frame_count
        self.last_reply = self._reply()
        return self.last_reply

    def _step(self, rate_hz: int) -> None:
        dt_ns = int(round(1e9 / rate_hz))
        dt = dt_ns * 1e-9
        plant, x, af = self.plant, self.plant.x, self.af
        cmd = self.motor_commands(self.pwm_us)
        w = self.sitl.wind
        if w.gust_sd_m_s > 0.0:  # first-order Gauss-Markov per axis, as sitl.vehicle.core (per frame here)
            phi = math.exp(-dt / w.gust_time_constant_s)
            self.gust_ned = phi * self.gust_ned + w.gust_sd_m_s * math.sqrt(1.0 - phi * phi) * self.gust_rng.standard_normal(3)
        plant.env[E_WIND : E_WIND + 3] = self.wind_ned + self.gust_ned
        plant.dt_s = dt
        v0 = x[X_VEL : X_VEL + 3].copy()
        before = x.copy() if self.airborne else None
        plant.advance(cmd, 1)
        self.t_ns += dt_ns
        self.accel_ned = (x[X_VEL : X_VEL + 3] - v0) / dt
        low = lowest_point_down_m(x, af)
        if self.airborne and low >= self.ground_down_m:
            self._touchdown(before)
        elif not self.airborne:
            if self.ground_down_m - low > AIRBORNE_CLEARANCE_M:
                self.clear_time_s += dt
                if self.clear_time_s >= AIRBORNE_MIN_S:
                    self.airborne = True
            else:
                self.clear_time_s = 0.0
        self.max_altitude_m = max(self.max_altitude_m, -float(x[X_POS + 2]))

    def _touchdown(self, x_before: np.ndarray) -> None:
        vz = float(x_before[X_VEL + 2])
        tilt = tilt_deg(x_before[X_QUAT : X_QUAT + 4])
        td = {
            "t_s": self.t_s,
            "outcome": classify_touchdown(vz, tilt),
            "vertical_speed_m_s": vz,
            "tilt_deg": tilt,
            "pos_ned_m": [float(v) for v in self.x[X_POS : X_POS + 3]],
        }
        self.touchdowns.append(td)
        self.events.append(f"t={self.t_s:.3f}s touchdown: {td['outcome']} at {vz:.2f} m/s, tilt {tilt:.1f} deg")
        self.airborne = False
        self.clear_time_s = 0.0

    def _reply(self) -> bytes:
        """Noisy sensor line of the current state (per-sample white noise of sitl/data/sitl.toml [noise])."""
        x = self.plant.x
        sp, sv, sa, sw, sf = self.noise_sd
        r = self.noise_rng.standard_normal(15)
        pos = (x[0] + sp * r[0], x[1] + sp * r[1], x[2] + sp * r[2])
        vel = (x[3] + sv * r[3], x[4] + sv * r[4], x[5] + sv * r[5])
        q = (float(x[X_QUAT]), float(x[X_QUAT + 1]), float(x[X_QUAT + 2]), float(x[X_QUAT + 3]))
        if sa > 0.0:
            q = quat_multiply(q, quat_from_rotvec((sa * r[6], sa * r[7], sa * r[8])))
        om = (x[X_OMEGA] + sw * r[9], x[X_OMEGA + 1] + sw * r[10], x[X_OMEGA + 2] + sw * r[11])
        rt = quat_to_rotmat(x[X_QUAT : X_QUAT + 4])
        a = self.accel_ned
        fx, fy, fz = float(a[0]), float(a[1]), float(a[2]) - self.af.gravity_m_s2
        sfb = (
            rt[0] * fx + rt[3] * fy + rt[6] * fz + sf * r[12],
            rt[1] * fx + rt[4] * fy + rt[7] * fz + sf * r[13],
            rt[2] * fx + rt[5] * fy + rt[8] * fz + sf * r[14],
        )
        return format_sensor_line(self.t_s, om, sfb, pos, vel, q)

    def status(self) -> dict:
        x = self.plant.x
        return {
            "sim_time_s": self.t_s,
            "frame_count": self.last_frame,
            "frame_rate_hz": self.frame_rate_hz,
            "pos_ned_m": [float(v) for v in x[X_POS : X_POS + 3]],
            "vel_ned_m_s": [float(v) for v in x[X_VEL : X_VEL + 3]],
            "quat_wxyz": [float(v) for v in x[X_QUAT : X_QUAT + 4]],
            "omega_frd_rad_s": [float(v) for v in x[X_OMEGA : X_OMEGA + 3]],
            "motor_speed_rad_s": [float(v) for v in x[X_MOTOR : X_MOTOR + 4]],
            "motor_pwm_us": [int(self.pwm_us[ch]) if ch < len(self.pwm_us) else 0 for ch in self.servo_of_motor],
            "failed_motors": [i + 1 for i, f in enumerate(self.failed) if f],
            "airborne": self.airborne,
            "max_altitude_m": self.max_altitude_m,
            "touchdowns": list(self.touchdowns),
            "counters": dict(self.counters),
        }


# ---- UDP I/O -------------------------------------------------------------------------------


def _log(text: str) -> None:
    print(f"ardupilot-json: {text}", file=sys.stderr, flush=True)


class _Io:
    """Per-frame wall-clock bookkeeping of the I/O layer (the core never sees a clock)."""

    def __init__(self, n: int = 16384):
        # (monotonic_ns at receipt, frame_count, sim_time_s, motor PWMs) of the last n new frames
        self.frames: deque = deque(maxlen=n)
        self.bad_packets = 0
        self.first_mono_ns: int | None = None
        self.first_frame_count = 0


def _control(core: JsonPhysics, io: _Io, req: dict) -> dict:
    cmd = req.get("cmd")
    if cmd == "status":
        st = core.status()
        st["mono_ns"] = time.monotonic_ns()
        st["bad_packets"] = io.bad_packets
        if io.frames and io.first_mono_ns is not None:
            last = io.frames[-1]
            wall = (last[0] - io.first_mono_ns) * 1e-9
            st["wall_frames_per_s"] = (last[1] - io.first_frame_count) / wall if wall > 0 else None
        return st
    if cmd == "motor":
        motor, failed = req.get("motor"), req.get("failed")
        if not isinstance(failed, bool):
            return {"error": f"failed = {failed!r} (allowed: true or false)"}
        core.set_failed(motor, failed)
        return {"ok": True, "failed_motors": [i + 1 for i, f in enumerate(core.failed) if f], "sim_time_s": core.t_s}
    if cmd == "servo_match":
        # first frame received at or after since_mono_ns whose motor PWMs are all within tolerance of pwm_us
        since, want, tol = req.get("since_mono_ns"), req.get("pwm_us"), req.get("tolerance_us", 1)
        if not (isinstance(since, int) and isinstance(want, list) and len(want) == 4 and isinstance(tol, (int, float))):
            return {"error": "servo_match needs since_mono_ns (int), pwm_us (4 numbers, motor order) and tolerance_us"}
        for mono, frame, t_s, pwm in io.frames:
            if mono >= since and all(abs(p - w) <= tol for p, w in zip(pwm, want)):
                return {"found": True, "mono_ns": mono, "frame_count": frame, "sim_time_s": t_s, "pwm_us": list(pwm)}
        return {"found": False}
    if cmd == "servo_log":
        since, limit = req.get("since_mono_ns", 0), min(int(req.get("limit", 500)), 1500)
        rows = [[m, f, t, list(p)] for m, f, t, p in io.frames if m >= since][:limit]
        return {"rows": rows}
    return {"error": f"cmd = {cmd!r} (allowed: status, motor, servo_match, servo_log)"}


def serve(
    core: JsonPhysics,
    *,
    bind: tuple[str, int],
    control_bind: tuple[str, int] | None = None,
    fail_at: tuple[int, float] | None = None,
    duration_s: float | None = None,
    stats_interval_s: float = 10.0,
) -> dict:
    """Answer servo packets until SIGINT/SIGTERM (or ``duration_s`` of sim time); returns the final status."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(bind)  # no SO_REUSEADDR: a second backend on the port is an error, not a silent thief
    except OSError as exc:
        sock.close()
        raise OSError(f"cannot bind the JSON physics port {bind[0]}:{bind[1]}: {exc}") from None
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    ctrl = None
    if control_bind is not None:
        ctrl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            ctrl.bind(control_bind)
        except OSError as exc:
            sock.close()
            ctrl.close()
            raise OSError(f"cannot bind the control port {control_bind[0]}:{control_bind[1]}: {exc}") from None
    stop = []

    def _stop(signum, _frame):
        stop.append(signum)

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    io = _Io()
    peer = None
    ctrl_txt = f"; control {ctrl.getsockname()[0]}:{ctrl.getsockname()[1]}" if ctrl else ""
    _log(f"ready: json bind {sock.getsockname()[0]}:{sock.getsockname()[1]}{ctrl_txt}")
    rlist = [sock, ctrl] if ctrl else [sock]
    next_stats = time.monotonic() + stats_interval_s
    frames_at_stats, mono_at_stats = 0, time.monotonic()
    servo_idx = core.servo_of_motor
    try:
        while not stop:
            try:
                ready, _, _ = select.select(rlist, [], [], 0.5)
            except InterruptedError:
                continue
            if sock in ready:
                data, addr = sock.recvfrom(256)
                mono = time.monotonic_ns()
                try:
                    pkt = parse_servo_packet(data)
                except PacketError as exc:
                    io.bad_packets += 1
                    if io.bad_packets <= 5 or io.bad_packets % 1000 == 0:
                        _log(f"dropped a datagram from {addr[0]}:{addr[1]} ({io.bad_packets} so far): {exc}")
                    continue
                if addr != peer:
                    _log(
                        f"ArduPilot at {addr[0]}:{addr[1]} (frame_count {pkt.frame_count}, {pkt.frame_rate_hz} Hz, {len(pkt.pwm_us)} channels)"
                    )
                    peer = addr
                prev = core.last_frame
                reply = core.handle(pkt)
                sock.sendto(reply, addr)
                if core.last_frame != prev or prev is None:
                    if io.first_mono_ns is None or core.counters["resets"] and core.last_frame == 0:
                        io.first_mono_ns, io.first_frame_count = mono, pkt.frame_count
                    io.frames.append((mono, pkt.frame_count, core.t_s, tuple(pkt.pwm_us[c] for c in servo_idx)))
                for e in core.events:
                    _log(e)
                core.events.clear()
                if fail_at is not None and core.t_s >= fail_at[1] and not core.failed[fail_at[0] - 1]:
                    core.set_failed(fail_at[0], True)
                    fail_at = None
                if duration_s is not None and core.t_s >= duration_s:
                    break
            if ctrl is not None and ctrl in ready:
                data, addr = ctrl.recvfrom(4096)
                try:
                    req = json.loads(data)
                    reply_obj = _control(core, io, req) if isinstance(req, dict) else {"error": "request is not a JSON object"}
                except (ValueError, TypeError) as exc:
                    reply_obj = {"error": str(exc)}
                for e in core.events:
                    _log(e)
                core.events.clear()
                try:
                    ctrl.sendto(json.dumps(reply_obj).encode(), addr)
                except OSError as exc:
                    _log(f"control reply to {addr} failed: {exc}")
            now = time.monotonic()
            if now >= next_stats:
                n = core.counters["frames"]
                if n != frames_at_stats:
                    _log(
                        f"sim {core.t_s:.1f} s, {n} frames, {(n - frames_at_stats) / (now - mono_at_stats):.0f} frames/s wall, counters {core.counters}"
                    )
                frames_at_stats, mono_at_stats, next_stats = n, now, now + stats_interval_s
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        sock.close()
        if ctrl is not None:
            ctrl.close()
    st = core.status()
    st["bad_packets"] = io.bad_packets
    if io.frames and io.first_mono_ns is not None:
        wall = (io.frames[-1][0] - io.first_mono_ns) * 1e-9
        st["wall_frames_per_s"] = (io.frames[-1][1] - io.first_frame_count) / wall if wall > 0 else None
    return st


# ---- command line --------------------------------------------------------------------------


def parse_fail_at(text: str | None) -> tuple[int, float] | None:
    """``--fail-at MOTOR@SIM_S`` (both physics backends' commands), checked, or None."""
    if not text:
        return None
    motor_text, _, t_text = text.partition("@")
    try:
        fail_at = (int(motor_text), float(t_text))
    except ValueError:
        raise ConfigError("--fail-at", "fail-at", text, "MOTOR@SIM_S, e.g. 2@60", "is not valid") from None
    if not (1 <= fail_at[0] <= 4 and math.isfinite(fail_at[1]) and fail_at[1] >= 0.0):
        raise ConfigError("--fail-at", "fail-at", text, "motor 1..4 and a sim time >= 0 s", "is out of range")
    return fail_at


def _host_port(text: str, flag: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(flag, flag.lstrip("-"), text, "HOST:PORT with PORT 0..65535", "is not valid")
    return host or "127.0.0.1", int(port)


def cmd_ardupilot_json(args) -> int:
    cfg = load_backend_config(args.config or DEFAULT_CONFIG)
    sitl = load_sitl_config(args.sitl) if args.sitl else cfg.load_sitl()
    af = load_airframe(args.airframe) if args.airframe else cfg.load_airframe()
    if args.seed is not None and not 0 <= args.seed <= 2**32 - 1:
        raise ConfigError("--seed", "seed", args.seed, "0..4294967295", "is out of range")
    if not 0 <= args.instance <= 100:
        raise ConfigError("--instance", "instance", args.instance, "0..100 (ArduPilot's -I)", "is out of range")
    core = JsonPhysics(cfg, sitl, af, seed=args.seed)
    for m in args.fail_motor or ():
        core.set_failed(m, True)
    fail_at = parse_fail_at(args.fail_at)
    bind = (args.bind or cfg.link.bind_host, cfg.link.base_port + 10 * args.instance)
    if args.port is not None:
        bind = (bind[0], args.port)
    from failsafe.mavlink import parse_host_port

    control = parse_host_port(args.control, "--control", allow_zero=True) if args.control else None
    _log(
        f"airframe {af.name}, gyroscopics {sitl.vehicle.gyroscopics}, seed {core.seed}, wind {list(sitl.wind.wind_ned_m_s)} m/s "
        f"gusts {sitl.wind.gust_sd_m_s} m/s, "
        f"servo of motor 1..4: {[c + 1 for c in core.servo_of_motor]}, PWM {cfg.pwm.min_us}..{cfg.pwm.max_us} us -> 0..{af.motor_speed_max_rad_s:g} rad/s"
    )
    try:
        final = serve(core, bind=bind, control_bind=control, fail_at=fail_at, duration_s=args.duration)
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    _log(f"stopped at sim {final['sim_time_s']:.2f} s, counters {final['counters']}, touchdowns {len(final['touchdowns'])}")
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(final, indent=2) + "\n")
    return 0


def add_cli(sub) -> None:
    """Register ``sitl ardupilot-json`` on the ``sitl`` command's subparsers."""
    p = sub.add_parser("ardupilot-json", help="our physics as ArduPilot SITL's JSON backend (arducopter --model JSON:127.0.0.1)")
    p.add_argument("--config", help="backend config TOML (default: sitl/data/ardupilot/json_backend.toml)")
    p.add_argument("--airframe", help="airframe TOML instead of the config's")
    p.add_argument("--sitl", help="SITL config TOML (noise, wind, gusts, seed, gyroscopics) instead of the config's")
    p.add_argument("--instance", type=int, default=0, help="ArduPilot instance (-I N): listen on base_port + 10 N")
    p.add_argument("--bind", help="host to listen on (default: the config's, 127.0.0.1)")
    p.add_argument("--port", type=int, help="UDP port instead of base_port + 10 x instance")
    p.add_argument("--control", metavar="HOST:PORT", help="UDP JSON control/status port (status, motor failure, servo log)")
    p.add_argument("--seed", type=int, help="noise/gust seed instead of the SITL config's")
    p.add_argument(
        "--fail-motor", type=int, action="append", metavar="N", help="airframe motor N is off in the physics from the start"
    )
    p.add_argument("--fail-at", metavar="MOTOR@SIM_S", help="turn airframe motor MOTOR off in the physics at sim time SIM_S")
    p.add_argument("--duration", type=float, help="stop after this many seconds of sim time")
    p.add_argument("--report", help="write the final status (JSON) here on exit")
    p.set_defaults(func=cmd_ardupilot_json)
