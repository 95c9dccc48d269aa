"""The real ArduCopter SITL firmware on our JSON physics, and the ArduPilot Lua output path.

One ArduCopter instance is booted for the whole module (its EKF takes ~41 s of sim time to use
GPS).  It runs at SIM_SPEEDUP 4 (about 3x real time on 2 cores) for the boot and the healthy
flight, and at 1 otherwise: for the script's rate and latency, which are wall-clock figures, and while
it waits between tests (idle at 4 it takes 0.76 of a core).

Needs the binary: ``$ARDUPILOT_SITL`` or ``<repo>/../shared/ardupilot/bin/arducopter``.
"""

from __future__ import annotations

import math
import os
import statistics
import time

import numpy as np
import pytest

from failsafe.model.airframe import load_airframe
from failsafe.model.resources import data_file
from sitl.harness.ardupilot import BUILD_HINT, SCRIPT, ArduPilotSitl, find_arducopter
from sitl.harness.ardupilot_flights import fly_healthy, sim_wait
from sitl.harness.ardupilot_gcs import Gcs, wait_ready_to_fly
from sitl.harness.identification import ISSUE_18_PLANT, issue_18_truth, relative_errors

BINARY = find_arducopter()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(BINARY is None, reason=BUILD_HINT)]

SPEEDUP = 4.0
COMPANION = (1, 191)  # the script's defaults BRF_SYSID / BRF_COMPID
TIMEOUT_MS = 100  # BRF_TIMEOUT_MS default
RESULTS: dict = {}


class Companion:
    """A stand-in for the companion computer on SERIAL1: pymavlink, SET_ACTUATOR_CONTROL_TARGET."""

    def __init__(self, port: int):
        os.environ["MAVLINK20"] = "1"
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=COMPANION[0], source_component=COMPANION[1], dialect="ardupilotmega"
        )
        self.conn.wait_heartbeat(timeout=30)

    def send(
        self, controls, *, sysid: int = COMPANION[0], compid: int = COMPANION[1], time_usec=0, target=(1, 1), group=0
    ) -> int:
        """One command (``time_usec`` a number or a function of nothing); returns the monotonic ns just before
        it went on the wire."""
        mav = self.conn.mav
        mav.srcSystem, mav.srcComponent = sysid, compid
        c = list(controls) + [0.0] * (8 - len(controls))
        stamp = time_usec() if callable(time_usec) else time_usec
        t = time.monotonic_ns()
        mav.set_actuator_control_target_send(stamp, group, target[0], target[1], c)
        return t

    def stream(self, controls, seconds: float, rate_hz: float = 100.0, **kw) -> tuple[int, int]:
        """Send at ``rate_hz`` for ``seconds`` wall; (first, last) send times in monotonic ns."""
        first = last = self.send(controls, **kw)
        period = 1.0 / rate_hz
        nxt = time.monotonic() + period
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.conn.recv_match(blocking=False)
            time.sleep(max(0.0, nxt - time.monotonic()))
            nxt += period
            last = self.send(controls, **kw)
        return first, last

    def close(self) -> None:
        self.conn.close()


def pwm_of(controls) -> list[int]:
    return [int(math.floor(1000 + c * 1000 + 0.5)) for c in controls]


@pytest.fixture(scope="module")
def vehicle():
    params = {
        "SCR_ENABLE": 1,  # Lua scripting on; birotor_failsafe.lua is in the instance's scripts/
        "DISARM_DELAY": 0,  # test harness: stay armed on the ground between the script tests
        # the identification test's DataFlash log: RATE (the mixer's inputs, bit 0 ATTITUDE_FAST) and IMU (bit 18
        # IMU_FAST) at the loop rate on ArduCopter's default LOG_BITMASK 180222; a file per arming in logs/
        "LOG_BITMASK": 180222 | 1 | 1 << 18,
    }
    sitl = ArduPilotSitl(BINARY, speedup=SPEEDUP, params=params, scripts=(SCRIPT,))
    t0 = time.monotonic()
    gcs = None
    try:
        sitl.start()
        gcs = Gcs(sitl.gcs_port)
        RESULTS["boot_to_ready_wall_s"] = wait_ready_to_fly(gcs)
        RESULTS["boot_to_ready_sim_s"] = sitl.truth()["sim_time_s"]
        # idle at 4 it takes 0.76 of a core, at 1 0.22 (measured): from the other workers' tests while this one waits
        gcs.set_param("SIM_SPEEDUP", 1)
        yield sitl, gcs
    except Exception:
        print(sitl.logs())
        raise
    finally:
        if gcs is not None:
            gcs.close()
        sitl.stop()
        RESULTS["module_wall_s"] = time.monotonic() - t0
        print("\nArduPilot SITL figures:", RESULTS)


