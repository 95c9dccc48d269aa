"""Monte Carlo survival campaign (``sitl montecarlo``): offline runs of drawn failure cases.

Run ``i`` of a campaign with seed ``S`` draws its case from ``SeedSequence(S,
spawn_key=(i,))`` (the i-th child of ``SeedSequence(S).spawn``), so a run depends on
``(S, i)`` alone and the report is the same for any ``--jobs`` and with or without Dask.

Each case: the failed motor and frame ('+' paper.toml or X paper_x.toml); the flight state
at the failure (hover or forward 0-10 m/s, climb/descent +-2 m/s, tilt <= 20 deg, body
rates <= 2 rad/s); altitude 5-30 m; wind 0-6 m/s with gusts; mass +-10 % and inertia
+-20 % between the plant and the daemon's airframe; the motor time constant 20-60 ms;
the ESC telemetry (none, or a rate with a latency); the link (one-way delay 0-30 ms with
jitter, loss 0-10 %); the failure kind; the IMU rate (100 or 250 Hz) and the noise seeds.

The reaction delay (the failed vehicle's own autopilot flies three motors meanwhile) is
the detection latency plus the downlink delay plus ENGAGEMENT_S.  The detection latency
is the model detector's, measured for the case on sitl/analysis/detector_study.py's harness (the case's
frame, motor, failure kind, IMU rate, plant mismatch, lag, wind and speed, its link loss;
the harness flies level at the case's velocity, not the drawn tilt and rates), or the
ESC path's when it is faster (ESC_STATUS rpm off the command for
``rpm_persistence`` samples at the drawn rate, plus the drawn latency).  Then the run is
``sitl.harness.offline.run_offline`` of a Scenario built from the case (``plan_source =
"daemon"``).  A failed case is written as a scenario TOML that ``sitl scenario FILE
--offline`` replays exactly.

``--loopback K`` also flies K of the drawn cases (evenly spaced over the run indices)
with the real processes: ``sitl.harness.loopback.run_loopback`` of the same case as an in-air
start with the motor already failed (the SITL's own autopilot holds position on three
motors until the daemon, with its real detector, engages), the drawn wind, gusts,
mismatch, motor lag, ESC telemetry and IMU rate in ``[loopback.sitl]``, and the drawn
link on the impairment relay (``[loopback.link]``, both directions: delay_s + a uniform
0..jitter as offline, loss per datagram).  A link with loss or more than
LOCKSTEP_MAX_LINK_S of delay plus jitter is flown in real time (a relay's delay is wall
time, and in lockstep a lost sample-closing datagram stalls the clock); a transparent one
in lockstep.  The daemon starts designed for the loop delay it would have measured on
that link while monitoring before the failure (its TIMESYNC probes and
``failsafe.core.linkdelay.needed_loop_delay_s``, which only ever raise the design): an
in-air start with the motor already failed leaves it no time to probe.  Their outcomes go beside the offline ones in the report's ``loopback``
section (the agreement table); the offline part of the report does not depend on it.

``--bound K`` solves :mod:`sitl.analysis.bound` for K of the drawn cases (evenly spaced, as
``--loopback``): the least altitude any rotor commands could lose from the case's state at the
engagement, with the case's plant, lag and mean wind.  A case is *survivable* when the bound
ends recoverable with its gear above the ground (``altitude_m`` above the landing gear height
plus the bound's loss).  The ``bound`` section gives the loop's survival of the survivable cases
with its Wilson interval, and writes every survivable case the loop lost as a replayable
scenario.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tomllib
from concurrent.futures import ProcessPoolExecutor, as_completed
from functools import lru_cache
from pathlib import Path

import numpy as np
import tomli_w

from failsafe.core.settings import load_settings
from failsafe.model.airframe import load_airframe
from failsafe.model.resources import data_file
from failsafe.model.specs import from_dict
from sitl.model.config import load_sitl_config

SCENARIO_DIR = data_file("sitl", "scenarios")
ENGAGEMENT_S = (
    0.01  # detection to the first birotor override: one 10 ms override period; assumed (bench/daemon.py: < 1 ms processing)
)
DETECTION_WINDOW_S = 0.5  # the model detector gets this long; undetected: the reaction delay is this window
CONTROL_PERIOD_S = 0.01
LOCKSTEP_MAX_LINK_S = (
    0.002  # a link with at most this delay + jitter and no loss is flown in lockstep; chosen (test_relay flies 1 ms in lockstep)
)
LOOPBACK_TIMEOUT_S = 300.0  # s wall per loopback case; the longest offline runs fly about 70 s of sim time
FRAMES = {"+": "paper", "x": "paper_x"}


@lru_cache(maxsize=1)
def _configs():
    """(daemon settings, SITL config, the two airframes), read once per process."""
    frames = {k: load_airframe(data_file("failsafe", "airframes", f"{v}.toml")) for k, v in FRAMES.items()}
    return load_settings(data_file("failsafe", "failsafe.toml")), load_sitl_config(data_file("sitl", "sitl.toml")), frames


def case_seed(seed: int, index: int) -> np.random.SeedSequence:
    return np.random.SeedSequence(seed, spawn_key=(index,))


MODEL_ERRORS = ("shipped", "wide")
MODELS = ("file", "learned", "plant")


def draw_case(seed: int, index: int, model_error: str = "shipped") -> dict:
    """The case of run ``index``: every factor, drawn from its own seed.  ``model_error = "wide"`` (issue 18) draws
    the plant against the daemon's file again, from a second stream (so every other factor stays the same):
    mass +-15 %, thrust coefficient +-15 %, inertia +-25 % per axis and the motor lag up and down +-50 %."""
    if model_error not in MODEL_ERRORS:
        raise ValueError(f"model_error = {model_error!r} is not one of {MODEL_ERRORS}")
    rng = np.random.default_rng(case_seed(seed, index))
    c: dict = {"index": index}
    c["frame"] = str(rng.choice(["+", "x"]))
    c["failed_motor"] = int(rng.integers(1, 5))
    c["failure_kind"] = str(rng.choice(["motor_off", "propeller_loss"]))
    hover = rng.random() < 0.25
    speed = 0.0 if hover else float(rng.uniform(0.0, 10.0))
    heading = float(rng.uniform(-math.pi, math.pi))
    c["horizontal_speed_m_s"] = speed
    c["vertical_speed_m_s"] = 0.0 if hover else float(rng.uniform(-2.0, 2.0))
    c["vel_ned_m_s"] = [speed * math.cos(heading), speed * math.sin(heading), c["vertical_speed_m_s"]]
    tilt = float(rng.uniform(0.0, 20.0))
    tilt_dir = float(rng.uniform(-math.pi, math.pi))
    c["tilt_deg"] = tilt
    c["euler_deg"] = [tilt * math.sin(tilt_dir), tilt * math.cos(tilt_dir), float(rng.uniform(-180.0, 180.0))]
    rate = float(rng.uniform(0.0, 2.0))
    d = rng.standard_normal(3)
    c["body_rate_rad_s"] = rate
    c["omega_frd_rad_s"] = [float(v) for v in rate * d / np.linalg.norm(d)]
    c["altitude_m"] = float(rng.uniform(5.0, 30.0))
    wind = float(rng.uniform(0.0, 6.0))
    wdir = float(rng.uniform(-math.pi, math.pi))
    c["wind_m_s"] = wind
    c["wind_ned_m_s"] = [wind * math.cos(wdir), wind * math.sin(wdir), 0.0]
    c["gust_sd_m_s"] = float(rng.uniform(0.0, 1.5))
    c["mass_scale"] = float(rng.uniform(0.9, 1.1))
    c["inertia_scale"] = [float(v) for v in rng.uniform(0.8, 1.2, 3)]
    c["motor_time_constant_s"] = float(rng.uniform(0.02, 0.06))
    esc = rng.random() < 0.5
    c["esc_rate_hz"] = float(rng.choice([50.0, 100.0, 200.0])) if esc else 0.0
    c["esc_latency_s"] = float(rng.uniform(0.0, 0.02)) if esc else 0.0
    c["esc_phase"] = float(rng.random())
    c["link_delay_s"] = float(rng.uniform(0.0, 0.03))
    c["link_jitter_s"] = float(rng.uniform(0.0, 0.01))
    c["link_loss"] = float(rng.uniform(0.0, 0.1))
    c["imu_hz"] = float(rng.choice([100.0, 250.0]))
    c["noise_seed"] = int(rng.integers(0, 2**32 - 1))
    c["detector_seed"] = int(rng.integers(0, 2**31 - 1))
    c["model_error"] = model_error
    c["thrust_coeff_scale"] = 1.0
    c["lag_up_scale"] = c["lag_down_scale"] = 1.0  # the plant's motor lag over the file's (the model's)
    if model_error == "wide":
        r2 = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index, 1)))
        c["mass_scale"] = float(r2.uniform(0.85, 1.15))
        c["thrust_coeff_scale"] = float(r2.uniform(0.85, 1.15))
        c["inertia_scale"] = [float(v) for v in r2.uniform(0.75, 1.25, 3)]
        c["lag_up_scale"] = float(r2.uniform(0.5, 1.5))
        c["lag_down_scale"] = float(r2.uniform(0.5, 1.5))
    # what the vehicle needs of the file's thrust per newton of the file's weight: what learning can find
    c["hover_thrust_scale"] = c["mass_scale"] / c["thrust_coeff_scale"]
    return c


def _plant_lag(c: dict) -> tuple[float, float]:
    tau = c["motor_time_constant_s"]
    return tau * c["lag_up_scale"], tau * c["lag_down_scale"]


# ---- detection latency ---------------------------------------------------------------


def _esc_latency_s(c: dict, detection) -> float:
    """ESC_STATUS rpm off the command for ``rpm_persistence`` samples at the drawn rate."""
    if c["esc_rate_hz"] <= 0.0:
        return math.inf
    tau = c["motor_time_constant_s"]
    if c["failure_kind"] == "motor_off":  # coasting down: rpm below rpm_low_fraction of the command
        cross = tau * math.log(1.0 / detection.rpm_low_fraction)
    else:  # the bare motor spins up to the unloaded ratio: rpm above rpm_high_fraction
        ratio = _configs()[1].esc.unloaded_speed_ratio
        cross = tau * math.log((ratio - 1.0) / (ratio - detection.rpm_high_fraction))
    period = 1.0 / c["esc_rate_hz"]
    first = (math.floor(cross / period - c["esc_phase"]) + 1 + c["esc_phase"]) * period
    return first + (detection.rpm_persistence - 1) * period + c["esc_latency_s"]


def _healthy_flight(c: dict):
    """The case's healthy flight on sitl/analysis/detector_study.py's harness: (the daemon's airframe with the drawn
    lag, the autopilot's gains, the Flight: the plant's mismatch, wind, gusts, IMU rate and link loss)."""
    from sitl.analysis.detector_study import Flight

    _, sitl_cfg, frames = _configs()
    gains = dataclasses.replace(sitl_cfg.autopilot, max_vel_xy_m_s=12.0)  # forward flight up to 10 m/s
    tau = c["motor_time_constant_s"]
    af = dataclasses.replace(frames[c["frame"]], motor_time_constant_up_s=tau, motor_time_constant_down_s=tau)
    up, down = _plant_lag(c)
    fl = Flight(
        imu_hz=c["imu_hz"],
        wind_ned_m_s=tuple(c["wind_ned_m_s"]),
        gust_sd_m_s=c["gust_sd_m_s"],
        mass_scale=c["mass_scale"],
        inertia_scale=float(np.mean(c["inertia_scale"])),
        thrust_coeff_scale=c["thrust_coeff_scale"],
        motor_time_constant_up_s=up,
        motor_time_constant_down_s=down,
        loss_fraction=c["link_loss"],
    )
    return af, gains, fl


def detection_latency(c: dict) -> tuple[float, str]:
    """(latency s, source) of the fused detection for the case."""
    from sitl.analysis.detector_study import failure_case

    settings = _configs()[0]
    af, gains, fl = _healthy_flight(c)
    r = failure_case(
        af,
        gains,
        settings.detection.model,
        fl,
        c["detector_seed"],
        c["failed_motor"],
        c["failure_kind"],
        vel_ned_m_s=tuple(c["vel_ned_m_s"]),
        warmup_s=0.5,
        window_s=DETECTION_WINDOW_S,
    )
    model = r["latency_s"] if r["detected"] and r["right"] else math.inf
    esc = _esc_latency_s(c, settings.detection)
    if min(model, esc) == math.inf:
        return DETECTION_WINDOW_S, "none"
    return (model, "model") if model <= esc else (esc, "esc")


# ---- the scenario ------------------------------------------------------------------------


def scenario_dict(c: dict, seed: int, reaction_delay_s: float, base: Path = SCENARIO_DIR) -> dict:
    """The case as a scenario file's contents (the shipped airframe and gains, found from anywhere)."""
    noise = _configs()[1].noise
    meas_delay = round(c["link_delay_s"] / CONTROL_PERIOD_S) * CONTROL_PERIOD_S
    return {
        "name": f"montecarlo_{seed}_{c['index']}",
        "description": f"sitl montecarlo --seed {seed}, run {c['index']}",
        "airframe": f"failsafe:airframes/{FRAMES[c['frame']]}.toml",
        "controller": "reduced_attitude",
        "controllers_dir": "failsafe:controllers",
        "gyroscopics": "physical",
        "failed_motor": c["failed_motor"],
        "control_period_s": CONTROL_PERIOD_S,
        "physics_dt_s": 0.001,
        "seed": c["noise_seed"],
        "plan_source": "daemon",
        "start": {
            "pos_ned_m": [0.0, 0.0, -c["altitude_m"]],
            "vel_ned_m_s": c["vel_ned_m_s"],
            "euler_deg": c["euler_deg"],
            "omega_frd_rad_s": c["omega_frd_rad_s"],
            "reaction_delay_s": reaction_delay_s,
            "reaction": "autopilot",
            "failure_kind": c["failure_kind"],
        },
        "noise": {
            "pos_variance_m2": noise.pos_variance_m2,
            "vel_variance_m2_s2": noise.vel_variance_m2_s2,
            "att_variance_rad2": noise.att_variance_rad2,
            "omega_variance_rad2_s2": noise.omega_variance_rad2_s2,
        },
        "mismatch": _mismatch(c),
        "actuation": {
            "motor_time_constant_up_s": c["motor_time_constant_s"],
            "motor_time_constant_down_s": c["motor_time_constant_s"],
            "measurement_delay_s": meas_delay,
            "command_delay_s": round(c["link_delay_s"], 3),
            "command_jitter_s": round(c["link_jitter_s"], 3),
            "loss_fraction": c["link_loss"],
        },
        "wind": {
            "wind_ned_m_s": c["wind_ned_m_s"],
            "linear_drag_n_s_m": 0.25,
            "gust_sd_m_s": c["gust_sd_m_s"],
            "gust_time_constant_s": 2.0,
        },
        "touchdown": {"ground_down_m": 0.0, "descent_speed_m_s": 0.3},
    }


