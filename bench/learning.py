"""What learning the hover thrust costs the daemon per IMU sample (failsafe/core/learning.py), against the model
detector's own per-sample judgement it rides on (the baseline, measured in the same run).

Both are fed the same recorded 100 Hz hover (sitl/analysis/detector_study.py's harness: noisy IMU, wind, gusts);
the figures are medians of repeated passes over it.

    .venv/bin/python bench/learning.py [--seconds 20] [--passes 7]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

from failsafe.core.learning import HoverThrustEstimator
from failsafe.core.model_detector import ModelDetector
from sitl.analysis import montecarlo as mc
from sitl.analysis.detector_study import Flight, Harness


def record(seconds: float):
    settings, sitl_cfg, frames = mc._configs()
    gains = dataclasses.replace(sitl_cfg.autopilot, max_vel_xy_m_s=12.0)
    af = frames["x"]
    h = Harness(af, gains, settings.detection.model, Flight(wind_ned_m_s=(3.0, 0.0, 0.0), gust_sd_m_s=1.0, mass_scale=1.12), 3)
    imu, outputs = [], []
    on_imu, on_outputs = h.detector.on_imu, h.detector.on_outputs
    h.detector.on_imu = lambda t, g, f: (imu.append((t, g, f)), on_imu(t, g, f))[1]
    h.detector.on_outputs = lambda t, fr: (outputs.append((t, fr)), on_outputs(t, fr))[1]
    for _ in range(int(seconds / h.dt)):
        h.step((0.0, 0.0, -20.0), (0.0, 0.0, 0.0))
    return settings, af, imu, outputs


def one_pass(settings, af, imu, outputs, learn: bool) -> float:
    md = ModelDetector(dataclasses.replace(settings.detection.model, command_delay_s=0.0), af)
    est = HoverThrustEstimator(settings.learning, af)
    events = sorted([(t, 0, f) for t, f in outputs] + [(t, 1, (g, f)) for t, g, f in imu], key=lambda e: (e[0], e[1]))
    t0 = time.perf_counter()
    for t, kind, v in events:
        if kind == 0:
            md.on_outputs(t, v)
            continue
        md.on_imu(t, v[0], v[1])
        if learn:
            st = md.state
            if st.judged and st.time_s == t:
                est.update(st.dt_s, st.thrust_n, st.specific_force_z_m_s2)
    return (time.perf_counter() - t0) / len(imu), est.estimate().scale


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--passes", type=int, default=7)
    a = ap.parse_args()
    settings, af, imu, outputs = record(a.seconds)
    base, learn, scale = [], [], 0.0
    for _ in range(a.passes):  # interleaved, so both see the same machine
        base.append(one_pass(settings, af, imu, outputs, False)[0])
        dt, scale = one_pass(settings, af, imu, outputs, True)
        learn.append(dt)
    b, w = statistics.median(base), statistics.median(learn)
    print(json.dumps({
        "imu_samples": len(imu),
        "detector_us_per_sample": round(b * 1e6, 2),
        "detector_and_learning_us_per_sample": round(w * 1e6, 2),
        "learning_us_per_sample": round((w - b) * 1e6, 2),
        "ratio_against_the_detector": round(w / b, 3),
        "learned_hover_thrust_scale": round(scale, 4),
        "true_hover_thrust_scale": 1.12,
    }, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