def test_healthy_flight_takeoff_loiter_and_guided_move(vehicle):
    sitl, gcs = vehicle
    # birotor_quad.parm (inline comments and all) is what ArduCopter runs with
    assert gcs.get_param("FRAME_TYPE") == 1 and gcs.get_param("MOT_THST_EXPO") == 1.0
    gcs.set_param("SIM_SPEEDUP", SPEEDUP)
    r = fly_healthy(sitl, gcs, alt_m=5.0, hold_s=10.0, move_m=10.0)
    RESULTS.update({k: r[k] for k in ("loiter_max_height_error_m", "loiter_max_horizontal_drift_m", "move_arrival_s")})
    RESULTS["move_max_error_after_arrival_m"] = r["move_max_error_after_arrival_m"]
    RESULTS["lockstep_frames_per_s_wall"] = r["wall_frames_per_s"]
    assert r["loiter_samples"] > 30
    assert r["loiter_max_height_error_m"] <= 0.2, r
    assert r["move_max_error_after_arrival_m"] <= 0.5, r
    assert not r["touchdowns"], "touched the ground during the healthy flight"
    # land for the script tests on the ground (ArduPilot's LAND; the physics classifies the touchdown)
    gcs.rc_override = None
    gcs.set_mode("LAND")
    deadline = time.monotonic() + 60.0
    while not sitl.truth()["touchdowns"]:
        assert time.monotonic() < deadline, "LAND did not reach the ground"
        time.sleep(0.1)
    td = sitl.truth()["touchdowns"][0]
    RESULTS["land_touchdown_speed_m_s"] = td["vertical_speed_m_s"]
    assert td["outcome"] == "landed", td


@pytest.fixture(scope="module")
def armed_on_ground(vehicle):
    sitl, gcs = vehicle
    gcs.set_param("SIM_SPEEDUP", 1)  # the script's rate and latency are wall-clock figures
    gcs.wait(lambda: not gcs.armed(), 20.0, "ArduPilot's disarm after LAND")
    gcs.set_mode("GUIDED")
    gcs.arm()
    sim_wait(sitl, 0.5)
    comp = Companion(sitl.companion_port)
    yield sitl, gcs, comp
    comp.close()


