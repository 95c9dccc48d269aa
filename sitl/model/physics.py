"""Rigid-body physics of the paper's model (1), pure and fast.

State: position and velocity in NED, attitude as a unit quaternion (w, x, y, z)
rotating FRD body vectors into NED, body rates in FRD, and the rotor speeds.

Model (1) of Lippiello, Ruggiero, Serra (2014) with every motor derived from the
airframe geometry::

    m dv/dt    = m g e3 + R f_b + f_ext
    I dw/dt    = -w x I w - g_a - F_o w + tau_b + tau_ext
    dR/dt      = R S(w)

``g_a = w x h`` with the rotor angular momentum ``h`` along z_b.  Under the
``physical`` convention h = sum_i s_i Ip w_i e3 from each rotor's spin sign s_i
(plus the reaction ``dh/dt`` when the motors have a time constant); under the
``paper`` convention h = Ip (sum_i w_i) e3 as eq. (1b) is printed.  ``f_ext`` and
``tau_ext`` hold the optional translational drag against the wind and the ground
contact.

The maths runs in numba-compiled kernels on flat float64 arrays so that one
vehicle steps at several hundred times real time; :func:`derivative` and
:func:`step` are the pure, dataclass-level interface to the same kernels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numba
import numpy as np

from failsafe.model.airframe import Airframe

__all__ = [
    "Airframe",
    "Environment",
    "Plant",
    "State",
    "derivative",
    "step",
    "GYROSCOPICS",
]

GYROSCOPICS = ("physical", "paper")

# ---- layout of the flat arrays -------------------------------------------------
# state vector x
X_POS, X_VEL, X_QUAT, X_OMEGA, X_MOTOR = 0, 3, 6, 10, 13
N_STATE = 17
N_MOTORS = 4
# airframe parameter vector p
P_MASS, P_G, P_IX, P_IY, P_IZ, P_FOX, P_FOY, P_FOZ = 0, 1, 2, 3, 4, 5, 6, 7
P_WMAX, P_TAU, P_GEAR, P_KT, P_KQ, P_IP, P_PHYSICAL, P_TAU_DOWN = 8, 9, 10, 11, 12, 13, 14, 15
P_MOTORS = 16  # then per motor: x_m, y_m, spin_sign
N_PARAM = P_MOTORS + 3 * N_MOTORS
# environment vector e
E_WIND, E_DRAG, E_GROUND_ON, E_GROUND_Z, E_K, E_C, E_MU, E_VEPS, E_MAXPEN = 0, 3, 4, 5, 6, 7, 8, 9, 10
E_FORCE = 11  # external force in NED, 3 values
N_ENV = 14
# per-motor health h[i]: aerodynamic scale (1 healthy, 0 propeller gone), speed limit rad/s
H_SCALE, H_LIMIT = 0, 1


@dataclass(frozen=True)
class State:
    """Vehicle state; every field is a float64 numpy array."""

    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    quat_wxyz: np.ndarray
    omega_frd_rad_s: np.ndarray
    motor_speed_rad_s: np.ndarray

    def to_vector(self) -> np.ndarray:
        return np.concatenate(
            [self.pos_ned_m, self.vel_ned_m_s, self.quat_wxyz, self.omega_frd_rad_s, self.motor_speed_rad_s]
        ).astype(np.float64)

    @classmethod
    def from_vector(cls, x: np.ndarray) -> State:
        x = np.asarray(x, dtype=np.float64)
        return cls(
            pos_ned_m=x[X_POS : X_POS + 3].copy(),
            vel_ned_m_s=x[X_VEL : X_VEL + 3].copy(),
            quat_wxyz=x[X_QUAT : X_QUAT + 4].copy(),
            omega_frd_rad_s=x[X_OMEGA : X_OMEGA + 3].copy(),
            motor_speed_rad_s=x[X_MOTOR : X_MOTOR + 4].copy(),
        )

    @classmethod
    def at_rest(
        cls,
        pos_ned_m=(0.0, 0.0, 0.0),
        quat_wxyz=(1.0, 0.0, 0.0, 0.0),
        omega_frd_rad_s=(0.0, 0.0, 0.0),
        motor_speed_rad_s=(0.0,) * 4,
    ) -> State:
        return cls(
            np.array(pos_ned_m, float),
            np.zeros(3),
            np.array(quat_wxyz, float),
            np.array(omega_frd_rad_s, float),
            np.array(motor_speed_rad_s, float),
        )


@dataclass(frozen=True)
class Environment:
    """What the world adds to model (1): wind drag, the ground and an external force.

    The paper's model has none of it; the defaults switch it all off.
    """

    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    linear_drag_n_s_m: float = 0.0
    ground: bool = False
    ground_down_m: float = 0.0
    contact_stiffness_n_m: float = 600.0  # per contact point
    contact_damping_n_s_m: float = 20.0  # per contact point
    friction_coeff: float = 0.6
    friction_slip_m_s: float = 0.05  # speed at which Coulomb friction reaches full value
    max_penetration_m: float = 0.05
    force_ned_n: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0))

    def to_vector(self) -> np.ndarray:
        e = np.zeros(N_ENV)
        e[E_WIND : E_WIND + 3] = self.wind_ned_m_s
        e[E_DRAG] = self.linear_drag_n_s_m
        e[E_GROUND_ON] = 1.0 if self.ground else 0.0
        e[E_GROUND_Z] = self.ground_down_m
        e[E_K] = self.contact_stiffness_n_m
        e[E_C] = self.contact_damping_n_s_m
        e[E_MU] = self.friction_coeff
        e[E_VEPS] = self.friction_slip_m_s
        e[E_MAXPEN] = self.max_penetration_m
        e[E_FORCE : E_FORCE + 3] = self.force_ned_n
        return e


def airframe_vector(airframe: Airframe, gyroscopics: str = "physical") -> np.ndarray:
    """Pack ``airframe`` into the kernels' parameter vector."""
    if gyroscopics not in GYROSCOPICS:
        raise ValueError(f"gyroscopics = {gyroscopics!r} is not allowed (allowed: {', '.join(GYROSCOPICS)})")
    p = np.zeros(N_PARAM)
    p[P_MASS] = airframe.mass_kg
    p[P_G] = airframe.gravity_m_s2
    p[P_IX : P_IZ + 1] = airframe.inertia_diag_kg_m2
    p[P_FOX : P_FOZ + 1] = airframe.body_friction_diag_n_m_s
    p[P_WMAX] = airframe.motor_speed_max_rad_s
    p[P_TAU] = airframe.motor_time_constant_up_s
    p[P_TAU_DOWN] = airframe.motor_time_constant_down_s
    p[P_GEAR] = airframe.landing_gear_height_m
    p[P_KT] = airframe.thrust_coeff_n_s2
    p[P_KQ] = airframe.drag_coeff_n_m_s2
    p[P_IP] = airframe.rotor_inertia_kg_m2
    p[P_PHYSICAL] = 1.0 if gyroscopics == "physical" else 0.0
    for i, m in enumerate(airframe.motors_by_number):
        x, y, _ = m.pos_frd_m
        p[P_MOTORS + 3 * i : P_MOTORS + 3 * i + 3] = (x, y, m.spin_sign)
    return p


