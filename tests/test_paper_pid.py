import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from failsafe.control.controllers import NonFiniteInput, VehicleState, load_gains, make_controller
from failsafe.control.controllers.base import arm_frame, birotor_motor_speeds
from failsafe.control.controllers.paper_pid import euler_rates, pitch_torque
from failsafe.control.planner import Setpoint
from failsafe.model.airframe import arm_inertia
from failsafe.model.rotation import euler_from_rotmat, quat_from_euler
from sitl.model.physics import State, derivative

from . import euler_model
from .conftest import FAILSAFE_DATA

GAINS = load_gains("paper_pid", FAILSAFE_DATA / "controllers" / "paper_pid.toml")

STATES = [
    ((0.1, -0.2, 0.7), (0.4, -1.1, 7.3)),
    ((-0.3, 0.25, -2.5), (-2.0, 1.5, 4.0)),
    ((0.0, 0.0, 0.0), (0.0, 0.0, 7.47)),
]


@pytest.mark.parametrize("euler, omega", STATES)
@pytest.mark.parametrize("theta_acc_cmd", [-3.0, 0.0, 12.0])
def test_inversion_matches_generic_solve_of_2b(euler, omega, theta_acc_cmd):
    """The closed form equals a linear solve of (2b) for (tau_y, phi'', psi'')."""
    inertia = np.diag([3.4e-3, 3.9e-3, 4.7e-3])
    j = tuple(inertia.flatten())
    jinv = tuple(np.linalg.inv(inertia).flatten())
    eta = np.array(euler)
    phi, theta, _ = euler
    deta = np.array(euler_rates(phi, theta, omega))
    tau_psi = 0.5232
    tau_y = pitch_torque(j, jinv, phi, theta, *deta, omega, tau_psi, theta_acc_cmd)
    # (2b) solved for eta'' with tau = (0, tau_y, tau_psi)
    dd = euler_model.eta_ddot(eta, deta, [0.0, tau_y, tau_psi], inertia)
    assert math.isclose(dd[1], theta_acc_cmd, abs_tol=1e-9)
    # the paper's (6): tau_y = (Iy c_phi + Iy s_phi^2 / c_phi) * virtual input + alpha_1
    slope = pitch_torque(j, jinv, phi, theta, *deta, omega, tau_psi, theta_acc_cmd + 1.0) - tau_y
    assert math.isclose(slope, inertia[1, 1] * (math.cos(phi) + math.sin(phi) ** 2 / math.cos(phi)), rel_tol=1e-9)


@pytest.mark.parametrize("frame", ["paper_airframe", "paper_x_airframe"])
@pytest.mark.parametrize("failed", [1, 2, 3, 4])
@pytest.mark.parametrize("euler, omega", STATES[:2])
def test_inversion_matches_plant_pitch_acceleration(request, frame, failed, euler, omega):
    """Controller torque -> rotor speeds -> the physics' (gyro-free) angular acceleration
    gives exactly the commanded arm-frame pitch acceleration."""
    af = request.getfixturevalue(frame)
    af = dataclasses.replace(
        af, rotor_inertia_kg_m2=0.0, body_friction_diag_n_m_s=(0.0, 0.0, 0.0), inertia_diag_kg_m2=(3.4e-3, 3.9e-3, 4.7e-3)
    )
    b = af.birotor(failed)
    j, jinv = arm_inertia(af, b)
    q = quat_from_euler(*euler)
    ra, wa = arm_frame(q, omega, b.arm_angle_rad)
    phi, theta, _ = euler_from_rotmat(ra)
    dphi, dtheta, dpsi = euler_rates(phi, theta, wa)
    thrust = 11.0
    tau_psi = -b.spin_sign * af.drag_coeff_n_m_s2 / af.thrust_coeff_n_s2 * thrust
    cmd = 2.5
    tau_y = pitch_torque(j, jinv, phi, theta, dphi, dtheta, dpsi, wa, tau_psi, cmd)
    speeds, sat = birotor_motor_speeds(af, b, thrust, tau_y)
    assert not sat
    assert speeds[b.off_motors[0] - 1] == speeds[b.off_motors[1] - 1] == 0.0
    # the rotors already turn at the commanded speeds (so a lagging airframe gives the same thrust)
    d = derivative(State.at_rest(quat_wxyz=q, omega_frd_rad_s=omega, motor_speed_rad_s=speeds), speeds, af)
    # arm-frame angular acceleration -> Euler pitch acceleration of the arm frame
    cb, sb = math.cos(b.arm_angle_rad), math.sin(b.arm_angle_rad)
    dw = d.omega_frd_rad_s
    dwa = np.array([cb * dw[0] + sb * dw[1], -sb * dw[0] + cb * dw[1], dw[2]])
    eta = np.array([phi, theta, 0.0])
    deta = np.array([dphi, dtheta, dpsi])
    eta_dd = np.linalg.solve(euler_model.q_matrix(eta), dwa - euler_model.q_dot(eta, deta) @ deta)
    assert math.isclose(eta_dd[1], cmd, abs_tol=1e-9)


