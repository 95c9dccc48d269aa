"""Start states: the vehicle at rest on the ground, or in flight.

Pure: numpy and math only.
"""

from __future__ import annotations

import math

import numpy as np

from failsafe.model.airframe import Airframe
from failsafe.model.rotation import quat_from_euler
from sitl.model.physics import Environment, State


def rest_down_m(airframe: Airframe, ground_down_m: float, contact_stiffness_n_m: float | None = None) -> float:
    """NED z (m) of the CoM at rest, level, on the ground at ``ground_down_m``: the gear on the ground,
    sunk by the static penetration of its four contact springs (default: the Environment's stiffness)."""
    k = Environment.contact_stiffness_n_m if contact_stiffness_n_m is None else contact_stiffness_n_m
    return ground_down_m - airframe.landing_gear_height_m + airframe.mass_kg * airframe.gravity_m_s2 / (4 * k)


def resting_state(
    airframe: Airframe, ground_down_m: float, contact_stiffness_n_m: float, north_east_m=(0.0, 0.0), yaw_rad: float = 0.0
) -> State:
    """At rest, level, heading ``yaw_rad``, on the ground at ``ground_down_m`` (m, NED z) below ``north_east_m``."""
    z = rest_down_m(airframe, ground_down_m, contact_stiffness_n_m)
    return State.at_rest(pos_ned_m=(north_east_m[0], north_east_m[1], z), quat_wxyz=quat_from_euler(0.0, 0.0, yaw_rad))


def flying_state(pos_ned_m, vel_ned_m_s, euler_deg, omega_frd_rad_s, motor_speed_rad_s) -> State:
    """In flight: position (m, NED), velocity (m/s, NED), roll-pitch-yaw (deg), body rates (rad/s, FRD), rotor speeds (rad/s)."""
    q = quat_from_euler(*(math.radians(a) for a in euler_deg))
    return State(
        np.array(pos_ned_m, float),
        np.array(vel_ned_m_s, float),
        np.array(q, float),
        np.array(omega_frd_rad_s, float),
        np.array(motor_speed_rad_s, float),
    )
