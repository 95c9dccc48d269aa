"""The reduced-attitude controller under physical gyroscopics (acceptance of the new default)."""

import dataclasses
import itertools
import math

import numpy as np
import pytest

from failsafe.control import design as D
from failsafe.control.controllers import DEFAULT_CONTROLLER, NonFiniteInput, VehicleState, load_gains, make_controller
from failsafe.control.planner import Setpoint
from failsafe.model.airframe import load_airframe
from sitl.harness.offline import run_offline
from sitl.harness.scenario import StartSpec, load_scenario
from sitl.model.mismatch import Mismatch

from .conftest import FAILSAFE_DATA, SITL_DATA

SCEN = SITL_DATA / "scenarios"
GAINS_PATH = FAILSAFE_DATA / "controllers" / "reduced_attitude.toml"
GAINS = load_gains("reduced_attitude", GAINS_PATH)


def scenario(name, **changes):
    sc = load_scenario(SCEN / f"{name}.toml").with_overrides(controller="reduced_attitude", gyroscopics="physical")
    return dataclasses.replace(sc, **changes)


def fly(name, **changes):
    return run_offline(scenario(name, **changes))


def recovery_s(record, threshold_deg=5.0):
    """Time after which the thrust-axis error stays below the threshold."""
    a = record.arrays()
    above = np.nonzero(np.degrees(a["attitude_error_rad"]) > threshold_deg)[0]
    return 0.0 if len(above) == 0 else float(a["t_s"][above[-1] + 1])


def test_is_the_default():
    assert DEFAULT_CONTROLLER == "reduced_attitude"


def test_case_a():
    r, _ = fly("case_a")
    assert r["outcome"] == "landed"
    assert r["max_position_error_m"] <= 0.002
    assert r["saturated_steps"] == 0


@pytest.mark.parametrize("seed", range(5))
def test_case_b_noise_each_seed(seed):
    r, _ = fly("case_b", seed=seed)
    assert r["outcome"] == "landed"
    assert r["max_position_error_m"] <= 0.06


def test_case_c():
    r, _ = fly("case_c")
    assert r["outcome"] == "landed"
    assert r["max_position_error_m"] <= 0.005


def test_large_initial_disturbance():
    start = StartSpec(pos_ned_m=(1.0, 1.0, -1.0), euler_deg=(30.0, 30.0, 0.0), omega_frd_rad_s=(2.0, 2.0, 3.0))
    r, rec = fly("case_a", start=start)
    assert r["outcome"] == "landed"
    assert recovery_s(rec) <= 1.0
    assert r["max_position_error_m"] <= 0.4


@pytest.mark.parametrize("mass_scale", [0.9, 1.1])
def test_mass_mismatch(mass_scale):
    r, _ = fly("case_a", mismatch=Mismatch(mass_scale=mass_scale))
    assert r["outcome"] == "landed"
    assert r["max_position_error_m"] <= 0.05


@pytest.mark.parametrize("corner", list(itertools.product((0.8, 1.2), repeat=3)))
def test_inertia_mismatch_every_corner(corner):
    r, _ = fly("case_a", mismatch=Mismatch(inertia_scale=corner))
    assert r["outcome"] == "landed"
    assert r["max_position_error_m"] <= 0.005


@pytest.mark.parametrize("airframe", ["paper.toml", "paper_x.toml"])
@pytest.mark.parametrize("motor", [1, 2, 3, 4])
def test_every_failed_motor_both_frames(airframe, motor):
    r, _ = fly("case_a", failed_motor=motor, airframe=f"failsafe:airframes/{airframe}")
    assert r["outcome"] == "landed"
    assert r["max_position_error_m"] <= 0.002


def transient(delay_s, motor_tau_s=None):
    mm = Mismatch() if motor_tau_s is None else Mismatch(motor_time_constant_up_s=motor_tau_s)
    return fly("hover_transient", start=StartSpec(pos_ned_m=(0.0, 0.0, -5.0), reaction_delay_s=delay_s), mismatch=mm)[0]


def test_failure_transient_20ms():
    r = transient(0.02)
    assert r["outcome"] == "landed"
    assert r["max_position_error_m"] <= 0.5
    assert r["max_altitude_loss_m"] <= 0.1


