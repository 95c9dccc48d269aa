"""failsafe.control.linalg (numpy only) cross-checked against SciPy's implementations of the same problems."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sl
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from failsafe.control import design as D
from failsafe.control import linalg as L
from failsafe.control.controllers import load_gains
from failsafe.model.airframe import load_airframe

from .conftest import FAILSAFE_DATA

GAINS = load_gains("reduced_attitude", FAILSAFE_DATA / "controllers" / "reduced_attitude.toml")


def _dare_residual(a, b, q, r, x) -> float:
    k = np.linalg.solve(r + b.T @ x @ b, b.T @ x @ a)
    return float(np.max(np.abs(a.T @ x @ a - a.T @ x @ b @ k + q - x)) / max(1.0, float(np.max(np.abs(x)))))


@pytest.mark.parametrize("airframe", ["paper.toml", "paper_x.toml"])
@pytest.mark.parametrize("motor", [1, 2, 3, 4])
@pytest.mark.parametrize(("tau_s", "delay_s"), [(0.0, 0.0), (0.04, 0.02), (0.04, 0.055), (0.1, 0.2)])
def test_every_shipped_design_matches_scipy(airframe, motor, tau_s, delay_s):
    """The design's own matrices: the actuated ZOH model (expm) and the LQR's Riccati solution (with the decay
    scaling and the delay buffer, whose A is singular), against SciPy's."""
    af = load_airframe(FAILSAFE_DATA / "airframes" / airframe)
    b = af.birotor(motor)
    eq = D.equilibrium(af, b, None)
    a_c, b_c = D.linear_model(af, b, eq)
    dt = 0.01
    big = np.zeros((a_c.shape[0] + 1,) * 2)
    big[:-1, :-1], big[:-1, -1] = a_c * dt, b_c[:, 0] * dt
    assert_allclose(L.expm(big), sl.expm(big), rtol=1e-12, atol=1e-14)
    ad, bd, _, _ = D.actuated_model(a_c, b_c, dt, tau_s, delay_s)
    n = ad.shape[0]
    q = np.diag([GAINS.q_axis, GAINS.q_axis, GAINS.q_rate, GAINS.q_rate] + [0.0] * (n - 4))
    r = np.array([[GAINS.r_torque]])
    s = np.exp(GAINS.decay_rate_rad_s * dt)
    x, x_ref = L.solve_discrete_are(ad * s, bd * s, q, r), sl.solve_discrete_are(ad * s, bd * s, q, r)
    assert_allclose(x, x_ref, rtol=1e-8, atol=1e-10 * np.max(np.abs(x_ref)))
    assert _dare_residual(ad * s, bd * s, q, r, x) <= 1e-10


finite = st.floats(min_value=-1.0, max_value=1.0)


@settings(max_examples=150, deadline=None)
@given(n=st.integers(1, 8), scale=st.sampled_from([1e-4, 1e-2, 0.5, 3.0, 40.0]), seed=st.integers(0, 2**32 - 1))
def test_expm_matches_scipy_over_all_pade_degrees_and_scalings(n, scale, seed):
    a = np.random.default_rng(seed).standard_normal((n, n)) * scale
    e, ref = L.expm(a), sl.expm(a)
    assert_allclose(e, ref, rtol=1e-9, atol=1e-12 * max(1.0, float(np.max(np.abs(ref)))))


@settings(max_examples=150, deadline=None)
@given(n=st.integers(1, 9), m=st.integers(1, 2), singular=st.booleans(), seed=st.integers(0, 2**32 - 1))
def test_dare_matches_scipy_and_solves_the_equation(n, m, singular, seed):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((n, n)) * rng.uniform(0.2, 1.5)
    if singular:
        a[-1, :] = 0.0  # a shift register's row, as a loop delay's buffer has
    b = rng.standard_normal((n, m))
    qh = rng.standard_normal((n, n))
    q = qh @ qh.T + 1e-3 * np.eye(n)
    r = np.eye(m) * rng.uniform(0.1, 10.0)
    x_ref = sl.solve_discrete_are(a, b, q, r)
    # a nearly uncontrollable draw (X ill-conditioned) has no accurate answer from either method: both are only
    # as good as its conditioning (over 3,000 draws with X up to 1e9, this one's residual was over 1e-10
    # relative in 8 against SciPy's 217, and worse than SciPy's in 2)
    assume(np.linalg.cond(x_ref) < 1e6)
    x = L.solve_discrete_are(a, b, q, r)
    assert _dare_residual(a, b, q, r, x) <= max(1e-10, 10.0 * _dare_residual(a, b, q, r, x_ref))
    assert_allclose(x, x_ref, rtol=1e-7, atol=1e-9 * max(1.0, float(np.max(np.abs(x_ref)))))
    k = np.linalg.solve(r + b.T @ x @ b, b.T @ x @ a)
    assert np.all(np.abs(np.linalg.eigvals(a - b @ k)) < 1.0)  # the stabilizing solution


@pytest.mark.parametrize("a", [np.zeros((3, 3)), np.diag([1.0, -2.0, 0.5]), np.array([[0.0, 1.0], [0.0, 0.0]])])
def test_expm_exact_cases(a):
    if not a.any():
        assert_allclose(L.expm(a), np.eye(3))
    elif np.count_nonzero(a - np.diag(np.diag(a))) == 0:
        assert_allclose(L.expm(a), np.diag(np.exp(np.diag(a))), rtol=1e-15)
    else:  # nilpotent: I + A
        assert_allclose(L.expm(a), np.eye(2) + a, rtol=0, atol=1e-16)
    assert_allclose(L.expm(a) @ L.expm(-a), np.eye(a.shape[0]), atol=1e-14)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: L.expm(np.ones((2, 3))), r"expm's matrix has shape \(2, 3\)"),
        (lambda: L.expm(np.array([[np.nan]])), "expm's matrix is not finite"),
        (lambda: L.solve_discrete_are(np.eye(2), np.ones((2, 1)), np.eye(3), np.eye(1)), "do not fit"),
        (lambda: L.solve_discrete_are(np.eye(2), np.ones((2, 1)), np.eye(2), np.array([[np.inf]])), "R is not finite"),
        (lambda: L.solve_discrete_are(2.0 * np.eye(2), np.zeros((2, 1)), np.eye(2), np.eye(1)), "did not converge|no finite"),
    ],
    ids=["expm-shape", "expm-nan", "dare-shapes", "dare-inf", "dare-unstabilizable"],
)
def test_rejected_inputs_are_named(call, match):
    with pytest.raises(L.LinalgError, match=match):
        call()
