"""What survives a daemon restart: a small state file, written atomically, and the fast path.

While the daemon flies the vehicle (ENGAGING, LANDING, TOUCHDOWN) it keeps a JSON state
file up to date (every ``REFRESH_S`` and at every phase change), written to a temporary
file, fsynced and renamed over the old one, so a reader sees the old or the new file,
never half of one.  It holds:

* the phase, the failed motor and the motors that are off;
* the landing site of the plan (``site_ned_m``), once planned;
* the hover thrust the loop was designed for (``hover_thrust_scale``, failsafe/core/learning.py): the restarted
  daemon designs for it again (one outside ``learning.scale_range`` is refused and logged);
* the vehicle's address (``peer``) and a ready-encoded SET_ACTUATOR_CONTROL_TARGET with
  the *bridge* command for the failed motor: both running rotors equal at
  ``resume.bridge_thrust_fraction`` of the weight (1.0 shipped: it holds altitude over the
  restart; the stale-telemetry command, ``safe_descent_thrust_fraction``, descends).

A clean end of the landing (DONE, ABORTED, a handed-back stop) deletes it.  So after a
crash (``kill -9``, an exception, the watchdog) a state file younger than
``max_age_s`` means: the vehicle was being flown by us a moment ago.  The restarted
daemon then, before it imports anything heavy (pymavlink's dialect, numpy: about
1 s on a Raspberry Pi class CPU and more on a loaded one), binds its port and streams the
saved bridge frame to the saved address every 10 ms from a thread, so the vehicle's
override timeout (COM_OF_LOSS_T) does not run out while it starts.  The full daemon then
detects the failure again from telemetry alone (ESC flags, asked for at once), plans from
the measured state and takes over.

What is *not* persisted: the plan's timeline and the controller's integrators (the new
plan starts from the state at takeover), the detector's evidence (it is measured again),
the counters and the flight log (a new .tlog).  The fast path is skipped when MAVLink
signing is on (a replayed signed frame would be refused: its timestamp is old).

This module uses the standard library only: it runs before the heavy imports.
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from pathlib import Path

STATE_VERSION = 1
REFRESH_S = 0.5  # wall: how often the state file is rewritten while the daemon flies


def write_state(path: str | Path, data: dict, fsync: bool = True) -> None:
    """Write ``data`` (plus version and wall time) atomically: temporary file, rename (and fsync
    first when ``fsync``: the refreshes skip it, a process crash keeps the page cache anyway)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = {"version": STATE_VERSION, "written_unix_s": time.time(), **data}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with tmp.open("w") as fh:
        json.dump(body, fh)
        if fsync:
            fh.flush()
            os.fsync(fh.fileno())
    os.replace(tmp, path)


def clear_state(path: str | Path) -> None:
    Path(path).unlink(missing_ok=True)


def read_state(path: str | Path, max_age_s: float) -> tuple[dict | None, str]:
    """(the state, "") when a valid state file younger than ``max_age_s`` exists, else (None, why not)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return None, "no state file"
    except (OSError, ValueError) as exc:
        return None, f"unreadable state file: {exc}"
    if not isinstance(data, dict) or data.get("version") != STATE_VERSION:
        return None, "state file of another version"
    age = time.time() - float(data.get("written_unix_s", 0.0))
    if not 0.0 <= age <= max_age_s:
        return None, f"state file {age:.1f} s old (resumes only within {max_age_s:g} s)"
    try:
        host, port = data["peer"]
        bytes.fromhex(data["safe_override_hex"])
        int(port)
        str(host)
    except (KeyError, TypeError, ValueError):
        return None, "state file without a usable peer or override frame"
    data["age_s"] = age
    return data, ""


def raw_resume_settings(config_path: str | Path) -> tuple[Path, float, str, int, bool] | None:
    """(state file, max age, listen host, listen port, signing on) read from the daemon's config
    with tomllib alone: the strict loader imports the controllers, which is what must wait.
    None when the config has no usable [resume] table (the strict load reports the error)."""
    import tomllib

    try:
        from failsafe.model.resources import resolve

        raw = tomllib.loads(resolve(config_path).read_text())
        r, ln = raw["resume"], raw["link"]
        return (Path(r["state_file"]).resolve(), float(r["max_age_s"]), str(ln["listen_host"]),  # relative: to the working directory
                int(ln["listen_port"]), bool(ln.get("signing_key_hex")))  # fmt: skip
    except (OSError, ValueError, KeyError, TypeError):
        return None


def bind_listen(host: str, port: int) -> socket.socket | None:
    """The daemon's listen socket, bound now (no SO_REUSEADDR); None if that fails (the
    service then binds it itself and reports the error)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        return None
    sock.setblocking(False)
    return sock


def process_age_s() -> float | None:
    """Seconds since this process started (Linux /proc, 10 ms resolution): exec-to-X figures."""
    try:
        stat = Path("/proc/self/stat").read_text()
        start_ticks = int(stat.rsplit(")", 1)[1].split()[19])
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


class FastPath:
    """Streams the saved bridge frame from ``sock`` until :meth:`stop` (from a thread)."""

    def __init__(self, sock: socket.socket, frame: bytes, peer: tuple[str, int], period_s: float = 0.01):
        self.sock, self.frame, self.peer, self.period_s = sock, frame, (str(peer[0]), int(peer[1])), period_s
        self.sent = 0
        self.first_sent_monotonic: float | None = None
        self.first_sent_unix_s: float | None = None
        self.first_sent_since_exec_s: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="resume-fast-path", daemon=True)

    def start(self) -> FastPath:
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.sock.sendto(self.frame, self.peer)
                self.sent += 1
                if self.first_sent_monotonic is None:
                    self.first_sent_monotonic = time.monotonic()
                    self.first_sent_unix_s = time.time()
                    self.first_sent_since_exec_s = process_age_s()
            except OSError:
                pass  # e.g. ICMP unreachable while the vehicle's port is not there: try again
            self._stop.wait(self.period_s)

    def stop(self) -> int:
        self._stop.set()
        self._thread.join(1.0)
        return self.sent