def _mismatch(c: dict) -> dict:
    m = {"mass_scale": c["mass_scale"], "inertia_scale": c["inertia_scale"]}
    if c["thrust_coeff_scale"] != 1.0:
        m["thrust_coeff_scale"] = c["thrust_coeff_scale"]
    if (c["lag_up_scale"], c["lag_down_scale"]) != (1.0, 1.0):
        m["motor_time_constant_up_s"], m["motor_time_constant_down_s"] = _plant_lag(c)
    return m


def learned_scale(c: dict) -> tuple[float, float]:
    """(designed-for scale, its sd): what the daemon's estimator learns in the case's plant before the failure
    (sitl.analysis.detector_study.learned_hover_thrust: 6 s of the flight's hover after its take-off, in the case's
    wind, with its IMU and link loss; faster flight is not learned from), held to learning.scale_range as the daemon
    holds it (1: not judged long enough)."""
    from sitl.analysis.detector_study import learned_hover_thrust

    settings = _configs()[0]
    af, gains, fl = _healthy_flight(c)
    told, est = learned_hover_thrust(af, gains, settings.detection.model, settings.learning, fl, c["detector_seed"] + 1)
    return (told.scale if told is not None else 1.0), est.sd


def build_scenario(data: dict, base: Path = SCENARIO_DIR):
    from sitl.harness.scenario import Scenario

    # through TOML text, exactly as a written file is read back
    parsed = tomllib.loads(tomli_w.dumps(data))
    return from_dict(Scenario, {**parsed, "base_dir": str(base)}, f"<montecarlo {data['name']}>")


