"""The least altitude a failure transient can lose: an optimal control problem (issue 19).

From the state at engagement (after the reaction delay), every free rotor command over the
horizon is a decision variable; the vehicle is model (1) of :mod:`sitl.model.physics` with
the rotor lag up and down and the gyroscopics, and the problem is solved with CasADi and IPOPT
by direct multiple shooting.

**The rotor lag, exactly.**  The plant's rotor follows ``dw/dt = (c - w) / tau`` with
``tau = tau_up`` when ``c > w`` and ``tau_down`` otherwise, for a command ``c`` in
``[0, w_max]``.  The rates it can reach from ``w`` are therefore exactly
``-w / tau_down <= dw/dt <= (w_max - w) / tau_up``, and every rate in between is one command
(``c = w + tau dw/dt``).  The problem takes the rotor acceleration as its input under those
two linear bounds, so it is smooth and it loses nothing of the command set.  The input is held
over each interval (``fine_interval_s`` up to ``fine_window_s``, then ``interval_s``); the bounds
hold at both ends of it, and so over all of it (the command is monotone in between).  A rotor whose command is fixed (the failed one, and the
opposite one for the birotor) follows ``-w / tau_down``.

**Recoverable.**  The terminal state must be one from which a controller can go on: the
thrust axis within ``terminal_tilt_deg`` of vertical and turning at most
``terminal_axis_rate_rad_s``, not sinking (``v_down <= 0``), and its rotors' thrust along
the vertical at least the weight.  :func:`solve` minimises the deepest point below the
altitude at the failure, over the nodes, plus a tiny penalty on the rotor accelerations.

Pure: numpy and CasADi; no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from failsafe.model.airframe import Airframe
from failsafe.model.extras import require
from sitl.model.physics import N_MOTORS, N_STATE, X_MOTOR, X_OMEGA, X_POS, X_QUAT, X_VEL

STRATEGIES = ("birotor", "three_rotor")
TERMINAL_WEIGHT_M = 100.0  # m of cost per unit of a terminal condition's violation
SLACK_TOL = 1e-5  # a terminal slack above this: not recoverable
EFFORT_WEIGHT_M = 1e-4  # m of cost per (full-scale rotor acceleration)^2 s: only to make the optimum unique


@dataclass(frozen=True)
class Problem:
    """One transient: the plant, who is failed and the state at engagement."""

    airframe: Airframe  # the plant's, with its lag
    failed_motor: int  # 1-based
    strategy: str  # "birotor": the opposite rotor is cut; "three_rotor": it stays free
    x0: tuple[float, ...]  # the state at engagement (sitl.model.physics layout)
    down0_m: float  # NED down of the vehicle at the failure: the loss is measured from it
    horizon_s: float = 2.0
    interval_s: float = 0.01  # the input is held this long after fine_window_s
    fine_interval_s: float = 0.001  # and this long before it, where the transient is captured
    fine_window_s: float = 0.5
    substeps: int = 2  # RK4 steps per interval
    gyroscopics: str = "physical"
    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the mean wind (no gusts)
    linear_drag_n_s_m: float = 0.0  # translational drag against it
    terminal_tilt_deg: float = 15.0
    terminal_axis_rate_rad_s: float = 1.0

    def __post_init__(self):
        af = self.airframe
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy = {self.strategy!r} is not known (allowed: {', '.join(STRATEGIES)})")
        if not (af.motor_time_constant_up_s > 0.0 and af.motor_time_constant_down_s > 0.0):
            raise ValueError(
                f"motor_time_constant_up_s = {af.motor_time_constant_up_s}, motor_time_constant_down_s = "
                f"{af.motor_time_constant_down_s}: allowed > 0 s (the bound models the rotor lag)"
            )
        if len(self.x0) != N_STATE:
            raise ValueError(f"x0 has {len(self.x0)} entries (allowed: {N_STATE})")
        if not 0.1 <= self.horizon_s <= 10.0:
            raise ValueError(f"horizon_s = {self.horizon_s}: allowed 0.1-10 s")
        if not 0.001 <= self.interval_s <= 0.05:
            raise ValueError(f"interval_s = {self.interval_s}: allowed 0.001-0.05 s")
        if not 0.001 <= self.fine_interval_s <= self.interval_s:
            raise ValueError(f"fine_interval_s = {self.fine_interval_s}: allowed 0.001 s to interval_s = {self.interval_s} s")
        if not 0.0 <= self.fine_window_s <= self.horizon_s:
            raise ValueError(f"fine_window_s = {self.fine_window_s}: allowed 0 to horizon_s = {self.horizon_s} s")
        if not 1 <= self.substeps <= 20:
            raise ValueError(f"substeps = {self.substeps}: allowed 1-20")
        if self.gyroscopics not in ("physical", "paper"):
            raise ValueError(f"gyroscopics = {self.gyroscopics!r}: allowed physical, paper")

    @property
    def node_times_s(self) -> np.ndarray:
        """The nodes from engagement: every fine_interval_s up to fine_window_s, then every interval_s."""
        n_fine = int(round(self.fine_window_s / self.fine_interval_s))
        t_fine = n_fine * self.fine_interval_s
        n_coarse = int(round((self.horizon_s - t_fine) / self.interval_s))
        return np.concatenate([np.arange(n_fine) * self.fine_interval_s, t_fine + np.arange(n_coarse + 1) * self.interval_s])

    @property
    def intervals(self) -> int:
        return len(self.node_times_s) - 1

    @property
    def opposite_motor(self) -> int:
        return self.airframe.opposite(self.failed_motor)

    @property
    def free_motors(self) -> tuple[int, ...]:
        """1-based motors whose command the problem chooses."""
        cut = {self.failed_motor} | ({self.opposite_motor} if self.strategy == "birotor" else set())
        return tuple(m for m in range(1, N_MOTORS + 1) if m not in cut)


@dataclass(frozen=True)
class Solution:
    """One optimum: the node states, the rotor accelerations and what IPOPT said."""

    t_s: np.ndarray  # (N+1,) from engagement
    x: np.ndarray  # (N+1, 17)
    rotor_accel_rad_s2: np.ndarray  # (N, 4), the fixed rotors' too
    altitude_loss_m: float  # deepest node below down0_m (0 if never below)
    status: str
    success: bool  # IPOPT converged
    iterations: int
    start: int
    terminal_slack: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)  # what each terminal condition misses by

    @property
    def recoverable(self) -> bool:
        """Converged, and every terminal condition met."""
        return self.success and max(self.terminal_slack) <= SLACK_TOL

    @property
    def terminal(self) -> dict:
        return terminal_figures(self.x[-1])


def terminal_figures(x: np.ndarray) -> dict:
    """Tilt (deg), thrust-axis rate (rad/s) and down speed (m/s) of a state vector."""
    qw, qx, qy, qz = (float(v) for v in x[X_QUAT : X_QUAT + 4])
    n2 = qw * qw + qx * qx + qy * qy + qz * qz
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy) / n2
    return {
        "tilt_deg": math.degrees(math.acos(max(-1.0, min(1.0, r22)))),
        "axis_rate_rad_s": math.hypot(float(x[X_OMEGA]), float(x[X_OMEGA + 1])),
        "down_speed_m_s": float(x[X_VEL + 2]),
    }


def _dynamics(ca, pr: Problem):
    """dx/dt = f(x, wdot) of model (1) without the ground, as a CasADi SX function."""
    af, physical = pr.airframe, pr.gyroscopics == "physical"
    x = ca.SX.sym("x", N_STATE)
    wdot = ca.SX.sym("wdot", N_MOTORS)
    vel = x[X_VEL : X_VEL + 3]
    qw, qx, qy, qz = (x[X_QUAT + i] for i in range(4))
    ox, oy, oz = (x[X_OMEGA + i] for i in range(3))
    w = x[X_MOTOR : X_MOTOR + N_MOTORS]
    n2 = qw * qw + qx * qx + qy * qy + qz * qz
    r02 = 2.0 * (qx * qz + qw * qy) / n2
    r12 = 2.0 * (qy * qz - qw * qx) / n2
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy) / n2
    kt, kq, ip = af.thrust_coeff_n_s2, af.drag_coeff_n_m_s2, af.rotor_inertia_kg_m2
    thrust = tx = ty = tz = hz = hdz = 0.0
    for i, m in enumerate(af.motors_by_number):
        mx, my, _ = m.pos_frd_m
        s = m.spin_sign
        ti = kt * w[i] ** 2
        thrust += ti
        tx -= my * ti
        ty += mx * ti
        tz -= s * kq * w[i] ** 2
        hz += (s if physical else 1.0) * ip * w[i]
        if physical:
            hdz += s * ip * wdot[i]
    ix, iy, iz = af.inertia_diag_kg_m2
    fox, foy, foz = af.body_friction_diag_n_m_s
    m_kg = af.mass_kg
    drag = [-pr.linear_drag_n_s_m * (vel[i] - pr.wind_ned_m_s[i]) for i in range(3)]
    acc = ca.vertcat(
        (-r02 * thrust + drag[0]) / m_kg, (-r12 * thrust + drag[1]) / m_kg, (-r22 * thrust + drag[2]) / m_kg + af.gravity_m_s2
    )
    dq = 0.5 * ca.vertcat(
        -qx * ox - qy * oy - qz * oz,
        qw * ox + qy * oz - qz * oy,
        qw * oy - qx * oz + qz * ox,
        qw * oz + qx * oy - qy * ox,
    )
    domega = ca.vertcat(
        (-(oy * iz * oz - oz * iy * oy) - oy * hz - fox * ox + tx) / ix,
        (-(oz * ix * ox - ox * iz * oz) + ox * hz - foy * oy + ty) / iy,
        (-(ox * iy * oy - oy * ix * ox) - foz * oz + tz - hdz) / iz,
    )
    return ca.Function("f", [x, wdot], [ca.vertcat(vel, acc, dq, domega, wdot)])


def _interval(ca, f, substeps: int, fixed: np.ndarray, tau_down_s: float):
    """One interval ``dt`` of ``substeps`` RK4 steps: the free rotors' accelerations held, the
    fixed rotors coasting."""
    x = ca.SX.sym("x", N_STATE)
    u = ca.SX.sym("u", N_MOTORS)
    dt = ca.SX.sym("dt")
    h = dt / substeps

    def rates(xs):
        wd = [(-xs[X_MOTOR + i] / tau_down_s) if fixed[i] else u[i] for i in range(N_MOTORS)]
        return f(xs, ca.vertcat(*wd))

    xs = x
    for _ in range(substeps):
        k1 = rates(xs)
        k2 = rates(xs + 0.5 * h * k1)
        k3 = rates(xs + 0.5 * h * k2)
        k4 = rates(xs + h * k3)
        xs = xs + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("F", [x, u, dt], [xs])


def guess_from(pr: Problem, t_s, xs) -> tuple[np.ndarray, np.ndarray]:
    """A start for IPOPT from a flown trajectory (``t_s`` from engagement, state vectors ``xs``):
    its states at the nodes (held after its end) and the free rotors' accelerations between them,
    clipped into their bounds."""
    t_s, xs = np.asarray(t_s, float), np.asarray(xs, float)
    tn = pr.node_times_s
    x = np.column_stack([np.interp(tn, t_s, xs[:, j]) for j in range(N_STATE)])
    x[0] = pr.x0
    return x, accelerations(pr, x)


def hover_guess(pr: Problem) -> tuple[np.ndarray, np.ndarray]:
    """A start for IPOPT with every node at x0's position, level, the free rotors at x0's speeds."""
    x = np.tile(np.asarray(pr.x0, float), (pr.intervals + 1, 1))
    x[1:, X_VEL : X_VEL + 3] = 0.0
    x[1:, X_QUAT : X_QUAT + 4] = (1.0, 0.0, 0.0, 0.0)
    x[1:, X_OMEGA : X_OMEGA + 2] = 0.0
    return x, accelerations(pr, x)


def accelerations(pr: Problem, x: np.ndarray) -> np.ndarray:
    """The free rotors' accelerations between the nodes of ``x``, clipped into their bounds."""
    af = pr.airframe
    u = np.zeros((pr.intervals, N_MOTORS))
    for m in pr.free_motors:
        w = x[:, X_MOTOR + m - 1]
        hi = (af.motor_speed_max_rad_s - np.maximum(w[:-1], w[1:])) / af.motor_time_constant_up_s
        lo = -np.minimum(w[:-1], w[1:]) / af.motor_time_constant_down_s
        u[:, m - 1] = np.clip(np.diff(w) / np.diff(pr.node_times_s), lo, hi)
    return u


