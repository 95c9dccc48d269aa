"""Design of the reduced-attitude birotor loop (pure; numpy only: failsafe.control.linalg).

The birotor spins about its thrust axis.  In the arm frame A (x_A along the running
arm) the spinning hover is an equilibrium that is *constant in the body frame*
(Mueller & D'Andrea, "relaxed hover"): body z along the desired thrust direction,
body rates (0, 0, r), both rotors at the same speed, with the spin r set by
c u / rho_u = F_oz r.

Linearised about it, with n = (n_x, n_y) the desired thrust direction expressed in
the arm frame (zero when aligned) and (p, q) the arm-frame roll and pitch rates::

    dn_x/dt = r n_y - q
    dn_y/dt = -r n_x + p
    J_x dp/dt = ((J_y - J_z) r - h) q
    J_y dq/dt = ((J_z - J_x) r + h) p + tau_y

h is the rotor angular momentum along z_b (physical: spin sign x Ip x sum w).  A
single torque axis, turning with the body, reaches both tilt directions through the
spin and the gyroscopic coupling: the pair is controllable whenever r != 0, a != 0 and
r + a != 0 (a = J_x dp/dt / q).  At r = 0 it is not: p + a n_x is then conserved,
which is why the spin must build up before a large tilt can be undone.  The gains are
a discrete LQR on the zero-order-hold model at the control period
(failsafe.control.linalg.solve_discrete_are), with a prescribed decay rate: the Riccati equation is solved for
the model scaled by exp(alpha dt), which places every nominal closed-loop pole left of
-2 alpha.  No attitude integral is needed: a world-frame bias is removed by the
position PID's integral, and of a body-fixed torque bias a single torque axis could
null only one component.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from failsafe.control.linalg import expm, solve_discrete_are
from failsafe.model.airframe import Airframe, Birotor, arm_inertia

STATE_NAMES = ("n_x", "n_y", "p_rad_s", "q_rad_s")


@dataclass(frozen=True)
class Equilibrium:
    thrust_n: float
    spin_rate_rad_s: float
    motor_speed_rad_s: float
    rotor_momentum_n_m_s: float
    tilt_deg: float
    thrust_margin: float  # max thrust / this thrust
    torque_margin_n_m: float  # largest |tau_y| at this thrust without saturating a rotor


def arm_inertia_diag(airframe: Airframe, birotor: Birotor) -> tuple[float, float, float]:
    """The inertia about the arm frame's axes; the model needs them to be principal axes."""
    j, _ = arm_inertia(airframe, birotor)
    jx, jxy, jy, jz = j[0], j[1], j[4], j[8]
    if abs(jxy) > 1e-6 * max(jx, jy):
        ix, iy, _ = airframe.inertia_diag_kg_m2
        raise ValueError(
            f"airframe {airframe.name}: the arm at {math.degrees(birotor.arm_angle_rad):.0f} deg is not a principal axis "
            f"(Ix = {ix:g}, Iy = {iy:g} kg m^2); the reduced-attitude design needs Ix == Iy or an arm along x or y"
        )
    return jx, jy, jz


def equilibrium(airframe: Airframe, birotor: Birotor, thrust_n: float | None = None) -> Equilibrium:
    """The spinning equilibrium at ``thrust_n`` (default: hover), with the physical rotor momentum."""
    t = airframe.mass_kg * airframe.gravity_m_s2 if thrust_n is None else thrust_n
    kt = airframe.thrust_coeff_n_s2
    w = math.sqrt(t / (2.0 * kt))
    foz = airframe.body_friction_diag_n_m_s[2]
    if foz <= 0.0:
        raise ValueError("body_friction_diag_n_m_s[2] must be > 0: without yaw friction the spin has no equilibrium")
    r = -birotor.spin_sign * airframe.drag_coeff_n_m_s2 * t / (kt * foz)
    h = birotor.spin_sign * airframe.rotor_inertia_kg_m2 * 2.0 * w
    wmax2 = airframe.motor_speed_max_rad_s**2
    tmax = 2.0 * kt * wmax2
    l_arm = min(birotor.plus_x_m, -birotor.minus_x_m)
    torque_margin = kt * l_arm * 2.0 * min(wmax2 - w * w, w * w)
    return Equilibrium(t, r, w, h, 0.0, tmax / t, torque_margin)