# ---- one run -------------------------------------------------------------------------------


def run_case(seed: int, index: int, model_error: str = "shipped", model: str = "file") -> dict:
    """Draw, detect and fly run ``index``; its row of the report (no wall-clock values).  ``model``: what the
    daemon's loop is designed on: the airframe ``file``, the file with the hover thrust it ``learned`` before the
    failure (:func:`learned_scale`), or the ``plant`` itself (the ideal a perfect model would give)."""
    from sitl.harness.offline import run_offline

    if model not in MODELS:
        raise ValueError(f"model = {model!r} is not one of {MODELS}")
    c = draw_case(seed, index, model_error)
    latency, source = detection_latency(c)
    reaction = round(latency + c["link_delay_s"] + ENGAGEMENT_S, 3)
    reaction = min(reaction, 1.0)
    data = scenario_dict(c, seed, reaction)
    row = {k: v for k, v in c.items() if not isinstance(v, list)}
    row.update(detection_latency_s=latency, detection_source=source, reaction_delay_s=reaction, model=model)
    if model == "learned":
        scale, sd = learned_scale(c)
        data["learned_hover_thrust_scale"] = round(scale, 4)
        row.update(learned_hover_thrust_scale=round(scale, 4), learned_hover_thrust_sd=round(sd, 4))
    elif model == "plant":
        data["design_model"] = "plant"
    try:
        report, _ = run_offline(build_scenario(data))
    except Exception as exc:  # noqa: BLE001 - a case the runner cannot fly is a failed case, reported, not a lost campaign
        row.update(
            outcome="error",
            error=f"{type(exc).__name__}: {exc}",
            survived=False,
            touchdown_speed_m_s=math.nan,
            touchdown_position_error_m=math.nan,
            altitude_lost_m=math.nan,
            sim_time_s=0.0,
        )
        return {"row": row, "scenario": data}
    row.update(
        outcome=report["outcome"],
        error="",
        survived=report["outcome"] == "landed",
        touchdown_speed_m_s=report["touchdown_speed_m_s"],
        touchdown_position_error_m=report["touchdown_position_error_m"],
        altitude_lost_m=report["max_altitude_loss_m"],
        sim_time_s=report["sim_time_s"],
    )
    return {"row": row, "scenario": data if not row["survived"] else None}


