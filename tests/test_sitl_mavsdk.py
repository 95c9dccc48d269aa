"""Acceptance: the SITL driven by MAVSDK 4.x, the real client, over loopback UDP.

MAVSDK's action/param/offboard calls are never cancelled here (cancelling one and then
destroying Mavsdk hangs the process, see the MAVSDK note); only telemetry
subscriptions are wrapped in timeouts.
"""

import asyncio
import json
import math
import time
from contextlib import aclosing

import pytest
from mavsdk import log_subscribe
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.failure import FailureAsync, FailureError, FailureResult, FailureType, FailureUnit
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
from mavsdk.asyncio.plugins.offboard import ActuatorControl, ActuatorControlGroup, OffboardAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync

from sitl.harness.processes import free_udp_ports

from .sitl_proc import SitlProcess, ideal_config

pytestmark = pytest.mark.slow
log_subscribe(lambda level, msg, file, line: True)  # keep MAVSDK's own log out of the test output

W_MAX = 630.0
HOVER_FRACTION = 404.5 / W_MAX  # quad hover speed of the paper airframe / w_max


async def first(gen_factory, pred=lambda x: True, timeout=10.0):
    """The first item of a MAVSDK subscription that satisfies ``pred`` (safe to time out)."""

    async def go():
        async with aclosing(gen_factory()) as g:
            async for item in g:
                if pred(item):
                    return item

    return await asyncio.wait_for(go(), timeout)


async def connect(url: str, component: ComponentType):
    drone = Mavsdk(Configuration.create_with_component_type(component))
    await drone.add_any_connection(url)
    system = await drone.first_autopilot(timeout_s=15.0)
    assert system is not None, "MAVSDK did not discover the SITL"
    return drone, system


def test_mavsdk_takeoff_hold_then_motor_failure_crashes(tmp_path):
    gcs_port, onboard_port = free_udp_ports(2)
    report = tmp_path / "report.json"
    sitl = SitlProcess(
        "--param",
        "SYS_FAILURE_EN=1",
        "--speed",
        "2",
        "--report",
        str(report),
        onboard_remote=onboard_port,
        gcs_remote=gcs_port,
    )

    async def scenario():
        drone, system = await connect(f"udpin://127.0.0.1:{gcs_port}", ComponentType.GROUND_STATION)
        try:
            tel, act, fail = TelemetryAsync(system), ActionAsync(system), FailureAsync(system)
            assert await first(tel.subscribe_health_all_ok, lambda ok: ok)
            health = await tel.health()
            assert health.is_home_position_ok and health.is_armable
            assert await first(tel.subscribe_landed_state) == LandedState.ON_GROUND
            assert await act.get_takeoff_altitude() == pytest.approx(2.5)
            await act.set_takeoff_altitude(5.0)
            assert await act.get_takeoff_altitude() == pytest.approx(5.0)
            await act.arm()
            await act.takeoff()
            assert await first(tel.subscribe_flight_mode, lambda m: m == FlightMode.TAKEOFF) == FlightMode.TAKEOFF
            await first(tel.subscribe_flight_mode, lambda m: m == FlightMode.HOLD, timeout=20.0)
            await asyncio.sleep(2.0)  # settle (4 s of sim time at --speed 2)
            alts = []
            t_end = time.monotonic() + 2.0
            async with aclosing(tel.subscribe_position()) as g:
                async for pos in g:
                    alts.append(pos.relative_altitude_m)
                    if time.monotonic() > t_end:
                        break
            assert len(alts) > 10
            assert max(abs(a - 5.0) for a in alts) <= 0.1, (min(alts), max(alts))
            pos = await tel.position()
            assert pos.latitude_deg == pytest.approx(47.397742, abs=1e-5)
            assert pos.longitude_deg == pytest.approx(8.545594, abs=1e-5)
            assert pos.absolute_altitude_m == pytest.approx(488.0 + 0.095 + 5.0, abs=0.15)  # home is the resting CoM height
            pv = await tel.position_velocity_ned()
            assert pv.position.down_m == pytest.approx(-5.095, abs=0.1)
            att = await first(tel.subscribe_attitude_euler)
            assert abs(att.roll_deg) < 5.0 and abs(att.pitch_deg) < 5.0
            assert await first(tel.subscribe_landed_state) == LandedState.IN_AIR
            assert await tel.armed()
            # motor 1 off through MAVSDK's failure plugin; no companion is attached
            await fail.inject(FailureUnit.SYSTEM_MOTOR, FailureType.OFF, 1)
            crash = await first(tel.subscribe_status_text, lambda st: "crashed" in st.text, timeout=15.0)
            assert crash.text.startswith("Touchdown: crashed")
            assert await first(tel.subscribe_landed_state, lambda s: s == LandedState.ON_GROUND, timeout=5.0)
            assert not await first(tel.subscribe_armed, lambda a: not a, timeout=5.0)
        finally:
            drone.destroy()

    try:
        sitl.start()
        asyncio.run(scenario())
    finally:
        rc = sitl.stop()
    assert rc == 0
    rep = json.loads(report.read_text())
    assert rep["outcome"] == "crashed"
    assert rep["failures"][0]["motor"] == 1 and rep["failures"][0]["kind"] == "motor_off"
    td = rep["touchdowns"][0]
    assert td["vertical_speed_m_s"] > 1.0 or td["tilt_deg"] > 30.0
    log = sitl.log_text()
    assert "MAV_CMD_INJECT_FAILURE: Failure injected: motor 1 OFF" in log
    assert "Touchdown: crashed" in log


