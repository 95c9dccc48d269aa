"""One structured line per event, as text or JSON (``--log-format json``)."""

from __future__ import annotations

import datetime as dt
import json
import sys
from typing import TextIO


class EventLog:
    def __init__(self, fmt: str = "text", stream: TextIO | None = None, component: str = "failsafe"):
        if fmt not in ("text", "json"):
            raise ValueError(f"log format = {fmt!r} is not allowed (allowed: text, json)")
        self.fmt = fmt
        self.stream = stream or sys.stderr
        self.component = component

    def __call__(self, event: str, **fields) -> None:
        now = dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")
        if self.fmt == "json":
            line = json.dumps({"ts": now, "component": self.component, "event": event, **fields}, default=str)
        else:
            parts = " ".join(f"{k}={_text(v)}" for k, v in fields.items())
            line = f"{now} {self.component} {event}" + (f" {parts}" if parts else "")
        print(line, file=self.stream, flush=True)


def _text(v) -> str:
    s = v if isinstance(v, str) else json.dumps(v, default=str)
    return json.dumps(s) if (" " in s and isinstance(v, str)) else s


# ---- what the GCS hears ------------------------------------------------------------------------
# MAV_SEVERITY (MAVLink common.xml), kept here so that the core stays free of pymavlink.
SEVERITY_EMERGENCY, SEVERITY_ALERT, SEVERITY_CRITICAL, SEVERITY_ERROR = 0, 1, 2, 3
SEVERITY_WARNING, SEVERITY_NOTICE, SEVERITY_INFO = 4, 5, 6

KIND_TEXT = {"motor_off": "stopped", "propeller_loss": "propeller lost", "unknown": "failed"}
SOURCE_TEXT = {"esc_failure_flags": "ESC flag", "esc_offline": "ESC offline", "rpm_low": "rpm low",
               "rpm_high": "rpm high", "statustext": "vehicle text"}  # fmt: skip


def _ne(v) -> str:
    return f"N{v[0]:+.1f} E{v[1]:+.1f} m"


def gcs_text(event: str, fields: dict) -> tuple[int, str] | None:
    """The STATUSTEXT (severity, text) the operator's GCS gets for a daemon event, or None.

    The text names what happened in words a pilot reads at a glance; it is sent on the
    vehicle link and reaches the GCS through the autopilot, as PX4 and ArduPilot forward
    a companion's STATUSTEXT.  Texts longer than 50 characters go out as MAVLink 2 chunks.
    """
    f = fields
    if event == "vehicle_found":  # the daemon's first text: which build guards the vehicle
        return SEVERITY_INFO, f"Failsafe {f['version']} monitoring ({f['controller']})"
    if event == "detected":
        how = KIND_TEXT.get(f.get("kind"), f.get("kind"))
        return SEVERITY_CRITICAL, f"Failsafe: motor {f['motor']} {how} ({SOURCE_TEXT.get(f.get('source'), f.get('source'))})"
    if event == "engaging":
        off, fly = f["off_motors"], f["flying_motors"]
        return SEVERITY_CRITICAL, f"Failsafe engaged: motors {off[0]}+{off[1]} off, birotor on {fly[0]}+{fly[1]}"
    if event == "planned":
        return SEVERITY_WARNING, f"Failsafe landing at {_ne(f['site_ned_m'])}, ETA {f['duration_s']:.0f} s"
    if event == "plan_fallback":
        return SEVERITY_WARNING, "Failsafe landing straight down (no plan in bounds)"
    if event == "touchdown":
        return SEVERITY_NOTICE, f"Failsafe touchdown at {_ne(f['pos_ned_m'])}, {abs(f['vertical_speed_m_s']):.1f} m/s"
    if event == "done":
        return SEVERITY_NOTICE, "Failsafe done: landed, motors stopped"
    if event == "aborted":
        return SEVERITY_CRITICAL, f"Failsafe aborted: {f['reason']}"
    if event == "second_failure_out_of_scope":
        return SEVERITY_EMERGENCY, f"Failsafe: motor {f['motor']} of the flying pair failed, descending"
    if event == "vehicle_config_warning":
        return SEVERITY_WARNING, f"Failsafe: {f['text']}"
    if event == "telemetry_stale":
        return SEVERITY_CRITICAL, "Failsafe: telemetry lost, holding descent thrust"
    if event == "telemetry_resumed":
        return SEVERITY_WARNING, "Failsafe: telemetry back"
    if event == "no_vehicle":
        return SEVERITY_WARNING, f"Failsafe: no vehicle heard for {f['silent_s']:.0f} s"
    if event == "no_esc_telemetry":
        return SEVERITY_WARNING, f"Failsafe blind: no ESC telemetry for {f['silent_s']:.0f} s"
    if event == "overrides_unsupported":
        return SEVERITY_ERROR, f"Failsafe inoperative: {f['autopilot']} takes no actuator overrides"
    return None