# ---- loopback: the same cases with the real processes ----------------------------------------


LOOPBACK_METHOD = (
    "in-air start in the drawn state with the motor failed at t = 0 (the SITL's autopilot holds on three motors until the "
    "daemon engages; the daemon has watched no healthy flight first); drawn link on sitl relay both ways (delay + uniform "
    "0..jitter, loss per datagram), real time unless the link is transparent; daemon designed for the loop delay its "
    "TIMESYNC probes would find on that link; agree = landed in both or in neither. Real-time outcomes depend on the "
    "machine's load (a stall shows as telemetry_stale in the case's failsafe.jsonl)."
)


def loopback_indices(runs: int, k: int) -> list[int]:
    """K run indices spread evenly over 0..runs-1 (the first and the last among them)."""
    if not 0 <= k <= runs:
        raise ValueError(f"loopback = {k} is out of range (allowed: 0..runs = {runs})")
    if k == 0:
        return []
    if k == 1:
        return [0]
    return sorted({int(round(j * (runs - 1) / (k - 1))) for j in range(k)})


def loopback_lockstep(c: dict) -> bool:
    """Lockstep for a transparent link, real time for a delaying or lossy one (see the module doc)."""
    return c["link_loss"] == 0.0 and c["link_delay_s"] + c["link_jitter_s"] <= LOCKSTEP_MAX_LINK_S


def loopback_design_delay_s(c: dict) -> float:
    """The loop delay the daemon designs for after probing the drawn link while monitoring:
    the round trip's 95th percentile is 2 delay + (2 - sqrt(0.1)) jitter (the sum of two
    uniform 0..jitter draws), and the daemon raises its design, never lowers it."""
    from failsafe.core.linkdelay import DelayEstimate, needed_loop_delay_s

    ctl = _configs()[0].control
    rtt_p95 = 2.0 * c["link_delay_s"] + (2.0 - math.sqrt(0.1)) * c["link_jitter_s"]
    need = needed_loop_delay_s(DelayEstimate(10, rtt_p95, rtt_p95), ctl.sample_age_s, ctl.output_period_s)
    return round(max(ctl.loop_delay_s, need), 3)


