"""failsafe/core/gyro_attitude.py (the attitude from the gyros while engaged) against scipy's rotations, and its
hook in the px4-dds adapter (failsafe/adapters/px4_dds.py) on real MAVLink messages."""

import math
from dataclasses import replace

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.spatial.transform import Rotation

from failsafe.core import gyro_attitude as ga
from failsafe.core.events import Done, Engaging

from .conftest import FAILSAFE_DATA


def _scipy(q_wxyz) -> Rotation:
    w, x, y, z = q_wxyz
    return Rotation.from_quat([x, y, z, w])


def _wxyz(r: Rotation):
    x, y, z, w = r.as_quat()
    return (w, x, y, z)


def _angle_deg(a_wxyz, b_wxyz) -> float:
    return float(np.degrees((_scipy(a_wxyz).inv() * _scipy(b_wxyz)).magnitude()))


@pytest.mark.parametrize("omega", [(0.0, 0.0, 9.0), (0.8, -0.5, 8.5), (3.0, 2.0, -1.0)])
@pytest.mark.parametrize("dt_s", [0.004, 0.008, 0.01])
def test_a_constant_body_rate_integrates_to_the_exact_rotation(omega, dt_s):
    q0 = _wxyz(Rotation.from_euler("xyz", [0.1, -0.2, 1.0]))
    est = ga.seed(10.0, q0, omega)
    n = int(round(2.0 / dt_s))
    for k in range(1, n + 1):
        est = ga.propagate(est, 10.0 + k * dt_s, omega, max_gap_s=0.05)
    exact = _scipy(q0) * Rotation.from_rotvec(np.array(omega) * n * dt_s)  # body rates: right-multiplied
    assert _angle_deg(est.quat_wxyz, _wxyz(exact)) < 1e-6
    assert est.gyro_samples == n and est.time_s == pytest.approx(12.0)


def test_a_spinning_and_nutating_body_matches_scipy_integration_at_the_sampled_mean_rates():
    """A birotor-like spin (8.5 rad/s about a body axis 15 deg off z) with a 2 Hz nutation, sampled at 125 Hz
    as PX4 sends HIGHRES_IMU (each sample the mean rate over its interval), cross-checked against scipy's
    rotations composed from the exact sub-steps: after 10 s the two agree within 0.5 deg."""
    fine = 40
    dt = 0.008
    q0 = (1.0, 0.0, 0.0, 0.0)
    est = ga.seed(0.0, q0, (0.0, 0.0, 0.0))
    truth = _scipy(q0)
    axis = np.array([math.sin(math.radians(15.0)), 0.0, math.cos(math.radians(15.0))])
    for k in range(1250):
        acc = np.zeros(3)
        for j in range(fine):
            t = (k + (j + 0.5) / fine) * dt
            w = 8.5 * axis + 0.3 * np.array([math.sin(2 * math.pi * 2 * t), math.cos(2 * math.pi * 2 * t), 0.0])
            truth = truth * Rotation.from_rotvec(w * dt / fine)
            acc += w / fine
        est = ga.propagate(est, (k + 1) * dt, tuple(acc), max_gap_s=0.05)
    assert _angle_deg(est.quat_wxyz, _wxyz(truth)) < 0.5


def test_older_samples_are_ignored_a_long_gap_ends_the_estimate_and_at_extrapolates_either_way():
    est = ga.seed(5.0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 2.0))
    assert ga.propagate(est, 4.99, (0.0, 0.0, 50.0), max_gap_s=0.05) is est  # older than the seed
    assert ga.propagate(est, 5.0, (0.0, 0.0, 50.0), max_gap_s=0.05) is est  # same stamp
    assert ga.propagate(est, 5.06, (0.0, 0.0, 2.0), max_gap_s=0.05) is None  # 60 ms gap > 50 ms
    ahead = ga.at(est, 5.01)  # the last rate held: 0.02 rad about z
    assert_allclose(_scipy(ahead).as_rotvec(), [0.0, 0.0, 0.02], atol=1e-12)
    behind = ga.at(est, 4.99)
    assert_allclose(_scipy(behind).as_rotvec(), [0.0, 0.0, -0.02], atol=1e-12)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: ga.seed(math.nan, (1, 0, 0, 0), (0, 0, 0)), r"time_s = nan"),
        (lambda: ga.seed(0.0, (0, 0, 0, 0), (0, 0, 0)), r"quat_wxyz = \(0, 0, 0, 0\).*norm"),
        (lambda: ga.seed(0.0, (1, 0, 0, 0), (0, math.inf, 0)), r"omega_frd_rad_s = .*3 finite rates"),
        (
            lambda: ga.propagate(ga.seed(0.0, (1, 0, 0, 0), (0, 0, 0)), 0.01, (0, 0, math.nan), max_gap_s=0.05),
            r"gyro_frd_rad_s = .*3 finite rates",
        ),
        (lambda: ga.propagate(ga.seed(0.0, (1, 0, 0, 0), (0, 0, 0)), 0.01, (0, 0), max_gap_s=0.05), r"gyro_frd_rad_s"),
        (lambda: ga.at(ga.seed(0.0, (1, 0, 0, 0), (0, 0, 0)), math.inf), r"time_s = inf"),
    ],
)
def test_unusable_inputs_are_refused_by_name(call, match):
    with pytest.raises(ga.GyroAttitudeError, match=match):
        call()


