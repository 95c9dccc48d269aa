"""``sitl bound``: the least altitude any rotor commands can lose in a failure transient (issue 19).

A scenario gives the airframe, the start state, the motor lag and the reaction delay.  The
offline runner flies it with the shipped loop (the reaction phase included, flown as the
scenario says: the vehicle's own autopilot, or the three rotors held at their hover command).
From the plant's state at the engagement, :mod:`sitl.analysis.ocp` then solves for the rotor
commands that lose the least altitude and end recoverable; the optimum's commands are flown
again in the project's own physics (:class:`sitl.model.physics.Plant`, 1 ms RK4), and the
report gives all three numbers:

- ``bound_altitude_loss_m``: the optimum's deepest point below the altitude at the failure,
  the reaction phase included;
- ``resimulated_altitude_loss_m``: the same for its commands flown in the physics;
- ``loop_altitude_loss_m``: the shipped loop's, over the same window (the failure to the end of
  the horizon).

Each solve starts from several guesses (the shipped loop's own flight, a level hover, and the
loop's flight with its rotor speeds disturbed); the report lists every start and their spread.
The bound holds for the mean wind; gusts and sensor noise are not in it.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from failsafe.model.resources import data_file, resolve
from sitl.analysis import ocp
from sitl.harness.offline import plant_airframe, run_offline
from sitl.harness.scenario import REACTIONS, ActuationSpec, Scenario, load_scenario
from sitl.model.physics import X_MOTOR, X_POS, X_QUAT, Plant, State

SCENARIO = data_file("sitl", "scenarios", "hover_transient.toml")
DURING_REACTION = REACTIONS
RESIM_DT_S = 0.001  # s, the physics step the optimum is flown again with


def hover_scenario(tau_s: float, reaction_s: float, tau_down_s: float | None = None, scenario: Path = SCENARIO) -> Scenario:
    """The 5 m hover failure (``hover_transient``) with this motor lag and reaction delay."""
    if not 0.0 < tau_s <= 0.5:
        raise ValueError(f"tau_s = {tau_s}: allowed (0, 0.5] s (the bound models the rotor lag)")
    if tau_down_s is not None and not 0.0 < tau_down_s <= 0.5:
        raise ValueError(f"tau_down_s = {tau_down_s}: allowed (0, 0.5] s")
    if not 0.0 <= reaction_s <= 0.5:
        raise ValueError(f"reaction_s = {reaction_s}: allowed 0-0.5 s")
    base = load_scenario(scenario)
    ac = ActuationSpec(motor_time_constant_up_s=tau_s, motor_time_constant_down_s=tau_down_s)
    return dataclasses.replace(base, actuation=ac, start=dataclasses.replace(base.start, reaction_delay_s=reaction_s))


def with_reaction(sc: Scenario, during_reaction: str | None) -> Scenario:
    """``sc`` with who flies the reaction delay replaced (None: as the scenario says)."""
    if during_reaction is None:
        return sc
    if during_reaction not in DURING_REACTION:
        raise ValueError(f"during_reaction = {during_reaction!r}: allowed {', '.join(DURING_REACTION)}")
    return dataclasses.replace(sc, start=dataclasses.replace(sc.start, reaction=during_reaction))


def fly_loop(sc: Scenario) -> tuple[dict, np.ndarray, np.ndarray]:
    """The shipped loop flown offline to touchdown: its report, and the plant's state vector at
    every control period in the air (times from the failure)."""
    ts, xs = [], []

    def observe(t_s, x):
        ts.append(t_s)
        xs.append(x)

    report, _ = run_offline(sc, observe=observe)
    return report, np.array(ts), np.array(xs)


def deepest_below(down0_m: float, downs) -> float:
    """The deepest point of ``downs`` (NED, m) below ``down0_m``; 0 if none is below."""
    return max(0.0, float(np.max(downs)) - down0_m)


def resimulate(pr: ocp.Problem, sol: ocp.Solution, sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """The optimum's commands flown in the project's physics from the engagement: times from the
    engagement and the state after every step."""
    cmds = ocp.commands_for(pr, sol, RESIM_DT_S)
    plant = Plant(
        pr.airframe,
        State.from_vector(np.asarray(pr.x0)),
        gyroscopics=sc.gyroscopics,
        env=sc.wind.environment(None),
        dt_s=RESIM_DT_S,
    )
    xs = np.empty((len(cmds), len(pr.x0)))
    for k, c in enumerate(cmds):
        plant.advance(c, 1)
        xs[k] = plant.x
    return np.arange(1, len(cmds) + 1) * RESIM_DT_S, xs


def guesses(pr: ocp.Problem, loop_t_s, loop_x, starts: int, seed: int, first=None) -> list:
    """The starts: ``first`` if given, the shipped loop's flight, then that flight with its rotor
    speeds disturbed by 10 % of w_max, and from the fourth on a level hover and more disturbed
    flights.  For three rotors the second start keeps the opposite rotor at its speed at the
    engagement (the loop cuts it)."""
    if starts < 1:
        raise ValueError(f"starts = {starts}: allowed >= 1")
    rng = np.random.default_rng(seed)
    loop = ocp.guess_from(pr, loop_t_s, loop_x)
    out = [first] if first is not None else []
    out.append(loop)
    if pr.strategy == "three_rotor":
        x = loop[0].copy()
        x[:, X_MOTOR + pr.opposite_motor - 1] = pr.x0[X_MOTOR + pr.opposite_motor - 1]
        out.append((x, ocp.accelerations(pr, x)))
    while len(out) < starts:
        out.append(ocp.hover_guess(pr) if len(out) == 3 else ocp.perturbed(pr, loop, rng, 0.1))
    return out[:starts]


def bound(
    sc: Scenario,
    strategy: str = "birotor",
    starts: int = 3,
    horizon_s: float = 2.0,
    seed: int = 0,
    max_horizon_s: float | None = None,
    fine_interval_s: float = 0.001,
    fine_window_s: float = 0.5,
    interval_s: float = 0.01,
    progress=print,
) -> dict:
    """Solve the bound for ``sc``; the report dict (``_`` keys hold arrays for the plot).  An optimum
    that is not recoverable within ``horizon_s`` is solved again with the horizon doubled, up to
    ``max_horizon_s`` (default: no retry)."""
    if strategy not in ocp.STRATEGIES:
        raise ValueError(f"strategy = {strategy!r}: allowed {', '.join(ocp.STRATEGIES)}")
    if max_horizon_s is None:
        max_horizon_s = horizon_s
    if not max_horizon_s >= horizon_s:
        raise ValueError(f"max_horizon_s = {max_horizon_s}: allowed >= horizon_s = {horizon_s} s")
    wall0 = time.perf_counter()
    af = plant_airframe(sc.load_airframe(), sc)
    if not (af.motor_time_constant_up_s > 0.0 and af.motor_time_constant_down_s > 0.0):
        raise ValueError(
            f"{sc.name}: motor lag {af.motor_time_constant_up_s} s up, {af.motor_time_constant_down_s} s down: "
            "allowed > 0 s (set [actuation] motor_time_constant_up_s; the bound models the rotor lag)"
        )
    report, lt, lx = fly_loop(sc)
    reaction_s = sc.start.reaction_delay_s
    k0 = int(round(reaction_s / sc.control_period_s))
    if k0 >= len(lt):
        raise ValueError(f"{sc.name}: the vehicle reached the ground before the engagement at {reaction_s} s")
    down0 = float(lx[0, X_POS + 2])
    pre_loss = deepest_below(down0, lx[: k0 + 1, X_POS + 2])
    while True:
        pr = ocp.Problem(
            af,
            sc.failed_motor,
            strategy,
            tuple(float(v) for v in lx[k0]),
            down0,
            horizon_s=horizon_s,
            interval_s=interval_s,
            fine_interval_s=fine_interval_s,
            fine_window_s=min(fine_window_s, horizon_s),
            gyroscopics=sc.gyroscopics,
            wind_ned_m_s=tuple(sc.wind.wind_ned_m_s),
            linear_drag_n_s_m=sc.wind.linear_drag_n_s_m,
        )
        progress(
            f"{sc.name}: motor lag {af.motor_time_constant_up_s * 1e3:g} ms up / {af.motor_time_constant_down_s * 1e3:g} ms down, "
            f"reaction {reaction_s * 1e3:g} ms ({sc.start.reaction}), strategy {strategy}; "
            f"{pr.intervals} intervals over {horizon_s:g} s, {starts} starts ..."
        )
        first = None
        if strategy == "three_rotor":
            # cutting the opposite rotor is one of the three-rotor commands: its optimum is a start, so
            # the three-rotor bound is never above the birotor one
            bi = dataclasses.replace(pr, strategy="birotor")
            progress("  the birotor optimum first, as a start:")
            b = ocp.solve(bi, guesses(bi, lt[k0:] - lt[k0], lx[k0:], 1, seed), progress=progress)[0]
            first = (b.x, ocp.accelerations(pr, b.x))
        sols = ocp.solve(pr, guesses(pr, lt[k0:] - lt[k0], lx[k0:], starts, seed, first), progress=progress)
        best = sols[0]
        # a small thrust margin takes longer than the horizon to stop a sink: then a longer one
        if best.recoverable or horizon_s >= max_horizon_s:
            break
        horizon_s = min(2.0 * horizon_s, max_horizon_s)
        progress(f"  not recoverable yet: again with a {horizon_s:g} s horizon")
    rt, rx = resimulate(pr, best, sc)
    window = lt <= reaction_s + horizon_s + 1e-9
    ok = [s.altitude_loss_m for s in sols if s.success]
    loop_loss = deepest_below(down0, lx[window, X_POS + 2])
    return {
        "scenario": sc.name,
        "strategy": strategy,
        "during_reaction": sc.start.reaction,
        "motor_time_constant_up_s": af.motor_time_constant_up_s,
        "motor_time_constant_down_s": af.motor_time_constant_down_s,
        "reaction_delay_s": reaction_s,
        "horizon_s": horizon_s,
        "intervals": pr.intervals,
        "fine_interval_s": pr.fine_interval_s,
        "interval_s": pr.interval_s,
        "terminal": {
            "tilt_max_deg": pr.terminal_tilt_deg,
            "axis_rate_max_rad_s": pr.terminal_axis_rate_rad_s,
            "down_speed_max_m_s": 0.0,
            "thrust_over_weight_min": 1.0,
        },
        "recoverable": best.recoverable,
        "terminal_slack": list(best.terminal_slack),
        "bound_altitude_loss_m": max(pre_loss, best.altitude_loss_m),
        "resimulated_altitude_loss_m": max(pre_loss, deepest_below(down0, rx[:, X_POS + 2])),
        "loop_altitude_loss_m": loop_loss,
        "reaction_phase_loss_m": pre_loss,
        "loop_outcome": report["outcome"],
        "loop_sink_below_plan_m": report["max_altitude_loss_m"],
        "loop_touchdown_speed_m_s": report["touchdown_speed_m_s"],
        "bound_terminal": best.terminal,
        "resimulated_terminal": ocp.terminal_figures(rx[-1]),
        "starts": [
            {
                "start": s.start,
                "status": s.status,
                "success": s.success,
                "iterations": s.iterations,
                "altitude_loss_m": s.altitude_loss_m,
            }
            for s in sorted(sols, key=lambda z: z.start)
        ],
        "starts_spread_m": (max(ok) - min(ok)) if ok else math.nan,
        "wall_time_s": time.perf_counter() - wall0,
        "_loop": (lt, lx),
        "_bound": (best.t_s + reaction_s, best.x),
        "_resim": (rt + reaction_s, rx),
        "_down0": down0,
    }


def min_altitude(
    airframe: str | None,
    taus_s,
    reactions_s,
    tau_down_s: float | None = None,
    strategy: str = "birotor",
    during_reaction: str | None = None,
    progress=print,
    **solve,
) -> list[dict]:
    """Per lag and reaction delay, the hover height (m above the ground) below which no controller
    saves the vehicle: the bound's altitude loss from a hover plus the landing gear's height."""
    solve.setdefault("max_horizon_s", 8.0)
    rows = []
    for tau in taus_s:
        for reaction in reactions_s:
            sc = with_reaction(hover_scenario(tau, reaction, tau_down_s), during_reaction)
            if airframe is not None:
                sc = dataclasses.replace(sc, airframe=str(resolve(airframe)))
            af = sc.load_airframe()
            gear_m = af.landing_gear_height_m
            r = bound(sc, strategy, progress=lambda *a: None, **solve)
            row = {
                "airframe": af.name,
                "motor_time_constant_up_s": r["motor_time_constant_up_s"],
                "motor_time_constant_down_s": r["motor_time_constant_down_s"],
                "reaction_delay_s": reaction,
                "during_reaction": r["during_reaction"],
                "strategy": strategy,
                "recoverable": r["recoverable"],
                "bound_altitude_loss_m": r["bound_altitude_loss_m"],
                "min_altitude_m": r["bound_altitude_loss_m"] + gear_m if r["recoverable"] else math.nan,
                "loop_altitude_loss_m": r["loop_altitude_loss_m"],
            }
            progress(
                f"  lag {tau * 1e3:g} ms, reaction {reaction * 1e3:g} ms: "
                + (
                    f"no controller saves it below {row['min_altitude_m']:.2f} m (bound {row['bound_altitude_loss_m']:.3f} m lost"
                    f" + gear {gear_m:.2f} m; the shipped loop loses {row['loop_altitude_loss_m']:.3f} m)"
                    if r["recoverable"]
                    else f"not recoverable within {r['horizon_s']:g} s by any command sequence"
                )
            )
            rows.append(row)
    return rows


def public(result: dict) -> dict:
    """The report without its arrays."""
    return {k: v for k, v in result.items() if not k.startswith("_")}


def _tilt_deg(xs: np.ndarray) -> np.ndarray:
    q = xs[:, X_QUAT : X_QUAT + 4]
    r22 = 1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2) / np.sum(q**2, axis=1)
    return np.degrees(np.arccos(np.clip(r22, -1.0, 1.0)))


def plot(result: dict, path: Path) -> None:
    """Sink below the failure altitude, tilt and the optimum's rotor speeds against time."""
    from failsafe.model.extras import require

    matplotlib = require("matplotlib", "plots", "sitl bound --plot")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    down0 = result["_down0"]
    end = result["reaction_delay_s"] + result["horizon_s"]
    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, sharex=True, figsize=(8, 8))
    for key, label, style in (
        ("_loop", "shipped loop", "-"),
        ("_bound", "bound (optimum)", "-"),
        ("_resim", "optimum re-simulated", "--"),
    ):
        t, xs = result[key]
        keep = t <= end + 1e-9
        ax1.plot(t[keep], xs[keep, X_POS + 2] - down0, style, label=label)
        ax2.plot(t[keep], _tilt_deg(xs[keep]), style, label=label)
    t, xs = result["_bound"]
    for i in range(4):
        ax3.plot(t, xs[:, X_MOTOR + i], label=f"motor {i + 1}")
    ax1.invert_yaxis()
    ax1.set_ylabel("below the failure altitude (m)")
    ax2.set_ylabel("tilt (deg)")
    ax3.set_ylabel("optimum rotor speed (rad/s)")
    ax3.set_xlabel("time from the failure (s)")
    for ax in (ax1, ax2, ax3):
        ax.grid(True)
        ax.legend(fontsize=8)
    fig.suptitle(
        f"{result['scenario']}, {result['strategy']}, lag {result['motor_time_constant_up_s'] * 1e3:g}/"
        f"{result['motor_time_constant_down_s'] * 1e3:g} ms, reaction {result['reaction_delay_s'] * 1e3:g} ms "
        f"({result['during_reaction']}): bound {result['bound_altitude_loss_m']:.3f} m, loop {result['loop_altitude_loss_m']:.3f} m"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