def loopback_scenario_dict(c: dict, seed: int, base: Path) -> dict:
    """The case as a scenario the real processes fly (``sitl scenario FILE`` replays it)."""
    data = scenario_dict(c, seed, 0.0, base)
    data["name"] = f"montecarlo_{seed}_{c['index']}_loopback"
    data["description"] = f"sitl montecarlo --seed {seed}, run {c['index']}, with the real processes"
    start = dict(data["start"])
    start.pop("reaction_delay_s")  # offline only: in loopback the daemon's own detection decides when it engages
    data["start"] = start
    # the offline link model goes onto the relay; loopback has the SITL's own latencies besides
    data["actuation"] = {k: v for k, v in data["actuation"].items() if k.startswith("motor_time_constant")}
    wind = data.pop("wind")
    esc = (
        {"telemetry": "none"}
        if c["esc_rate_hz"] <= 0.0
        else {"telemetry": "dshot", "telemetry_latency_s": round(c["esc_latency_s"], 4)}
    )
    # ACTUATOR_OUTPUT_STATUS already at the 100 Hz the daemon asks for when it finds the vehicle
    # (failsafe/daemon/service.py): in a flight it asked long before the failure; an in-air start with
    # the motor failed at t = 0 would otherwise leave the model detector waiting for the request
    # to cross the link and for the first outputs of a 10 Hz stream
    telemetry = {"highres_imu_hz": c["imu_hz"], "actuator_output_status_hz": 100.0}
    if c["esc_rate_hz"] > 0.0:
        telemetry["esc_status_hz"] = c["esc_rate_hz"]
    # relay delay is uniform in delay_s +- jitter_s: centred, it is the offline delay + uniform 0..jitter
    jitter_half = round(c["link_jitter_s"] / 2.0, 4)
    imp = {"loss": round(c["link_loss"], 4), "delay_s": round(c["link_delay_s"], 4) + jitter_half, "jitter_s": jitter_half}
    data["loopback"] = {
        "start": "air",
        "failure_kind": c["failure_kind"],
        "timeout_s": LOOPBACK_TIMEOUT_S,
        "sitl": {"wind": wind, "esc": esc, "telemetry": telemetry},
        "link": {"to_daemon": imp, "to_vehicle": imp, "seed": c["noise_seed"]},
        "failsafe": {"control": {"loop_delay_s": loopback_design_delay_s(c)}},
    }
    return data


def run_loopback_case(seed: int, index: int, offline_row: dict, out_dir: Path, progress=lambda *a: None) -> dict:
    """Fly run ``index`` with the real processes; its row of the agreement table."""
    from sitl.harness.loopback import EventTail, LoopbackError, run_loopback

    c = draw_case(seed, index)
    run_dir = (out_dir / f"run_{index}").resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    data = loopback_scenario_dict(c, seed, run_dir)
    path = run_dir / f"{data['name']}.toml"
    lockstep = loopback_lockstep(c)
    path.write_text(f"# sitl montecarlo --seed {seed}, run {index} with the real processes; replay: sitl scenario {path.name}"
                    f"{'' if lockstep else ' --realtime'}\n" + tomli_w.dumps(data))  # fmt: skip
    row = {"index": index, "clock": "lockstep" if lockstep else "real time", "scenario": str(path),
           "offline_outcome": offline_row["outcome"], "offline_touchdown_speed_m_s": offline_row["touchdown_speed_m_s"],
           "offline_altitude_lost_m": offline_row["altitude_lost_m"],
           "offline_detection_latency_ms": offline_row["detection_latency_s"] * 1e3, "offline_detection_source": offline_row["detection_source"],
           "link_delay_ms": c["link_delay_s"] * 1e3, "link_jitter_ms": c["link_jitter_s"] * 1e3, "link_loss": c["link_loss"]}  # fmt: skip
    try:
        report, _ = run_loopback(build_scenario(data, run_dir), run_dir, lockstep=lockstep, progress=progress)
    except LoopbackError as exc:
        row.update(loopback_outcome="error", error=str(exc)[-500:], agree=False)
        return row
    relay = report.get("link", {}).get("relay", {})
    tail = EventTail(run_dir / "failsafe.jsonl")
    tail.poll()
    detected = tail.first("detected")
    # one motor failed: a second failure the daemon heard of on the flying pair is false
    false_second = [e.get("motor") for e in tail.events if e.get("event") == "second_failure_out_of_scope"]
    row.update(
        failed_motor=c["failed_motor"],
        false_second_failures=false_second,
        loopback_detected_motor=detected["motor"] if detected else None,
        loopback_detection_source=detected.get("source") if detected else None,
        loopback_outcome=report["outcome"],
        error="",
        agree=(report["outcome"] == "landed") == bool(offline_row["survived"]),
        loopback_touchdown_speed_m_s=report["touchdown_speed_m_s"],
        loopback_altitude_lost_m=report["max_altitude_loss_m"],
        loopback_detection_latency_ms=report["detection_latency_ms"],
        loopback_engage_latency_ms=report["engage_latency_ms"],
        loopback_sim_time_s=report["sim_time_s"],
        wall_time_s=round(report["wall_time_s"], 1),
        daemon_result=report["daemon_result"],
        relay_dropped_to_daemon=relay.get("forward_dropped"),
        relay_dropped_to_vehicle=relay.get("back_dropped"),
    )
    return row


def loopback_section(rows: list[dict]) -> dict:
    """The agreement table: landed or not, offline against loopback, case by case."""
    off = [r["offline_outcome"] == "landed" for r in rows]
    lb = [r["loopback_outcome"] == "landed" for r in rows]
    return {
        "runs": len(rows),
        "agree": sum(r["agree"] for r in rows),
        "both_landed": sum(a and b for a, b in zip(off, lb)),
        "offline_only_landed": sum(a and not b for a, b in zip(off, lb)),
        "loopback_only_landed": sum(b and not a for a, b in zip(off, lb)),
        "neither_landed": sum(not a and not b for a, b in zip(off, lb)),
        "errors": sum(r["loopback_outcome"] == "error" for r in rows),
        # single failures: a 'failed too' on the flying pair is a false alarm (its GCS text says 'cannot be flown')
        "false_second_failures": sum(len(r.get("false_second_failures", [])) for r in rows),
        "method": LOOPBACK_METHOD,
        "cases": rows,
    }


# ---- the bound: which cases any controller could have survived --------------------------------

BOUND_MAX_HORIZON_S = 8.0  # s; a heavy plant with a slow lag needs more than 2 s to stop its sink
BOUND_METHOD = (
    "sitl.analysis.bound on the case's scenario (its plant with the mismatch, lag, mean wind, start state, "
    "reaction delay flown by the vehicle's autopilot): birotor, one start, the input held 2 ms over the first "
    "0.4 s and 10 ms after, 2 s to a recoverable end, doubled up to 8 s while it is not recoverable (a finer grid lowers the bound by 0.01-0.02 m, so a case "
    "within that of the ground is called unsurvivable). Survivable: recoverable, with the gear above the ground "
    "at the bound's deepest point (clearance_m > 0)."
)


