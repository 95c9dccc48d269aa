"""Offline harness for the model-based detector: the physics' IMU, MAVLink-like, fed to it.

The healthy-quad controller (sitl/vehicle/autopilot.py) flies the plant (sitl/model/physics.py) at the
IMU rate; every sample the detector (failsafe/core/model_detector.py) gets the gyro and the
accelerometer (the specific force of the interval's mean acceleration, sitl/model/sensors.py, as the
SITL vehicle measures it) with white noise, and the commanded outputs, all rounded to float32 as
MAVLink carries them (HIGHRES_IMU, ACTUATOR_OUTPUT_STATUS) with microsecond timestamps.  Wind with
first-order Gauss-Markov gusts (sitl/model/wind.py) acts through the translational drag.

A failure is injected at a random physics step: ``motor_off`` leaves the propeller to
coast down with the motor's spin-down constant (the ESC stops driving it),
``propeller_loss`` removes its thrust at once.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from failsafe.core.model_detector import ModelDetector
from failsafe.core.settings import ModelDetectionSettings
from failsafe.model.airframe import Airframe
from sitl.model.config import AutopilotConfig
from sitl.model.failures import MOTOR_OFF, PROPELLER_LOSS, UNDRIVEN, apply_health
from sitl.model.mismatch import Mismatch
from sitl.model.physics import H_SCALE, X_OMEGA, X_POS, X_QUAT, X_VEL, Plant
from sitl.model.sensors import MeanAcceleration, NoiseLayout, WhiteNoise, specific_force_frd
from sitl.model.start import flying_state
from sitl.model.wind import Wind, WindConfig
from sitl.vehicle.autopilot import Measurement, QuadController

PHYSICS_DT_S = 0.001
LINEAR_DRAG_N_S_M = 0.25  # sitl/data/sitl.toml [wind]
GUST_TIME_CONSTANT_S = 2.0  # sitl/data/sitl.toml [wind]
# IMU noise, per sample: the gyro's is the paper's case B (sitl/data/sitl.toml [noise]); the
# accelerometer's 0.3 m/s^2 is assumed (a MEMS part's white noise is ~0.03 m/s^2 at these
# bandwidths; frame vibration dominates on a real multirotor).
GYRO_SD_RAD_S = math.sqrt(2.7e-3)
ACCEL_SD_M_S2 = 0.3


@dataclass(frozen=True)
class Flight:
    imu_hz: float = 100.0
    wind_ned_m_s: tuple = (0.0, 0.0, 0.0)
    gust_sd_m_s: float = 0.0
    mass_scale: float = 1.0
    inertia_scale: float = 1.0
    thrust_coeff_scale: float = 1.0
    motor_time_constant_up_s: float | None = None  # the plant's, when it differs from the model's
    motor_time_constant_down_s: float | None = None
    gyro_sd_rad_s: float = GYRO_SD_RAD_S
    accel_sd_m_s2: float = ACCEL_SD_M_S2
    float32: bool = True
    loss_fraction: float = 0.0  # MAVLink samples lost on the link (IMU and outputs alike)


class Harness:
    """One vehicle flown by the healthy-quad controller with the detector listening."""

    def __init__(
        self,
        model: Airframe,
        gains: AutopilotConfig,
        settings: ModelDetectionSettings,
        flight: Flight,
        seed: int,
        pos_ned_m=(0.0, 0.0, -20.0),
        vel_ned_m_s=(0.0, 0.0, 0.0),
        euler_deg=(0.0, 0.0, 0.0),
        omega_frd_rad_s=(0.0, 0.0, 0.0),
    ):
        self.model = model
        self.flight = flight
        self.plant_af = Mismatch(
            mass_scale=flight.mass_scale,
            inertia_scale=(flight.inertia_scale,) * 3,
            thrust_coeff_scale=flight.thrust_coeff_scale,
            motor_time_constant_up_s=flight.motor_time_constant_up_s,
            motor_time_constant_down_s=flight.motor_time_constant_down_s,
        ).plant_airframe(model)
        self.n_sub = int(round(1.0 / flight.imu_hz / PHYSICS_DT_S))
        self.dt = self.n_sub * PHYSICS_DT_S
        self.ctrl = QuadController(model, gains, self.dt)
        self.idle = gains.idle_speed_fraction
        wq = model.hover_motor_speed_quad_rad_s
        s0 = flying_state(pos_ned_m, vel_ned_m_s, euler_deg, omega_frd_rad_s, np.full(4, wq))
        wind = WindConfig(tuple(flight.wind_ned_m_s), LINEAR_DRAG_N_S_M, flight.gust_sd_m_s, GUST_TIME_CONSTANT_S)
        self.env = wind.environment(ground_down_m=None)  # in the air: no ground
        self.plant = Plant(self.plant_af, s0, env=self.env, dt_s=PHYSICS_DT_S)
        # the harness stamps each command when it takes effect (as PX4 does), not as the SITL does
        self.detector = ModelDetector(dataclasses.replace(settings, command_delay_s=0.0), model)
        noise_seq, gust_seq, fail_seq = np.random.SeedSequence(seed).spawn(3)
        # the IMU's noise; the link's losses draw from the same generator after each sample's noise
        self.rng = np.random.default_rng(noise_seq)
        self.imu_noise = WhiteNoise(
            NoiseLayout([("accel", 3, flight.accel_sd_m_s2), ("gyro", 3, flight.gyro_sd_rad_s)]), self.rng
        )
        self.wind = Wind.from_config(wind, np.random.default_rng(gust_seq))  # gusts held over each IMU period
        self.fail_rng = np.random.default_rng(fail_seq)
        self.accel = MeanAcceleration(self.plant.x[X_VEL : X_VEL + 3])
        self.t_us = 0
        self.cmd = (wq / model.motor_speed_max_rad_s,) * 4
        self.failed: tuple[int, str, float] | None = None  # motor, kind, time
        self.detections = []
        self.degraded = []  # the detector's weak-motor warnings
        self.detector.on_outputs(0.0, self._f32(self.cmd))

    def _f32(self, v):
        return tuple(float(np.float32(x)) for x in v) if self.flight.float32 else tuple(v)

    def _fail(self, motor: int, kind: str) -> None:
        # motor_off: the ESC stops driving it, it coasts down with the spin-down lag; propeller_loss: no
        # thrust, no drag torque at once (the bare motor follows its command)
        health = {MOTOR_OFF: UNDRIVEN, PROPELLER_LOSS: PROPELLER_LOSS}[kind]
        apply_health(self.plant, [health if i == motor - 1 else None for i in range(4)])
        self.failed = (motor, kind, self.plant.time_s)

    def degrade(self, motor: int, thrust_scale: float) -> None:
        """A chipped propeller or a weak motor: its thrust and drag torque scaled (the autopilot flies on)."""
        self.plant.health[motor - 1, H_SCALE] = thrust_scale

    def step(self, pos_sp, vel_ff, yaw_sp=0.0, fail: tuple[int, str] | None = None) -> None:
        """One IMU period: command, physics (with the failure at a random step), then the sample."""
        x = self.plant.x
        self.wind.blow(self.plant.env, self.dt)
        w_max = self.model.motor_speed_max_rad_s
        w_cmd = [c * w_max for c in self.cmd]
        self.accel.start(x[X_VEL : X_VEL + 3])
        if fail is not None:
            k = int(self.fail_rng.integers(0, self.n_sub))
            self.plant.advance(w_cmd, k)
            self._fail(*fail)
            self.plant.advance(w_cmd, self.n_sub - k)
        else:
            self.plant.advance(w_cmd, self.n_sub)
        self.t_us += int(round(self.dt * 1e6))
        t = self.t_us * 1e-6
        accel = self.accel.end(x[X_VEL : X_VEL + 3], self.dt)
        n = self.imu_noise.draw()
        sf = n.add("accel", specific_force_frd(x[X_QUAT : X_QUAT + 4], accel, self.model.gravity_m_s2))
        gyro = n.add("gyro", x[X_OMEGA : X_OMEGA + 3])
        t_imu = self.t_us * 1e-6
        lost_imu, lost_out = (self.flight.loss_fraction > 0.0 and self.rng.random() < self.flight.loss_fraction for _ in range(2))
        if not lost_imu:
            self.detections += self.detector.on_imu(t_imu, self._f32(gyro), self._f32(sf))
            self.degraded += self.detector.take_degraded()
        # the autopilot's next command (from the truth state: the estimator is not what is tested)
        meas = Measurement(
            t,
            tuple(float(v) for v in x[X_POS : X_POS + 3]),
            tuple(float(v) for v in x[X_VEL : X_VEL + 3]),
            tuple(float(v) for v in x[X_QUAT : X_QUAT + 4]),
            tuple(float(v) for v in x[X_OMEGA : X_OMEGA + 3]),
        )
        cmd, _ = self.ctrl.update(meas, pos_sp, vel_ff, yaw_sp)
        self.cmd = tuple(min(max(c, self.idle), 1.0) for c in cmd)
        if not lost_out:
            self.detector.on_outputs(t, self._f32(self.cmd))


def failure_case(
    model,
    gains,
    settings,
    flight: Flight,
    seed: int,
    motor: int,
    kind: str = "motor_off",
    vel_ned_m_s=(0.0, 0.0, 0.0),
    warmup_s: float = 1.0,
    window_s: float = 0.3,
) -> dict:
    """Fly ``warmup_s`` healthy (at ``vel_ned_m_s``), fail ``motor``; the detection latency and motor."""
    h = Harness(model, gains, settings, flight, seed, vel_ned_m_s=vel_ned_m_s)
    p0 = np.array((0.0, 0.0, -20.0))
    v = np.array(vel_ned_m_s, float)
    n_warm = int(round(warmup_s / h.dt))
    false_alarms = []
    for k in range(int(round((warmup_s + window_s) / h.dt))):
        t = k * h.dt
        sp = tuple(p0 + v * t)
        h.step(sp, tuple(v), fail=(motor, kind) if k == n_warm else None)
        if h.failed is None and h.detections:
            false_alarms += h.detections
            h.detections = []
        if h.failed is not None and h.detections:
            break
    if not h.detections:
        return {"detected": False, "motor": None, "latency_s": math.nan, "false_alarms": len(false_alarms)}
    d = h.detections[0]
    return {
        "detected": True,
        "motor": d.motor,
        "right": d.motor == motor,
        "latency_s": d.time_s - h.failed[2],
        "false_alarms": len(false_alarms),
        "evidence": d.evidence,
    }


def learned_hover_thrust(
    model, gains, settings, learning, flight: Flight, seed: int, vel_ned_m_s=(0.0, 0.0, 0.0), seconds: float = 6.0
):
    """What the daemon's hover-thrust estimator (failsafe/core/learning.py) learns in ``seconds`` of healthy flight at
    ``vel_ned_m_s``, from the model detector's file-predicted thrust and the noisy IMU, as the daemon feeds it (not
    faster than learning.max_horizontal_speed_m_s)."""
    from failsafe.core.learning import HoverThrustEstimator, Learner

    h = Harness(model, gains, settings, flight, seed, vel_ned_m_s=vel_ned_m_s)
    lr = Learner(learning, HoverThrustEstimator(learning, model))
    p0, v = np.array((0.0, 0.0, -20.0)), np.array(vel_ned_m_s, float)
    for k in range(int(round(seconds / h.dt))):
        h.step(tuple(p0 + v * k * h.dt), tuple(v))
        if math.hypot(*h.plant.x[X_VEL : X_VEL + 2]) <= learning.max_horizontal_speed_m_s:
            lr.estimator.update_from(h.detector.state, h.t_us * 1e-6)  # the sample step() just judged
    return lr.learned(), lr.estimator.estimate()


def reached(pos_ned_m, target_ned_m, within_m: float = 0.5) -> bool:
    """The vehicle is within ``within_m`` of the waypoint, horizontally and vertically."""
    return bool(np.linalg.norm(pos_ned_m[:2] - target_ned_m[:2]) < within_m and abs(pos_ned_m[2] - target_ned_m[2]) < within_m)


def next_waypoint(pos_ned_m, rng: np.random.Generator, leg_m=(20.0, 50.0)) -> np.ndarray:
    """The next leg's waypoint: ``leg_m`` away in a random direction, at 8-40 m of height (NED, m)."""
    ang = rng.uniform(0, 2 * math.pi)
    dist = rng.uniform(*leg_m)
    return np.array((pos_ned_m[0] + dist * math.cos(ang), pos_ned_m[1] + dist * math.sin(ang), -rng.uniform(8.0, 40.0)))