def test_a_vehicle_its_file_does_not_describe_is_identified_from_arducopters_dataflash_log(vehicle, tmp_path):
    """Issue 18's identification acceptance on the real ArduCopter: our physics flies thrust coefficient x0.88,
    inertia x(1.25, 0.85, 1.15) and motor lag 45/70 ms (the backend's ``plant`` request; ArduCopter keeps its
    tuning); the manoeuvre's steps in GUIDED; ``failsafe identify`` (a fresh process) reads the .BIN ArduCopter
    wrote (the outputs rebuilt from RATE through its mixer and offset to RCOU, which is 10 Hz): the thrust coefficient,
    the roll and pitch inertia within 10 %, the motor lag within 20 %, the hover thrust ratio within 3 %.  GUIDED turns
    at a smoothed yaw rate, and its yaw does not separate the yaw inertia from the drag-torque coefficient: identify
    keeps the base file's for both (measured: 4.39e-3 +- 8 % and 4.1e-7 +- 35 %, against 5.405e-3 and 8e-7)."""
    import json
    import subprocess

    from failsafe.core import manoeuvre as mv
    from sitl.harness.ardupilot_flights import fly_identification
    from sitl.harness.loopback import BIN

    sitl, gcs = vehicle
    gcs.rc_override = None
    gcs.set_param("SIM_SPEEDUP", SPEEDUP)
    gcs.wait(lambda: not gcs.armed(), 30.0, "ArduPilot's disarm after the last test's LAND")
    sim_wait(sitl, 3.0)  # at rest, its land detector and EKF settled (arming at once said "Leaning")
    assert sitl.backend_request({"cmd": "plant", **ISSUE_18_PLANT})["ok"]
    try:
        r = fly_identification(sitl, gcs, mv.schedule(1), log=lambda *a: None)
    finally:
        sitl.backend_request({"cmd": "plant"})
        gcs.set_param("SIM_SPEEDUP", 1)
    assert [t["outcome"] for t in r["touchdowns"]][-1:] == ["landed"], r
    logs = sorted((sitl.work_dir / "logs").glob("*.BIN"), key=lambda p: p.stat().st_mtime)
    assert logs, f"ArduCopter wrote no DataFlash log in {sitl.work_dir / 'logs'}"
    binlog = tmp_path / "flight.BIN"
    binlog.write_bytes(logs[-1].read_bytes())
    p = subprocess.run([str(BIN / "failsafe"), "identify", str(binlog), "--mass-kg", "1.2", "--out", str(tmp_path / "ap.toml"),
                        "--report", str(tmp_path / "ap.json")], capture_output=True, text=True, timeout=300)  # fmt: skip
    print(p.stdout)
    assert p.returncode == 0, p.stderr
    got = json.loads((tmp_path / "ap.json").read_text())
    ident = got["identified"]
    truth = issue_18_truth(load_airframe(data_file("failsafe", "airframes", "paper_x.toml")))
    errors = relative_errors(ident, truth)
    RESULTS["identification_relative_errors"] = errors
    print("ArduCopter identification, relative errors:", json.dumps(errors), "hover:", got["hover_thrust_scale"])
    for key in ("thrust_coeff_n_s2", "motor_time_constant_up_s", "motor_time_constant_down_s"):
        rel = 0.2 if key.startswith("motor_time") else 0.1
        np.testing.assert_allclose(ident[key]["value"], truth[key], rtol=rel, err_msg=key)
        assert got["written"][key] == "identified", key
    np.testing.assert_allclose(ident["inertia_diag_kg_m2"]["value"][:2], truth["inertia_diag_kg_m2"][:2], rtol=0.1)
    assert got["written"]["inertia_diag_kg_m2"][:2] == ["identified", "identified"]
    assert got["written"]["inertia_diag_kg_m2"][2] == "base" and got["written"]["drag_coeff_n_m_s2"] == "base", got["written"]
    assert got["hover_thrust_scale"]["value"] == pytest.approx(1 / 0.88, rel=0.03)
    assert any("offset to RCOU" in n for n in got["notes"]), got["notes"]


def test_script_loads_and_reports_its_loop_rate(armed_on_ground):
    sitl, gcs, _ = armed_on_ground
    # its parameter table exists (the "BRF: loaded" STATUSTEXT goes out at boot, before a GCS may be heard)
    assert gcs.get_param("BRF_TIMEOUT_MS") == TIMEOUT_MS
    assert gcs.get_param("BRF_COMPID") == COMPANION[1]
    assert gcs.get_param("BRF_PERIOD_MS") == 1
    t0 = time.monotonic()
    time.sleep(3.5)
    rates = [v for t, v in gcs.named.get("BRF_HZ", []) if t > t0]
    assert rates, "no BRF_HZ NAMED_VALUE_FLOAT from the script"
    RESULTS["script_loop_hz_idle"] = statistics.median(rates)
    assert min(rates) > 50.0, rates
    # for the record: what BRF_PERIOD_MS = 0 (no yield) would give
    gcs.set_param("BRF_PERIOD_MS", 0)
    t0 = time.monotonic()
    time.sleep(2.5)
    gcs.set_param("BRF_PERIOD_MS", 1)
    spin = [v for t, v in gcs.named.get("BRF_HZ", []) if t > t0]
    RESULTS["script_loop_hz_busy_spin"] = max(spin) if spin else None


def test_script_ignores_commands_from_another_system(armed_on_ground):
    sitl, gcs, comp = armed_on_ground
    n_texts = len(gcs.texts)
    cmd = (0.20, 0.24, 0.28, 0.32)
    t0, _ = comp.stream(cmd, 0.5, sysid=2)
    comp.stream(cmd, 0.5, compid=190)
    comp.stream((0.2, float("nan"), 0.2, 0.2), 0.2)  # the right companion, but NaN: rejected whole
    comp.stream((0.2, 0.2, 1.5, 0.2), 0.2)  # out of range
    hit = sitl.backend_request({"cmd": "servo_match", "since_mono_ns": t0, "pwm_us": pwm_of(cmd), "tolerance_us": 1})
    assert not hit["found"], hit
    texts = [t for _, t in gcs.texts[n_texts:]]
    assert any("BRF: ignored" in t and "from 2/191" in t for t in texts), texts
    assert not any("BRF: engaged" in t for t in texts), texts
    for pwm in ([1200, 1000, 1200, 1200], [1200, 1200, 2000, 1200]):
        assert not sitl.backend_request({"cmd": "servo_match", "since_mono_ns": t0, "pwm_us": pwm, "tolerance_us": 1})["found"]


def _boot_us(gcs):
    """A stamp on the autopilot's boot clock: its latest ATTITUDE's time_boot_ms (streamed at 50 Hz) plus the
    wall time since it came."""
    m = gcs.message("ATTITUDE")
    assert m is not None, "no ATTITUDE on the GCS link"
    return int(m.time_boot_ms * 1000 + (time.time() - m._timestamp) * 1e6)


def _servo_rows(sitl, since_ns: int, page: int = 400) -> list:
    """Every frame the physics got since ``since_ns``, in pages that fit one control datagram."""
    rows = []
    while True:
        part = sitl.backend_request({"cmd": "servo_log", "since_mono_ns": since_ns, "limit": page})["rows"]
        rows += part
        if len(part) < page:
            return rows
        since_ns = part[-1][0] + 1


def test_script_refuses_stale_replayed_and_misaddressed_commands(armed_on_ground):
    """BRF_MAX_AGE_MS: a command stamped 3 s before the autopilot's clock is refused; addressed to another system,
    component or control group, too; and within an engagement an older stamp than the newest applied (an old command
    replayed into the live stream) never reaches the motors while the live stream does."""
    sitl, gcs, comp = armed_on_ground
    gcs.request_interval(30, 50.0)  # ATTITUDE, for the boot clock
    gcs.wait(lambda: gcs.message("ATTITUDE") is not None, 5.0, "ATTITUDE")
    assert gcs.get_param("BRF_MAX_AGE_MS") == 500
    live, old = (0.21, 0.25, 0.29, 0.33), (0.33, 0.29, 0.25, 0.21)
    t0, _ = comp.stream(old, 0.4, time_usec=lambda: _boot_us(gcs) - 3_000_000)
    comp.stream(old, 0.2, target=(2, 1))
    comp.stream(old, 0.2, target=(1, 5))
    comp.stream(old, 0.2, group=1)
    assert not sitl.backend_request({"cmd": "servo_match", "since_mono_ns": t0, "pwm_us": pwm_of(old), "tolerance_us": 1})[
        "found"
    ]
    assert not any("BRF: engaged" in t for w, t in gcs.texts if w > t0 * 1e-9), gcs.texts[-5:]
    # the live stream engages; each period the old command follows it, stamped 200 ms earlier (fresh enough)
    t1 = time.monotonic_ns()
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        now_us = _boot_us(gcs)
        comp.send(live, time_usec=now_us)
        comp.send(old, time_usec=now_us - 200_000)
        comp.conn.recv_match(blocking=False)
        time.sleep(0.01)
    assert sitl.backend_request({"cmd": "servo_match", "since_mono_ns": t1, "pwm_us": pwm_of(live), "tolerance_us": 1})["found"]
    assert not sitl.backend_request({"cmd": "servo_match", "since_mono_ns": t1, "pwm_us": pwm_of(old), "tolerance_us": 1})[
        "found"
    ]
    gcs.wait_text(r"BRF: released", 5.0, since=t1 * 1e-9)
    # the rejections are reported at most every 5 s; the last ones were the replays
    said = gcs.wait_text(r"BRF: ignored \d+, last replayed, \d+ us old", 6.0, since=t1 * 1e-9)
    RESULTS["script_replay_text"] = said


def test_script_survives_100k_fuzzed_datagrams_and_applies_nothing_from_another_system(armed_on_ground):
    """80,000 SET_ACTUATOR_CONTROL_TARGET from other system/component ids (random controls, NaN and inf among them,
    random stamps and targets) and 20,000 datagrams of random bytes on the companion's port: ArduCopter and the
    script keep running, no output leaves ArduPilot's own armed idle, nothing engages; then the companion's command
    is applied as before."""
    import random

    sitl, gcs, comp = armed_on_ground
    rng = random.Random(20)
    mav = comp.conn.mav
    specials = (float("nan"), float("inf"), -float("inf"), -1.0, 2.0, 0.0, 1.0)
    t0 = time.monotonic_ns()
    sent = 0
    for k in range(100_000):
        if k % 5 == 4:
            comp.conn.write(rng.randbytes(rng.randrange(1, 300)))  # from the companion's own address
        else:
            sysid, compid = rng.randrange(1, 256), rng.randrange(0, 256)
            if (sysid, compid) == COMPANION:
                compid = 190
            mav.srcSystem, mav.srcComponent = sysid, compid
            c = [rng.choice(specials) if rng.random() < 0.2 else rng.random() for _ in range(8)]
            mav.set_actuator_control_target_send(
                rng.randrange(0, 2**63), rng.choice((0, 0, 1, 2)), rng.choice((1, 1, 0, 2)), rng.choice((1, 0, 5)), c
            )
        sent += 1
        if k % 500 == 499:
            time.sleep(0.02)  # about 25,000 a second: the port's queue, not the sender, is the limit
    t_end = time.monotonic_ns()
    mav.srcSystem, mav.srcComponent = COMPANION
    rows = _servo_rows(sitl, t0)
    assert rows and rows[-1][0] >= t_end - 200_000_000, "the physics saw no frames through the fuzz"
    high = [r for r in rows if any(p >= 1200 for p in r[3])]
    assert not high, high[:3]  # ArduPilot's own armed idle throughout: no foreign command applied
    assert not any("BRF: engaged" in t for w, t in gcs.texts if w > t0 * 1e-9)
    t1 = time.monotonic()
    gcs.wait(lambda: any(w > t1 for w, _ in gcs.named.get("BRF_HZ", [])), 5.0, "BRF_HZ after the fuzz (the script runs)")
    cmd = (0.23, 0.23, 0.23, 0.23)
    t2, _ = comp.stream(cmd, 0.3)
    assert sitl.backend_request({"cmd": "servo_match", "since_mono_ns": t2, "pwm_us": pwm_of(cmd), "tolerance_us": 1})["found"]
    gcs.wait_text(r"BRF: released", 5.0, since=t2 * 1e-9)
    RESULTS["fuzz_datagrams"] = sent
    RESULTS["fuzz_wall_s"] = (t_end - t0) * 1e-9


def test_script_pwm_follows_the_companion_and_reverts_within_its_timeout(armed_on_ground):
    sitl, gcs, comp = armed_on_ground
    crash_check_before = gcs.get_param("FS_CRASH_CHECK")
    options_before = int(gcs.get_param("FLIGHT_OPTIONS"))
    a, b = (0.20, 0.24, 0.28, 0.32), (0.31, 0.27, 0.23, 0.19)
    latencies_ms = []
    first_t, _ = comp.stream(a, 0.3)
    gcs.wait_text(r"BRF: engaged by 1/191", 3.0, since=first_t * 1e-9)
    for k in range(20):
        cmd = b if k % 2 == 0 else a
        t0, _ = comp.stream(cmd, 0.12)
        hit = sitl.backend_request({"cmd": "servo_match", "since_mono_ns": t0, "pwm_us": pwm_of(cmd), "tolerance_us": 1})
        assert hit["found"], (
            f"PWM {pwm_of(cmd)} never reached the physics; log {sitl.backend_request({'cmd': 'servo_log', 'since_mono_ns': t0, 'limit': 5})}"
        )
        latencies_ms.append((hit["mono_ns"] - t0) * 1e-6)
    assert gcs.get_param("FS_CRASH_CHECK") == 0, "crash check not off while engaged"
    assert int(gcs.get_param("FLIGHT_OPTIONS")) & 3 == 3, "thrust-loss check / yaw-imbalance warning not off while engaged"
    t_eng = time.monotonic()
    _, t_stop = comp.stream(a, 2.2)
    engaged_rates = [v for t, v in gcs.named.get("BRF_HZ", []) if t_eng < t < t_stop * 1e-9]
    cmd_rates = [v for t, v in gcs.named.get("BRF_CMD", []) if t_eng < t < t_stop * 1e-9]
    time.sleep(0.5)
    log = sitl.backend_request({"cmd": "servo_log", "since_mono_ns": t_stop, "limit": 1500})["rows"]
    revert = next((row for row in log if row[3] != pwm_of(a)), None)
    assert revert is not None, "outputs did not revert after the stream stopped"
    revert_ms = (revert[0] - t_stop) * 1e-6  # wall, from the last command on the wire
    revert_sim_ms = (revert[2] - log[0][2]) * 1e3  # sim time, from the first frame after it
    RESULTS["script_wire_to_pwm_ms_median"] = statistics.median(latencies_ms)
    RESULTS["script_wire_to_pwm_ms_max"] = max(latencies_ms)
    RESULTS["script_revert_after_last_command_ms"] = revert_ms
    RESULTS["script_revert_after_last_command_sim_ms"] = revert_sim_ms
    RESULTS["script_revert_pwm_us"] = revert[3]
    if engaged_rates:
        RESULTS["script_loop_hz_engaged"] = statistics.median(engaged_rates)
        RESULTS["script_commands_applied_per_s"] = statistics.median(cmd_rates)
    # SRV_Channels' override timeout (checked by the 400 Hz loop) after the last command, which itself takes
    # its wire-to-PWM latency (median ~5 ms, max 17 ms measured under load) to be applied
    assert TIMEOUT_MS - 5 <= revert_sim_ms <= TIMEOUT_MS + 40, (revert_sim_ms, revert_ms)
    assert all(p < 1200 for p in revert[3]), revert  # back to ArduPilot's own (armed idle) output
    assert statistics.median(latencies_ms) < 30.0, latencies_ms
    gcs.wait_text(r"BRF: released", 5.0, since=first_t * 1e-9)
    assert gcs.get_param("FS_CRASH_CHECK") == crash_check_before
    assert int(gcs.get_param("FLIGHT_OPTIONS")) == options_before


def test_sim_engine_fail_reaches_the_physics(armed_on_ground):
    """ArduPilot's own failure injection: SIM_ENGINE_FAIL bit 1 (motor 2), SIM_ENGINE_MUL 0 -> PWM 1000 at the backend."""
    sitl, gcs, _ = armed_on_ground
    gcs.set_param("SIM_ENGINE_MUL", 0)
    t0 = time.monotonic_ns()
    gcs.set_param("SIM_ENGINE_FAIL", 2)
    try:
        sim_wait(sitl, 0.3)
        rows = sitl.backend_request({"cmd": "servo_log", "since_mono_ns": t0, "limit": 1500})["rows"]
        pwm = rows[-1][3]
        assert pwm[1] == 1000 and all(p > 1050 for p in (pwm[0], pwm[2], pwm[3])), pwm
        assert sitl.truth()["motor_speed_rad_s"][1] < 1.0
    finally:
        gcs.set_param("SIM_ENGINE_FAIL", 0)