def test_failure_transient_50ms_recovers():
    r = transient(0.05)
    assert r["outcome"] == "landed"
    assert r["max_altitude_loss_m"] <= 2.0


def test_paper_pid_still_reproduces_case_a_under_paper_gyroscopics():
    r = run_offline(load_scenario(SCEN / "case_a.toml").with_overrides(controller="paper_pid", gyroscopics="paper"))[0]
    assert r["outcome"] == "landed" and r["max_position_error_m"] <= 0.020


@pytest.mark.parametrize("airframe", ["paper.toml", "paper_x.toml"])
@pytest.mark.parametrize("motor", [1, 2, 3, 4])
def test_design_eigenvalues_stable(airframe, motor):
    af = load_airframe(FAILSAFE_DATA / "airframes" / airframe)
    c = make_controller("reduced_attitude", af, motor, GAINS, 0.01)
    d = c.design
    assert np.max(np.abs(np.linalg.eigvals(d.ad - d.bd @ d.k))) < 1.0
    # the bar from our earlier trial: one pole near -3.3 1/s however hard it was weighted
    assert d.slowest_rate_rad_s < -3.3
    # and with the position loop, over the thrust range a manoeuvre reaches and +-10 % mass
    kp, kd, ki = GAINS.kp_pos_1_s2[0], GAINS.kd_pos_1_s[0], GAINS.ki_pos_1_s3[0]
    for frac, scale in [(0.8, 1.0), (1.0, 1.0), (1.2, 1.0), (0.9, 1 / 0.9), (1.1, 1 / 1.1)]:
        eq = D.equilibrium(af, c.birotor, frac * af.mass_kg * af.gravity_m_s2)
        a = D.full_loop_matrix(af, c.birotor, eq, d.k, kp, kd, ki, scale, d.motor_tau_s)
        assert np.max(np.linalg.eigvals(a).real) < 0.0


def test_design_model_matches_physics_linearisation(paper_airframe):
    """The design's A matrix equals a numerical linearisation of the physics (body rates part)."""
    from sitl.model.physics import State, derivative

    af = paper_airframe
    b = af.birotor(2)
    eq = D.equilibrium(af, b)
    a, bm = D.linear_model(af, b, eq)
    w = eq.motor_speed_rad_s
    eps = 1e-6
    for j, field in ((2, 0), (3, 1)):  # perturb p, q
        omega = [0.0, 0.0, eq.spin_rate_rad_s]
        omega[field] = eps
        d = derivative(State.at_rest(omega_frd_rad_s=omega), [w, 0.0, w, 0.0], af)
        np.testing.assert_allclose(d.omega_frd_rad_s[:2] / eps, [a[2, j], a[3, j]], rtol=1e-6, atol=1e-6)


def test_non_finite_input_raises(paper_airframe):
    c = make_controller("reduced_attitude", paper_airframe, 2, GAINS, 0.01)
    st = VehicleState((0.0, 0.0, -5.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, math.nan, 7.0))
    with pytest.raises(NonFiniteInput, match=r"state.omega_frd_rad_s"):
        c.update(0.0, st, Setpoint(0.0, (0.0, 0.0, -5.0), (0, 0, 0), (0, 0, 0)))


def test_saturation_keeps_torque_and_freezes_integrators(paper_airframe):
    """A huge position error saturates the rotors: the torque keeps priority and no integrator winds up."""
    c = make_controller("reduced_attitude", paper_airframe, 2, GAINS, 0.01)
    st = VehicleState((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 7.47))
    sp = Setpoint(0.0, (0.0, 0.0, -50.0), (0, 0, 0), (0, 0, 0))
    out = c.update(0.0, st, sp)
    assert out.saturated
    frozen = list(c.pos.integral_m_s)
    limit = GAINS.integral_limit_m_s2 / GAINS.ki_pos_1_s3[2]
    assert abs(frozen[2]) <= limit + 1e-12
    for _ in range(200):
        out = c.update(0.0, st, sp)
        assert out.saturated
        assert max(out.motor_speed_cmd_rad_s) <= paper_airframe.motor_speed_max_rad_s
    assert c.pos.integral_m_s == frozen
