"""Healthy flights on the real firmware with the daemon watching: ``sitl firmware-soak``.

Issue 20's real-firmware acceptance: N healthy flights on one booted ArduCopter or PX4 v1.16.1, each flying
our physics in drawn gusty wind with hard manoeuvres (GUIDED velocity targets on ArduCopter, MAVSDK offboard
velocity setpoints on PX4: full-speed dashes, reversals at full speed, 3 m/s climbs and drops, hard stops),
the daemon monitoring from before the take-off to the disarm after LAND.  Each flight's figure is what the
daemon itself logs when the vehicle disarms (``detector_peak``: its model detector's highest CUSUM against
the threshold), and every ``detected`` / ``engaging`` / ``motor_degraded`` it said; the flight itself (speed,
tilt, height) comes from the physics' true state.  Zero engagements is the acceptance.

Real time throughout (ArduCopter at SIM_SPEEDUP 1 after its boot, PX4's simulator paced): the daemon and
the autopilot run on the wall clock as they would on a vehicle.  About a minute of wall time per flight.
"""

from __future__ import annotations

import asyncio
import json
import math
import signal
import sys
import threading
import time
from contextlib import aclosing
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from failsafe.model.rotation import tilt_deg

VMAX_XY_M_S = 8.0  # m/s, the dashes' top speed: both autopilots' configured limit is above it (WPNAV_SPEED / MPC_XY_VEL_MAX)
CLIMB_M_S, DROP_M_S = 3.0, 2.0  # m/s, the vertical segments (issue 20: "3 m/s climbs and drops"; PX4's MPC_Z_VEL_MAX_DN)
HEIGHT_RANGE_M = (5.0, 18.0)  # m above the rest height: a climb below, a drop above, either between


@dataclass(frozen=True)
class FlightPlan:
    """One drawn flight: the wind and the manoeuvre (horizontal NED velocity segments; the vertical one is chosen
    in flight from the height, so the vehicle stays within ``HEIGHT_RANGE_M``)."""

    index: int
    wind_ned_m_s: tuple[float, float, float]
    gust_sd_m_s: float
    gust_seed: int
    takeoff_m: float
    segments: tuple[tuple[float, float, float, str], ...]  # (north m/s, east m/s, seconds, vertical: climb|drop|hold|any)


def draw_plan(seed: int, index: int) -> FlightPlan:
    """Flight ``index`` of campaign ``seed``: wind 0-8 m/s from anywhere with 0-2.5 m/s gusts, a take-off to
    5-10 m, then eight 2-4 s segments: a dash at 4-8 m/s, its reversal at the same speed (the hardest stop
    there is), a hard stop, and so on; the last segment a stop."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, index]))
    speed, heading = rng.uniform(0.0, 8.0), rng.uniform(0.0, 2.0 * math.pi)
    wind = (round(speed * math.cos(heading), 2), round(speed * math.sin(heading), 2), 0.0)
    segs = []
    while len(segs) < 7:
        v, a = rng.uniform(4.0, VMAX_XY_M_S), rng.uniform(0.0, 2.0 * math.pi)
        vn, ve = v * math.cos(a), v * math.sin(a)
        segs.append((round(vn, 2), round(ve, 2), round(rng.uniform(2.0, 4.0), 2), str(rng.choice(["climb", "drop", "any"]))))
        segs.append((round(-vn, 2), round(-ve, 2), round(rng.uniform(2.0, 4.0), 2), "any"))  # reversed at full speed
        if rng.random() < 0.5:
            segs.append((0.0, 0.0, round(rng.uniform(1.5, 3.0), 2), "hold"))
    segs = segs[:7] + [(0.0, 0.0, 3.0, "hold")]
    return FlightPlan(index, wind, round(float(rng.uniform(0.0, 2.5)), 2), seed * 1000 + index,
                      round(float(rng.uniform(5.0, 10.0)), 1), tuple(segs))  # fmt: skip


def vertical_m_s(kind: str, height_m: float) -> float:
    """The segment's NED down velocity at ``height_m`` above the rest height."""
    lo, hi = HEIGHT_RANGE_M
    if height_m < lo or (kind == "climb" and height_m < hi):
        return -CLIMB_M_S
    if height_m > hi or (kind == "drop" and height_m > lo + 2.0):
        return DROP_M_S
    return 0.0


