"""Our model-(1) physics as PX4 SITL's external simulator (``sitl px4-sim``).

PX4's ``simulator_mavlink`` module (``src/modules/simulation/simulator_mavlink/``, v1.16.1) is a
TCP *client*: ``px4-rc.mavlinksim`` starts it as ``simulator_mavlink start -c 4560+N`` and it
retries ``connect()`` to localhost until a simulator accepts.  Over that stream:

* we send ``HIL_SENSOR`` (id 0: accel, gyro, mag every step, the baro fields at ``baro_rate_hz``),
  ``HIL_GPS`` and ``HIL_STATE_QUATERNION`` (ground truth only);
* PX4 sends ``HIL_ACTUATOR_CONTROLS`` (``controls[i]`` = ``actuator_outputs_sim`` output i, 0..1
  for motors, all 0 while disarmed; ``flags`` bit 0 = lockstep build) every time its outputs update.

Lockstep (``handle_message_hil_sensor``): PX4 sets its own clock from ``HIL_SENSOR.time_usec`` of
sensor id 0 and runs its modules up to that time, then sends the outputs.  So this simulator owns
time: it steps the physics by one sensor period, sends the sensors stamped with the new sim time,
and waits for one new ``HIL_ACTUATOR_CONTROLS`` before the next step.  Until PX4's first outputs
arrive (it boots and its mixer starts only after the first sensors) it paces the steps in real
time.  A step waits at most ``lockstep_wait_s`` (one sensor period of wall time) and then goes on
with the last outputs, counted in ``counters['late_steps']``: so the simulation runs as fast as PX4
answers, and never slower than real time.  A strict wait does not work in OFFBOARD with
``direct_actuator``: PX4 then outputs only when an ``ActuatorMotors`` arrives over DDS, and its
uXRCE-DDS client reads those in PX4 (= our) time, so each step would wait out its timeout (measured
with a 0.5 s timeout: 0.044 s of sim time in 2 s of wall time).

The core, :class:`Px4Physics`, drives the backends' shared :class:`sitl.backends.external.ExternalPhysics`
(the Plant with physical gyroscopics, ground contact and motor lag, the wind and gusts of
``sitl/data/sitl.toml``, the touchdown classification) with PX4's normalised outputs, and makes the
sensors PX4 needs of its state (:mod:`sitl.model.sensors`: accelerometer, gyro, magnetometer, barometer,
GPS, with the SITL's noise).  A failed motor is off in the physics: no thrust, no drag torque, the rotor
spins down (``--fail-at``, ``--fail-motor`` or the control port).
"""

from __future__ import annotations

import math
import select
import socket
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from failsafe.model.airframe import Airframe
from failsafe.model.resources import data_file
from failsafe.model.rotation import frd_from_ned, tilt_deg
from failsafe.model.specs import ConfigError, load_with_base_dir, spec
from sitl.backends import backend_io, external
from sitl.backends.external import ExternalBackend, ExternalPhysics, ServoMotor
from sitl.model import geodesy
from sitl.model.config import SitlConfig
from sitl.model.physics import X_OMEGA, X_POS, X_QUAT, X_VEL
from sitl.model.sensors import MeanAcceleration, NoiseLayout, WhiteNoise, specific_force_frd

DEFAULT_CONFIG = data_file("sitl", "px4", "px4_sim.toml")

# HIL_SENSOR.fields_updated bits (SimulatorMavlink.hpp, enum SensorSource)
FIELDS_ACCEL = 0b111
FIELDS_GYRO = 0b111000
FIELDS_MAG = 0b111000000
FIELDS_BARO = 0b1101000000000
MAV_MODE_FLAG_SAFETY_ARMED = 128

