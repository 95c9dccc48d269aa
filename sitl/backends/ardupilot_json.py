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
no clock) and the UDP I/O (:func:`serve`).  The vehicle itself is the backends' shared
:class:`sitl.backends.external.ExternalPhysics` (the Plant, the wind and gusts of
``sitl/data/sitl.toml``, backend-side motor failures, touchdowns); this module adds the
protocol: PWMs to rotor speeds, and the noisy sensor line (the SITL's telemetry noise of
:mod:`sitl.model.sensors`, per reply, as :class:`sitl.vehicle.core.Vehicle` applies it per sample).
"""

from __future__ import annotations

import select
import socket
import struct
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from failsafe.model.airframe import Airframe
from failsafe.model.resources import data_file
from failsafe.model.specs import ConfigError, load_with_base_dir, spec
from sitl.backends import backend_io, external
from sitl.backends.external import ExternalBackend, ExternalPhysics, ServoMotor
from sitl.model.config import SitlConfig
from sitl.model.physics import X_OMEGA, X_POS, X_QUAT, X_VEL
from sitl.model.sensors import WhiteNoise, specific_force_frd

MAGIC_16 = 18458
MAGIC_32 = 29569
PACKET_16 = struct.Struct("<HHI16H")
PACKET_32 = struct.Struct("<HHI32H")
FRAME_RATE_MIN_HZ = 100  # the Plant's step must be <= 10 ms
FRAME_RATE_MAX_HZ = 20000

DEFAULT_CONFIG = data_file("sitl", "ardupilot", "json_backend.toml")


# ---- configuration -----------------------------------------------------------------------


@dataclass(frozen=True)
class PwmConfig:
    min_us: int = spec(ge=500, le=2500, unit="us")
    max_us: int = spec(ge=500, le=2500, unit="us")

    def _validate(self, source: str, prefix: str) -> None:
        if self.max_us <= self.min_us:
            raise ConfigError(source, prefix + "max_us", self.max_us, f"> min_us = {self.min_us}", "is not above min_us")


@dataclass(frozen=True)
class JsonBackendConfig(external.BackendConfig):
    pwm: PwmConfig = spec()
    motors: tuple[ServoMotor, ...] = spec(length=4)
    base_dir: str = spec(default=".")

    def _validate(self, source: str, prefix: str) -> None:
        servos = [m.servo for m in self.motors]
        if len(set(servos)) != 4:
            raise ConfigError(source, prefix + "motors", servos, "four different servo outputs", "repeats a servo")


def load_backend_config(path: str | Path = DEFAULT_CONFIG) -> JsonBackendConfig:
    return load_with_base_dir(JsonBackendConfig, path)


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


class JsonPhysics(ExternalBackend):
    """The vehicle behind the JSON protocol: one :meth:`handle` per servo packet.

    Sim time is kept in integer nanoseconds (each frame adds round(1e9 / frame_rate)).
    ``failed`` motors (airframe numbering) are off in the physics: no thrust, no drag
    torque, the rotor stops (the backend-side failure; ArduPilot's own SIM_ENGINE_FAIL /
    SIM_ENGINE_MUL act on the PWM before it gets here).
    """

    def __init__(self, cfg: JsonBackendConfig, sitl: SitlConfig, airframe: Airframe, *, seed: int | None = None):
        self.cfg = cfg
        self.servo_of_motor = external.output_map(cfg.motors, airframe, "json backend config")
        self.pwm_min = float(cfg.pwm.min_us)
        self.pwm_span = float(cfg.pwm.max_us - cfg.pwm.min_us)
        self.physics = ExternalPhysics(sitl, airframe, seed=seed, noise_stream=external.NOISE_STREAM_ARDUPILOT)
        self.physics.counters.update(repeated=0, skipped=0, resets=0)
        self._reset_protocol()

    def reset(self) -> None:
        """The vehicle at rest on the ground at the origin, heading north, sim time 0."""
        self.physics.reset()
        self._reset_protocol()

    def _reset_protocol(self) -> None:
        self.noise = WhiteNoise(self.physics.sitl.noise.layout(), self.physics.noise_rng)
        self.last_frame: int | None = None
        self.frame_rate_hz = 0
        self.pwm_us: tuple[int, ...] = ()
        self.motor_cmd_rad_s = np.zeros(4)
        self.last_reply = self._reply()

    def motor_commands(self, pwm_us) -> np.ndarray:
        """Rotor speed commands (rad/s, airframe order) from the PWMs: linear from pwm.min_us..max_us to 0..w_max."""
        out = self.motor_cmd_rad_s
        w_max = self.physics.w_max
        for i, ch in enumerate(self.servo_of_motor):
            pwm = pwm_us[ch] if ch < len(pwm_us) else 0
            out[i] = w_max * min(max((pwm - self.pwm_min) / self.pwm_span, 0.0), 1.0)
        return out

    def handle(self, pkt: ServoPacket) -> bytes:
        """The reply to one servo packet (lockstep with ArduPilot's frame_count)."""
        last = self.last_frame
        counters = self.physics.counters
        if last is not None and pkt.frame_count == last:
            counters["repeated"] += 1
            return self.last_reply
        if last is not None and pkt.frame_count < last:
            counters["resets"] += 1
            self.physics.events.append(
                f"frame_count went back from {last} to {pkt.frame_count}: ArduPilot restarted, physics reset"
            )
            self.reset()
            last = None
        self.pwm_us = pkt.pwm_us
        self.frame_rate_hz = pkt.frame_rate_hz
        if last is not None:
            if pkt.frame_count > last + 1:
                counters["skipped"] += pkt.frame_count - last - 1
            self.physics.step(pkt.frame_rate_hz, self.motor_commands(self.pwm_us))
            counters["frames"] += 1
        self.last_frame = pkt.frame_count
        self.last_reply = self._reply()
        return self.last_reply

    def _reply(self) -> bytes:
        """Noisy sensor line of the current state (per-sample white noise of sitl/data/sitl.toml [noise])."""
        p = self.physics
        x = p.plant.x
        n = self.noise.draw()
        pos = n.add("pos", x[X_POS : X_POS + 3])
        vel = n.add("vel", x[X_VEL : X_VEL + 3])
        q = n.turn("att", x[X_QUAT : X_QUAT + 4])
        om = n.add("omega", x[X_OMEGA : X_OMEGA + 3])
        sf = n.add("accel", specific_force_frd(x[X_QUAT : X_QUAT + 4], p.accel_ned, p.af.gravity_m_s2))
        return format_sensor_line(p.t_s, om, sf, pos, vel, q)

    def status(self) -> dict:
        pwm = [int(self.pwm_us[ch]) if ch < len(self.pwm_us) else 0 for ch in self.servo_of_motor]
        return self.physics.status(
            head={"frame_count": self.last_frame, "frame_rate_hz": self.frame_rate_hz}, outputs={"motor_pwm_us": pwm}
        )


# ---- UDP I/O -------------------------------------------------------------------------------

_log = backend_io.log_to_stderr("ardupilot-json")


class _Io:
    """Per-frame wall-clock bookkeeping of the I/O layer (the core never sees a clock)."""

    def __init__(self, n: int = 16384):
        # (monotonic_ns at receipt, frame_count, sim_time_s, motor PWMs) of the last n new frames
        self.frames: deque = deque(maxlen=n)
        self.bad_packets = 0
        self.first_mono_ns: int | None = None
        self.first_frame_count = 0

    def status(self) -> dict:
        """What the I/O adds to the core's status."""
        st: dict = {"bad_packets": self.bad_packets}
        if self.frames and self.first_mono_ns is not None:
            st["wall_frames_per_s"] = self.wall_frames_per_s()
        return st

    def wall_frames_per_s(self) -> float | None:
        if not (self.frames and self.first_mono_ns is not None):
            return None
        wall = (self.frames[-1][0] - self.first_mono_ns) * 1e-9
        return (self.frames[-1][1] - self.first_frame_count) / wall if wall > 0 else None


def _control(core: JsonPhysics, io: _Io, req: dict) -> dict:
    cmd = req.get("cmd")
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
    return backend_io.control_reply(core, req, io.status(), own=("servo_match", "servo_log"))


def serve(core: JsonPhysics, opts: backend_io.ServeOptions) -> dict:
    """Answer servo packets until SIGINT/SIGTERM (or ``duration_s`` of sim time); returns the final status."""
    # no SO_REUSEADDR: a second backend on the port is an error, not a silent thief
    sock = backend_io.bound_socket(socket.SOCK_DGRAM, opts.bind, "JSON physics")
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    ctrl = backend_io.bind_control(opts.control_bind, sock)
    with backend_io.StopSignals() as stop:
        return _serve(core, opts, sock, ctrl, stop)


def _serve(core: JsonPhysics, opts: backend_io.ServeOptions, sock, ctrl, stop) -> dict:
    fail_at = opts.fail_at

    def drain() -> None:
        backend_io.drain_events(core, _log)

    io = _Io()
    peer = None
    ctrl_txt = f"; control {ctrl.getsockname()[0]}:{ctrl.getsockname()[1]}" if ctrl else ""
    _log(f"ready: json bind {sock.getsockname()[0]}:{sock.getsockname()[1]}{ctrl_txt}")
    rlist = [sock, ctrl] if ctrl else [sock]
    next_stats = time.monotonic() + opts.stats_interval_s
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
                drain()
                fail_at = backend_io.fail_when_due(core, fail_at)
                if opts.duration_s is not None and core.t_s >= opts.duration_s:
                    break
            if ctrl is not None and ctrl in ready:
                backend_io.answer_control(ctrl, lambda req: _control(core, io, req), drain, _log)
            now = time.monotonic()
            if now >= next_stats:
                n = core.counters["frames"]
                if n != frames_at_stats:
                    _log(
                        f"sim {core.t_s:.1f} s, {n} frames, {(n - frames_at_stats) / (now - mono_at_stats):.0f} frames/s wall, counters {core.counters}"
                    )
                frames_at_stats, mono_at_stats, next_stats = n, now, now + opts.stats_interval_s
    finally:
        backend_io.close_all(sock, ctrl)
    return {**core.status(), **io.status()}


# ---- command line --------------------------------------------------------------------------


def cmd_ardupilot_json(args) -> int:
    cfg, core = backend_io.make_core(args, load_backend_config, DEFAULT_CONFIG, JsonPhysics, "ArduPilot's -I")
    bind = (args.bind or cfg.link.bind_host, cfg.link.base_port + 10 * args.instance)
    if args.port is not None:
        bind = (bind[0], args.port)
    banner = (
        f"servo of motor 1..4: {[c + 1 for c in core.servo_of_motor]}, "
        f"PWM {cfg.pwm.min_us}..{cfg.pwm.max_us} us -> 0..{core.physics.w_max:g} rad/s"
    )
    return backend_io.run_backend(args, core, serve, bind, banner, _log)


def add_cli(sub) -> None:
    """Register ``sitl ardupilot-json`` on the ``sitl`` command's subparsers."""
    p = backend_io.add_backend_parser(
        sub,
        "ardupilot-json",
        cmd_ardupilot_json,
        help="our physics as ArduPilot SITL's JSON backend (arducopter --model JSON:127.0.0.1)",
        config_help="backend config TOML (default: sitl/data/ardupilot/json_backend.toml)",
        instance_help="ArduPilot instance (-I N): listen on base_port + 10 N",
        control_help="UDP JSON control/status port (status, motor failure, servo log)",
    )
    p.add_argument("--port", type=int, help="UDP port instead of base_port + 10 x instance")
