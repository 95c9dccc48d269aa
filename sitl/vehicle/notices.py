"""What the vehicle tells its operator: log lines and STATUSTEXT, rate-limited.

A refusal or a reaction to input is a *notice* (:meth:`Notices.notice`): logged and sent
as STATUSTEXT, at most once per :data:`NOTICE_REPEAT_S` for the same kind and at most
:data:`NOTICES_PER_S` in all, so that a flood of hostile input can flood neither the log
nor the links; the rest are only counted.  The core's events (:class:`~sitl.vehicle.core.Event`)
go out the same way, unlimited (:meth:`Notices.event`).
"""

from __future__ import annotations

import logging
import time

from failsafe.mavlink import dialect
from sitl.vehicle.core import Event

d = dialect

STATUSTEXT_REPEAT_S = 1.0  # wall s, identical STATUSTEXTs are sent at most this often
NOTICE_REPEAT_S = 1.0  # wall s, a refusal of the same kind is logged (and STATUSTEXTed) at most this often
NOTICES_PER_S = 20  # and at most this many refusals of any kind per wall second; the rest are counted
SEVERITY = {
    "emergency": d.MAV_SEVERITY_EMERGENCY,
    "alert": d.MAV_SEVERITY_ALERT,
    "critical": d.MAV_SEVERITY_CRITICAL,
    "error": d.MAV_SEVERITY_ERROR,
    "warning": d.MAV_SEVERITY_WARNING,
    "notice": d.MAV_SEVERITY_NOTICE,
    "info": d.MAV_SEVERITY_INFO,
    "debug": d.MAV_SEVERITY_DEBUG,
}
WARNING_SEVERITIES = ("warning", "critical", "error", "alert", "emergency")


def command_name(command: int) -> str:
    """A MAV_CMD's name, e.g. ``MAV_CMD_NAV_TAKEOFF`` (its number when the dialect has none)."""
    return d.enums["MAV_CMD"][command].name if command in d.enums["MAV_CMD"] else str(command)


class Notices:
    """Log lines (through ``log(text, level)``) and STATUSTEXT on every link of ``links``."""

    def __init__(self, links, log):
        self.links = links
        self.log = log
        self.suppressed = 0
        self._statustext_last: dict[str, float] = {}
        self._notice_last: dict[tuple, float] = {}
        self._notice_window = (0.0, 0)
        self._statustext_id = 0

    def notice(self, key: tuple, text: str, severity: str = "warning", status: str | None = "") -> None:
        """Log (and STATUSTEXT) a refusal or a reaction to input, rate-limited so that a flood of
        hostile input cannot flood the log or the links: same ``key`` at most once per
        NOTICE_REPEAT_S, and at most NOTICES_PER_S in all; the rest are only counted.
        ``status`` is the STATUSTEXT to send ("" = ``text``, None = none)."""
        now = time.monotonic()
        start, n = self._notice_window
        if now - start >= 1.0:
            start, n = now, 0
        last = self._notice_last.get(key)
        if n >= NOTICES_PER_S or (last is not None and now - last < NOTICE_REPEAT_S):
            self.suppressed += 1
            self._notice_window = (start, n)
            return
        self._notice_window = (start, n + 1)
        if len(self._notice_last) > 4096:
            self._notice_last = {k: t for k, t in self._notice_last.items() if now - t < NOTICE_REPEAT_S}
        self._notice_last[key] = now
        self.log(text, logging.WARNING if severity == "warning" else logging.INFO)
        if status is not None:
            self.statustext(severity, status or text)

    def event(self, ev: Event) -> None:
        """One of the core's events: logged, and sent as STATUSTEXT when it says so."""
        level = logging.WARNING if ev.severity in WARNING_SEVERITIES else logging.INFO
        self.log(ev.text, level)
        if ev.statustext:
            self.statustext(ev.severity, ev.text)

    def statustext(self, severity: str, text: str) -> None:
        """STATUSTEXT on every link (identical texts at most once per STATUSTEXT_REPEAT_S); a text
        of 50 characters or more goes as MAVLink 2 chunks."""
        now = time.monotonic()
        last = self._statustext_last.get(text)
        if last is not None and now - last < STATUSTEXT_REPEAT_S:
            return
        self._statustext_last[text] = now
        if len(self._statustext_last) > 1000:
            self._statustext_last = {k: t for k, t in self._statustext_last.items() if now - t < STATUSTEXT_REPEAT_S}
        raw = text.encode("ascii", errors="replace")
        sev = SEVERITY.get(severity, d.MAV_SEVERITY_INFO)
        if len(raw) < 50:
            chunks = [(0, raw)]
        else:  # MAVLink 2 chunked STATUSTEXT: same id, chunk_seq 0.., the last chunk shorter than 50
            self._statustext_id = self._statustext_id % 65535 + 1
            pieces = [raw[i : i + 50] for i in range(0, len(raw), 50)]
            if len(pieces[-1]) == 50:
                pieces.append(b"")
            chunks = [(self._statustext_id, p) for p in pieces]
        for seq, (sid, piece) in enumerate(chunks):
            msg = d.MAVLink_statustext_message(sev, piece, sid, seq)
            for link in self.links:
                link.send(msg)
