"""``sitl`` command line: the vehicle process (``sitl run``) and scenario runs."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
from contextlib import contextmanager
from pathlib import Path

from failsafe.model.extras import MissingExtra
from failsafe.model.resources import data_file, resolve
from failsafe.model.specs import ConfigError

# The controllers and the physics (numpy, numba) are imported inside main(), so that
# Ctrl-C during the imports ends with one line too.
SEED_MAX = 2**32 - 1


def seed_arg(text: str) -> int:
    """argparse type of ``--seed``: an integer 0..2^32-1 (numpy's seed range), or a usage error naming the flag."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer (allowed: 0..{SEED_MAX})") from None
    if not 0 <= v <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"{v} is out of range (allowed: 0..{SEED_MAX})")
    return v


DEFAULT_SITL_CONFIG = data_file("sitl", "sitl.toml")

SUMMARY_KEYS = [
    ("outcome", "", "{}"),
    ("max_position_error_m", "m", "{:.4f}"),
    ("rms_position_error_m", "m", "{:.4f}"),
    ("max_abs_attitude_error_after_1s_deg", "deg", "{:.3f}"),
    ("max_abs_uncontrolled_angle_deg", "deg", "{:.3f}"),
    ("steady_yaw_rate_rad_s", "rad/s", "{:.3f}"),
    ("yaw_rate_settling_s", "s", "{:.2f}"),
    ("motor_speed_rpm_min", "rpm", "{:.0f}"),
    ("motor_speed_rpm_max", "rpm", "{:.0f}"),
    ("saturated_steps", "", "{}"),
    ("touchdown_speed_m_s", "m/s", "{:.3f}"),
    ("touchdown_position_error_m", "m", "{:.4f}"),
    ("max_altitude_loss_m", "m", "{:.3f}"),
    ("sim_time_s", "s", "{:.2f}"),
    ("wall_time_s", "s", "{:.2f}"),
]


def format_summary(report: dict) -> str:
    head = f"{report['scenario']}  controller={report['controller']}  gyroscopics={report['gyroscopics']}  mode={report['mode']}"
    lines = [head, "-" * len(head)]
    for key, unit, fmt in SUMMARY_KEYS:
        if key not in report:
            continue
        v = report[key]
        if v is None and key == "yaw_rate_settling_s" and report.get("yaw_rate_settled") is False:
            text = "never"  # it leaves the +-2 % band within the last 5 s of the plan
        elif v is None or (isinstance(v, float) and math.isnan(v)):
            text = "n/a"
        else:
            text = fmt.format(v)
        lines.append(f"  {key:<40} {text:>12} {unit if text not in ('n/a', 'never') else ''}".rstrip())
    for key in ("detection_latency_ms", "engage_latency_ms", "override_in_effect_ms"):
        if key in report:
            lines.append(f"  {key:<40} {report[key]:>12.3f} ms")
    return "\n".join(lines)


def _json_safe(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def write_report(report: dict, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_json_safe(report), indent=2) + "\n")


def cmd_scenario(args) -> int:
    from failsafe.tools.plots import flight_title, plot_fig3
    from sitl.harness.offline import run_offline
    from sitl.harness.scenario import load_scenario

    sc = load_scenario(args.file).with_overrides(controller=args.controller, gyroscopics=args.gyroscopics, seed=args.seed)
    if args.offline:
        report, record = run_offline(sc)
    else:
        from sitl.harness.loopback import LoopbackError, run_loopback

        work = Path(args.work_dir) if args.work_dir else Path("out") / "loopback" / f"{sc.name}-{sc.controller}-{sc.gyroscopics}"
        try:
            report, record = run_loopback(sc, work, lockstep=not args.realtime, failsafe=args.failsafe)
        except LoopbackError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    print(format_summary(report))
    if args.report:
        write_report(report, args.report)
        print(f"report: {args.report}")
    if args.plots:
        title = flight_title(sc.name, report["mode"], sc.controller, sc.load_airframe().name, sc.gyroscopics, report["outcome"])
        for p in plot_fig3(record, args.plots, title=title):
            print(f"plot: {p}")
    return 0 if report["outcome"] == "landed" else 1


def _ms_list(name: str, text: str | None) -> list[float]:
    field = name.lstrip("-").replace("-", "_")
    if text is None:
        raise ConfigError(name, field, None, "a comma-separated list of ms, e.g. 30,50", "is missing (with --bound)")
    try:
        return [float(v) * 1e-3 for v in text.split(",")]
    except ValueError:
        raise ConfigError(name, field, text, "a comma-separated list of ms, e.g. 30,50", "is not a list of numbers") from None


