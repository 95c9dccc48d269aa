"""Loopback scenario runs: the real `sitl run` and `failsafe run` processes on loopback UDP.

The harness is the only code that knows both processes.  It writes a SITL config and
a daemon config for the scenario, starts both, flies the vehicle up through MAVSDK
(ground starts) and injects the failure with `failsafe inject`, or lets the vehicle
start in the air with the motor already failed.  It waits for the daemon to land,
then builds the report (:mod:`sitl.harness.loopback_report`) from three sources: the
SITL's truth log and report (ground truth, touchdown), the daemon's flight log (plan
reference and controller internals) and the daemon's event log (detection, first
override, plan).  Nothing is ever left running: both processes live in their own
session and are killed, with their process groups, on every exit path
(:class:`sitl.harness.processes.Processes`).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tomli_w

from failsafe.model.record import FlightRecord
from failsafe.model.resources import data_file
from sitl.harness.loopback_report import build_loopback_report
from sitl.harness.offline import plant_airframe
from sitl.harness.processes import Processes, free_udp_ports
from sitl.harness.scenario import Scenario

BIN = Path(sys.executable).parent
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_INJECT_FAILURE = 420
HOLD_LINE = "hold: sim time stopped until MAV_CMD_INJECT_FAILURE"
# [loopback.sitl] keys the scenario itself sets: an override would silently fly something else
SCENARIO_OWNED_SITL_KEYS = ("seed", "vehicle.airframe", "vehicle.gyroscopics", "vehicle.ground_down_m",
                            "vehicle.physics_dt_s", "vehicle.control_period_s", "vehicle.failure_kind", "noise.pos_variance_m2",
                            "noise.vel_variance_m2_s2", "noise.att_variance_rad2", "noise.omega_variance_rad2_s2", "start", "links",
                            "clock.holds", "params.SYS_FAILURE_EN", "params.MIS_TAKEOFF_ALT")  # fmt: skip


class LoopbackError(RuntimeError):
    """A loopback run could not be carried out (a process failed to start, a timeout...)."""


def _set(d: dict, dotted: str, value) -> None:
    keys = dotted.split(".")
    for k in keys[:-1]:
        d = d.setdefault(k, {})
    d[keys[-1]] = value


def _flatten(prefix: str, table: dict) -> list[tuple[str, object]]:
    out = []
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out += _flatten(key + ".", v)
        else:
            out.append((key, v))
    return out


@dataclass
class Ports:
    onboard_bind: int
    daemon: int
    gcs_bind: int
    gcs_client: int
    relay: int = 0  # the impairment relay's listen port ([loopback.link]); the SITL sends there

    @classmethod
    def fresh(cls, relay: bool = False) -> Ports:
        p = free_udp_ports(5 if relay else 4)
        return cls(*p) if relay else cls(*p, relay=0)

    @property
    def onboard_remote(self) -> int:
        """Where the SITL's onboard link sends: the relay when there is one, else the daemon."""
        return self.relay or self.daemon


BLACKOUT_DIRECTION = {"to_daemon": "forward", "to_vehicle": "back", "both": "both"}


def relay_argv(link, ports: Ports, out: Path) -> list[str]:
    """``sitl relay`` between the SITL's onboard link and the daemon, as ``[loopback.link]`` says."""

    def imp(i) -> str:
        return ",".join(f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in dataclasses.asdict(i).items())

    return [str(BIN / "sitl"), "relay", "--listen", f"127.0.0.1:{ports.relay}", "--target", f"127.0.0.1:{ports.daemon}",
            "--forward", imp(link.to_daemon), "--back", imp(link.to_vehicle), "--seed", str(link.seed),
            "--blackout", str(link.blackout_s or 1.0), "--blackout-direction", BLACKOUT_DIRECTION[link.blackout_direction],
            "--stats", str(out / "relay.json")]  # fmt: skip


