"""End to end on the real PX4 v1.16.1 SITL: the real daemon (``failsafe run --autopilot px4-dds``) after a motor
failure in our physics, over DDS ``ActuatorMotors`` (``sitl.harness.px4.fly_dds_failure``).

Its own PX4 instance (a crash leaves PX4's EKF2 unable to pass its preflight checks again without a reboot, so
this flight cannot share tests/test_px4_sitl.py's instance); the binaries at ``$PX4_SITL_DIR`` or
``../shared/px4``, else the module is skipped.
"""

import asyncio
import json

import pytest

from sitl.harness.processes import free_udp_ports
from sitl.harness.px4 import Px4Sitl, add_companion_link, find_px4_dir, fly_dds_failure, mavsdk_takeoff

PX4_DIR = find_px4_dir()
if PX4_DIR is None:
    pytest.skip(
        "PX4 v1.16.1 SITL not found: set PX4_SITL_DIR or place it at ../shared/px4 (bin/px4, run_px4_sih.sh; see its BUILD.md)",
        allow_module_level=True,
    )

pytestmark = [pytest.mark.slow, pytest.mark.exclusive]  # the simulator and the daemon in real time


@pytest.fixture(scope="module")
def px4():
    with Px4Sitl(PX4_DIR, agent=True) as p:
        p.sim_request({"cmd": "pace", "realtime": True})  # idle in lockstep it takes 1.3 cores (tests/test_px4_sitl.py)
        yield p


@pytest.fixture(scope="module")
def companion_port(px4):
    """The daemon's own PX4 MAVLink instance (as TELEM2 on a vehicle), and the simulator in real time (the daemon is)."""
    (port,) = free_udp_ports(1)
    add_companion_link(px4, port)
    px4.sim_request({"cmd": "pace", "realtime": True})
    return port


def test_daemon_px4_dds_lands_after_a_motor_failure_in_our_physics(px4, mavsdk_system, companion_port):
    """The daemon monitors from before takeoff on its own PX4 MAVLink instance (``mavlink start -m onboard``) and
    DDS; MAVSDK takes off to 5 m; the motor stops in our physics; the daemon detects it (model detector:
    HIGHRES_IMU + ACTUATOR_OUTPUT_STATUS), switches PX4 to OFFBOARD over MAVLink and flies the birotor over DDS
    ActuatorMotors to the ground.

    Asserted: detection, the OFFBOARD switch, PX4 applying the daemon's ActuatorMotors (NaN on both stopped
    motors, seen in HIL_ACTUATOR_CONTROLS), the daemon's EKF2_DELAY_MAX check passed (PX4_PARAMS: 100 ms; the
    SITL default 200 ms crashed every landing, README "PX4 v1.16"), and the landing acceptance: <= 0.5 m/s,
    <= 0.5 m from the site, <= 30 deg at touchdown and upright at rest, all from the physics.  Motor 1 (motors 1+2
    off: pair 3-4 flies); the other spin direction flies below on a heavier plant."""
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    motor = 1
    tel, act = TelemetryAsync(mavsdk_system), ActionAsync(mavsdk_system)
    r = fly_dds_failure(px4, lambda _name, alt_m: asyncio.run(mavsdk_takeoff(tel, act, alt_m)), companion_port, motor)
    print("PX4 DDS daemon flight:", json.dumps(r))
    assert r["detected_motor"] == motor, r
    assert r["detection_latency_sim_ms"] < 100.0, r
    assert r["control_confirmed"] is not None, "PX4 never confirmed OFFBOARD"
    assert r["applied_after_detection_sim_ms"] is not None and r["applied_after_detection_sim_ms"] < 60.0, r
    # issue 19: the whole chain, the failure -> PX4's first outputs with the pair stopped (measured 28.0 ms: 16 + 12)
    assert r["failure_to_output_ms"] is not None and r["failure_to_output_ms"] < 80.0, r
    assert r["daemon_aborted"] is None, r
    assert r["dds_other_publisher"] is None and r["second_failure_out_of_scope"] is None, r
    assert r["vehicle_config"] is not None and r["vehicle_config"]["event"] == "vehicle_config_checked", r["vehicle_config"]
    assert r["ok"], (f"landing acceptance not met on PX4: {r['touchdown_speed_m_s']:.2f} m/s, {r['touchdown_tilt_deg']:.0f} deg, "
                     f"{r['touchdown_distance_m']:.2f} m ({r['touchdown_outcome']}), {r['rest_tilt_deg']:.0f} deg at rest")  # fmt: skip


def test_daemon_px4_dds_lands_a_plant_twelve_percent_heavier_than_its_file(px4, mavsdk_system, companion_port):
    """Issue 18: the physics flies the airframe 12 % heavier (the simulator's ``mass`` request); PX4 and the daemon
    keep paper_x.  The daemon learns it while monitoring, and the landing after motor 4's failure lands (the other
    spin direction than the test above: 1+2 off flies pair 3-4, 4+3 off flies 1-2)."""
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    tel, act = TelemetryAsync(mavsdk_system), ActionAsync(mavsdk_system)
    assert px4.sim_request({"cmd": "mass", "mass_scale": 1.12})["ok"]
    try:
        r = fly_dds_failure(
            px4, lambda _name, alt_m: asyncio.run(mavsdk_takeoff(tel, act, alt_m)), companion_port, 4, hover_s=8.0
        )
    finally:
        px4.sim_request({"cmd": "mass", "mass_scale": 1.0})
    print("PX4 DDS daemon flight, 12 % heavier:", json.dumps(r))
    assert r["learned_hover_thrust_scale"] == pytest.approx(1.12, rel=0.03), r
    assert r["detected_motor"] == 4 and r["daemon_aborted"] is None, r
    assert r["applied_after_detection_sim_ms"] is not None and r["applied_after_detection_sim_ms"] < 60.0, r
    assert r["dds_other_publisher"] is None and r["second_failure_out_of_scope"] is None, r
    assert r["ok"], (f"landing acceptance not met on PX4: {r['touchdown_speed_m_s']:.2f} m/s, {r['touchdown_tilt_deg']:.0f} deg, "
                     f"{r['touchdown_distance_m']:.2f} m ({r['touchdown_outcome']}), {r['rest_tilt_deg']:.0f} deg at rest")  # fmt: skip
