"""The paper's PID-based birotor controller, eqs. (4)-(14) (Lippiello et al. 2014).

Everything is computed in the arm frame A of the remaining birotor (x_A points
at one of the two running motors), where the paper's equations hold as printed
for any failed motor and for the X frame; for motors 1 and 3 of the '+' frame
this is Remark 3's roll control, expressed as a pitch about y_A.

Chain: position PID (12) -> thrust and desired pitch by inverting (9) as (14)
-> second-order low-pass filter giving theta_d and its derivatives -> pitch PID
(8) -> pitch torque by exact inversion of (2b) with tau_phi = 0 and tau_psi =
c u / rho_u (the paper's (6)) -> rotor speeds by inverting (4a), (4c).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from failsafe.control.controllers.base import (
    ControlOutput,
    PositionGains,
    PositionPid,
    VehicleState,
    arm_frame,
    birotor_motor_speeds,
    check_finite,
)
from failsafe.control.linalg import expm
from failsafe.control.planner import Setpoint
from failsafe.model.airframe import Airframe, Birotor, arm_inertia
from failsafe.model.rotation import euler_from_rotmat
from failsafe.model.specs import spec


@dataclass(frozen=True)
class PaperPidGains(PositionGains):
    kp_att_1_s2: float = spec(ge=0.0, le=1e5, unit="1/s^2")
    kd_att_1_s: float = spec(ge=0.0, le=1e4, unit="1/s")
    ki_att_1_s3: float = spec(ge=0.0, le=1e5, unit="1/s^3")
    attitude_integral_limit_rad_s2: float = spec(ge=0.0, le=1e4, unit="rad/s^2")
    reference_filter_cutoff_rad_s: float = spec(gt=0.0, le=1e4, unit="rad/s")
    reference_filter_damping: float = spec(gt=0.0, le=10.0, unit="1")
    max_tilt_cmd_deg: float = spec(gt=0.0, lt=90.0, unit="deg")


class SecondOrderFilter:
    """Critically-damped-ish low-pass r -> (x, dx, ddx), discretised exactly (ZOH)."""

    def __init__(self, cutoff_rad_s: float, damping: float, dt_s: float):
        wc, z = cutoff_rad_s, damping
        a = np.array([[0.0, 1.0, 0.0], [-wc * wc, -2 * z * wc, wc * wc], [0.0, 0.0, 0.0]])
        m = expm(a * dt_s)
        self._ad = (float(m[0, 0]), float(m[0, 1]), float(m[1, 0]), float(m[1, 1]))
        self._bd = (float(m[0, 2]), float(m[1, 2]))
        self._wc2 = wc * wc
        self._2zwc = 2 * z * wc
        self.x = None
        self.v = 0.0

    def reset(self) -> None:
        self.x = None
        self.v = 0.0

    def update(self, r: float) -> tuple[float, float, float]:
        if self.x is None:
            self.x, self.v = r, 0.0
        x, v = self.x, self.v
        acc = self._wc2 * (r - x) - self._2zwc * v
        a00, a01, a10, a11 = self._ad
        self.x = a00 * x + a01 * v + self._bd[0] * r
        self.v = a10 * x + a11 * v + self._bd[1] * r
        return x, v, acc


def euler_rates(phi: float, theta: float, w) -> tuple[float, float, float]:
    """(dphi, dtheta, dpsi) from body rates for Z-Y-X Euler angles."""
    sp, cp = math.sin(phi), math.cos(phi)
    ct, tt = math.cos(theta), math.tan(theta)
    wx, wy, wz = w
    return (wx + sp * tt * wy + cp * tt * wz, cp * wy - sp * wz, (sp * wy + cp * wz) / ct)


def pitch_torque(j, jinv, phi, theta, dphi, dtheta, dpsi, w, tau_psi, theta_acc_cmd):
    """Exact inversion of (2b): the y torque giving pitch acceleration ``theta_acc_cmd``
    with tau_x = 0 and tau_z = ``tau_psi`` (the paper's (6), in closed form).

    With omega = Q(eta) deta, domega = Q ddeta + dQ deta, the rigid body J domega +
    omega x J omega = tau gives ddtheta = a tau_y + b, where the second row of
    Q^-1 is (0, cos phi, -sin phi).
    """
    sp, cp = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    wx, wy, wz = w
    # n = omega x (J omega)
    jwx = j[0] * wx + j[1] * wy
    jwy = j[3] * wx + j[4] * wy
    jwz = j[8] * wz
    nx = wy * jwz - wz * jwy
    ny = wz * jwx - wx * jwz
    nz = wx * jwy - wy * jwx
    # dQ deta, rows y and z
    qy = -sp * dphi * dtheta + (cp * ct * dphi - sp * st * dtheta) * dpsi
    qz = -cp * dphi * dtheta - (sp * ct * dphi + cp * st * dtheta) * dpsi
    # v = J^-1 (tau_psi e3 - n) - dQ deta
    vy = jinv[3] * (-nx) + jinv[4] * (-ny) - qy
    vz = jinv[8] * (tau_psi - nz) - qz
    a = cp * jinv[4]
    b = cp * vy - sp * vz
    return (theta_acc_cmd - b) / a


class PaperPid:
    name = "paper_pid"

    def __init__(self, airframe: Airframe, birotor: Birotor, gains: PaperPidGains, dt_s: float):
        self.airframe = airframe
        self.birotor = birotor
        self.gains = gains
        self.dt_s = dt_s
        self.j, self.jinv = arm_inertia(airframe, birotor)
        self.pos = PositionPid.from_gains(gains, dt_s)
        self.filter = SecondOrderFilter(gains.reference_filter_cutoff_rad_s, gains.reference_filter_damping, dt_s)
        # tau_psi = -s c u / rho_u: the drag reaction of the pair, s its spin sign
        self.yaw_torque_per_thrust = -birotor.spin_sign * airframe.drag_coeff_n_m_s2 / airframe.thrust_coeff_n_s2
        self.max_tilt = math.radians(gains.max_tilt_cmd_deg)
        self.reset()

    def reset(self) -> None:
        self.pos.reset()
        self.filter.reset()
        self.att_integral = 0.0
        self.saturated = False

    def update(self, t_s: float, state: VehicleState, setpoint: Setpoint) -> ControlOutput:
        check_finite(state, setpoint, t_s)
        g = self.gains
        m = self.airframe.mass_kg
        grav = self.airframe.gravity_m_s2
        ra, wa = arm_frame(state.quat_wxyz, state.omega_frd_rad_s, self.birotor.arm_angle_rad)
        phi, theta, psi = euler_from_rotmat(ra)
        dphi, dtheta, dpsi = euler_rates(phi, theta, wa)

        mu = self.pos.update(state, setpoint, freeze=self.saturated)
        # (14): thrust and desired pitch from mu = -(u/m) R(phi, theta_d, psi) e3 + g
        mz = mu[2] - grav
        thrust = m * math.sqrt(mu[0] * mu[0] + mu[1] * mu[1] + mz * mz)
        along = mu[0] * math.cos(psi) + mu[1] * math.sin(psi)
        theta_d = math.atan2(-along, -mz)
        theta_d = min(self.max_tilt, max(-self.max_tilt, theta_d))

        th_ref, dth_ref, ddth_ref = self.filter.update(theta_d)
        e = th_ref - theta
        de = dth_ref - dtheta
        if not self.saturated and g.ki_att_1_s3 > 0.0:
            lim = g.attitude_integral_limit_rad_s2 / g.ki_att_1_s3
            self.att_integral = min(lim, max(-lim, self.att_integral + e * self.dt_s))
        # (8) with the optional integral
        v_acc = ddth_ref + g.kd_att_1_s * de + g.kp_att_1_s2 * e + g.ki_att_1_s3 * self.att_integral
        tau_psi = self.yaw_torque_per_thrust * thrust
        tau_y = pitch_torque(self.j, self.jinv, phi, theta, dphi, dtheta, dpsi, wa, tau_psi, v_acc)
        speeds, self.saturated = birotor_motor_speeds(self.airframe, self.birotor, thrust, tau_y)
        return ControlOutput(
            motor_speed_cmd_rad_s=speeds,
            thrust_cmd_n=thrust,
            saturated=self.saturated,
            attitude_error_rad=e,
            uncontrolled_angle_rad=phi,
            acc_cmd_ned_m_s2=mu,
        )