def check_honoured(sc: Scenario) -> None:
    """Refuse, naming the key, what a loopback run of ``sc`` could not fly as written."""
    lb = sc.loopback
    src = f"scenario {sc.name}"
    for key, _ in _flatten("", lb.sitl or {}):
        if any(key == k or key.startswith(k + ".") for k in SCENARIO_OWNED_SITL_KEYS):
            raise LoopbackError(f"{src}: [loopback.sitl] {key} is set by the scenario itself; set the scenario's own key instead")
    ac = sc.actuation
    for name in ("measurement_delay_s", "command_delay_s", "design_delay_s"):
        if getattr(ac, name) not in (0.0, None):
            raise LoopbackError(f"{src}: actuation.{name} = {getattr(ac, name)} is an offline model; a loopback run has the "
                                "SITL's own latencies and the real link (allowed: unset; use [loopback.sitl] or "
                                "[loopback.failsafe] control.loop_delay_s)")  # fmt: skip
    if sc.start.reaction != "autopilot":
        raise LoopbackError(f"{src}: start.reaction = {sc.start.reaction!r} cannot be flown in loopback: the SITL's own "
                            "autopilot flies until the daemon engages (allowed: 'autopilot')")  # fmt: skip
    second = lb.second_failed_motor
    if second is not None and second == sc.failed_motor:
        raise LoopbackError(f"{src}: [loopback] second_failed_motor = {second} is failed_motor (allowed: another motor, 1-4)")
    if second is not None and lb.start == "air" and lb.second_inject_after_s != 0.0:
        raise LoopbackError(f"{src}: [loopback] second_inject_after_s = {lb.second_inject_after_s} with an air start, whose "
                            "motors fail at the start (allowed: 0, both together; a ground start injects it later)")  # fmt: skip
    if second is not None and lb.start == "ground" and lb.second_inject_after_s < sc.control_period_s:
        raise LoopbackError(f"{src}: [loopback] second_inject_after_s = {lb.second_inject_after_s} s from a ground start "
                            f"(allowed: >= control_period_s {sc.control_period_s} s after the first injection)")  # fmt: skip
    if lb.start == "ground":
        st = sc.start
        for name in ("vel_ned_m_s", "omega_frd_rad_s"):
            if any(v != 0.0 for v in getattr(st, name)):
                raise LoopbackError(f"{src}: start.{name} = {list(getattr(st, name))} cannot be flown from a ground start "
                                    "(allowed: zeros; use [loopback] start = \"air\")")  # fmt: skip
        if st.euler_deg[0] != 0.0 or st.euler_deg[1] != 0.0:
            raise LoopbackError(f"{src}: start.euler_deg = {list(st.euler_deg)} cannot be flown from a ground start "
                                "(allowed: roll = pitch = 0; use [loopback] start = \"air\")")  # fmt: skip
        height = sc.touchdown.ground_down_m - st.pos_ned_m[2]
        if abs(height - lb.takeoff_altitude_m) > 0.2:
            raise LoopbackError(f"{src}: start.pos_ned_m[2] = {st.pos_ned_m[2]} is {height:g} m above the ground, but a ground "
                                f"start hovers at [loopback] takeoff_altitude_m = {lb.takeoff_altitude_m:g} m (allowed: within 0.2 m)")  # fmt: skip


def plant_airframe_file(sc: Scenario, out: Path) -> Path:
    """The airframe the SITL flies: the scenario's airframe with its [mismatch] applied (the
    daemon keeps the unchanged one), written as an airframe file."""
    model = sc.load_airframe()
    af = plant_airframe(model, sc)
    path = (out / "plant_airframe.toml").resolve()  # the SITL resolves relative paths against its config's folder
    header = (f"# Generated by sitl scenario for {sc.name}: {sc.path(sc.airframe)} with the scenario's [mismatch]\n"
              f"# {dataclasses.asdict(sc.mismatch)}; units and sources as in that file.\n")  # fmt: skip
    data = {k: v for k, v in dataclasses.asdict(af).items() if v is not None}  # TOML has no null: unset stays unset
    data["motors"] = [dict(m) for m in data["motors"]]
    path.write_text(header + tomli_w.dumps(data))
    return path