def hover_state(af, failed, yaw_rate=7.47, pos=(0.0, 0.0, -5.0)):
    return VehicleState(pos, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, yaw_rate))


@pytest.mark.parametrize("frame", ["paper_airframe", "paper_x_airframe"])
@pytest.mark.parametrize("failed", [1, 2, 3, 4])
def test_hover_command_every_failed_motor(request, frame, failed):
    af = request.getfixturevalue(frame)
    c = make_controller("paper_pid", af, failed, GAINS, 0.01)
    out = c.update(0.0, hover_state(af, failed), Setpoint(0.0, (0.0, 0.0, -5.0), (0, 0, 0), (0, 0, 0)))
    b = af.birotor(failed)
    w = af.hover_motor_speed_birotor_rad_s
    assert out.motor_speed_cmd_rad_s[failed - 1] == 0.0
    assert out.motor_speed_cmd_rad_s[af.opposite(failed) - 1] == 0.0
    assert_allclose(out.motor_speed_cmd_rad_s[b.plus_motor - 1], w, rtol=1e-9)
    assert_allclose(out.motor_speed_cmd_rad_s[b.minus_motor - 1], w, rtol=1e-9)
    assert math.isclose(out.thrust_cmd_n, af.mass_kg * af.gravity_m_s2)


@pytest.mark.parametrize(
    "field, value",
    [
        ("pos_ned_m", (math.nan, 0.0, -5.0)),
        ("vel_ned_m_s", (0.0, math.inf, 0.0)),
        ("quat_wxyz", (math.nan, 0, 0, 0)),
        ("omega_frd_rad_s", (0, 0, -math.inf)),
    ],
)
def test_non_finite_state_raises(paper_airframe, field, value):
    c = make_controller("paper_pid", paper_airframe, 2, GAINS, 0.01)
    st = dataclasses.replace(hover_state(paper_airframe, 2), **{field: value})
    sp = Setpoint(0.0, (0.0, 0.0, -5.0), (0, 0, 0), (0, 0, 0))
    with pytest.raises(NonFiniteInput, match=rf"controller input state.{field} = .* is not finite"):
        c.update(0.0, st, sp)
    # the controller's memory was not touched: a good sample still hovers exactly
    out = c.update(0.0, hover_state(paper_airframe, 2), sp)
    assert_allclose(out.motor_speed_cmd_rad_s[0], paper_airframe.hover_motor_speed_birotor_rad_s, rtol=1e-9)


def test_non_finite_setpoint_and_time_raise(paper_airframe):
    c = make_controller("paper_pid", paper_airframe, 2, GAINS, 0.01)
    st = hover_state(paper_airframe, 2)
    with pytest.raises(NonFiniteInput, match=r"setpoint.acc_ned_m_s2"):
        c.update(0.0, st, Setpoint(0.0, (0.0, 0.0, -5.0), (0, 0, 0), (0, math.nan, 0)))
    with pytest.raises(NonFiniteInput, match=r"t_s = nan"):
        c.update(math.nan, st, Setpoint(0.0, (0.0, 0.0, -5.0), (0, 0, 0), (0, 0, 0)))
    with pytest.raises(NonFiniteInput, match=r"quat_wxyz \(norm\)"):
        c.update(
            0.0, dataclasses.replace(st, quat_wxyz=(0.0, 0.0, 0.0, 0.0)), Setpoint(0.0, (0.0, 0.0, -5.0), (0, 0, 0), (0, 0, 0))
        )


def test_saturation_flag_and_clip(paper_airframe):
    b = paper_airframe.birotor(2)
    speeds, sat = birotor_motor_speeds(paper_airframe, b, 40.0, 0.0)
    assert sat and speeds[b.plus_motor - 1] == paper_airframe.motor_speed_max_rad_s
    speeds, sat = birotor_motor_speeds(paper_airframe, b, 10.0, 5.0)
    assert sat and speeds[b.minus_motor - 1] == 0.0


def test_unknown_controller_and_bad_period(paper_airframe):
    with pytest.raises(ValueError, match=r"controller = 'lqr' is not known \(allowed: paper_pid"):
        make_controller("lqr", paper_airframe, 2, GAINS, 0.01)
    with pytest.raises(ValueError, match=r"control period dt_s = 0.0 is out of range"):
        make_controller("paper_pid", paper_airframe, 2, GAINS, 0.0)