def healthy(airframe: Airframe) -> np.ndarray:
    """Motor-health array for four healthy motors."""
    h = np.empty((N_MOTORS, 2))
    h[:, H_SCALE] = 1.0
    h[:, H_LIMIT] = airframe.motor_speed_max_rad_s
    return h


# ---- kernels --------------------------------------------------------------------


@numba.njit(cache=True)
def _rotor_speeds(x, cmd, p, h, w, wdot):
    tau_up, tau_down = p[P_TAU], p[P_TAU_DOWN]
    for i in range(N_MOTORS):
        c = min(max(cmd[i], 0.0), h[i, H_LIMIT])
        if tau_up > 0.0:
            w[i] = x[X_MOTOR + i]
            wdot[i] = (c - w[i]) / (tau_up if c > w[i] else tau_down)
        else:
            w[i] = c
            wdot[i] = 0.0


@numba.njit(cache=True)
def _deriv(x, cmd, p, e, h, out):
    w = np.empty(N_MOTORS)
    wdot = np.empty(N_MOTORS)
    _rotor_speeds(x, cmd, p, h, w, wdot)

    qw, qx, qy, qz = x[X_QUAT], x[X_QUAT + 1], x[X_QUAT + 2], x[X_QUAT + 3]
    ox, oy, oz = x[X_OMEGA], x[X_OMEGA + 1], x[X_OMEGA + 2]
    vx, vy, vz = x[X_VEL], x[X_VEL + 1], x[X_VEL + 2]
    # rotation body -> NED
    r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    r01 = 2.0 * (qx * qy - qw * qz)
    r02 = 2.0 * (qx * qz + qw * qy)
    r10 = 2.0 * (qx * qy + qw * qz)
    r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
    r12 = 2.0 * (qy * qz - qw * qx)
    r20 = 2.0 * (qx * qz - qw * qy)
    r21 = 2.0 * (qy * qz + qw * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)

    kt, kq, ip = p[P_KT], p[P_KQ], p[P_IP]
    physical = p[P_PHYSICAL] > 0.5
    thrust = 0.0
    tx = 0.0
    ty = 0.0
    tz = 0.0
    hz = 0.0
    hdz = 0.0
    for i in range(N_MOTORS):
        mx = p[P_MOTORS + 3 * i]
        my = p[P_MOTORS + 3 * i + 1]
        s = p[P_MOTORS + 3 * i + 2]
        a = h[i, H_SCALE]
        ti = a * kt * w[i] * w[i]
        thrust += ti
        # thrust acts along -z_b at (mx, my, 0): r x (0, 0, -T) = (-my T, mx T, 0)
        tx -= my * ti
        ty += mx * ti
        tz -= s * a * kq * w[i] * w[i]
        if physical:
            hz += s * a * ip * w[i]
            hdz += s * a * ip * wdot[i]
        else:
            hz += a * ip * w[i]

    ix, iy, iz = p[P_IX], p[P_IY], p[P_IZ]
    # forces in NED
    fx = -r02 * thrust
    fy = -r12 * thrust
    fz = -r22 * thrust
    kd = e[E_DRAG]
    fx += -kd * (vx - e[E_WIND]) + e[E_FORCE]
    fy += -kd * (vy - e[E_WIND + 1]) + e[E_FORCE + 1]
    fz += -kd * (vz - e[E_WIND + 2]) + e[E_FORCE + 2]

    if e[E_GROUND_ON] > 0.5:
        gear = p[P_GEAR]
        for j in range(N_MOTORS + 1):
            if j < N_MOTORS:
                bx = p[P_MOTORS + 3 * j]
                by = p[P_MOTORS + 3 * j + 1]
                bz = gear
            else:
                bx = 0.0
                by = 0.0
                bz = 0.0
            pen = x[X_POS + 2] + r20 * bx + r21 * by + r22 * bz - e[E_GROUND_Z]
            if pen > 0.0:
                # velocity of the contact point: v + R (w x r)
                cx = oy * bz - oz * by
                cy = oz * bx - ox * bz
                cz = ox * by - oy * bx
                pvx = vx + r00 * cx + r01 * cy + r02 * cz
                pvy = vy + r10 * cx + r11 * cy + r12 * cz
                pvz = vz + r20 * cx + r21 * cy + r22 * cz
                fn = e[E_K] * pen + e[E_C] * pvz
                if fn < 0.0:
                    fn = 0.0
                slip = math.sqrt(pvx * pvx + pvy * pvy + e[E_VEPS] * e[E_VEPS])
                gx = -e[E_MU] * fn * pvx / slip
                gy = -e[E_MU] * fn * pvy / slip
                gz = -fn
                fx += gx
                fy += gy
                fz += gz
                # torque in body: r x (R^T g)
                bgx = r00 * gx + r10 * gy + r20 * gz
                bgy = r01 * gx + r11 * gy + r21 * gz
                bgz = r02 * gx + r12 * gy + r22 * gz
                tx += by * bgz - bz * bgy
                ty += bz * bgx - bx * bgz
                tz += bx * bgy - by * bgx

    m = p[P_MASS]
    out[X_POS] = vx
    out[X_POS + 1] = vy
    out[X_POS + 2] = vz
    out[X_VEL] = fx / m
    out[X_VEL + 1] = fy / m
    out[X_VEL + 2] = fz / m + p[P_G]
    # quaternion kinematics: dq = 0.5 q (x) (0, w)
    out[X_QUAT] = 0.5 * (-qx * ox - qy * oy - qz * oz)
    out[X_QUAT + 1] = 0.5 * (qw * ox + qy * oz - qz * oy)
    out[X_QUAT + 2] = 0.5 * (qw * oy - qx * oz + qz * ox)
    out[X_QUAT + 3] = 0.5 * (qw * oz + qx * oy - qy * ox)
    # Euler: I dw = -w x (I w) - w x (h e3) - F_o w + tau - dh/dt e3
    out[X_OMEGA] = (-(oy * iz * oz - oz * iy * oy) - oy * hz - p[P_FOX] * ox + tx) / ix
    out[X_OMEGA + 1] = (-(oz * ix * ox - ox * iz * oz) + ox * hz - p[P_FOY] * oy + ty) / iy
    out[X_OMEGA + 2] = (-(ox * iy * oy - oy * ix * ox) - p[P_FOZ] * oz + tz - hdz) / iz
    for i in range(N_MOTORS):
        out[X_MOTOR + i] = wdot[i]