def model_airframe_file(sc: Scenario, out: Path) -> Path:
    """The airframe the daemon is told about: the scenario's file, or, when [actuation] sets
    the motor lag, that file with the lag (for the daemon and the SITL alike)."""
    if sc.actuation.motor_time_constant_up_s is None:
        return sc.path(sc.airframe)
    path = (out / "model_airframe.toml").resolve()
    data = {k: v for k, v in dataclasses.asdict(sc.load_airframe()).items() if v is not None}
    data["motors"] = [dict(m) for m in data["motors"]]
    path.write_text(f"# Generated by sitl scenario for {sc.name}: {sc.path(sc.airframe)} with [actuation]'s motor lag\n"
                    + tomli_w.dumps(data))  # fmt: skip
    return path


def sitl_config(sc: Scenario, ports: Ports, out: Path, *, holds: bool = False) -> Path:
    """The SITL config of a loopback run.  ``holds``: a lockstep ground start stops sim time
    at 0 until the takeoff and at ``inject_at_s`` until the injection (reproducible runs)."""
    lb = sc.loopback
    check_honoured(sc)
    cfg = tomllib.loads(data_file("sitl", "sitl.toml").read_text())
    _set(cfg, "seed", sc.seed)
    _set(cfg, "vehicle.airframe", str(plant_airframe_file(sc, out)))
    _set(cfg, "vehicle.gyroscopics", sc.gyroscopics)
    _set(cfg, "vehicle.ground_down_m", sc.touchdown.ground_down_m)
    _set(cfg, "vehicle.failure_kind", lb.failure_kind)
    _set(cfg, "vehicle.physics_dt_s", sc.physics_dt_s)
    _set(cfg, "vehicle.control_period_s", sc.control_period_s)
    n = sc.noise
    for key in ("pos_variance_m2", "vel_variance_m2_s2", "att_variance_rad2", "omega_variance_rad2_s2"):
        _set(cfg, f"noise.{key}", getattr(n, key))
    _set(cfg, "params.SYS_FAILURE_EN", 1)
    _set(cfg, "params.MIS_TAKEOFF_ALT", lb.takeoff_altitude_m)
    _set(cfg, "links.onboard.bind_port", ports.onboard_bind)
    _set(cfg, "links.onboard.remote_port", ports.onboard_remote)
    _set(cfg, "links.gcs.bind_port", ports.gcs_bind)
    _set(cfg, "links.gcs.remote_port", ports.gcs_client)
    if lb.start == "air":
        st = sc.start
        cfg["start"] = {
            "kind": "in_air",
            "pos_ned_m": list(st.pos_ned_m),
            "vel_ned_m_s": list(st.vel_ned_m_s),
            "euler_deg": list(st.euler_deg),
            "omega_frd_rad_s": list(st.omega_frd_rad_s),
            "failed_motors": [sc.failed_motor] + ([lb.second_failed_motor] if lb.second_failed_motor else []),
            "failure_kind": lb.failure_kind,
        }
    else:
        cfg["start"] = {"kind": "ground", "pos_ned_m": [sc.start.pos_ned_m[0], sc.start.pos_ned_m[1], 0.0]}
        if holds:
            injections = [lb.inject_at_s] + ([lb.inject_at_s + lb.second_inject_after_s] if lb.second_failed_motor else [])
            _set(cfg, "clock.holds", [{"t_s": 0.0, "until_command": MAV_CMD_NAV_TAKEOFF}]
                 + [{"t_s": t, "until_command": MAV_CMD_INJECT_FAILURE} for t in injections])  # fmt: skip
    for key, value in _flatten("", lb.sitl or {}):
        _set(cfg, key, value)
    path = out / "sitl.toml"
    path.write_text(tomli_w.dumps(cfg))
    return path


def failsafe_config(sc: Scenario, ports: Ports, out: Path, lockstep: bool) -> Path:
    lb = sc.loopback
    cfg = tomllib.loads(data_file("failsafe", "failsafe.toml").read_text())
    _set(cfg, "airframe", str(model_airframe_file(sc, out)))
    _set(cfg, "link.listen_port", ports.daemon)
    _set(cfg, "link.lockstep", lockstep)
    _set(cfg, "control.controller", sc.controller)
    _set(cfg, "control.gains", str(sc.path(sc.controllers_dir) / f"{sc.controller}.toml"))
    _set(cfg, "planning.ground_down_m", sc.touchdown.ground_down_m)
    _set(cfg, "log.tlog_dir", str(out))
    _set(cfg, "resume.state_file", str(out / "failsafe-state.json"))  # each run its own
    for key, value in _flatten("", lb.failsafe or {}):
        _set(cfg, key, value)
    path = out / "failsafe.toml"
    path.write_text(tomli_w.dumps(cfg))
    return path