def linear_model(airframe: Airframe, birotor: Birotor, eq: Equilibrium):
    """Continuous (A, B) about ``eq``; state (n_x, n_y, p, q), input tau_y [N m]."""
    jx, jy, jz = arm_inertia_diag(airframe, birotor)
    r, h = eq.spin_rate_rad_s, eq.rotor_momentum_n_m_s
    n = 4
    a = np.zeros((n, n))
    a[0, 1] = r
    a[0, 3] = -1.0
    a[1, 0] = -r
    a[1, 2] = 1.0
    a[2, 3] = ((jy - jz) * r - h) / jx
    a[3, 2] = ((jz - jx) * r + h) / jy
    b = np.zeros((n, 1))
    b[3, 0] = 1.0 / jy
    return a, b


def dlqr(ad, bd, q, r, decay_rate_rad_s: float, dt_s: float):
    """Discrete LQR gain for u = -K x with all poles inside |z| < exp(-decay * dt)."""
    s = math.exp(decay_rate_rad_s * dt_s)
    p = solve_discrete_are(ad * s, bd * s, q, r)
    return np.linalg.solve(r + (s * s) * bd.T @ p @ bd, (s * s) * bd.T @ p @ ad)


def closed_loop_rates(ad, bd, k, dt_s: float) -> np.ndarray:
    """Closed-loop eigenvalues as continuous-equivalent rates log(z)/dt [1/s]."""
    z = np.linalg.eigvals(ad - bd @ k)
    return np.log(z.astype(complex)) / dt_s


def actuated_model(a, b, dt_s: float, motor_tau_s: float = 0.0, delay_s: float = 0.0):
    """The discrete model with the rotors' lag and the loop's delay.

    The continuous plant (A, B) gets the realised torque T as a state when the rotors lag
    (``dT/dt = (u - T) / motor_tau_s``).  The command then reaches the plant ``delay_s``
    late: with ``delay_s = m dt + eps`` (0 <= eps < dt), over [t_k, t_k+1) the plant sees
    u_{k-m-1} for eps and u_{k-m} for the rest, so

        x_{k+1} = Ad x_k + B_a u_{k-m-1} + B_b u_{k-m},
        B_b = int_0^{dt-eps} e^{As} ds B,   B_a = e^{A(dt-eps)} int_0^eps e^{As} ds B,

    exactly (zero-order hold with a fractional delay).  The augmented state is
    (x, [T], u_{k-1}, ..., u_{k-L}): the controller knows its own past commands, so the
    whole state is available.  A delay in the measurement is the same as one in the
    command for the loop (the controller acts on the delayed state); ``delay_s`` is their sum.

    Returns (Ad, Bd, n_plant, buffer_len) with n_plant = 4 or 5 (with T).
    """
    n0 = a.shape[0]
    if motor_tau_s > 0.0:
        a5 = np.zeros((n0 + 1, n0 + 1))
        a5[:n0, :n0] = a
        a5[:n0, n0] = b[:, 0]
        a5[n0, n0] = -1.0 / motor_tau_s
        b5 = np.zeros((n0 + 1, 1))
        b5[n0, 0] = 1.0 / motor_tau_s
        a, b = a5, b5
    n = a.shape[0]

    def gamma(t):
        big = np.zeros((n + 1, n + 1))
        big[:n, :n] = a * t
        big[:n, n] = b[:, 0] * t
        e = expm(big)
        return e[:n, :n], e[:n, n : n + 1]

    m = int(math.floor(delay_s / dt_s + 1e-9))
    eps = delay_s - m * dt_s
    if eps < 1e-9 * dt_s:
        eps = 0.0
    ad, _ = gamma(dt_s)
    e_rest, g_rest = gamma(dt_s - eps)
    _, g_eps = gamma(eps)
    b_now = g_rest  # acts on u_{k-m}
    b_prev = e_rest @ g_eps  # acts on u_{k-m-1}
    buf = m + (1 if eps > 0.0 else 0)
    na = n + buf
    ad_aug = np.zeros((na, na))
    bd_aug = np.zeros((na, 1))
    ad_aug[:n, :n] = ad
    if m == 0:
        bd_aug[:n] += b_now
    else:
        ad_aug[:n, n + m - 1 : n + m] += b_now
    if eps > 0.0:
        ad_aug[:n, n + m : n + m + 1] += b_prev
    if buf:
        bd_aug[n, 0] = 1.0  # slot 1 holds u_{k}, seen as u_{(k+1)-1}
        for j in range(1, buf):
            ad_aug[n + j, n + j - 1] = 1.0
    return ad_aug, bd_aug, n, buf