def cmd_min_altitude_bound(args) -> int:
    """The height below which no controller saves the vehicle, from the bound, per lag and reaction."""
    from sitl.analysis.bound import min_altitude

    taus, reactions = _ms_list("--tau-ms", args.tau_ms), _ms_list("--reaction-ms", args.reaction_ms)
    down = None if args.tau_down_ms is None else args.tau_down_ms * 1e-3
    fine_interval_s = _fine_interval_s(args)
    print(
        f"the least hover height any controller survives from, per motor lag and reaction delay ({args.strategy}, from the bound):"
    )
    if not 1 <= args.starts <= 20:
        raise ConfigError("--starts", "starts", args.starts, "1..20", "is out of range")
    rows = min_altitude(
        args.airframe,
        taus,
        reactions,
        down,
        args.strategy,
        args.during_reaction,
        starts=args.starts,
        fine_interval_s=fine_interval_s,
    )
    if args.report:
        write_report({"min_altitude": rows}, args.report)
        print(f"wrote {args.report}")
    return 0


def cmd_min_altitude(args) -> int:
    """Bisection over the hover altitude of a ground-start loopback scenario."""
    import dataclasses

    if args.bound:
        if args.file is not None:
            raise ConfigError("--bound", "file", args.file, "no scenario file with --bound (it flies the 5 m hover)", "is given")
        return cmd_min_altitude_bound(args)
    if args.file is None:
        raise ConfigError("sitl min-altitude", "file", None, "a ground-start loopback scenario, or --bound", "is missing")

    from sitl.harness.loopback import LoopbackError, run_loopback
    from sitl.harness.scenario import load_scenario

    sc = load_scenario(args.file).with_overrides(controller=args.controller, gyroscopics=args.gyroscopics, seed=args.seed)
    if sc.loopback is None or sc.loopback.start != "ground":
        print(f'error: {args.file} needs a [loopback] section with start = "ground"', file=sys.stderr)
        return 2
    if not (0.5 < args.low < args.high <= 100.0):
        print(f"error: --low {args.low} / --high {args.high} out of range (allowed: 0.5 < low < high <= 100 m)", file=sys.stderr)
        return 2
    work = Path(args.work_dir or Path("out") / "min_altitude" / sc.name)

    def survives(alt: float) -> bool:
        # hover there: the start state and the takeoff agree, and the injection waits for the longer climb
        lb = sc.loopback
        pos = (sc.start.pos_ned_m[0], sc.start.pos_ned_m[1], sc.touchdown.ground_down_m - alt)
        inject_at_s = max(lb.inject_at_s, lb.inject_at_s * alt / lb.takeoff_altitude_m)
        s = dataclasses.replace(
            sc,
            start=dataclasses.replace(sc.start, pos_ned_m=pos),
            loopback=dataclasses.replace(lb, takeoff_altitude_m=alt, inject_at_s=inject_at_s),
        )
        try:
            r, _ = run_loopback(s, work / f"{alt:.3f}", progress=lambda *a: None)
        except LoopbackError as exc:
            print(f"  {alt:6.3f} m: error {exc}")
            return False
        ok = r["outcome"] == "landed"
        print(
            f"  {alt:6.3f} m: {r['outcome']:<8} altitude lost {r['max_altitude_loss_m']:.3f} m, touchdown {r['touchdown_speed_m_s']:.2f} m/s"
        )
        return ok

    print(f"{sc.name}: minimum hover altitude that survives motor {sc.failed_motor} failing ({sc.controller}, {sc.gyroscopics})")
    lo, hi = args.low, args.high
    if not survives(hi):
        print(f"result: not survived even from {hi:g} m")
        return 1
    if survives(lo):
        print(f"result: survived from the lowest altitude tried, {lo:g} m")
        return 0
    while hi - lo > args.tolerance:
        mid = 0.5 * (lo + hi)
        if survives(mid):
            hi = mid
        else:
            lo = mid
    print(f"result: minimum survivable hover altitude {hi:.2f} m (fails at {lo:.2f} m)")
    return 0


def cmd_table(args) -> int:
    from sitl.analysis.table import build_table, replace_block

    paths = sorted(resolve(args.scenarios).glob("*.toml"))
    if not paths:
        print(f"error: no scenario files in {args.scenarios}", file=sys.stderr)
        return 2
    print(f"running {len(paths)} scenarios x controllers x gyroscopics {'offline and loopback' if args.loopback else 'offline'}")
    table = build_table(paths, loopback=args.loopback, progress=lambda line: print(line, flush=True))
    print(table)
    if args.readme:
        readme = Path(args.readme)
        readme.write_text(replace_block(readme.read_text(), table))
        print(f"updated {readme}")
    return 0


def cmd_envelope(args) -> int:
    from sitl.analysis.envelope import build_envelope, write_readme

    print("scanning the failure-transient envelope offline (motor lag x reaction delay x loop delay) ...")
    block = build_envelope(resolution_s=args.resolution_ms * 1e-3)
    print(block)
    if args.readme:
        write_readme(Path(args.readme), block)
        print(f"updated {args.readme}")
    return 0