class EventTail:
    """Reads the daemon's JSON event log as it grows."""

    def __init__(self, path: Path):
        self.path = path
        self.pos = 0
        self.events: list[dict] = []

    def poll(self) -> list[dict]:
        if not self.path.exists():
            return []
        with self.path.open() as fh:
            fh.seek(self.pos)
            chunk = fh.read()
        lines = chunk.split("\n")
        complete, rest = lines[:-1], lines[-1]
        self.pos += len(chunk) - len(rest)
        new = []
        for line in complete:
            line = line.strip()
            if line.startswith("{"):
                try:
                    new.append(json.loads(line))
                except json.JSONDecodeError:
                    continue
        self.events += new
        return new

    def first(self, name: str) -> dict | None:
        return next((e for e in self.events if e.get("event") == name), None)


def quiet_mavsdk() -> None:
    """Keep MAVSDK's own log lines out of the harness's progress output."""
    from mavsdk import log_subscribe

    log_subscribe(lambda level, message, file, line: True)


SETTLE_WINDOW_S = 1.0  # s wall of telemetry a settled hover is judged on (noise averages out)


def run_keeping_sigint(coro):
    """``asyncio.run(coro)``, except that a Ctrl-C always ends it with KeyboardInterrupt.

    asyncio's own SIGINT handling cancels the main task and raises KeyboardInterrupt only if
    the task ends cancelled; a coroutine that swallows the cancellation (any library under
    it may) lets the run finish normally and the Ctrl-C is lost (tests/test_loopback_harness.py
    shows it).  Here the handler records the signal, cancels the task, and the record is
    checked whatever the task did.  A SIGINT inherited as ignored stays ignored."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        return asyncio.run(coro)
    hit: list[int] = []
    with asyncio.Runner() as runner:
        loop = runner.get_loop()
        task: list[asyncio.Task] = []

        async def main():
            task.append(asyncio.current_task())
            return await coro

        def on_sigint(signum, _frame):
            hit.append(signum)
            if task:
                loop.call_soon_threadsafe(task[0].cancel)

        old = signal.signal(signal.SIGINT, on_sigint)  # not the default: the Runner installs none of its own
        try:
            result = runner.run(main())
        except asyncio.CancelledError:
            if hit:
                raise KeyboardInterrupt from None
            raise
        finally:
            signal.signal(signal.SIGINT, old)
    if hit:
        raise KeyboardInterrupt
    return result


async def fly_up(url: str, altitude_m: float, settle_s: float, timeout_s: float, progress, held=None) -> None:
    """Arm and take off through MAVSDK to ``altitude_m`` above home, then disconnect once the
    hover is settled: when ``held()`` says the SITL has stopped its clock for the injection
    (lockstep), or after ``settle_s`` of settled hover (real time).

    The altitude is measured from home (the vehicle's resting height, about the gear height
    above the ground), and judged on the mean of the last second of telemetry, so that
    sensor noise cannot keep it from ever settling."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    quiet_mavsdk()
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as drone:
        await drone.add_any_connection(url)
        system = await drone.first_autopilot(timeout_s=timeout_s)
        if system is None:
            raise LoopbackError(f"MAVSDK found no autopilot on {url} within {timeout_s:g} s")
        action, tel = ActionAsync(system), TelemetryAsync(system)
        t0 = time.monotonic()
        while not await tel.health_all_ok():
            if time.monotonic() - t0 > timeout_s:
                raise LoopbackError("the vehicle never reported health_all_ok")
            await asyncio.sleep(0.1)
        home_down_m = (await tel.position_velocity_ned()).position.down_m  # at rest on the ground
        await action.set_takeoff_altitude(altitude_m)
        await action.arm()
        await action.takeoff()
        progress(f"  armed, taking off to {altitude_m:g} m")
        window: list[tuple[float, float, float]] = []  # (wall, altitude above home, down speed)
        settled_since = None
        while True:
            pv = await tel.position_velocity_ned()
            now = time.monotonic()
            window.append((now, home_down_m - pv.position.down_m, pv.velocity.down_m_s))
            window = [w for w in window if now - w[0] <= SETTLE_WINDOW_S]
            alt = float(np.mean([w[1] for w in window]))
            vz = float(np.mean([w[2] for w in window]))
            if held is not None:
                if held():
                    # the scenario fixes the injection time; only check that the takeoff is done
                    pv = await tel.position_velocity_ned()
                    alt, vz = home_down_m - pv.position.down_m, pv.velocity.down_m_s
                    if abs(alt - altitude_m) > 0.3 or abs(vz) > 0.5:
                        raise LoopbackError(f"not hovering at the injection time: {alt:.2f} m above home, {vz:+.2f} m/s down "
                                            f"(wanted {altitude_m:g} m within 0.3 m; raise [loopback] inject_at_s)")  # fmt: skip
                    progress(f"  hovering at {alt:.2f} m above home (sim time held for the injection)")
                    return
            else:
                full = now - window[0][0] >= 0.8 * SETTLE_WINDOW_S
                ok = full and abs(alt - altitude_m) < 0.1 and abs(vz) < 0.1
                settled_since = (settled_since or now) if ok else None
                if settled_since is not None and now - settled_since >= settle_s:
                    progress(f"  hovering at {alt:.2f} m above home")
                    return
            if now - t0 > timeout_s:
                raise LoopbackError(f"no settled hover at {altitude_m} m within {timeout_s:g} s (altitude {alt:.2f} m)")
            await asyncio.sleep(0.05)


