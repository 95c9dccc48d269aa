"""The controller's samples, assembled from the telemetry records, and their dead reckoning.

The link layer decodes MAVLink into the records of :mod:`failsafe.core.messages` (SI units,
NED/FRD, times in seconds of the vehicle's clock).  :class:`StateAssembler` turns the attitude and
position streams into controller samples, and drops what it cannot trust: samples
that are non-finite or out of range, out of order, duplicated, or too far apart in
time to belong together (stale).  Every drop is counted.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

from failsafe.control.controllers.base import VehicleState
from failsafe.core.messages import Attitude, Position
from failsafe.model.rotation import quat_from_rotvec, quat_multiply


@dataclass(frozen=True)
class Sample:
    """A controller input: the vehicle's state at ``time_s`` (vehicle clock)."""

    time_s: float
    time_usec: int
    state: VehicleState


def _finite(values) -> bool:
    return all(math.isfinite(v) for v in values)


class Timeline:
    """Accepts a stream's timestamps while they move forward by at most ``max_jump_s``.

    A timestamp that is not newer is a duplicate or out of order; one that jumps
    further ahead, or back, may start a new timeline, which replaces the current one
    only when the current one has accepted nothing for ``silence_s`` of wall time and
    ``resync_samples`` consecutive samples follow the new one.  So one corrupt timestamp
    (say ``time_boot_ms = 2**32 - 1``) blinds the daemon for a fraction of a second
    instead of the rest of the flight, a vehicle that reboots (its clock restarts near
    0) is followed, and replayed old samples interleaved with a live stream never take
    over.  ``now_s`` is the arrival time (monotonic wall clock, injected).
    """

    def __init__(self, max_jump_s: float, resync_samples: int, silence_s: float):
        self.max_jump_s = max_jump_s
        self.resync_samples = resync_samples
        self.silence_s = silence_s
        self.last: float | None = None
        self.last_accept_wall = -math.inf
        self._candidate: list[float] = []

    def check(self, t: float, now_s: float) -> str:
        """'ok', 'resync' (accepted, a new timeline), 'duplicate', 'out_of_order' or 'time_jump'."""
        if self.last is None or self.last < t <= self.last + self.max_jump_s:
            self.last = t
            self.last_accept_wall = now_s
            self._candidate.clear()
            return "ok"
        if t == self.last:
            return "duplicate"
        cand = self._candidate
        if cand and cand[-1] < t <= cand[-1] + self.max_jump_s:
            cand.append(t)
        else:
            cand[:] = [t]
        if len(cand) >= self.resync_samples and now_s - self.last_accept_wall >= self.silence_s:
            self.last = t
            self.last_accept_wall = now_s
            cand.clear()
            return "resync"
        return "out_of_order" if t < self.last else "time_jump"


class StateAssembler:
    """Pairs attitude and position into samples; the attitude's time is the sample time."""

    def __init__(self, max_skew_s: float, max_position_m: float, max_speed_m_s: float, max_rate_rad_s: float,
                 max_time_jump_s: float = 1.0, resync_samples: int = 5, resync_silence_s: float = 0.3):  # fmt: skip
        self.max_skew_s = max_skew_s
        self.max_position_m = max_position_m
        self.max_speed_m_s = max_speed_m_s
        self.max_rate_rad_s = max_rate_rad_s
        self.dropped: Counter[str] = Counter()
        self.attitude: Attitude | None = None
        self.position: Position | None = None
        self._emitted_time_s: float | None = None
        self._att_clock = Timeline(max_time_jump_s, resync_samples, resync_silence_s)
        self._pos_clock = Timeline(max_time_jump_s, resync_samples, resync_silence_s)
        self.resyncs = 0

    def _drop(self, reason: str) -> bool:
        self.dropped[reason] += 1
        return False

    def _clock(self, clock: Timeline, t: float, stream: str, now_s: float) -> bool:
        verdict = clock.check(t, now_s)
        if verdict == "resync":
            self.resyncs += 1
            self._emitted_time_s = None  # a new timeline: samples may be older than the last one emitted
            return True
        if verdict != "ok":
            return self._drop(f"{stream}_{verdict}")
        return True

    def add_attitude(self, a: Attitude, now_s: float) -> bool:
        if not (math.isfinite(a.time_s) and _finite(a.quat_wxyz) and _finite(a.omega_frd_rad_s)):
            return self._drop("attitude_non_finite")
        n = math.sqrt(sum(c * c for c in a.quat_wxyz))
        if not 0.9 < n < 1.1 or max(abs(w) for w in a.omega_frd_rad_s) > self.max_rate_rad_s:
            return self._drop("attitude_out_of_range")
        if not self._clock(self._att_clock, a.time_s, "attitude", now_s):
            return False
        q = tuple(c / n for c in a.quat_wxyz)
        self.attitude = Attitude(a.time_s, q, a.omega_frd_rad_s)  # type: ignore[arg-type]
        return True

    def add_position(self, p: Position, now_s: float) -> bool:
        if not (math.isfinite(p.time_s) and _finite(p.pos_ned_m) and _finite(p.vel_ned_m_s)):
            return self._drop("position_non_finite")
        if max(abs(c) for c in p.pos_ned_m) > self.max_position_m or max(abs(c) for c in p.vel_ned_m_s) > self.max_speed_m_s:
            return self._drop("position_out_of_range")
        if not self._clock(self._pos_clock, p.time_s, "position", now_s):
            return False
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


def predict_sample(sample: Sample, dt_s: float) -> Sample:
    """The sample ``dt_s`` later, by dead reckoning: constant velocity and constant body rates.

    A stand-in for a sample the link lost, so that the control loop still takes its step
    on time: the controller's model of its own commands in flight advances one period per
    step, so a skipped step would leave it a period behind the rotors.  Meant for gaps of a
    few control periods (the vehicle's state changes little in 10-30 ms)."""
    st = sample.state
    if not (math.isfinite(dt_s) and dt_s >= 0.0):
        raise ValueError(f"dt_s = {dt_s!r} is out of range (allowed: finite and >= 0 s)")
    pos = tuple(p + v * dt_s for p, v in zip(st.pos_ned_m, st.vel_ned_m_s))
    q = quat_multiply(st.quat_wxyz, quat_from_rotvec(tuple(w * dt_s for w in st.omega_frd_rad_s)))
    n = math.sqrt(sum(c * c for c in q))
    q = tuple(c / n for c in q)
    t = sample.time_s + dt_s
    return Sample(t, int(round(t * 1e6)), VehicleState(pos, st.vel_ned_m_s, q, st.omega_frd_rad_s))  # type: ignore[arg-type]