def run_bound_case(seed: int, index: int, offline_row: dict) -> dict:
    """The bound of run ``index``, and whether the case was survivable at all."""
    from sitl.analysis.bound import bound

    c = draw_case(seed, index)
    sc = build_scenario(scenario_dict(c, seed, offline_row["reaction_delay_s"]))
    gear_m = sc.load_airframe().landing_gear_height_m
    row = {
        "index": index,
        "altitude_m": c["altitude_m"],
        "reaction_delay_s": offline_row["reaction_delay_s"],
        "motor_time_constant_s": c["motor_time_constant_s"],
        "mass_scale": c["mass_scale"],
        "loop_outcome": offline_row["outcome"],
        "loop_landed": bool(offline_row["survived"]),
    }
    try:
        r = bound(
            sc,
            "birotor",
            starts=1,
            max_horizon_s=BOUND_MAX_HORIZON_S,
            fine_interval_s=0.002,
            fine_window_s=0.4,
            progress=lambda *a: None,
        )
    except Exception as exc:  # noqa: BLE001 - a case the bound cannot solve is reported, not a lost campaign
        return {**row, "error": f"{type(exc).__name__}: {exc}", "survivable": None}
    clearance = c["altitude_m"] - gear_m - r["bound_altitude_loss_m"]
    return {
        **row,
        "error": "",
        "bound_altitude_loss_m": r["bound_altitude_loss_m"],
        "resimulated_altitude_loss_m": r["resimulated_altitude_loss_m"],
        "loop_altitude_loss_m": r["loop_altitude_loss_m"],
        "recoverable": r["recoverable"],
        "clearance_m": clearance,
        "survivable": bool(r["recoverable"] and clearance > 0.0),
        "solve_status": r["starts"][0]["status"],
    }


def bound_section(rows: list[dict], lost_paths: list[str]) -> dict:
    """The loop's survival of the cases the bound says were survivable."""
    surv = [r for r in rows if r["survivable"]]
    landed = sum(r["loop_landed"] for r in surv)
    return {
        "cases": len(rows),
        "survivable": len(surv),
        "not_survivable": sum(r["survivable"] is False for r in rows),
        "errors": sum(r["survivable"] is None for r in rows),
        "loop_landed_of_survivable": landed,
        "survival_of_survivable": landed / len(surv) if surv else math.nan,
        "wilson95": list(wilson(landed, len(surv))),
        "loop_landed_of_unsurvivable": sum(r["loop_landed"] for r in rows if r["survivable"] is False),
        "lost_survivable": lost_paths,
        "method": BOUND_METHOD,
        "cases_detail": rows,
    }


def write_lost_survivable(seed: int, rows: list[dict], out_dir: Path) -> list[str]:
    """Every survivable case the loop lost, as a scenario file that replays it; their paths."""
    paths = []
    for r in rows:
        if not (r["survivable"] and not r["loop_landed"]):
            continue
        out_dir.mkdir(parents=True, exist_ok=True)
        data = scenario_dict(draw_case(seed, r["index"]), seed, r["reaction_delay_s"])
        p = out_dir / f"{data['name']}.toml"
        head = (
            f"# sitl montecarlo --bound: survivable (the bound loses {r['bound_altitude_loss_m']:.2f} m of "
            f"{r['altitude_m']:.2f} m, clearance {r['clearance_m']:.2f} m) but the loop {r['loop_outcome']}; "
            f"replay: sitl scenario {p.name} --offline; its bound: sitl bound {p.name} --report bound.json\n"
        )
        p.write_text(head + tomli_w.dumps(data))
        paths.append(str(p))
    return paths


# ---- the campaign ------------------------------------------------------------------------


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="run", disable=not enabled, smoothing=0.05)


def map_runs(
    fn, arg_tuples: list[tuple], jobs: int | None = None, dask_address: str | None = None, progress: bool = True
) -> list:
    """``fn(*args)`` of every tuple, in their order: on a Dask scheduler, in this process (``jobs`` 1), or on local
    worker processes; a progress bar counts them."""
    results: dict[int, object] = {}
    bar = _progress(len(arg_tuples), progress)
    if dask_address:
        from dask.distributed import Client
        from dask.distributed import as_completed as dask_completed

        with Client(dask_address) as client:
            futures = client.map(fn, *zip(*arg_tuples), pure=False) if arg_tuples else []
            index_of = {f.key: i for i, f in enumerate(futures)}
            for f in dask_completed(futures):
                results[index_of[f.key]] = f.result()
                bar.update(1)
    elif jobs == 1:
        for i, args in enumerate(arg_tuples):
            results[i] = fn(*args)
            bar.update(1)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(fn, *args): i for i, args in enumerate(arg_tuples)}
            for f in as_completed(futures):
                results[futures[f]] = f.result()
                bar.update(1)
    bar.close()
    return [results[i] for i in range(len(arg_tuples))]


def campaign(runs: int, seed: int, jobs: int | None = None, dask_address: str | None = None, progress: bool = True,
             model_error: str = "shipped", model: str = "file") -> list[dict]:  # fmt: skip
    """Every run's result, in run order."""
    return map_runs(run_case, [(seed, i, model_error, model) for i in range(runs)], jobs, dask_address, progress)


