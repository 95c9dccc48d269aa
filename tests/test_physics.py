import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from failsafe.model.rotation import euler_from_rotmat, quat_from_euler, quat_to_rotmat
from sitl.model.physics import Environment, Plant, State, derivative, step

from . import euler_model


def body_momentum_world(af, x, gyroscopics):
    """Total angular momentum (body plus rotors) in NED."""
    st = State.from_vector(x)
    r = np.array(quat_to_rotmat(st.quat_wxyz)).reshape(3, 3)
    body = np.array(af.inertia_diag_kg_m2) * st.omega_frd_rad_s
    w = st.motor_speed_rad_s
    if gyroscopics == "physical":
        hz = sum(m.spin_sign * af.rotor_inertia_kg_m2 * w[m.number - 1] for m in af.motors)
    else:
        hz = af.rotor_inertia_kg_m2 * float(np.sum(w))
    return r @ (body + np.array([0.0, 0.0, hz]))


@pytest.mark.parametrize("gyroscopics", ["physical", "paper"])
def test_angular_momentum_conserved(paper_airframe, gyroscopics):
    af = dataclasses.replace(
        paper_airframe, thrust_coeff_n_s2=0.0, drag_coeff_n_m_s2=0.0, body_friction_diag_n_m_s=(0.0, 0.0, 0.0), gravity_m_s2=0.0
    )
    cmd = [500.0, 300.0, 450.0, 100.0]
    s0 = State.at_rest(quat_wxyz=quat_from_euler(0.3, -0.2, 1.0), omega_frd_rad_s=(2.0, -1.5, 7.0), motor_speed_rad_s=cmd)
    pl = Plant(af, s0, gyroscopics=gyroscopics)
    L0 = body_momentum_world(af, pl.x, gyroscopics)
    pl.advance(cmd, 10_000)  # 10 s at 1 kHz
    L1 = body_momentum_world(af, pl.x, gyroscopics)
    assert np.linalg.norm(L1 - L0) / np.linalg.norm(L0) < 1e-6
    assert abs(np.linalg.norm(pl.x[6:10]) - 1.0) < 1e-12


def test_quaternion_stays_unit(paper_airframe):
    w = paper_airframe.hover_motor_speed_birotor_rad_s
    pl = Plant(paper_airframe, State.at_rest(pos_ned_m=(0, 0, -10), omega_frd_rad_s=(1.0, 2.0, 7.0)))
    norms = []
    for _ in range(200):
        pl.advance([w * 1.01, 0.0, w * 0.99, 0.0], 10)
        norms.append(np.linalg.norm(pl.x[6:10]))
    assert_allclose(norms, 1.0, atol=1e-12)


@pytest.mark.parametrize(
    "euler, deta, cmd",
    [
        ((0.1, -0.2, 0.7), (0.3, -0.5, 7.0), (560.0, 0.0, 590.0, 0.0)),
        ((-0.4, 0.3, -2.0), (-1.0, 2.0, 5.0), (400.0, 200.0, 300.0, 500.0)),
        ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (571.0, 571.0, 571.0, 571.0)),
    ],
)
@pytest.mark.parametrize("frame", ["paper_airframe", "paper_x_airframe"])
def test_derivative_matches_euler_formulation(request, frame, euler, deta, cmd):
    af = request.getfixturevalue(frame)
    # model (2) has no rotor gyroscopics, no body friction and no motor lag
    af = dataclasses.replace(
        af,
        rotor_inertia_kg_m2=0.0,
        body_friction_diag_n_m_s=(0.0, 0.0, 0.0),
        inertia_diag_kg_m2=(3.4e-3, 3.9e-3, 4.7e-3),
        motor_time_constant_up_s=0.0,
        motor_time_constant_down_s=0.0,
    )
    eta = np.array(euler)
    omega = euler_model.q_matrix(eta) @ np.array(deta)
    st = State(np.zeros(3), np.array([0.5, -0.3, 0.1]), np.array(quat_from_euler(*euler)), omega, np.zeros(4))
    d = derivative(st, cmd, af)
    # torques and thrust from the geometry, per (3)
    kt, kq = af.thrust_coeff_n_s2, af.drag_coeff_n_m_s2
    tau = np.zeros(3)
    thrust = 0.0
    for m in af.motors:
        t = kt * cmd[m.number - 1] ** 2
        x, y, _ = m.pos_frd_m
        tau += [-y * t, x * t, -m.spin_sign * kq * cmd[m.number - 1] ** 2]
        thrust += t
    inertia = np.diag(af.inertia_diag_kg_m2)
    eta_dd = euler_model.eta_ddot(eta, np.array(deta), tau, inertia)
    omega_dot = euler_model.q_matrix(eta) @ eta_dd + euler_model.q_dot(eta, np.array(deta)) @ np.array(deta)
    assert_allclose(d.omega_frd_rad_s, omega_dot, rtol=0, atol=1e-9)
    assert_allclose(d.vel_ned_m_s, euler_model.p_ddot(eta, thrust, af.mass_kg, af.gravity_m_s2), rtol=0, atol=1e-9)
    assert_allclose(d.pos_ned_m, st.vel_ned_m_s, atol=0)


