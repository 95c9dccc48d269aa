"""Reading the daemon's flight log back: controller internals from the .tlog."""

from __future__ import annotations

from pathlib import Path

from failsafe.daemon.tlog import CONTROLLER_CODES, CTRL_FIELDS, CTRL_NAME, HEADER_PREFIX, PHASE_CODES, read_tlog
from failsafe.model.record import FlightRecord

IDX = {name: i for i, name in enumerate(CTRL_FIELDS)}
PHASES = {code: name for name, code in PHASE_CODES.items()}


def ctrl_rows(path: str | Path) -> list[list[float]]:
    return _scan(path)[0]


def _text(m) -> str:
    t = m.text if isinstance(m.text, str) else m.text.decode("ascii", "replace")
    return t.rstrip("\0")


def _scan(path: str | Path) -> tuple[list[list[float]], dict, list[str]]:
    """The controller rows, the header (airframe, controller, name) and the STATUSTEXTs: the
    vehicle's and those the daemon sent to the GCS (chunk 0 of a long one is enough here)."""
    rows, header, texts = [], {}, []
    for _, m in read_tlog(path):
        mtype = m.get_type()
        if mtype == "DEBUG_FLOAT_ARRAY":
            name = m.name if isinstance(m.name, str) else m.name.decode("ascii", "replace")
            if name.rstrip("\0") == CTRL_NAME:
                rows.append(list(m.data[: len(CTRL_FIELDS)]))
        elif mtype == "STATUSTEXT":
            text = _text(m)
            if text.startswith(HEADER_PREFIX) and "=" in text:
                key, _, value = text[len(HEADER_PREFIX) :].partition("=")
                header[key] = value
            else:
                texts.append(text)
    return rows, header, texts


def flight_outcome(last_phase: str, texts: list[str]) -> str:
    """``crashed`` (the vehicle said so) | ``landed`` | ``aborted`` | ``touched down`` (the daemon's
    STATUSTEXTs) | ``log ends in PHASE`` (the last controller record's phase)."""
    if any(t.startswith("Touchdown: crashed") for t in texts):
        return "crashed"
    for prefix, outcome in (("Failsafe done", "landed"), ("Failsafe aborted", "aborted"), ("Failsafe touchdown", "touched down")):
        if any(t.startswith(prefix) for t in texts):
            return outcome
    return {"DONE": "landed", "ABORTED": "aborted", "TOUCHDOWN": "touched down"}.get(last_phase, f"log ends in {last_phase}")


def record_from_tlog(path: str | Path) -> tuple[FlightRecord, str]:
    """The flight record and its title: ``name: controller on airframe, outcome (N steps over T s; file)``."""
    rows, header, texts = _scan(path)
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
    outcome = flight_outcome(PHASES.get(int(rows[-1][IDX["phase"]]), "?"), texts)
    name = header.get("name") or "unnamed flight"
    airframe = header.get("airframe", "airframe not recorded")
    title = (
        f"{name}: {rec.controller} on {airframe}, {outcome} ({len(rows)} controller steps over {span:.1f} s; {Path(path).name})"
    )
    return rec, title
