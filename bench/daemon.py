"""Daemon benchmarks: reaction latency, CPU while monitoring, full-chain lockstep speed.

1. Reaction latency (real-time, loopback): the real `failsafe run` process is fed a
   healthy, flying vehicle's 100 Hz telemetry from this script; then one ESC_INFO
   datagram with a failure flag.  The time from sending that datagram to receiving
   the first SET_ACTUATOR_CONTROL_TARGET is the reaction latency (it includes two
   loopback hops of ~0.1 ms).  The vehicle then disarms and re-arms, which puts the
   daemon back to MONITORING for the next trial.
2. CPU while monitoring: the real SITL in real time streams its telemetry to the
   real daemon for 20 s; the daemon's CPU time from /proc.
3. Full-chain lockstep real-time factor of the hover_failure scenario
   (`sitl scenario sitl/data/scenarios/hover_failure.toml`, lockstep), if it exists.
4. Landing planning time (in the daemon's loop, on the first sample after engagement:
   while it runs no override goes out), for a hover, 3 m/s forward flight and a 1.5 m/s
   sink, against the 10 ms control period.
"""

from __future__ import annotations

import json
import os
import select
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from failsafe.mavlink import dialect as d
from failsafe.mavlink import new_encoder, new_parser, parse_datagram, px4_custom_mode
from failsafe.model.resources import data_dir
from sitl.harness.processes import free_udp_ports  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


