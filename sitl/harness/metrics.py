"""Tracking figures of a flight record, shared by the offline and the loopback reports, and
the landing acceptance of the real-firmware runners (ArduPilot and PX4).

Tracking figures cover the plan up to ``plan_end_s`` (the paper's run); the descent
onto the ground after it has its own key.  "after 1 s" counts from ``start_s``, the
first controller step.
"""

from __future__ import annotations

import math

import numpy as np

from failsafe.model.record import FlightRecord
from failsafe.model.rotation import tilt_deg
from failsafe.model.units import RAD_S_TO_RPM

NAN = float("nan")
STEADY_WINDOW_S = 5.0  # s, the steady yaw rate is the mean over the plan's last 5 s


def _max(v) -> float:
    return float(np.max(v)) if len(v) else NAN


def tracking_metrics(record: FlightRecord, plan_end_s: float, settle: bool = True) -> dict:
    a = record.arrays()
    t = a["t_s"]
    if not len(t):
        return {k: NAN for k in KEYS} | {"saturated_steps": 0}
    err = np.linalg.norm(a["ref_pos_ned_m"] - a["pos_ned_m"], axis=1)
    tracked = t <= plan_end_s
    after = tracked & (t >= t[0] + 1.0)
    running = [m - 1 for m in record.running_motors]
    rpm = a["motor_cmd_rad_s"][after][:, running] * RAD_S_TO_RPM
    yaw = a["yaw_rate_rad_s"]
    steady_win = tracked & (t >= plan_end_s - STEADY_WINDOW_S)
    steady = float(np.mean(yaw[steady_win])) if steady_win.any() else NAN
    settling, settled = NAN, None
    if settle and math.isfinite(steady):
        outside = np.nonzero((np.abs(yaw - steady) > 0.02 * abs(steady)) & tracked)[0]
        if not len(outside):
            settling, settled = 0.0, True
        elif t[outside[-1]] < plan_end_s - STEADY_WINDOW_S:
            settling, settled = float(t[outside[-1] + 1] - t[0]), True
        else:  # still leaving the band in the window the steady rate is taken over: it never settles
            settling, settled = None, False
    return {
        "max_position_error_m": _max(err[tracked]),
        "rms_position_error_m": float(np.sqrt(np.mean(err[tracked] ** 2))) if tracked.any() else NAN,
        "max_position_error_after_1s_m": _max(err[after]),
        "max_abs_attitude_error_after_1s_deg": _max(np.degrees(np.abs(a["attitude_error_rad"][after]))),
        "max_abs_uncontrolled_angle_deg": _max(np.degrees(np.abs(a["uncontrolled_angle_rad"][tracked]))),
        "steady_yaw_rate_rad_s": steady,
        "yaw_rate_settling_s": settling,
        "yaw_rate_settled": settled,
        "motor_speed_rpm_min": float(np.min(rpm)) if rpm.size else NAN,
        "motor_speed_rpm_max": float(np.max(rpm)) if rpm.size else NAN,
        "saturated_steps": int(np.sum(a["saturated"])),
        "max_position_error_descent_m": _max(err[~tracked]),
    }


KEYS = (
    "max_position_error_m", "rms_position_error_m", "max_position_error_after_1s_m", "max_abs_attitude_error_after_1s_deg",
    "max_abs_uncontrolled_angle_deg", "steady_yaw_rate_rad_s", "yaw_rate_settling_s", "motor_speed_rpm_min",
    "motor_speed_rpm_max", "max_position_error_descent_m",
)  # fmt: skip


def touchdown_figures(td: dict, site_ned_m, failure_sim_s: float | None) -> dict:
    """A real-firmware runner's figures of the first touchdown ``td`` after the failure (one of the
    simulator status's ``touchdowns``), ``site_ned_m`` where the motor failed."""
    return {
        "touchdown_speed_m_s": abs(td["vertical_speed_m_s"]),
        "touchdown_tilt_deg": td["tilt_deg"],
        "touchdown_outcome": td["outcome"],
        "touchdown_distance_m": math.dist(td["pos_ned_m"][:2], site_ned_m[:2]),
        "descent_s": td["t_s"] - (td["t_s"] if failure_sim_s is None else failure_sim_s),
    }


def moved_site(site_ned_m, events) -> tuple:
    """The landing site the daemon flew to: ``site_ned_m`` (where the motor failed, in the physics' frame) moved by
    however far its last ``replanned`` site is from its first ``planned`` one (both in the autopilot's local NED
    frame: a shift, no rotation, against the physics' own)."""
    planned = next((e for e in events if e.get("event") == "planned"), None)
    replanned = [e for e in events if e.get("event") == "replanned"]
    if planned is None or not replanned:
        return tuple(site_ned_m)
    d = [b - a for a, b in zip(planned["site_ned_m"][:2], replanned[-1]["site_ned_m"][:2])]
    return (site_ned_m[0] + d[0], site_ned_m[1] + d[1], *site_ned_m[2:])


def judge_landing(out: dict, status: dict, touchdowns_before: int, motor: int) -> None:
    """Complete a runner's figures ``out`` with the vehicle at rest (``status``: the simulator's, after
    the daemon is done; ``touchdowns_before``: its touchdowns before the failure): the bounces after
    the first touchdown, the tilt at rest, and the acceptance ``ok``."""
    out["bounces"] = len(status["touchdowns"][touchdowns_before + 1 :])
    out["rest_tilt_deg"] = rest_tilt_deg(status)
    out["ok"] = landing_accepted(out, motor)


def landing_accepted(out: dict, motor: int) -> bool:
    """Issues 9 and 13's landing acceptance: the failed motor named, a touchdown at <= 0.5 m/s,
    <= 0.5 m from the site and <= 30 deg of tilt, and the vehicle still upright (<= 30 deg) at rest
    after the daemon is done: a birotor that touches down well and then hops on and flips is a crash
    (the ArduPilot and the PX4 runners)."""
    return bool(out["touchdown_speed_m_s"] <= 0.5 and out["touchdown_distance_m"] <= 0.5 and out["touchdown_tilt_deg"] <= 30.0
                and out["detected_motor"] == motor and out["rest_tilt_deg"] <= 30.0)  # fmt: skip


def rest_tilt_deg(status: dict) -> float:
    """The physics' tilt (deg) from a simulator status (its ``quat_wxyz``)."""
    return float(tilt_deg(status["quat_wxyz"]))
