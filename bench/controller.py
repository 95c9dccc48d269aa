"""Controller cost: microseconds per ``update`` call (median and p99).

Each registered controller flies the paper's case A offline under the gyroscopics it is
meant for; every call is timed with ``perf_counter_ns`` on the states the flight produced.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from failsafe.control.controllers import REGISTRY, VehicleState, make_controller
from failsafe.model.resources import data_dir
from sitl.harness.scenario import load_scenario
from sitl.model.physics import Plant, State

ROOT = Path(__file__).resolve().parents[1]
GYRO = {"paper_pid": "paper", "reduced_attitude": "physical"}
TARGET_US = {"paper_pid": 100.0, "reduced_attitude": 50.0}


def time_controller(name: str, repeats: int = 3, airframe: str | None = None, delay_s: float = 0.0) -> np.ndarray:
    sc = load_scenario(data_dir("sitl") / "scenarios" / "case_a.toml").with_overrides(
        controller=name, gyroscopics=GYRO.get(name, "physical")
    )
    if airframe is not None:
        sc = dataclasses.replace(sc, airframe=str(data_dir("failsafe") / "airframes" / airframe))
    af = sc.load_airframe()
    plan = sc.build_plan()
    b = af.birotor(sc.failed_motor)
    w = af.hover_motor_speed_birotor_rad_s
    motors = [0.0] * 4
    motors[b.plus_motor - 1] = motors[b.minus_motor - 1] = w
    samples = []
    for _ in range(repeats):
        ctrl = make_controller(name, af, sc.failed_motor, sc.load_gains(name), sc.control_period_s, delay_s)
        pl = Plant(
            af,
            State.at_rest(pos_ned_m=sc.start.pos_ned_m, omega_frd_rad_s=sc.start.omega_frd_rad_s, motor_speed_rad_s=motors),
            gyroscopics=sc.gyroscopics,
        )
        for k in range(int(plan.duration_s / sc.control_period_s)):
            t = k * sc.control_period_s
            x = pl.x
            st = VehicleState(tuple(x[0:3].tolist()), tuple(x[3:6].tolist()), tuple(x[6:10].tolist()), tuple(x[10:13].tolist()))
            sp = plan.update(t)
            t0 = time.perf_counter_ns()
            out = ctrl.update(t, st, sp)
            samples.append(time.perf_counter_ns() - t0)
            pl.advance(out.motor_speed_cmd_rad_s, 10)
    return np.array(samples) / 1000.0


def main() -> None:
    print("controller benchmark: us per update() over case A, 3 flights each")
    for name in sorted(REGISTRY):
        us = time_controller(name)
        med, p99 = np.median(us), np.percentile(us, 99)
        target = TARGET_US.get(name)
        verdict = "" if target is None else f"  target median <= {target:g} us: {'met' if med <= target else 'NOT met'}"
        print(f"  {name:<18} median {med:7.1f} us   p99 {p99:7.1f} us   n={len(us)}{verdict}")
    # the product's configuration: quad-X with its 30/50 ms motor lag, designed for the 20 ms loop
    us = time_controller("reduced_attitude", airframe="paper_x.toml", delay_s=0.02)
    med, p99 = np.median(us), np.percentile(us, 99)
    print(
        f"  {'reduced_attitude, paper_x lag + 20 ms loop':<18} median {med:7.1f} us   p99 {p99:7.1f} us   n={len(us)}"
        f"  target median <= 50 us: {'met' if med <= 50.0 else 'NOT met'}"
    )


if __name__ == "__main__":
    main()
