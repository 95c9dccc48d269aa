"""sitl.analysis.ocp and sitl.analysis.bound: the optimal-control bound on the failure transient.

The problem's model is cross-checked against the project's physics kernel, its rotor-rate
bounds against the command set, and its optimum against a re-simulation in the physics."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

pytest.importorskip("casadi", reason="the [analysis] extra (casadi) is not installed")

from failsafe.model.airframe import load_airframe  # noqa: E402
from failsafe.model.resources import data_file  # noqa: E402
from sitl.analysis import ocp  # noqa: E402
from sitl.analysis.bound import bound, hover_scenario, resimulate, with_reaction  # noqa: E402
from sitl.model.physics import N_STATE, X_MOTOR, X_QUAT, Environment, Plant, State, derivative  # noqa: E402

PAPER = load_airframe(data_file("failsafe", "airframes", "paper.toml"))
LAGGED = dataclasses.replace(PAPER, motor_time_constant_up_s=0.03, motor_time_constant_down_s=0.05)


def _hover_x0(af=LAGGED) -> tuple[float, ...]:
    x = np.zeros(N_STATE)
    x[2] = -5.0
    x[X_QUAT] = 1.0
    x[X_MOTOR : X_MOTOR + 4] = af.hover_motor_speed_quad_rad_s
    x[X_MOTOR + 1] = 0.0  # motor 2 lost
    return tuple(x)


def _problem(**kw) -> ocp.Problem:
    base = dict(airframe=LAGGED, failed_motor=2, strategy="birotor", x0=_hover_x0(), down0_m=-5.0)
    base.update(kw)
    return ocp.Problem(**base)


@pytest.mark.parametrize("gyroscopics", ["physical", "paper"])
@pytest.mark.parametrize("seed", range(4))
def test_the_problem_s_model_is_the_physics_kernel(gyroscopics, seed):
    """CasADi's model (1) against the numba kernel, on drawn states and rotor rates in the command set:
    a rate r is the command c = w + tau r, tau by direction."""
    ca = pytest.importorskip("casadi")
    rng = np.random.default_rng(seed)
    env = Environment(wind_ned_m_s=(3.0, -1.0, 0.5), linear_drag_n_s_m=0.2)
    pr = _problem(gyroscopics=gyroscopics, wind_ned_m_s=env.wind_ned_m_s, linear_drag_n_s_m=env.linear_drag_n_s_m)
    f = ocp._dynamics(ca, pr)
    q = rng.normal(size=4)
    w = rng.uniform(50.0, 600.0, 4)
    st = State(rng.normal(size=3), rng.normal(size=3) * 3, q / np.linalg.norm(q), rng.normal(size=3) * 8, w)
    lo = -w / LAGGED.motor_time_constant_down_s
    hi = (LAGGED.motor_speed_max_rad_s - w) / LAGGED.motor_time_constant_up_s
    rate = rng.uniform(lo, hi)
    cmd = w + np.where(rate > 0, LAGGED.motor_time_constant_up_s, LAGGED.motor_time_constant_down_s) * rate
    want = derivative(st, cmd, LAGGED, gyroscopics=gyroscopics, env=env).to_vector()
    got = np.asarray(f(st.to_vector(), rate)).ravel()
    assert_allclose(got, want, rtol=1e-10, atol=1e-9)


@pytest.mark.parametrize("w", [0.0, 100.0, 404.0, 630.0])
def test_the_rate_bounds_are_the_commands_0_and_wmax(w):
    st = State.at_rest(motor_speed_rad_s=(w,) * 4)
    wmax = LAGGED.motor_speed_max_rad_s
    d_lo = derivative(st, [0.0] * 4, LAGGED).motor_speed_rad_s
    d_hi = derivative(st, [wmax] * 4, LAGGED).motor_speed_rad_s
    assert_allclose(d_lo, -w / LAGGED.motor_time_constant_down_s)
    assert_allclose(d_hi, (wmax - w) / LAGGED.motor_time_constant_up_s)


def test_the_commands_pass_the_plant_s_rotors_through_the_optimum_s_nodes():
    """commands_for inverts the plant's RK4 rotor step: a feasible ramp of the free rotors is met
    at every node, and the fixed rotors coast on a zero command."""
    pr = _problem(horizon_s=0.1, fine_window_s=0.05)
    t = pr.node_times_s
    x = np.tile(np.asarray(pr.x0), (len(t), 1))
    x[:, X_MOTOR] = 404.0 + 1500.0 * t  # motor 1 up, motor 3 down (both within their rate bounds)
    x[:, X_MOTOR + 2] = 404.0 - 2000.0 * t
    sol = ocp.Solution(t, x, np.zeros((len(t) - 1, 4)), 0.0, "test", True, 0, 0)
    cmds = ocp.commands_for(pr, sol, 0.001)
    plant = Plant(pr.airframe, State.from_vector(np.asarray(pr.x0)), dt_s=0.001)
    ws = []
    for c in cmds:
        plant.advance(c, 1)
        ws.append(plant.x[X_MOTOR : X_MOTOR + 4].copy())
    ws = np.array(ws)
    idx = np.round(t[1:] / 0.001).astype(int) - 1
    assert_allclose(ws[idx, 0], x[1:, X_MOTOR], atol=1e-9)
    assert_allclose(ws[idx, 2], x[1:, X_MOTOR + 2], atol=1e-9)
    assert np.all(cmds[:, [1, 3]] == 0.0)  # the failed rotor and the opposite one (birotor) are cut
    assert_allclose(ws[-1, 3], pr.x0[X_MOTOR + 3] * ocp.rk4_factor(0.001, 0.05) ** len(cmds), rtol=1e-12)


def test_the_nodes_are_fine_in_the_capture_then_at_the_control_period():
    t = _problem(horizon_s=1.0, fine_interval_s=0.002, fine_window_s=0.4, interval_s=0.01).node_times_s
    assert_allclose(np.diff(t)[:200], 0.002)
    assert_allclose(np.diff(t)[200:], 0.01)
    assert t[-1] == pytest.approx(1.0)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"strategy": "quad"}, r"strategy = 'quad' is not known \(allowed: birotor, three_rotor\)"),
        ({"airframe": PAPER}, r"motor_time_constant_up_s = 0.0, motor_time_constant_down_s = 0.0: allowed > 0 s"),
        ({"x0": (0.0,) * 3}, r"x0 has 3 entries \(allowed: 17\)"),
        ({"horizon_s": 20.0}, r"horizon_s = 20.0: allowed 0.1-10 s"),
        ({"interval_s": 0.1}, r"interval_s = 0.1: allowed 0.001-0.05 s"),
        ({"fine_interval_s": 0.02}, r"fine_interval_s = 0.02: allowed 0.001 s to interval_s = 0.01 s"),
        ({"fine_window_s": 3.0}, r"fine_window_s = 3.0: allowed 0 to horizon_s = 2.0 s"),
        ({"gyroscopics": "none"}, r"gyroscopics = 'none': allowed physical, paper"),
    ],
)
def test_a_bad_problem_is_refused_by_name(kw, match):
    with pytest.raises(ValueError, match=match):
        _problem(**kw)


@pytest.mark.parametrize(
    "args, match",
    [
        ((0.0, 0.03), r"tau_s = 0.0: allowed \(0, 0.5\] s"),
        ((0.03, 0.9), r"reaction_s = 0.9: allowed 0-0.5 s"),
        ((0.03, 0.03, 0.7), r"tau_down_s = 0.7: allowed \(0, 0.5\] s"),
    ],
)
def test_the_hover_shortcut_refuses_out_of_range_values(args, match):
    with pytest.raises(ValueError, match=match):
        hover_scenario(*args)


@pytest.mark.slow
def test_the_bound_does_not_move_with_the_horizon():
    """The terminal condition makes the answer the transient's, not the horizon's: 1.5 s and 2.5 s
    agree within 5 mm (on the 10 ms grid, to keep the test short)."""
    sc = with_reaction(hover_scenario(0.03, 0.03), "hold")
    losses = [
        bound(sc, starts=1, horizon_s=h, fine_interval_s=0.01, progress=lambda *a: None)["bound_altitude_loss_m"]
        for h in (1.5, 2.5)
    ]
    assert abs(losses[0] - losses[1]) < 0.005, losses


@pytest.mark.slow
def test_a_transient_that_cannot_recover_within_the_horizon_is_said_to_be_so():
    """50 ms lag and reaction: within 0.6 s no command sequence stops the fall, and the report says
    so instead of calling the deepest point so far a bound."""
    sc = with_reaction(hover_scenario(0.05, 0.05), "hold")
    r = bound(sc, starts=1, horizon_s=0.6, fine_interval_s=0.01, progress=lambda *a: None)
    assert not r["recoverable"] and max(r["terminal_slack"]) > 1e-3


@pytest.mark.slow
def test_a_horizon_too_short_is_doubled_until_the_transient_recovers():
    """The same 50/50 transient with a 0.6 s horizon and room to retry: solved again at 1.2 s and at
    2.4 s, and recoverable there (a heavy plant's sink takes longer than the default 2 s to stop)."""
    sc = with_reaction(hover_scenario(0.05, 0.05), "hold")
    lines = []
    r = bound(sc, starts=1, horizon_s=0.6, max_horizon_s=2.4, fine_interval_s=0.01, progress=lines.append)
    assert r["recoverable"] and r["horizon_s"] == pytest.approx(2.4), r["terminal_slack"]
    assert "  not recoverable yet: again with a 1.2 s horizon" in lines
    assert "  not recoverable yet: again with a 2.4 s horizon" in lines


def test_a_maximum_horizon_below_the_horizon_is_refused():
    with pytest.raises(ValueError, match=r"max_horizon_s = 1.0: allowed >= horizon_s = 2.0 s"):
        bound(hover_scenario(0.03, 0.03), horizon_s=2.0, max_horizon_s=1.0)


def test_resimulate_flies_from_the_engagement_state():
    pr = _problem(horizon_s=0.1, fine_window_s=0.0)
    t = pr.node_times_s
    x = np.tile(np.asarray(pr.x0), (len(t), 1))
    sol = ocp.Solution(t, x, np.zeros((len(t) - 1, 4)), 0.0, "test", True, 0, 0)
    rt, rx = resimulate(pr, sol, hover_scenario(0.03, 0.03))
    assert rt[0] == pytest.approx(0.001) and rt[-1] == pytest.approx(0.1)
    assert rx[-1, 2] > pr.x0[2]  # two rotors at the quad's hover speed: it sinks
    assert math.isfinite(rx[-1, 2])