def test_mavsdk_failure_plugin_is_disabled_without_sys_failure_en():
    gcs_port, onboard_port = free_udp_ports(2)
    sitl = SitlProcess(onboard_remote=onboard_port, gcs_remote=gcs_port)

    async def scenario():
        drone, system = await connect(f"udpin://127.0.0.1:{gcs_port}", ComponentType.GROUND_STATION)
        try:
            fail = FailureAsync(system)
            await asyncio.sleep(1.5)  # the failure plugin reads SYS_FAILURE_EN when it starts
            with pytest.raises(FailureError) as err:
                await fail.inject(FailureUnit.SYSTEM_MOTOR, FailureType.OFF, 1)
            assert err.value.result == FailureResult.DISABLED
        finally:
            drone.destroy()

    try:
        sitl.start()
        asyncio.run(scenario())
    finally:
        rc = sitl.stop()
    assert rc == 0
    assert "INJECT_FAILURE" not in sitl.log_text()  # MAVSDK did not even send it


def controls(values):
    return ActuatorControl([ActuatorControlGroup(list(values) + [math.nan] * 4)])


def quiet_config(tmp_path):
    """sitl/data/sitl.toml without sensor or rpm noise and latencies: equal rotor speeds then give no
    attitude drift to speak of, and ESC_STATUS reports the commanded rpm exactly."""
    return ideal_config(tmp_path, noise=False)


def test_mavsdk_offboard_actuator_control_is_obeyed(tmp_path):
    (onboard_port,) = free_udp_ports(1)
    sitl = SitlProcess(
        "--start",
        "sitl/data/starts/hover.toml",
        onboard_remote=onboard_port,
        gcs_remote=free_udp_ports(1)[0],
        config=quiet_config(tmp_path),
    )
    u = HOVER_FRACTION

    async def scenario():
        # MAVSDK as the companion computer (1/195) on the onboard link
        drone, system = await connect(f"udpin://127.0.0.1:{onboard_port}", ComponentType.COMPANION_COMPUTER)
        try:
            tel, off, direct = TelemetryAsync(system), OffboardAsync(system), MavlinkDirectAsync(system)
            assert await first(tel.subscribe_flight_mode) == FlightMode.HOLD
            await off.set_actuator_control(controls([u] * 4))
            await asyncio.sleep(0.3)
            await off.start()
            assert await first(tel.subscribe_flight_mode, lambda m: m == FlightMode.OFFBOARD, timeout=5.0)
            out = await first(tel.subscribe_actuator_output_status)
            assert out.actuator[:4] == pytest.approx([u] * 4, abs=1e-6)
            # ESC telemetry decoded by MAVSDK's own (upstream) message definitions
            esc = json.loads((await first(lambda: direct.subscribe_message("ESC_STATUS"))).fields_json)
            assert esc["rpm"] == [round(u * W_MAX * 60 / (2 * math.pi))] * 4
            info = json.loads((await first(lambda: direct.subscribe_message("ESC_INFO"))).fields_json)
            assert info["info"] == 0b1111 and info["failure_flags"] == [0, 0, 0, 0] and info["count"] == 4

            # less thrust: the vehicle sinks; more: it climbs (open loop: equal speeds give no torque,
            # so it only drifts slowly from the small body rates it had when OFFBOARD started)
            await off.set_actuator_control(controls([0.9 * u] * 4))
            await asyncio.sleep(1.0)
            sink = (await first(tel.subscribe_position_velocity_ned)).velocity.down_m_s
            assert sink > 1.0
            out = await first(tel.subscribe_actuator_output_status, lambda o: abs(o.actuator[0] - 0.9 * u) < 1e-6, timeout=2.0)
            assert out.actuator[:4] == pytest.approx([0.9 * u] * 4, abs=1e-6)
            await off.set_actuator_control(controls([1.1 * u] * 4))
            await asyncio.sleep(1.5)
            climb = (await first(tel.subscribe_position_velocity_ned)).velocity.down_m_s
            assert climb < -0.5
            att = await first(tel.subscribe_attitude_euler)
            assert abs(att.roll_deg) < 20.0 and abs(att.pitch_deg) < 20.0
            # stop: MAVSDK requests HOLD and the SITL's own autopilot takes over again
            await off.stop()
            assert await first(tel.subscribe_flight_mode, lambda m: m == FlightMode.HOLD, timeout=5.0)
            await asyncio.sleep(2.0)
            vz = (await first(tel.subscribe_position_velocity_ned)).velocity.down_m_s
            assert abs(vz) < 0.5
            assert await tel.armed()
        finally:
            drone.destroy()

    try:
        sitl.start()
        asyncio.run(scenario())
    finally:
        rc = sitl.stop()
    assert rc == 0
    log = sitl.log_text()
    assert "companion 1/195 accepted" in log
    assert "MAV_CMD_DO_SET_MODE: Offboard" in log
    assert "Touchdown" not in log
