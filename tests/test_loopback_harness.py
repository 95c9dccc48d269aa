"""The loopback harness's own logic, without processes: what it writes for the SITL, what it
refuses, and how it matches the daemon's rows to the SITL's ground truth."""

import dataclasses
import tomllib

import numpy as np
import pytest

from failsafe.model.airframe import load_airframe
from sitl.harness.loopback import (
    MAV_CMD_INJECT_FAILURE,
    MAV_CMD_NAV_TAKEOFF,
    LoopbackError,
    Ports,
    failsafe_config,
    sitl_config,
)
from sitl.harness.loopback_report import truth_index
from sitl.harness.scenario import load_scenario
from sitl.model.config import load_sitl_config
from sitl.model.mismatch import Mismatch

from .conftest import FAILSAFE_DATA, SITL_DATA

SCEN = SITL_DATA / "scenarios"


def scenario(name):
    return load_scenario(SCEN / f"{name}.toml")


def test_rows_match_truth_past_16_s_of_float32_time():
    """float32 cannot hold the microseconds past about 16 s: matching is by nearest sample."""
    t_truth = np.arange(6001) * 0.01
    k = np.arange(100, 6001, 7)
    rows = (k * 0.01).astype(np.float32)
    exact = {round(t * 1e6) for t in t_truth}
    assert sum(round(float(r) * 1e6) not in exact for r in rows) > len(rows) // 3  # the old exact match lost these
    assert (truth_index(t_truth, rows, 0.01) == k).all()
    assert (truth_index(t_truth, np.array([0.0051, 60.5, -1.0]), 0.01) == -1).all()  # no sample near: no match


def test_mismatch_is_flown_by_the_sitl_and_not_told_to_the_daemon(tmp_path):
    sc = scenario("hover_failure")
    sc = dataclasses.replace(sc, mismatch=Mismatch(mass_scale=1.1, inertia_scale=(1.2, 0.8, 1.0)))
    path = sitl_config(sc, Ports(1, 2, 3, 4), tmp_path)
    plant = load_sitl_config(path).load_airframe()
    model = sc.load_airframe()
    assert plant.mass_kg == pytest.approx(1.1 * model.mass_kg)
    assert plant.inertia_diag_kg_m2 == pytest.approx((1.2 * 3.4e-3, 0.8 * 3.4e-3, 4.7e-3))
    assert dataclasses.replace(plant, mass_kg=model.mass_kg, inertia_diag_kg_m2=model.inertia_diag_kg_m2) == model
    assert load_airframe(FAILSAFE_DATA / "airframes" / "paper.toml") == model  # the daemon's file is untouched


def test_lockstep_ground_start_holds_for_the_takeoff_and_the_injection(tmp_path):
    sc = scenario("hover_failure")
    cfg = load_sitl_config(sitl_config(sc, Ports(1, 2, 3, 4), tmp_path, holds=True))
    holds = [(h.t_s, h.until_command) for h in cfg.clock.holds]
    assert holds == [(0.0, MAV_CMD_NAV_TAKEOFF), (sc.loopback.inject_at_s, MAV_CMD_INJECT_FAILURE)]
    assert load_sitl_config(sitl_config(sc, Ports(1, 2, 3, 4), tmp_path)).clock.holds == ()


def test_keys_a_loopback_run_cannot_fly_are_refused(tmp_path):
    sc = scenario("hover_failure")
    lb = sc.loopback
    moving = dataclasses.replace(sc, start=dataclasses.replace(sc.start, vel_ned_m_s=(2.0, 0.0, 0.0)))
    with pytest.raises(LoopbackError, match=r"start\.vel_ned_m_s"):
        sitl_config(moving, Ports(1, 2, 3, 4), tmp_path)
    tilted = dataclasses.replace(sc, start=dataclasses.replace(sc.start, euler_deg=(5.0, 0.0, 0.0)))
    with pytest.raises(LoopbackError, match=r"start\.euler_deg"):
        sitl_config(tilted, Ports(1, 2, 3, 4), tmp_path)
    higher = dataclasses.replace(sc, start=dataclasses.replace(sc.start, pos_ned_m=(0.0, 0.0, -8.0)))
    with pytest.raises(LoopbackError, match=r"start\.pos_ned_m\[2\].*takeoff_altitude_m"):
        sitl_config(higher, Ports(1, 2, 3, 4), tmp_path)
    owned = dataclasses.replace(sc, loopback=dataclasses.replace(lb, sitl={"noise": {"pos_variance_m2": 0.0}}))
    with pytest.raises(LoopbackError, match=r"noise\.pos_variance_m2 is set by the scenario"):
        sitl_config(owned, Ports(1, 2, 3, 4), tmp_path)


def test_paper_cases_fly_the_ideal_vehicle_and_the_product_case_a_realistic_one(tmp_path):
    for name in ("case_a", "case_b", "case_c"):
        cfg = load_sitl_config(sitl_config(scenario(name), Ports(1, 2, 3, 4), tmp_path))
        assert cfg.vehicle.output_latency_s == 0.0 and cfg.esc.telemetry_latency_s == 0.0
        assert cfg.estimator.attitude_latency_s == cfg.estimator.position_latency_s == 0.0
    shipped = tomllib.loads((SITL_DATA / "sitl.toml").read_text())
    cfg = load_sitl_config(sitl_config(scenario("hover_failure"), Ports(1, 2, 3, 4), tmp_path))
    assert cfg.vehicle.output_latency_s == shipped["vehicle"]["output_latency_s"] > 0.0
    assert cfg.esc.telemetry_latency_s > 0.0 and cfg.estimator.position_latency_s > 0.0
    assert cfg.noise.pos_variance_m2 == shipped["noise"]["pos_variance_m2"] > 0.0  # the default sensor noise
    assert cfg.wind.wind_ned_m_s == (2.0, 0.0, 0.0) and cfg.wind.gust_sd_m_s > 0.0