# ---- the px4-dds adapter's hook, on real MAVLink messages ------------------------------------------------------


def _adapter(**px4_dds):
    from failsafe.adapters import make_adapter
    from failsafe.core.settings import load_settings

    s = load_settings(FAILSAFE_DATA / "failsafe_px4_dds.toml")
    return make_adapter("px4-dds", replace(s, px4_dds=replace(s.px4_dds, **px4_dds)))


def _att_msg(time_s, q_wxyz, omega):
    from failsafe.mavlink import dialect as d

    return d.MAVLink_attitude_quaternion_message(int(round(time_s * 1e3)), *q_wxyz, *omega, [0.0] * 4)


def _imu_msg(time_s, gyro):
    from failsafe.mavlink import dialect as d

    return d.MAVLink_highres_imu_message(
        int(round(time_s * 1e6)), 0.0, 0.0, -9.8, *gyro, 0.2, 0.0, 0.4, 1013.0, 0.0, 0.0, 20.0, 0x3F, 0
    )


def test_px4_dds_adapter_flies_on_the_integrated_gyros_while_engaged_and_on_px4s_attitude_otherwise():
    from failsafe.core.messages import Attitude

    a = _adapter(engaged_attitude="gyro", gyro_max_gap_s=0.05)
    spin = (0.0, 0.0, 8.0)
    level = (1.0, 0.0, 0.0, 0.0)
    wrong = _wxyz(Rotation.from_euler("x", 20.0, degrees=True))  # what a drifting EKF2 would send
    (first,) = a.decode(_att_msg(1.000, level, spin))
    assert first.quat_wxyz == pytest.approx(level)  # not engaged: PX4's own, and the seed
    a.on_event(Engaging([1, 2], [3, 4], "reduced_attitude"))
    for k in range(1, 26):
        a.decode(_imu_msg(1.0 + 0.008 * k, spin))
    (att,) = [o for o in a.decode(_att_msg(1.200, wrong, spin)) if isinstance(o, Attitude)]
    expected = _scipy(level) * Rotation.from_rotvec(np.array(spin) * 0.2)
    assert _angle_deg(att.quat_wxyz, _wxyz(expected)) < 1e-6  # PX4's 20 deg error is not flown
    assert att.omega_frd_rad_s == pytest.approx(spin) and a.counters["gyro_attitude_used"] == 1
    a.decode(_imu_msg(1.300, spin))  # a 100 ms IMU gap: the integration cannot be trusted any more
    (att,) = a.decode(_att_msg(1.310, wrong, spin))
    assert att.quat_wxyz == pytest.approx(wrong) and a.counters["gyro_attitude_gap_ended"] == 1
    a.decode(_imu_msg(1.320, (math.nan, 0.0, 0.0)))  # corrupt network input: counted, never raised
    a.on_event(Done())
    (att,) = a.decode(_att_msg(2.0, wrong, spin))
    assert att.quat_wxyz == pytest.approx(wrong)  # landed: PX4's again


def test_px4_dds_adapter_with_engaged_attitude_autopilot_passes_px4s_attitude_through():
    a = _adapter(engaged_attitude="autopilot")
    a.decode(_att_msg(1.0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 8.0)))
    a.on_event(Engaging([1, 2], [3, 4], "reduced_attitude"))
    a.decode(_imu_msg(1.008, (0.0, 0.0, 8.0)))
    q = _wxyz(Rotation.from_euler("x", 20.0, degrees=True))
    (att,) = a.decode(_att_msg(1.01, q, (0.0, 0.0, 8.0)))
    assert att.quat_wxyz == pytest.approx(q) and not a.counters


@pytest.mark.parametrize(("delay_ms", "event"), [(30.0, "vehicle_config_checked"), (110.0, "vehicle_config_checked"),
                                                 (200.0, "vehicle_config_warning")])  # fmt: skip
def test_px4_dds_adapter_judges_ekf2_delay_max_from_a_real_param_value(delay_ms, event):
    """The adapter asks for EKF2_DELAY_MAX at start; 9 rad/s x 200 ms (the SITL default, where every landing
    crashed) is past 1 rad and is warned about by name, with the largest horizon allowed."""
    from failsafe.core.messages import ParamValue
    from failsafe.mavlink import dialect as d
    from failsafe.mavlink.codec import Codec, decode_common

    a = _adapter()
    reqs = a.stream_requests(Codec(1, 191, 1, 1, None))
    assert any(b"EKF2_DELAY_MAX" in f for f in reqs)
    msg = d.MAVLink_param_value_message(b"EKF2_DELAY_MAX", delay_ms, d.MAV_PARAM_TYPE_REAL32, 900, 12)
    pv = decode_common(msg)
    assert pv == ParamValue("EKF2_DELAY_MAX", delay_ms)
    (said,) = a.on_param(pv.name, pv.value)
    assert said.name == event and said.phase_rad == pytest.approx(9.0 * delay_ms * 1e-3)
    if event == "vehicle_config_warning":
        assert said.allowed_ms == pytest.approx(111.1) and "EKF2_DELAY_MAX 200 ms" in said.gcs_text()[1]
    assert a.on_param("EKF2_GPS_DELAY", 110.0) == [] and a.on_param("EKF2_DELAY_MAX", math.nan) == []
