import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from failsafe.control.planner import (
    PEAK_ACCELERATION_FACTOR,
    PEAK_VELOCITY_FACTOR,
    Arc,
    Hold,
    Line,
    Plan,
    PlanError,
    Septic,
    brake_to_rest,
    plan_to_site,
    septic,
)


def jerk(seg, t, h=1e-4):
    return (np.array(seg.sample(t + h)[2]) - np.array(seg.sample(t - h)[2])) / (2 * h)


def test_septic_boundary_conditions_exact():
    assert septic(0.0) == (0.0, 0.0, 0.0)
    assert septic(1.0) == (1.0, 0.0, 0.0)
    # the polynomial itself, evaluated at the ends (not the clamp)
    s, ds, dds = septic(1.0 - 1e-12)
    assert abs(s - 1.0) < 1e-9 and abs(ds) < 1e-9 and abs(dds) < 1e-9


def test_line_boundary_conditions():
    seg = Line((1.0, 1.0, -1.0), (0.0, 0.0, 0.0), 20.0)
    p0, v0, a0 = seg.sample(0.0)
    p1, v1, a1 = seg.sample(20.0)
    assert p0 == (1.0, 1.0, -1.0) and p1 == (0.0, 0.0, 0.0)
    assert v0 == v1 == a0 == a1 == (0.0, 0.0, 0.0)
    # jerk vanishes at both ends (it grows linearly from them)
    assert_allclose(jerk(seg, 1e-6, h=1e-6), 0.0, atol=1e-8)
    assert_allclose(jerk(seg, 20.0 - 1e-6, h=1e-6), 0.0, atol=1e-8)


@pytest.mark.parametrize("length, duration", [(math.sqrt(3), 20.0), (5.0, 4.0), (0.2, 1.0)])
def test_peaks_match_closed_form(length, duration):
    seg = Line((0, 0, 0), (length, 0, 0), duration)
    t = np.linspace(0, duration, 40_001)
    v = np.array([seg.sample(x)[1][0] for x in t])
    a = np.array([seg.sample(x)[2][0] for x in t])
    assert_allclose(v.max(), PEAK_VELOCITY_FACTOR * length / duration, rtol=1e-9)
    assert_allclose(np.abs(a).max(), PEAK_ACCELERATION_FACTOR * length / duration**2, rtol=1e-6)
    assert_allclose(seg.peak_speed_m_s(), 35 / 16 * length / duration)
    assert_allclose(seg.peak_acceleration_m_s2(), 84 / (5 * math.sqrt(5)) * length / duration**2)


def test_arc_geometry_and_speed():
    arc = Arc.semicircle((0.5, 0.5, -1.0), (0.0, 0.0, -1.0), (1.0, -1.0, 0.0), 20.0)
    r = math.dist((0.5, 0.5), (0.0, 0.0)) / 2
    for t in np.linspace(0, 20, 41):
        p, v, a = arc.sample(t)
        assert math.isclose(math.dist(p, (0.25, 0.25, -1.0)), r, rel_tol=1e-12)
    assert_allclose(arc.sample(10.0)[0], (0.5, 0.0, -1.0), atol=1e-12)
    assert_allclose(arc.end_ned_m, (0.0, 0.0, -1.0), atol=1e-12)
    # arclength speed follows the septic law
    assert_allclose(math.hypot(*arc.sample(10.0)[1]), PEAK_VELOCITY_FACTOR * math.pi * r / 20.0, rtol=1e-12)
    assert arc.sample(0)[1] == (0.0, 0.0, 0.0)


def test_composed_plan_is_c2_continuous():
    a = Arc.semicircle((0.5, 0.5, -1.0), (0.0, 0.0, -1.0), (1.0, -1.0, 0.0), 20.0)
    plan = Plan([a, Line(a.end_ned_m, (0, 0, 0), 25.0), Hold((0, 0, 0), 15.0)])
    assert plan.duration_s == 60.0
    for tj in (20.0, 45.0):
        before, after = plan.update(tj - 1e-9), plan.update(tj + 1e-9)
        for f in ("pos_ned_m", "vel_ned_m_s", "acc_ned_m_s2"):
            assert_allclose(getattr(before, f), getattr(after, f), atol=1e-7)
    # holds its ends outside [0, T]
    assert plan.update(-1.0).pos_ned_m == plan.update(0.0).pos_ned_m
    assert_allclose(plan.update(100.0).pos_ned_m, (0, 0, 0), atol=1e-12)


def test_discontinuous_plan_rejected():
    with pytest.raises(ValueError, match=r"segment 1 starts 1 m away from where segment 0 ends"):
        Plan([Line((0, 0, 0), (1, 0, 0), 1.0), Hold((2, 0, 0), 1.0)])


def test_acceleration_bound_rejects():
    with pytest.raises(PlanError, match=r"peak acceleration \[m/s\^2\] = 3.757 exceeds the bound 2"):
        Plan([Line((0, 0, 0), (2.0, 0, 0), 2.0)], max_acceleration_m_s2=2.0)
    Plan([Line((0, 0, 0), (2.0, 0, 0), 2.0)], max_acceleration_m_s2=4.0)


