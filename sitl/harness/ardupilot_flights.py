"""Flights on the real ArduCopter SITL (:mod:`sitl.harness.ardupilot`) and their acceptance.

``sitl ardupilot-fly`` is the healthy demo (:func:`fly_healthy`): EKF/GPS, arm, GUIDED takeoff
to 5 m, LOITER hold, a GUIDED 10 m move, and the figures from the physics' true state.
``sitl ardupilot-failsafe`` flies the failsafe daemon against it (:func:`fly_failure`, one
booted instance for every motor and run: :func:`run_failsafe_campaign`).  The figures come from
the physics (the backend's status and its JSON packet log), judged by
:func:`sitl.harness.metrics.landing_accepted`; the autopilot is flown through
:class:`sitl.harness.ardupilot_gcs.Gcs`.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import time
from pathlib import Path

from failsafe.model.resources import data_file
from failsafe.model.rotation import tilt_deg
from sitl.harness.ardupilot import BUILD_HINT, SCRIPT, ArduPilotError, ArduPilotSitl, find_arducopter
from sitl.harness.ardupilot_gcs import Gcs, wait_ready_to_fly
from sitl.harness.metrics import judge_landing, moved_site, touchdown_figures
from sitl.harness.processes import Daemon

DAEMON_CONFIG = data_file("failsafe", "failsafe_ardupilot.toml")
FORCE_DISARM = 21196  # param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces it (a disarm in flight too)


def sim_wait(sitl: ArduPilotSitl, seconds: float, *, every_s: float = 0.05, sample=None) -> list[dict]:
    """Wait ``seconds`` of sim time (the backend's clock), sampling the truth every ``every_s`` wall s."""
    st = sitl.truth()
    t_end = st["sim_time_s"] + seconds
    rows = [st]
    while st["sim_time_s"] < t_end:
        time.sleep(every_s)
        st = sitl.truth()
        rows.append(st)
        if sample is not None:
            sample(st)
    return rows


def rest_down_m(sitl: ArduPilotSitl) -> float:
    return sitl.truth()["pos_ned_m"][2]


def take_off(sitl: ArduPilotSitl, gcs: Gcs, alt_m: float, home_down_m: float) -> float:
    """GUIDED, arm, MAV_CMD_NAV_TAKEOFF to ``alt_m`` above the rest height ``home_down_m``, and wait
    (30 s of sim time at most) until the physics is there (within 0.1 m, < 0.2 m/s); the sim time
    of the takeoff command."""
    gcs.set_mode("GUIDED")
    gcs.arm()
    deadline = time.monotonic() + 20.0
    while True:  # just after a landing ArduCopter refuses it (FAILED) until its land detector has said landed
        r = gcs.command(gcs.mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m)
        if r == 0 or time.monotonic() > deadline:
            break
        time.sleep(0.5)
        if not gcs.armed():
            gcs.arm()
    if r != 0:
        raise ArduPilotError(f"takeoff refused (result {r}); {gcs.texts[-5:]}")
    t_take = sitl.truth()["sim_time_s"]
    while True:
        st = sitl.truth()
        height = home_down_m - st["pos_ned_m"][2]
        if abs(height - alt_m) < 0.1 and abs(st["vel_ned_m_s"][2]) < 0.2:
            return t_take
        if st["sim_time_s"] - t_take > 30.0:
            raise ArduPilotError(f"takeoff to {alt_m} m not reached in 30 s sim (height {height:.2f} m)")
        time.sleep(0.05)


def fly_healthy(
    sitl: ArduPilotSitl, gcs: Gcs, *, alt_m: float = 5.0, hold_s: float = 10.0, move_m: float = 10.0, log=print
) -> dict:
    """The healthy acceptance flight; every figure from the physics' true state (the backend's status)."""
    out: dict = {}
    home_down = rest_down_m(sitl)
    out["ready_wall_s"] = wait_ready_to_fly(gcs)
    log(f"EKF3 uses GPS and pre-arm passes after {out['ready_wall_s']:.1f} s wall (sim {sitl.truth()['sim_time_s']:.1f} s)")
    t_take = take_off(sitl, gcs, alt_m, home_down)

    def height(st):
        return home_down - st["pos_ned_m"][2]

    sim_wait(sitl, 3.0)
    log(f"at {alt_m:g} m after {sitl.truth()['sim_time_s'] - t_take:.1f} s sim; LOITER")
    gcs.rc_override = [1500, 1500, 1500, 1500, 0, 0, 0, 0]  # mid sticks: LOITER holds
    time.sleep(0.3)
    gcs.set_mode("LOITER")
    sim_wait(sitl, 1.0)
    rows = sim_wait(sitl, hold_s)
    hs = [height(s) for s in rows]
    p0 = rows[0]["pos_ned_m"]
    out["loiter_height_min_m"], out["loiter_height_max_m"] = min(hs), max(hs)
    out["loiter_max_height_error_m"] = max(abs(h - alt_m) for h in hs)
    out["loiter_max_horizontal_drift_m"] = max(math.dist(s["pos_ned_m"][:2], p0[:2]) for s in rows)
    out["loiter_samples"] = len(rows)
    log(
        f"LOITER {hold_s:g} s: height {out['loiter_height_min_m']:.3f}..{out['loiter_height_max_m']:.3f} m "
        f"(max error {out['loiter_max_height_error_m']:.3f} m), horizontal drift {out['loiter_max_horizontal_drift_m']:.3f} m"
    )
    gcs.set_mode("GUIDED")
    start = sitl.truth()["pos_ned_m"]
    target = (start[0] + move_m, start[1], -alt_m)
    gcs.goto_local(*target)
    t_move = sitl.truth()["sim_time_s"]

    def err(st):
        p = st["pos_ned_m"]
        return math.dist((p[0], p[1], height(st)), (target[0], target[1], alt_m))

    while True:
        st = sitl.truth()
        if err(st) < 0.5 and math.hypot(*st["vel_ned_m_s"][:2]) < 0.1:
            break
        if st["sim_time_s"] - t_move > 30.0:
            raise ArduPilotError(f"GUIDED move not arrived in 30 s sim (error {err(st):.2f} m)")
        time.sleep(0.05)
    out["move_arrival_s"] = st["sim_time_s"] - t_move
    rows = sim_wait(sitl, 3.0)
    out["move_final_error_m"] = err(rows[-1])
    out["move_max_error_after_arrival_m"] = max(err(s) for s in rows)
    log(
        f"GUIDED {move_m:g} m move: arrived (< 0.5 m, < 0.1 m/s) after {out['move_arrival_s']:.1f} s sim; "
        f"error over the next 3 s <= {out['move_max_error_after_arrival_m']:.3f} m"
    )
    st = sitl.truth()
    out["sim_time_s"] = st["sim_time_s"]
    out["wall_frames_per_s"] = st.get("wall_frames_per_s")
    out["touchdowns"] = st["touchdowns"]
    return out


# ---- the failsafe daemon against the real ArduCopter ---------------------------------------


def daemon_config(work_dir: Path, name: str, changes: dict[str, dict]) -> Path:
    """DAEMON_CONFIG with ``changes`` (table -> {key: value}, e.g. ``{"detection.reflex": {"enabled": True}}``), written
    as ``work_dir/name.toml``; the paths it reads point to the shipped files (``failsafe:...``)."""
    import tomlkit

    doc = tomlkit.parse(DAEMON_CONFIG.read_text())
    doc["airframe"] = f"failsafe:{doc['airframe']}"
    doc["control"]["gains"] = f"failsafe:{doc['control']['gains']}"
    for table, values in changes.items():
        node = doc
        for part in table.split("."):
            if part not in node:
                node[part] = tomlkit.table()
            node = node[part]
        for key, value in values.items():
            node[key] = value
    out = Path(work_dir) / f"{name}.toml"
    out.write_text(tomlkit.dumps(doc))
    return out


def start_daemon(sitl: ArduPilotSitl, *, config: Path = DAEMON_CONFIG, name: str = "ardupilot") -> Daemon:
    """``failsafe run --autopilot ardupilot`` on the companion port (SERIAL1), its logs in the work folder."""
    return Daemon(sitl.companion_port, ["--autopilot", "ardupilot"], config=config, work_dir=sitl.work_dir, name=name,
                  error=ArduPilotError)  # fmt: skip


def _sim_at(rows: list, mono_ns: int) -> float | None:
    """The backend's sim time of the last JSON frame received at or before ``mono_ns``."""
    t = None
    for m, _f, sim, _p in rows:
        if m > mono_ns:
            break
        t = sim
    return t


def _on_the_ground_repaired(sitl: ArduPilotSitl, gcs: Gcs, *, wait: bool = True) -> None:
    """Every motor at its file's thrust and ArduCopter disarmed: before a flight (``wait``: until it says so), and
    after one (not waiting: a flight's own error is what it raises)."""
    sitl.control.repair_motors()
    if gcs.armed():
        gcs.command(gcs.mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_DISARM)
        if wait:
            gcs.wait(lambda: not gcs.armed(), 10.0, "disarmed before the flight")


def _hover_monitored(sitl: ArduPilotSitl, gcs: Gcs, daemon: Daemon, alt_m: float, hover_s: float) -> tuple[float, int]:
    """The daemon has found the vehicle; GUIDED take-off to ``alt_m`` and ``hover_s`` of sim time there: the rest
    height (NED down, m) and the touchdowns so far."""
    daemon.wait("vehicle_found", 30.0)
    home_down = rest_down_m(sitl)
    n_td = len(sitl.truth()["touchdowns"])
    take_off(sitl, gcs, alt_m, home_down)
    sim_wait(sitl, hover_s)
    return home_down, n_td


def fly_failure(
    sitl: ArduPilotSitl,
    gcs: Gcs,
    motor: int,
    *,
    alt_m: float = 5.0,
    hover_s: float = 3.0,
    via: str = "backend",
    config: Path = DAEMON_CONFIG,
    log=print,
    name: str | None = None,
    kill_after_s: float | None = None,
) -> dict:
    """One acceptance flight: the daemon (ArduPilot adapter) monitors; GUIDED takeoff to ``alt_m``;
    ``motor`` fails (``via`` "backend": the physics' side, at a known sim time; "param": ArduPilot's
    SIM_ENGINE_MUL 0 + SIM_ENGINE_FAIL); the daemon detects it, engages through the Lua script and
    lands.  Every outcome figure is the physics' own (touchdown speed, tilt, position).

    ``kill_after_s``: SIGKILL the daemon that long (wall) after its detection, mid-landing: the
    script must release the motors within BRF_TIMEOUT_MS; what ArduPilot then does is reported."""
    if not 1 <= motor <= 4:
        raise ArduPilotError(f"motor = {motor} out of range (allowed: 1..4)")
    if via not in ("backend", "param"):
        raise ArduPilotError(f"via = {via!r} (allowed: backend, param)")
    out: dict = {"motor": motor, "via": via}
    _on_the_ground_repaired(sitl, gcs)
    daemon = start_daemon(sitl, config=config, name=name or f"motor{motor}")
    try:
        home_down, n_td = _hover_monitored(sitl, gcs, daemon, alt_m, hover_s)
        st = sitl.truth()
        site = st["pos_ned_m"]
        out["failure_height_m"] = home_down - site[2]
        t_fail_mono = time.monotonic_ns()
        if via == "backend":
            out["failure_sim_s"] = sitl.backend_request({"cmd": "motor", "motor": motor, "failed": True})["sim_time_s"]
        else:
            gcs.set_param("SIM_ENGINE_MUL", 0)
            t_fail_mono = time.monotonic_ns()
            gcs.set_param("SIM_ENGINE_FAIL", 1 << (motor - 1))
        log(f"motor {motor} failed ({via}) at {out['failure_height_m']:.2f} m")
        t_det_mono, det = daemon.wait("detected", 10.0)
        time.sleep(0.6)
        rows = sitl.backend_request({"cmd": "servo_log", "since_mono_ns": t_fail_mono, "limit": 1500})["rows"]
        off = daemon.wait("engaging", 2.0)[1]["off_motors"]
        b_opposite = next(m for m in off if m != det["motor"])  # the daemon's other stopped motor (the failed one's partner)
        # the first JSON frame with the partner stopped: the script's reflex may stop it before the daemon detects
        engage = next((row for row in rows if row[3][b_opposite - 1] < 1100), None)
        if via == "param":
            fail_row = next((row for row in rows if row[3][motor - 1] <= 1000), None)
            out["failure_sim_s"] = None if fail_row is None else fail_row[2]
        det_sim = _sim_at(rows, t_det_mono)
        out["detected_motor"] = det["motor"]
        out["detection_source"] = det.get("source")
        out["detection_latency_ms"] = (
            None if det_sim is None or out["failure_sim_s"] is None else (det_sim - out["failure_sim_s"]) * 1e3
        )
        out["detection_latency_wall_ms"] = (t_det_mono - t_fail_mono) * 1e-6
        out["engagement_latency_ms"] = None if engage is None else (engage[0] - t_det_mono) * 1e-6
        out["engagement_latency_sim_ms"] = None if engage is None or det_sim is None else (engage[2] - det_sim) * 1e3
        # the whole chain, in the physics' time: the failure -> the first motor output that the failsafe changed
        out["failure_to_output_ms"] = (
            None if engage is None or out["failure_sim_s"] is None else (engage[2] - out["failure_sim_s"]) * 1e3
        )
        out["reflex_texts"] = [t for w, t in gcs.texts if t.startswith("BRF: reflex") and w >= t_fail_mono * 1e-9]
        rc = daemon.first("reflex_configured")
        out["reflex_configured"] = None if rc is None else rc[1].get("params")
        log(f"detected motor {det['motor']} ({det.get('source')}) after {out['detection_latency_ms']} ms sim; "
            f"first PWM change {out['engagement_latency_ms']} ms after it, {out['failure_to_output_ms']} ms sim after the failure")  # fmt: skip
        if kill_after_s is not None:
            time.sleep(max(0.0, kill_after_s - (time.monotonic_ns() - t_det_mono) * 1e-9))
            t_kill = time.monotonic_ns()
            daemon.stop(signal.SIGKILL)
            out["killed_at_height_m"] = home_down - sitl.truth()["pos_ned_m"][2]
            time.sleep(0.5)
            rows = sitl.backend_request({"cmd": "servo_log", "since_mono_ns": t_kill, "limit": 1500})["rows"]
            # ArduPilot's own mixer never puts a motor at MOT_PWM_MIN in flight (MOT_SPIN_MIN 0.15 -> 1150 us)
            back = next((row for row in rows if row[3][b_opposite - 1] >= 1100), None)
            out["release_after_kill_ms"] = None if back is None else (back[0] - t_kill) * 1e-6
            out["release_after_kill_sim_ms"] = None if back is None else (back[2] - rows[0][2]) * 1e3
            log(
                f"daemon killed at {out['killed_at_height_m']:.2f} m; ArduPilot's outputs back after {out['release_after_kill_ms']} ms"
            )
            # what ArduPilot does with the vehicle then (its mode is still GUIDED; one rotor is dead)
            after = sim_wait(sitl, 8.0)
            tilts = [tilt_deg(r["quat_wxyz"]) for r in after]
            out["after_kill_max_tilt_deg"] = max(tilts)
            out["after_kill_min_height_m"] = min(home_down - r["pos_ned_m"][2] for r in after)
            out["after_kill_max_yaw_rate_rad_s"] = max(abs(r["omega_frd_rad_s"][2]) for r in after)
            tds = sitl.truth()["touchdowns"][n_td:]
            out["after_kill_touchdown"] = tds[0] if tds else None
            out["script_texts"] = [t for _, t in gcs.texts if t.startswith("BRF: ")][-3:]
            log(f"after the kill: tilt up to {out['after_kill_max_tilt_deg']:.0f} deg, yaw rate up to "
                f"{out['after_kill_max_yaw_rate_rad_s']:.1f} rad/s, lowest {out['after_kill_min_height_m']:.2f} m, touchdown {tds[:1]}")  # fmt: skip
            return out
        deadline = time.monotonic() + 60.0
        while len(sitl.truth()["touchdowns"]) <= n_td:
            if time.monotonic() > deadline:
                raise ArduPilotError(
                    f"no touchdown within 60 s of the failure; daemon {[e.get('event') for _, e in daemon.events[-10:]]}"
                )
            time.sleep(0.05)
        td = sitl.truth()["touchdowns"][n_td]
        # to the site of the daemon's last plan (a vehicle that fell behind was planned again from where it was)
        out.update(touchdown_figures(td, moved_site(site, [e for _, e in list(daemon.events)]), out["failure_sim_s"]))
        out["touchdown_distance_from_failure_m"] = math.dist(td["pos_ned_m"][:2], site[:2])
        try:
            daemon.wait("done", 15.0)
            out["daemon_done"] = True
        except ArduPilotError:
            out["daemon_done"] = False
        texts = [t for _, t in gcs.texts if t.startswith("BRF: ")]
        out["script_texts"] = texts[-4:]
        ab = daemon.first("aborted")
        out["daemon_aborted"] = None if ab is None else ab[1].get("reason")
        # a single failure: any second one the daemon heard of is false (the opposite motor's is harmless)
        out["second_failures"] = [
            {"event": e["event"], "motor": e.get("motor"), "source": e.get("source")}
            for _, e in list(daemon.events)
            if e.get("event") in ("second_failure_out_of_scope", "second_failure_same_axis")
        ]
        out["motor_degraded"] = [{"motor": e.get("motor"), "lost": e.get("lost_thrust_fraction")}
                                 for _, e in list(daemon.events) if e.get("event") == "motor_degraded"]  # fmt: skip
        learned = [e for _, e in list(daemon.events) if e.get("event") == "learned"]
        out["learned_hover_thrust_scale"] = learned[-1]["hover_thrust_scale"] if learned else None  # the last before the failure
        out["learned_hover_thrust_sd"] = learned[-1]["hover_thrust_scale_sd"] if learned else None
        out["replans"] = sum(e.get("event") == "replanned" for _, e in list(daemon.events))
        conf = daemon.first("control_confirmed")
        out["engage_confirmed_ms"] = None if conf is None else conf[1].get("engage_time_ms")
        time.sleep(1.0)  # at rest: the daemon is done, the motors are stopped
        judge_landing(out, sitl.truth(), n_td, motor)
        log(f"touchdown {out['touchdown_speed_m_s']:.2f} m/s, tilt {out['touchdown_tilt_deg']:.1f} deg, "
            f"{out['touchdown_distance_m']:.2f} m from the site ({td['outcome']}); daemon done={out['daemon_done']}")  # fmt: skip
        return out
    finally:
        daemon.stop()
        if via == "param":
            gcs.set_param("SIM_ENGINE_FAIL", 0)
        _on_the_ground_repaired(sitl, gcs, wait=False)


def fly_degraded(sitl: ArduPilotSitl, gcs: Gcs, motor: int, thrust_scale: float = 0.8, *, alt_m: float = 5.0,
                 hover_s: float = 4.0, watch_s: float = 8.0, config: Path = DAEMON_CONFIG, log=print) -> dict:  # fmt: skip
    """Degraded is not failed: the daemon monitors a GUIDED hover at ``alt_m``; ``motor``'s propeller is chipped
    in the physics (its thrust and drag torque times ``thrust_scale``); ArduCopter flies on as a quad for ``watch_s``
    of sim time, then LANDs.  What the daemon said (``motor_degraded``, any detection or engagement) and how the
    vehicle held its hover, from the physics."""
    if not 1 <= motor <= 4:
        raise ArduPilotError(f"motor = {motor} out of range (allowed: 1..4)")
    out: dict = {"motor": motor, "thrust_scale": thrust_scale}
    _on_the_ground_repaired(sitl, gcs)
    daemon = start_daemon(sitl, config=config, name=f"degraded{motor}")
    try:
        home_down, n_td = _hover_monitored(sitl, gcs, daemon, alt_m, hover_s)
        out["degraded_at_sim_s"] = sitl.backend_request({"cmd": "motor", "motor": motor, "thrust_scale": thrust_scale})[
            "sim_time_s"
        ]
        log(f"motor {motor} chipped: thrust x{thrust_scale:g} at {home_down - sitl.truth()['pos_ned_m'][2]:.2f} m")
        rows = sim_wait(sitl, watch_s)
        heights = [home_down - r["pos_ned_m"][2] for r in rows]
        out["height_min_m"], out["height_max_m"] = min(heights), max(heights)
        out["tilt_max_deg"] = max(tilt_deg(r["quat_wxyz"]) for r in rows)
        events = list(daemon.events)
        weak = [e for _, e in events if e.get("event") == "motor_degraded"]
        out["motor_degraded"] = [{"motor": e.get("motor"), "lost": e.get("lost_thrust_fraction"), "time_s": e.get("time_s")}
                                 for e in weak]  # fmt: skip
        out["degraded_reported_after_s"] = None if not weak else round(weak[0]["time_s"] - out["degraded_at_sim_s"], 3)
        out["detected"] = [e.get("motor") for _, e in events if e.get("event") == "detected"]
        out["engaged"] = any(e.get("event") == "engaging" for _, e in events)
        out["gcs_warnings"] = [t for _, t in gcs.texts if "weak" in t]
        gcs.set_mode("LAND")
        deadline = time.monotonic() + 60.0
        while len(sitl.truth()["touchdowns"]) <= n_td:
            if time.monotonic() > deadline:
                raise ArduPilotError("LAND did not reach the ground with the chipped propeller")
            time.sleep(0.05)
        out["land_touchdown"] = sitl.truth()["touchdowns"][n_td]
        gcs.wait(lambda: not gcs.armed(), 20.0, "ArduPilot's disarm after LAND")
        log(f"degraded flight: {out}")
        return out
    finally:
        daemon.stop()
        _on_the_ground_repaired(sitl, gcs, wait=False)


# ---- command line --------------------------------------------------------------------------


def cmd_ardupilot_fly(args) -> int:
    binary = Path(args.binary) if args.binary else find_arducopter()
    if binary is None or not binary.is_file():
        print(f"error: {f'--binary {binary} is not a file; ' if binary else ''}{BUILD_HINT}", file=sys.stderr)
        return 2
    if not 0.1 <= args.speedup <= 100:
        print(f"error: --speedup {args.speedup} out of range (allowed: 0.1..100)", file=sys.stderr)
        return 2
    work = Path(args.work_dir) if args.work_dir else None
    backend_args = ("--airframe", str(Path(args.airframe).resolve())) if args.airframe else ()
    if args.sitl:
        backend_args += ("--sitl", str(Path(args.sitl).resolve()))
    sitl = ArduPilotSitl(binary, work_dir=work, speedup=args.speedup, instance=args.instance, backend_args=backend_args)
    print(f"work dir {sitl.work_dir}; ArduCopter instance {sitl.instance}, speedup {args.speedup:g}")
    gcs = None
    try:
        sitl.start()
        gcs = Gcs(sitl.gcs_port)
        report = fly_healthy(sitl, gcs)
        gcs.rc_override = None
        gcs.set_mode("LAND")
        print("LAND")
    except ArduPilotError as exc:
        print(f"error: {exc}\n{sitl.logs()}", file=sys.stderr)
        return 1
    finally:
        if gcs is not None:
            gcs.close()
        sitl.stop()
    ok = report["loiter_max_height_error_m"] <= 0.2 and report["move_max_error_after_arrival_m"] <= 0.5
    print(json.dumps(report, indent=2))
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
    return 0 if ok else 1


def fly_identification(sitl: ArduPilotSitl, gcs: Gcs, steps, *, alt_m: float = 5.0, hover_s: float = 20.0, log=print) -> dict:
    """The identification manoeuvre's steps (failsafe/core/manoeuvre.py) flown in GUIDED with position and heading
    targets, timed by sim time: GUIDED take-off to ``alt_m``, ``hover_s`` of hover, the steps from the start's
    position and heading, LAND.  (An operator flies SYSID mode instead, ``failsafe manoeuvre --autopilot ardupilot``;
    its mixer chirps need a pilot's throttle in STABILIZE.)  Returns the sim times of the phases."""
    from failsafe.core import manoeuvre as mv

    home = rest_down_m(sitl)
    t_take = take_off(sitl, gcs, alt_m, home)
    t0 = sitl.truth()["sim_time_s"]
    while sitl.truth()["sim_time_s"] - t0 < hover_s:
        time.sleep(0.05)
    st = sitl.truth()
    # the EKF's local frame is the physics' (origin at the rest position, north-aligned): targets from the truth
    n0, e0, d0 = st["pos_ned_m"]
    att = gcs.message("ATTITUDE")
    yaw0 = float(att.yaw) if att is not None else 0.0
    t_start = st["sim_time_s"]
    for s in steps:
        while sitl.truth()["sim_time_s"] - t_start < s.at_s:
            time.sleep(0.02)
        gcs.goto_local_yaw(
            n0 + s.north_m, e0 + s.east_m, d0 - s.up_m, math.remainder(yaw0 + math.radians(s.yaw_deg), 2 * math.pi)
        )
        log(f"  t={s.at_s:5.1f} s  {s.what}")
    while sitl.truth()["sim_time_s"] - t_start < mv.duration_s(steps):
        time.sleep(0.05)
    t_end = sitl.truth()["sim_time_s"]
    n_td = len(sitl.truth()["touchdowns"])
    gcs.set_mode("LAND")
    deadline = time.monotonic() + 120.0
    while len(sitl.truth()["touchdowns"]) == n_td:
        if time.monotonic() > deadline:
            raise ArduPilotError("LAND did not reach the ground in 120 s")
        time.sleep(0.1)
    t_td = sitl.truth()["sim_time_s"]
    while gcs.armed():  # LAND disarms once landed; a DISARM_DELAY of 0 may leave it to us
        if sitl.truth()["sim_time_s"] - t_td > 5.0:
            gcs.command(gcs.mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
        if time.monotonic() > deadline:
            raise ArduPilotError("not disarmed after the landing")
        time.sleep(0.1)
    return {"take_off_sim_s": t_take, "manoeuvre_sim_s": (t_start, t_end), "touchdowns": sitl.truth()["touchdowns"]}


FAILSAFE_PARAMS = {
    "SCR_ENABLE": 1,  # Lua scripting on; birotor_failsafe.lua is in the instance's scripts/
    "DISARM_DELAY": 0,  # harness: the runner disarms between flights itself
    "LOG_BACKEND_TYPE": 0,  # harness: no dataflash logs in the work folder
}


def spread(rows: list[dict], keys=("detection_latency_ms", "engagement_latency_ms", "touchdown_speed_m_s", "touchdown_tilt_deg",
                                    "touchdown_distance_m")) -> dict:  # fmt: skip
    """min / median / max of each figure over the runs that produced it."""
    import statistics

    out = {}
    for k in keys:
        vals = [r[k] for r in rows if isinstance(r.get(k), (int, float))]
        if vals:
            out[k] = {"min": min(vals), "median": statistics.median(vals), "max": max(vals), "n": len(vals)}
    return out


def run_failsafe_campaign(binary: Path, motors: list[int], runs: int, *, via: str = "backend", work_dir: Path | None = None,
                          boot_speedup: float = 4.0, backend_args: tuple[str, ...] = (), log=print) -> dict:  # fmt: skip
    """One booted ArduCopter (EKF ready once, at ``boot_speedup``), then every motor ``runs`` times at speedup 1."""
    sitl = ArduPilotSitl(binary, work_dir=work_dir, speedup=boot_speedup, params=FAILSAFE_PARAMS, scripts=(SCRIPT,),
                         backend_args=backend_args)  # fmt: skip
    gcs = None
    rows: list[dict] = []
    try:
        sitl.start()
        gcs = Gcs(sitl.gcs_port)
        ready = wait_ready_to_fly(gcs)
        log(f"ArduCopter ready (EKF3 on GPS) after {ready:.1f} s wall at speedup {boot_speedup:g}")
        gcs.set_param("SIM_SPEEDUP", 1)  # the daemon and the script run on the wall clock
        for motor in motors:
            for k in range(runs):
                try:
                    rows.append(fly_failure(sitl, gcs, motor, via=via, log=log, name=f"motor{motor}-run{k + 1}"))
                except ArduPilotError as exc:
                    log(f"motor {motor} run {k + 1}: {exc}")
                    rows.append({"motor": motor, "run": k + 1, "error": str(exc), "ok": False})
    finally:
        if gcs is not None:
            gcs.close()
        sitl.stop()
    by_motor = {str(m): spread([r for r in rows if r["motor"] == m]) for m in motors}
    return {"runs": rows, "spread_by_motor": by_motor, "all_ok": all(r.get("ok") for r in rows)}


def cmd_ardupilot_failsafe(args) -> int:
    binary = Path(args.binary) if args.binary else find_arducopter()
    if binary is None or not binary.is_file():
        print(f"error: {f'--binary {binary} is not a file; ' if binary else ''}{BUILD_HINT}", file=sys.stderr)
        return 2
    motors = args.motor or [1, 2, 3, 4]
    bad = [m for m in motors if not 1 <= m <= 4]
    if bad or not 1 <= args.runs <= 50:
        print(f"error: --motor {bad} / --runs {args.runs} out of range (allowed: motors 1..4, runs 1..50)", file=sys.stderr)
        return 2
    work = Path(args.work_dir) if args.work_dir else None
    backend_args = ("--sitl", str(Path(args.sitl).resolve())) if args.sitl else ()
    report = run_failsafe_campaign(binary, motors, args.runs, via=args.via, work_dir=work, backend_args=backend_args)
    print(json.dumps(report["spread_by_motor"], indent=2))
    print(f"acceptance (<= 0.5 m/s, <= 0.5 m, <= 30 deg, the right motor): {'all met' if report['all_ok'] else 'NOT all met'}")
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
    return 0 if report["all_ok"] else 1


def add_cli(sub) -> None:
    """``sitl ardupilot-json`` (the physics backend) and ``sitl ardupilot-fly`` (the healthy demo)."""
    from sitl.backends.ardupilot_json import add_cli as add_json

    add_json(sub)
    p = sub.add_parser("ardupilot-fly", help="real ArduCopter SITL on our JSON physics: takeoff, LOITER hold, GUIDED move")
    p.add_argument("--binary", help="arducopter SITL binary (default: $ARDUPILOT_SITL or ../shared/ardupilot/bin/arducopter)")
    p.add_argument("--speedup", type=float, default=1.0, help="ArduPilot --speedup (sim s per wall s)")
    p.add_argument("--instance", type=int, help="ArduPilot -I N (default: the first with a free JSON port)")
    p.add_argument("--work-dir", help="ArduPilot's working directory (default: a new temporary folder)")
    p.add_argument("--airframe", help="airframe TOML for the physics instead of json_backend.toml's")
    p.add_argument("--sitl", help="SITL config TOML (noise, wind, gusts) for the physics instead of sitl/data/sitl.toml")
    p.add_argument("--report", help="write the figures (JSON) here")
    p.set_defaults(func=cmd_ardupilot_fly)
    p = sub.add_parser(
        "ardupilot-failsafe",
        help="real ArduCopter SITL + our daemon (ArduPilot adapter): 5 m hover, a motor fails, the daemon lands it",
    )
    p.add_argument("--binary", help="arducopter SITL binary (default: $ARDUPILOT_SITL or ../shared/ardupilot/bin/arducopter)")
    p.add_argument("--motor", type=int, action="append", help="motor to fail (1-4; repeat for several; default all four)")
    p.add_argument("--runs", type=int, default=1, help="flights per motor on the one booted instance (the spread)")
    p.add_argument(
        "--via",
        choices=("backend", "param"),
        default="backend",
        help="backend: the physics stops the rotor at a known sim time; param: ArduPilot's SIM_ENGINE_MUL/SIM_ENGINE_FAIL",
    )
    p.add_argument(
        "--work-dir", help="ArduPilot's working directory, with the daemon logs and tlogs (default: a temporary folder)"
    )
    p.add_argument("--sitl", help="SITL config TOML (noise, wind, gusts) for the physics instead of sitl/data/sitl.toml")
    p.add_argument("--report", help="write every run and the spread (JSON) here")
    p.set_defaults(func=cmd_ardupilot_failsafe)