# PX4's quad-X motor order (CA_ROTORn of the 4001/10016 quad airframes; ArduPilot's quad-X has the same):
# motor 1 front right CCW, 2 rear left CCW, 3 front left CW, 4 rear right CW; output channel N = Motor N
# (PWM_MAIN_FUNCn = 100 + n in etc/init.d-posix/airframes/10016_none_iris).
PX4_QUAD_X = (
    ServoMotor(servo=1, angle_deg=45.0, spin="ccw"),
    ServoMotor(servo=2, angle_deg=225.0, spin="ccw"),
    ServoMotor(servo=3, angle_deg=315.0, spin="cw"),
    ServoMotor(servo=4, angle_deg=135.0, spin="cw"),
)


# ---- configuration -----------------------------------------------------------------------


@dataclass(frozen=True)
class Px4RatesConfig:
    """``[rates]``: the lockstep step (one sensor period, in ``physics_substeps`` Plant steps), the
    message rates (divisors of the sensor rate) and how long a step waits for PX4's outputs."""

    sensor_rate_hz: int = spec(ge=100, le=1000, unit="Hz")
    physics_substeps: int = spec(ge=1, le=20)
    baro_rate_hz: int = spec(ge=1, le=1000, unit="Hz")
    gps_rate_hz: int = spec(ge=1, le=50, unit="Hz")
    state_rate_hz: int = spec(ge=0, le=1000, unit="Hz")
    lockstep_wait_s: float = spec(gt=0.0, le=10.0, unit="s")

    def _validate(self, source: str, prefix: str) -> None:
        for name in ("baro_rate_hz", "gps_rate_hz", "state_rate_hz"):
            v = getattr(self, name)
            if v and self.sensor_rate_hz % v:
                raise ConfigError(source, prefix + name, v, f"a divisor of sensor_rate_hz = {self.sensor_rate_hz}", "is not")


@dataclass(frozen=True)
class Px4SensorsConfig:
    mag_ned_gauss: tuple[float, ...] = spec(length=3, ge=-1.0, le=1.0, unit="gauss")
    gps_eph_m: float = spec(gt=0.0, le=100.0, unit="m")
    gps_epv_m: float = spec(gt=0.0, le=100.0, unit="m")
    baro_noise_sd_m: float = spec(ge=0.0, le=10.0, unit="m")
    mag_noise_sd_gauss: float = spec(ge=0.0, le=0.1, unit="gauss")
    temperature_degc: float = spec(ge=-60.0, le=60.0, unit="degC")


@dataclass(frozen=True)
class Px4SimConfig(external.BackendConfig):
    rates: Px4RatesConfig = spec()
    sensors: Px4SensorsConfig = spec()
    base_dir: str = spec(default=".")


def load_px4_sim_config(path: str | Path = DEFAULT_CONFIG) -> Px4SimConfig:
    return load_with_base_dir(Px4SimConfig, path)


def pressure_hpa(alt_amsl_m: float) -> float:
    """ISA pressure (hPa) at a geometric altitude below 11 km (the troposphere formula PX4's baro inverts)."""
    return 1013.25 * (1.0 - 2.25577e-5 * alt_amsl_m) ** 5.25588


# ---- the pure core -----------------------------------------------------------------------