@numba.njit(cache=True)
def _ground_clamp(x, p, e):
    """No tunnelling: never let a contact point sink deeper than the allowed penetration."""
    if e[E_GROUND_ON] < 0.5:
        return
    qw, qx, qy, qz = x[X_QUAT], x[X_QUAT + 1], x[X_QUAT + 2], x[X_QUAT + 3]
    r20 = 2.0 * (qx * qz - qw * qy)
    r21 = 2.0 * (qy * qz + qw * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    deepest = x[X_POS + 2] - e[E_GROUND_Z]
    for j in range(N_MOTORS):
        pen = x[X_POS + 2] + r20 * p[P_MOTORS + 3 * j] + r21 * p[P_MOTORS + 3 * j + 1] + r22 * p[P_GEAR] - e[E_GROUND_Z]
        deepest = max(deepest, pen)
    excess = deepest - e[E_MAXPEN]
    if excess > 0.0:
        x[X_POS + 2] -= excess
        if x[X_VEL + 2] > 0.0:
            x[X_VEL + 2] = 0.0


@numba.njit(cache=True)
def _advance(x, cmd, p, e, h, dt, n_steps):
    """Advance ``x`` in place by ``n_steps`` RK4 steps of ``dt`` with the command held."""
    k1 = np.empty(N_STATE)
    k2 = np.empty(N_STATE)
    k3 = np.empty(N_STATE)
    k4 = np.empty(N_STATE)
    xt = np.empty(N_STATE)
    for _ in range(n_steps):
        _deriv(x, cmd, p, e, h, k1)
        for i in range(N_STATE):
            xt[i] = x[i] + 0.5 * dt * k1[i]
        _deriv(xt, cmd, p, e, h, k2)
        for i in range(N_STATE):
            xt[i] = x[i] + 0.5 * dt * k2[i]
        _deriv(xt, cmd, p, e, h, k3)
        for i in range(N_STATE):
            xt[i] = x[i] + dt * k3[i]
        _deriv(xt, cmd, p, e, h, k4)
        for i in range(N_STATE):
            x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        n = math.sqrt(x[X_QUAT] ** 2 + x[X_QUAT + 1] ** 2 + x[X_QUAT + 2] ** 2 + x[X_QUAT + 3] ** 2)
        for i in range(4):
            x[X_QUAT + i] /= n
        if p[P_TAU] <= 0.0:
            for i in range(N_MOTORS):
                x[X_MOTOR + i] = min(max(cmd[i], 0.0), h[i, H_LIMIT])
        _ground_clamp(x, p, e)


# ---- interface ----------------------------------------------------------------------

_NO_ENV = Environment()


@lru_cache(maxsize=64)
def _packed(airframe: Airframe, gyroscopics: str, env: Environment):
    return airframe_vector(airframe, gyroscopics), env.to_vector(), healthy(airframe)


def _cmd_vector(motor_cmd_rad_s) -> np.ndarray:
    cmd = np.asarray(motor_cmd_rad_s, dtype=np.float64)
    if cmd.shape != (N_MOTORS,):
        raise ValueError(f"motor_cmd_rad_s has shape {cmd.shape} (allowed: ({N_MOTORS},), one speed per motor)")
    if not np.all(np.isfinite(cmd)):
        raise ValueError(f"motor_cmd_rad_s = {cmd.tolist()} is not finite (allowed: finite speeds in rad/s)")
    return cmd


def derivative(
    state: State,
    motor_cmd_rad_s,
    airframe: Airframe,
    *,
    gyroscopics: str = "physical",
    env: Environment = _NO_ENV,
) -> State:
    """Time derivative of ``state`` under model (1); returned in the same shape as a State."""
    p, e, h = _packed(airframe, gyroscopics, env)
    out = np.empty(N_STATE)
    _deriv(state.to_vector(), _cmd_vector(motor_cmd_rad_s), p, e, h, out)
    return State.from_vector(out)


def step(
    state: State,
    motor_cmd_rad_s,
    airframe: Airframe,
    dt_s: float,
    *,
    gyroscopics: str = "physical",
    env: Environment = _NO_ENV,
) -> State:
    """One RK4 step of ``dt_s`` seconds with the motor command held (zero-order hold)."""
    if not (dt_s > 0.0 and math.isfinite(dt_s)):
        raise ValueError(f"dt_s = {dt_s!r} is out of range (allowed: finite and > 0 s)")
    p, e, h = _packed(airframe, gyroscopics, env)
    x = state.to_vector()
    _advance(x, _cmd_vector(motor_cmd_rad_s), p, e, h, dt_s, 1)
    return State.from_vector(x)


class Plant:
    """A vehicle being integrated: the flat-array fast path used by the simulators.

    ``x`` is the state vector, ``health`` the per-motor [aero scale, speed limit]
    array (a failed propeller has scale 0) and ``env`` the environment vector.
    """

    def __init__(
        self,
        airframe: Airframe,
        state: State,
        *,
        gyroscopics: str = "physical",
        env: Environment = _NO_ENV,
        dt_s: float = 1e-3,
    ):
        if not (0.0 < dt_s <= 0.01):
            raise ValueError(f"physics dt_s = {dt_s!r} is out of range (allowed: 0 < dt_s <= 0.01 s)")
        self.airframe = airframe
        self.gyroscopics = gyroscopics
        self.dt_s = dt_s
        self.p = airframe_vector(airframe, gyroscopics)
        self.env = env.to_vector()
        self.health = healthy(airframe)
        self.x = state.to_vector()
        self.steps = 0
        self._cmd = np.zeros(N_MOTORS)

    @property
    def time_s(self) -> float:
        return self.steps * self.dt_s

    @property
    def state(self) -> State:
        return State.from_vector(self.x)

    def advance(self, motor_cmd_rad_s, n_steps: int) -> None:
        """Hold ``motor_cmd_rad_s`` for ``n_steps`` physics steps."""
        self._cmd[:] = motor_cmd_rad_s
        _advance(self.x, self._cmd, self.p, self.env, self.health, self.dt_s, n_steps)
        self.steps += n_steps

    def set_env(self, env: Environment) -> None:
        self.env = env.to_vector()