@dataclass(frozen=True)
class Design:
    equilibrium: Equilibrium
    a: np.ndarray
    b: np.ndarray
    ad: np.ndarray  # augmented discrete model (x, [T], command buffer)
    bd: np.ndarray
    k: np.ndarray  # (1, n): tau_y = -k @ z, z = (n_x, n_y, p, q, [T], u_{k-1}, ..., u_{k-L})
    rates: np.ndarray  # closed-loop eigenvalues at the design point, 1/s
    motor_tau_s: float = 0.0  # the torque lag designed for (0: instant rotors)
    delay_s: float = 0.0  # the loop delay designed for
    n_plant: int = 4  # 4, or 5 with the realised torque T
    buffer_len: int = 0  # past commands in the state

    @property
    def slowest_rate_rad_s(self) -> float:
        return float(np.max(self.rates.real))


def design(
    airframe: Airframe,
    birotor: Birotor,
    *,
    q_diag,
    r_weight: float,
    decay_rate_rad_s: float,
    dt_s: float,
    motor_tau_s: float = 0.0,
    delay_s: float = 0.0,
) -> Design:
    """The LQR at the spinning hover, for rotors that lag ``motor_tau_s`` and a loop ``delay_s`` late."""
    eq = equilibrium(airframe, birotor)
    a, b = linear_model(airframe, birotor, eq)
    ad, bd, n_plant, buf = actuated_model(a, b, dt_s, motor_tau_s, delay_s)
    q = np.zeros((ad.shape[0], ad.shape[0]))
    q[:4, :4] = np.diag(q_diag)
    k = dlqr(ad, bd, q, np.array([[r_weight]]), decay_rate_rad_s, dt_s)
    return Design(eq, a, b, ad, bd, k, closed_loop_rates(ad, bd, k, dt_s), motor_tau_s, delay_s, n_plant, buf)


def loop_margins(d: Design, dt_s: float, n_freq: int = 4000) -> dict:
    """Margins of the attitude loop broken at the torque command: L(z) = K (zI - Ad)^-1 Bd.

    Returns the gain margins (down and up, as factors), the phase margin (deg), its
    crossover (rad/s) and the delay margin (s) = phase margin / crossover.
    """
    n = d.ad.shape[0]
    w = np.linspace(1e-3, math.pi / dt_s * 0.999, n_freq)
    z = np.exp(1j * w * dt_s)
    lz = np.array([(d.k @ np.linalg.solve(zi * np.eye(n) - d.ad, d.bd))[0, 0] for zi in z])
    # phase crossovers: L real and negative -> gain margin 1/|L|
    gm_up, gm_down = math.inf, 0.0
    im = lz.imag
    for i in np.nonzero(np.sign(im[:-1]) != np.sign(im[1:]))[0]:
        re = lz[i].real
        if re < 0.0:
            f = 1.0 / abs(re)
            if f > 1.0:
                gm_up = min(gm_up, f)
            else:
                gm_down = max(gm_down, f)
    mag = np.abs(lz)
    pm, wc = math.inf, math.nan
    for i in np.nonzero(np.sign(mag[:-1] - 1.0) != np.sign(mag[1:] - 1.0))[0]:
        ph = math.degrees(np.angle(-lz[i]))  # distance of L from -1, in phase
        if abs(ph) < abs(pm):
            pm, wc = abs(ph), float(w[i])
    return {
        "gain_margin_up": gm_up,
        "gain_margin_down": gm_down,
        "phase_margin_deg": pm,
        "crossover_rad_s": wc,
        "delay_margin_s": math.radians(pm) / wc if math.isfinite(pm) and wc > 0 else math.inf,
    }


def tolerated_lag_range_s(d: Design, dt_s: float, limit_s: float = 0.5) -> tuple[float, float]:
    """The range of true motor time constants around the design's for which the fixed gains,
    with their own torque estimate, keep the attitude loop stable: (shortest, longest)."""

    def stable(tau):
        ad, bd, n_true, buf = actuated_model(d.a, d.b, dt_s, tau, d.delay_s)
        return _closed_loop_with_model_mismatch(ad, bd, n_true, buf, d)

    def edge(inside, outside):
        if stable(outside):
            return outside
        for _ in range(30):
            mid = 0.5 * (inside + outside)
            inside, outside = (mid, outside) if stable(mid) else (inside, mid)
        return inside

    shortest = 1e-4  # instant rotors stand for the lower end (a zero lag has no lag state to model)
    centre = max(d.motor_tau_s, shortest)
    if not stable(centre):
        return (math.nan, math.nan)
    lo = edge(centre, shortest)
    return (0.0 if lo == shortest else lo, edge(centre, limit_s))


