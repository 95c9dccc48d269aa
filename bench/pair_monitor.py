"""The pair monitor's cost on the landing's per-sample path: microseconds of the machine's IMU and sample calls.

The machine (failsafe/core/machine.py) flies our physics through sitl/harness/core_flight.py: motor 2's propeller
lost at a 5 m hover on paper_x, then 3 s of the birotor's capture and descent.  The same flights with the pair
monitor on (the shipped config) and off (``detection.model.second_failure_threshold_s`` 0), alternating, in one
run; the ratio is on against off.
"""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np

from failsafe.control.controllers import load_gains
from failsafe.core.machine import FailsafeMachine
from failsafe.core.settings import load_settings
from failsafe.model.airframe import load_airframe
from failsafe.model.resources import data_file
from sitl.harness.core_flight import fly_machine

REPEATS = 5


def main() -> int:
    on = load_settings(data_file("failsafe", "failsafe.toml"))
    off = dataclasses.replace(on, detection=dataclasses.replace(
        on.detection, model=dataclasses.replace(on.detection.model, second_failure_threshold_s=0.0)))  # fmt: skip
    af = load_airframe(on.path(on.airframe))  # the shipped config's: paper_x
    gains = load_gains(on.control.controller, on.path(on.control.gains))
    times: dict[str, list[int]] = {"on": [], "off": []}
    peak = 0.0
    for _ in range(REPEATS):
        for name, s in (("off", off), ("on", on)):
            f = fly_machine(FailsafeMachine(s, af, gains), 2, seconds=3.0, clock=time.perf_counter_ns)
            times[name] += f.step_ns[5:]  # after the plan is made (its first samples are the engagement's)
            peak = max(peak, f.peak_pair_cusum_s)
    out = {}
    for name, ns in times.items():
        us = np.array(ns) / 1e3
        out[name] = {
            "samples": len(us),
            "median_us": round(float(np.median(us)), 1),
            "p99_us": round(float(np.percentile(us, 99)), 1),
        }
    out["ratio_median_on_over_off"] = round(out["on"]["median_us"] / out["off"]["median_us"], 3)
    out["ratio_p99_on_over_off"] = round(out["on"]["p99_us"] / out["off"]["p99_us"], 3)
    out["added_median_us"] = round(out["on"]["median_us"] - out["off"]["median_us"], 1)
    out["pair_monitor_peak_cusum_s"] = round(peak, 6)
    out["control_period_us"] = 10_000
    print("pair monitor benchmark (the machine's per-sample calls while landing):")
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
