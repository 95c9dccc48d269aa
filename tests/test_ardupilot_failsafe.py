"""End to end on the real ArduCopter SITL: our daemon (ArduPilot adapter) lands a motor failure.

One ArduCopter instance, booted for the module at SIM_SPEEDUP 4 (EKF3 on GPS after ~41 s of
sim time), then flown at 1 (the daemon and the Lua script run on the wall clock).  Each test is
one flight (``sitl.harness.ardupilot_flights.fly_failure``): the real ``failsafe run --autopilot ardupilot``
monitors, GUIDED takes off to 5 m, the physics stops a rotor, the daemon detects it from
ArduPilot's telemetry, engages through birotor_failsafe.lua and lands.  The outcome is the
physics' touchdown (speed, tilt, position); the latencies come from the physics' JSON packet log.

Needs the binary: ``$ARDUPILOT_SITL`` or ``<repo>/../shared/ardupilot/bin/arducopter``.
"""

from __future__ import annotations

import dataclasses
import time

import pytest

from sitl.harness.ardupilot import BUILD_HINT, SCRIPT, ArduPilotSitl, find_arducopter
from sitl.harness.ardupilot_flights import FAILSAFE_PARAMS, daemon_config, fly_degraded, fly_failure
from sitl.harness.ardupilot_gcs import Gcs, wait_ready_to_fly

BINARY = find_arducopter()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(BINARY is None, reason=BUILD_HINT)]
FIGURES: list[dict] = []


@pytest.fixture(scope="module")
def vehicle():
    sitl = ArduPilotSitl(BINARY, speedup=4.0, params=FAILSAFE_PARAMS, scripts=(SCRIPT,))
    gcs = None
    t0 = time.monotonic()
    try:
        sitl.start()
        gcs = Gcs(sitl.gcs_port)
        wait_ready_to_fly(gcs)
        gcs.set_param("SIM_SPEEDUP", 1)
        yield sitl, gcs
    except Exception:
        print(sitl.logs())
        raise
    finally:
        if gcs is not None:
            gcs.close()
        sitl.stop()
        print(f"\nArduPilot failsafe flights ({time.monotonic() - t0:.0f} s wall):")
        for r in FIGURES:
            print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()})


def _acceptance(r: dict, motor: int, sitl) -> None:
    """Issue 9's landing acceptance, from the physics, and the daemon's path through the script."""
    assert r["detected_motor"] == motor, r
    assert r["detection_latency_ms"] is not None and r["detection_latency_ms"] < 200.0, r
    assert r["engagement_latency_ms"] is not None and r["engagement_latency_ms"] < 50.0, r
    assert r["engage_confirmed_ms"] is not None, "the script never said 'BRF: engaged'"
    assert r["daemon_aborted"] is None, r
    assert not [s for s in r["second_failures"] if s["event"] == "second_failure_out_of_scope"], r  # no false 'failed too'
    # issue 9's acceptance, from the physics
    assert r["touchdown_speed_m_s"] <= 0.5, r
    assert r["touchdown_distance_m"] <= 0.5, r
    assert r["touchdown_tilt_deg"] <= 30.0, r
    assert r["daemon_done"], "the daemon did not finish (touchdown ramp, disarm)"
    sitl_state = sitl.truth()
    assert sitl_state["touchdowns"][-1]["outcome"] == "landed", sitl_state["touchdowns"][-1]


def test_daemon_lands_real_arducopter_after_a_motor_failure(vehicle):
    """Motor 1 (pair 1-2); motor 3 of the other pair flies below on a heavier plant (docs/results.md has the
    4-motor campaign)."""
    sitl, gcs = vehicle
    r = fly_failure(sitl, gcs, 1)
    FIGURES.append(r)
    _acceptance(r, 1, sitl)
    # the reflex (failsafe_ardupilot.toml, detection.reflex): the script stopped the pair and the daemon took over
    assert r["reflex_configured"]["BRF_RFX_EN"] == 1.0 and r["reflex_configured"]["BRF_RFX_ACC"] == pytest.approx(
        441.26, abs=0.01
    ), r
    assert r["reflex_texts"] and r["reflex_texts"][0].startswith("BRF: reflex: motor 1 lost, 1 and 2 off"), r
    assert any("after the reflex" in t for _, t in gcs.texts), r["script_texts"]


def test_the_scripts_reflex_shortens_the_chain_against_todays_path(vehicle):
    """Issue 19's reflex, on by default in failsafe_ardupilot.toml: the daemon sets the script's detector (BRF_RFX_*,
    from its airframe) and the script names the lost motor from the IMU at ArduCopter's loop rate and stops its pair
    itself; the daemon acts on its "BRF: reflex" text and lands.  The whole chain (the failure -> the first changed
    motor output, physics time) of the module's default motor-1 flight is held against today's path, the same motor
    with the reflex off (the daemon's detection over the link), flown here in the same boot."""
    sitl, gcs = vehicle
    reflex = next((r for r in FIGURES if r.get("motor") == 1 and "case" not in r and "failure_to_output_ms" in r), None)
    if reflex is None:  # this test alone
        reflex = fly_failure(sitl, gcs, 1, name="reflex1")
        FIGURES.append(reflex)
    off = daemon_config(sitl.work_dir, "reflex_off", {"detection.reflex": {"enabled": False}})
    r = fly_failure(sitl, gcs, 1, config=off, name="plain1")
    FIGURES.append({"case": "reflex off (today's path)", **r})
    ratio = reflex["failure_to_output_ms"] / r["failure_to_output_ms"]
    FIGURES.append({"case": "chain, reflex over today's path", "ratio": ratio})
    assert r["reflex_configured"] == {"BRF_RFX_EN": 0.0} and r["reflex_texts"] == [], r
    # measured 16.7-18.3 ms with the reflex, 25.8-38.3 ms without; the frames are 0.83 ms
    assert reflex["failure_to_output_ms"] < r["failure_to_output_ms"], (reflex["failure_to_output_ms"], r["failure_to_output_ms"])
    _acceptance(r, 1, sitl)


