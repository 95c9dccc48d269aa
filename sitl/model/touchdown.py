"""The ground: the vehicle's lift-off from it and its touchdown, shared by the offline
runner, the SITL vehicle and the firmware backends.

The vehicle is *airborne* once its lowest point (a landing-gear point under a motor, or the
CoM) has been more than ``AIRBORNE_CLEARANCE_M`` above the ground for ``AIRBORNE_MIN_S``;
its first ground contact after that is the *touchdown*.  A touchdown is ``landed`` when the
vertical speed is at most 1.0 m/s and the tilt at most 30 deg at contact (the state just
before it), and ``crashed`` otherwise.  Pure: numpy and math only.
"""

from __future__ import annotations

from dataclasses import dataclass

from failsafe.model.airframe import Airframe
from failsafe.model.rotation import quat_to_rotmat, tilt_deg
from sitl.model.physics import X_POS, X_QUAT, X_VEL

LANDED_MAX_VERTICAL_SPEED_M_S = 1.0
LANDED_MAX_TILT_DEG = 30.0
AIRBORNE_CLEARANCE_M = 0.05  # m of clearance under the lowest point that counts as off the ground
AIRBORNE_MIN_S = 0.1  # s of that clearance before the vehicle counts as airborne


@dataclass(frozen=True)
class Touchdown:
    t_s: float
    vertical_speed_m_s: float
    tilt_deg: float
    pos_ned_m: tuple[float, float, float]
    outcome: str  # "landed" | "crashed"

    @classmethod
    def at(cls, t_s: float, x_before, x_now) -> Touchdown:
        """The touchdown at ``t_s``: speed and tilt of the state ``x_before`` contact, position of ``x_now``."""
        vz = float(x_before[X_VEL + 2])
        tilt = tilt_deg(x_before[X_QUAT : X_QUAT + 4])
        pos = tuple(float(v) for v in x_now[X_POS : X_POS + 3])
        return cls(t_s, vz, tilt, pos, classify_touchdown(vz, tilt))

    def as_dict(self) -> dict:
        """The report's form: t_s, outcome, vertical_speed_m_s, tilt_deg, pos_ned_m (a list)."""
        return {
            "t_s": self.t_s,
            "outcome": self.outcome,
            "vertical_speed_m_s": self.vertical_speed_m_s,
            "tilt_deg": self.tilt_deg,
            "pos_ned_m": list(self.pos_ned_m),
        }


def classify_touchdown(vertical_speed_m_s: float, tilt_deg_: float) -> str:
    ok = vertical_speed_m_s <= LANDED_MAX_VERTICAL_SPEED_M_S and tilt_deg_ <= LANDED_MAX_TILT_DEG
    return "landed" if ok else "crashed"


class Ground:
    """The ground plane at ``ground_down_m`` (m, NED z) under an airframe's landing gear."""

    def __init__(self, airframe: Airframe, ground_down_m: float):
        self.ground_down_m = ground_down_m
        self.gear_xy_m = tuple((m.pos_frd_m[0], m.pos_frd_m[1]) for m in airframe.motors)
        self.gear_height_m = airframe.landing_gear_height_m

    def lowest_down_m(self, x) -> float:
        """NED z of the lowest landing-gear point or the CoM of state ``x`` (an array or a list)."""
        r = quat_to_rotmat(x[X_QUAT : X_QUAT + 4])
        z = float(x[X_POS + 2])
        deepest = z
        h = self.gear_height_m
        for bx, by in self.gear_xy_m:
            deepest = max(deepest, z + r[6] * bx + r[7] * by + r[8] * h)
        return deepest

    def clearance_m(self, x) -> float:
        """Height of the lowest point above the ground (m; negative: in contact, sunk)."""
        return self.ground_down_m - self.lowest_down_m(x)

    def contact(self, x) -> bool:
        """True once any landing-gear point (or the CoM) reaches the ground plane."""
        return self.lowest_down_m(x) >= self.ground_down_m


class AirborneTracker:
    """Whether the vehicle is airborne: :meth:`lift_off` while on the ground, :meth:`touched_down` in the air."""

    def __init__(self, ground: Ground, airborne: bool = False):
        self.ground = ground
        self.airborne = airborne
        self.clear_time_s = 0.0

    def lift_off(self, x, dt_s: float) -> None:
        """On the ground, ``dt_s`` seconds have passed up to state ``x``: airborne after enough clearance."""
        if self.ground.clearance_m(x) > AIRBORNE_CLEARANCE_M:
            self.clear_time_s += dt_s
            if self.clear_time_s >= AIRBORNE_MIN_S:
                self.airborne = True
        else:
            self.clear_time_s = 0.0

    def touched_down(self, x) -> bool:
        """In the air, state ``x`` is in ground contact: that is the touchdown (the vehicle is on the ground again)."""
        if self.airborne and self.ground.contact(x):
            self.airborne = False
            self.clear_time_s = 0.0
            return True
        return False
