"""The plant the physics flies against the model the controller (or the detector) is designed
on: model-mismatch studies scale its mass, inertia, thrust and drag coefficients and give its
motors their own lag.

Pure: dataclasses only.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from failsafe.model.airframe import Airframe
from failsafe.model.specs import ConfigError, spec


@dataclass(frozen=True)
class Mismatch:
    """``[mismatch]`` of a scenario: plant parameters relative to the controller's model."""

    mass_scale: float = spec(gt=0.1, le=10.0, default=1.0)
    inertia_scale: tuple[float, ...] = spec(length=3, gt=0.1, le=10.0, default=(1.0, 1.0, 1.0))
    # the rotors' thrust and drag-torque coefficients over the file's (a propeller the file does not describe)
    thrust_coeff_scale: float = spec(gt=0.1, le=10.0, default=1.0)
    drag_coeff_scale: float = spec(gt=0.1, le=10.0, default=1.0)
    # the plant's motor lag, when it differs from the model's (down defaults to up)
    motor_time_constant_up_s: float | None = spec(ge=0.0, le=1.0, unit="s", default=None)
    motor_time_constant_down_s: float | None = spec(ge=0.0, le=1.0, unit="s", default=None)

    def _validate(self, source: str, prefix: str) -> None:
        if self.motor_time_constant_down_s is not None and self.motor_time_constant_up_s is None:
            raise ConfigError(
                source,
                prefix + "motor_time_constant_down_s",
                self.motor_time_constant_down_s,
                f"only with {prefix}motor_time_constant_up_s",
                "is given alone",
            )

    def plant_airframe(self, model: Airframe) -> Airframe:
        """The airframe the physics flies: ``model`` with this mismatch."""
        changes = {
            "mass_kg": model.mass_kg * self.mass_scale,
            "inertia_diag_kg_m2": tuple(i * s for i, s in zip(model.inertia_diag_kg_m2, self.inertia_scale)),
            "thrust_coeff_n_s2": model.thrust_coeff_n_s2 * self.thrust_coeff_scale,
            "drag_coeff_n_m_s2": model.drag_coeff_n_m_s2 * self.drag_coeff_scale,
        }
        up, down = self.motor_time_constant_up_s, self.motor_time_constant_down_s
        if up is not None:
            changes["motor_time_constant_up_s"] = up
            changes["motor_time_constant_down_s"] = up if down is None else down
        elif down is not None:
            raise ValueError("mismatch.motor_time_constant_down_s needs mismatch.motor_time_constant_up_s too")
        return dataclasses.replace(model, **changes)