def perturbed(pr: Problem, guess, rng: np.random.Generator, spread: float) -> tuple[np.ndarray, np.ndarray]:
    """``guess`` with the free rotors' node speeds moved by noise of ``spread`` x w_max."""
    x = guess[0].copy()
    wmax = pr.airframe.motor_speed_max_rad_s
    for m in pr.free_motors:
        j = X_MOTOR + m - 1
        x[1:, j] = np.clip(x[1:, j] + rng.normal(0.0, spread * wmax, pr.intervals), 0.0, wmax)
    return x, accelerations(pr, x)


def state_scale(af: Airframe) -> np.ndarray:
    """Each state's typical size, so that IPOPT sees numbers near one."""
    sc = np.ones(N_STATE)
    sc[X_OMEGA : X_OMEGA + 3] = 10.0
    sc[X_MOTOR : X_MOTOR + N_MOTORS] = af.motor_speed_max_rad_s
    return sc


def solve(pr: Problem, guesses, max_iter: int = 1000, progress=None) -> list[Solution]:
    """Solve from each of ``guesses`` (pairs of node states and rotor accelerations, as
    :func:`guess_from` and :func:`hover_guess` make them); every solution, best first."""
    ca = require("casadi", "analysis", "sitl bound")
    af = pr.airframe
    n, wmax = pr.intervals, af.motor_speed_max_rad_s
    tau_up, tau_down = af.motor_time_constant_up_s, af.motor_time_constant_down_s
    fixed = np.array([m not in pr.free_motors for m in range(1, N_MOTORS + 1)])
    f = _dynamics(ca, pr)
    t_nodes = pr.node_times_s
    dts = np.diff(t_nodes)
    n_fine = int(np.sum(dts < pr.interval_s - 1e-9))
    fine_sub = max(1, math.ceil(pr.substeps * pr.fine_interval_s / pr.interval_s))  # the same step length or less
    # the capture's intervals and the rest, each group one mapped RK4 (an empty group is left out)
    groups = [
        (lo, hi, _interval(ca, f, sub, fixed, tau_down).map(hi - lo))
        for lo, hi, sub in ((0, n_fine, fine_sub), (n_fine, n, pr.substeps))
        if hi > lo
    ]

    def step(xk, uk, dtk):
        return ca.horzcat(*(F(xk[:, lo:hi], uk[:, lo:hi], dtk[:, lo:hi]) for lo, hi, F in groups))

    x0 = np.asarray(pr.x0, float)
    xs_scale = state_scale(af)
    x_off = np.zeros(N_STATE)
    x_off[X_POS : X_POS + 3] = x0[X_POS : X_POS + 3]
    u_scale = wmax / tau_up

    # an MX graph over the mapped SX intervals, expanded to one SX function for IPOPT from 3 starts (see opts)
    Xs = ca.MX.sym("X", N_STATE, n + 1)  # scaled: x = x_off + xs_scale * Xs
    Us = ca.MX.sym("U", N_MOTORS, n)  # scaled: u = u_scale * Us
    s = ca.MX.sym("s")
    X = ca.repmat(ca.DM(x_off), 1, n + 1) + ca.diag(ca.DM(xs_scale)) @ Xs
    U = u_scale * Us
    g, lbg, ubg = [], [], []

    def con(expr, lo, hi):
        g.append(ca.vec(expr))
        k = int(expr.numel())
        lbg.extend([lo] * k)
        ubg.extend([hi] * k)

    con(Xs[:, 0] - (x0 - x_off) / xs_scale, 0.0, 0.0)
    con(ca.diag(ca.DM(1.0 / xs_scale)) @ (step(X[:, :-1], U, ca.DM(dts).T) - X[:, 1:]), 0.0, 0.0)
    con(X[X_POS + 2, :] - pr.down0_m - s, -math.inf, 0.0)  # the deepest node
    for m in pr.free_motors:
        i = m - 1
        w = X[X_MOTOR + i, :]
        for ends in (w[:-1], w[1:]):  # the command stays in [0, w_max] over the whole interval
            con((U[i, :] * tau_up + ends) / wmax, -math.inf, 1.0)
            con((U[i, :] * tau_down + ends) / wmax, 0.0, math.inf)
    xn = X[:, -1]
    qw, qx, qy, qz = (xn[X_QUAT + i] for i in range(4))
    n2 = qw * qw + qx * qx + qy * qy + qz * qz
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy) / n2
    # recoverable at the end, each condition with a slack that costs TERMINAL_WEIGHT_M per unit:
    # the problem is always feasible, and an optimum with a slack left is not recoverable
    e = ca.MX.sym("e", 4)
    con(r22 + e[0], math.cos(math.radians(pr.terminal_tilt_deg)), math.inf)
    con((xn[X_OMEGA] ** 2 + xn[X_OMEGA + 1] ** 2 - e[1]) / pr.terminal_axis_rate_rad_s**2, -math.inf, 1.0)
    con(xn[X_VEL + 2] - e[2], -math.inf, 0.0)
    weight = af.mass_kg * af.gravity_m_s2
    thrust = af.thrust_coeff_n_s2 * ca.sumsqr(xn[X_MOTOR : X_MOTOR + N_MOTORS])
    con(thrust * r22 / weight - 1.0 + e[3], 0.0, math.inf)

    free_rows = [m - 1 for m in pr.free_motors]
    effort = EFFORT_WEIGHT_M * ca.sum2(ca.sum1(Us[free_rows, :] ** 2) * ca.DM(dts).T)
    V = ca.vertcat(ca.vec(Xs), ca.vec(Us), s, e)
    nlp = {"x": V, "f": s + effort + TERMINAL_WEIGHT_M * ca.sum1(e), "g": ca.vertcat(*g)}
    opts = {
        # SX builds in 20-30 s and 2 GB, then evaluates three times faster than MX (0.3 GB, built at
        # once): the 1 ms grid's 2 s case took 88 s with SX, 103 s with MX from 3 starts, 40 s and 28 s
        # from one (the even point is 2 starts)
        "expand": len(guesses) >= 3,
        "ipopt.print_level": 0,
        "print_time": False,
        "ipopt.sb": "yes",
        "ipopt.max_iter": max_iter,
        "ipopt.tol": 1e-8,
        "ipopt.acceptable_tol": 1e-6,
        "ipopt.acceptable_iter": 10,
        "ipopt.mu_strategy": "adaptive",
    }
    solver = ca.nlpsol("bound", "ipopt", nlp, opts)
    nx = N_STATE * (n + 1)
    lbx = np.full(V.numel(), -math.inf)
    ubx = np.full(V.numel(), math.inf)
    lbx[-4:] = 0.0
    for i in range(N_MOTORS):
        if fixed[i]:  # their input is unused: their rate is in the dynamics
            idx = nx + np.arange(n) * N_MOTORS + i
            lbx[idx] = ubx[idx] = 0.0
        rows = np.arange(n + 1) * N_STATE + X_MOTOR + i
        lbx[rows], ubx[rows] = 0.0, 1.0
    out = []
    for k, (xg, ug) in enumerate(guesses):
        xgs = (np.asarray(xg, float) - x_off) / xs_scale
        ugs = np.asarray(ug, float) / u_scale
        ugs[:, fixed] = 0.0
        s0 = max(0.0, float(np.max(np.asarray(xg)[:, X_POS + 2]) - pr.down0_m))
        v0 = np.concatenate([xgs.reshape(-1), ugs.reshape(-1), [s0], np.full(4, 0.1)])
        r = solver(x0=v0, lbx=lbx, ubx=ubx, lbg=np.array(lbg), ubg=np.array(ubg))
        st = solver.stats()
        v = np.asarray(r["x"]).ravel()
        xs = x_off + xs_scale * v[:nx].reshape(n + 1, N_STATE)
        us = u_scale * v[nx : nx + N_MOTORS * n].reshape(n, N_MOTORS)
        for i in range(N_MOTORS):  # the fixed rotors' actual rate, for the record
            if fixed[i]:
                us[:, i] = np.diff(xs[:, X_MOTOR + i]) / dts
        sol = Solution(
            t_s=t_nodes,
            x=xs,
            rotor_accel_rad_s2=us,
            altitude_loss_m=max(0.0, float(np.max(xs[:, X_POS + 2]) - pr.down0_m)),
            status=str(st["return_status"]),
            success=bool(st["success"]),
            iterations=int(st["iter_count"]),
            start=k,
            terminal_slack=tuple(float(v) for v in v[-4:]),
        )
        if progress is not None:
            what = "recoverable" if sol.recoverable else f"NOT recoverable (terminal slack {max(sol.terminal_slack):.3g})"
            progress(
                f"  start {k + 1}/{len(guesses)}: {sol.status}, {what}, {sol.altitude_loss_m:.3f} m lost, "
                f"{sol.iterations} iterations ({sum(v for key, v in st.items() if key.startswith('t_wall_nlp')):.1f} s in the model)"
            )
        out.append(sol)
    return sorted(out, key=lambda z: (not z.recoverable, not z.success, z.altitude_loss_m))


