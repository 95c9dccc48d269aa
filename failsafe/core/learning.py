"""What the daemon learns of the vehicle while it monitors a healthy flight (pure).

The hover thrust: the airframe file predicts each rotor's thrust from the autopilot's commanded outputs
(through its motor lag: the model detector's own rotor model, failsafe/core/model_detector.py), and the
accelerometer measures the body-z specific force the real thrust gives the real mass.  Their ratio,

    hover_thrust_scale = T_file(outputs) / (m_file * -f_z,measured),

is 1 for a vehicle that is its file, 1.12 for one 12 % heavier (its autopilot commands 12 % more thrust
than the file says the weight needs) and 1 / 0.88 = 1.14 for propellers that give 12 % less thrust than
the file's coefficient: either way the birotor needs that much more of the file's thrust per newton of
weight.  It is estimated as PX4's hover-thrust estimator does (mc_hover_thrust_estimator: a scalar Kalman
filter on the hover thrust with a random-walk process and the vertical acceleration as its measurement),
here in the linear form ``y = H s + v`` with ``y`` the file's predicted thrust (N), ``H = m_file * -f_z``
and ``v`` the accelerometer's noise times the file's mass.  The specific force along body z needs no
attitude (an accelerometer does not see gravity), so manoeuvres are measurements too.

The birotor loop is designed on :func:`adapted_airframe` (the file's mass times the scale: the thrust the
rotors must give per unit of acceleration), so that its feed-forward thrust, its plan and its pair monitor
are right for the vehicle that flies.  Time comes from the samples.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from failsafe.core.model_detector import ModelDetectorState
from failsafe.core.settings import LearningSettings
from failsafe.model.airframe import Airframe


@dataclass(frozen=True)
class HoverThrustEstimate:
    scale: float  # the file's predicted thrust over the thrust the file's mass needs (1: the vehicle is its file)
    sd: float  # its standard deviation
    judged_s: float  # seconds of samples it has taken
    samples: int


class HoverThrustEstimator:
    """Scalar Kalman filter of :data:`hover_thrust_scale` (module doc)."""

    def __init__(self, settings: LearningSettings, airframe: Airframe):
        self.s = settings
        self.mass_kg = airframe.mass_kg
        self._r = (airframe.mass_kg * settings.specific_force_sd_m_s2) ** 2  # the measurement's variance, N^2
        self.reset()

    def reset(self) -> None:
        self.scale = 1.0
        self.var = self.s.hover_thrust_prior_sd**2
        self.judged_s = 0.0
        self.samples = 0

    def update(self, dt_s: float, thrust_file_n: float, specific_force_z_m_s2: float) -> bool:
        """One judged IMU interval of ``dt_s``: the file's thrust from the outputs over it (N) and the measured
        body-z specific force (m/s^2, FRD: negative in hover).  False (not taken) for a sample outside the
        estimator's range: non-finite, a thrust or specific force below ``min_specific_force_m_s2``."""
        if not (math.isfinite(dt_s) and math.isfinite(thrust_file_n) and math.isfinite(specific_force_z_m_s2)) or dt_s <= 0.0:
            return False
        fz = -specific_force_z_m_s2
        if fz < self.s.min_specific_force_m_s2 or thrust_file_n <= 0.0:
            return False
        var = self.var + self.s.hover_thrust_process_sd_per_sqrt_s**2 * dt_s
        h = self.mass_kg * fz
        innovation = thrust_file_n - h * self.scale
        s = h * h * var + self._r
        if innovation * innovation > self.s.gate_sd**2 * s:
            return False  # a jolt (a landing gear's touch, a gust's shock): not a thrust measurement
        k = var * h / s
        self.scale += k * innovation
        self.var = var * (1.0 - k * h)
        self.judged_s += dt_s
        self.samples += 1
        return True

    def update_from(self, state: ModelDetectorState, time_s: float) -> bool:
        """The model detector's judgement of the IMU sample at ``time_s`` (:meth:`update` when it judged that one)."""
        return state.time_s == time_s and state.judged and self.update(state.dt_s, state.thrust_n, state.specific_force_z_m_s2)

    def estimate(self) -> HoverThrustEstimate:
        return HoverThrustEstimate(self.scale, math.sqrt(self.var), self.judged_s, self.samples)


def adapted_airframe(airframe: Airframe, hover_thrust_scale: float) -> Airframe:
    """The airframe the birotor loop is designed on: the file's, with the mass the rotors must carry."""
    if hover_thrust_scale == 1.0:
        return airframe
    return dataclasses.replace(airframe, mass_kg=airframe.mass_kg * hover_thrust_scale)


@dataclass
class Learner:
    """When the estimate is worth telling and designing for (the policy's part, pure).

    ``learned(designed_for)`` gives the estimate once it has ``min_judged_s`` behind it and whenever it has moved
    more than ``redesign_sd`` of its standard deviation (and ``redesign_min_change``) from ``designed_for``, the
    scale the loop is designed on now."""

    settings: LearningSettings
    estimator: HoverThrustEstimator
    told: bool = False  # the first estimate is given once it is judged long enough

    def learned(self, designed_for: float = 1.0) -> HoverThrustEstimate | None:
        e = self.estimator.estimate()
        s = self.settings
        if e.judged_s < s.min_judged_s:
            return None
        lo, hi = s.scale_range
        scale = min(max(e.scale, lo), hi)
        moved = abs(scale - designed_for)
        if self.told and (moved <= s.redesign_sd * e.sd or moved < s.redesign_min_change):
            return None
        self.told = True
        return HoverThrustEstimate(scale, e.sd, e.judged_s, e.samples)