class Vehicle:
    """The stimulus: a flying PX4-like vehicle's telemetry, sent from one UDP socket."""

    def __init__(self, daemon_port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.dst = ("127.0.0.1", daemon_port)
        self.enc = new_encoder(1, 1)
        self.parser = new_parser()
        self.t_us = 0
        self.armed = True

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.enc), self.dst)

    def heartbeat(self, mode_main: int = 3) -> None:
        base = d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (d.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        self.send(
            d.MAVLink_heartbeat_message(
                d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_PX4, base, px4_custom_mode(mode_main), d.MAV_STATE_ACTIVE, 3
            )
        )
        self.send(
            d.MAVLink_extended_sys_state_message(0, d.MAV_LANDED_STATE_IN_AIR if self.armed else d.MAV_LANDED_STATE_ON_GROUND)
        )

    def sample(self) -> None:
        self.t_us += 10_000
        t_ms = self.t_us // 1000
        self.send(d.MAVLink_attitude_quaternion_message(t_ms, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        self.send(d.MAVLink_local_position_ned_message(t_ms, 0.0, 0.0, -5.0, 0.0, 0.0, 0.0))
        self.send(d.MAVLink_esc_status_message(0, self.t_us, [3900] * 4, [12.6] * 4, [5.0] * 4))
        self.send(d.MAVLink_highres_imu_message(self.t_us, 0, 0, -9.81, 0, 0, 0, 0, 0, 0, 1013, 0, 0, 20, 0))

    def esc_info(self, failed_motor: int | None) -> None:
        flags = [0] * 4
        online = 0b1111
        if failed_motor:
            flags[failed_motor - 1] = d.ESC_FAILURE_GENERIC
            online &= ~(1 << (failed_motor - 1))
        self.send(d.MAVLink_esc_info_message(0, self.t_us, 0, 4, d.ESC_CONNECTION_TYPE_DSHOT, online, flags, [0] * 4, [3500] * 4))

    def wait_for(self, msg_type: str, timeout_s: float) -> float | None:
        """perf_counter() time at which a ``msg_type`` arrived, or None after ``timeout_s``."""
        end = time.perf_counter() + timeout_s
        while True:
            left = end - time.perf_counter()
            if left <= 0:
                return None
            r, _, _ = select.select([self.sock], [], [], left)
            if not r:
                return None
            data, _ = self.sock.recvfrom(65535)
            t = time.perf_counter()
            if any(m.get_type() == msg_type for m in parse_datagram(self.parser, data).messages):
                return t

    def drain(self, timeout_s: float = 0.0):
        """Messages received within ``timeout_s``."""
        out = []
        end = time.perf_counter() + timeout_s
        while True:
            left = max(0.0, end - time.perf_counter())
            r, _, _ = select.select([self.sock], [], [], left)
            if not r:
                return out
            data, _ = self.sock.recvfrom(65535)
            out += parse_datagram(self.parser, data).messages


def reaction_latency(trials: int = 200) -> np.ndarray:
    (port,) = free_udp_ports(1)
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.Popen(
            [str(BIN / "failsafe"), "run", "--config", str(data_dir("failsafe") / "failsafe.toml"), "--connect", f"udpin://127.0.0.1:{port}",
             "--tlog", f"{tmp}/bench.tlog", "--log-format", "json"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            v = Vehicle(port)
            deadline = time.monotonic() + 30.0
            while not any(m.get_type() == "HEARTBEAT" for m in v.drain(0.2)):  # wait until the daemon answers
                v.heartbeat()
                if time.monotonic() > deadline:
                    raise RuntimeError("the daemon did not answer within 30 s")
            lat = []
            for trial in range(trials):
                v.armed = True
                v.heartbeat()
                for _ in range(10):  # 100 ms of healthy flight
                    v.sample()
                    v.esc_info(None)
                    v.drain(0.01)
                motor = 1 + trial % 4
                t0 = time.perf_counter()
                v.esc_info(motor)
                got = v.wait_for("SET_ACTUATOR_CONTROL_TARGET", 1.0)
                if got is None:
                    raise RuntimeError(f"trial {trial}: no override within 1 s")
                lat.append((got - t0) * 1e3)
                v.armed = False  # the flight ends: the daemon aborts, then re-arms for the next trial
                v.heartbeat()
                v.drain(0.02)
            return np.array(lat)
        finally:
            proc.terminate()
            proc.wait(10)


def monitoring_cpu(duration_s: float = 20.0) -> tuple[float, float]:
    """(daemon %, sitl %) of one core while the real SITL streams telemetry in real time."""
    ob, gcs, dport, gcs_client = free_udp_ports(4)
    with tempfile.TemporaryDirectory() as tmp:
        sitl = subprocess.Popen(
            [str(BIN / "sitl"), "run", "--onboard-bind", f"127.0.0.1:{ob}", "--onboard-remote", f"127.0.0.1:{dport}",
             "--gcs-bind", f"127.0.0.1:{gcs}", "--gcs-remote", f"127.0.0.1:{gcs_client}"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        fs = subprocess.Popen(
            [str(BIN / "failsafe"), "run", "--config", str(data_dir("failsafe") / "failsafe.toml"), "--connect", f"udpin://127.0.0.1:{dport}",
             "--tlog", f"{tmp}/cpu.tlog"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            time.sleep(3.0)
            c0 = cpu_s(fs.pid), cpu_s(sitl.pid)
            w0 = time.monotonic()
            time.sleep(duration_s)
            c1 = cpu_s(fs.pid), cpu_s(sitl.pid)
            w = time.monotonic() - w0
            return 100 * (c1[0] - c0[0]) / w, 100 * (c1[1] - c0[1]) / w
        finally:
            for p in (fs, sitl):
                p.terminate()
            for p in (fs, sitl):
                p.wait(10)


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def lockstep_rtf() -> str:
    """Full chain in lockstep: the SITL waits for the daemon's answer to every sample."""
    from sitl.harness.loopback import run_loopback
    from sitl.harness.scenario import load_scenario

    sc = load_scenario(data_dir("sitl") / "scenarios" / "hover_failure.toml")
    with tempfile.TemporaryDirectory() as tmp:
        rep, _ = run_loopback(sc, tmp, lockstep=True, progress=lambda *a: None)
        srep = json.loads((Path(tmp) / "sitl.json").read_text())
    rtf = srep["runtime"]["real_time_factor"]
    return (f"{rtf:.1f} x real time over the SITL's run ({rep['sim_time_s']:.1f} s sim: takeoff through MAVSDK, failure, landing; "
            f"{rep['sim_time_s'] / rep['wall_time_s']:.1f} x with both process starts), outcome {rep['outcome']}")  # fmt: skip


def planning_ms() -> dict[str, tuple[float, float]]:
    from failsafe.core.landing import plan_landing
    from failsafe.core.settings import load_settings

    s = load_settings(data_dir("failsafe") / "failsafe.toml")
    cases = {"hover": ((0.0, 0.0, -5.0), (0.0, 0.0, 0.0)), "forward 3 m/s": ((0.0, 0.0, -5.0), (3.0, 0.0, 0.0)),
             "sink 1.5 m/s": ((0.0, 0.0, -10.0), (0.0, 0.0, 1.5))}  # fmt: skip
    out = {}
    for name, (pos, vel) in cases.items():
        ts = []
        for _ in range(50):
            t0 = time.perf_counter()
            plan_landing(s.planning, pos, vel, 0.1)
            ts.append((time.perf_counter() - t0) * 1e3)
        out[name] = (statistics.median(ts), max(ts))
    return out


def main() -> None:
    print("daemon benchmark")
    for name, (med, worst) in planning_ms().items():
        print(f"  landing plan, {name}: median {med:.2f} ms, max {worst:.2f} ms = {worst / 10.0:.2f} of the 10 ms control period")
    lat = reaction_latency()
    print(f"  reaction latency, flag datagram -> first override (n={len(lat)}): median {statistics.median(lat):.3f} ms, "
          f"p99 {np.percentile(lat, 99):.3f} ms, max {lat.max():.3f} ms   target median <= 2 ms, p99 <= 10 ms: "
          f"{'met' if statistics.median(lat) <= 2 and np.percentile(lat, 99) <= 10 else 'NOT met'}")  # fmt: skip
    fs_cpu, sitl_cpu = monitoring_cpu()
    print(f"  daemon CPU while monitoring 100 Hz telemetry: {fs_cpu:.1f} % of one core (SITL {sitl_cpu:.1f} %)   target <= 10 %: "
          f"{'met' if fs_cpu <= 10 else 'NOT met'}")  # fmt: skip
    print(f"  full-chain lockstep hover_failure: {lockstep_rtf()}   target >= 10 x")


if __name__ == "__main__":
    main()
