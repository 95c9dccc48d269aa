"""``failsafe`` command line."""

from __future__ import annotations

import argparse
import math
import sys

from failsafe.config import ConfigError
from failsafe.record import RAD_S_TO_RPM


def cmd_airframe(args) -> int:
    from failsafe.airframe import load_airframe

    af = load_airframe(args.file)
    print(f"airframe {af.name} ({args.file})")
    print(f"  mass {af.mass_kg} kg, inertia {af.inertia_diag_kg_m2} kg m^2")
    wq, wb = af.hover_motor_speed_quad_rad_s, af.hover_motor_speed_birotor_rad_s
    print(
        f"  hover speed: quad {wq:.1f} rad/s ({wq * RAD_S_TO_RPM:.0f} rpm), birotor {wb:.1f} rad/s ({wb * RAD_S_TO_RPM:.0f} rpm)"
    )
    tw = 2 * af.thrust_coeff_n_s2 * af.motor_speed_max_rad_s**2 / (af.mass_kg * af.gravity_m_s2)
    print(f"  birotor thrust-to-weight {tw:.3f}")
    foz = af.body_friction_diag_n_m_s[2]
    if foz > 0:
        r = af.drag_coeff_n_m_s2 * af.mass_kg * af.gravity_m_s2 / (af.thrust_coeff_n_s2 * foz)
        print(f"  steady birotor spin c u / (rho_u F_oz) = {r:.3f} rad/s")
    for m in af.motors_by_number:
        b = af.birotor(m.number)
        print(
            f"  motor {m.number}: {m.angle_deg:6.1f} deg, {m.arm_length_m} m, {m.spin:>3}; opposite {af.opposite(m.number)}; "
            f"if it fails, motors {b.plus_motor} (+x_A) and {b.minus_motor} fly, arm frame at {math.degrees(b.arm_angle_rad):.0f} deg"
        )
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="failsafe", description="Birotor emergency-landing failsafe for quadrotors.")
    sub = ap.add_subparsers(dest="command", required=True)
    sp = sub.add_parser("airframe", help="validate an airframe file and print its derived numbers")
    sp.add_argument("file", help="airframe TOML, e.g. config/airframes/paper.toml")
    sp.set_defaults(func=cmd_airframe)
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
