"""Reduced-attitude birotor controller: aims the thrust axis in full, using the spin.

It keeps the paper's chain (planner -> position PID (12) -> desired thrust ->
attitude loop -> rotor speeds) but replaces the Euler-pitch loop, whose internal
roll dynamics are unstable under physical rotor gyroscopics, by a discrete LQR on
the thrust axis about the spinning equilibrium (Mueller & D'Andrea 2014/2015; see
:mod:`failsafe.control.design`).  The whole desired acceleration is realised, not just its
part along the heading as (14b) does.

Per step:
1. mu = position PID (12) [m/s^2, NED].
2. The vertical demand fz = g - mu_z, floored (the rotors cannot pull down); desired
   thrust direction z_d = (-mu_x, -mu_y, fz)/|.|, tilt-limited; thrust u = m fz / cos(tilt)
   of the current body axis (given up gradually past the tilt limit), so a downward
   demand never raises the thrust.
3. n = z_d in the arm frame; error state (n_x, n_y) scaled from sin to the angle
   so that it keeps growing past 90 deg; body rates (p, q) in the arm frame.
4. tau_y = -K z, K from the LQR design at the spinning hover *for the actuation it has*:
   z = (n_x, n_y, p, q, T, u_{k-1}, ..., u_{k-L}) with T the realised torque of rotors
   that lag the airframe's motor time constant (estimated from the controller's own
   commands through that lag) and the commands still in flight over the configured loop
   delay (:func:`failsafe.control.design.actuated_model`).
5. Rotor speeds by inverting (4a)/(4c) with torque priority: when a rotor would
   leave [0, w_max] the common part (thrust) gives way first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from operator import mul

from failsafe.control.controllers.base import (
    ControlOutput,
    PositionGains,
    PositionPid,
    VehicleState,
    arm_frame,
    check_finite,
)
from failsafe.control.design import design
from failsafe.control.planner import Setpoint
from failsafe.model.airframe import Airframe, Birotor
from failsafe.model.specs import spec


@dataclass(frozen=True)
class ReducedAttitudeGains(PositionGains):
    q_axis: float = spec(ge=0.0, le=1e9, unit="1/rad^2")
    q_rate: float = spec(ge=0.0, le=1e9, unit="s^2/rad^2")
    r_torque: float = spec(gt=0.0, le=1e12, unit="1/(N m)^2")
    decay_rate_rad_s: float = spec(ge=0.0, le=50.0, unit="1/s")
    max_tilt_cmd_deg: float = spec(gt=0.0, lt=90.0, unit="deg")
    min_thrust_fraction: float = spec(ge=0.0, le=1.0, unit="1")
    min_vertical_demand_fraction: float = spec(ge=0.0, le=1.0, unit="1", default=0.3)


class ReducedAttitude:
    name = "reduced_attitude"

    def __init__(self, airframe: Airframe, birotor: Birotor, gains: ReducedAttitudeGains, dt_s: float, delay_s: float = 0.0):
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
            motor_tau_s=airframe.motor_time_constant_mean_s,
            delay_s=delay_s,
        )
        self.k = tuple(float(v) for v in self.design.k[0])
        d = self.design

        # the realised torque's own update row, T_{k+1} = row . z_k + b_t u_k (lagging rotors only)
        self.t_row = tuple(float(v) for v in d.ad[4]) if d.n_plant == 5 else ()
        self.t_b = float(d.bd[4, 0]) if d.n_plant == 5 else 0.0
        self.pos = PositionPid.from_gains(gains, dt_s)
        self.cos_max_tilt = math.cos(math.radians(gains.max_tilt_cmd_deg))
        self.fz_floor_m_s2 = gains.min_vertical_demand_fraction * airframe.gravity_m_s2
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
        # the controller's memory of the actuation: the realised torque (estimated from its own
        # commands through the lag model) and the commands still in flight
        self.torque_est_n_m = 0.0
        self.torque_history_n_m = [0.0] * self.design.buffer_len

    def _thrust_scale(self, bz_down: float) -> float:
        """Thrust per unit of vertical demand m fz, from the body axis' vertical component.

        Upright within the commanded tilt limit it realises the vertical demand exactly
        (1 / cos tilt).  Tilted further the vertical part is given up gradually, down to
        ``min_thrust_fraction`` when on the side or inverted, so the rotors keep spinning
        the vehicle up without driving it at the ground.  It depends on the attitude only,
        so the thrust is proportional to the (floored) vertical demand.
        """
        c0 = self.cos_max_tilt
        if bz_down >= c0:
            return 1.0 / bz_down
        return max(bz_down, self.gains.min_thrust_fraction) / (c0 * c0)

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

    def update(self, t_s: float, state: VehicleState, setpoint: Setpoint) -> ControlOutput:
        check_finite(state, setpoint, t_s)
        m = self.airframe.mass_kg
        ra, wa = arm_frame(state.quat_wxyz, state.omega_frd_rad_s, self.birotor.arm_angle_rad)

        mu = self.pos.update(state, setpoint, freeze=self.saturated)
        # The rotors push only along -z_b: a demand for more than free fall downwards cannot be
        # met, so the vertical specific force is floored; the direction and the thrust are
        # built from the floored demand, so a downward demand never raises the thrust.
        fz = max(self.airframe.gravity_m_s2 - mu[2], self.fz_floor_m_s2)
        zx, zy, zz, _ = self._tilt_limited(-mu[0], -mu[1], fz)
        thrust = m * fz * self._thrust_scale(ra[8])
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
        z = [nx, ny, wa[0], wa[1]]
        if self.t_row:
            z.append(self.torque_est_n_m)
        z += self.torque_history_n_m
        tau_y = -sum(map(mul, k, z))  # sum(ki * zi for ...): the same products in the same order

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
        # what the rotors were actually told, after saturation, feeds the actuation model
        xp, xm = self.birotor.plus_x_m, self.birotor.minus_x_m
        tau_sent = self.kt * (xp * max(wp2, 0.0) + xm * max(wm2, 0.0))
        if self.t_row:
            self.torque_est_n_m = sum(map(mul, self.t_row, z)) + self.t_b * tau_sent
        if self.torque_history_n_m:
            self.torque_history_n_m = [tau_sent] + self.torque_history_n_m[:-1]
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
