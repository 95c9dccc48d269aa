"""Emergency-landing trajectories built from 7th-order polynomials (pure).

The paper's timing law is the rest-to-rest septic s(tau) = 35 tau^4 - 84 tau^5 +
70 tau^6 - 20 tau^7 (tau = t/T): zero velocity, acceleration and jerk at both ends.
Segments (straight line, circular arc parameterised by arclength, hold, and a
general per-axis septic for a start with velocity) compose into a :class:`Plan`,
sampled with ``plan.update(t_s)`` as NED position, velocity and acceleration.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

Vec3 = tuple[float, float, float]

# Closed-form peaks of the septic law, per unit distance and duration.
PEAK_VELOCITY_FACTOR = 35.0 / 16.0  # max ds/dtau, at tau = 1/2
PEAK_ACCELERATION_FACTOR = 84.0 / (5.0 * math.sqrt(5.0))  # max |d2s/dtau2|, at tau = 1/2 -+ 1/(2 sqrt 5)


class PlanError(ValueError):
    """A plan breaks a bound.  ``quantity``, ``value`` and ``limit`` say which and by how much."""

    def __init__(self, quantity: str, value: float, limit: float, hint: str = ""):
        self.quantity = quantity
        self.value = value
        self.limit = limit
        msg = f"plan rejected: {quantity} = {value:.4g} exceeds the bound {limit:.4g}"
        super().__init__(msg + (f"; {hint}" if hint else ""))


def septic(tau: float) -> tuple[float, float, float]:
    """s, ds/dtau, d2s/dtau2 of the rest-to-rest law, clamped outside [0, 1]."""
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0, 0.0
    t2 = tau * tau
    t3 = t2 * tau
    t4 = t3 * tau
    s = t4 * (35.0 - 84.0 * tau + 70.0 * t2 - 20.0 * t3)
    u = 1.0 - tau
    ds = 140.0 * t3 * u * u * u
    dds = 420.0 * t2 * u * u * (1.0 - 2.0 * tau)
    return s, ds, dds


@dataclass(frozen=True)
class Setpoint:
    """A point of the plan at time ``t_s``: NED position, velocity, acceleration."""

    t_s: float
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3
    acc_ned_m_s2: Vec3


def _check_duration(duration_s: float) -> None:
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ValueError(f"segment duration_s = {duration_s!r} is out of range (allowed: finite and > 0 s)")


def _vec(v, name: str) -> Vec3:
    t = tuple(float(c) for c in v)
    if len(t) != 3 or not all(math.isfinite(c) for c in t):
        raise ValueError(f"{name} = {v!r} is not a finite 3-vector in NED metres")
    return t  # type: ignore[return-value]


class Segment:
    duration_s: float
    start_ned_m: Vec3
    end_ned_m: Vec3

    def sample(self, t_s: float) -> tuple[Vec3, Vec3, Vec3]:  # pragma: no cover - interface
        raise NotImplementedError

    def peak_speed_m_s(self) -> float:
        raise NotImplementedError

    def peak_acceleration_m_s2(self) -> float:
        raise NotImplementedError

    def peak_descent_rate_m_s(self) -> float:
        """Largest downward (+z NED) speed on the segment."""
        return _numeric_peak(self, lambda p, v, a: v[2])


def _numeric_peak(seg: Segment, fn, n: int = 401) -> float:
    return max(fn(*seg.sample(seg.duration_s * i / (n - 1))) for i in range(n))


@dataclass(frozen=True)
class Line(Segment):
    """Straight line from ``start_ned_m`` to ``end_ned_m`` with the septic timing law."""

    start_ned_m: Vec3
    end_ned_m: Vec3
    duration_s: float

    def __post_init__(self):
        _check_duration(self.duration_s)
        object.__setattr__(self, "start_ned_m", _vec(self.start_ned_m, "line start_ned_m"))
        object.__setattr__(self, "end_ned_m", _vec(self.end_ned_m, "line end_ned_m"))

    def sample(self, t_s):
        s, ds, dds = septic(t_s / self.duration_s)
        T = self.duration_s
        d = [e - b for b, e in zip(self.start_ned_m, self.end_ned_m)]
        pos = tuple(b + s * di for b, di in zip(self.start_ned_m, d))
        vel = tuple(ds / T * di for di in d)
        acc = tuple(dds / (T * T) * di for di in d)
        return pos, vel, acc

    @property
    def length_m(self) -> float:
        return math.dist(self.start_ned_m, self.end_ned_m)

    def peak_speed_m_s(self):
        return PEAK_VELOCITY_FACTOR * self.length_m / self.duration_s

    def peak_acceleration_m_s2(self):
        return PEAK_ACCELERATION_FACTOR * self.length_m / self.duration_s**2

    def peak_descent_rate_m_s(self):
        dz = self.end_ned_m[2] - self.start_ned_m[2]
        return max(0.0, PEAK_VELOCITY_FACTOR * dz / self.duration_s)


@dataclass(frozen=True)
class Arc(Segment):
    """Circular arc about ``center_ned_m`` from ``start_ned_m``, turning ``angle_rad``
    about the unit ``axis_ned`` (right-hand rule), arclength-parameterised by the septic law."""

    center_ned_m: Vec3
    start_ned_m: Vec3
    axis_ned: Vec3
    angle_rad: float
    duration_s: float

    def __post_init__(self):
        _check_duration(self.duration_s)
        object.__setattr__(self, "center_ned_m", _vec(self.center_ned_m, "arc center_ned_m"))
        object.__setattr__(self, "start_ned_m", _vec(self.start_ned_m, "arc start_ned_m"))
        c = np.array(self.center_ned_m)
        p0 = np.array(self.start_ned_m)
        k = np.array(_vec(self.axis_ned, "arc axis_ned"))
        if np.linalg.norm(k) < 1e-9:
            raise ValueError("arc axis_ned must not be zero")
        k = k / np.linalg.norm(k)
        r = p0 - c
        if abs(float(r @ k)) > 1e-9 * max(1.0, float(np.linalg.norm(r))):
            raise ValueError("arc start_ned_m must lie in the plane through center_ned_m normal to axis_ned")
        radius = float(np.linalg.norm(r))
        if radius < 1e-9:
            raise ValueError("arc radius (|start - center|) must be > 0 m")
        if not (math.isfinite(self.angle_rad) and self.angle_rad != 0.0):
            raise ValueError(f"arc angle_rad = {self.angle_rad!r} is out of range (allowed: finite, non-zero)")
        object.__setattr__(self, "axis_ned", tuple(float(v) for v in k))
        object.__setattr__(self, "_u", tuple(float(v) for v in r / radius))
        object.__setattr__(self, "_w", tuple(float(v) for v in np.cross(k, r / radius)))
        object.__setattr__(self, "_radius", radius)
        object.__setattr__(self, "end_ned_m", self.sample(self.duration_s)[0])

    @classmethod
    def semicircle(cls, start_ned_m, end_ned_m, via_direction_ned, duration_s) -> Arc:
        """Half circle with diameter start..end that bulges towards ``via_direction_ned``."""
        p0 = np.array(_vec(start_ned_m, "start_ned_m"))
        p1 = np.array(_vec(end_ned_m, "end_ned_m"))
        d = np.array(_vec(via_direction_ned, "via_direction_ned"))
        c = (p0 + p1) / 2
        r = p0 - c
        axis = np.cross(r, d)
        if np.linalg.norm(axis) < 1e-9:
            raise ValueError("via_direction_ned must not be parallel to the diameter")
        # turning pi about axis moves start -> end passing c + |r| * d_perp
        return cls(tuple(c), tuple(p0), tuple(axis / np.linalg.norm(axis)), math.pi, duration_s)

    def sample(self, t_s):
        s, ds, dds = septic(t_s / self.duration_s)
        T = self.duration_s
        a = self.angle_rad
        th = a * s
        thd = a * ds / T
        thdd = a * dds / (T * T)
        R = self._radius
        u, w = self._u, self._w
        c, sn = math.cos(th), math.sin(th)
        pos = tuple(cc + R * (c * ui + sn * wi) for cc, ui, wi in zip(self.center_ned_m, u, w))
        dirv = [-sn * ui + c * wi for ui, wi in zip(u, w)]
        cen = [-(c * ui + sn * wi) for ui, wi in zip(u, w)]
        vel = tuple(R * thd * d for d in dirv)
        acc = tuple(R * (thdd * d + thd * thd * n) for d, n in zip(dirv, cen))
        return pos, vel, acc

    @property
    def length_m(self) -> float:
        return abs(self.angle_rad) * self._radius

    def peak_speed_m_s(self):
        return PEAK_VELOCITY_FACTOR * self.length_m / self.duration_s

    def peak_acceleration_m_s2(self):
        return _numeric_peak(self, lambda p, v, a: math.hypot(*a))


@dataclass(frozen=True)
class Hold(Segment):
    """Stay at ``point_ned_m`` for ``duration_s``."""

    point_ned_m: Vec3
    duration_s: float

    def __post_init__(self):
        _check_duration(self.duration_s)
        object.__setattr__(self, "point_ned_m", _vec(self.point_ned_m, "hold point_ned_m"))

    @property
    def start_ned_m(self):
        return self.point_ned_m

    @property
    def end_ned_m(self):
        return self.point_ned_m

    def sample(self, t_s):
        return self.point_ned_m, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)

    def peak_speed_m_s(self):
        return 0.0

    def peak_acceleration_m_s2(self):
        return 0.0

    def peak_descent_rate_m_s(self):
        return 0.0


def _septic_boundary() -> np.ndarray:
    """p(tau) = sum c_k tau^k on tau in [0, 1]: rows p, p', p'', p''' at 0 and at 1."""
    A = np.zeros((8, 8))
    for k in range(8):
        A[0, k] = 1.0 if k == 0 else 0.0  # p(0)
        A[1, k] = 1.0 if k == 1 else 0.0  # p'(0)
        A[2, k] = 2.0 if k == 2 else 0.0  # p''(0)
        A[3, k] = 6.0 if k == 3 else 0.0  # p'''(0)
        A[4, k] = 1.0  # p(1)
        A[5, k] = k  # p'(1)
        A[6, k] = k * (k - 1)  # p''(1)
        A[7, k] = k * (k - 1) * (k - 2)  # p'''(1)
    return A


# a constant: the boundary matrix does not depend on the segment (derivatives w.r.t. tau
# scale by the duration, which goes into the right-hand side), so it is built once
_SEPTIC_BOUNDARY = _septic_boundary()
# the bounds are checked at PROFILE_POINTS evenly spaced times of every segment: the powers
# of tau there are constants too (tau^(k-1) and tau^(k-2), k = 0..7)
PROFILE_POINTS = 401
_K = np.arange(8)
_TAU = np.linspace(0.0, 1.0, PROFILE_POINTS)
_TAU_POW1 = _TAU[None, :] ** np.maximum(_K[:, None] - 1, 0)
_TAU_POW2 = _TAU[None, :] ** np.maximum(_K[:, None] - 2, 0)


@dataclass(frozen=True)
class Septic(Segment):
    """Per-axis 7th-order polynomial from a moving start (position, velocity,
    acceleration, zero jerk) to rest at ``end_ned_m``: zero velocity, acceleration
    and jerk.  With zero start velocity and acceleration it is exactly a :class:`Line`."""

    start_ned_m: Vec3
    start_vel_ned_m_s: Vec3
    start_acc_ned_m_s2: Vec3
    end_ned_m: Vec3
    duration_s: float

    def __post_init__(self):
        _check_duration(self.duration_s)
        T = self.duration_s
        p0 = _vec(self.start_ned_m, "start_ned_m")
        v0 = _vec(self.start_vel_ned_m_s, "start_vel_ned_m_s")
        a0 = _vec(self.start_acc_ned_m_s2, "start_acc_ned_m_s2")
        p1 = _vec(self.end_ned_m, "end_ned_m")
        b = np.zeros((8, 3))  # the boundary conditions, one column per axis (rows as _septic_boundary)
        b[0], b[1], b[2], b[4] = p0, np.multiply(v0, T), np.multiply(a0, T * T), p1
        coeffs = tuple(tuple(float(c) for c in col) for col in np.linalg.solve(_SEPTIC_BOUNDARY, b).T)
        object.__setattr__(self, "_coeffs", tuple(coeffs))

    def sample(self, t_s):
        T = self.duration_s
        tau = min(max(t_s / T, 0.0), 1.0)
        pos, vel, acc = [], [], []
        for c in self._coeffs:
            p = v = a = 0.0
            for k in range(7, -1, -1):
                p = p * tau + c[k]
            for k in range(7, 0, -1):
                v = v * tau + k * c[k]
            for k in range(7, 1, -1):
                a = a * tau + k * (k - 1) * c[k]
            pos.append(p)
            vel.append(v / T)
            acc.append(a / (T * T))
        return tuple(pos), tuple(vel), tuple(acc)

    def _profile(self):
        """Velocity and acceleration at PROFILE_POINTS evenly spaced times, as (3, n) arrays."""
        T = self.duration_s
        c = np.array(self._coeffs)  # (3, 8), c[:, k] multiplies tau^k
        vel = (c * _K) @ _TAU_POW1 / T
        acc = (c * (_K * (_K - 1))) @ _TAU_POW2 / (T * T)
        return vel, acc

    def peaks(self) -> tuple[float, float, float]:
        """(peak speed m/s, peak descent rate m/s, peak acceleration m/s^2) from one profile."""
        vel, acc = self._profile()
        speed = float(np.sqrt(np.max(np.einsum("ij,ij->j", vel, vel))))
        return speed, max(0.0, float(np.max(vel[2]))), float(np.sqrt(np.max(np.einsum("ij,ij->j", acc, acc))))

    def peak_speed_m_s(self):
        vel, _ = self._profile()
        return float(np.max(np.linalg.norm(vel, axis=0)))

    def peak_acceleration_m_s2(self):
        _, acc = self._profile()
        return float(np.max(np.linalg.norm(acc, axis=0)))

    def peak_descent_rate_m_s(self):
        vel, _ = self._profile()
        return max(0.0, float(np.max(vel[2])))


class Plan:
    """Segments flown one after another; ``update(t_s)`` samples the plan.

    Before 0 the plan holds its start; after its end it holds its end point.
    """

    def __init__(
        self,
        segments: list[Segment],
        *,
        max_acceleration_m_s2: float | None = None,
        continuity_tol_m: float = 1e-6,
    ):
        if not segments:
            raise ValueError("a plan needs at least one segment")
        for i in range(1, len(segments)):
            gap = math.dist(segments[i - 1].end_ned_m, segments[i].start_ned_m)
            if gap > continuity_tol_m:
                raise ValueError(
                    f"segment {i} starts {gap:.3g} m away from where segment {i - 1} ends (allowed: <= {continuity_tol_m} m)"
                )
        self.segments = list(segments)
        self.starts_s = []
        t = 0.0
        for seg in self.segments:
            self.starts_s.append(t)
            t += seg.duration_s
        self.duration_s = t
        if max_acceleration_m_s2 is not None:
            peak = max(s.peak_acceleration_m_s2() for s in self.segments)
            if peak > max_acceleration_m_s2:
                raise PlanError("peak acceleration [m/s^2]", peak, max_acceleration_m_s2, "lengthen the segment durations")

    @property
    def start_ned_m(self) -> Vec3:
        return self.segments[0].start_ned_m

    @property
    def end_ned_m(self) -> Vec3:
        return self.segments[-1].end_ned_m

    def peak_acceleration_m_s2(self) -> float:
        return max(s.peak_acceleration_m_s2() for s in self.segments)

    def update(self, t_s: float) -> Setpoint:
        if t_s <= 0.0:
            pos, vel, acc = self.segments[0].sample(0.0)
        elif t_s >= self.duration_s:
            seg = self.segments[-1]
            pos, vel, acc = seg.sample(seg.duration_s)
        else:
            i = bisect.bisect_right(self.starts_s, t_s) - 1
            pos, vel, acc = self.segments[i].sample(t_s - self.starts_s[i])
        return Setpoint(t_s, pos, vel, acc)


def brake_to_rest(pos_ned_m, vel_ned_m_s, *, max_acceleration_m_s2: float, acc_ned_m_s2=(0.0, 0.0, 0.0), floor_down_m=None):
    """A septic from the moving start to rest, as short as the acceleration bound allows.

    The stop point is half the start velocity times the duration ahead (where a constant
    braking would stop), so the motion never reverses or overshoots.  ``floor_down_m``,
    when given, is the lowest point (largest down) the stop may be at: a sink too fast to
    stop above it within the bound brakes harder instead (nothing better exists), and the
    returned flag says so.  Returns (segment, within_bound).
    """
    p0 = tuple(float(v) for v in pos_ned_m)
    v0 = tuple(float(v) for v in vel_ned_m_s)
    t_max = 120.0
    if floor_down_m is not None and v0[2] > 1e-9:
        t_max = max(0.05, min(t_max, 2.0 * max(floor_down_m - p0[2], 0.0) / v0[2]))

    def make(T):
        return Septic(p0, v0, tuple(acc_ned_m_s2), tuple(p + 0.5 * v * T for p, v in zip(p0, v0)), T)

    if make(t_max).peak_acceleration_m_s2() > max_acceleration_m_s2:
        return make(t_max), False
    lo, hi = 0.0, min(0.5, t_max)
    while make(hi).peak_acceleration_m_s2() > max_acceleration_m_s2:
        lo, hi = hi, min(hi * 2.0, t_max)
    if lo > 0.0:
        while hi - lo > 0.01 * hi:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if make(mid).peak_acceleration_m_s2() > max_acceleration_m_s2 else (lo, mid)
    return make(hi), True


def plan_to_site(
    pos_ned_m,
    vel_ned_m_s,
    site_ned_m,
    *,
    max_speed_m_s: float,
    max_descent_rate_m_s: float,
    max_acceleration_m_s2: float,
    acc_ned_m_s2=(0.0, 0.0, 0.0),
    min_duration_s: float = 1.0,
    max_duration_s: float = 120.0,
) -> Plan:
    """The shortest septic from the measured state to ``site_ned_m`` within the bounds.

    The duration is the smallest (to 1 %) that keeps speed, descent rate and
    acceleration within their bounds.  If even ``max_duration_s`` breaks one, the
    plan is rejected with a :class:`PlanError`.
    """

    def make(T):
        return Septic(tuple(pos_ned_m), tuple(vel_ned_m_s), tuple(acc_ned_m_s2), tuple(site_ned_m), T)

    def worst(seg):
        speed, descent, acc = seg.peaks()
        return max(speed / max_speed_m_s, descent / max_descent_rate_m_s, acc / max_acceleration_m_s2)

    lo, hi = 0.0, min_duration_s
    while worst(make(hi)) > 1.0:
        lo, hi = hi, min(hi * 2.0, max_duration_s)
        if lo >= max_duration_s:
            seg = make(max_duration_s)
            # name the bound that is actually exceeded (the worst ratio)
            ratios = [
                ("peak speed [m/s]", seg.peak_speed_m_s(), max_speed_m_s),
                ("peak descent rate [m/s]", seg.peak_descent_rate_m_s(), max_descent_rate_m_s),
                ("peak acceleration [m/s^2]", seg.peak_acceleration_m_s2(), max_acceleration_m_s2),
            ]
            quantity, value, limit = max(ratios, key=lambda r: r[1] / r[2])
            raise PlanError(
                quantity, value, limit, f"no plan within {max_duration_s:g} s meets the speed, descent and acceleration bounds"
            )
    if lo > 0.0:
        while hi - lo > 0.01 * hi:
            mid = 0.5 * (lo + hi)
            if worst(make(mid)) > 1.0:
                lo = mid
            else:
                hi = mid
    T = hi
    return Plan([make(T)])
