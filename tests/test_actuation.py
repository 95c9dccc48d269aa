"""Issue 8: the birotor loop designed for lagging rotors and a late loop, the thrust law,
and landings from real flight states.  Offline runs: the physics, planner and controller
in one process (``sitl.harness.offline``), with the motor lag and the delays of ``[actuation]``."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from scipy.integrate import solve_ivp

from failsafe.control import design as D
from failsafe.control.controllers import VehicleState, load_gains, make_controller
from failsafe.control.planner import Setpoint
from failsafe.model.airframe import load_airframe
from sitl.harness.offline import run_offline
from sitl.harness.scenario import ActuationSpec, load_scenario

from .conftest import FAILSAFE_DATA, SITL_DATA

SCEN = SITL_DATA / "scenarios"
GAINS = load_gains("reduced_attitude", FAILSAFE_DATA / "controllers" / "reduced_attitude.toml")


def fly(name, *, tau_up_s=None, tau_down_s=None, reaction_s=None, command_delay_s=0.0, **start):
    sc = load_scenario(SCEN / f"{name}.toml")
    ac = ActuationSpec(motor_time_constant_up_s=tau_up_s, motor_time_constant_down_s=tau_down_s, command_delay_s=command_delay_s)
    st_ = dataclasses.replace(sc.start, **start)
    if reaction_s is not None:
        st_ = dataclasses.replace(st_, reaction_delay_s=reaction_s)
    return run_offline(dataclasses.replace(sc, actuation=ac, start=st_))[0]


# ---- the discrete model with lag and delay, against a fine continuous integration ----------


@pytest.mark.parametrize("tau_s", [0.0, 0.03, 0.08])
@pytest.mark.parametrize("delay_s", [0.0, 0.004, 0.02, 0.037])
def test_actuated_model_matches_continuous_integration(paper_airframe, tau_s, delay_s):
    """x_{k+1} of the augmented model equals the continuous plant integrated with the command
    held over each period and reaching it delay_s late (two implementations cross-checked)."""
    b_ = paper_airframe.birotor(2)
    eq = D.equilibrium(paper_airframe, b_)
    a, b = D.linear_model(paper_airframe, b_, eq)
    dt = 0.01
    ad, bd, n_plant, buf = D.actuated_model(a, b, dt, tau_s, delay_s)
    rng = np.random.default_rng(3)
    u = rng.normal(0.0, 0.05, 30)
    x0 = rng.normal(0.0, 0.1, 4)

    def u_at(t):  # the command reaching the plant at time t
        k = math.floor((t - delay_s) / dt + 1e-12)
        return u[k] if 0 <= k < len(u) else 0.0

    def f(t, x):
        xdot = np.zeros_like(x)
        if tau_s > 0.0:
            xdot[:4] = a @ x[:4] + b[:, 0] * x[4]
            xdot[4] = (u_at(t) - x[4]) / tau_s
        else:
            xdot[:4] = a @ x[:4] + b[:, 0] * u_at(t)
        return xdot

    x = np.zeros(n_plant)
    x[:4] = x0
    z = np.concatenate([x, np.zeros(buf)])
    for k in range(len(u)):
        t0 = k * dt
        # integrate piecewise between the command switches so the solver never straddles one
        edges = sorted({t0, t0 + dt, *(e for e in (t0 + (delay_s % dt),) if t0 < e < t0 + dt)})
        for lo, hi in zip(edges[:-1], edges[1:]):
            x = solve_ivp(f, (lo, hi), x, rtol=1e-11, atol=1e-13, first_step=1e-5, t_eval=[hi], args=()).y[:, -1]
        z = ad @ z + bd[:, 0] * u[k]
        assert_allclose(z[:n_plant], x, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("airframe", ["paper.toml", "paper_x.toml"])
@pytest.mark.parametrize("motor", [1, 2, 3, 4])
@pytest.mark.parametrize("tau_s, delay_s", [(0.03, 0.02), (0.05, 0.05), (0.08, 0.02), (0.08, 0.1)])
def test_lag_aware_design_is_stable_and_tolerates_its_own_lag(airframe, motor, tau_s, delay_s):
    af = dataclasses.replace(
        load_airframe(FAILSAFE_DATA / "airframes" / airframe), motor_time_constant_up_s=tau_s, motor_time_constant_down_s=tau_s
    )
    c = make_controller("reduced_attitude", af, motor, GAINS, 0.01, delay_s)
    d = c.design
    assert d.n_plant == 5 and d.buffer_len == math.ceil(delay_s / 0.01 - 1e-9)
    assert np.max(np.abs(np.linalg.eigvals(d.ad - d.bd @ d.k))) < 1.0
    assert d.slowest_rate_rad_s < -3.3
    lo, hi = D.tolerated_lag_range_s(d, 0.01)
    assert lo < tau_s < hi
    assert hi > 1.5 * tau_s  # a lag well beyond the configured one still holds
    m = D.loop_margins(d, 0.01)
    assert m["phase_margin_deg"] > 40.0 and m["gain_margin_down"] < 0.5


def test_the_old_lag_free_design_breaks_where_the_new_one_holds(paper_airframe):
    """The previous design (instant rotors) goes unstable past ~25 ms of true lag; the lag-aware one does not."""
    old = make_controller("reduced_attitude", paper_airframe, 2, GAINS, 0.01).design
    assert D.tolerated_lag_range_s(old, 0.01)[1] < 0.03
    lagged = dataclasses.replace(paper_airframe, motor_time_constant_up_s=0.05, motor_time_constant_down_s=0.05)
    new = make_controller("reduced_attitude", lagged, 2, GAINS, 0.01).design
    assert D.tolerated_lag_range_s(new, 0.01)[1] > 0.1


# ---- offline flights with motor lag ------------------------------------------------------------


@pytest.mark.parametrize("tau_s", [0.05, 0.08, 0.12])
def test_steady_spinning_hover_holds_with_motor_lag(tau_s):
    """30 s of spinning hover with the paper's case-B noise stays within 0.1 m (issue 8: up to 80 ms)."""
    r = fly("spinning_hover", tau_up_s=tau_s, command_delay_s=0.02)
    assert r["outcome"] == "landed"
    assert r["max_position_error_m"] <= 0.1
    assert r["saturated_steps"] <= 5  # no bang-bang limit cycle


