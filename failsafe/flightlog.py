"""Reading the daemon's flight log back: controller internals from the .tlog."""

from __future__ import annotations

from pathlib import Path

from failsafe.record import FlightRecord
from failsafe.tlog import CONTROLLER_CODES, CTRL_FIELDS, CTRL_NAME, read_tlog

IDX = {name: i for i, name in enumerate(CTRL_FIELDS)}


def ctrl_rows(path: str | Path) -> list[list[float]]:
    rows = []
    for _, m in read_tlog(path):
        if m.get_type() != "DEBUG_FLOAT_ARRAY":
            continue
        name = m.name if isinstance(m.name, str) else m.name.decode("ascii", "replace")
        if name.rstrip("\0") == CTRL_NAME:
            rows.append(list(m.data[: len(CTRL_FIELDS)]))
    return rows


def record_from_tlog(path: str | Path) -> tuple[FlightRecord, str]:
    rows = ctrl_rows(path)
    if not rows:
        raise ValueError(f"{path}: no controller records (DEBUG_FLOAT_ARRAY 'ctrl') in this log; was the failsafe engaged?")
    first = rows[0]
    names = {code: name for name, code in CONTROLLER_CODES.items()}
    rec = FlightRecord(
        running_motors=(int(first[IDX["running_motor_a"]]), int(first[IDX["running_motor_b"]])),
        controller=names.get(first[IDX["controller"]], "paper_pid"),
    )
    for r in rows:
        rec.append(
            r[IDX["time_s"]],
            (r[IDX["pos_n_m"]], r[IDX["pos_e_m"]], r[IDX["pos_d_m"]]),
            (r[IDX["ref_n_m"]], r[IDX["ref_e_m"]], r[IDX["ref_d_m"]]),
            r[IDX["attitude_error_rad"]],
            r[IDX["uncontrolled_angle_rad"]],
            r[IDX["yaw_rate_rad_s"]],
            (r[IDX["motor1_rad_s"]], r[IDX["motor2_rad_s"]], r[IDX["motor3_rad_s"]], r[IDX["motor4_rad_s"]]),
            bool(r[IDX["saturated"]]),
        )
    span = rows[-1][IDX["time_s"]] - rows[0][IDX["time_s"]]
    return rec, f"{len(rows)} controller steps over {span:.1f} s"