def _bound_scenario(args):
    """The scenario of ``sitl bound`` / ``sitl min-altitude --bound``: a file, or the 5 m hover shortcut."""
    from sitl.analysis.bound import hover_scenario, with_reaction
    from sitl.harness.scenario import load_scenario

    shortcut = args.tau_ms is not None or args.reaction_ms is not None or args.tau_down_ms is not None
    if args.scenario is not None and shortcut:
        raise ConfigError("--tau-ms", "tau_ms", args.tau_ms, "either SCENARIO or the shortcuts", "is given with a SCENARIO file")
    if args.scenario is None:
        if args.tau_ms is None or args.reaction_ms is None:
            raise ConfigError(
                "sitl bound",
                "tau_ms/reaction_ms",
                None,
                "a SCENARIO file, or --tau-ms and --reaction-ms (the 5 m hover)",
                "are missing",
            )
        sc = hover_scenario(
            args.tau_ms * 1e-3, args.reaction_ms * 1e-3, None if args.tau_down_ms is None else args.tau_down_ms * 1e-3
        )
    else:
        sc = load_scenario(args.scenario)
    return with_reaction(sc, args.during_reaction)


def _bound_summary(r: dict) -> str:
    t = r["bound_terminal"]
    state = (
        f"recoverable at {r['horizon_s']:g} s: tilt {t['tilt_deg']:.1f} deg, sinking {t['down_speed_m_s']:+.2f} m/s"
        if r["recoverable"]
        else f"NOT recoverable within {r['horizon_s']:g} s (a terminal condition misses by {max(r['terminal_slack']):.3g})"
    )
    return "\n".join(
        [
            f"bound:        {r['bound_altitude_loss_m']:.3f} m of altitude lost ({state})",
            f"re-simulated: {r['resimulated_altitude_loss_m']:.3f} m in the project's physics (1 ms RK4)",
            f"shipped loop: {r['loop_altitude_loss_m']:.3f} m over the same window, {r['loop_outcome']}",
            f"starts: {len(r['starts'])}, spread {r['starts_spread_m']:.3f} m; {r['wall_time_s']:.0f} s",
        ]
    )


def cmd_bound(args) -> int:
    from sitl.analysis.bound import bound, plot, public

    if not 1 <= args.starts <= 20:
        raise ConfigError("--starts", "starts", args.starts, "1..20", "is out of range")
    if not 0.5 <= args.horizon_s <= 5.0:
        raise ConfigError("--horizon-s", "horizon_s", args.horizon_s, "0.5..5 s", "is out of range")
    sc = _bound_scenario(args)
    if not args.horizon_s <= args.max_horizon_s <= 10.0:
        raise ConfigError(
            "--max-horizon-s",
            "max_horizon_s",
            args.max_horizon_s,
            f"{args.horizon_s:g}..10 s (at least --horizon-s)",
            "is out of range",
        )
    r = bound(
        sc,
        args.strategy,
        starts=args.starts,
        horizon_s=args.horizon_s,
        seed=args.seed,
        max_horizon_s=args.max_horizon_s,
        fine_interval_s=_fine_interval_s(args),
    )
    print(_bound_summary(r))
    write_report(public(r), args.report)
    print(f"wrote {args.report}")
    if args.plot:
        plot(r, Path(args.plot))
        print(f"wrote {args.plot}")
    return 0


def cmd_soak(args) -> int:
    from sitl.analysis.soak import load_campaign, main_soak, soak_flight

    campaign = args.campaign  # a missing or malformed file is named by load_campaign
    if args.jobs is not None and not 1 <= args.jobs <= 1024:
        raise ConfigError("--jobs", "jobs", args.jobs, "1..1024", "is out of range")
    c = load_campaign(campaign) if campaign else load_campaign()
    if args.replay is not None:
        if args.replay < 0:
            raise ConfigError("--replay", "replay", args.replay, ">= 0 (a flight index of the report)", "is out of range")
        r = soak_flight(args.seed, args.replay, campaign)
        print(json.dumps(r["flight"]))
        for k, (peak, first) in enumerate(zip(r["peak_best_cusum_s"], r["first_report"])):
            print(f"replay {k}: peak CUSUM {peak:.6f} s" + (f", reported motor {first[1]} at {first[0]} s" if first else ""))
        return 0
    if not (math.isfinite(args.hours) and 0.0 < args.hours <= 100_000.0):
        raise ConfigError("--hours", "hours", args.hours, "> 0 and <= 100000 h", "is out of range")
    if args.report is None:
        raise ConfigError("--report", "report", None, "a JSON path (required unless --replay)", "is missing")
    r = main_soak(
        args.hours, args.seed, args.jobs, args.dask, Path(args.report), Path(args.plots) if args.plots else None, campaign
    )
    f, h = r["failures"], r["half_threshold"]
    print(f"soak: {r['flight_hours']:.1f} flight hours ({r['distinct_flights']} drawn flights x {c.replays} replays of "
          f"{c.flight_s:g} s), false engagements {r['false_engagements']} (upper 95 %: {r['false_rate_upper95_per_hour']:.4f} per hour), "
          f"at half the threshold {h['false_engagements']} ({h['false_rate_upper95_per_hour']:.4f} per hour); near misses "
          f"{r['near_miss_count']}; peak CUSUM {r['peak_cusum_over_threshold_max']:.2f} of the threshold")  # fmt: skip
    print(f"drawn real failures: {f['detected_right']} of {f['cases']} detected (right motor), median "
          f"{f['median_latency_ms']} ms, max {f['max_latency_ms']} ms; {r['wall_s']:.0f} s wall")  # fmt: skip
    print(f"wrote {args.report}" + (f" and {', '.join(r['plots'])}" if r.get("plots") else ""))
    return 0