def daemon_verdict(events: list[dict], threshold_s: float) -> dict:
    """What the daemon said of one flight: its ``detector_peak`` at the disarm (the margin), every detection,
    engagement and weak-motor warning."""
    peaks = [e for e in events if e.get("event") == "detector_peak"]
    peak = next((e for e in peaks if e.get("why") == "disarmed"), peaks[0] if peaks else None)
    return {
        "peak_cusum_s": None if peak is None else peak["peak_cusum_s"],
        "peak_fraction_of_threshold": None if peak is None else peak["fraction_of_threshold"],
        "peak_motor": None if peak is None else peak["motor"],
        "judged_s": None if peak is None else peak["judged_s"],
        "peak_lost_fraction": None if peak is None else peak["peak_lost_fraction"],
        "drift": None if peak is None else peak["drift"],
        "threshold_s": threshold_s if peak is None else peak["threshold_s"],
        "detections": [
            {k: e.get(k) for k in ("motor", "source", "kind", "time_s")} for e in events if e.get("event") == "detected"
        ],
        "engagements": sum(1 for e in events if e.get("event") == "engaging"),
        "motor_degraded": [
            {"motor": e.get("motor"), "lost": e.get("lost_thrust_fraction")} for e in events if e.get("event") == "motor_degraded"
        ],  # fmt: skip
    }


def _flight_row(plan: FlightPlan, autopilot: str, touchdown: str, disarm: str, watch) -> dict:
    return {"flight": plan.index, "autopilot": autopilot, "wind_ned_m_s": list(plan.wind_ned_m_s),
            "gust_sd_m_s": plan.gust_sd_m_s, "touchdown": touchdown, "disarm": disarm, **watch.figures()}  # fmt: skip


class TruthWatch:
    """The flight's figures from the physics' true state, sampled as the runner polls it."""

    def __init__(self, home_down_m: float):
        self.home_down_m = home_down_m
        self.max_speed_m_s = self.max_tilt_deg = self.max_climb_m_s = self.max_sink_m_s = 0.0
        self.min_height_m, self.max_height_m = math.inf, -math.inf  # during the manoeuvre's segments

    def add(self, st: dict, *, manoeuvring: bool = False) -> float:
        """One truth sample (``manoeuvring``: one of the segments'); its height above the rest height (m)."""
        v = st["vel_ned_m_s"]
        h = self.home_down_m - st["pos_ned_m"][2]
        self.max_speed_m_s = max(self.max_speed_m_s, math.hypot(v[0], v[1]))
        self.max_climb_m_s, self.max_sink_m_s = max(self.max_climb_m_s, -v[2]), max(self.max_sink_m_s, v[2])
        self.max_tilt_deg = max(self.max_tilt_deg, tilt_deg(st["quat_wxyz"]))
        if manoeuvring:
            self.min_height_m, self.max_height_m = min(self.min_height_m, h), max(self.max_height_m, h)
        return h

    def figures(self) -> dict:
        return {k: round(getattr(self, k), 3) for k in ("max_speed_m_s", "max_tilt_deg", "max_climb_m_s", "max_sink_m_s",
                                                         "min_height_m", "max_height_m")}  # fmt: skip


def fly_segments(plan: FlightPlan, truth, send_velocity, watch: TruthWatch, *, period_s: float = 0.1) -> None:
    """Stream each segment's velocity every ``period_s`` of wall time (the autopilots drop a velocity target
    that is not renewed), its vertical part from the height of the moment."""
    for vn, ve, seconds, kind in plan.segments:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            h = watch.add(truth(), manoeuvring=True)
            send_velocity(vn, ve, vertical_m_s(kind, h))
            time.sleep(period_s)


def _wait_truth(truth, watch: TruthWatch, done, timeout_s: float, what: str, error) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        st = truth()
        watch.add(st)
        if done(st):
            return st
        if time.monotonic() > deadline:
            raise error(f"{what} not within {timeout_s:g} s wall")
        time.sleep(0.05)


# ---- ArduCopter -----------------------------------------------------------------------------------------------


