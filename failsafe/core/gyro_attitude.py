"""Attitude from the gyros alone, seeded by the autopilot's estimate: the daemon's own attitude
while it flies the spinning birotor on an autopilot whose estimator loses the tilt in the spin.

Why (measured, docs/results.md, "PX4 v1.16.1"): in the birotor's 8-9 rad/s spin PX4 v1.16's EKF2 under-estimates
the tilt by up to 20 deg within 8 s, while the gyro rates it reports (HIGHRES_IMU) match the truth;
the same HIGHRES_IMU rates integrated from EKF2's attitude at the failure stay within 4.4 deg of the
truth's body z for the whole landing.  The spin also makes pure integration forgiving: a gyro bias
across the spin axis turns with the body and averages out (its tilt error stays near
``bias / spin rate``); only a bias along the spin axis drifts, and that is heading, which the birotor
gives up anyway.

A pure step function (no clocks, no I/O): :func:`seed` from an autopilot attitude, :func:`propagate`
with each gyro sample, :func:`at` to read the attitude at another instant.  The rate of a sample is
taken as the mean rate over the interval that ends at its stamp (PX4's ``sensor_combined.gyro_rad``,
sent as HIGHRES_IMU, is the mean over its integration interval).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from failsafe.model.rotation import quat_from_rotvec, quat_multiply

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class GyroAttitudeError(ValueError):
    """An input the estimator cannot use (named, with its value and the allowed range)."""


@dataclass(frozen=True)
class GyroAttitude:
    time_s: float  # stamp of the last input (autopilot attitude or gyro sample), vehicle clock
    quat_wxyz: Quat  # body FRD -> NED at time_s
    omega_frd_rad_s: Vec3  # the last gyro rate, held to read the attitude a little later (:func:`at`)
    gyro_samples: int = 0  # gyro samples integrated since the seed


def _normalised(q) -> Quat:
    n = math.sqrt(sum(c * c for c in q))
    if not (math.isfinite(n) and n > 0.5):
        raise GyroAttitudeError(f"quat_wxyz = {tuple(q)!r} is not a rotation (allowed: a finite quaternion of norm ~1)")
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def seed(time_s: float, quat_wxyz, omega_frd_rad_s) -> GyroAttitude:
    """Start (or restart) from the autopilot's attitude at ``time_s``."""
    if not math.isfinite(time_s):
        raise GyroAttitudeError(f"time_s = {time_s!r} (allowed: finite)")
    w = tuple(float(v) for v in omega_frd_rad_s)
    if len(w) != 3 or not all(math.isfinite(v) for v in w):
        raise GyroAttitudeError(f"omega_frd_rad_s = {omega_frd_rad_s!r} (allowed: 3 finite rates, rad/s)")
    return GyroAttitude(float(time_s), _normalised(quat_wxyz), w)  # type: ignore[arg-type]


def propagate(est: GyroAttitude, time_s: float, gyro_frd_rad_s, *, max_gap_s: float) -> GyroAttitude | None:
    """The attitude at ``time_s`` after one gyro sample (the mean body rate since the last input).

    A sample not newer than the estimate is ignored (the estimate is returned unchanged); a gap longer
    than ``max_gap_s`` cannot be integrated honestly and returns None (the caller falls back to the
    autopilot's attitude)."""
    w = tuple(float(v) for v in gyro_frd_rad_s)
    if len(w) != 3 or not all(math.isfinite(v) for v in w):
        raise GyroAttitudeError(f"gyro_frd_rad_s = {gyro_frd_rad_s!r} (allowed: 3 finite rates, rad/s)")
    if not math.isfinite(time_s):
        raise GyroAttitudeError(f"time_s = {time_s!r} (allowed: finite)")
    dt = time_s - est.time_s
    if dt <= 0.0:
        return est
    if dt > max_gap_s:
        return None
    q = _normalised(quat_multiply(est.quat_wxyz, quat_from_rotvec((w[0] * dt, w[1] * dt, w[2] * dt))))
    return GyroAttitude(float(time_s), q, w, est.gyro_samples + 1)  # type: ignore[arg-type]


def at(est: GyroAttitude, time_s: float) -> Quat:
    """The attitude at ``time_s``, near the estimate's own stamp: the last rate held over the difference
    (either way: an autopilot attitude is often stamped a few ms before or after the last gyro sample)."""
    dt = time_s - est.time_s
    if not math.isfinite(dt):
        raise GyroAttitudeError(f"time_s = {time_s!r} (allowed: finite)")
    w = est.omega_frd_rad_s
    return _normalised(quat_multiply(est.quat_wxyz, quat_from_rotvec((w[0] * dt, w[1] * dt, w[2] * dt))))
