"""Can this airframe fly, and land as a birotor after a motor failure? (pure)

Three checks, each against a limit that is data (``failsafe/data/flyability.toml``, every value
with its source):

* the healthy quad hovers within the motors' speed limit;
* the birotor's thrust-to-weight, 2 rho_u w_max^2 / (m g), leaves the margin the
  landing needs;
* the birotor's spin equilibrium, r = c m g / (rho_u F_oz), exists (yaw friction > 0)
  and is fast enough for the reduced-attitude loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from failsafe.model.airframe import Airframe
from failsafe.model.specs import load, spec


@dataclass(frozen=True)
class FlyabilityLimits:
    min_birotor_thrust_to_weight: float = spec(gt=1.0, le=10.0)
    min_steady_spin_rad_s: float = spec(ge=0.0, le=100.0, unit="rad/s")


def load_limits(path: str | Path) -> FlyabilityLimits:
    return load(FlyabilityLimits, path)


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    text: str  # what was measured against what, in words


def flyability(af: Airframe, limits: FlyabilityLimits) -> list[Check]:
    """Every check, passed or not, in the order a pilot would ask."""
    w_max = af.motor_speed_max_rad_s
    weight_n = af.mass_kg * af.gravity_m_s2
    wq = af.hover_motor_speed_quad_rad_s
    checks = [
        Check(
            "quad_hover",
            wq <= w_max,
            f"quad hover needs {wq:.0f} rad/s per motor, motor_speed_max_rad_s = {w_max:g}",
        )
    ]
    tw = 2.0 * af.thrust_coeff_n_s2 * w_max**2 / weight_n
    need = limits.min_birotor_thrust_to_weight
    checks.append(
        Check(
            "birotor_thrust_to_weight",
            tw >= need,
            f"birotor thrust-to-weight {tw:.3f}, needs >= {need:g}"
            + ("" if tw >= 1.0 else " (it cannot even carry its weight on two rotors)"),
        )
    )
    foz = af.body_friction_diag_n_m_s[2]
    if foz <= 0.0:
        checks.append(Check("spin_equilibrium", False, "no steady birotor spin: body_friction_diag_n_m_s[2] = 0"))
    else:
        r = af.drag_coeff_n_m_s2 * weight_n / (af.thrust_coeff_n_s2 * foz)
        lo = limits.min_steady_spin_rad_s
        checks.append(Check("spin_equilibrium", r >= lo, f"steady birotor spin {r:.2f} rad/s, needs >= {lo:g} rad/s"))
    return checks