def test_septic_from_moving_start():
    seg = Septic((0, 0, -5), (2.0, 0.5, 0.3), (0.1, 0, 0), (3.0, 1.0, 0.0), 8.0)
    p, v, a = seg.sample(0.0)
    assert_allclose(p, (0, 0, -5), atol=1e-12)
    assert_allclose(v, (2.0, 0.5, 0.3), atol=1e-12)
    assert_allclose(a, (0.1, 0, 0), atol=1e-12)
    assert_allclose(jerk(seg, 1e-6, h=1e-6), 0.0, atol=1e-5)
    p, v, a = seg.sample(8.0)
    assert_allclose(p, (3.0, 1.0, 0.0), atol=1e-12)
    assert_allclose(v, 0.0, atol=1e-12)
    assert_allclose(a, 0.0, atol=1e-12)


def test_septic_at_rest_equals_line():
    s = Septic((1, 1, -1), (0, 0, 0), (0, 0, 0), (0, 0, 0), 20.0)
    line = Line((1, 1, -1), (0, 0, 0), 20.0)
    for t in np.linspace(0, 20, 17):
        for a, b in zip(s.sample(t), line.sample(t)):
            assert_allclose(a, b, atol=1e-12)


def test_plan_to_site_respects_bounds():
    plan = plan_to_site(
        (0, 0, -5.0), (2.0, 0.0, 0.0), (0, 0, 0), max_speed_m_s=3.0, max_descent_rate_m_s=1.0, max_acceleration_m_s2=2.0
    )
    seg = plan.segments[0]
    assert seg.peak_descent_rate_m_s() <= 1.0 + 1e-9
    assert seg.peak_acceleration_m_s2() <= 2.0 + 1e-9
    assert seg.peak_speed_m_s() <= 3.0 + 1e-9
    # shortest to within 1 %: 1 % shorter breaks a bound
    shorter = Septic((0, 0, -5.0), (2.0, 0, 0), (0, 0, 0), (0, 0, 0), seg.duration_s * 0.985)
    assert (
        max(shorter.peak_descent_rate_m_s() / 1.0, shorter.peak_acceleration_m_s2() / 2.0, shorter.peak_speed_m_s() / 3.0) > 1.0
    )


def test_plan_to_site_impossible():
    with pytest.raises(PlanError, match=r"no plan within 5 s"):
        plan_to_site(
            (0, 0, -50.0),
            (0, 0, 0),
            (0, 0, 0),
            max_speed_m_s=3.0,
            max_descent_rate_m_s=1.0,
            max_acceleration_m_s2=2.0,
            max_duration_s=5.0,
        )


@pytest.mark.parametrize("bad", [0.0, -1.0, math.inf, math.nan])
def test_bad_duration(bad):
    with pytest.raises(ValueError, match=r"segment duration_s = .* is out of range"):
        Line((0, 0, 0), (1, 0, 0), bad)


def test_bad_point():
    with pytest.raises(ValueError, match=r"line end_ned_m = .* is not a finite 3-vector"):
        Line((0, 0, 0), (1, math.nan, 0), 1.0)


@pytest.mark.parametrize(
    "vel, bound",
    [((10.0, 0.0, 0.0), "peak speed"), ((0.0, 0.0, 5.0), "peak descent rate")],
)
def test_plan_to_site_names_the_bound_actually_exceeded(vel, bound):
    """A start faster than a bound can never meet it; the error names that bound, not another."""
    with pytest.raises(PlanError, match=bound) as e:
        plan_to_site((0, 0, -5.0), vel, (0, 0, -0.5), max_speed_m_s=2.0, max_descent_rate_m_s=1.0, max_acceleration_m_s2=1.0)
    assert e.value.limit in (2.0, 1.0) and e.value.value > e.value.limit


def test_plan_to_site_finds_a_plan_that_needs_nearly_the_longest_duration():
    """The doubling search used to stop at 64 s and reject a plan that 120 s allows."""
    plan = plan_to_site(
        (0, 0, -30.0), (0, 0, 0), (0, 0, -0.6), max_speed_m_s=2.0, max_descent_rate_m_s=0.6, max_acceleration_m_s2=1.0
    )
    assert 64.0 < plan.duration_s <= 120.0
    assert plan.segments[0].peak_descent_rate_m_s() <= 0.6 * 1.001


@pytest.mark.parametrize("vel", [(3.0, 0.0, 0.0), (8.0, 4.0, 0.0), (0.0, 0.0, -3.0), (2.0, 0.0, 2.5)])
def test_brake_to_rest_within_the_bound_and_never_reversing(vel):
    seg, ok = brake_to_rest((0.0, 0.0, -20.0), vel, max_acceleration_m_s2=1.5, floor_down_m=-0.6)
    assert ok
    assert seg.peak_acceleration_m_s2() <= 1.5 * 1.001
    assert_allclose(seg.sample(0.0)[1], vel, atol=1e-12)
    assert_allclose(seg.sample(seg.duration_s)[1], (0.0, 0.0, 0.0), atol=1e-9)
    # the velocity never reverses along any axis: the vehicle stops, it does not come back
    for t in np.linspace(0.0, seg.duration_s, 200):
        v = seg.sample(t)[1]
        assert all(vi * v0 >= -1e-9 for vi, v0 in zip(v, vel))


def test_brake_to_rest_above_a_floor_brakes_harder_and_says_so():
    """Sinking at 3 m/s 0.9 m above the floor: no septic stops above it at 1.5 m/s^2."""
    seg, ok = brake_to_rest((0.0, 0.0, -1.5), (0.0, 0.0, 3.0), max_acceleration_m_s2=1.5, floor_down_m=-0.6)
    assert not ok
    assert seg.end_ned_m[2] <= -0.6 + 1e-9
    assert seg.peak_acceleration_m_s2() > 1.5
