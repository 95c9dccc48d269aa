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