def test_plot_axes_ignore_numerical_noise_and_the_title_says_what_flew(tmp_path):
    from failsafe.model.record import FlightRecord
    from failsafe.tools.plots import MIN_SPAN, flight_title, plot_fig3, sensible_ylim

    lo, hi = sensible_ylim(np.full(100, 3.0) + 1e-13 * np.arange(100), MIN_SPAN["[deg]"])
    assert hi - lo == pytest.approx(1.05) and lo < 3.0 < hi  # not a 1e-13 deg axis
    lo, hi = sensible_ylim([0.0, 40.0, np.nan], MIN_SPAN["[deg]"])
    assert lo < 0.0 and hi > 40.0 and hi - lo == pytest.approx(42.0)
    assert sensible_ylim([np.nan], 1.0) is None
    spiky = np.concatenate([np.linspace(0.0, 0.5, 2000), [25.0, 30.0, 28.0]])  # a touchdown jolt at the end
    lo, hi = sensible_ylim(spiky, MIN_SPAN["[m]"])
    assert hi < 1.0 and lo < 0.01  # the spike does not set the scale
    rec = FlightRecord(running_motors=(1, 3), controller="reduced_attitude")
    for k in range(50):
        rec.append(k * 0.01, (0.0, 0.0, -1.0), (0.0, 0.0, -1.0), 1e-13 * k, 0.0, 7.47, (570.0, 0.0, 570.0, 0.0), False)
    title = flight_title("hover_failure", "loopback", "reduced_attitude", "paper_plus", "physical", "landed")
    assert title == "hover_failure (loopback): reduced_attitude on paper_plus, physical gyroscopics -> landed"
    (png,) = plot_fig3(rec, tmp_path, title=title)
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_offline_actuation_delays_and_a_frozen_reaction_are_refused_in_loopback(tmp_path):
    sc = scenario("hover_failure")
    for field in ("measurement_delay_s", "command_delay_s", "design_delay_s"):
        bad = dataclasses.replace(sc, actuation=dataclasses.replace(sc.actuation, **{field: 0.01}))
        with pytest.raises(LoopbackError, match=rf"actuation\.{field} = 0\.01 is an offline model"):
            sitl_config(bad, Ports(1, 2, 3, 4), tmp_path)
    frozen = dataclasses.replace(sc, start=dataclasses.replace(sc.start, reaction="hold"))
    with pytest.raises(LoopbackError, match=r"start\.reaction = 'hold' cannot be flown in loopback"):
        sitl_config(frozen, Ports(1, 2, 3, 4), tmp_path)


def test_actuation_motor_lag_is_flown_and_told_to_the_daemon(tmp_path):
    sc = scenario("hover_failure")
    sc = dataclasses.replace(
        sc, actuation=dataclasses.replace(sc.actuation, motor_time_constant_up_s=0.04, motor_time_constant_down_s=0.06)
    )
    plant = load_sitl_config(sitl_config(sc, Ports(1, 2, 3, 4), tmp_path)).load_airframe()
    daemon_cfg = tomllib.loads(failsafe_config(sc, Ports(1, 2, 3, 4), tmp_path, lockstep=True).read_text())
    model = load_airframe(daemon_cfg["airframe"])
    for af in (plant, model):
        assert (af.motor_time_constant_up_s, af.motor_time_constant_down_s) == (0.04, 0.06)


def test_the_uncontrolled_angle_is_unwrapped_in_the_plot():
    """A tumble through 180 deg draws as one curve (issue 12: angles are unwrapped)."""
    from failsafe.model.record import FlightRecord
    from failsafe.tools.plots import fig3_panels

    rec = FlightRecord(running_motors=(1, 3), controller="reduced_attitude")
    angles = np.radians(np.linspace(150.0, 210.0, 61))
    for k, a in enumerate(np.angle(np.exp(1j * angles))):  # wrapped into (-180, 180]
        rec.append(k * 0.01, (0.0, 0.0, -1.0), (0.0, 0.0, -1.0), 0.0, float(a), 7.47, (570.0, 0.0, 570.0, 0.0), False)
    (y,) = [v for name, _, v, _ in fig3_panels(rec) if name == "uncontrolled_angle"]
    assert np.max(np.abs(np.diff(y))) < 2.0  # no 360 deg jump
    assert y[-1] == pytest.approx(210.0)


def test_a_ctrl_c_is_kept_even_when_the_coroutine_swallows_the_cancellation():
    """sitl.harness.loopback.run_keeping_sigint: MAVSDK's streams can swallow the task's cancellation, and
    plain asyncio.run then returns normally and the Ctrl-C is lost (seen in CI)."""
    import asyncio
    import os
    import signal

    from sitl.harness.loopback import run_keeping_sigint

    async def swallowing():
        asyncio.get_running_loop().call_later(0.05, os.kill, os.getpid(), signal.SIGINT)
        try:
            await asyncio.sleep(5.0)
        except asyncio.CancelledError:
            pass  # what a library may do
        return "finished"

    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # as at a terminal, whatever ran pytest
    try:
        with pytest.raises(KeyboardInterrupt):
            run_keeping_sigint(swallowing())
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is put back
    finally:
        signal.signal(signal.SIGINT, before)

    async def plain():
        return 42

    assert run_keeping_sigint(plain()) == 42
