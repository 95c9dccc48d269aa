"""The airframe description shared by the daemon and the SITL.

Geometry is data: each motor has a position angle, an arm length and a spin
direction.  The opposite motor, the thrust/torque allocation, the sign of each
rotor's drag torque and the rotor angular momentum are derived from it.

Frames: body FRD (x forward, y right, z down).  A motor's ``angle_deg`` is
measured from +x towards +y, i.e. clockwise seen from above.  ``spin`` is the
propeller's sense of rotation seen from above.  A ``ccw`` rotor spins about -z
(up) and its drag reaction on the body is ``+c w^2`` about +z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

from failsafe.model.specs import ConfigError, load, spec


@dataclass(frozen=True)
class Motor:
    number: int = spec(ge=1, le=8)
    angle_deg: float = spec(ge=-360.0, le=360.0, unit="deg")
    arm_length_m: float = spec(gt=0.0, le=5.0, unit="m")
    spin: str = spec(choices=("cw", "ccw"))

    @property
    def spin_sign(self) -> int:
        """+1 if the rotor's angular velocity points along +z_body (cw seen from above)."""
        return 1 if self.spin == "cw" else -1

    @property
    def pos_frd_m(self) -> tuple[float, float, float]:
        a = math.radians(self.angle_deg)
        return (self.arm_length_m * math.cos(a), self.arm_length_m * math.sin(a), 0.0)


@dataclass(frozen=True)
class Birotor:
    """The two motors left running once a motor and its opposite are off.

    The arm frame A is the body frame turned about z by ``arm_angle_rad`` so that
    x_A points at ``plus_motor``.  In frame A the paper's equations hold as printed:
    the controlled angle is the pitch about y_A and tau_y = kT (x+ w+^2 + x- w-^2).
    """

    failed_motor: int
    off_motors: tuple[int, int]
    plus_motor: int
    minus_motor: int
    arm_angle_rad: float
    plus_x_m: float
    minus_x_m: float
    spin_sign: int


