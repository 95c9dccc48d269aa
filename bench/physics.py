"""Physics speed: simulated seconds per wall second for one vehicle at a 1 kHz step.

Runs, in the same process and over the same simulated duration:
  * our model-(1) plant stepped one physics step per call (what a 1 kHz loop does),
  * our plant stepped in 10-step batches with the command held (the SITL's and the
    offline runner's zero-order hold at a 10 ms control period),
  * the pure dataclass API ``sitl.model.physics.step``,
  * RotorPy's ``Multirotor`` (the `bench` extra) with the same airframe, stepped with
    motor-speed commands at 1 kHz,
and prints the ratio between ours and RotorPy.  Both use a 20 ms motor time constant,
since RotorPy's motor model needs one.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from failsafe.model.airframe import load_airframe
from failsafe.model.resources import data_dir
from sitl.model.physics import Plant, State, step

ROOT = Path(__file__).resolve().parents[1]
DURATION_S = 5.0
DT_S = 1e-3
TAU_S = 0.02


def commands(af, n):
    """A varying birotor-like command sequence, changed every 10 ms."""
    w = af.hover_motor_speed_birotor_rad_s
    k = np.arange(n)
    a = w * (1 + 0.01 * np.sin(2 * math.pi * 0.7 * k * DT_S))
    b = w * (1 - 0.01 * np.sin(2 * math.pi * 0.7 * k * DT_S))
    return np.stack([a, np.zeros(n), b, np.zeros(n)], axis=1)


def bench_ours_per_step(af, n):
    pl = Plant(af, State.at_rest(pos_ned_m=(0, 0, -100)), dt_s=DT_S)
    cmd = commands(af, n)
    pl.advance(cmd[0], 1)  # load the compiled kernel
    t0 = time.perf_counter()
    for i in range(n):
        pl.advance(cmd[i], 1)
    return n * DT_S / (time.perf_counter() - t0)


def bench_ours_batched(af, n):
    pl = Plant(af, State.at_rest(pos_ned_m=(0, 0, -100)), dt_s=DT_S)
    cmd = commands(af, n)
    pl.advance(cmd[0], 1)
    t0 = time.perf_counter()
    for i in range(0, n, 10):
        pl.advance(cmd[i], 10)
    return n * DT_S / (time.perf_counter() - t0)


def bench_ours_pure_api(af, n):
    s = State.at_rest(pos_ned_m=(0, 0, -100))
    cmd = commands(af, n)
    s = step(s, cmd[0], af, DT_S)
    t0 = time.perf_counter()
    for i in range(n):
        s = step(s, cmd[i], af, DT_S)
    return n * DT_S / (time.perf_counter() - t0)


def bench_rotorpy(af, n):
    from rotorpy.vehicles.multirotor import Multirotor

    params = {
        "mass": af.mass_kg,
        "Ixx": af.inertia_diag_kg_m2[0], "Iyy": af.inertia_diag_kg_m2[1], "Izz": af.inertia_diag_kg_m2[2],
        "Ixy": 0.0, "Iyz": 0.0, "Ixz": 0.0,
        "num_rotors": 4,
        "rotor_pos": {f"r{m.number}": np.array(m.pos_frd_m) for m in af.motors_by_number},
        "rotor_directions": np.array([m.spin_sign for m in af.motors_by_number]),
        "rI": np.zeros(3),
        "c_Dx": 0.0, "c_Dy": 0.0, "c_Dz": 0.0,
        "k_eta": af.thrust_coeff_n_s2, "k_m": af.drag_coeff_n_m_s2,
        "k_d": 0.0, "k_z": 0.0, "k_h": 0.0, "k_flap": 0.0,
        "tau_m": TAU_S, "rotor_speed_min": 0.0, "rotor_speed_max": af.motor_speed_max_rad_s,
        "motor_noise_std": 0.0,
    }  # fmt: skip
    w = af.hover_motor_speed_birotor_rad_s
    state0 = {"x": np.array([0, 0, 100.0]), "v": np.zeros(3), "q": np.array([0, 0, 0, 1.0]), "w": np.zeros(3),
              "wind": np.zeros(3), "rotor_speeds": np.array([w, 0.0, w, 0.0])}  # fmt: skip
    mr = Multirotor(params, initial_state=state0, control_abstraction="cmd_motor_speeds", aero=False)
    cmd = commands(af, n)
    state = dict(state0)
    t0 = time.perf_counter()
    for i in range(n):
        state = mr.step(state, {"cmd_motor_speeds": cmd[i]}, DT_S)
    return n * DT_S / (time.perf_counter() - t0)


def main() -> None:
    af = dataclasses.replace(
        load_airframe(data_dir("failsafe") / "airframes" / "paper.toml"),
        motor_time_constant_up_s=TAU_S,
        motor_time_constant_down_s=TAU_S,
    )
    n = int(DURATION_S / DT_S)
    print(
        f"physics benchmark: one vehicle, {DURATION_S:g} s simulated at a {DT_S * 1e3:g} ms RK4 step, motor lag {TAU_S * 1e3:g} ms"
    )
    ours_step = bench_ours_per_step(af, n)
    ours_batch = bench_ours_batched(af, n)
    ours_api = bench_ours_pure_api(af, n)
    print(f"  ours, one step per call (Plant.advance)   {ours_step:10.1f} x real time")
    print(f"  ours, 10-step zero-order hold             {ours_batch:10.1f} x real time")
    print(f"  ours, pure dataclass API (physics.step)   {ours_api:10.1f} x real time")
    try:
        rp = bench_rotorpy(af, n)
    except ImportError:
        print("  RotorPy not installed: pip install -e '.[bench]' for the comparison")
        return
    print(f"  RotorPy Multirotor.step (solve_ivp)       {rp:10.1f} x real time")
    print(f"  ratio ours (one step per call) / RotorPy  {ours_step / rp:10.1f}")
    print(f"  target >= 100 x real time: {'met' if ours_step >= 100 else 'NOT met'} ({ours_step:.0f} x)")


if __name__ == "__main__":
    main()