def test_spinning_hover_equilibrium(paper_airframe):
    """Two rotors at hover speed, level, spinning at c u / (rho_u F_oz): nothing changes."""
    af = paper_airframe
    w = af.hover_motor_speed_birotor_rad_s
    r = af.drag_coeff_n_m_s2 * af.mass_kg * af.gravity_m_s2 / (af.thrust_coeff_n_s2 * af.body_friction_diag_n_m_s[2])
    assert math.isclose(r, 7.474, abs_tol=1e-3)
    st = State.at_rest(omega_frd_rad_s=(0, 0, r))
    d = derivative(st, [w, 0.0, w, 0.0], af)
    assert_allclose(d.vel_ned_m_s, 0.0, atol=1e-12)
    assert_allclose(d.omega_frd_rad_s, 0.0, atol=1e-12)


def test_gyroscopic_sign_conventions(paper_airframe):
    """Physical rotor momentum of motors 1, 3 (ccw) points up (-z_b); the paper prints +z_b."""
    af = paper_airframe
    w = 570.0
    st = State.at_rest(omega_frd_rad_s=(1.0, 0.0, 0.0))
    phys = derivative(st, [w, 0.0, w, 0.0], af, gyroscopics="physical")
    paper = derivative(st, [w, 0.0, w, 0.0], af, gyroscopics="paper")
    h = 2 * af.rotor_inertia_kg_m2 * w
    # g_a = omega x h e3 = (0, -omega_x h, 0); I dw = -g_a
    assert math.isclose(paper.omega_frd_rad_s[1] * af.inertia_diag_kg_m2[1], +1.0 * h, rel_tol=1e-9)
    assert math.isclose(phys.omega_frd_rad_s[1] * af.inertia_diag_kg_m2[1], -1.0 * h, rel_tol=1e-9)


def test_motor_saturation_and_lag(paper_airframe):
    af = paper_airframe
    st = State.at_rest(pos_ned_m=(0, 0, -10))
    s1 = step(st, [1000.0, -5.0, 100.0, 0.0], af, 1e-3)
    assert_allclose(s1.motor_speed_rad_s, [630.0, 0.0, 100.0, 0.0])
    lag = dataclasses.replace(af, motor_time_constant_up_s=0.02, motor_time_constant_down_s=0.02)
    pl = Plant(lag, st)
    pl.advance([600.0] * 4, 20)  # one time constant
    assert_allclose(pl.x[13:17], 600.0 * (1 - math.exp(-1.0)), rtol=1e-6)


def test_rejects_bad_command(paper_airframe):
    st = State.at_rest()
    with pytest.raises(ValueError, match=r"motor_cmd_rad_s = \[nan, 0.0, 0.0, 0.0\] is not finite"):
        step(st, [math.nan, 0, 0, 0], paper_airframe, 1e-3)
    with pytest.raises(ValueError, match=r"motor_cmd_rad_s has shape \(3,\)"):
        derivative(st, [1, 2, 3], paper_airframe)
    with pytest.raises(ValueError, match=r"dt_s = -0.001 is out of range"):
        step(st, [0, 0, 0, 0], paper_airframe, -1e-3)
    with pytest.raises(ValueError, match=r"gyroscopics = 'sideways' is not allowed"):
        derivative(st, [0, 0, 0, 0], paper_airframe, gyroscopics="sideways")


def test_rests_on_ground_and_stops_spinning(paper_airframe):
    af = paper_airframe
    env = Environment(ground=True, ground_down_m=0.0)
    st = State.at_rest(pos_ned_m=(0, 0, -af.landing_gear_height_m - 0.05), omega_frd_rad_s=(0, 0, 7.0))
    pl = Plant(af, st, env=env)
    pl.advance([0.0] * 4, 3000)
    s = pl.state
    assert_allclose(s.vel_ned_m_s, 0.0, atol=1e-3)
    assert abs(s.omega_frd_rad_s[2]) < 0.05
    # resting on the gear: CoM gear height above the ground, a few mm of spring deflection
    assert -af.landing_gear_height_m < s.pos_ned_m[2] < -af.landing_gear_height_m + 0.01
    roll, pitch, _ = euler_from_rotmat(quat_to_rotmat(s.quat_wxyz))
    assert abs(roll) < 1e-3 and abs(pitch) < 1e-3


def test_no_tunnelling(paper_airframe):
    af = paper_airframe
    env = Environment(ground=True, ground_down_m=0.0, max_penetration_m=0.05)
    st = State(np.array([0, 0, -1.0]), np.array([0, 0, 30.0]), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(4))
    pl = Plant(af, st, env=env)
    deepest = -1.0
    for _ in range(500):
        pl.advance([0.0] * 4, 1)
        deepest = max(deepest, pl.x[2] + af.landing_gear_height_m)
    assert deepest <= 0.05 + 1e-9
    assert pl.x[2] < 0.0


def test_wind_drag(paper_airframe):
    env = Environment(wind_ned_m_s=(3.0, 0.0, 0.0), linear_drag_n_s_m=0.2)
    d = derivative(State.at_rest(), [0.0] * 4, paper_airframe, env=env)
    assert math.isclose(d.vel_ned_m_s[0], 0.2 * 3.0 / paper_airframe.mass_kg)
