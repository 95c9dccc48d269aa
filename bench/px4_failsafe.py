"""Motor-failure landings on the real PX4 v1.16.1 SITL (issue 13): PX4 + agent + our physics + the real
daemon (`failsafe run --autopilot px4-dds`), MAVSDK take-off to 5 m, a motor stopped in the physics.
Prints one JSON line per flight, then the spread of every figure and N landed of M.

    .venv/bin/python bench/px4_failsafe.py --motors 1,2,3,4 --repeat 1        # every motor once
    .venv/bin/python bench/px4_failsafe.py --motors 2 --repeat 5              # the same scenario 5 times
    .venv/bin/python bench/px4_failsafe.py --motors 4 --param EKF2_DELAY_MAX=200 --engaged-attitude autopilot

Every outcome is the physics' own (touchdown speed, tilt, distance from the site, tilt at rest).  The
column "EKF2 z err" is the largest angle between PX4's body z axis (the ATTITUDE_QUATERNION the daemon
received) and the truth's, from the failure to the touchdown.  About 80 s of wall time a flight;
PX4 boots once for all of them (a crash can leave EKF2 unable to pass its preflight checks: the run stops).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sitl.harness.processes import free_udp_ports  # noqa: E402
from sitl.harness.px4 import (  # noqa: E402
    DDS_DAEMON_CONFIG,
    Px4Error,
    Px4Sitl,
    add_companion_link,
    find_px4_dir,
    fly_dds_failure,
    mavsdk_takeoff,
)


def truth_rows(px4, since_s: float) -> list:
    rows = []
    while True:
        part = px4.sim_request({"cmd": "truth_log", "since_sim_s": since_s, "quat": True})["rows"]
        rows += part
        if len(part) < 500:
            return rows
        since_s = part[-1][0] + 1e-4


def ekf2_z_axis_error_deg(tlog: Path, truth: list, t0_s: float, t1_s: float) -> float | None:
    """Largest angle (deg) between PX4's body z (ATTITUDE_QUATERNION in the daemon's tlog) and the truth's."""
    import numpy as np
    from scipy.spatial.transform import Rotation, Slerp

    from failsafe.daemon.tlog import read_tlog

    tt = np.array([r[0] for r in truth])
    if len(tt) < 2:
        return None
    slerp = Slerp(tt, Rotation.from_quat([[q[1], q[2], q[3], q[0]] for q in (r[3] for r in truth)]))
    ts, qs = [], []
    for _, m in read_tlog(tlog):
        if m.get_type() == "ATTITUDE_QUATERNION":
            t = m.time_boot_ms * 1e-3
            if max(t0_s, tt[0]) <= t <= min(t1_s, tt[-1]):
                ts.append(t)
                qs.append([m.q2, m.q3, m.q4, m.q1])
    if not ts:
        return None
    z_true = slerp(np.array(ts)).apply([0.0, 0.0, 1.0])
    z_px4 = Rotation.from_quat(qs).apply([0.0, 0.0, 1.0])
    return float(np.degrees(np.arccos(np.clip(np.sum(z_true * z_px4, axis=1), -1.0, 1.0))).max())


def daemon_send_rate_hz(log: Path, r: dict) -> float | None:
    """ActuatorMotors the daemon published per second of its flight (its 'stopped' counters over the span from
    the first override to the end of the touchdown ramp, sim time from its own events)."""
    stopped = first = done = None
    for line in log.read_text().splitlines():
        try:
            e = json.loads(line)
        except ValueError:
            continue
        if e.get("event") == "stopped":
            stopped = e
        elif e.get("event") == "engaging" and first is None:
            first = e.get("sim_time_s")
        elif e.get("event") == "done":
            done = e.get("sim_time_s")
    if stopped is None or first is None or done is None or done <= first:
        return None
    return stopped["counters"].get("actuator_motors_sent", 0) / (done - first)


def config_with(engaged_attitude: str | None) -> tuple[Path, Path | None]:
    """The daemon's PX4-DDS config, or a copy beside it (its relative paths hold) with px4_dds.engaged_attitude set."""
    if engaged_attitude is None:
        return DDS_DAEMON_CONFIG, None
    text = DDS_DAEMON_CONFIG.read_text()
    lines = [
        f'engaged_attitude = "{engaged_attitude}"' if ln.startswith("engaged_attitude = ") else ln for ln in text.splitlines()
    ]
    fd, name = tempfile.mkstemp(prefix=".bench-", suffix=".toml", dir=DDS_DAEMON_CONFIG.parent)
    with os.fdopen(fd, "w") as f:
        f.write("\n".join(lines) + "\n")
    return Path(name), Path(name)