def _log_has(path: Path, text: str, times: int = 1) -> bool:
    try:
        return path.read_text().count(text) >= times
    except FileNotFoundError:
        return False


def _inject(motor: int, ports: Ports, progress) -> None:
    r = subprocess.run([str(BIN / "failsafe"), "inject", "--motor", str(motor), "--kind", "off",
                        "--connect", f"udpin://127.0.0.1:{ports.gcs_client}"], capture_output=True, text=True, timeout=60)  # fmt: skip
    progress(f"  failsafe inject --motor {motor}: {r.stdout.strip() or r.stderr.strip().splitlines()[-1]}")
    if r.returncode != 0:
        raise LoopbackError(f"failure injection refused: {r.stderr.strip()[-300:]}")


def run_loopback(sc: Scenario, out_dir: str | Path, *, lockstep: bool = True, progress=print,
                 failsafe: str | Path | None = None) -> tuple[dict, FlightRecord]:  # fmt: skip
    """Fly ``sc`` with the real processes; ``failsafe`` is the daemon's command (default: the ``failsafe`` beside
    this ``sitl``), e.g. another install's, so that a companion computer's wheel flies against this SITL."""
    lb = sc.loopback
    daemon_cmd = str(failsafe) if failsafe is not None else str(BIN / "failsafe")
    if lb is None:
        raise LoopbackError(f"scenario {sc.name} has no [loopback] section; run it with --offline")
    wall0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ports = Ports.fresh(relay=lb.link is not None)
    sitl_cfg = sitl_config(sc, ports, out, holds=lockstep)
    fs_cfg = failsafe_config(sc, ports, out, lockstep)
    for old in ("sitl.json", "truth.npy", "failsafe.tlog", "failsafe.jsonl", "relay.json"):
        (out / old).unlink(missing_ok=True)
    procs = Processes()
    with ExitStack() as stack:
        stack.callback(procs.close)
        clock = ["--lockstep"] if lockstep else []
        relay = procs.start("relay", relay_argv(lb.link, ports, out), out / "relay.log") if lb.link else None
        sitl = procs.start("sitl", [str(BIN / "sitl"), "run", "--config", str(sitl_cfg), *clock, "--report", str(out / "sitl.json"),
                                    "--truth-log", str(out / "truth.npy")], out / "sitl.log")  # fmt: skip
        fs = procs.start("failsafe", [daemon_cmd, "run", "--config", str(fs_cfg), "--log-format", "json",
                                      "--tlog", str(out / "failsafe.tlog"), "--name", sc.name], out / "failsafe.jsonl")  # fmt: skip
        tail = EventTail(out / "failsafe.jsonl")
        progress(
            f"{sc.name}: loopback ({'lockstep' if lockstep else 'real time'}), {sc.controller}, {sc.gyroscopics} gyroscopics; logs in {out}"
        )
        deadline = time.monotonic() + lb.timeout_s
        while tail.first("started") is None:
            tail.poll()
            _check_alive(sitl, fs, out)
            if time.monotonic() > deadline:
                raise LoopbackError("the daemon did not start")
            time.sleep(0.05)
        if lb.start == "ground":
            held = (lambda: _log_has(out / "sitl.log", HOLD_LINE)) if lockstep else None
            run_keeping_sigint(
                fly_up(f"udpin://127.0.0.1:{ports.gcs_client}", lb.takeoff_altitude_m, lb.settle_s, lb.timeout_s, progress, held)
            )
            _inject(sc.failed_motor, ports, progress)
            if lb.second_failed_motor is not None:
                if lockstep:  # sim time stops at the second hold until the second injection
                    while not _log_has(out / "sitl.log", HOLD_LINE, 2):
                        _check_alive(sitl, fs, out)
                        if time.monotonic() > deadline:
                            raise LoopbackError("the SITL did not reach the second injection's hold")
                        time.sleep(0.01)
                else:
                    time.sleep(lb.second_inject_after_s)
                _inject(lb.second_failed_motor, ports, progress)
        last_note = time.monotonic()
        finished = None
        blackout_at = None  # wall time the relay's blackout is due ([loopback.link] blackout_s)
        while finished is None:
            if blackout_at is not None and time.monotonic() >= blackout_at:
                blackout_at = None
                os.kill(relay.pid, signal.SIGUSR1)
                progress(f"  link blackout of {lb.link.blackout_s:g} s ({lb.link.blackout_direction})")
            for e in tail.poll():
                if e["event"] == "planned" and relay is not None and lb.link.blackout_s > 0 and blackout_at is None:
                    blackout_at = time.monotonic() + lb.link.blackout_after_plan_s
                if e["event"] in ("detected", "engaging", "planned", "control_confirmed", "touchdown", "done", "aborted",
                                  "second_failure_out_of_scope", "second_failure_same_axis", "unflyable", "telemetry_stale", "plan_fallback"):  # fmt: skip
                    extra = {k: e[k] for k in ("motor", "source", "duration_s", "vertical_speed_m_s", "reason") if k in e}
                    progress(f"  t={e.get('sim_time_s') or 0:7.2f} s  {e['event']:<20} {extra if extra else ''}")
                if e["event"] in ("done", "aborted"):
                    finished = e["event"]
                elif e["event"] == "vehicle_statustext" and str(e.get("text", "")).startswith("Touchdown: crashed"):
                    progress(f"  vehicle: {e['text']}")
                    finished = "crashed"
            _check_alive(sitl, fs, out)
            now = time.monotonic()
            if now > deadline:
                finished = "timeout"
                progress(f"  timeout after {lb.timeout_s:g} s wall")
            elif now - last_note > 5.0:
                last_note = now
                progress(f"  ... {now - wall0:.0f} s wall")
            time.sleep(0.02)
        time.sleep(0.3)  # let the SITL see the disarm
        procs.stop("failsafe")
        procs.stop("sitl")
        procs.stop("relay")
        tail.poll()
    if not (out / "sitl.json").exists():
        raise LoopbackError(f"the SITL wrote no report ({out / 'sitl.json'})")
    report, rec = build_loopback_report(sc, out, tail, finished, time.perf_counter() - wall0)
    if lb.link is not None and (out / "relay.json").exists():
        report["link"] = {"relay": json.loads((out / "relay.json").read_text()), "blackout_s": lb.link.blackout_s}
    return report, rec


def _check_alive(sitl, fs, out: Path) -> None:
    for name, p, log in (("sitl run", sitl, "sitl.log"), ("failsafe run", fs, "failsafe.jsonl")):
        if p.poll() is not None:
            text = (out / log).read_text()[-800:] if (out / log).exists() else ""
            raise LoopbackError(f"{name} exited with status {p.returncode}:\n{text}")