def cmd_montecarlo(args) -> int:
    from sitl.analysis.montecarlo import main_montecarlo

    if not 1 <= args.runs <= 10_000_000:
        raise ConfigError("--runs", "runs", args.runs, "1..10000000", "is out of range")
    if args.jobs is not None and not 1 <= args.jobs <= 1024:
        raise ConfigError("--jobs", "jobs", args.jobs, "1..1024", "is out of range")
    if not 0 <= args.loopback <= args.runs:
        raise ConfigError("--loopback", "loopback", args.loopback, f"0..{args.runs} (at most --runs)", "is out of range")
    if not 0 <= args.bound <= args.runs:
        raise ConfigError("--bound", "bound", args.bound, f"0..{args.runs} (at most --runs)", "is out of range")
    r = main_montecarlo(
        args.runs,
        args.seed,
        args.jobs,
        args.dask,
        Path(args.report),
        Path(args.plots) if args.plots else None,
        loopback=args.loopback,
        bound=args.bound,
        model_error=args.model_error,
        model=args.model,
    )
    lo, hi = r["wilson95"]
    print(
        f"survived {r['survived']}/{r['runs']} = {100 * r['survival_rate']:.1f} % (Wilson 95 %: {100 * lo:.1f}-{100 * hi:.1f} %)"
    )
    for name, hl in r["heavier_lighter"].items():
        lo, hi = hl["wilson95"]
        print(f"  {name} (needs {'>=' if name == 'heavier' else '<'} the file's thrust per weight): {hl['survived']}/{hl['runs']} = "
              f"{100 * hl['survival_rate']:.1f} % (Wilson 95 %: {100 * lo:.1f}-{100 * hi:.1f} %)")  # fmt: skip
    for c in r["costliest"][:8]:
        print(
            f"  {c['factor']} {c['bin']}: {100 * c['rate']:.0f} % of {c['runs']} ({c['excess_crashes']:+.1f} crashes vs the overall rate)"
        )
    lb = r.get("loopback")
    if lb:
        print(f"loopback: {lb['agree']}/{lb['runs']} cases agree with offline (landed or not): both landed {lb['both_landed']}, "
              f"offline only {lb['offline_only_landed']}, loopback only {lb['loopback_only_landed']}, neither {lb['neither_landed']}, "
              f"errors {lb['errors']}; false second failures {lb['false_second_failures']}")  # fmt: skip
        print(
            "  run  clock      offline   loopback  detection ms (offline est. / loopback)  altitude lost m (offline / loopback)"
        )
        for c in lb["cases"]:
            det = c.get("loopback_detection_latency_ms", math.nan)
            lost = c.get("loopback_altitude_lost_m", math.nan)
            print(f"  {c['index']:<4d} {c['clock']:<10s} {c['offline_outcome']:<9s} {c['loopback_outcome']:<9s} "
                  f"{c['offline_detection_latency_ms']:6.1f} / {det:6.1f}{'':26s}{c['offline_altitude_lost_m']:6.2f} / {lost:6.2f}")  # fmt: skip
    b = r.get("bound")
    if b:
        lo, hi = b["wilson95"]
        print(
            f"bound: {b['survivable']} of {b['cases']} solved cases were survivable ({b['not_survivable']} not, "
            f"{b['errors']} errors); the loop landed {b['loop_landed_of_survivable']} of them = "
            f"{100 * b['survival_of_survivable']:.1f} % (Wilson 95 %: {100 * lo:.1f}-{100 * hi:.1f} %); "
            f"{len(b['lost_survivable'])} survivable cases lost, written as scenarios"
        )
    print(f"report {args.report}; {len(r['failed_cases'])} failed cases written beside it")
    return 0


