"""Telemetry as the daemon's pure core sees it, and the state assembler.

The link layer decodes MAVLink into these dataclasses (SI units, NED/FRD, times in
seconds of the vehicle's clock).  :class:`StateAssembler` turns the attitude and
position streams into controller samples, and drops what it cannot trust: samples
that are non-finite or out of range, out of order, duplicated, or too far apart in
time to belong together (stale).  Every drop is counted.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

from failsafe.controllers.base import VehicleState


@dataclass(frozen=True)
class Attitude:
    time_s: float
    quat_wxyz: tuple[float, float, float, float]
    omega_frd_rad_s: tuple[float, float, float]


@dataclass(frozen=True)
class Position:
    time_s: float
    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]


@dataclass(frozen=True)
class EscInfo:
    time_s: float
    first_index: int
    online_mask: int
    failure_flags: tuple[int, ...]


@dataclass(frozen=True)
class EscStatus:
    time_s: float
    first_index: int
    rpm: tuple[int, ...]
    current_a: tuple[float, ...]


@dataclass(frozen=True)
class ActuatorOutputs:
    """Commanded motor outputs, motor i+1 at ``fractions[i]`` of full speed."""

    time_s: float
    fractions: tuple[float, ...]


@dataclass(frozen=True)
class Sample:
    """A controller input: the vehicle's state at ``time_s`` (vehicle clock)."""

    time_s: float
    time_usec: int
    state: VehicleState


def _finite(values) -> bool:
    return all(math.isfinite(v) for v in values)


class StateAssembler:
    """Pairs attitude and position into samples; the attitude's time is the sample time."""

    def __init__(self, max_skew_s: float, max_position_m: float, max_speed_m_s: float, max_rate_rad_s: float):
        self.max_skew_s = max_skew_s
        self.max_position_m = max_position_m
        self.max_speed_m_s = max_speed_m_s
        self.max_rate_rad_s = max_rate_rad_s
        self.dropped: Counter[str] = Counter()
        self.attitude: Attitude | None = None
        self.position: Position | None = None
        self._emitted_time_s: float | None = None

    def _drop(self, reason: str) -> bool:
        self.dropped[reason] += 1
        return False

    def add_attitude(self, a: Attitude) -> bool:
        if not (math.isfinite(a.time_s) and _finite(a.quat_wxyz) and _finite(a.omega_frd_rad_s)):
            return self._drop("attitude_non_finite")
        n = math.sqrt(sum(c * c for c in a.quat_wxyz))
        if not 0.9 < n < 1.1 or max(abs(w) for w in a.omega_frd_rad_s) > self.max_rate_rad_s:
            return self._drop("attitude_out_of_range")
        if self.attitude is not None:
            if a.time_s == self.attitude.time_s:
                return self._drop("attitude_duplicate")
            if a.time_s < self.attitude.time_s:
                return self._drop("attitude_out_of_order")
        q = tuple(c / n for c in a.quat_wxyz)
        self.attitude = Attitude(a.time_s, q, a.omega_frd_rad_s)  # type: ignore[arg-type]
        return True

    def add_position(self, p: Position) -> bool:
        if not (math.isfinite(p.time_s) and _finite(p.pos_ned_m) and _finite(p.vel_ned_m_s)):
            return self._drop("position_non_finite")
        if max(abs(c) for c in p.pos_ned_m) > self.max_position_m or max(abs(c) for c in p.vel_ned_m_s) > self.max_speed_m_s:
            return self._drop("position_out_of_range")
        if self.position is not None:
            if p.time_s == self.position.time_s:
                return self._drop("position_duplicate")
            if p.time_s < self.position.time_s:
                return self._drop("position_out_of_order")
        self.position = p
        return True

    def take(self) -> Sample | None:
        """The newest complete sample, once; None until attitude and position agree in time."""
        a, p = self.attitude, self.position
        if a is None or p is None:
            return None
        if self._emitted_time_s is not None and a.time_s <= self._emitted_time_s:
            return None
        if abs(a.time_s - p.time_s) > self.max_skew_s:
            return None  # the two streams disagree in time: wait; a stale pair is never used
        self._emitted_time_s = a.time_s
        state = VehicleState(p.pos_ned_m, p.vel_ned_m_s, a.quat_wxyz, a.omega_frd_rad_s)
        return Sample(a.time_s, int(round(a.time_s * 1e6)), state)