def _closed_loop_with_model_mismatch(ad_true, bd_true, n_true, buf_true, d: Design) -> bool:
    """Spectral radius < 1 of the true plant (lag ``ad_true``) under the controller with its own torque estimate."""
    # state: true plant (n_true + its buffer) and the controller's estimate of T (if it models a lag)
    if d.buffer_len != buf_true:
        raise ValueError("the delay must match to compare lags")
    nt = ad_true.shape[0]
    has_est = d.n_plant == 5
    na = nt + (1 if has_est else 0)
    m = np.zeros((na, na))
    m[:nt, :nt] = ad_true
    # the controller's z = (n_x, n_y, p, q, [T_hat], buffer)
    sel = np.zeros((d.ad.shape[0], na))
    sel[:4, :4] = np.eye(4)
    if has_est:
        sel[4, nt] = 1.0
    sel[d.n_plant :, n_true:nt] = np.eye(buf_true)
    kz = d.k @ sel  # u = -kz @ state
    m[:nt, :] -= bd_true @ kz
    if has_est:
        # T_hat_{k+1} = row 4 of (Ad z + Bd u)
        row = d.ad[4:5, :] @ sel - d.bd[4:5, :] @ kz
        m[nt, :] = row[0]
    return float(np.max(np.abs(np.linalg.eigvals(m)))) < 1.0


def full_loop_matrix(
    airframe: Airframe,
    birotor: Birotor,
    eq: Equilibrium,
    k: np.ndarray,
    kp: float,
    kd: float,
    ki: float,
    gain_scale: float = 1.0,
    motor_tau_s: float = 0.0,
) -> np.ndarray:
    """Continuous closed-loop matrix of the horizontal position PID (12) around the attitude loop.

    Isotropic horizontal PID gains commute with the spin, so in a frame turning with the
    body's yaw the whole linearised loop is time-invariant.  State (10): horizontal
    position error, velocity error and integral (2 each, turning frame), n (2), p, q.
    ``gain_scale`` multiplies the realised acceleration (m_model / m_true for a mass
    mismatch).  The attitude gain ``k`` acts on the sampled state in the real
    controller; this continuous model is a guide to the coupling, the discrete
    attitude eigenvalues are in :class:`Design`.
    """
    g = airframe.gravity_m_s2
    jx, jy, jz = arm_inertia_diag(airframe, birotor)
    r, h = eq.spin_rate_rad_s, eq.rotor_momentum_n_m_s
    rot = np.array([[0.0, -1.0], [1.0, 0.0]])
    i2 = np.eye(2)
    n = 10
    e_, v_, s_, n_ = slice(0, 2), slice(2, 4), slice(4, 6), slice(6, 8)
    ip, iq = 8, 9
    a = np.zeros((n, n))
    a[e_, e_] = -r * rot
    a[e_, v_] = i2
    # realised horizontal acceleration = scale * mu + g * n (tilt of the axis against the demand)
    a[v_, e_] = -gain_scale * kp * i2
    a[v_, v_] = -gain_scale * kd * i2 - r * rot
    a[v_, s_] = -gain_scale * ki * i2
    a[v_, n_] = g * i2
    a[s_, e_] = i2
    a[s_, s_] = -r * rot
    # the demanded axis moves with mu: dn/dt gains -(1/g) R^T dmu/dt
    vdot = a[v_, :].copy()
    vdot[:, v_] += r * rot
    eye = np.eye(n)
    mudot = -kp * eye[v_, :] - kd * vdot - ki * eye[e_, :]
    a[n_, :] += -mudot / g
    a[6, 7] += r
    a[6, iq] += -1.0
    a[7, 6] += -r
    a[7, ip] += 1.0
    a[ip, iq] = ((jy - jz) * r - h) / jx
    a[iq, ip] = ((jz - jx) * r + h) / jy
    kv = np.asarray(k, float).ravel()
    if kv.size == 4:
        kfull = np.zeros(n)
        kfull[[6, 7, ip, iq]] = kv
        b = np.zeros(n)
        b[iq] = 1.0 / jy
        return a - np.outer(b, kfull)
    if kv.size != 5 or motor_tau_s <= 0.0:
        raise ValueError(
            f"full_loop_matrix takes the 4 gains of instant rotors or the 5 of lagging ones with motor_tau_s > 0 "
            f"(got {kv.size} gains, motor_tau_s = {motor_tau_s}); a loop delay has no finite continuous model"
        )
    # the realised torque T lags the command: dT/dt = (u - T) / tau, J_y dq/dt = ... + T
    a5 = np.zeros((n + 1, n + 1))
    a5[:n, :n] = a
    a5[iq, n] = 1.0 / jy
    a5[n, n] = -1.0 / motor_tau_s
    kfull = np.zeros(n + 1)
    kfull[[6, 7, ip, iq, n]] = kv
    b = np.zeros(n + 1)
    b[n] = 1.0 / motor_tau_s
    return a5 - np.outer(b, kfull)
