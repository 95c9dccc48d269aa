"""Ground contact and touchdown classification, shared by the offline runner and the SITL.

First ground contact after flight is the touchdown.  It is ``landed`` when the
vertical speed is at most 1.0 m/s and the tilt at most 30 deg at contact, and
``crashed`` otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from failsafe.model.airframe import Airframe
from failsafe.model.rotation import quat_to_rotmat
from sitl.model.physics import X_POS, X_QUAT

LANDED_MAX_VERTICAL_SPEED_M_S = 1.0
LANDED_MAX_TILT_DEG = 30.0


@dataclass(frozen=True)
class Touchdown:
    t_s: float
    vertical_speed_m_s: float
    tilt_deg: float
    pos_ned_m: tuple[float, float, float]
    outcome: str  # "landed" | "crashed"


def classify_touchdown(vertical_speed_m_s: float, tilt_deg_: float) -> str:
    ok = vertical_speed_m_s <= LANDED_MAX_VERTICAL_SPEED_M_S and tilt_deg_ <= LANDED_MAX_TILT_DEG
    return "landed" if ok else "crashed"


def lowest_point_down_m(x: np.ndarray, airframe: Airframe) -> float:
    """Down coordinate (NED z) of the lowest landing-gear point or the CoM."""
    r = quat_to_rotmat(x[X_QUAT : X_QUAT + 4])
    z = float(x[X_POS + 2])
    deepest = z
    h = airframe.landing_gear_height_m
    for m in airframe.motors:
        bx, by, _ = m.pos_frd_m
        deepest = max(deepest, z + r[6] * bx + r[7] * by + r[8] * h)
    return deepest


def gear_contact(x: np.ndarray, airframe: Airframe, ground_down_m: float) -> bool:
    """True once any landing-gear point (or the CoM) reaches the ground plane."""
    return lowest_point_down_m(x, airframe) >= ground_down_m