def test_daemon_lands_real_arducopter_twelve_percent_heavier_than_its_file(vehicle):
    """Issue 18: the physics flies the airframe 12 % heavier (the backend's ``mass`` request); ArduCopter and the daemon
    keep paper_x.  The daemon learns it while monitoring, and the landing after motor 3's failure (the other pair)
    lands."""
    sitl, gcs = vehicle
    assert sitl.backend_request({"cmd": "mass", "mass_scale": 1.12})["ok"]
    try:
        r = fly_failure(sitl, gcs, 3, hover_s=8.0, name="heavier")
    finally:
        sitl.backend_request({"cmd": "mass", "mass_scale": 1.0})
    FIGURES.append({"case": "12 % heavier", **r})
    assert r["learned_hover_thrust_scale"] == pytest.approx(1.12, rel=0.03), r
    _acceptance(r, 3, sitl)


def test_a_chipped_propeller_is_reported_weak_and_never_engaged_on_real_arducopter(vehicle):
    """Issue 20: degraded is not failed.  Motor 1's propeller loses 20 % of its thrust in a GUIDED hover of the real
    ArduCopter: it flies on as a quad, and the daemon warns the GCS of a weak motor (its estimated loss about 0.2)
    and never engages."""
    sitl, gcs = vehicle
    r = fly_degraded(sitl, gcs, 1, 0.8)
    FIGURES.append(r)
    assert not r["engaged"] and not r["detected"], r
    assert [d["motor"] for d in r["motor_degraded"]] == [1], r
    assert 0.12 <= r["motor_degraded"][0]["lost"] <= 0.28 and r["degraded_reported_after_s"] <= 5.0, r
    assert any("motor 1 weak" in t for t in r["gcs_warnings"]), r["gcs_warnings"]
    assert r["height_min_m"] > 4.5 and r["tilt_max_deg"] < 30.0, r  # the quad held its hover (measured 4.89 m, 15.7 deg)
    assert r["land_touchdown"]["outcome"] == "landed", r


def test_a_hard_healthy_flight_in_gusts_never_engages_and_keeps_its_margin_on_real_arducopter(vehicle):
    """Issue 20's real-firmware false-alarm flights, one of `sitl firmware-soak`'s (seed 2026, flight 2: 2.3 m/s gusts;
    its 6.8 m/s dash, reversed at speed, and the stop, to keep the suite short): the daemon watches from the take-off
    to the disarm and never detects or engages; its own detector_peak stays below half the threshold."""
    from failsafe.core.settings import load_settings
    from sitl.harness.ardupilot_flights import DAEMON_CONFIG
    from sitl.harness.firmware_soak import draw_plan, fly_ardupilot

    sitl, gcs = vehicle
    threshold_s = load_settings(DAEMON_CONFIG).detection.model.cusum_threshold_s
    plan = draw_plan(2026, 2)
    r = fly_ardupilot(sitl, gcs, dataclasses.replace(plan, segments=plan.segments[3:5] + plan.segments[-1:]), threshold_s)
    FIGURES.append(r)
    assert r["engagements"] == 0 and r["detections"] == [] and r["motor_degraded"] == [], r
    assert r["touchdown"] == "landed" and r["max_speed_m_s"] > 5.0, r
    assert r["judged_s"] > 20.0 and r["peak_fraction_of_threshold"] < 0.5, r  # measured: 0, one-sample loss 0.03
    # the script's reflex judged the same flight (its BRF_RPK each second) and never fired; measured: 0
    assert r["reflex_texts"] == [] and r["reflex_peak_fraction_of_threshold"] is not None, r
    assert r["reflex_peak_fraction_of_threshold"] < 0.5, r


def test_script_releases_the_motors_when_the_daemon_dies_mid_landing(vehicle):
    """SIGKILL the daemon 2 s into the landing: the script's timeout hands the outputs back to ArduPilot.
    Last in the module: what ArduPilot then does on three rotors (reported) may leave the vehicle
    where no further flight starts."""
    sitl, gcs = vehicle
    r = fly_failure(sitl, gcs, 1, kill_after_s=2.0, name="killed")
    FIGURES.append(r)
    assert r["killed_at_height_m"] > 1.0, r  # mid-landing
    assert r["release_after_kill_sim_ms"] is not None, "ArduPilot's own outputs never came back"
    # BRF_TIMEOUT_MS (100 ms) from the last command, checked by the 400 Hz loop; the kill itself lands between two commands
    assert r["release_after_kill_sim_ms"] <= 100.0 + 40.0, r
    assert any("released after" in t for t in r["script_texts"]), r["script_texts"]
