"""Fig. 3-style plots of a :class:`~failsafe.model.record.FlightRecord` (matplotlib: the ``plots`` extra)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from failsafe.model.extras import require
from failsafe.model.record import FlightRecord
from failsafe.model.units import RAD_S_TO_RPM

# smallest y span per panel unit: a flat signal (an angle that is 0 up to 1e-13) gets a readable
# axis instead of one scaled to its numerical noise
MIN_SPAN = {"[m]": 0.01, "[deg]": 1.0, "[rad/s]": 0.1, "[rpm]": 100.0}


SPIKE_FRACTION = 0.002  # a spike shorter than this share of a long flight (a touchdown jolt) stays off the axis
LONG_SERIES = 500  # samples; shorter series are shown whole


def sensible_ylim(y, min_span: float) -> tuple[float, float] | None:
    """Y limits that show ``y`` with a 5 % margin, at least ``min_span`` wide (None: no finite data).

    On a long series the 0.2 % most extreme samples at each end (a touchdown spike) do not
    set the scale; they are still drawn, clipped at the axis."""
    y = np.asarray(y, float)
    y = y[np.isfinite(y)]
    if y.size == 0:
        return None
    if y.size >= LONG_SERIES:
        lo, hi = (float(v) for v in np.percentile(y, [100 * SPIKE_FRACTION, 100 * (1 - SPIKE_FRACTION)]))
    else:
        lo, hi = float(np.min(y)), float(np.max(y))
    span = max(hi - lo, min_span)
    mid = 0.5 * (lo + hi)
    return mid - 0.525 * span, mid + 0.525 * span


def flight_title(scenario: str, mode: str, controller: str, airframe: str, gyroscopics: str, outcome: str) -> str:
    """What flew, for a figure title: scenario and mode, controller, airframe, outcome."""
    return f"{scenario} ({mode}): {controller} on {airframe}, {gyroscopics} gyroscopics -> {outcome}"


def fig3_panels(record: FlightRecord) -> list[tuple[str, str, np.ndarray, str]]:
    """The time-series panels of Fig. 3: (name, title, values, unit)."""
    a = record.arrays()
    err = np.linalg.norm(a["ref_pos_ned_m"] - a["pos_ned_m"], axis=1)
    return [
        ("position_error", "(a) Position error norm", err, "[m]"),
        ("attitude_error", f"(b) {record.controlled_angle_name} error", np.degrees(a["attitude_error_rad"]), "[deg]"),
        ("yaw_rate", "(c) Yaw rate", a["yaw_rate_rad_s"], "[rad/s]"),
        # unwrapped: a tumble through +-180 deg is one continuous curve, not a jump across the panel
        (
            "uncontrolled_angle",
            f"(d) {record.uncontrolled_angle_name}",
            np.degrees(np.unwrap(a["uncontrolled_angle_rad"])),
            "[deg]",
        ),
    ]


def plot_fig3(record: FlightRecord, out_dir: str | Path, title: str = "", fmt: str = "png") -> list[Path]:
    """Write the paper's Fig. 3 panels as one image (``fmt``: png, or svg with its text kept as
    text): position error norm, controlled-angle error, yaw rate, uncontrolled angle,
    commanded propeller speeds, 3D path."""
    matplotlib = require("matplotlib", "plots", "drawing the Fig. 3 plots")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    a = record.arrays()
    t = a["t_s"]
    panels = fig3_panels(record)
    paths = []
    fig, axes = plt.subplots(3, 2, figsize=(11, 11))
    for ax, (_, label, y, unit) in zip(axes.flat, panels):
        ax.plot(t, y, lw=0.8)
        lim = sensible_ylim(y, MIN_SPAN[unit])
        if lim is not None:
            ax.set_ylim(*lim)
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.set_title(label)
        ax.set_xlabel("[s]")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    ax = axes.flat[4]
    # the two running propellers often coincide: a wide solid line under a narrow dashed one keeps both visible
    for motor, colour, ls, lw in zip(record.running_motors, ("tab:blue", "tab:red"), ("-", "--"), (2.4, 1.0)):
        ax.plot(t, a["motor_cmd_rad_s"][:, motor - 1] * RAD_S_TO_RPM, lw=lw, ls=ls, color=colour, label=f"propeller {motor}")
    lim = sensible_ylim(a["motor_cmd_rad_s"][:, [m - 1 for m in record.running_motors]] * RAD_S_TO_RPM, MIN_SPAN["[rpm]"])
    if lim is not None:
        ax.set_ylim(*lim)
    ax.ticklabel_format(axis="y", useOffset=False)
    ax.set_title("(e) Commanded propeller speeds")
    ax.set_xlabel("[s]")
    ax.set_ylabel("[rpm]")
    ax.legend()
    ax.grid(alpha=0.3)
    axes.flat[5].remove()
    ax3 = fig.add_subplot(3, 2, 6, projection="3d")
    ref, pos = a["ref_pos_ned_m"], a["pos_ned_m"]
    # plot as (x, y, altitude) like the paper
    ax3.plot(ref[:, 0], ref[:, 1], -ref[:, 2], color="tab:blue", lw=1.0, label="planned")
    ax3.plot(pos[:, 0], pos[:, 1], -pos[:, 2], color="tab:red", lw=0.8, label="actual")
    ax3.set_title("(f) 3D path")
    ax3.set_xlabel("x (north) [m]")
    ax3.set_ylabel("y (east) [m]")
    ax3.set_zlabel("altitude [m]")
    ax3.legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    p = out / f"fig3.{fmt}"
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths
