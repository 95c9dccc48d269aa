"""Lockstep: deterministic runs (free-running and with a registered companion), the frozen
in-air start, and the timeout that drops a silent companion."""

import json
import math
import time

import numpy as np
import pytest

from failsafe.mavlink import dialect
from sitl.harness.processes import free_udp_ports
from sitl.model.config import load_sitl_config

from .conftest import FAILSAFE_DATA, SITL_DATA
from .sitl_proc import SITL_CONFIG, MavClient, SitlProcess

d = dialect
pytestmark = pytest.mark.slow


def gusty_config(tmp_path):
    """sitl/data/sitl.toml with wind and gusts on (and the airframe path made absolute)."""
    text = (SITL_DATA / "sitl.toml").read_text()
    text = text.replace('airframe = "airframes/paper_x.toml"', f'airframe = "{FAILSAFE_DATA / "airframes" / "paper_x.toml"}"')
    text = text.replace("wind_ned_m_s = [0.0, 0.0, 0.0]", "wind_ned_m_s = [2.0, -1.0, 0.0]")
    text = text.replace("gust_sd_m_s = 0.0 ", "gust_sd_m_s = 1.5 ")
    path = tmp_path / "sitl_gusty.toml"
    path.write_text(text)
    return path


def deterministic(report: dict) -> dict:
    return {k: v for k, v in report.items() if k != "runtime"}


def run_free(config, report, seed):
    onboard_port, gcs_port = free_udp_ports(2)
    sitl = SitlProcess(
        "--lockstep",
        "--start",
        "sitl/data/starts/hover.toml",
        "--seed",
        str(seed),
        "--duration",
        "20",
        "--report",
        str(report),
        config=config,
        onboard_remote=onboard_port,
        gcs_remote=gcs_port,
    )
    try:
        sitl.start()
        sitl.proc.wait(60)
    finally:
        rc = sitl.stop()
    assert rc == 0, sitl.log_text()
    assert "stopped (duration 20 s reached)" in sitl.log_text()
    return json.loads(report.read_text())


def test_free_running_lockstep_is_deterministic(tmp_path):
    cfg = gusty_config(tmp_path)
    a = run_free(cfg, tmp_path / "a.json", seed=7)
    b = run_free(cfg, tmp_path / "b.json", seed=7)
    c = run_free(cfg, tmp_path / "c.json", seed=8)
    assert a["sim_time_s"] == 20.0 and a["clock"] == "lockstep"
    assert deterministic(a) == deterministic(b)
    assert a["trajectory_sha256"] != c["trajectory_sha256"]
    # no companion: nothing to wait for (its speed is measured in bench/vehicle.py, not here)
    assert a["runtime"]["lockstep"] == {"peer": None, "registrations": 0, "timeouts": 0, "drops": 0}
    # it flew: holding position in the gusts
    assert a["outcome"] == "in_air"
    assert math.dist(a["final_state"]["pos_ned_m"], [0.0, 0.0, -10.0]) < 1.0


class LockstepCompanion:
    """A minimal companion: registers for lockstep and answers every sample with an override.

    Before OFFBOARD the override is only stored; from sample ``offboard_at`` on the vehicle
    flies on it.  The command is a deterministic function of the telemetry.
    """

    def __init__(self, sitl, client, offboard_at_us=50_000, samples=200):
        self.sitl, self.c = sitl, client
        self.offboard_at_us = offboard_at_us
        self.samples = samples
        self.times: list[int] = []
        self.frozen_times: list[int] = []
        self.esc_flags = None

    def command_for(self, z_down_m, vz_m_s):
        # birotor-ish: motors 3 and 4 (motor 1 failed, 2 is its opposite), crude altitude PD about z = -10 m
        u = 0.9 + 0.05 * (z_down_m + 10.0) + 0.05 * vz_m_s
        u = min(1.0, max(0.0, u))
        return [0.0, 0.0, u, u, 0.0, 0.0, 0.0, 0.0]

    def run(self):
        c = self.c
        c.heartbeat()
        z = vz = 0.0
        registered = False
        t_end = time.monotonic() + 60.0
        while len(self.times) < self.samples and time.monotonic() < t_end:
            for m in c.recv(1.0):
                t = m.get_type()
                if t == "LOCAL_POSITION_NED":
                    z, vz = m.z, m.vz
                elif t == "ESC_INFO" and self.esc_flags is None:
                    self.esc_flags = list(m.failure_flags)
                elif t == "HIGHRES_IMU":  # closes the sample m.time_usec
                    ts = m.time_usec
                    if not registered:
                        self.frozen_times.append(ts)
                        if len(self.frozen_times) >= 3:  # the frozen start republishes the t = 0 sample
                            c.send(d.MAVLink_timesync_message(0, ts))
                            registered = True
                        continue
                    if self.times and ts <= self.times[-1]:
                        continue
                    self.times.append(ts)
                    if ts == self.offboard_at_us:
                        c.send(d.MAVLink_command_long_message(1, 1, d.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0))
                    c.send(d.MAVLink_set_actuator_control_target_message(ts, 0, 1, 1, self.command_for(z, vz)))


