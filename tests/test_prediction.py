"""Dead reckoning over a lost sample (failsafe.core.telemetry.predict_sample), checked against
the exact solution of constant velocity and constant body rates."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.spatial.transform import Rotation

from failsafe.control.controllers.base import VehicleState
from failsafe.core.telemetry import Sample, predict_sample


def sample(q_wxyz=(1.0, 0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0), t=10.0):
    return Sample(t, int(t * 1e6), VehicleState((1.0, -2.0, -5.0), (0.5, 0.25, 1.0), q_wxyz, omega))


@pytest.mark.parametrize("dt_s", [0.0, 0.01, 0.03, 0.05])
@pytest.mark.parametrize("omega", [(0.0, 0.0, 8.8), (1.5, -2.0, 8.8), (100.0, -30.0, 8.0)])
def test_prediction_matches_constant_rates_and_velocity(dt_s, omega):
    q0 = Rotation.from_euler("xyz", [0.2, -0.1, 1.0])
    x, y, z, w = q0.as_quat()
    p = predict_sample(sample((w, x, y, z), omega), dt_s)
    assert p.time_s == pytest.approx(10.0 + dt_s) and p.time_usec == round((10.0 + dt_s) * 1e6)
    assert_allclose(p.state.pos_ned_m, np.array([1.0, -2.0, -5.0]) + dt_s * np.array([0.5, 0.25, 1.0]), atol=1e-12)
    assert p.state.vel_ned_m_s == (0.5, 0.25, 1.0) and p.state.omega_frd_rad_s == omega
    # body rates: R(t) = R0 exp([omega] t), scipy's rotation vector in the body frame
    exact = (q0 * Rotation.from_rotvec(np.array(omega) * dt_s)).as_quat()
    got = np.array(p.state.quat_wxyz)[[1, 2, 3, 0]]
    assert min(np.abs(exact - got).max(), np.abs(exact + got).max()) < 1e-12
    assert math.isclose(float(np.linalg.norm(got)), 1.0, abs_tol=1e-12)


@pytest.mark.parametrize("dt_s", [-0.01, math.nan, math.inf])
def test_prediction_refuses_a_negative_or_non_finite_step(dt_s):
    with pytest.raises(ValueError, match=r"dt_s = .* is out of range \(allowed: finite and >= 0 s\)"):
        predict_sample(sample(), dt_s)