def _positive(name: str, lo: float, hi: float, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ConfigError(name, name.lstrip("-"), text, f"a number > {lo:g} and <= {hi:g}", "is not a number") from None
    if not (math.isfinite(v) and lo < v <= hi):
        raise ConfigError(name, name.lstrip("-"), v, f"> {lo:g} and <= {hi:g}", "is out of range")
    return v


@contextmanager
def sigint_held():
    """Hold a Ctrl-C for the block and raise KeyboardInterrupt when it ends.

    Importing numba and loading its kernels runs llvmlite code: a KeyboardInterrupt raised in
    there ended once with an llvmlite traceback (``'PassBuilder' object has no attribute
    '_as_parameter_'``) instead of the one line.  Held, it is raised between our statements.
    A SIGINT that the process inherited as ignored (started with ``&`` from a script) stays
    ignored."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        yield
        return
    held: list[int] = []
    old = signal.signal(signal.SIGINT, lambda signum, _frame: held.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
    if held:
        raise KeyboardInterrupt


def _make_server(args):
    """The ``sitl run`` server from the flags (or an exit status when it cannot be built)."""
    import logging

    from failsafe.mavlink import PortInUseError, parse_host_port
    from sitl.model.config import load_sitl_config, load_start, with_param
    from sitl.vehicle.server import Server

    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s sitl %(levelname)s %(message)s")
    cfg = load_sitl_config(args.config or DEFAULT_SITL_CONFIG)
    if args.start:
        cfg = cfg.replace(start=load_start(args.start))
    for assignment in args.param or ():
        cfg = with_param(cfg, assignment)
    if args.failure_kind:
        import dataclasses

        cfg = cfg.replace(vehicle=dataclasses.replace(cfg.vehicle, failure_kind=args.failure_kind))
    if args.lockstep_timeout is not None:
        import dataclasses

        t = _positive("--lockstep-timeout", 0.0, 60.0, args.lockstep_timeout)
        cfg = cfg.replace(clock=dataclasses.replace(cfg.clock, lockstep_timeout_s=t))
    speed = 1.0
    if args.speed is not None:
        if args.lockstep:
            raise ConfigError("--speed", "speed", args.speed, "real-time mode only (not with --lockstep)", "is not allowed")
        speed = _positive("--speed", 0.0, 1000.0, args.speed)
    duration = None if args.duration is None else _positive("--duration", 0.0, 1e7, args.duration)
    seed = None
    if args.seed is not None:
        if not 0 <= args.seed <= 2**32 - 1:
            raise ConfigError("--seed", "seed", args.seed, ">= 0 and <= 4294967295", "is out of range")
        seed = args.seed
    binds, remotes = {}, {}
    for link in ("onboard", "gcs"):
        b = getattr(args, f"{link}_bind")
        r = getattr(args, f"{link}_remote")
        if b:
            binds[link] = parse_host_port(b, f"--{link}-bind", allow_zero=True)
        if r:
            remotes[link] = parse_host_port(r, f"--{link}-remote")
    try:
        return Server(
            cfg,
            lockstep=args.lockstep,
            speed=speed,
            seed=seed,
            duration_s=duration,
            binds=binds,
            remotes=remotes,
            record_truth=bool(args.truth_log),
        )
    except PortInUseError as exc:
        print(f"error: {exc.strerror}", file=sys.stderr)
        return 2


def cmd_run(args) -> int:
    with sigint_held():  # the build loads numba's kernels (see sigint_held)
        server = _make_server(args)
    if isinstance(server, int):
        return server
    try:
        server.run()
        if server.stop_reason == "SIGINT":
            print("sitl: interrupted (SIGINT)", file=sys.stderr)
            return 130
    finally:
        if args.report:
            write_report(server.report(), args.report)
        if args.truth_log:
            import numpy as np

            Path(args.truth_log).parent.mkdir(parents=True, exist_ok=True)
            np.save(args.truth_log, server.vehicle.truth_array())
        server.close()
    return 0


def cmd_relay(args) -> int:
    from failsafe.mavlink import parse_host_port
    from sitl.harness.relay import parse_impairment, relay_main

    listen = parse_host_port(args.listen, "--listen")
    target = parse_host_port(args.target, "--target")
    both = args.both or ""
    forward = parse_impairment(",".join(filter(None, (both, args.forward or ""))), "--forward")
    back = parse_impairment(",".join(filter(None, (both, args.back or ""))), "--back")
    if not 0 <= args.seed <= 2**32 - 1:
        raise ConfigError("--seed", "seed", args.seed, ">= 0 and <= 4294967295", "is out of range")
    blackout = _positive("--blackout", 0.0, 600.0, args.blackout)
    directions = ("forward", "back") if args.blackout_direction == "both" else (args.blackout_direction,)
    return relay_main(listen, target, forward, back, args.seed, blackout, args.stats, directions)


def sitl_reference() -> str:
    """The SITL's files: its config, a scenario, a start state and the firmware backends' configs."""
    from failsafe.model.resources import data_file
    from failsafe.tools.configref import HEADER, markdown_table
    from sitl.backends.ardupilot_json import JsonBackendConfig
    from sitl.backends.px4_hil import Px4SimConfig
    from sitl.harness.scenario import Scenario
    from sitl.model.config import SitlConfig, StartConfig

    parts = [
        HEADER.format(command="sitl config-reference").replace("# Configuration reference", "# SITL configuration reference"),
        markdown_table(
            SitlConfig, data_file("sitl", "sitl.toml"), "The SITL vehicle: `sitl:sitl.toml`", "`sitl run --config FILE`."
        ),
        markdown_table(
            StartConfig,
            data_file("sitl", "starts", "hover.toml"),
            "A start state: `sitl:starts/hover.toml`",
            "`sitl run --start FILE`, or the `[start]` table of a SITL config.",
        ),  # fmt: skip
        markdown_table(
            Scenario,
            data_file("sitl", "scenarios", "hover_failure_x.toml"),
            "A scenario: `sitl:scenarios/hover_failure_x.toml`",
            "`sitl scenario FILE [--offline]`; the shipped value is this scenario's (the others are in `sitl/data/scenarios/`).",
        ),  # fmt: skip
        markdown_table(
            JsonBackendConfig,
            data_file("sitl", "ardupilot", "json_backend.toml"),
            "ArduPilot's JSON backend: `sitl:ardupilot/json_backend.toml`",
            "`sitl ardupilot-json --config FILE`: our physics for the real ArduCopter SITL.",
        ),  # fmt: skip
        markdown_table(
            Px4SimConfig,
            data_file("sitl", "px4", "px4_sim.toml"),
            "PX4's HIL simulator: `sitl:px4/px4_sim.toml`",
            "`sitl px4-sim --config FILE`: our physics for the real PX4 SITL.",
        ),  # fmt: skip
    ]
    return "\n".join(parts)


def cmd_config_reference(args) -> int:
    from failsafe.tools.configref import emit

    return emit(sitl_reference(), args.out)


def _bound_args(sp) -> None:
    from sitl.analysis.ocp import STRATEGIES
    from sitl.harness.scenario import REACTIONS as DURING_REACTION

    sp.add_argument("scenario", nargs="?", help="a scenario file: the airframe, the start state, the lag and the reaction delay")
    sp.add_argument("--tau-ms", type=float, help="shortcut for the 5 m hover (hover_transient): motor lag spinning up, ms")
    sp.add_argument("--tau-down-ms", type=float, help="with --tau-ms: motor lag spinning down, ms (default: as up)")
    sp.add_argument("--reaction-ms", type=float, help="with --tau-ms: the reaction delay (detection + engagement), ms")
    sp.add_argument("--strategy", choices=STRATEGIES, default="birotor",
                    help="birotor: the opposite rotor is cut (the paper); three_rotor: it stays free; default birotor")  # fmt: skip
    sp.add_argument("--during-reaction", choices=DURING_REACTION,
                    help="who flies the reaction delay: the vehicle's autopilot, or the three rotors held at hover (default: as the scenario says)")  # fmt: skip
    sp.add_argument("--starts", type=int, default=3, help="initial guesses per solve; default 3")
    sp.add_argument("--horizon-s", type=float, default=2.0, help="from the engagement to the recoverable end, s; default 2")
    sp.add_argument("--max-horizon-s", type=float, default=8.0,
                    help="while not recoverable, solve again with the horizon doubled up to this, s; default 8")  # fmt: skip
    sp.add_argument("--seed", type=seed_arg, default=0, help="seed of the disturbed starts; default 0")
    _grid_arg(sp)


def _grid_arg(sp, prefix: str = "") -> None:
    sp.add_argument("--fine-interval-ms", type=float, default=1.0,
                    help=f"{prefix}how long the input is held over the first 0.5 s after the engagement, ms (1-10); default 1")  # fmt: skip


def _fine_interval_s(args) -> float:
    if not 1.0 <= args.fine_interval_ms <= 10.0:
        raise ConfigError("--fine-interval-ms", "fine_interval_ms", args.fine_interval_ms, "1..10 ms", "is out of range")
    return args.fine_interval_ms * 1e-3


def build_parser() -> argparse.ArgumentParser:
    from failsafe import __version__
    from failsafe.control.controllers import REGISTRY
    from sitl.analysis.ocp import STRATEGIES
    from sitl.harness.scenario import REACTIONS as DURING_REACTION
    from sitl.model.physics import GYROSCOPICS

    ap = argparse.ArgumentParser(prog="sitl", description="Birotor failsafe SITL: vehicle simulation and scenario runs.")
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    sp = sub.add_parser("scenario", help="run a scenario file and write a report and plots")
    sp.add_argument("file", help="scenario TOML, e.g. sitl:scenarios/case_a.toml (a shipped one) or a path")
    sp.add_argument("--offline", action="store_true", help="physics, planner and controller in one process, no sockets")
    sp.add_argument("--controller", choices=sorted(REGISTRY), help="override the scenario's controller")
    sp.add_argument("--gyroscopics", choices=GYROSCOPICS, help="override the rotor-gyroscopics convention")
    sp.add_argument("--seed", type=seed_arg, help="override the noise seed")
    sp.add_argument("--report", help="write the JSON report here")
    sp.add_argument("--plots", help="write Fig. 3-style PNG plots into this folder")
    sp.add_argument("--realtime", action="store_true", help="loopback: wall-clock paced instead of lockstep")
    sp.add_argument("--work-dir", help="loopback: folder for the generated configs, logs and flight logs")
    sp.add_argument("--failsafe", metavar="COMMAND", help="loopback: the daemon to fly, e.g. another install's bin/failsafe "
                    "(default: the failsafe beside this sitl)")  # fmt: skip
    sp.set_defaults(func=cmd_scenario)
    sp = sub.add_parser("min-altitude", help="search the lowest hover altitude from which a loopback failure is survived")
    sp.add_argument("file", nargs="?", help="a ground-start loopback scenario, e.g. sitl:scenarios/hover_failure.toml")
    sp.add_argument("--bound", action="store_true", help="instead: the height below which no controller saves it, from the bound")
    sp.add_argument("--airframe", help="with --bound: the airframe file (default: the paper's)")
    sp.add_argument("--tau-ms", help="with --bound: motor lags spinning up, ms, comma-separated")
    sp.add_argument("--tau-down-ms", type=float, help="with --bound: motor lag spinning down, ms (default: as up)")
    sp.add_argument("--reaction-ms", help="with --bound: reaction delays, ms, comma-separated")
    sp.add_argument("--strategy", choices=STRATEGIES, default="birotor", help="with --bound; default birotor")
    sp.add_argument("--during-reaction", choices=DURING_REACTION, help="with --bound; default: the vehicle's autopilot")
    sp.add_argument("--starts", type=int, default=3, help="with --bound: initial guesses per solve; default 3")
    _grid_arg(sp, "with --bound: ")
    sp.add_argument("--report", help="with --bound: write the table (JSON) here")
    sp.add_argument("--low", type=float, default=0.6, help="lowest altitude to try, m")
    sp.add_argument("--high", type=float, default=5.0, help="highest altitude to try, m")
    sp.add_argument("--tolerance", type=float, default=0.1, help="bisection stops at this bracket width, m")
    sp.add_argument("--controller", choices=sorted(REGISTRY), help="override the scenario's controller")
    sp.add_argument("--gyroscopics", choices=GYROSCOPICS, help="override the rotor-gyroscopics convention")
    sp.add_argument("--seed", type=seed_arg, help="override the noise seed")
    sp.add_argument("--work-dir", help="folder for the runs' logs")
    sp.set_defaults(func=cmd_min_altitude)
    sp = sub.add_parser(
        "table",
        help="run every scenario with every controller and gyroscopics convention; print (and write) the comparison table",
    )
    sp.add_argument("--scenarios", default="sitl:scenarios", help="folder of scenario files (default: the shipped %(default)s)")
    sp.add_argument("--readme", help="rewrite the table block in this file (e.g. docs/results.md)")
    sp.add_argument("--loopback", action="store_true", help="also fly each scenario's [loopback] section with the real processes")
    sp.set_defaults(func=cmd_table)
    sp = sub.add_parser("envelope", help="bisect the largest motor lag and reaction delay the failure transient survives")
    sp.add_argument("--readme", help="rewrite the envelope block in this file (e.g. docs/results.md)")
    sp.add_argument("--resolution-ms", type=float, default=5.0, help="grid step in ms; default 5")
    sp.set_defaults(func=cmd_envelope)
    sp = sub.add_parser("bound", help="the least altitude any rotor commands lose in a failure transient (optimal control)")
    _bound_args(sp)
    sp.add_argument("--report", required=True, help="write the bound's report (JSON) here")
    sp.add_argument("--plot", help="write the sink, tilt and rotor speeds of the loop and the bound as a PNG here")
    sp.set_defaults(func=cmd_bound)
    sp = sub.add_parser("montecarlo", help="survival over drawn failure cases, offline (docs/sitl.md, 'Monte Carlo survival')")
    sp.add_argument("--runs", type=int, required=True, help="number of runs")
    sp.add_argument("--seed", type=int, default=0, help="campaign seed; run i draws from SeedSequence(seed, spawn_key=(i,))")
    sp.add_argument("--jobs", type=int, help="local worker processes (default: one per core; 1: in this process)")
    sp.add_argument(
        "--dask", metavar="ADDRESS", help="send the runs to this Dask scheduler (pip install 'birotor-failsafe[sitl,dask]')"
    )
    sp.add_argument("--report", required=True, help="JSON report; failed cases go to REPORT_failed/ beside it")
    sp.add_argument("--plots", help="folder for the PNG plots")
    sp.add_argument(
        "--loopback",
        type=int,
        default=0,
        metavar="K",
        help="also fly K of the drawn cases with the real processes (sitl run + failsafe run + relay); agreement table in the report",
    )
    sp.add_argument(
        "--bound",
        type=int,
        default=0,
        metavar="K",
        help="solve the optimal-control bound for K of the drawn cases: which were survivable, and the loop's survival of those",
    )
    sp.add_argument(
        "--model-error",
        choices=("shipped", "wide"),
        default="shipped",
        help="the plant against the daemon's file: shipped (mass +-10 %%, inertia +-20 %%, lag known) or wide (mass and "
        "thrust coefficient +-15 %%, inertia +-25 %%, lag +-50 %%; every other factor drawn as before)",
    )
    sp.add_argument(
        "--model",
        choices=("file", "learned", "plant"),
        default="file",
        help="what the loop is designed on: the airframe file, the file with the hover thrust the daemon learns "
        "before the failure (6 s of healthy flight), or the plant itself (a perfect model)",
    )
    sp.set_defaults(func=cmd_montecarlo)

    sp = sub.add_parser(
        "soak", help="the model detector's false engagements per flight hour on drawn healthy flights (docs/sitl.md)"
    )
    sp.add_argument("--hours", type=float, default=200.0, help="replayed flight hours (default 200)")
    sp.add_argument("--seed", type=int, default=0, help="campaign seed")
    sp.add_argument("--jobs", type=int, help="local worker processes (default: one per core; 1: in this process)")
    sp.add_argument("--dask", metavar="ADDRESS", help="send the flights to this Dask scheduler")
    sp.add_argument("--campaign", help="the drawn flights' TOML (default sitl:soak.toml)")
    sp.add_argument("--report", help="JSON report")
    sp.add_argument("--plots", help="folder for the ROC and peak plots (PNG)")
    sp.add_argument("--replay", type=int, metavar="K", help="fly drawn flight K again and print each replay's peak (a near miss)")
    sp.set_defaults(func=cmd_soak)

    rp = sub.add_parser("run", help="the vehicle process: MAVLink 2 over UDP (PX4 SITL ports), real time or lockstep")
    rp.add_argument("--config", help="SITL config TOML (default: the shipped sitl:sitl.toml)")
    rp.add_argument("--lockstep", action="store_true", help="lockstep clock: deterministic, as fast as the participants allow")
    rp.add_argument("--speed", help="real-time mode: sim seconds per wall second (default 1)")
    rp.add_argument("--seed", type=seed_arg, help="override the noise/gust seed")
    rp.add_argument("--start", help="start-state TOML (a ground or in_air start), overrides the config's [start]")
    rp.add_argument("--duration", help="stop after this many seconds of sim time")
    rp.add_argument("--report", help="write a JSON report here on exit")
    rp.add_argument("--truth-log", help="write the true state at every sample here on exit (.npy, N x 18)")
    rp.add_argument("--param", action="append", metavar="NAME=VALUE", help="initial parameter value (repeatable)")
    rp.add_argument("--failure-kind", choices=("motor_off", "propeller_loss"), help="what an injected motor failure does")
    rp.add_argument("--lockstep-timeout", help="wall seconds a lockstep tick waits for the companion's ack")
    for link in ("onboard", "gcs"):
        rp.add_argument(f"--{link}-bind", metavar="HOST:PORT", help=f"{link} link: local address to bind (port 0: any free)")
        rp.add_argument(f"--{link}-remote", metavar="HOST:PORT", help=f"{link} link: where telemetry goes")
    rp.set_defaults(func=cmd_run)
    from sitl.harness.ardupilot_flights import add_cli as add_ardupilot_cli

    add_ardupilot_cli(sub)  # ardupilot-json (the JSON physics backend) and ardupilot-fly (the healthy demo)
    from sitl.backends.px4_hil import add_cli as add_px4_cli
    from sitl.harness.px4 import add_cli as add_px4_run_cli

    add_px4_cli(sub)  # px4-sim: our physics as PX4 SITL's simulator_mavlink peer
    add_px4_run_cli(sub)  # px4-run: the real PX4 SITL (+ agent) on it
    from sitl.harness.firmware_soak import add_cli as add_firmware_soak_cli

    add_firmware_soak_cli(sub)  # firmware-soak: healthy flights on the real firmware, the daemon's detector peak

    cr = sub.add_parser(
        "config-reference", help="print every SITL config key with its type, range, unit, default and source (Markdown)"
    )
    cr.add_argument("--out", help="write it to this file instead of stdout")
    cr.set_defaults(func=cmd_config_reference)
    rl = sub.add_parser("relay", help="UDP impairment relay (loopback only): loss, delay, jitter, duplication, reordering")
    rl.add_argument("--listen", required=True, metavar="HOST:PORT", help="where the vehicle sends (a loopback address)")
    rl.add_argument("--target", required=True, metavar="HOST:PORT", help="where datagrams go on (the daemon's port)")
    imp = "KEY=VALUE,... with loss, duplicate (probabilities), delay_s, jitter_s (s), reorder (true|false)"
    rl.add_argument("--forward", metavar="IMPAIRMENT", help=f"listen -> target direction: {imp}")
    rl.add_argument("--back", metavar="IMPAIRMENT", help="target -> listen direction, same keys")
    rl.add_argument("--both", metavar="IMPAIRMENT", help="applied to both directions (before --forward/--back)")
    rl.add_argument("--seed", type=int, default=0, help="seed of the random draws (default 0)")
    rl.add_argument("--blackout", default="1.0", help="seconds of total loss on each SIGUSR1 (default 1)")
    rl.add_argument("--blackout-direction", choices=("forward", "back", "both"), default="both",
                    help="which way a blackout drops datagrams (default both)")  # fmt: skip
    rl.add_argument("--stats", help="write the counters here (JSON) on exit")
    rl.set_defaults(func=cmd_relay)
    return ap


# what the simulator needs beyond the daemon's base install (module: what brings it)
SITL_MODULES = ("numba", "tomli_w", "tqdm", "scipy", "mavsdk", "matplotlib")


def missing_sitl_extra() -> MissingExtra | None:
    """The first module of the ``sitl`` extra that is not installed, as the error to print."""
    from importlib.util import find_spec

    for module in SITL_MODULES:
        if find_spec(module) is None:
            return MissingExtra(module, "sitl", "the sitl command")
    return None


def main(argv=None) -> int:
    missing = missing_sitl_extra()
    if missing is not None:
        print(f"error: {missing}", file=sys.stderr)
        return 1
    from failsafe.tools.cli import run_guarded

    def call() -> int:
        with sigint_held():  # build_parser imports the controllers and the physics (numba)
            args = build_parser().parse_args(argv)
        return args.func(args)

    return run_guarded("sitl", call)
