"""The interface every birotor controller implements, and shared pieces.

``controller.update(t_s, state, setpoint) -> ControlOutput`` is called once per
control period with the measured state and the planner's sample.  Controllers are
pure: no I/O, no clock; their memory (integrators, filters) lives on the object
and ``reset()`` clears it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from failsafe.control.planner import Setpoint
from failsafe.model.airframe import Airframe, Birotor
from failsafe.model.rotation import quat_to_rotmat
from failsafe.model.specs import spec


class NonFiniteInput(ValueError):
    """A controller input is NaN or infinite; no motor command is produced."""

    def __init__(self, field: str, value):
        self.field = field
        self.value = value
        super().__init__(f"controller input {field} = {value!r} is not finite (allowed: finite numbers)")


@dataclass(frozen=True)
class VehicleState:
    """What the controller sees: the measured (possibly noisy) state."""

    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]
    omega_frd_rad_s: tuple[float, float, float]


@dataclass(frozen=True)
class ControlOutput:
    """One control step's result.  Motor i+1 is ``motor_speed_cmd_rad_s[i]``."""

    motor_speed_cmd_rad_s: tuple[float, float, float, float]
    thrust_cmd_n: float
    saturated: bool
    attitude_error_rad: float  # error of the controlled attitude quantity
    uncontrolled_angle_rad: float  # the angle the method leaves to its internal dynamics
    acc_cmd_ned_m_s2: tuple[float, float, float]  # the position loop's desired acceleration


def check_finite(state: VehicleState, setpoint: Setpoint, t_s: float) -> None:
    # fast path: a sum of the inputs is finite only if every input is (a NaN or an
    # infinity propagates); when it is not, the full check below names the field (a sum
    # that merely overflows passes it)
    total = (t_s + sum(state.pos_ned_m) + sum(state.vel_ned_m_s) + sum(state.quat_wxyz) + sum(state.omega_frd_rad_s)
             + sum(setpoint.pos_ned_m) + sum(setpoint.vel_ned_m_s) + sum(setpoint.acc_ned_m_s2))  # fmt: skip
    if not math.isfinite(total):
        _check_finite_fields(state, setpoint, t_s)
    q0, q1, q2, q3 = state.quat_wxyz
    n = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)  # as sum(c * c for c in q): the same order
    if not 0.5 < n < 1.5:
        raise NonFiniteInput("state.quat_wxyz (norm)", n)


def _check_finite_fields(state: VehicleState, setpoint: Setpoint, t_s: float) -> None:
    if not math.isfinite(t_s):
        raise NonFiniteInput("t_s", t_s)
    for name in ("pos_ned_m", "vel_ned_m_s", "quat_wxyz", "omega_frd_rad_s"):
        v = getattr(state, name)
        if not all(math.isfinite(c) for c in v):
            raise NonFiniteInput(f"state.{name}", v)
    n = math.sqrt(sum(c * c for c in state.quat_wxyz))
    if not 0.5 < n < 1.5:
        raise NonFiniteInput("state.quat_wxyz (norm)", n)
    for name in ("pos_ned_m", "vel_ned_m_s", "acc_ned_m_s2"):
        v = getattr(setpoint, name)
        if not all(math.isfinite(c) for c in v):
            raise NonFiniteInput(f"setpoint.{name}", v)


@dataclass(frozen=True)
class PositionGains:
    """The gains of the position PID (12), which every controller's outer loop shares (per axis N, E, D)."""

    kp_pos_1_s2: tuple[float, ...] = spec(ge=0.0, le=1e4, length=3, unit="1/s^2")
    kd_pos_1_s: tuple[float, ...] = spec(ge=0.0, le=1e4, length=3, unit="1/s")
    ki_pos_1_s3: tuple[float, ...] = spec(ge=0.0, le=1e4, length=3, unit="1/s^3")
    integral_limit_m_s2: float = spec(ge=0.0, le=100.0, unit="m/s^2")


class PositionPid:
    """The position PID (12) with integral action and anti-windup.

    mu = a_d + Kp e_p + Kd de_p + Ki int(e_p), with e_p = p_d - p.  The integral is
    clamped per axis and frozen while the motors saturate (conditional integration).
    """

    def __init__(self, kp, kd, ki, integral_limit_m_s2: float, dt_s: float):
        self.kp, self.kd, self.ki = tuple(kp), tuple(kd), tuple(ki)
        self.limit = integral_limit_m_s2
        self.dt_s = dt_s
        self.reset()

    @classmethod
    def from_gains(cls, gains: PositionGains, dt_s: float) -> PositionPid:
        return cls(gains.kp_pos_1_s2, gains.kd_pos_1_s, gains.ki_pos_1_s3, gains.integral_limit_m_s2, dt_s)

    def reset(self) -> None:
        self.integral_m_s = [0.0, 0.0, 0.0]

    def update(self, state: VehicleState, setpoint: Setpoint, freeze: bool) -> tuple[float, float, float]:
        mu = []
        for i in range(3):
            e = setpoint.pos_ned_m[i] - state.pos_ned_m[i]
            de = setpoint.vel_ned_m_s[i] - state.vel_ned_m_s[i]
            if not freeze and self.ki[i] > 0.0:
                lim = self.limit / self.ki[i]
                self.integral_m_s[i] = min(lim, max(-lim, self.integral_m_s[i] + e * self.dt_s))
            mu.append(setpoint.acc_ned_m_s2[i] + self.kp[i] * e + self.kd[i] * de + self.ki[i] * self.integral_m_s[i])
        return mu[0], mu[1], mu[2]


def arm_frame(quat_wxyz, omega_frd_rad_s, arm_angle_rad: float):
    """Rotation matrix (row-major) and body rates of the birotor's arm frame A."""
    r = quat_to_rotmat(quat_wxyz)
    cb, sb = math.cos(arm_angle_rad), math.sin(arm_angle_rad)
    # R_A = R_b Rz(beta)
    ra = (
        cb * r[0] + sb * r[1], -sb * r[0] + cb * r[1], r[2],
        cb * r[3] + sb * r[4], -sb * r[3] + cb * r[4], r[5],
        cb * r[6] + sb * r[7], -sb * r[6] + cb * r[7], r[8],
    )  # fmt: skip
    ox, oy, oz = omega_frd_rad_s
    wa = (cb * ox + sb * oy, -sb * ox + cb * oy, oz)
    return ra, wa


def birotor_motor_speeds(airframe: Airframe, birotor: Birotor, thrust_n: float, torque_y_n_m: float):
    """Invert (4a) and (4c) in the arm frame: rotor speeds for a thrust and a y_A torque.

    Returns (motor speeds for motors 1..4 with the off pair at 0, saturated flag).
    """
    kt = airframe.thrust_coeff_n_s2
    xp, xm = birotor.plus_x_m, birotor.minus_x_m
    det = xm - xp
    wp2 = (xm * thrust_n - torque_y_n_m) / (kt * det)
    wm2 = (torque_y_n_m - xp * thrust_n) / (kt * det)
    wmax2 = airframe.motor_speed_max_rad_s**2
    saturated = False
    if wp2 < 0.0 or wp2 > wmax2:
        saturated = True
        wp2 = min(max(wp2, 0.0), wmax2)
    if wm2 < 0.0 or wm2 > wmax2:
        saturated = True
        wm2 = min(max(wm2, 0.0), wmax2)
    speeds = [0.0, 0.0, 0.0, 0.0]
    speeds[birotor.plus_motor - 1] = math.sqrt(wp2)
    speeds[birotor.minus_motor - 1] = math.sqrt(wm2)
    return tuple(speeds), saturated
