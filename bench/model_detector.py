"""Acceptance figures of the model-based detector (issue 10), offline.

100 failure cases at 100 Hz and again at 250 Hz IMU (float32, noisy: sitl/analysis/detector_study.py):
a third in hover, a third in forward flight at 2-10 m/s, a third hovering in 5 m/s wind
with 1.5 m/s gusts; a random motor of a random frame ('+' paper.toml or X paper_x.toml),
motor off (coasting down) or propeller lost, and a plant that differs from the detector's
model (mass +-10 %, inertia +-20 %, motor time constant 20-60 ms).  Then 600 s of
aggressive healthy flight (full-speed legs, 5 m/s wind, gusts) at each rate, counting
false alarms.  Prints a JSON summary.

    .venv/bin/python bench/model_detector.py [--cases 100] [--healthy-s 600] [--out FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from failsafe.core.settings import load_settings
from failsafe.model.airframe import load_airframe
from failsafe.model.resources import data_dir
from sitl.analysis.detector_study import Flight, failure_case, healthy_flight
from sitl.model.config import load_sitl_config

ROOT = Path(__file__).resolve().parent.parent


def cases(n: int, seed: int):
    rng = np.random.default_rng(seed)
    for i in range(n):
        kind = ("hover", "forward", "gusty_hover")[i % 3]
        speed = rng.uniform(2.0, 10.0) if kind == "forward" else 0.0
        heading = rng.uniform(0.0, 2 * math.pi)
        wind = (5.0, 0.0, 0.0) if kind == "gusty_hover" else (rng.uniform(0, 3), 0.0, 0.0)
        tau_up = rng.uniform(0.02, 0.06)
        yield {
            "case": kind,
            "frame": str(rng.choice(["paper", "paper_x"])),
            "motor": int(rng.integers(1, 5)),
            "failure": str(rng.choice(["motor_off", "propeller_loss"])),
            "vel_ned_m_s": (speed * math.cos(heading), speed * math.sin(heading), 0.0),
            "flight": dict(
                wind_ned_m_s=wind,
                gust_sd_m_s=1.5 if kind == "gusty_hover" else 0.0,
                mass_scale=rng.uniform(0.9, 1.1),
                inertia_scale=rng.uniform(0.8, 1.2),
                motor_time_constant_up_s=tau_up,
                motor_time_constant_down_s=tau_up * 5.0 / 3.0,  # paper_x's 30/50 ratio
            ),
            "seed": int(rng.integers(0, 2**31)),
        }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=100)
    ap.add_argument("--healthy-s", type=float, default=600.0)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    settings = load_settings(data_dir("failsafe") / "failsafe.toml").detection.model
    gains = load_sitl_config(data_dir("sitl") / "sitl.toml").autopilot
    fast = dataclasses.replace(gains, max_vel_xy_m_s=12.0)  # forward flight up to 10 m/s
    frames = {n: load_airframe(data_dir("failsafe") / "airframes" / f"{n}.toml") for n in ("paper", "paper_x")}
    summary = {}
    for hz in (100.0, 250.0):
        t0 = time.perf_counter()
        rows = []
        for c in cases(a.cases, 10):
            r = failure_case(
                frames[c["frame"]],
                fast,
                settings,
                Flight(imu_hz=hz, **c["flight"]),
                c["seed"],
                c["motor"],
                c["failure"],
                vel_ned_m_s=c["vel_ned_m_s"],
            )
            rows.append(
                {
                    **{k: c[k] for k in ("case", "frame", "motor", "failure")},
                    **{k: r.get(k) for k in ("detected", "right", "latency_s", "false_alarms")},
                }
            )
        lat = np.array([r["latency_s"] for r in rows], float) * 1000.0
        by = {}
        for key in ("case", "failure"):
            for v in sorted({r[key] for r in rows}):
                sel = np.array([r[key] == v for r in rows])
                by[f"{key}={v}"] = {
                    "n": int(sel.sum()),
                    "median_ms": float(np.nanmedian(lat[sel])),
                    "max_ms": float(np.nanmax(lat[sel])),
                }
        summary[f"{int(hz)}Hz"] = {
            "cases": len(rows),
            "detected": sum(r["detected"] for r in rows),
            "right_motor": sum(bool(r.get("right")) for r in rows),
            "false_alarms_before_failure": sum(r["false_alarms"] for r in rows),
            "latency_median_ms": float(np.nanmedian(lat)),
            "latency_p90_ms": float(np.nanpercentile(lat, 90)),
            "latency_max_ms": float(np.nanmax(lat)),
            "by": by,
            "wall_s": round(time.perf_counter() - t0, 1),
        }
        if a.healthy_s > 0:
            t0 = time.perf_counter()
            fl = Flight(
                imu_hz=hz,
                wind_ned_m_s=(5.0, 0.0, 0.0),
                gust_sd_m_s=1.5,
                mass_scale=1.1,
                inertia_scale=1.2,
                motor_time_constant_up_s=0.04,
                motor_time_constant_down_s=0.065,
            )
            h = healthy_flight(frames["paper_x"], gains, settings, fl, 7, duration_s=a.healthy_s)
            h["wall_s"] = round(time.perf_counter() - t0, 1)
            summary[f"{int(hz)}Hz"]["healthy"] = h
        print(json.dumps({f"{int(hz)}Hz": summary[f"{int(hz)}Hz"]}, indent=1), flush=True)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