def fly_ardupilot(sitl, gcs, plan: FlightPlan, threshold_s: float, *, config: Path | None = None) -> dict:
    """One healthy flight on the booted ArduCopter (``sitl`` :class:`sitl.harness.ardupilot.ArduPilotSitl`, ``gcs``
    its :class:`sitl.harness.ardupilot_gcs.Gcs`): the daemon (``config``, the shipped ArduPilot one by default) from
    before the take-off to after the disarm.  With the script's reflex on, its per-second CUSUM peaks (BRF_RPK, of
    its own threshold) and any reflex it fired are in the row too."""
    from sitl.harness.ardupilot import ArduPilotError
    from sitl.harness.ardupilot_flights import (
        DAEMON_CONFIG,
        FORCE_DISARM,
        _on_the_ground_repaired,
        rest_down_m,
        start_daemon,
        take_off,
    )

    _on_the_ground_repaired(sitl, gcs)
    sitl.backend_request({"cmd": "wind", "wind_ned_m_s": list(plan.wind_ned_m_s), "gust_sd_m_s": plan.gust_sd_m_s,
                          "gust_seed": plan.gust_seed})  # fmt: skip
    daemon = start_daemon(sitl, name=f"healthy{plan.index}", config=DAEMON_CONFIG if config is None else config)
    t_wall = time.monotonic()
    try:
        daemon.wait("vehicle_found", 30.0)
        home = rest_down_m(sitl)
        watch = TruthWatch(home)
        n_td = len(sitl.truth()["touchdowns"])
        take_off(sitl, gcs, plan.takeoff_m, home)
        mav = gcs.mavutil.mavlink

        def velocity(vn, ve, vd):
            gcs.send("set_position_target_local_ned_send", 0, gcs.target_system, 1, mav.MAV_FRAME_LOCAL_NED,
                     0b0000_1111_1100_0111, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0)  # fmt: skip

        fly_segments(plan, sitl.truth, velocity, watch)
        gcs.set_mode("LAND")
        td = _wait_truth(sitl.truth, watch, lambda st: len(st["touchdowns"]) > n_td, 90.0, "LAND's touchdown", ArduPilotError)
        disarm = "auto"
        try:
            gcs.wait(lambda: not gcs.armed(), 15.0, "ArduCopter's disarm after LAND")
        except ArduPilotError:  # its land detector can wait out a gusty touchdown: the pilot disarms
            gcs.command(gcs.mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_DISARM)
            gcs.wait(lambda: not gcs.armed(), 10.0, "the pilot's disarm after LAND")
            disarm = "by the pilot, 15 s after the touchdown"
        daemon.wait("detector_peak", 5.0)
        out = _flight_row(plan, "ardupilot", td["touchdowns"][n_td]["outcome"], disarm, watch)
    finally:
        daemon.stop()
        _on_the_ground_repaired(sitl, gcs, wait=False)
    out.update(daemon_verdict([e for _, e in daemon.events], threshold_s))
    peaks = [v for t, v in gcs.named.get("BRF_RPK", []) if t >= t_wall]
    out["reflex_peak_fraction_of_threshold"] = round(max(peaks), 3) if peaks else None
    out["reflex_texts"] = [t for w, t in gcs.texts if w >= t_wall and t.startswith("BRF: reflex")]
    out["wall_s"] = round(time.monotonic() - t_wall, 1)
    return out


def run_ardupilot(binary: Path, plans: list[FlightPlan], threshold_s: float, *, work_dir: Path | None = None,
                  plant_airframe: Path | None = None, log=print) -> list[dict]:  # fmt: skip
    from sitl.harness.ardupilot import SCRIPT, ArduPilotError, ArduPilotSitl
    from sitl.harness.ardupilot_flights import FAILSAFE_PARAMS
    from sitl.harness.ardupilot_gcs import Gcs, wait_ready_to_fly

    backend_args = () if plant_airframe is None else ("--airframe", str(Path(plant_airframe).resolve()))
    sitl = ArduPilotSitl(binary, work_dir=work_dir, speedup=4.0, params=FAILSAFE_PARAMS, scripts=(SCRIPT,),
                         backend_args=backend_args)  # fmt: skip
    gcs = None
    rows = []
    try:
        sitl.start()
        gcs = Gcs(sitl.gcs_port)
        log(f"ArduCopter ready after {wait_ready_to_fly(gcs):.1f} s wall (speedup 4); flying at speedup 1 in {sitl.work_dir}")
        gcs.set_param("SIM_SPEEDUP", 1)  # the daemon and the script run on the wall clock
        for plan in plans:
            try:
                rows.append(fly_ardupilot(sitl, gcs, plan, threshold_s))
            except ArduPilotError as exc:
                rows.append({"flight": plan.index, "autopilot": "ardupilot", "error": str(exc)})
            log(_line(rows[-1]))
            if "error" in rows[-1]:
                break  # the vehicle may be down or on its back: the next flight would only fail to arm
    finally:
        if gcs is not None:
            gcs.close()
        sitl.stop()
    return rows