def spread(vals) -> str:
    v = [x for x in vals if x is not None]
    if not v:
        return "-"
    return f"{min(v):.2f}-{max(v):.2f} (median {statistics.median(v):.2f})"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motors", default="1,2,3,4", help="motors to fail, comma-separated (1-4)")
    ap.add_argument("--repeat", type=int, default=1, help="flights per motor")
    ap.add_argument("--engaged-attitude", choices=("gyro", "autopilot"), help="override px4_dds.engaged_attitude")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="a PX4 parameter (repeatable)")
    ap.add_argument("--work-dir", help="keep PX4's logs and the daemon's tlogs here")
    args = ap.parse_args()
    try:
        motors = [int(m) for m in args.motors.split(",")]
    except ValueError:
        ap.error(f"--motors = {args.motors!r} (allowed: comma-separated motors 1-4)")
    if not all(1 <= m <= 4 for m in motors) or not 1 <= args.repeat <= 100:
        ap.error(f"--motors = {args.motors!r}, --repeat = {args.repeat} (allowed: motors 1-4, repeat 1-100)")
    params = {}
    for p in args.param:
        name, _, value = p.partition("=")
        try:
            params[name] = float(value)
        except ValueError:
            ap.error(f"--param {p!r} (allowed: NAME=NUMBER)")
    px4_dir = find_px4_dir()
    if px4_dir is None:
        print("error: PX4 SITL not found: set PX4_SITL_DIR or place it at ../shared/px4 (see its BUILD.md)", file=sys.stderr)
        return 2
    config, temp = config_with(args.engaged_attitude)
    loop = asyncio.new_event_loop()
    threading.Thread(target=loop.run_forever, daemon=True).start()
    rows: list[dict] = []
    try:
        with Px4Sitl(px4_dir, agent=True, params=params, work_dir=Path(args.work_dir) if args.work_dir else None) as px4:
            from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
            from mavsdk.asyncio.plugins.action import ActionAsync
            from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

            async def connect():
                drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
                await drone.add_any_connection(px4.mavlink_url)
                return drone, await drone.first_autopilot(timeout_s=30.0)

            _drone, system = asyncio.run_coroutine_threadsafe(connect(), loop).result(60)
            tel, act = TelemetryAsync(system), ActionAsync(system)

            (port,) = free_udp_ports(1)
            add_companion_link(px4, port)
            px4.sim_request({"cmd": "pace", "realtime": True})
            print(f"PX4 v1.16.1 instance {px4.instance}, params {params or 'PX4_PARAMS'}, config {config.name}, "
                  f"engaged_attitude {args.engaged_attitude or 'config'}; logs in {px4.work_dir}", flush=True)  # fmt: skip
            n = 0
            for _ in range(args.repeat):
                for motor in motors:
                    n += 1
                    t_wall = time.monotonic()
                    name = f"bench-{n}-motor{motor}"
                    try:
                        r = fly_dds_failure(px4, lambda _n, alt: asyncio.run_coroutine_threadsafe(mavsdk_takeoff(tel, act, alt), loop).result(120),
                                            port, motor, log=lambda *_: None, name=name, config=config)  # fmt: skip
                    except (Px4Error, TimeoutError) as exc:
                        print(json.dumps({"flight": n, "motor": motor, "error": repr(exc)}), flush=True)
                        rows.append({"motor": motor, "ok": False, "error": repr(exc)})
                        break
                    truth = truth_rows(px4, r["failure_sim_s"] - 0.5)
                    r["ekf2_z_axis_error_max_deg"] = ekf2_z_axis_error_deg(
                        px4.work_dir / f"failsafe-{name}.tlog", truth, r["failure_sim_s"], r["failure_sim_s"] + r["descent_s"]
                    )
                    r["wall_s"] = round(time.monotonic() - t_wall, 1)
                    r["actuator_motors_sent_hz"] = daemon_send_rate_hz(px4.work_dir / f"failsafe-{name}.log", r)
                    rows.append(r)
                    keep = ("motor", "ok", "detection_latency_sim_ms", "applied_after_detection_sim_ms", "touchdown_speed_m_s",
                            "touchdown_tilt_deg", "touchdown_distance_m", "rest_tilt_deg", "descent_s", "ekf2_z_axis_error_max_deg",
                            "actuator_motors_sent_hz", "px4_outputs_hz", "px4_output_changes_hz", "wall_s")  # fmt: skip
                    print(
                        json.dumps({"flight": n, **{k: (round(r[k], 3) if isinstance(r[k], float) else r[k]) for k in keep}}),
                        flush=True,
                    )
                else:
                    continue
                break
    finally:
        if temp is not None:
            temp.unlink(missing_ok=True)
    flown = [r for r in rows if "error" not in r]
    landed = sum(1 for r in rows if r.get("ok"))
    print(f"\nlanded {landed} of {len(rows)} (motors {args.motors}, {args.repeat} each)")
    for label, key in (("detection after the failure, ms sim", "detection_latency_sim_ms"),
                       ("first applied ActuatorMotors after detection, ms sim", "applied_after_detection_sim_ms"),
                       ("touchdown speed, m/s", "touchdown_speed_m_s"), ("touchdown tilt, deg", "touchdown_tilt_deg"),
                       ("distance from the site, m", "touchdown_distance_m"), ("tilt at rest, deg", "rest_tilt_deg"),
                       ("failure to touchdown, s", "descent_s"), ("EKF2 body-z error, max deg", "ekf2_z_axis_error_max_deg"),
                       ("ActuatorMotors sent by the daemon, per s", "actuator_motors_sent_hz"),
                       ("PX4 outputs with the daemon's command, per s", "px4_outputs_hz"),
                       ("of which changed, per s", "px4_output_changes_hz")):  # fmt: skip
        print(f"  {label}: {spread(r.get(key) for r in flown)}")
    return 0 if rows and landed == len(rows) and not any(math.isnan(r.get("touchdown_speed_m_s", 0.0)) for r in flown) else 1


if __name__ == "__main__":
    sys.exit(main())