def bound_campaign(seed: int, indices: list[int], offline_rows: list[dict], jobs: int | None, progress: bool) -> list[dict]:
    """The bound of each of ``indices``, in their order (a solve takes 10-30 s and 2 GB)."""
    bar = _progress(len(indices), progress)
    out: dict[int, dict] = {}
    if jobs == 1:
        for i, row in zip(indices, offline_rows):
            out[i] = run_bound_case(seed, i, row)
            bar.update(1)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(run_bound_case, seed, i, row): i for i, row in zip(indices, offline_rows)}
            for f in as_completed(futures):
                out[futures[f]] = f.result()
                bar.update(1)
    bar.close()
    return [out[i] for i in indices]


# ---- the report --------------------------------------------------------------------------

# factor: (label, bin edges) for the per-factor table; categorical factors have no edges
FACTORS = {
    "altitude_m": [5, 10, 15, 20, 30],
    "horizontal_speed_m_s": [0, 0.001, 2.5, 5, 7.5, 10],
    "vertical_speed_m_s": [-2, -1, 0, 1, 2],
    "tilt_deg": [0, 10, 20],
    "body_rate_rad_s": [0, 1, 2],
    "wind_m_s": [0, 2, 4, 6],
    "gust_sd_m_s": [0, 0.75, 1.5],
    "mass_scale": [0.85, 0.9, 1.0, 1.1, 1.15],
    "hover_thrust_scale": [0.7, 0.9, 1.0, 1.1, 1.4],
    "thrust_coeff_scale": [0.85, 1.0, 1.15],
    "lag_up_scale": [0.5, 1.0, 1.5],
    "lag_down_scale": [0.5, 1.0, 1.5],
    "motor_time_constant_s": [0.02, 0.03, 0.04, 0.05, 0.06],
    "link_delay_s": [0, 0.01, 0.02, 0.03],
    "link_loss": [0, 0.05, 0.1],
    "reaction_delay_s": [0, 0.03, 0.05, 0.07, 0.1, 1.0],
    "frame": None,
    "failed_motor": None,
    "failure_kind": None,
    "imu_hz": None,
    "esc_rate_hz": None,
    "detection_source": None,
}


def wilson(k: int, n: int) -> tuple[float, float]:
    """Wilson 95 % interval (scipy's binomtest)."""
    if n == 0:
        return (math.nan, math.nan)
    from scipy.stats import binomtest

    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    return (float(ci.low), float(ci.high))


def _cell(rows) -> dict:
    n = len(rows)
    k = sum(r["survived"] for r in rows)
    lo, hi = wilson(k, n)
    return {"runs": n, "survived": k, "rate": k / n if n else math.nan, "wilson95": [lo, hi]}


def by_factor(rows: list[dict]) -> dict:
    out = {}
    for name, edges in FACTORS.items():
        cells = {}
        if edges is None:
            for v in sorted({r[name] for r in rows}, key=str):
                cells[str(v)] = _cell([r for r in rows if r[name] == v])
        else:
            for lo, hi in zip(edges[:-1], edges[1:]):
                last = hi == edges[-1]
                sel = [r for r in rows if lo <= r[name] < hi or (last and r[name] == hi)]
                cells[f"[{lo:g}, {hi:g}{']' if last else ')'}"] = _cell(sel)
        out[name] = cells
    return out


def _dist(values) -> dict:
    v = np.array([x for x in values if x is not None and math.isfinite(x)], float)
    if v.size == 0:
        return {"n": 0}
    q = np.percentile(v, [5, 25, 50, 75, 95])
    return {
        "n": int(v.size),
        "mean": float(v.mean()),
        "p5": float(q[0]),
        "p25": float(q[1]),
        "median": float(q[2]),
        "p75": float(q[3]),
        "p95": float(q[4]),
        "max": float(v.max()),
    }


def cost(rows: list[dict], table: dict) -> list[dict]:
    """Factor bins ranked by the crashes they hold beyond the overall rate (worst first)."""
    overall = sum(r["survived"] for r in rows) / max(1, len(rows))
    ranked = []
    for name, cells in table.items():
        for label, cell in cells.items():
            if cell["runs"]:
                ranked.append(
                    {
                        "factor": name,
                        "bin": label,
                        "runs": cell["runs"],
                        "rate": cell["rate"],
                        "excess_crashes": round((overall - cell["rate"]) * cell["runs"], 2),
                    }
                )
    ranked.sort(key=lambda r: (-r["excess_crashes"], r["factor"], r["bin"]))
    return ranked[:15]


def heavier_lighter(rows: list[dict]) -> dict:
    """Survival of the plants that need more of the file's thrust than the file says (hover_thrust_scale >= 1:
    heavier, or weaker propellers) against the rest, with Wilson intervals."""
    out = {}
    for name, part in (("heavier", [r for r in rows if r["hover_thrust_scale"] >= 1.0]),
                       ("lighter", [r for r in rows if r["hover_thrust_scale"] < 1.0])):  # fmt: skip
        k = sum(r["survived"] for r in part)
        out[name] = {"runs": len(part), "survived": k, "survival_rate": k / len(part) if part else math.nan,
                     "wilson95": list(wilson(k, len(part)))}  # fmt: skip
    return out