# ---- PX4 ------------------------------------------------------------------------------------------------------


class _Loop:
    """MAVSDK's asyncio calls from this synchronous runner: one event loop on a thread."""

    def __init__(self):
        self.loop = asyncio.new_event_loop()
        threading.Thread(target=self.loop.run_forever, daemon=True, name="mavsdk").start()

    def __call__(self, coro, timeout_s: float = 120.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)


def fly_px4(px4, run, tel, act, offboard, port: int, plan: FlightPlan, threshold_s: float) -> dict:
    """One healthy flight on the booted PX4 (``px4`` :class:`sitl.harness.px4.Px4Sitl`; MAVSDK's telemetry,
    action and offboard plugins driven through ``run``), the px4-dds daemon on the companion link ``port``."""
    from mavsdk.asyncio.plugins.offboard import VelocityNedYaw

    from sitl.harness.px4 import Px4Error, mavsdk_takeoff, start_dds_daemon

    px4.control.repair_motors()
    px4.sim_request({"cmd": "wind", "wind_ned_m_s": list(plan.wind_ned_m_s), "gust_sd_m_s": plan.gust_sd_m_s,
                     "gust_seed": plan.gust_seed})  # fmt: skip
    daemon = start_dds_daemon(px4, port, name=f"healthy{plan.index}")
    t_wall = time.monotonic()

    def truth():
        return px4.sim_request({"cmd": "status"})

    try:
        daemon.wait("vehicle_found", 30.0)
        home = truth()["pos_ned_m"][2]
        watch = TruthWatch(home)
        n_td = len(truth()["touchdowns"])
        run(mavsdk_takeoff(tel, act, plan.takeoff_m))
        _wait_truth(truth, watch, lambda st: home - st["pos_ned_m"][2] > plan.takeoff_m - 0.3, 60.0, "the take-off", Px4Error)
        run(offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0)))
        run(offboard.start())
        try:
            fly_segments(plan, truth, lambda vn, ve, vd: run(offboard.set_velocity_ned(VelocityNedYaw(vn, ve, vd, 0.0))), watch)
        finally:
            run(offboard.stop())
        run(act.land())
        td = _wait_truth(truth, watch, lambda st: len(st["touchdowns"]) > n_td, 90.0, "LAND's touchdown", Px4Error)

        async def disarmed():
            async with aclosing(tel.subscribe_armed()) as g:
                async for armed in g:
                    if not armed:
                        return

        disarm = "auto"
        try:
            run(asyncio.wait_for(disarmed(), 15.0))
        except TimeoutError:  # its land detector can wait out a gusty touchdown: the pilot disarms
            run(act.kill())
            run(asyncio.wait_for(disarmed(), 10.0))
            disarm = "by the pilot, 15 s after the touchdown"
        daemon.wait("detector_peak", 5.0)
        out = _flight_row(plan, "px4", td["touchdowns"][n_td]["outcome"], disarm, watch)
    finally:
        daemon.stop()
    out.update(daemon_verdict([e for _, e in daemon.events], threshold_s))
    out["wall_s"] = round(time.monotonic() - t_wall, 1)
    return out


def run_px4(px4_dir: Path, plans: list[FlightPlan], threshold_s: float, *, work_dir: Path | None = None,
            plant_airframe: Path | None = None, log=print) -> list[dict]:  # fmt: skip
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    from sitl.harness.processes import free_udp_ports
    from sitl.harness.px4 import Px4Error, Px4Sitl, add_companion_link

    run = _Loop()
    rows = []
    sim_args = () if plant_airframe is None else ("--airframe", str(Path(plant_airframe).resolve()))
    with Px4Sitl(px4_dir, agent=True, work_dir=work_dir, sim_args=sim_args) as px4:

        async def connect():
            drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
            await drone.add_any_connection(px4.mavlink_url)
            return drone, await drone.first_autopilot(timeout_s=30.0)

        _drone, system = run(connect(), 60.0)
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        (port,) = free_udp_ports(1)
        add_companion_link(px4, port)
        px4.sim_request({"cmd": "pace", "realtime": True})
        log(f"PX4 v1.16.1 instance {px4.instance}, simulator in real time; logs in {px4.work_dir}")
        for plan in plans:
            try:
                rows.append(fly_px4(px4, run, tel, act, off, port, plan, threshold_s))
            except (Px4Error, TimeoutError, ActionError, OffboardError) as exc:
                rows.append({"flight": plan.index, "autopilot": "px4", "error": repr(exc)})
            log(_line(rows[-1]))
            if "error" in rows[-1]:
                break  # the vehicle may be down or on its back: the next flight would only fail to arm
    return rows


