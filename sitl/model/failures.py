"""Motor failures as the physics sees them: each motor's health in the Plant.

A Plant's ``health[i]`` is (aerodynamic scale, speed limit in rad/s) of motor i+1: the
scale multiplies its thrust and drag torque (1 healthy, 0 propeller gone), the limit caps
its speed command.  A failure kind sets both:

  ``motor_off``       (0, 0): no thrust, no drag torque, the rotor spins down with the
                      motor's spin-down lag (the SITL vehicle's and the backends' motor off)
  ``propeller_loss``  (0, ratio x w_max): no thrust, no drag torque; the bare motor follows
                      its command, which :func:`motor_speed_commands` raises by the unloaded
                      speed ratio (the ESC drives an unloaded motor faster)
  ``undriven``        (1, 0): the ESC stops driving it and the propeller coasts down with the
                      spin-down lag, its thrust fading with its speed (the offline runner's and
                      the detector study's motor off)

Pure: numpy and math only.
"""

from __future__ import annotations

from collections.abc import Sequence

from sitl.model.physics import H_LIMIT, H_SCALE, N_MOTORS, X_MOTOR, Plant

MOTOR_OFF = "motor_off"
PROPELLER_LOSS = "propeller_loss"
UNDRIVEN = "undriven"
FAILURE_KINDS = (MOTOR_OFF, PROPELLER_LOSS, UNDRIVEN)


def motor_health(kind: str | None, w_max_rad_s: float, unloaded_speed_ratio: float = 1.0) -> tuple[float, float]:
    """(aerodynamic scale, speed limit rad/s) of a motor failed as ``kind`` (None: healthy)."""
    if kind is None:
        return 1.0, w_max_rad_s
    if kind == MOTOR_OFF:
        return 0.0, 0.0
    if kind == PROPELLER_LOSS:
        return 0.0, w_max_rad_s * unloaded_speed_ratio
    if kind == UNDRIVEN:
        return 1.0, 0.0
    raise ValueError(f"failure kind = {kind!r} is not known (allowed: None, {', '.join(FAILURE_KINDS)})")


def apply_health(plant: Plant, kinds: Sequence[str | None], unloaded_speed_ratio: float = 1.0,
                 thrust_scale: Sequence[float] = (1.0,) * N_MOTORS) -> None:  # fmt: skip
    """Set ``plant.health`` for the failure kind of each motor (index i = motor i+1; None: healthy), each
    motor's aerodynamic scale times ``thrust_scale`` (a chipped propeller or a weak motor: < 1).
    A lag-free airframe's rotors follow their limit at once."""
    if len(kinds) != N_MOTORS or len(thrust_scale) != N_MOTORS:
        raise ValueError(f"kinds has {len(kinds)} entries, thrust_scale {len(thrust_scale)} (allowed: {N_MOTORS}, one per motor)")
    if not unloaded_speed_ratio >= 1.0:
        raise ValueError(f"unloaded_speed_ratio = {unloaded_speed_ratio!r} is out of range (allowed: >= 1)")
    h = plant.health
    w_max = plant.airframe.motor_speed_max_rad_s
    for i, (kind, scale) in enumerate(zip(kinds, thrust_scale)):
        aero, h[i, H_LIMIT] = motor_health(kind, w_max, unloaded_speed_ratio)
        h[i, H_SCALE] = aero * scale
    if plant.airframe.motor_lag_free:
        x = plant.x
        for i in range(N_MOTORS):
            x[X_MOTOR + i] = min(x[X_MOTOR + i], h[i, H_LIMIT])


def motor_speed_commands(fractions, kinds: Sequence[str | None], w_max_rad_s: float, unloaded_speed_ratio: float) -> list[float]:
    """Rotor speed commands (rad/s) from output fractions of w_max: a motor whose propeller is
    lost is driven ``unloaded_speed_ratio`` times faster."""
    return [c * w_max_rad_s * (unloaded_speed_ratio if k == PROPELLER_LOSS else 1.0) for c, k in zip(fractions, kinds)]