def instant_motor_config(tmp_path):
    """sitl/data/sitl.toml on paper_x with instant motors: the crude companion below flies
    motors 3 and 4 open loop, which a lagging motor 2 spinning down would tip over."""
    af = (FAILSAFE_DATA / "airframes" / "paper_x.toml").read_text()
    af = af.replace("motor_time_constant_up_s = 0.030", "motor_time_constant_up_s = 0.0")
    af = af.replace("motor_time_constant_down_s = 0.050", "motor_time_constant_down_s = 0.0")
    (tmp_path / "paper_x_instant.toml").write_text(af)
    text = (SITL_DATA / "sitl.toml").read_text()
    text = text.replace('airframe = "airframes/paper_x.toml"', f'airframe = "{tmp_path / "paper_x_instant.toml"}"')
    path = tmp_path / "sitl_instant.toml"
    path.write_text(text)
    return path


def run_with_companion(tmp_path, name, seed=3):
    comp = MavClient(1, 191)
    report = tmp_path / f"{name}.json"
    sitl = SitlProcess(
        "--lockstep",
        "--lockstep-timeout",
        "10",  # a loaded CI machine must not turn a slow ack into a different run
        "--start",
        "sitl/data/starts/motor1_failed.toml",
        "--seed",
        str(seed),
        "--duration",
        "1.5",
        "--report",
        str(report),
        "--truth-log",
        str(tmp_path / f"{name}.npy"),
        onboard_remote=comp.port,
        gcs_remote=free_udp_ports(1)[0],
        config=instant_motor_config(tmp_path),
    )
    try:
        sitl.start()
        comp.connect(sitl.onboard_port)
        lc = LockstepCompanion(sitl, comp, samples=150)
        lc.run()
        sitl.proc.wait(30)
    finally:
        rc = sitl.stop()
        comp.close()
    assert rc == 0, sitl.log_text()
    return json.loads(report.read_text()), lc, sitl.log_text()


def test_lockstep_with_a_companion_is_deterministic(tmp_path):
    a, lc, log = run_with_companion(tmp_path, "a")
    b, _, _ = run_with_companion(tmp_path, "b")
    # frozen until the companion registered: only the t = 0 sample was published
    assert set(lc.frozen_times) == {0}
    assert "frozen until a lockstep companion registers" in log
    assert "lockstep: companion 1/191 registered" in log
    # then every 10 ms sample exactly once, each acknowledged before the next
    assert lc.times == [10_000 * k for k in range(1, len(lc.times) + 1)]
    assert lc.esc_flags == [d.ESC_FAILURE_GENERIC, 0, 0, 0]
    rt = a["runtime"]["lockstep"]
    assert rt["registrations"] == 1 and rt["timeouts"] == 0 and rt["peer"] == [1, 191]
    assert a["sim_time_s"] == 1.5
    # the overrides drove the vehicle from sample 50 ms on: all of them applied (none stored after)
    n_off = round((1.5 - 0.05) / 0.01)
    assert a["overrides"]["overrides_applied"] == pytest.approx(n_off, abs=1)
    assert a["mode"] == "offboard"
    # the first override reaches the motors one output latency after the sample it answers
    latency_s = load_sitl_config(SITL_CONFIG).vehicle.output_latency_s
    assert latency_s == pytest.approx(0.01)
    assert a["offboard"] == {"entered_t_s": 0.05, "first_applied_t_s": pytest.approx(0.05 + latency_s)}
    assert deterministic(a) == deterministic(b)
    # the truth log: the true state at every sample, t = 0 .. 1.5 s
    truth = np.load(tmp_path / "a.npy")
    assert truth.shape == (151, 18)
    assert truth[:, 0] == pytest.approx(np.arange(151) * 0.01)
    assert truth[0, 1:4].tolist() == [0.0, 0.0, -10.0]
    assert (
        truth[-1, 1:].tolist()
        == a["final_state"]["pos_ned_m"]
        + a["final_state"]["vel_ned_m_s"]
        + a["final_state"]["quat_wxyz"]
        + a["final_state"]["omega_frd_rad_s"]
        + a["final_state"]["motor_speed_rad_s"]
    )
    assert (truth[1:, 14] == 0.0).all()  # motor 1 is off throughout
    assert np.array_equal(truth, np.load(tmp_path / "b.npy"))


def test_silent_companion_times_out_and_is_dropped(tmp_path):
    comp = MavClient(1, 191)
    report = tmp_path / "r.json"
    sitl = SitlProcess(
        "--lockstep",
        "--lockstep-timeout",
        "0.05",
        "--start",
        "sitl/data/starts/hover.toml",
        "--duration",
        "30",
        "--report",
        str(report),
        onboard_remote=comp.port,
        gcs_remote=free_udp_ports(1)[0],
    )
    try:
        sitl.start()
        comp.connect(sitl.onboard_port)
        comp.heartbeat()
        m = comp.wait("HIGHRES_IMU", timeout=10.0)
        comp.send(d.MAVLink_timesync_message(0, m.time_usec))  # register with the latest sample seen, then go silent
        sitl.wait_for(r"lockstep: companion 1/191 registered", 10.0)
        sitl.wait_for(r"missed 10 acks in a row \(0.05 s each\): registration dropped, running free", 10.0)
        sitl.proc.wait(60)
    finally:
        rc = sitl.stop()
        comp.close()
    assert rc == 0
    rt = json.loads(report.read_text())["runtime"]["lockstep"]
    assert rt["timeouts"] == 10 and rt["drops"] == 1 and rt["peer"] is None