# ---- the campaign ---------------------------------------------------------------------------------------------


def _line(r: dict) -> str:
    if "error" in r:
        return f"flight {r['flight']}: error {r['error']}"
    return (f"flight {r['flight']}: wind {math.hypot(*r['wind_ned_m_s'][:2]):.1f} m/s gusts {r['gust_sd_m_s']:.1f}, "
            f"up to {r['max_speed_m_s']:.1f} m/s and {r['max_tilt_deg']:.0f} deg, {r['min_height_m']:.1f}-{r['max_height_m']:.1f} m; "
            f"peak CUSUM {r['peak_fraction_of_threshold']} of the threshold (motor {r['peak_motor']}), one-sample lost thrust "
            f"{r['peak_lost_fraction']} at most (drift {r['drift']}), {r['judged_s']} s judged; "
            f"{r['engagements']} engagements, {len(r['detections'])} detections, {len(r['motor_degraded'])} weak-motor warnings; "
            f"{r['wall_s']} s wall")  # fmt: skip


def summarise(rows: list[dict], autopilot: str, seed: int) -> dict:
    flown = [r for r in rows if "error" not in r]
    peaks = [r["peak_fraction_of_threshold"] for r in flown if r["peak_fraction_of_threshold"] is not None]
    return {
        "autopilot": autopilot,
        "seed": seed,
        "flights": len(rows),
        "flights_flown": len(flown),
        "errors": [r for r in rows if "error" in r],
        "engagements": sum(r["engagements"] for r in flown),
        "disarmed_by_the_pilot": sum(1 for r in flown if r.get("disarm") != "auto"),
        "detections": sum(len(r["detections"]) for r in flown),
        "motor_degraded_warnings": sum(len(r["motor_degraded"]) for r in flown),
        "judged_s": round(sum(r["judged_s"] or 0.0 for r in flown), 1),
        "peak_fraction_of_threshold_max": max(peaks) if peaks else None,
        "peak_fraction_of_threshold_median": float(np.median(peaks)) if peaks else None,
        "peak_lost_fraction_max": max(
            (r["peak_lost_fraction"] for r in flown if r["peak_lost_fraction"] is not None), default=None
        ),
        "max_speed_m_s": max((r["max_speed_m_s"] for r in flown), default=None),
        "max_tilt_deg": max((r["max_tilt_deg"] for r in flown), default=None),
        "rows": rows,
    }


