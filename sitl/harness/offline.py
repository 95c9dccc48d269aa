"""Offline scenario runner: physics, planner and controller in one process, no sockets.

The controller runs every ``control_period_s`` on a noisy measurement and its
motor command is held (zero-order hold) over the physics steps in between.
After the plan, the vehicle descends onto the ground at the landing site; at the
first ground contact the touchdown is classified, the thrust is ramped down and
the motors stop.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from functools import lru_cache
from pathlib import Path

import numpy as np

from failsafe.control.controllers import VehicleState, make_controller
from failsafe.control.planner import PEAK_VELOCITY_FACTOR, Line, Plan
from failsafe.core.landing import replan
from failsafe.core.learning import adapted_airframe
from failsafe.model.airframe import Airframe
from failsafe.model.record import FlightRecord
from failsafe.model.resources import data_file
from failsafe.model.rotation import tilt_deg
from failsafe.model.specs import ConfigError
from sitl.harness.metrics import tracking_metrics
from sitl.harness.scenario import Scenario
from sitl.model.config import load_sitl_config
from sitl.model.failures import MOTOR_OFF, UNDRIVEN, apply_health
from sitl.model.physics import H_LIMIT, X_OMEGA, X_POS, X_QUAT, X_VEL, Plant
from sitl.model.sensors import WhiteNoise
from sitl.model.start import flying_state
from sitl.model.touchdown import Ground, Touchdown
from sitl.model.wind import Wind
from sitl.vehicle.autopilot import Autopilot, Measurement

SITL_CONFIG = data_file("sitl", "sitl.toml")
DIVERGED_TILT_DEG = 179.0
DIVERGED_POSITION_ERROR_M = 10.0
TIMEOUT_MARGIN_S = 10.0


def plant_airframe(model: Airframe, sc: Scenario) -> Airframe:
    """The airframe the physics flies: the controller's model with the scenario's [mismatch]."""
    return sc.mismatch.plant_airframe(model)


def plant_model(plant_af: Airframe) -> Airframe:
    """The plant as a perfect model the loop can be designed on: the reduced-attitude design takes a symmetric
    roll/pitch inertia (failsafe.control.design.arm_inertia_diag), so a plant's unequal Ix and Iy are given as
    their mean."""
    ix, iy, iz = plant_af.inertia_diag_kg_m2
    if ix == iy:
        return plant_af
    m = 0.5 * (ix + iy)
    return dataclasses.replace(plant_af, inertia_diag_kg_m2=(m, m, iz))


def _sitl_config(path: Path):
    """sitl/data/sitl.toml, read again only when the file changes (a campaign flies thousands of runs)."""
    return _sitl_config_at(str(path), path.stat().st_mtime_ns)


@lru_cache(maxsize=4)
def _sitl_config_at(path: str, _mtime_ns: int):
    return load_sitl_config(path)


class Sensor:
    """Truth plus white noise per channel (the scenario's [noise], seeded from its seed)."""

    def __init__(self, sc: Scenario):
        self.noise = WhiteNoise(sc.noise.layout(), np.random.default_rng(sc.seed))

    def measure(self, x: np.ndarray) -> VehicleState:
        n = self.noise.draw()
        return VehicleState(
            n.add("pos", x[X_POS : X_POS + 3]),
            n.add("vel", x[X_VEL : X_VEL + 3]),
            n.turn("att", x[X_QUAT : X_QUAT + 4]),
            n.add("omega", x[X_OMEGA : X_OMEGA + 3]),
        )


def landing_descent(site_ned_m, airframe: Airframe, sc: Scenario) -> Line:
    """From the end of the plan down to ``overshoot_m`` below first gear contact."""
    td = sc.touchdown
    contact_z = td.ground_down_m - airframe.landing_gear_height_m
    target = (site_ned_m[0], site_ned_m[1], contact_z + td.overshoot_m)
    depth = target[2] - site_ned_m[2]
    if depth <= 0.0:
        raise ValueError(
            f"touchdown.ground_down_m = {td.ground_down_m} puts the ground above the plan's end "
            f"(z = {site_ned_m[2]:.3f} m NED); allowed: below it"
        )
    duration = PEAK_VELOCITY_FACTOR * depth / td.descent_speed_m_s
    return Line(tuple(site_ned_m), target, duration)


def run_offline(sc: Scenario, controller_hook=None, stop_at_s: float | None = None, observe=None) -> tuple[dict, FlightRecord]:
    """Fly ``sc`` offline; return the report dict and the flight record.

    ``controller_hook(controller)`` returns the controller to fly instead (a wrapper around the
    scenario's); ``stop_at_s`` ends the flight at that sim time (the outcome is then ``timeout``
    unless it touched down before); ``observe(t_s, x)`` receives a copy of the plant's state
    vector at every control period in the air, before that period's command (``sitl bound``
    starts from the state at the engagement)."""
    wall0 = time.perf_counter()
    file_af = sc.load_airframe()
    plant_af = plant_airframe(file_af, sc)
    # the loop and the plan are designed on what the daemon knows: the file with what it learned, or the plant
    model = plant_model(plant_af) if sc.design_model == "plant" else adapted_airframe(file_af, sc.learned_hover_thrust_scale)
    gains = sc.load_gains()
    dt_c = sc.control_period_s
    n_sub = int(round(dt_c / sc.physics_dt_s))
    ac = sc.actuation
    controller = make_controller(sc.controller, model, sc.failed_motor, gains, dt_c, ac.loop_delay_s)
    if controller_hook is not None:
        controller = controller_hook(controller)
    birotor = model.birotor(sc.failed_motor)
    second = sc.start.second_failed_motor
    if second is not None and second != model.opposite(sc.failed_motor):
        raise ConfigError(sc.name, "start.second_failed_motor", second,
                          f"{model.opposite(sc.failed_motor)} offline (motor {sc.failed_motor}'s opposite)",
                          "is on the flying pair: that is the daemon's to judge (loopback.second_failed_motor)")  # fmt: skip
    planning = None  # the daemon's planning settings: it plans again when the vehicle falls behind
    if sc.plan_source == "daemon":
        lp = sc.daemon_plan(model)
        full = lp.plan  # it ends with the daemon's own touchdown descent
        plan = Plan(full.segments[:-1])  # the tracked part: up to the touchdown descent
        site = lp.site_ned_m
        planning, descent_start_s = sc.daemon_planning(), lp.descent_start_s
    else:
        plan = sc.build_plan()
        site = plan.end_ned_m
        full = Plan(plan.segments + [landing_descent(site, plant_af, sc)])

    st = sc.start
    w_hover = file_af.hover_motor_speed_birotor_rad_s
    motors0 = [0.0] * 4
    if st.reaction_delay_s > 0.0:
        # healthy hover before the failure: three motors at the quad hover command
        wq = file_af.hover_motor_speed_quad_rad_s
        motors0 = [wq] * 4
        motors0[sc.failed_motor - 1] = 0.0
        coasting = st.failure_kind == "motor_off"
    else:
        motors0[birotor.plus_motor - 1] = w_hover
        motors0[birotor.minus_motor - 1] = w_hover
    autopilot = None
    if st.reaction_delay_s > 0.0 and st.reaction == "autopilot":
        autopilot = Autopilot(plant_af, _sitl_config(SITL_CONFIG).autopilot, dt_c)
        autopilot.armed, autopilot.mode = True, "hold"
        autopilot.hold_pos = tuple(float(v) for v in st.pos_ned_m)
        autopilot.yaw_sp = math.radians(st.euler_deg[2])
    state0 = flying_state(st.pos_ned_m, st.vel_ned_m_s, st.euler_deg, st.omega_frd_rad_s, motors0)
    ground = Ground(plant_af, sc.touchdown.ground_down_m)
    env = sc.wind.environment(ground.ground_down_m)
    if st.reaction_delay_s > 0.0 and coasting:
        state0.motor_speed_rad_s[sc.failed_motor - 1] = file_af.hover_motor_speed_quad_rad_s
    plant = Plant(plant_af, state0, gyroscopics=sc.gyroscopics, env=env, dt_s=sc.physics_dt_s)
    if st.reaction_delay_s > 0.0 and coasting:  # it coasts down with the spin-down lag
        apply_health(plant, [UNDRIVEN if i == sc.failed_motor - 1 else None for i in range(4)])
    gust_rng, link_rng = (np.random.default_rng(s) for s in np.random.SeedSequence([sc.seed, 1]).spawn(2))
    wind = Wind.from_config(sc.wind, gust_rng)  # gusts held over each control period
    jitter_sub = int(round(ac.command_jitter_s / sc.physics_dt_s))
    last_effect = 0
    sensor = Sensor(sc)
    record = FlightRecord(running_motors=(birotor.plus_motor, birotor.minus_motor), controller=sc.controller)

    t_end = full.duration_s + TIMEOUT_MARGIN_S
    if stop_at_s is not None:
        t_end = min(t_end, stop_at_s)
    n_steps = int(math.ceil(t_end / dt_c))
    delay_steps = int(round(st.reaction_delay_s / dt_c))
    touchdown: Touchdown | None = None
    outcome = "timeout"
    saturated_steps = 0
    max_sink_m = 0.0
    cmd = tuple(motors0)
    ramp_from: tuple | None = None
    settle_until = math.inf
    x = plant.x
    meas_delay_steps = int(round(ac.measurement_delay_s / dt_c))
    measurements: deque[VehicleState] = deque(maxlen=meas_delay_steps + 1)
    cmd_delay_sub = int(round(ac.command_delay_s / sc.physics_dt_s))
    in_flight: deque[tuple[int, tuple]] = deque()  # (physics step it takes effect, command)
    applied = tuple(motors0)
    loss = ac.loss_fraction

    plan_origin_s = st.reaction_delay_s  # sim time of the current plan's t = 0
    replans = 0
    replan_tried_s = -math.inf
    k = -1
    while k + 1 < n_steps:  # n_steps grows with a new plan
        k += 1
        t = k * dt_c
        xs = x.tolist()  # the state as Python floats, once per control period
        if touchdown is None:
            if ground.contact(xs):
                touchdown = Touchdown.at(t, xs, xs)
                outcome = touchdown.outcome
                settle_until = t + sc.touchdown.thrust_ramp_s + sc.touchdown.settle_s
        if t >= settle_until:
            break

        wind.blow(plant.env, dt_c)
        if loss > 0.0:  # downlink, then uplink: two draws per period
            lost = link_rng.random() < loss
            lost_up = link_rng.random() < loss
        else:
            lost = lost_up = False
        if touchdown is None:
            setpoint = full.update(t - plan_origin_s)
            fresh = sensor.measure(x)
            measurements.append(measurements[-1] if lost and measurements else fresh)  # downlink loss: held
            meas = measurements[0]  # the oldest kept: meas_delay_steps periods old once full
            via_link = k >= delay_steps
            lp = None
            if via_link and planning is not None and t - plan_origin_s < descent_start_s:
                # as the daemon does (failsafe/core/machine.py): planned again from the measured state
                lp, replan_tried_s = replan(planning, t, plan_origin_s, replan_tried_s, meas.pos_ned_m, meas.vel_ned_m_s,
                                            setpoint, model.landing_gear_height_m)  # fmt: skip
            if lp is not None:
                full, plan_origin_s, descent_start_s = lp.plan, t, lp.descent_start_s
                plan, site = Plan(full.segments[:-1]), lp.site_ned_m
                replans += 1
                t_end = t + full.duration_s + TIMEOUT_MARGIN_S
                n_steps = int(math.ceil(t_end / dt_c)) if stop_at_s is None else n_steps
                setpoint = full.update(0.0)
            if observe is not None:
                observe(t, x.copy())
            if not via_link:
                cmd = tuple(motors0)
                if autopilot is not None:
                    fractions = autopilot.update(
                        Measurement(t, meas.pos_ned_m, meas.vel_ned_m_s, meas.quat_wxyz, meas.omega_frd_rad_s), False
                    )
                    cmd = tuple(f * model.motor_speed_max_rad_s for f in fractions)
                    cmd = tuple(0.0 if i == sc.failed_motor - 1 else c for i, c in enumerate(cmd))
                out = None
            else:
                out = controller.update(t, meas, setpoint)
                cmd = out.motor_speed_cmd_rad_s
                saturated_steps += out.saturated
            pos = tuple(xs[X_POS : X_POS + 3])
            err = math.dist(pos, setpoint.pos_ned_m)
            tilt = tilt_deg(xs[X_QUAT : X_QUAT + 4])
            record.append(
                t,
                pos,
                setpoint.pos_ned_m,
                out.attitude_error_rad if out else 0.0,
                out.uncontrolled_angle_rad if out else 0.0,
                xs[X_OMEGA + 2],
                cmd,
                out.saturated if out else False,
            )
            max_sink_m = max(max_sink_m, pos[2] - setpoint.pos_ned_m[2])
            if err > DIVERGED_POSITION_ERROR_M or tilt > DIVERGED_TILT_DEG:
                outcome = "diverged"
                break
        else:
            # thrust ramp-down after contact, then motors off
            via_link = True
            if ramp_from is None:
                ramp_from = cmd
            ramp = sc.touchdown.thrust_ramp_s
            frac = 0.0 if ramp <= 0.0 else max(0.0, 1.0 - (t - touchdown.t_s) / ramp)
            cmd = tuple(w * math.sqrt(frac) for w in ramp_from)
        if second is not None and t >= sc.start.second_failure_at_s and plant.health[second - 1, H_LIMIT] > 0.0:
            kinds = [None] * 4
            kinds[second - 1] = MOTOR_OFF  # its rotor spins down with the plant's lag, whatever it is commanded
            if st.reaction_delay_s > 0.0 and coasting:
                kinds[sc.failed_motor - 1] = UNDRIVEN
            apply_health(plant, kinds)
        # the command reaches the rotors cmd_delay_sub physics steps later (the failed
        # vehicle's own autopilot command before engagement acts at once)
        step0 = k * n_sub
        if not via_link or (cmd_delay_sub == 0 and jitter_sub == 0 and ac.loss_fraction == 0.0):
            in_flight.clear()
            applied = cmd
        elif not (lost_up and touchdown is None):  # uplink loss: the previous command holds
            jitter = int(link_rng.integers(0, jitter_sub + 1)) if jitter_sub else 0
            last_effect = max(last_effect, step0 + cmd_delay_sub + jitter)  # the link keeps the order
            in_flight.append((last_effect, cmd))
        done = 0
        while done < n_sub:
            while in_flight and in_flight[0][0] <= step0 + done:
                applied = in_flight.popleft()[1]
            until = n_sub if not in_flight else min(n_sub, in_flight[0][0] - step0)
            plant.advance(applied, until - done)
            done = until

    report = build_report(sc, record, plan, site, touchdown, outcome, saturated_steps, plant.time_s, time.perf_counter() - wall0,
                          plan_origin_s)  # fmt: skip
    report["max_altitude_loss_m"] = max_sink_m  # below the plan being flown (a new plan starts where the vehicle is)
    report["replans"] = replans
    return report, record


def build_report(
    sc,
    record: FlightRecord,
    plan: Plan,
    site,
    touchdown,
    outcome,
    saturated_steps,
    sim_time_s,
    wall_time_s,
    plan_origin_s: float | None = None,
) -> dict:
    """The scenario report (tracking figures over the plan, see :mod:`sitl.harness.metrics`); ``plan_origin_s``:
    the sim time the (last) plan began, by default the end of the reaction delay."""
    plan_end = plan.duration_s + (sc.start.reaction_delay_s if plan_origin_s is None else plan_origin_s)
    return {
        "scenario": sc.name,
        "controller": sc.controller,
        "gyroscopics": sc.gyroscopics,
        "mode": "offline",
        "outcome": outcome,
        **tracking_metrics(record, plan_end, settle=outcome != "diverged"),
        "saturated_steps": int(saturated_steps),
        "touchdown_speed_m_s": touchdown.vertical_speed_m_s if touchdown else float("nan"),
        "touchdown_tilt_deg": touchdown.tilt_deg if touchdown else float("nan"),
        "touchdown_position_error_m": math.dist(touchdown.pos_ned_m[:2], site[:2]) if touchdown else float("nan"),
        "sim_time_s": float(sim_time_s),
        "wall_time_s": float(wall_time_s),
        "seed": sc.seed,
        "failed_motor": sc.failed_motor,
    }
