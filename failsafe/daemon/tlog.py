"""Telemetry logs (.tlog): every MAVLink frame with a timestamp, as QGC and pymavlink write them.

Each record is an 8-byte big-endian microsecond UNIX timestamp followed by one raw
MAVLink frame.  pymavlink's ``mavlogdump.py`` reads the files.  The daemon also
writes its controller internals into the same log as DEBUG_FLOAT_ARRAY frames
(name ``"ctrl"``, layout :data:`CTRL_FIELDS`), which it never sends on the wire.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path

from failsafe.mavlink import dialect, new_parser, parse_datagram

CTRL_NAME = "ctrl"
CTRL_FIELDS = (
    "time_s", "plan_time_s",
    "ref_n_m", "ref_e_m", "ref_d_m",
    "pos_n_m", "pos_e_m", "pos_d_m",
    "vel_n_m_s", "vel_e_m_s", "vel_d_m_s",
    "attitude_error_rad", "uncontrolled_angle_rad", "yaw_rate_rad_s",
    "motor1_rad_s", "motor2_rad_s", "motor3_rad_s", "motor4_rad_s",
    "thrust_cmd_n", "saturated", "phase",
    "running_motor_a", "running_motor_b", "controller",
)  # fmt: skip
CONTROLLER_CODES = {"paper_pid": 0.0, "reduced_attitude": 1.0}
HEADER_PREFIX = "flight "  # the log-only STATUSTEXT at the start: "flight airframe=.. controller=.. name=.."
PHASE_CODES = {"MONITORING": 0, "ENGAGING": 1, "LANDING": 2, "TOUCHDOWN": 3, "DONE": 4, "ABORTED": 5}


class TlogWriter:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("ab", buffering=64 * 1024)

    def write(self, frame: bytes, time_us: int) -> None:
        self._fh.write(struct.pack(">Q", time_us) + frame)

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


def read_tlog(path: str | Path) -> Iterator[tuple[int, object]]:
    """(timestamp_us, message) for every well-formed frame of the project's dialect."""
    data = Path(path).read_bytes()
    parser = new_parser()
    i = 0
    n = len(data)
    while i + 8 + 12 <= n:
        ts = struct.unpack_from(">Q", data, i)[0]
        start = i + 8
        if data[start] != dialect.PROTOCOL_MARKER_V2:
            i += 1  # resynchronise on damaged files
            continue
        length = data[start + 1]
        signed = data[start + 2] & 0x01
        end = start + 10 + length + 2 + (13 if signed else 0)
        if end > n:
            break
        res = parse_datagram(parser, data[start:end])
        for m in res.messages:
            yield ts, m
        i = end if res.messages else i + 1