def plot(report: dict, path: Path) -> None:
    """Each flight's margins: the peak CUSUM against its threshold (it engages at 1), and the highest one-sample lost
    thrust against the CUSUM's drift (below 1 the CUSUM never rises)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in report["rows"] if "error" not in r and r["peak_fraction_of_threshold"] is not None]
    flights = [r["flight"] for r in rows]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 3.6))
    a1.bar(flights, [r["peak_fraction_of_threshold"] for r in rows], color="tab:blue")
    a1.axhline(1.0, color="tab:red", label="threshold: engages")
    a1.axhline(0.5, color="tab:orange", ls="--", label="half the threshold")
    a1.set_ylim(0.0, 1.1)
    a1.set_ylabel("peak CUSUM / threshold")
    a2.bar(flights, [r["peak_lost_fraction"] / r["drift"] for r in rows], color="tab:green")
    a2.axhline(1.0, color="tab:red", label="the drift: the CUSUM rises above it")
    a2.set_ylim(0.0, max(1.1, max((r["peak_lost_fraction"] / r["drift"] for r in rows), default=0.0) * 1.1))
    a2.set_ylabel("peak one-sample lost thrust / drift")
    for ax in (a1, a2):
        ax.set_xlabel("flight")
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(f"{report['autopilot']}: {report['flights_flown']} healthy flights, {report['engagements']} engagements")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cmd_firmware_soak(args) -> int:
    from failsafe.core.settings import load_settings
    from failsafe.model.resources import data_file

    if not 1 <= args.flights <= 200:
        print(f"error: --flights {args.flights} out of range (allowed: 1..200)", file=sys.stderr)
        return 2
    if args.autopilot == "ardupilot":
        from sitl.harness.ardupilot import BUILD_HINT, find_arducopter

        firmware = find_arducopter()
        config = "failsafe_ardupilot.toml"
    else:
        from sitl.harness.px4 import find_px4_dir

        firmware = find_px4_dir()
        BUILD_HINT = "PX4 v1.16.1 SITL not found: set PX4_SITL_DIR or place it at ../shared/px4 (see its BUILD.md)"
        config = "failsafe_px4_dds.toml"
    if firmware is None:
        print(f"error: {BUILD_HINT}", file=sys.stderr)
        return 2
    threshold_s = load_settings(data_file("failsafe", config)).detection.model.cusum_threshold_s
    plans = [draw_plan(args.seed, k) for k in range(1, args.flights + 1)]
    # SIGTERM unwinds as Ctrl-C does, so the firmware, its agent and the daemon are stopped (killed by a SIGTERM to
    # this process, PX4 and its agent ran on: the next boot failed on PX4's work queue)
    signal.signal(signal.SIGTERM, lambda signum, _frame: sys.exit(128 + signum))
    work = Path(args.work_dir) if args.work_dir else None
    t0 = time.monotonic()
    runner = run_ardupilot if args.autopilot == "ardupilot" else run_px4
    plant = None
    if args.plant_airframe:
        from failsafe.model.airframe import load_airframe
        from failsafe.model.resources import resolve
        from failsafe.model.specs import ConfigError

        plant = resolve(args.plant_airframe)  # a path, or a shipped one (sitl:airframes/paper_x_heavier.toml)
        try:
            load_airframe(plant)  # its error names the file, the key, the value and the range, before anything boots
        except (ConfigError, OSError) as exc:
            print(f"error: --plant-airframe {plant}: {exc}", file=sys.stderr)
            return 2
    rows = runner(firmware, plans, threshold_s, work_dir=work, plant_airframe=plant, log=lambda s: print(s, flush=True))
    report = summarise(rows, args.autopilot, args.seed)
    report["wall_s"] = round(time.monotonic() - t0, 1)
    print(f"{args.autopilot}: {report['flights_flown']}/{report['flights']} flights flown, {report['engagements']} engagements, "
          f"{report['detections']} detections, {report['motor_degraded_warnings']} weak-motor warnings; peak CUSUM "
          f"{report['peak_fraction_of_threshold_max']} of the threshold at most (median {report['peak_fraction_of_threshold_median']}), "
          f"one-sample lost thrust {report['peak_lost_fraction_max']} at most, "
          f"{report['judged_s']} s judged; {report['wall_s']} s wall")  # fmt: skip
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
    if args.plots:
        plot(report, Path(args.plots) / f"firmware_soak_{args.autopilot}.png")
    ok = report["flights_flown"] == report["flights"] and report["engagements"] == 0
    return 0 if ok else 1


def add_cli(sub) -> None:
    p = sub.add_parser("firmware-soak", help="healthy flights on the real ArduCopter or PX4 with the daemon watching: "
                       "gusty wind, hard manoeuvres; each flight's detector peak, zero engagements")  # fmt: skip
    p.add_argument("--autopilot", choices=("ardupilot", "px4"), required=True)
    p.add_argument("--flights", type=int, default=20, help="healthy flights on the one booted firmware (1..200)")
    p.add_argument("--seed", type=int, default=1, help="the campaign's seed (wind, gusts, manoeuvres)")
    p.add_argument(
        "--plant-airframe",
        help="an airframe TOML the physics flies instead of the autopilot's and the "
        "daemon's (a vehicle that is not its airframe file)",
    )
    p.add_argument("--work-dir", help="the firmware's working directory, with the daemon's logs and tlogs (default: temporary)")
    p.add_argument("--report", help="write every flight and the summary (JSON) here")
    p.add_argument("--plots", help="write the peaks' plot here")
    p.set_defaults(func=cmd_firmware_soak)