@pytest.mark.parametrize(
    "tau_s, reaction_s, max_loss_m",
    [(0.02, 0.02, 0.3), (0.03, 0.03, 1.2), (0.05, 0.02, 1.4), (0.08, 0.02, 4.0)],
)
def test_failure_transient_with_motor_lag_lands(tau_s, reaction_s, max_loss_m):
    """The 5 m hover failure transient with lagging rotors and the autopilot flying three
    motors until the daemon engages.  The losses are what this 1.21 thrust-to-weight
    birotor measured (README, envelope); they guard against regressions."""
    r = fly("hover_transient", tau_up_s=tau_s, reaction_s=reaction_s)
    assert r["outcome"] == "landed"
    assert r["max_altitude_loss_m"] <= max_loss_m


# ---- the thrust law -----------------------------------------------------------------------------

finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)


_THRUST_TEST_CONTROLLERS: dict = {}


def _controller_for_thrust_test(airframe):
    if airframe.name not in _THRUST_TEST_CONTROLLERS:
        _THRUST_TEST_CONTROLLERS[airframe.name] = make_controller("reduced_attitude", airframe, 2, GAINS, 0.01, 0.02)
    return _THRUST_TEST_CONTROLLERS[airframe.name]


@settings(max_examples=300, deadline=None)
@given(
    q=st.tuples(*[st.floats(min_value=-1.0, max_value=1.0)] * 4).filter(lambda v: sum(c * c for c in v) > 0.1),
    omega=st.tuples(finite, finite, finite),
    err_ned_m=st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(-20, 20)),
    vel_ned_m_s=st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(-10, 10)),
    extra_down_m_s2=st.floats(min_value=0.01, max_value=100.0),
)
def test_thrust_never_rises_with_a_downward_demand(paper_x_airframe, q, omega, err_ned_m, vel_ned_m_s, extra_down_m_s2):
    """For any attitude, rates and errors, demanding more downward acceleration never raises the thrust."""
    n = math.sqrt(sum(c * c for c in q))
    quat = tuple(c / n for c in q)
    state = VehicleState((0.0, 0.0, -5.0), vel_ned_m_s, quat, omega)
    sp = (tuple(p + e for p, e in zip(state.pos_ned_m, err_ned_m)), (0.0, 0.0, 0.0))
    thrusts = []
    c = _controller_for_thrust_test(paper_x_airframe)  # the LQR design once: each example starts from reset()
    for acc_down in (0.0, extra_down_m_s2):
        c.reset()
        out = c.update(0.0, state, Setpoint(0.0, sp[0], sp[1], (0.0, 0.0, acc_down)))
        assert all(math.isfinite(w) and 0.0 <= w <= paper_x_airframe.motor_speed_max_rad_s for w in out.motor_speed_cmd_rad_s)
        thrusts.append(out.thrust_cmd_n)
    assert thrusts[1] <= thrusts[0] + 1e-9