def test_script_stops_the_motors_when_disarmed_mid_stream(armed_on_ground):
    """A disarm (the pilot's, or ArduPilot's at touchdown) wins over the companion: PWM_MIN at once, released."""
    sitl, gcs, comp = armed_on_ground
    cmd = (0.22, 0.22, 0.22, 0.22)
    t0, _ = comp.stream(cmd, 0.3)
    assert sitl.backend_request({"cmd": "servo_match", "since_mono_ns": t0, "pwm_us": pwm_of(cmd), "tolerance_us": 1})["found"]
    t_disarm = time.monotonic_ns()  # before the command: the script's STATUSTEXT may beat the COMMAND_ACK
    assert gcs.command(gcs.mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == 0
    comp.stream(cmd, 0.5)  # the companion keeps streaming
    stopped = sitl.backend_request({"cmd": "servo_match", "since_mono_ns": t_disarm, "pwm_us": [1000] * 4, "tolerance_us": 0})
    assert stopped["found"], "motors not at MOT_PWM_MIN after the disarm"
    late = sitl.backend_request(
        {"cmd": "servo_match", "since_mono_ns": stopped["mono_ns"], "pwm_us": pwm_of(cmd), "tolerance_us": 1}
    )
    assert not late["found"], "the companion's command was applied after the disarm"
    gcs.wait_text(r"BRF: disarmed: motors stopped", 3.0, since=t_disarm * 1e-9)
    RESULTS["script_disarm_to_pwm_min_ms"] = (stopped["mono_ns"] - t_disarm) * 1e-6


SIGNING_KEY = bytes(range(1, 33))  # the test's own 32-byte secret
WRONG_KEY = bytes(range(101, 133))


def _signing_timestamp(gcs) -> int:
    """MAVLink 2 signing's clock: 10 us units since 2015-01-01 (mavlink's signing spec), by the vehicle's clock
    (SYSTEM_TIME: SITL's GPS time runs with the sim, ahead of the wall after the speedup-4 flight; ArduPilot refuses
    a new stream more than 60 s behind its own).  Every setup_signing below names link 0: without it pymavlink takes
    a new link id each time, and each is a new stream to ArduPilot."""
    m = gcs.message("SYSTEM_TIME")
    unix_s = time.time()
    if m is not None and m.time_unix_usec:
        unix_s = max(unix_s, m.time_unix_usec * 1e-6 + (time.time() - m._timestamp))
    return int((unix_s - 1420070400) * 100_000)


def test_a_signed_link_applies_only_the_companions_correctly_signed_commands(armed_on_ground):
    """Signed MAVLink on the Lua path (issue 20): with a key set (SETUP_SIGNING from the GCS on SERIAL0, disarmed),
    ArduPilot's MAVLink layer drops the companion port's unsigned commands and those signed with another key before
    the script sees them; the companion's correctly signed stream reaches the motors; one correctly signed but from
    another system id is the script's to refuse; 20,000 fuzzed commands (unsigned, wrongly signed, and signed from
    other system ids) leave every output at ArduPilot's armed idle.  Signing is turned off again at the end (an
    all-zero key), as ArduPilot documents."""
    import random

    sitl, gcs, comp = armed_on_ground
    mav = comp.conn.mav
    if gcs.armed():  # ArduPilot takes a key only while disarmed
        gcs.command(gcs.mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
        gcs.wait(lambda: not gcs.armed(), 10.0, "disarmed for SETUP_SIGNING")
    gcs.send("setup_signing_send", 1, 0, list(SIGNING_KEY), _signing_timestamp(gcs))
    try:
        time.sleep(0.5)
        gcs.set_mode("GUIDED")
        gcs.arm()
        sim_wait(sitl, 0.5)
        n_texts = len(gcs.texts)
        cmd = (0.21, 0.25, 0.29, 0.33)
        t0, _ = comp.stream(cmd, 0.5)  # unsigned
        comp.conn.setup_signing(WRONG_KEY, sign_outgoing=True, initial_timestamp=_signing_timestamp(gcs), link_id=0)
        comp.stream(cmd, 0.5)  # signed, with another key
        assert not sitl.backend_request({"cmd": "servo_match", "since_mono_ns": t0, "pwm_us": pwm_of(cmd), "tolerance_us": 1})[
            "found"
        ], "an unsigned or wrongly signed command reached the motors"
        assert not any("BRF:" in t and ("engaged" in t or "ignored" in t) for _, t in gcs.texts[n_texts:]), gcs.texts[-5:]
        # signed with the vehicle's key, from another system: ArduPilot passes it, the script refuses it
        comp.conn.setup_signing(SIGNING_KEY, sign_outgoing=True, initial_timestamp=_signing_timestamp(gcs), link_id=0)
        t1, _ = comp.stream(cmd, 0.5, sysid=2)
        assert not sitl.backend_request({"cmd": "servo_match", "since_mono_ns": t1, "pwm_us": pwm_of(cmd), "tolerance_us": 1})[
            "found"
        ]
        said = gcs.wait_text(r"BRF: ignored \d+.*from 2/191", 6.0, since=t1 * 1e-9)
        # the companion, correctly signed: applied.  Before the fuzz: ArduPilot's MAVLink keeps 16 signing streams
        # (system, component, link) and refuses a new one when they are full, so the fuzz's correctly signed frames
        # from other ids would lock out a companion first heard after them (measured); on a vehicle the companion
        # streams from the boot
        comp.conn.setup_signing(SIGNING_KEY, sign_outgoing=True, initial_timestamp=_signing_timestamp(gcs), link_id=0)
        t_ok, _ = comp.stream(cmd, 0.3)
        hit = sitl.backend_request({"cmd": "servo_match", "since_mono_ns": t_ok, "pwm_us": pwm_of(cmd), "tolerance_us": 1})
        assert hit["found"], "the companion's signed command never reached the motors"
        gcs.wait_text(r"BRF: released", 5.0, since=t_ok * 1e-9)
        # the fuzz: every third unsigned, every third signed with the wrong key, every third signed right from others
        rng = random.Random(21)
        t2 = time.monotonic_ns()
        for k in range(20_000):
            which = k % 3
            comp.conn.setup_signing([WRONG_KEY, WRONG_KEY, SIGNING_KEY][which], sign_outgoing=which != 0,
                                    initial_timestamp=_signing_timestamp(gcs), link_id=0)  # fmt: skip
            sysid = COMPANION[0] if which != 2 else rng.randrange(2, 256)
            mav.srcSystem, mav.srcComponent = sysid, COMPANION[1] if which != 2 else rng.randrange(0, 256)
            c = [rng.random() for _ in range(8)]
            mav.set_actuator_control_target_send(0, 0, 1, 1, c)
            if k % 500 == 499:
                time.sleep(0.02)
        t3 = time.monotonic_ns()
        mav.srcSystem, mav.srcComponent = COMPANION
        rows = _servo_rows(sitl, t2)
        assert rows and rows[-1][0] >= t3 - 200_000_000, "the physics saw no frames through the fuzz"
        assert not [r for r in rows if any(p >= 1200 for p in r[3])], "a fuzzed command reached the motors"
        # the companion, correctly signed, after the fuzz: applied as before
        comp.conn.setup_signing(SIGNING_KEY, sign_outgoing=True, initial_timestamp=_signing_timestamp(gcs), link_id=0)
        t4, _ = comp.stream(cmd, 0.5)
        hit = sitl.backend_request({"cmd": "servo_match", "since_mono_ns": t4, "pwm_us": pwm_of(cmd), "tolerance_us": 1})
        assert hit["found"], "the companion's signed command never reached the motors after the fuzz"
        gcs.wait_text(r"BRF: engaged by 1/191", 3.0, since=t4 * 1e-9)
        gcs.wait_text(r"BRF: released", 5.0, since=t4 * 1e-9)
        RESULTS["signed_fuzz_commands"] = 20_000
        RESULTS["signed_foreign_text"] = said
    finally:
        if gcs.armed():
            gcs.command(gcs.mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
            gcs.wait(lambda: not gcs.armed(), 10.0, "disarmed before signing is turned off")
        gcs.send("setup_signing_send", 1, 0, [0] * 32, 0)  # an all-zero key and timestamp: signing off
        comp.conn.mav.signing.sign_outgoing = False
