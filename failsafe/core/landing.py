"""The emergency-landing plan made at engagement (pure).

From the measured state (position *and* velocity) to the landing site with the
septic law, bounded in speed, descent rate and acceleration:

1. the approach: a septic from the moving start to ``approach_height_m`` above the
   site (``path = "line"``), or, for obstacle avoidance as in the paper's case C, a
   stop, a level semicircle to above the site and a vertical line down to it
   (``path = "semicircle"``);
2. a hold there (``hold_s``);
3. the touchdown descent: a septic line at ``touchdown_speed_m_s`` peak that aims
   ``touchdown_overshoot_m`` below first gear contact, so the gear meets the ground
   with a small, positive sink rate.

The site is the ground point below the vehicle at detection (``site = "below"``),
that point moved by ``offset_ne_m``, or ``site_ne_m`` (``"fixed"``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from failsafe.control.planner import (
    PEAK_ACCELERATION_FACTOR,
    PEAK_VELOCITY_FACTOR,
    Arc,
    Hold,
    Line,
    Plan,
    PlanError,
    Septic,
    brake_to_rest,
    plan_to_site,
)
from failsafe.core.settings import PlanningSettings


@dataclass(frozen=True)
class LandingPlan:
    plan: Plan
    site_ned_m: tuple[float, float, float]  # on the ground
    contact_down_m: float  # CoM down coordinate at first gear contact
    descent_start_s: float  # plan time at which the touchdown descent begins
    brake_s: float = 0.0  # the plan first brakes to rest for this long (a start faster than the bounds)
    brake_within_bound: bool = True  # False: the sink was too fast to stop above the approach height within the braking bound


def falling_behind(s: PlanningSettings, since_s: float, pos_ned_m, vel_ned_m_s, setpoint) -> bool:
    """``planning.replan_error_m`` from the setpoint and moving away from it, ``replan_interval_s`` after the
    last plan (or the last try)."""
    if s.replan_error_m <= 0.0 or since_s < s.replan_interval_s:
        return False
    dp = [a - b for a, b in zip(pos_ned_m, setpoint.pos_ned_m)]
    dv = [a - b for a, b in zip(vel_ned_m_s, setpoint.vel_ned_m_s)]
    return math.hypot(*dp) > s.replan_error_m and sum(a * b for a, b in zip(dp, dv)) > 0.0


def replan(s: PlanningSettings, t_s: float, origin_s: float, tried_s: float, pos_ned_m, vel_ned_m_s, setpoint,
           landing_gear_height_m: float) -> tuple[LandingPlan | None, float]:  # fmt: skip
    """``(plan, tried_s)`` at time ``t_s`` of a plan that began at ``origin_s``: a new plan from the vehicle's state
    when it is falling behind (:func:`falling_behind`, counted from the plan or the last try ``tried_s``): it cannot
    follow its plan (a plant heavier than its file, the thrust saturated), and tracking a plan it has fallen behind
    only drives it further.  None when not due, or when the new plan could not brake within its bound (sinking too
    fast for the height left): then the old plan's error keeps the thrust at its most, which is all there is, and
    ``tried_s`` is ``t_s``: it is tried again an interval later."""
    if not falling_behind(s, t_s - max(origin_s, tried_s), pos_ned_m, vel_ned_m_s, setpoint):
        return None, tried_s
    try:
        new = plan_landing(s, pos_ned_m, vel_ned_m_s, landing_gear_height_m)
    except PlanError:
        new = plan_landing(replace(s, path="line", site="below", duration_s=0.0), pos_ned_m, vel_ned_m_s, landing_gear_height_m)
    return (new, tried_s) if new.brake_within_bound else (None, t_s)


def rest_to_rest_duration(length_m: float, descent_m: float, s: PlanningSettings) -> float:
    """Shortest septic duration for a rest-to-rest move within the speed, descent and acceleration bounds."""
    if length_m <= 0.0:
        return 1.0
    t_speed = PEAK_VELOCITY_FACTOR * length_m / s.max_speed_m_s
    t_descent = PEAK_VELOCITY_FACTOR * max(descent_m, 0.0) / s.max_descent_rate_m_s
    t_acc = math.sqrt(PEAK_ACCELERATION_FACTOR * length_m / s.max_acceleration_m_s2)
    return max(t_speed, t_descent, t_acc, 1.0)


def site_for(s: PlanningSettings, pos_ned_m) -> tuple[float, float, float]:
    if s.site == "below":
        x, y = pos_ned_m[0], pos_ned_m[1]
    elif s.site == "offset":
        x, y = pos_ned_m[0] + s.offset_ne_m[0], pos_ned_m[1] + s.offset_ne_m[1]
    else:
        x, y = s.site_ne_m
    return (float(x), float(y), s.ground_down_m)


def plan_landing(s: PlanningSettings, pos_ned_m, vel_ned_m_s, landing_gear_height_m: float) -> LandingPlan:
    """The landing plan from the measured state; raises PlanError if no plan meets the bounds."""
    site = site_for(s, pos_ned_m)
    contact = s.ground_down_m - landing_gear_height_m
    pos = tuple(float(v) for v in pos_ned_m)
    vel = tuple(float(v) for v in vel_ned_m_s)
    # never climb to reach the approach height: a low vehicle approaches at its own height
    approach = (site[0], site[1], max(contact - s.approach_height_m, min(pos[2], contact - 0.05)))
    segments = []
    brake, brake_ok = None, True
    if s.path == "line":
        if s.duration_s > 0.0:
            seg = Septic(pos, vel, (0.0, 0.0, 0.0), approach, s.duration_s)
            if seg.peak_acceleration_m_s2() > s.max_acceleration_m_s2 * (1 + 1e-9):
                raise PlanError(
                    "peak acceleration [m/s^2]",
                    seg.peak_acceleration_m_s2(),
                    s.max_acceleration_m_s2,
                    f"planning.duration_s = {s.duration_s} s is too short for this start",
                )
            segments.append(seg)
        else:
            bounds = dict(
                max_speed_m_s=s.max_speed_m_s,
                max_descent_rate_m_s=s.max_descent_rate_m_s,
                max_acceleration_m_s2=s.max_acceleration_m_s2,
            )
            try:
                segments += plan_to_site(pos, vel, approach, **bounds).segments
            except PlanError:
                # faster than the bounds allow, sinking too fast, or too far for one septic within
                # 120 s: brake to rest first (never fails), then a rest-to-rest line of whatever
                # duration the bounds need (no cap), so that there is always a plan
                brake, brake_ok = brake_to_rest(
                    pos, vel, max_acceleration_m_s2=s.max_braking_acceleration_m_s2, floor_down_m=approach[2]
                )
                segments.append(brake)
                here = brake.end_ned_m
                if s.site == "below":  # land below where the braking ends, not back where it began
                    site = site_for(s, here)
                    approach = (site[0], site[1], approach[2])
                low = (approach[0], approach[1], max(approach[2], min(here[2], contact - 0.05)))
                if math.dist(here, low) > 1e-6:
                    horizontal = math.hypot(low[0] - here[0], low[1] - here[1])
                    t = rest_to_rest_duration(math.dist(here, low), low[2] - here[2], s)
                    t = max(t, PEAK_VELOCITY_FACTOR * horizontal / s.max_speed_m_s)
                    segments.append(Line(here, low, t))
    else:
        here = pos
        if math.hypot(*vel) > 0.05:
            # stop first: a septic from the moving start to rest where a braking ramp ends
            stop_t = max(1.0, 2.0 * math.hypot(*vel) / s.max_acceleration_m_s2)
            stop = tuple(p + 0.5 * v * stop_t for p, v in zip(pos, vel))
            segments.append(Septic(pos, vel, (0.0, 0.0, 0.0), stop, stop_t))
            here = stop
        above = (approach[0], approach[1], here[2])
        chord = math.dist(here, above)
        if chord > 1e-6:
            t_arc = s.duration_s or rest_to_rest_duration(math.pi * chord / 2.0, 0.0, s) * 1.2
            segments.append(Arc.semicircle(here, above, s.via_direction_ned, t_arc))
        drop = approach[2] - above[2]
        if abs(drop) > 1e-6:
            t_down = s.descent_duration_s or rest_to_rest_duration(abs(drop), drop, s)
            segments.append(Line(segments[-1].end_ned_m if segments else here, approach, t_down))
    end = segments[-1].end_ned_m
    if s.hold_s > 0.0:
        segments.append(Hold(end, s.hold_s))
    descent_start = sum(seg.duration_s for seg in segments)
    target = (end[0], end[1], contact + s.touchdown_overshoot_m)
    depth = target[2] - end[2]
    segments.append(Line(end, target, PEAK_VELOCITY_FACTOR * depth / s.touchdown_speed_m_s))
    braked = brake is not None
    limit = max(s.max_acceleration_m_s2, s.max_braking_acceleration_m_s2 if braked and brake_ok else 0.0)
    if braked and not brake_ok:
        limit = max(limit, brake.peak_acceleration_m_s2())
    plan = Plan(segments, max_acceleration_m_s2=limit * (1 + 1e-6))
    return LandingPlan(plan, site, contact, descent_start, brake.duration_s if braked else 0.0, brake_ok)
