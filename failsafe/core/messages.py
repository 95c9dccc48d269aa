"""The records the daemon's core reads: what the vehicle says, in SI units, NED/FRD, seconds of its clock.

The wire (:mod:`failsafe.mavlink.codec`) and the autopilot adapters (:mod:`failsafe.adapters`) decode
MAVLink into these; the core never sees a MAVLink message.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Attitude:
    time_s: float
    quat_wxyz: tuple[float, float, float, float]
    omega_frd_rad_s: tuple[float, float, float]


@dataclass(frozen=True)
class Position:
    time_s: float
    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]


@dataclass(frozen=True)
class EscInfo:
    time_s: float
    first_index: int
    online_mask: int
    failure_flags: tuple[int, ...]


@dataclass(frozen=True)
class EscStatus:
    time_s: float
    first_index: int
    rpm: tuple[int, ...]
    current_a: tuple[float, ...]


@dataclass(frozen=True)
class ActuatorOutputs:
    """Commanded motor outputs, motor i+1 at ``fractions[i]`` of full speed."""

    time_s: float
    fractions: tuple[float, ...]


@dataclass(frozen=True)
class Status:
    """HEARTBEAT, as the adapter reads its autopilot: armed, whether the companion flies the vehicle now
    (PX4: OFFBOARD; ArduPilot: the Lua script engaged), and the autopilot's own mode number (for the log)."""

    armed: bool
    companion: bool
    mode: int
    autopilot: int  # HEARTBEAT.autopilot (MAV_AUTOPILOT)


@dataclass(frozen=True)
class Landed:
    landed_state: int


@dataclass(frozen=True)
class Text:
    severity: int
    text: str


@dataclass(frozen=True)
class SampleClose:
    """HIGHRES_IMU: the SITL sends it last in each sample, so it closes the sample."""

    time_s: float
    time_usec: int
    gyro_frd_rad_s: tuple[float, float, float] | None = None  # for the model detector
    specific_force_frd_m_s2: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class AutopilotVersion:
    flight_sw_version: int  # PX4: major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE


@dataclass(frozen=True)
class Imu:
    """An IMU sample for the model detector only (it closes no controller sample): ArduPilot's
    RAW_IMU / SCALED_IMU, converted to SI, FRD, on the vehicle's boot clock."""

    time_s: float
    gyro_frd_rad_s: tuple[float, float, float]
    specific_force_frd_m_s2: tuple[float, float, float]


@dataclass(frozen=True)
class ParamValue:
    """PARAM_VALUE: one autopilot parameter (as the float MAVLink carries it)."""

    name: str
    value: float


@dataclass(frozen=True)
class TimesyncReply:
    """A TIMESYNC answer (``tc1`` != 0): ``ts1`` is the stamp of the request it answers."""

    ts1: int


@dataclass(frozen=True)
class Ack:
    command: int
    result: int