class Px4Physics(ExternalBackend):
    """The vehicle behind PX4's HIL interface: :meth:`step` per sensor period, :meth:`messages` after it.

    Motor i (airframe numbering) is driven by ``controls[i-1]``: 0..1 maps linearly onto 0..w_max,
    as a speed-controlled ESC (PX4 then needs ``THR_MDL_FAC = 1``: thrust ~ w^2 ~ u^2).
    """

    def __init__(self, cfg: Px4SimConfig, sitl: SitlConfig, airframe: Airframe, *, seed: int | None = None):
        self.px4 = cfg
        self.servo_of_motor = external.output_map(PX4_QUAD_X, airframe, "PX4 quad-X outputs")
        self.physics = ExternalPhysics(sitl, airframe, seed=seed, noise_stream=external.NOISE_STREAM_PX4)
        sp, sv, sa, sw, sf = sitl.noise.sd
        sens = cfg.sensors
        # one HIL_SENSOR's draws, in order; HIL_GPS's velocity draws three more when it is due
        layout = NoiseLayout([("accel", 3, sf), ("gyro", 3, sw), ("att", 3, sa), ("mag", 3, sens.mag_noise_sd_gauss),
                              ("baro", 1, sens.baro_noise_sd_m), ("gps_pos", 3, sp)])  # fmt: skip
        self.noise = WhiteNoise(layout, self.physics.noise_rng)
        self.gps_vel_noise = WhiteNoise(NoiseLayout([("vel", 3, sv)]), self.physics.noise_rng)
        self.step_index = 0
        self.armed = False
        self.controls = (0.0,) * 16
        self.motor_cmd_rad_s = np.zeros(4)
        self.accel_period_ned = np.zeros(3)  # mean NED acceleration over the last sensor period, m/s^2
        self._period_accel = MeanAcceleration(self.physics.plant.x[X_VEL : X_VEL + 3])

    def motor_commands(self, controls) -> np.ndarray:
        out = self.motor_cmd_rad_s
        w_max = self.physics.w_max
        for i, ch in enumerate(self.servo_of_motor):
            u = float(controls[ch]) if ch < len(controls) else 0.0
            out[i] = w_max * (min(max(u, 0.0), 1.0) if math.isfinite(u) else 0.0)
        return out

    def set_controls(self, controls, armed: bool) -> None:
        if len(controls) < 4:
            raise ValueError(f"controls has {len(controls)} entries (allowed: >= 4)")
        self.controls = tuple(float(c) for c in controls)
        self.armed = bool(armed)

    def step(self) -> None:
        """One sensor period of physics (``physics_substeps`` Plant steps) with the last outputs PX4 sent."""
        p = self.physics
        n = self.px4.rates.physics_substeps
        self._period_accel.start(p.plant.x[X_VEL : X_VEL + 3])
        t0 = p.t_ns
        for _ in range(n):
            p.step(self.px4.rates.sensor_rate_hz * n, self.motor_commands(self.controls))
        self.accel_period_ned = self._period_accel.end(p.plant.x[X_VEL : X_VEL + 3], (p.t_ns - t0) * 1e-9)
        self.step_index += 1
        p.counters["frames"] += 1

    @property
    def time_usec(self) -> int:
        return self.physics.t_ns // 1000

    def geodetic(self, pos_ned_m) -> tuple[float, float, float]:
        vc = self.physics.sitl.vehicle
        return geodesy.geodetic(vc.origin_lat_deg, vc.origin_lon_deg, vc.origin_alt_amsl_m, pos_ned_m)

    def messages(self) -> list:
        """The MAVLink messages due after the current step (HIL_SENSOR always; baro, GPS, state at their rates)."""
        rates, sens = self.px4.rates, self.px4.sensors
        x = self.physics.plant.x
        n = self.step_index
        r = self.noise.draw()
        q = (float(x[X_QUAT]), float(x[X_QUAT + 1]), float(x[X_QUAT + 2]), float(x[X_QUAT + 3]))
        a = self.accel_period_ned
        acc = r.add("accel", specific_force_frd(q, a, self.physics.af.gravity_m_s2))
        gyro = r.add("gyro", x[X_OMEGA : X_OMEGA + 3])
        mag = r.add("mag", frd_from_ned(r.turn("att", q), sens.mag_ned_gauss))
        fields = FIELDS_ACCEL | FIELDS_GYRO | FIELDS_MAG
        lat, lon, alt = self.geodetic(x[X_POS : X_POS + 3])
        (baro_alt,) = r.add("baro", (alt,))
        if n % (rates.sensor_rate_hz // rates.baro_rate_hz) == 0:
            fields |= FIELDS_BARO
        temp = sens.temperature_degc - 0.0065 * alt
        out = [
            mavlink2.MAVLink_hil_sensor_message(
                self.time_usec, *acc, *gyro, *mag, pressure_hpa(baro_alt), 0.0, baro_alt, temp, fields, 0
            )
        ]
        if n % (rates.sensor_rate_hz // rates.gps_rate_hz) == 0:
            glat, glon, galt = self.geodetic(r.add("gps_pos", x[X_POS : X_POS + 3]))
            vn = self.gps_vel_noise.draw().add("vel", x[X_VEL : X_VEL + 3])
            ground = math.hypot(vn[0], vn[1])
            cog = int(round(math.degrees(math.atan2(vn[1], vn[0])) % 360.0 * 100)) % 36000 if ground > 0.2 else 65535
            out.append(
                mavlink2.MAVLink_hil_gps_message(
                    self.time_usec,
                    3,
                    int(round(glat * 1e7)),
                    int(round(glon * 1e7)),
                    int(round(galt * 1000)),
                    int(sens.gps_eph_m * 100),
                    int(sens.gps_epv_m * 100),
                    min(65534, int(round(ground * 100))),
                    _i16(vn[0] * 100),
                    _i16(vn[1] * 100),
                    _i16(vn[2] * 100),
                    cog,
                    12,
                    0,
                    0,
                )  # fmt: skip
            )
        if rates.state_rate_hz and n % (rates.sensor_rate_hz // rates.state_rate_hz) == 0:
            mg = 1000.0 / self.physics.af.gravity_m_s2
            out.append(
                mavlink2.MAVLink_hil_state_quaternion_message(
                    self.time_usec,
                    list(q),
                    float(x[X_OMEGA]),
                    float(x[X_OMEGA + 1]),
                    float(x[X_OMEGA + 2]),
                    int(round(lat * 1e7)),
                    int(round(lon * 1e7)),
                    int(round(alt * 1000)),
                    _i16(x[X_VEL] * 100),
                    _i16(x[X_VEL + 1] * 100),
                    _i16(x[X_VEL + 2] * 100),
                    0,
                    0,
                    _i16(a[0] * mg),
                    _i16(a[1] * mg),
                    _i16(a[2] * mg),
                )  # fmt: skip
            )
        return out

    def status(self) -> dict:
        st = self.physics.status(head={}, outputs={"motor_controls": [self.controls[ch] for ch in self.servo_of_motor]})
        st["armed"] = self.armed
        st["time_usec"] = self.time_usec
        return st


# ---- TCP I/O -----------------------------------------------------------------------------


def _i16(v: float) -> int:
    """A value for an int16 MAVLink field, held at its range: a crash's 4 ms impact (8 m/s stopped in one
    period: 2000 m/s^2, 200000 mG) would otherwise overflow HIL_STATE_QUATERNION's accelerations and end the simulator."""
    return max(-32767, min(32767, int(round(v))))


_log = backend_io.log_to_stderr("px4-sim")


class _Io:
    def __init__(self, n: int = 16384):
        # (monotonic_ns at receipt, sim time_usec, motor controls in airframe order) of the last n HIL_ACTUATOR_CONTROLS
        self.controls: deque = deque(maxlen=n)
        self.received = 0
        # (sim time s, pos_ned_m, tilt deg, quaternion wxyz) of every 5th step (50 Hz at 250 Hz sensors): the ground truth
        self.truth: deque = deque(maxlen=n)
        # real-time pacing (control port "pace"): each step also waits for its sensor period of wall time,
        # as a real vehicle runs, for a real-time companion (the failsafe daemon) beside PX4
        self.realtime = False


def _control(core: Px4Physics, io: _Io, req: dict) -> dict:
    cmd = req.get("cmd")
    if cmd == "controls_log":
        since, limit = req.get("since_mono_ns", 0), min(int(req.get("limit", 500)), 600)  # < 64 kB: one datagram
        if not isinstance(since, int):
            return {"error": f"since_mono_ns = {since!r} (allowed: an integer)"}
        rows = [[m, t, list(c)] for m, t, c in io.controls if m >= since][:limit]
        return {"rows": rows}
    if cmd == "pace":
        rt = req.get("realtime")
        if not isinstance(rt, bool):
            return {"error": f"realtime = {rt!r} (allowed: true or false)"}
        io.realtime = rt
        return {"ok": True, "realtime": rt, "sim_time_s": core.t_s}
    if cmd == "truth_log":
        since = req.get("since_sim_s", 0.0)
        if not isinstance(since, (int, float)):
            return {"error": f"since_sim_s = {since!r} (allowed: a number)"}
        quat = req.get("quat", False)
        if not isinstance(quat, bool):
            return {"error": f"quat = {quat!r} (allowed: true or false)"}
        if quat:  # with the attitude quaternion: half as many rows fit in one datagram
            return {"rows": [list(r) for r in io.truth if r[0] >= since][:500]}  # < 64 kB: one datagram
        return {"rows": [list(r[:3]) for r in io.truth if r[0] >= since][:1000]}
    own = ("pace", "controls_log", "truth_log")
    return backend_io.control_reply(core, req, {"actuator_messages": io.received}, own)


def serve(core: Px4Physics, opts: backend_io.ServeOptions) -> dict:
    """Accept PX4's connection and run the lockstep loop until SIGINT/SIGTERM, PX4 closing, or ``duration_s``."""
    lsock = backend_io.bound_socket(socket.SOCK_STREAM, opts.bind, "simulator", reuse=True)
    lsock.listen(1)
    ctrl = backend_io.bind_control(opts.control_bind, lsock)
    with backend_io.StopSignals() as stop:
        return _serve(core, opts, lsock, ctrl, stop)


def _serve(core: Px4Physics, opts: backend_io.ServeOptions, lsock, ctrl, stop) -> dict:
    fail_at = opts.fail_at
    io = _Io()
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=51)  # MAV_COMP_ID_SIM? PX4 ignores the sender ids here
    mav.robust_parsing = True
    conn = None
    period_s = 1.0 / core.px4.rates.sensor_rate_hz
    timeout_s = core.px4.rates.lockstep_wait_s
    core.counters.update(late_steps=0, bad_messages=0)

    def drain() -> None:
        backend_io.drain_events(core, _log)

    def handle_ctrl() -> None:
        backend_io.answer_control(ctrl, lambda req: _control(core, io, req), drain, _log)

    got_first = False

    def serve_io(wait_s: float) -> bool:
        """Serve PX4's connection and the control port for up to ``wait_s``; False once PX4 is gone."""
        try:
            ready, _, _ = select.select([conn, ctrl] if ctrl else [conn], [], [], wait_s)
        except InterruptedError:
            return True  # the loop around it takes its time again
        if conn in ready and not read_conn():
            return False
        if ctrl is not None and ctrl in ready:
            handle_ctrl()
        return True

    def read_conn() -> bool:
        """Take what PX4 sent (HIL_ACTUATOR_CONTROLS); False once the connection is gone."""
        nonlocal got_first
        try:
            data = conn.recv(65536)
        except OSError as exc:
            _log(f"PX4 connection lost: {exc}")
            data = b""
        mono = time.monotonic_ns()
        if not data:
            _log("PX4 closed the connection")
            return False
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a corrupt byte stream is counted, never fatal
            core.counters["bad_messages"] += 1
            msgs = []
        for m in msgs:
            if m.get_type() == "HIL_ACTUATOR_CONTROLS":
                armed = bool(m.mode & MAV_MODE_FLAG_SAFETY_ARMED)
                core.set_controls(m.controls, armed)
                io.received += 1
                io.controls.append((mono, core.time_usec, tuple(round(m.controls[c], 6) for c in core.servo_of_motor)))
                if not got_first:
                    got_first = True
                    _log(f"first HIL_ACTUATOR_CONTROLS at sim {core.t_s:.3f} s (flags {m.flags}): lockstep from now on")
        return True

    ctrl_txt = f"; control {ctrl.getsockname()[0]}:{ctrl.getsockname()[1]}" if ctrl else ""
    _log(f"ready: waiting for PX4 on tcp {lsock.getsockname()[0]}:{lsock.getsockname()[1]}{ctrl_txt}")
    try:
        while not stop and conn is None:
            rl = [lsock, ctrl] if ctrl else [lsock]
            try:
                ready, _, _ = select.select(rl, [], [], 0.5)
            except InterruptedError:
                continue
            if lsock in ready:
                conn, addr = lsock.accept()
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                _log(f"PX4 connected from {addr[0]}:{addr[1]}")
            if ctrl is not None and ctrl in ready:
                handle_ctrl()
        next_wall = rt_next = time.monotonic()
        next_stats = time.monotonic() + opts.stats_interval_s
        frames_at_stats, mono_at_stats = 0, time.monotonic()
        closed = False
        while not stop and not closed:
            core.step()
            fail_at = backend_io.fail_when_due(core, fail_at)
            drain()
            try:
                conn.sendall(b"".join(m.pack(mav) for m in core.messages()))
            except OSError as exc:  # PX4 gone (shutdown or killed)
                _log(f"PX4 connection lost: {exc}")
                break
            if core.step_index % 5 == 0:
                x = core.x
                pos = [round(float(v), 4) for v in x[X_POS : X_POS + 3]]
                quat = [round(float(v), 5) for v in x[X_QUAT : X_QUAT + 4]]
                io.truth.append((round(core.t_s, 3), pos, round(tilt_deg(x[X_QUAT : X_QUAT + 4]), 2), quat))
            # wait for PX4's outputs of this step (lockstep), or pace in real time until its first outputs
            before = io.received
            deadline = time.monotonic() + timeout_s if got_first else None
            if not got_first:
                next_wall += period_s
            while not stop:
                now = time.monotonic()
                if got_first:
                    if io.received > before:
                        break
                    if now >= deadline:
                        core.counters["late_steps"] += 1
                        break
                    wait = deadline - now
                else:
                    if now >= next_wall:
                        if now - next_wall > 0.25:
                            next_wall = now
                        break
                    wait = next_wall - now
                if not serve_io(wait):
                    closed = True
                    break
            if io.realtime and got_first and not closed:
                # real time: the step lasts its sensor period of wall time (PX4's outputs keep being applied)
                rt_next = max(rt_next + period_s, time.monotonic() - 0.25)
                while not stop and (wait := rt_next - time.monotonic()) > 0:
                    if not serve_io(wait):
                        closed = True
                        break
            else:
                rt_next = time.monotonic()
            if opts.duration_s is not None and core.t_s >= opts.duration_s:
                break
            now = time.monotonic()
            if now >= next_stats:
                n = core.counters["frames"]
                _log(
                    f"sim {core.t_s:.1f} s, {(n - frames_at_stats) / (now - mono_at_stats):.0f} steps/s wall, "
                    f"armed {core.armed}, alt {-core.x[X_POS + 2]:.2f} m, counters {core.counters}"
                )
                frames_at_stats, mono_at_stats, next_stats = n, now, now + opts.stats_interval_s
    finally:
        backend_io.close_all(conn, lsock, ctrl)
    st = core.status()
    st["actuator_messages"] = io.received
    return st


# ---- command line --------------------------------------------------------------------------


def cmd_px4_sim(args) -> int:
    cfg, core = backend_io.make_core(args, load_px4_sim_config, DEFAULT_CONFIG, Px4Physics, "px4 -i N")
    bind = (args.bind or cfg.link.bind_host, cfg.link.base_port + args.instance)
    banner = f"{cfg.rates.sensor_rate_hz} Hz lockstep, outputs 1..4 -> motors 1..4, 0..1 -> 0..{core.physics.w_max:g} rad/s"
    return backend_io.run_backend(args, core, serve, bind, banner, _log)


def add_cli(sub) -> None:
    """Register ``sitl px4-sim`` on the ``sitl`` command's subparsers."""
    backend_io.add_backend_parser(
        sub,
        "px4-sim",
        cmd_px4_sim,
        help="our physics as PX4 SITL's simulator (simulator_mavlink, TCP 4560 + instance, lockstep)",
        config_help="simulator config TOML (default: sitl/data/px4/px4_sim.toml)",
        instance_help="PX4 instance (px4 -i N): listen on TCP base_port + N",
        control_help="UDP JSON control/status port (status, motor failure, controls log)",
    )
