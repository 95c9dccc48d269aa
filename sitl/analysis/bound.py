"""How small can the failure transient's altitude loss be?  A numerical search (issue 8).

``sitl bound`` flies ``hover_transient`` offline (5 m hover, motor 2 of the '+' frame fails,
the vehicle's own autopilot flies three motors for the reaction delay, then the birotor
engages; physical gyroscopics) and searches, with CMA-ES, for the correction to the
birotor's pitch-torque command over the first ``window`` of the transient that loses the
least altitude.  The default controller keeps running underneath, so a correction of zero
is exactly the shipped loop, and after the window the loop alone flies.

The correction moves torque between the two running rotors: ``w+^2 += d wmax^2``,
``w-^2 -= d wmax^2``, then shifted into ``[0, wmax^2]`` (the rotor at the limit stays there,
so the thrust is the most the torque leaves).  The search knows the plant exactly (no
noise, no wind, the true lag), so what it finds is better than any causal controller can
do on the same flight; it is not a proof of optimality (a local search over one family of
command sequences), but when its best still misses a target, no controller of that family
meets it.

The cost is the deepest sink below the plan over ``horizon``, plus 5 m when the vehicle
touches the ground within it, plus 0.05 m per degree of tilt above 10 deg in its last
second (a fall arrested only by tilting away does not count).  The best sequence found is
then flown again to touchdown and reported.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from failsafe.model.resources import data_file
from failsafe.model.rotation import tilt_deg
from sitl.harness.offline import run_offline
from sitl.harness.scenario import ActuationSpec, Scenario, load_scenario

SCENARIO = data_file("sitl", "scenarios", "hover_transient.toml")
TOUCH_PENALTY_M = 5.0  # m added to the cost when the vehicle reaches the ground within the horizon
TILT_PENALTY_M_PER_DEG = 0.05  # m per degree of tilt above LATE_TILT_FREE_DEG in the horizon's last second
LATE_TILT_FREE_DEG = 10.0


class Corrected:
    """The scenario's controller with an additive torque correction per control period from
    engagement (``corrections[i]``, a fraction of ``wmax^2`` moved from one rotor to the other)."""

    def __init__(self, inner, corrections, late_from_s: float):
        self.inner = inner
        self.corrections = tuple(float(c) for c in corrections)
        self.late_from_s = late_from_s
        self.t0_s: float | None = None
        self.late_tilt_deg = 0.0
        b = inner.birotor
        self._ip, self._im = b.plus_motor - 1, b.minus_motor - 1
        self._wmax2 = inner.airframe.motor_speed_max_rad_s**2
        self._dt_s = inner.dt_s

    def update(self, t_s, state, setpoint):
        out = self.inner.update(t_s, state, setpoint)
        if self.t0_s is None:
            self.t0_s = t_s
        if t_s >= self.late_from_s:
            self.late_tilt_deg = max(self.late_tilt_deg, tilt_deg(state.quat_wxyz))
        i = int(round((t_s - self.t0_s) / self._dt_s))
        if i >= len(self.corrections) or self.corrections[i] == 0.0:
            return out
        w = list(out.motor_speed_cmd_rad_s)
        cp = w[self._ip] ** 2 / self._wmax2 + self.corrections[i]
        cm = w[self._im] ** 2 / self._wmax2 - self.corrections[i]
        shift = max(cp, cm) - 1.0 if max(cp, cm) > 1.0 else min(min(cp, cm), 0.0)
        cp, cm = min(max(cp - shift, 0.0), 1.0), min(max(cm - shift, 0.0), 1.0)
        w[self._ip], w[self._im] = (
            self.inner.airframe.motor_speed_max_rad_s * math.sqrt(cp),
            self.inner.airframe.motor_speed_max_rad_s * math.sqrt(cm),
        )
        return dataclasses.replace(out, motor_speed_cmd_rad_s=tuple(w), saturated=True)


def transient_scenario(tau_s: float, reaction_s: float, scenario: Path = SCENARIO) -> Scenario:
    base = load_scenario(scenario)
    ac = ActuationSpec(motor_time_constant_up_s=tau_s)  # spin-down = spin-up, as `sitl envelope`
    return dataclasses.replace(base, actuation=ac, start=dataclasses.replace(base.start, reaction_delay_s=reaction_s))


def fly(sc: Scenario, corrections, horizon_s: float | None):
    """Fly with the corrections; return (cost, report, record, late tilt)."""
    held = {}

    def hook(ctrl):
        late_from_s = (horizon_s - 1.0) if horizon_s is not None else math.inf  # sim time; the failure is at 0
        held["c"] = Corrected(ctrl, corrections, late_from_s)
        return held["c"]

    report, record = run_offline(sc, controller_hook=hook, stop_at_s=horizon_s)
    touched = report["outcome"] in ("landed", "crashed", "diverged")
    tilt = held["c"].late_tilt_deg
    cost = report["max_altitude_loss_m"] + (TOUCH_PENALTY_M if touched else 0.0)
    cost += TILT_PENALTY_M_PER_DEG * max(0.0, tilt - LATE_TILT_FREE_DEG)
    return cost, report, record, tilt


def search(
    tau_s: float,
    reaction_s: float,
    window_s: float = 0.4,
    horizon_s: float = 2.5,
    generations: int = 300,
    seed: int = 1,
    sigma: float = 0.3,
    progress=print,
) -> dict:
    try:
        import cma
    except ImportError as exc:  # an extra, not a daemon dependency
        raise RuntimeError("sitl bound needs the 'cma' package: .venv/bin/pip install -e '.[analysis]'") from exc
    if not 0.0 <= tau_s <= 0.5:
        raise ValueError(f"tau_s = {tau_s}: allowed 0-0.5 s")
    if not 0.0 < reaction_s <= 0.5:
        raise ValueError(f"reaction_s = {reaction_s}: allowed (0, 0.5] s (at 0 there is no transient)")
    if not 0.01 <= window_s <= horizon_s - 1.0:
        raise ValueError(f"window_s = {window_s}: allowed 0.01 s to horizon_s - 1 s = {horizon_s - 1.0:g} s")
    if not 0.0 < sigma <= 1.0:
        raise ValueError(f"sigma = {sigma}: allowed (0, 1] (a fraction of wmax^2)")
    if generations < 1:
        raise ValueError(f"generations = {generations}: allowed >= 1")
    sc = transient_scenario(tau_s, reaction_s)
    n = int(round(window_s / sc.control_period_s))
    wall0 = time.perf_counter()
    base_cost, base_rep, _, base_tilt = fly(sc, np.zeros(n), horizon_s)
    progress(f"shipped loop alone: cost {base_cost:.3f} m (altitude lost {base_rep['max_altitude_loss_m']:.3f} m)")
    best_x, best_cost = np.zeros(n), base_cost
    es = cma.CMAEvolutionStrategy(
        np.zeros(n), sigma, {"bounds": [-1.0, 1.0], "seed": seed, "verbose": -9, "maxiter": generations}
    )
    rollouts = 1
    while not es.stop():
        xs = es.ask()
        costs = [fly(sc, x, horizon_s)[0] for x in xs]
        rollouts += len(xs)
        es.tell(xs, costs)
        i = int(np.argmin(costs))
        if costs[i] < best_cost:
            best_cost, best_x = costs[i], np.array(xs[i])
        if es.countiter % 10 == 0 or es.countiter == generations:
            el = time.perf_counter() - wall0
            eta = el / es.countiter * (generations - es.countiter)
            progress(
                f"  generation {es.countiter}/{generations}: best cost {best_cost:.3f} m ({rollouts} flights, {el:.0f} s, ETA {eta:.0f} s)"
            )
    # the best sequence and the shipped loop, each flown on to touchdown
    _, best_rep, best_rec, _ = fly(sc, best_x, None)
    _, ship_rep, ship_rec, _ = fly(sc, np.zeros(n), None)
    return {
        "tau_s": tau_s,
        "reaction_s": reaction_s,
        "window_s": window_s,
        "horizon_s": horizon_s,
        "generations": int(es.countiter),
        "flights": rollouts,
        "seed": seed,
        "sigma": sigma,
        "wall_time_s": time.perf_counter() - wall0,
        "shipped": {
            "cost_m": base_cost,
            "outcome": ship_rep["outcome"],
            "altitude_lost_m": ship_rep["max_altitude_loss_m"],
            "touchdown_speed_m_s": ship_rep["touchdown_speed_m_s"],
        },
        "best": {
            "cost_m": best_cost,
            "outcome": best_rep["outcome"],
            "altitude_lost_m": best_rep["max_altitude_loss_m"],
            "touchdown_speed_m_s": best_rep["touchdown_speed_m_s"],
        },
        "best_corrections": [round(float(v), 4) for v in best_x],
        "_records": (ship_rec, best_rec),
    }


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    for rec, label in zip(result["_records"], ("shipped loop", "best found")):
        t = np.array(rec.t_s)
        sink = np.array(rec.pos_ned_m)[:, 2] - np.array(rec.ref_pos_ned_m)[:, 2]
        keep = t <= result["horizon_s"] + 0.5
        ax1.plot(t[keep], sink[keep], label=label)
        ax2.plot(t[keep], np.degrees(rec.attitude_error_rad)[keep], label=label)
    ax1.set_ylabel("sink below the plan (m)")
    ax2.set_ylabel("thrust-axis error (deg)")
    ax2.set_xlabel("sim time (s); the motor fails at 0")
    ax1.legend()
    ax1.grid(True)
    ax2.grid(True)
    fig.suptitle(
        f"hover_transient, motor lag {result['tau_s'] * 1e3:.0f} ms, reaction {result['reaction_s'] * 1e3:.0f} ms: "
        f"shipped {result['shipped']['altitude_lost_m']:.2f} m, best found {result['best']['altitude_lost_m']:.2f} m lost"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