def healthy_flight(model, gains, settings, flight: Flight, seed: int, duration_s: float = 600.0, leg_m=(20.0, 50.0)) -> dict:
    """Aggressive healthy flight: full-speed legs between random waypoints (the position
    loop saturates at the speed limit and brakes hard at each), in wind and gusts."""
    h = Harness(model, gains, settings, flight, seed)
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[3])
    target = np.array((0.0, 0.0, -20.0))
    legs = 0
    peak_speed = 0.0
    full_speed_legs = 0
    leg_peak = 0.0
    max_lost = 0.0
    max_cusum = 0.0
    vmax = gains.max_vel_xy_m_s
    for _ in range(int(round(duration_s / h.dt))):
        pos = h.plant.x[X_POS : X_POS + 3]
        if reached(pos, target):
            legs += 1
            full_speed_legs += leg_peak > 0.95 * vmax
            leg_peak = 0.0
            target = next_waypoint(pos, rng, leg_m)
        h.step(tuple(target), (0.0, 0.0, 0.0), yaw_sp=0.0)
        sp = float(np.linalg.norm(h.plant.x[X_VEL : X_VEL + 2]))
        leg_peak = max(leg_peak, sp)
        peak_speed = max(peak_speed, sp)
        st = h.detector.state
        if st.judged:
            max_lost = max(max_lost, max(st.lost_fraction))
            max_cusum = max(max_cusum, max(st.cusum_s))
    return {
        "false_alarms": len(h.detections),
        "legs": legs,
        "full_speed_legs": int(full_speed_legs),
        "peak_speed_m_s": peak_speed,
        "sim_time_s": duration_s,
        "detections": [(d.motor, round(d.time_s, 3)) for d in h.detections],
        "max_lost_thrust_fraction": max_lost,
        "max_cusum_s": max_cusum,
        "degraded": [(d.motor, round(d.time_s, 3), d.lost_thrust_fraction) for d in h.degraded],
    }