def build_report(results: list[dict], seed: int, failed_paths: list[str]) -> dict:
    rows = [r["row"] for r in results]
    k = sum(r["survived"] for r in rows)
    table = by_factor(rows)
    return {
        "runs": len(rows),
        "seed": seed,
        "survived": k,
        "survival_rate": k / len(rows) if rows else math.nan,
        "wilson95": list(wilson(k, len(rows))),
        "outcomes": {o: sum(r["outcome"] == o for r in rows) for o in sorted({r["outcome"] for r in rows})},
        "costliest": cost(rows, table),
        "by_factor": table,
        "distributions": {
            "touchdown_speed_m_s": _dist(r["touchdown_speed_m_s"] for r in rows),
            "touchdown_position_error_m": _dist(r["touchdown_position_error_m"] for r in rows),
            "altitude_lost_m": _dist(r["altitude_lost_m"] for r in rows),
            "detection_latency_s": _dist(r["detection_latency_s"] for r in rows),
            "detection_latency_model_s": _dist(r["detection_latency_s"] for r in rows if r["detection_source"] == "model"),
            "reaction_delay_s": _dist(r["reaction_delay_s"] for r in rows),
        },
        "failed_cases": failed_paths,
        "cases": rows,
        # what the runs drew and flew (each row says it too)
        "model_error": rows[0].get("model_error", "shipped") if rows else "shipped",
        "model": rows[0].get("model", "file") if rows else "file",
        "heavier_lighter": heavier_lighter(rows),
    }


def write_failed(results: list[dict], out_dir: Path) -> list[str]:
    """Every failed case as a scenario file (paths relative to it); their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for r in results:
        data = r["scenario"]
        if data is None:
            continue
        p = out_dir / f"{data['name']}.toml"
        r_ = r["row"]
        head = (
            f"# sitl montecarlo failed case: outcome {r_['outcome']}, detection {r_['detection_source']} "
            f"{r_['detection_latency_s'] * 1000:.1f} ms; replay: sitl scenario {p.name} --offline\n"
        )
        p.write_text(head + tomli_w.dumps(data))
        paths.append(str(p))
    return paths


def _save(fig, path: Path) -> str:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def plots(rows: list[dict], out_dir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    table = by_factor(rows)
    paths = []
    fig, axes = plt.subplots(1, 4, figsize=(18, 4))
    for ax, (name, label) in zip(
        axes,
        [
            ("altitude_m", "altitude at failure (m)"),
            ("reaction_delay_s", "reaction delay (s)"),
            ("link_delay_s", "link one-way delay (s)"),
            ("motor_time_constant_s", "motor time constant (s)"),
        ],
    ):
        cells = table[name]
        labels = list(cells)
        rate = [cells[k]["rate"] for k in labels]
        lo = [cells[k]["rate"] - cells[k]["wilson95"][0] for k in labels]
        hi = [cells[k]["wilson95"][1] - cells[k]["rate"] for k in labels]
        ax.errorbar(range(len(labels)), rate, yerr=[lo, hi], fmt="o-", capsize=3)
        ax.set_xticks(range(len(labels)), labels, rotation=30, fontsize=7)
        ax.set_xlabel(label)
        ax.set_ylabel("survival (Wilson 95 %)")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
    paths.append(_save(fig, out_dir / "survival_vs_factors.png"))
    # 2-D projection: altitude against the reaction delay plus the motor time constant
    fig, ax = plt.subplots(figsize=(6, 4.5))
    x = [r["reaction_delay_s"] + r["motor_time_constant_s"] for r in rows]
    y = [r["altitude_m"] for r in rows]
    ok = [r["survived"] for r in rows]
    ax.scatter([a for a, s in zip(x, ok) if s], [b for b, s in zip(y, ok) if s], s=8, c="tab:green", label="landed")
    ax.scatter(
        [a for a, s in zip(x, ok) if not s], [b for b, s in zip(y, ok) if not s], s=14, c="tab:red", marker="x", label="lost"
    )
    ax.set_xlabel("reaction delay + motor time constant (s)")
    ax.set_ylabel("altitude at failure (m)")
    ax.legend()
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out_dir / "cases_projection.png"))
    return paths


def main_montecarlo(
    runs: int,
    seed: int,
    jobs: int | None,
    dask_address: str | None,
    report_path: Path,
    plots_dir: Path | None,
    progress: bool = True,
    loopback: int = 0,
    bound: int = 0,
    model_error: str = "shipped",
    model: str = "file",
) -> dict:
    indices = loopback_indices(runs, loopback)
    bound_indices = loopback_indices(runs, bound)
    results = campaign(runs, seed, jobs, dask_address, progress, model_error, model)
    failed_dir = report_path.parent / f"{report_path.stem}_failed"
    failed = write_failed(results, failed_dir)
    report = build_report(results, seed, [os.path.relpath(p, report_path.parent) for p in failed])
    if indices:
        # after the offline pool has finished: a real-time run wants the cores to itself
        lb_dir = report_path.parent / f"{report_path.stem}_loopback"
        rows = []
        for n, i in enumerate(indices, 1):
            row = run_loopback_case(seed, i, results[i]["row"], lb_dir)
            rows.append(row)
            if progress:
                print(f"loopback {n}/{len(indices)}: run {i} ({row['clock']}) offline {row['offline_outcome']}, "
                      f"loopback {row['loopback_outcome']}{'' if row['agree'] else '  (disagree)'}", flush=True)  # fmt: skip
        report["loopback"] = loopback_section(rows)
    if bound_indices:
        rows = bound_campaign(seed, bound_indices, [results[i]["row"] for i in bound_indices], jobs, progress)
        lost = write_lost_survivable(seed, rows, report_path.parent / f"{report_path.stem}_lost_survivable")
        report["bound"] = bound_section(rows, [os.path.relpath(p, report_path.parent) for p in lost])
    report_path.parent.mkdir(parents=True, exist_ok=True)
    report_path.write_text(json.dumps(report, indent=1, sort_keys=True))
    if plots_dir is not None:
        report["plots"] = plots(report["cases"], plots_dir)
    return report
