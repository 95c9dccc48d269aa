"""The SITL vehicle's configuration (``sitl/data/sitl.toml``) and scenario start files.

Loaded strictly with :mod:`failsafe.model.specs`: unknown keys, missing keys, wrong types
and out-of-range values are errors that name the file, the field, the value and the
allowed range.  Paths inside the file are relative to it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

from failsafe.model.airframe import Airframe, load_airframe
from failsafe.model.resources import resolve
from failsafe.model.specs import ConfigError, from_dict, load_with_base_dir, read_toml, spec
from sitl.model.failures import MOTOR_OFF, PROPELLER_LOSS
from sitl.model.physics import GYROSCOPICS
from sitl.model.sensors import NoiseConfig
from sitl.model.wind import WindConfig

FAILURE_KINDS = (MOTOR_OFF, PROPELLER_LOSS)  # what MAV_CMD_INJECT_FAILURE does to a motor


@dataclass(frozen=True)
class VehicleConfig:
    airframe: str = spec()
    gyroscopics: str = spec(choices=GYROSCOPICS)
    physics_dt_s: float = spec(gt=0.0, le=0.01, unit="s")
    control_period_s: float = spec(ge=0.001, le=0.05, unit="s")
    ground_down_m: float = spec(ge=-1e4, le=1e4, unit="m")
    failure_kind: str = spec(choices=FAILURE_KINDS)
    origin_lat_deg: float = spec(ge=-89.0, le=89.0, unit="deg")
    origin_lon_deg: float = spec(ge=-180.0, le=180.0, unit="deg")
    origin_alt_amsl_m: float = spec(ge=-500.0, le=9000.0, unit="m")
    # latency from a motor command (the autopilot's, or an accepted override) to the motors;
    # a whole number of physics steps
    output_latency_s: float = spec(ge=0.0, le=0.2, unit="s", default=0.0)


@dataclass(frozen=True)
class LinkConfig:
    bind_host: str = spec()
    bind_port: int = spec(ge=0, le=65535)
    remote_host: str = spec()
    remote_port: int = spec(ge=1, le=65535)


@dataclass(frozen=True)
class LinksConfig:
    onboard: LinkConfig = spec()
    gcs: LinkConfig = spec()

    def _validate(self, source: str, prefix: str) -> None:
        a, b = self.onboard, self.gcs
        if a.bind_port != 0 and (a.bind_host, a.bind_port) == (b.bind_host, b.bind_port):
            raise ConfigError(
                source, prefix + "gcs.bind_port", b.bind_port, "a port other than onboard.bind_port", "is taken twice"
            )


@dataclass(frozen=True)
class HoldConfig:
    """Sim time stops at ``t_s`` until a ``until_command`` (MAV_CMD id) is accepted while it is
    stopped, so that an outside action (a takeoff, an injected failure) lands at a fixed sim
    time: scenario runs are then reproducible.  Telemetry is republished meanwhile."""

    t_s: float = spec(ge=0.0, le=1e6, unit="s (sim time)")
    until_command: int = spec(ge=0, le=65535)


@dataclass(frozen=True)
class ClockConfig:
    lockstep_timeout_s: float = spec(ge=0.001, le=60.0, unit="s (wall clock)")
    lockstep_max_timeouts: int = spec(ge=1, le=100000)
    realtime_max_lag_s: float = spec(ge=0.01, le=10.0, unit="s (wall clock)")
    stats_interval_s: float = spec(ge=0.1, le=3600.0, unit="s (wall clock)")
    holds: tuple[HoldConfig, ...] = spec(default=())

    def _validate(self, source: str, prefix: str) -> None:
        times = [h.t_s for h in self.holds]
        if times != sorted(set(times)):
            raise ConfigError(source, prefix + "holds", times, "increasing t_s, each once", "is not increasing")


@dataclass(frozen=True)
class ParamsConfig:
    """Initial values of the parameters served over the parameter protocol (PX4 names)."""

    SYS_FAILURE_EN: int = spec(ge=0, le=1)
    MIS_TAKEOFF_ALT: float = spec(ge=0.5, le=100.0, unit="m")
    COM_OF_LOSS_T: float = spec(ge=0.0, le=60.0, unit="s")
    MPC_TKO_SPEED: float = spec(ge=0.2, le=5.0, unit="m/s")
    MPC_LAND_SPEED: float = spec(ge=0.2, le=3.0, unit="m/s")
    COM_DISARM_LAND: float = spec(ge=-1.0, le=20.0, unit="s", default=2.0)
    # a chipped propeller or a weak motor: motor N's thrust and drag torque times this (SITL only, as ArduPilot
    # SITL's SIM_ENGINE_MUL); the autopilot and its ESC telemetry know nothing of it
    SIM_MOT1_THRUST: float = spec(ge=0.05, le=1.0, default=1.0)
    SIM_MOT2_THRUST: float = spec(ge=0.05, le=1.0, default=1.0)
    SIM_MOT3_THRUST: float = spec(ge=0.05, le=1.0, default=1.0)
    SIM_MOT4_THRUST: float = spec(ge=0.05, le=1.0, default=1.0)


@dataclass(frozen=True)
class AutopilotConfig:
    """Gains and limits of the healthy-quad cascade: position -> velocity -> attitude -> rate."""

    pos_gain_xy_1_s: float = spec(gt=0.0, le=20.0, unit="1/s")
    pos_gain_z_1_s: float = spec(gt=0.0, le=20.0, unit="1/s")
    vel_gain_xy_1_s: float = spec(gt=0.0, le=50.0, unit="1/s")
    vel_gain_z_1_s: float = spec(gt=0.0, le=50.0, unit="1/s")
    vel_int_xy_1_s2: float = spec(ge=0.0, le=50.0, unit="1/s^2")
    vel_int_z_1_s2: float = spec(ge=0.0, le=50.0, unit="1/s^2")
    vel_int_limit_m_s2: float = spec(ge=0.0, le=20.0, unit="m/s^2")
    max_vel_xy_m_s: float = spec(gt=0.0, le=30.0, unit="m/s")
    max_vel_z_m_s: float = spec(gt=0.0, le=10.0, unit="m/s")
    max_tilt_deg: float = spec(gt=0.0, le=60.0, unit="deg")
    att_gain_rp_1_s: float = spec(gt=0.0, le=50.0, unit="1/s")
    att_gain_yaw_1_s: float = spec(gt=0.0, le=50.0, unit="1/s")
    rate_gain_rp_1_s: float = spec(gt=0.0, le=200.0, unit="1/s")
    rate_gain_yaw_1_s: float = spec(gt=0.0, le=200.0, unit="1/s")
    max_rate_rp_rad_s: float = spec(gt=0.0, le=20.0, unit="rad/s")
    max_rate_yaw_rad_s: float = spec(gt=0.0, le=20.0, unit="rad/s")
    idle_speed_fraction: float = spec(ge=0.0, le=0.5, unit="fraction of w_max")
    land_ramp_s: float = spec(ge=0.0, le=5.0, unit="s")
    disarm_after_land_s: float = spec(ge=0.0, le=30.0, unit="s")


@dataclass(frozen=True)
class EstimatorConfig:
    """Age of the estimate in ATTITUDE_QUATERNION (with its rates) and LOCAL_POSITION_NED:
    each sample at t carries the state at t - latency (interpolated between samples), plus
    the [noise].  HIGHRES_IMU is the raw sensor and is not delayed."""

    attitude_latency_s: float = spec(ge=0.0, le=0.2, unit="s", default=0.0)
    position_latency_s: float = spec(ge=0.0, le=0.2, unit="s", default=0.0)


ESC_TELEMETRY = ("dshot", "none")


@dataclass(frozen=True)
class EscConfig:
    battery_voltage_v: float = spec(gt=0.0, le=100.0, unit="V")
    idle_current_a: float = spec(ge=0.0, le=10.0, unit="A")
    efficiency: float = spec(gt=0.0, le=1.0)
    unloaded_speed_ratio: float = spec(ge=1.0, le=3.0, unit="unloaded / loaded speed at the same throttle")
    temperature_degc: float = spec(ge=-40.0, le=150.0, unit="degC")
    # "dshot": ESC_INFO and ESC_STATUS as DShot ESCs with telemetry report them; "none": PWM
    # ESCs, no ESC messages at all (and the autopilot cannot know that a motor died)
    telemetry: str = spec(choices=ESC_TELEMETRY, default="dshot")
    # age of what ESC_INFO/ESC_STATUS report: the newest ESC state at or before t - latency
    telemetry_latency_s: float = spec(ge=0.0, le=1.0, unit="s", default=0.0)
    rpm_noise_sd_rpm: float = spec(ge=0.0, le=1000.0, unit="rpm", default=0.0)


@dataclass(frozen=True)
class TelemetryConfig:
    """Stream rates in Hz of sim time (0 = off); at most one message per control period, but
    HIGHRES_IMU: above the control rate its period must be a whole number of physics steps
    (the samples between ticks are sent at the tick, see sitl/vehicle/core.py)."""

    heartbeat_hz: float = spec(ge=0.0, le=100.0, unit="Hz")
    attitude_hz: float = spec(ge=0.0, le=1000.0, unit="Hz")
    attitude_quaternion_hz: float = spec(ge=0.0, le=1000.0, unit="Hz")
    local_position_ned_hz: float = spec(ge=0.0, le=1000.0, unit="Hz")
    highres_imu_hz: float = spec(ge=0.0, le=1000.0, unit="Hz")
    esc_status_hz: float = spec(ge=0.0, le=1000.0, unit="Hz")
    esc_info_hz: float = spec(ge=0.0, le=1000.0, unit="Hz")
    global_position_int_hz: float = spec(ge=0.0, le=1000.0, unit="Hz")
    actuator_output_status_hz: float = spec(ge=0.0, le=1000.0, unit="Hz")
    sys_status_hz: float = spec(ge=0.0, le=100.0, unit="Hz")
    extended_sys_state_hz: float = spec(ge=0.0, le=100.0, unit="Hz")
    home_position_hz: float = spec(ge=0.0, le=100.0, unit="Hz")
    gps_raw_int_hz: float = spec(ge=0.0, le=100.0, unit="Hz", default=1.0)


@dataclass(frozen=True)
class StartConfig:
    """Where the vehicle starts.

    ``ground``: at rest on the ground at ``pos_ned_m`` (x, y; z must be 0) with heading
    ``euler_deg[2]``, disarmed.  ``in_air``: armed and holding position at the given
    state, as the paper's case studies start; ``failed_motors`` are already failed (of
    ``failure_kind``, default the vehicle's).  An in-air start with failed motors holds
    its state frozen until a companion can take over (docs/sitl.md, "Clocks and lockstep").
    """

    kind: str = spec(choices=("ground", "in_air"))
    pos_ned_m: tuple[float, ...] = spec(length=3, ge=-1e4, le=1e4, unit="m", default=(0.0, 0.0, 0.0))
    vel_ned_m_s: tuple[float, ...] = spec(length=3, ge=-100.0, le=100.0, unit="m/s", default=(0.0, 0.0, 0.0))
    euler_deg: tuple[float, ...] = spec(length=3, ge=-180.0, le=180.0, unit="deg", default=(0.0, 0.0, 0.0))
    omega_frd_rad_s: tuple[float, ...] = spec(length=3, ge=-100.0, le=100.0, unit="rad/s", default=(0.0, 0.0, 0.0))
    failed_motors: tuple[int, ...] = spec(ge=1, le=4, default=())
    failure_kind: str | None = spec(choices=FAILURE_KINDS, default=None)

    def _validate(self, source: str, prefix: str) -> None:
        if len(set(self.failed_motors)) != len(self.failed_motors):
            raise ConfigError(
                source, prefix + "failed_motors", self.failed_motors, "distinct motor numbers 1..4", "repeats a motor"
            )
        if self.kind == "ground":
            if self.pos_ned_m[2] != 0.0:
                raise ConfigError(
                    source,
                    prefix + "pos_ned_m[2]",
                    self.pos_ned_m[2],
                    "0 for a ground start (it rests on the ground)",
                    "is not 0",
                )
            for name in ("vel_ned_m_s", "omega_frd_rad_s"):
                if any(v != 0.0 for v in getattr(self, name)):
                    raise ConfigError(source, prefix + name, getattr(self, name), "zeros for a ground start", "is not at rest")
            if self.euler_deg[0] != 0.0 or self.euler_deg[1] != 0.0:
                raise ConfigError(
                    source, prefix + "euler_deg", self.euler_deg, "roll = pitch = 0 for a ground start (yaw is free)", "is tilted"
                )


@dataclass(frozen=True)
class SitlConfig:
    seed: int = spec(ge=0, le=2**32 - 1)
    vehicle: VehicleConfig = spec()
    links: LinksConfig = spec()
    clock: ClockConfig = spec()
    params: ParamsConfig = spec()
    autopilot: AutopilotConfig = spec()
    noise: NoiseConfig = spec()
    wind: WindConfig = spec()
    esc: EscConfig = spec()
    telemetry: TelemetryConfig = spec()
    estimator: EstimatorConfig = spec(default=EstimatorConfig())
    start: StartConfig = spec(default=StartConfig(kind="ground"))
    base_dir: str = spec(default=".")

    def _validate(self, source: str, prefix: str) -> None:
        # a whole number of physics steps (the latency to within 1e-6 of one)
        for name, tol in (("control_period_s", 1e-9), ("output_latency_s", 1e-6)):
            steps = getattr(self.vehicle, name) / self.vehicle.physics_dt_s
            if not math.isclose(steps, round(steps), abs_tol=tol):
                raise ConfigError(
                    source,
                    prefix + f"vehicle.{name}",
                    getattr(self.vehicle, name),
                    f"a whole multiple of vehicle.physics_dt_s = {self.vehicle.physics_dt_s}",
                    "is not a multiple of the physics step",
                )
        for name in ("physics_dt_s", "control_period_s"):
            us = getattr(self.vehicle, name) * 1e6
            if not math.isclose(us, round(us), abs_tol=1e-6):
                raise ConfigError(
                    source, prefix + f"vehicle.{name}", getattr(self.vehicle, name), "a whole number of microseconds", "is not"
                )
        hz = self.telemetry.highres_imu_hz
        allowed = highres_imu_rates_above_control_hz(self.vehicle)
        steps = 1.0 / (hz * self.vehicle.physics_dt_s) if hz > 0 else 0.0
        if hz > 1.0 / self.vehicle.control_period_s + 1e-9 and not math.isclose(steps, round(steps), abs_tol=1e-4):
            raise ConfigError(
                source,
                prefix + "telemetry.highres_imu_hz",
                hz,
                f"at most the control rate {1.0 / self.vehicle.control_period_s:g} Hz, or one above it whose period is "
                f"a whole number of physics steps ({self.vehicle.physics_dt_s:g} s): " + ", ".join(f"{a:g}" for a in allowed),
                "cannot be honoured",
            )

    def airframe_path(self) -> Path:
        return resolve(self.vehicle.airframe, self.base_dir)

    def load_airframe(self) -> Airframe:
        return load_airframe(self.airframe_path())

    @property
    def failure_kind(self) -> str:
        return self.start.failure_kind or self.vehicle.failure_kind

    def replace(self, **changes) -> SitlConfig:
        return dataclasses.replace(self, **changes)


def highres_imu_rates_above_control_hz(v: VehicleConfig) -> list[float]:
    """The HIGHRES_IMU rates above the control rate the SITL can send: 1 / (k physics steps)
    for k = 1 .. (steps per control period - 1), highest first."""
    n_sub = round(v.control_period_s / v.physics_dt_s)
    return [1.0 / (k * v.physics_dt_s) for k in range(1, n_sub)]


def load_sitl_config(path: str | Path) -> SitlConfig:
    cfg = load_with_base_dir(SitlConfig, path)
    cfg.load_airframe()  # a bad airframe path or file is a config error now, not at takeoff
    return cfg


def load_start(path: str | Path) -> StartConfig:
    """A scenario start file: the keys of :class:`StartConfig` at the top level."""
    return from_dict(StartConfig, read_toml(path), str(path))


def with_param(cfg: SitlConfig, assignment: str) -> SitlConfig:
    """Apply ``NAME=VALUE`` (from ``--param``) to the initial parameter values, strictly."""
    name, sep, text = assignment.partition("=")
    name = name.strip()
    fields = {f.name: f for f in dataclasses.fields(ParamsConfig)}
    if not sep or name not in fields:
        raise ConfigError(
            "--param", name or assignment, assignment, "NAME=VALUE with NAME one of " + ", ".join(fields), "is not valid"
        )
    value: int | float
    try:
        value = int(text) if fields[name].type in (int, "int") else float(text)
    except ValueError:
        raise ConfigError("--param", name, text, f"a {fields[name].type} value", "is not a number") from None
    data = dataclasses.asdict(cfg.params)
    data[name] = value
    return cfg.replace(params=from_dict(ParamsConfig, data, "--param", prefix="params."))