def rk4_factor(dt_s: float, tau_s: float) -> float:
    """What the plant's RK4 step multiplies ``w - c`` by over ``dt_s`` with the command held."""
    a = dt_s / tau_s
    return 1.0 - a + a * a / 2.0 - a**3 / 6.0 + a**4 / 24.0


def commands_for(pr: Problem, sol: Solution, dt_s: float) -> np.ndarray:
    """The motor commands (rad/s) per physics step ``dt_s`` that make the plant's RK4 rotors pass
    through the optimum's rotor speeds (linear over each interval): (steps, 4)."""
    af = pr.airframe
    for name in ("interval_s", "fine_interval_s"):
        per = getattr(pr, name) / dt_s
        if abs(per - round(per)) > 1e-6 or round(per) < 1:
            raise ValueError(f"dt_s = {dt_s}: allowed a divisor of {name} = {getattr(pr, name)}")
    w_nodes = sol.x[:, X_MOTOR : X_MOTOR + N_MOTORS]
    t_nodes = sol.t_s
    t = np.arange(1, int(round(t_nodes[-1] / dt_s)) + 1) * dt_s
    targets = np.column_stack([np.interp(t, t_nodes, w_nodes[:, i]) for i in range(N_MOTORS)])
    phi_up, phi_down = rk4_factor(dt_s, af.motor_time_constant_up_s), rk4_factor(dt_s, af.motor_time_constant_down_s)
    fixed = [m not in pr.free_motors for m in range(1, N_MOTORS + 1)]
    cmds = np.zeros_like(targets)
    w = np.asarray(pr.x0, float)[X_MOTOR : X_MOTOR + N_MOTORS].copy()
    for k in range(len(t)):
        for i in range(N_MOTORS):
            if fixed[i]:
                c = 0.0
            else:
                phi = phi_up if targets[k, i] > w[i] else phi_down
                c = (targets[k, i] - w[i] * phi) / (1.0 - phi)
                c = min(max(c, 0.0), af.motor_speed_max_rad_s)
            cmds[k, i] = c
            w[i] = c + (w[i] - c) * (phi_up if c > w[i] else phi_down)
    return cmds