@dataclass(frozen=True)
class Airframe:
    name: str = spec()
    mass_kg: float = spec(gt=0.0, le=100.0, unit="kg")
    inertia_diag_kg_m2: tuple[float, ...] = spec(gt=0.0, le=100.0, length=3, unit="kg m^2")
    thrust_coeff_n_s2: float = spec(gt=0.0, le=1.0, unit="N s^2/rad^2")
    drag_coeff_n_m_s2: float = spec(ge=0.0, le=1.0, unit="N m s^2/rad^2")
    rotor_inertia_kg_m2: float = spec(ge=0.0, le=1.0, unit="kg m^2")
    motor_speed_max_rad_s: float = spec(gt=0.0, le=10000.0, unit="rad/s")
    # first-order motor lag, spin-up and spin-down (ESCs without active braking coast down slower)
    motor_time_constant_up_s: float = spec(ge=0.0, le=1.0, unit="s")
    motor_time_constant_down_s: float = spec(ge=0.0, le=1.0, unit="s")
    body_friction_diag_n_m_s: tuple[float, ...] = spec(ge=0.0, le=10.0, length=3, unit="N m s/rad")
    gravity_m_s2: float = spec(gt=0.0, le=30.0, unit="m/s^2")
    landing_gear_height_m: float = spec(ge=0.0, le=2.0, unit="m")
    motors: tuple[Motor, ...] = spec(length=4)

    def _validate(self, source: str, prefix: str) -> None:
        numbers = sorted(m.number for m in self.motors)
        if numbers != [1, 2, 3, 4]:
            raise ConfigError(
                source, prefix + "motors", numbers, "motor numbers 1, 2, 3, 4 once each", "is not a set of four motors"
            )
        up, down = self.motor_time_constant_up_s, self.motor_time_constant_down_s
        if (up == 0.0) != (down == 0.0):
            raise ConfigError(
                source,
                prefix + "motor_time_constant_down_s",
                down,
                f"0 together with motor_time_constant_up_s = {up} (no lag), or both > 0",
                "makes the motor lag half instant",
            )
        for m in self.motors:
            opp = self._opposite_of(m)
            if opp is None:
                raise ConfigError(
                    source,
                    f"{prefix}motors[{self.motors.index(m)}].angle_deg",
                    m.angle_deg,
                    "a motor with another motor 180 deg opposite",
                    "has no opposite motor",
                )
            if opp.spin != m.spin:
                raise ConfigError(
                    source,
                    f"{prefix}motors[{self.motors.index(m)}].spin",
                    m.spin,
                    f"the same spin as its opposite motor {opp.number} ({opp.spin})",
                    "differs from its opposite motor",
                )

    def _opposite_of(self, m: Motor) -> Motor | None:
        for o in self.motors:
            diff = (o.angle_deg - m.angle_deg) % 360.0
            if o is not m and abs(diff - 180.0) < 1e-6:
                return o
        return None

    def motor(self, number: int) -> Motor:
        for m in self.motors:
            if m.number == number:
                return m
        raise ValueError(f"motor number {number!r} is out of range (allowed: 1..{len(self.motors)})")

    def opposite(self, number: int) -> int:
        opp = self._opposite_of(self.motor(number))
        assert opp is not None  # guaranteed by _validate
        return opp.number

    @cached_property
    def motors_by_number(self) -> tuple[Motor, ...]:
        """Motors sorted by number: index i is motor i+1."""
        return tuple(sorted(self.motors, key=lambda m: m.number))

    @property
    def motor_lag_free(self) -> bool:
        """True when the motors follow their command at once (the paper's model)."""
        return self.motor_time_constant_up_s == 0.0

    @property
    def motor_time_constant_mean_s(self) -> float:
        """The mean of the spin-up and spin-down constants: a differential command moves one rotor
        up and the other down, so the pair's torque lags by about this much."""
        return 0.5 * (self.motor_time_constant_up_s + self.motor_time_constant_down_s)

    @cached_property
    def hover_motor_speed_quad_rad_s(self) -> float:
        return math.sqrt(self.mass_kg * self.gravity_m_s2 / (4.0 * self.thrust_coeff_n_s2))

    @cached_property
    def hover_motor_speed_birotor_rad_s(self) -> float:
        return math.sqrt(self.mass_kg * self.gravity_m_s2 / (2.0 * self.thrust_coeff_n_s2))

    def birotor(self, failed_motor: int) -> Birotor:
        """The birotor left when ``failed_motor`` (1-based) and its opposite are off."""
        failed = self.motor(failed_motor)
        opp = self.opposite(failed.number)
        running = [m for m in self.motors_by_number if m.number not in (failed.number, opp)]
        a, b = running
        # x_A points at the running motor whose angle lies in [0, 180) deg.
        plus = a if (a.angle_deg % 360.0) < 180.0 else b
        minus = b if plus is a else a
        beta = math.radians(plus.angle_deg % 360.0)
        return Birotor(
            failed_motor=failed.number,
            off_motors=(failed.number, opp),
            plus_motor=plus.number,
            minus_motor=minus.number,
            arm_angle_rad=beta,
            plus_x_m=plus.arm_length_m,
            minus_x_m=-minus.arm_length_m,
            spin_sign=plus.spin_sign,
        )


def arm_inertia(airframe: Airframe, birotor: Birotor):
    """Inertia in the arm frame, J_A = Rz(beta)^T I Rz(beta), and its inverse (row-major)."""
    ix, iy, iz = airframe.inertia_diag_kg_m2
    cb, sb = math.cos(birotor.arm_angle_rad), math.sin(birotor.arm_angle_rad)
    jxx = ix * cb * cb + iy * sb * sb
    jyy = ix * sb * sb + iy * cb * cb
    jxy = (iy - ix) * sb * cb
    det = jxx * jyy - jxy * jxy
    j = (jxx, jxy, 0.0, jxy, jyy, 0.0, 0.0, 0.0, iz)
    jinv = (jyy / det, -jxy / det, 0.0, -jxy / det, jxx / det, 0.0, 0.0, 0.0, 1.0 / iz)
    return j, jinv


def load_airframe(path: str | Path) -> Airframe:
    return load(Airframe, path)