def test_no_runaway_climb_above_the_plan(paper_airframe):
    """Level and above its setpoint, the commanded thrust falls as the vehicle is further above
    (the old law gave 0.02x the weight at 0.4 m above, 1.41x at 1 m and 8.4x at 4 m)."""
    weight = paper_airframe.mass_kg * paper_airframe.gravity_m_s2
    ratios = []
    for above_m in (0.4, 1.0, 2.0, 4.0):
        c = make_controller("reduced_attitude", paper_airframe, 2, GAINS, 0.01)
        state = VehicleState((0.0, 0.0, -5.0 - above_m), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 7.47))
        ratios.append(c.update(0.0, state, Setpoint(0.0, (0.0, 0.0, -5.0), (0, 0, 0), (0, 0, 0))).thrust_cmd_n / weight)
    assert all(b <= a for a, b in zip(ratios, ratios[1:]))
    assert ratios[-1] <= 0.31  # the floor: 30 % of the weight keeps the rotors spinning the vehicle up


# ---- landings from a moving start ---------------------------------------------------------------


@pytest.mark.parametrize(
    "vel_ned_m_s",
    [(3.0, 0.0, 0.0), (5.0, 0.0, 0.0), (8.0, 0.0, 0.0), (0.0, 0.0, 1.5), (0.0, 0.0, 3.0), (0.0, 0.0, -1.0), (0.0, 0.0, -3.0)],
    ids=["fwd3", "fwd5", "fwd8", "sink1.5", "sink3", "climb1", "climb3"],
)
def test_failure_in_motion_brakes_and_lands(vel_ned_m_s):
    """Motor 2 fails at 10 m while moving; the daemon's plan brakes first and lands (quad-X, 30/50 ms lag)."""
    r = fly("moving_failure", vel_ned_m_s=vel_ned_m_s)
    assert r["outcome"] == "landed"
    assert r["touchdown_speed_m_s"] <= 0.5
    assert r["touchdown_tilt_deg"] <= 30.0
    assert r["touchdown_position_error_m"] <= 0.5


# ---- the last round's figures with a 50 ms motor lag (issue 8 asks them reported) ---------------


def _paper_case(name, **changes):
    sc = load_scenario(SCEN / f"{name}.toml").with_overrides(controller="reduced_attitude", gyroscopics="physical")
    return run_offline(dataclasses.replace(sc, actuation=ActuationSpec(motor_time_constant_up_s=0.05), **changes))[0]


@pytest.mark.parametrize("name, bound_m", [("case_a", 0.001), ("case_c", 0.002)])
def test_paper_cases_with_50ms_lag(name, bound_m):
    r = _paper_case(name)
    assert r["outcome"] == "landed" and r["max_position_error_m"] <= bound_m  # 0.47 mm and 1.15 mm measured


@pytest.mark.parametrize("airframe", ["paper.toml", "paper_x.toml"])
@pytest.mark.parametrize("motor", [1, 2, 3, 4])
def test_every_failed_motor_with_50ms_lag(airframe, motor):
    r = _paper_case("case_a", failed_motor=motor, airframe=f"failsafe:airframes/{airframe}")
    assert r["outcome"] == "landed" and r["max_position_error_m"] <= 0.001
