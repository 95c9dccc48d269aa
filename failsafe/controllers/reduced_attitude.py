"""Reduced-attitude birotor controller: aims the thrust axis in full, using the spin.

It keeps the paper's chain (planner -> position PID (12) -> desired thrust ->
attitude loop -> rotor speeds) but replaces the Euler-pitch loop, whose internal
roll dynamics are unstable under physical rotor gyroscopics, by a discrete LQR on
the thrust axis about the spinning equilibrium (Mueller & D'Andrea 2014/2015; see
:mod:`failsafe.design`).  The whole desired acceleration is realised, not just its
part along the heading as (14b) does.

Per step:
1. mu = position PID (12) [m/s^2, NED].
2. Desired thrust direction z_d = (g e3 - mu)/|g e3 - mu|, tilt-limited; thrust
   u = m |g e3 - mu| projected on the current body axis (floored).
3. n = z_d in the arm frame; error state (n_x, n_y) scaled from sin to the angle
   so that it keeps growing past 90 deg; body rates (p, q) in the arm frame.
4. tau_y = -K (n_x, n_y, p, q), K from the LQR design at the spinning hover.
5. Rotor speeds by inverting (4a)/(4c) with torque priority: when a rotor would
   leave [0, w_max] the common part (thrust) gives way first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from failsafe.airframe import Airframe, Birotor
from failsafe.config import spec
from failsafe.controllers.base import (
    ControlOutput,
    PositionPid,
    VehicleState,
    arm_frame,
    check_finite,
)
from failsafe.design import design
from failsafe.planner import Sample


@dataclass(frozen=True)
class ReducedAttitudeGains:
    kp_pos_1_s2: tuple[float, ...] = spec(ge=0.0, le=1e4, length=3, unit="1/s^2")
    kd_pos_1_s: tuple[float, ...] = spec(ge=0.0, le=1e4, length=3, unit="1/s")
    ki_pos_1_s3: tuple[float, ...] = spec(ge=0.0, le=1e4, length=3, unit="1/s^3")
    integral_limit_m_s2: float = spec(ge=0.0, le=100.0, unit="m/s^2")
    q_axis: float = spec(ge=0.0, le=1e9, unit="1/rad^2")
    q_rate: float = spec(ge=0.0, le=1e9, unit="s^2/rad^2")
    r_torque: float = spec(gt=0.0, le=1e12, unit="1/(N m)^2")
    decay_rate_rad_s: float = spec(ge=0.0, le=50.0, unit="1/s")
    max_tilt_cmd_deg: float = spec(gt=0.0, lt=90.0, unit="deg")
    min_thrust_fraction: float = spec(ge=0.0, le=1.0, unit="1")


class ReducedAttitude:
    name = "reduced_attitude"

    def __init__(self, airframe: Airframe, birotor: Birotor, gains: ReducedAttitudeGains, dt_s: float):
        self.airframe = airframe
        self.birotor = birotor
        self.gains = gains
        self.dt_s = dt_s
        self.design = design(
            airframe,
            birotor,
            q_diag=(gains.q_axis, gains.q_axis, gains.q_rate, gains.q_rate),
            r_weight=gains.r_torque,
            decay_rate_rad_s=gains.decay_rate_rad_s,
            dt_s=dt_s,
        )
        self.k = tuple(float(v) for v in self.design.k[0])
        self.pos = PositionPid(gains.kp_pos_1_s2, gains.kd_pos_1_s, gains.ki_pos_1_s3, gains.integral_limit_m_s2, dt_s)
        self.cos_max_tilt = math.cos(math.radians(gains.max_tilt_cmd_deg))
        self.weight_n = airframe.mass_kg * airframe.gravity_m_s2
        kt = airframe.thrust_coeff_n_s2
        self.kt = kt
        self.wmax2 = airframe.motor_speed_max_rad_s**2
        xp, xm = birotor.plus_x_m, birotor.minus_x_m
        det = kt * (xm - xp)
        # [w+^2, w-^2] = M [u, tau_y]
        self.m_inv = (xm / det, -1.0 / det, -xp / det, 1.0 / det)
        self.reset()

    def reset(self) -> None:
        self.pos.reset()
        self.saturated = False

    def _tilt_limited(self, fx: float, fy: float, fz: float) -> tuple[float, float, float, float]:
        """Unit direction of (fx, fy, fz) with its angle from +z (down) limited."""
        norm = math.sqrt(fx * fx + fy * fy + fz * fz)
        if norm < 1e-9:
            return 0.0, 0.0, 1.0, 0.0
        zx, zy, zz = fx / norm, fy / norm, fz / norm
        if zz < self.cos_max_tilt:
            horiz = math.hypot(zx, zy)
            s = math.sqrt(1.0 - self.cos_max_tilt**2)
            if horiz < 1e-12:
                zx, zy = s, 0.0
            else:
                zx, zy = zx / horiz * s, zy / horiz * s
            zz = self.cos_max_tilt
        return zx, zy, zz, norm

    def update(self, t_s: float, state: VehicleState, setpoint: Sample) -> ControlOutput:
        check_finite(state, setpoint, t_s)
        g = self.gains
        m = self.airframe.mass_kg
        ra, wa = arm_frame(state.quat_wxyz, state.omega_frd_rad_s, self.birotor.arm_angle_rad)

        mu = self.pos.update(state, setpoint, freeze=self.saturated)
        zx, zy, zz, norm = self._tilt_limited(-mu[0], -mu[1], self.airframe.gravity_m_s2 - mu[2])
        # current body z in NED: third column of R_A
        bz = (ra[2], ra[5], ra[8])
        proj = zx * bz[0] + zy * bz[1] + zz * bz[2]
        thrust = m * norm * max(proj, g.min_thrust_fraction)
        # desired axis in the arm frame: n = R_A^T z_d
        nx = ra[0] * zx + ra[3] * zy + ra[6] * zz
        ny = ra[1] * zx + ra[4] * zy + ra[7] * zz
        nz = ra[2] * zx + ra[5] * zy + ra[8] * zz
        s = math.hypot(nx, ny)
        if s > 1e-9:
            scale = math.atan2(s, nz) / s
            nx *= scale
            ny *= scale
        k = self.k
        tau_y = -(k[0] * nx + k[1] * ny + k[2] * wa[0] + k[3] * wa[1])

        # rotor speeds with torque priority
        mi = self.m_inv
        wp2 = mi[0] * thrust + mi[1] * tau_y
        wm2 = mi[2] * thrust + mi[3] * tau_y
        sat = False
        hi = max(wp2, wm2)
        lo = min(wp2, wm2)
        if hi - lo > self.wmax2:
            sat = True
            mid = 0.5 * (hi + lo)
            wp2 = min(max(wp2, mid - 0.5 * self.wmax2), mid + 0.5 * self.wmax2)
            wm2 = min(max(wm2, mid - 0.5 * self.wmax2), mid + 0.5 * self.wmax2)
            hi, lo = max(wp2, wm2), min(wp2, wm2)
        if hi > self.wmax2:
            sat = True
            wp2 -= hi - self.wmax2
            wm2 -= hi - self.wmax2
        elif lo < 0.0:
            sat = True
            wp2 -= lo
            wm2 -= lo
        self.saturated = sat
        speeds = [0.0, 0.0, 0.0, 0.0]
        speeds[self.birotor.plus_motor - 1] = math.sqrt(max(wp2, 0.0))
        speeds[self.birotor.minus_motor - 1] = math.sqrt(max(wm2, 0.0))
        return ControlOutput(
            motor_speed_cmd_rad_s=tuple(speeds),
            thrust_cmd_n=thrust,
            saturated=sat,
            attitude_error_rad=math.hypot(nx, ny),
            uncontrolled_angle_rad=math.atan2(ra[7], ra[8]),  # arm-frame roll, for comparison with paper_pid
            acc_cmd_ned_m_s2=mu,
        )
