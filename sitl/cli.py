"""``sitl`` command line: scenario runs (and, later, the vehicle process)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from failsafe.config import ConfigError
from failsafe.controllers import REGISTRY
from sitl.physics import GYROSCOPICS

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
        text = fmt.format(v) if not (isinstance(v, float) and math.isnan(v)) else "n/a"
        lines.append(f"  {key:<40} {text:>12} {unit}")
    for key in ("detection_latency_ms", "engage_latency_ms"):
        if key in report:
            lines.append(f"  {key:<40} {report[key]:>12.1f} ms")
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
    from failsafe.record import plot_fig3
    from sitl.offline import run_offline
    from sitl.scenario import load_scenario

    sc = load_scenario(args.file).with_overrides(controller=args.controller, gyroscopics=args.gyroscopics, seed=args.seed)
    if not args.offline:
        print("error: loopback scenario runs need the failsafe daemon, which is not built yet; use --offline", file=sys.stderr)
        return 2
    report, record = run_offline(sc)
    print(format_summary(report))
    if args.report:
        write_report(report, args.report)
        print(f"report: {args.report}")
    if args.plots:
        title = f"{sc.name}: {sc.controller}, {sc.gyroscopics} gyroscopics, outcome {report['outcome']}"
        for p in plot_fig3(record, args.plots, title=title):
            print(f"plot: {p}")
    return 0 if report["outcome"] == "landed" else 1


def cmd_table(args) -> int:
    from sitl.table import build_table, replace_block

    paths = sorted(Path(args.scenarios).glob("*.toml"))
    if not paths:
        print(f"error: no scenario files in {args.scenarios}", file=sys.stderr)
        return 2
    print(f"running {len(paths)} scenarios x controllers x gyroscopics offline")
    table = build_table(paths)
    print(table)
    if args.readme:
        readme = Path(args.readme)
        readme.write_text(replace_block(readme.read_text(), table))
        print(f"updated {readme}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sitl", description="Birotor failsafe SITL: vehicle simulation and scenario runs.")
    sub = ap.add_subparsers(dest="command", required=True)
    sp = sub.add_parser("scenario", help="run a scenario file and write a report and plots")
    sp.add_argument("file", help="scenario TOML, e.g. config/scenarios/case_a.toml")
    sp.add_argument("--offline", action="store_true", help="physics, planner and controller in one process, no sockets")
    sp.add_argument("--controller", choices=sorted(REGISTRY), help="override the scenario's controller")
    sp.add_argument("--gyroscopics", choices=GYROSCOPICS, help="override the rotor-gyroscopics convention")
    sp.add_argument("--seed", type=int, help="override the noise seed")
    sp.add_argument("--report", help="write the JSON report here")
    sp.add_argument("--plots", help="write Fig. 3-style PNG plots into this folder")
    sp.set_defaults(func=cmd_scenario)
    sp = sub.add_parser("table", help="run every scenario with every controller and gyroscopics convention; print (and write) the comparison table")
    sp.add_argument("--scenarios", default="config/scenarios", help="folder of scenario files")
    sp.add_argument("--readme", help="rewrite the table block in this file (e.g. README.md)")
    sp.set_defaults(func=cmd_table)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
