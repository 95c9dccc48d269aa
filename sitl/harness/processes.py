"""Child processes for the harnesses, and the loopback ports they talk on.

What the real-firmware runners (:mod:`sitl.harness.ardupilot`, :mod:`sitl.harness.px4`) and
the loopback harness share:

- :func:`free_udp_ports`: UDP ports on 127.0.0.1 that were free a moment ago (the one helper
  every harness, test and bench uses), :func:`port_is_free` and :func:`first_free` (the
  first instance number whose ports and files are free);
- :class:`Child`: a process in its own session whose output a reader thread copies, line by
  line, into its log file; :meth:`Child.wait_line` waits for a line as it arrives (no polling
  of the file), :meth:`Child.stop` signals the whole process group, then SIGKILLs it;
  :class:`Processes`: named children, all stopped on :meth:`Processes.close`;
- :class:`ControlPort`: JSON requests on a simulator's UDP control port (``--control``);
- :class:`Daemon`: ``failsafe run`` as a child, with its JSON event log.

Every failure raises the caller's error class (``error=``, a :class:`ProcessError`).
"""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


class ProcessError(RuntimeError):
    """A child process did not start, answer or say what was waited for."""


# ---- ports and instances ---------------------------------------------------------------------


def free_udp_ports(n: int) -> list[int]:
    """``n`` distinct UDP ports on 127.0.0.1 that were free a moment ago (all held at once while
    picking, so that the kernel cannot hand out the same one twice)."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def port_is_free(kind: int, port: int) -> bool:
    """True when ``port`` (``kind``: socket.SOCK_DGRAM or SOCK_STREAM) can be bound on 127.0.0.1 now."""
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def first_free(lo: int, hi: int, is_free, what: str, error: type[Exception] = ProcessError) -> int:
    """The first ``n`` in ``lo..hi-1`` for which ``is_free(n)``; ``what`` names the search in the error."""
    for n in range(lo, hi):
        if is_free(n):
            return n
    raise error(f"no free {what} in {lo}..{hi - 1}")


# ---- child processes -------------------------------------------------------------------------


def log_tails(paths, tail: int = 3000) -> str:
    """The last ``tail`` characters of each of the log files that exist, each after a ``--- <name>`` line."""
    return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-tail:]}" for p in map(Path, paths) if p.exists())


class Child:
    """``argv`` in its own session (so :meth:`stop` reaches everything it starts), stdin closed;
    its stdout and stderr (``stderr_only``: stderr alone, stdout discarded) go line by line into
    ``log_path`` and :attr:`lines`.  ``cwd``: the repository (None: this process's); ``env``: this
    process's environment with PYTHONUNBUFFERED=1 unless given.  ``on_exit()`` is called when its
    output ends (it exited)."""

    def __init__(self, name: str, argv: list[str], log_path: Path, *, cwd: Path | None = ROOT, env: dict | None = None,
                 stderr_only: bool = False, error: type[Exception] = ProcessError, on_exit=None):  # fmt: skip
        self.name = name
        self.log_path = Path(log_path)
        self.error = error
        self.lines: list[str] = []
        self.ended = False
        self._on_exit = on_exit
        self._cond = threading.Condition()
        self._log = self.log_path.open("w")
        pipe = (
            dict(stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            if stderr_only
            else dict(stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        )
        try:
            self.proc = subprocess.Popen(argv, cwd=cwd, env=dict(os.environ, PYTHONUNBUFFERED="1") if env is None else env,
                                         stdin=subprocess.DEVNULL, text=True, errors="replace", start_new_session=True, **pipe)  # fmt: skip
        except BaseException:
            self._log.close()
            raise
        self._reader = threading.Thread(target=self._read, name=f"{name} output", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        out = self.proc.stderr if self.proc.stdout is None else self.proc.stdout
        try:
            for line in out:
                self._log.write(line)
                self._log.flush()
                with self._cond:
                    self._take(line)
                    self._cond.notify_all()
        finally:
            self._log.close()
            with self._cond:
                self.ended = True
                self._cond.notify_all()
            if self._on_exit is not None:
                self._on_exit()

    def _take(self, line: str) -> None:
        """One line of output (called with the lock held)."""
        self.lines.append(line)

    def running(self) -> bool:
        return self.proc.poll() is None

    def wait_for(self, ready, timeout_s: float, what: str):
        """Wait, as the output arrives, until ``ready()`` returns something truthy (checked with the
        lock held); raises when the output ends first or after ``timeout_s``."""
        with self._cond:
            self._cond.wait_for(lambda: ready() or self.ended, timeout_s)
            hit = ready()
            if hit:
                return hit
            tail = "".join(self.lines)[-2000:]
            if self.ended:
                raise self.error(f"{self.name} exited ({self.proc.poll()}) before {what}: {tail}")
            raise self.error(f"no {what} within {timeout_s:g} s: {tail}")

    def wait_line(self, pattern: str, timeout_s: float) -> re.Match:
        """The first line of output that matches ``pattern``, as soon as it arrives."""
        rx = re.compile(pattern)
        seen = [0]

        def match():
            for i in range(seen[0], len(self.lines)):
                m = rx.search(self.lines[i])
                if m:
                    return m
            seen[0] = len(self.lines)
            return None

        return self.wait_for(match, timeout_s, f"{pattern!r} in {self.log_path}")

    def stop(self, sig: int = signal.SIGTERM, grace_s: float = 5.0) -> int | None:
        """``sig`` to the process group, then SIGKILL if it has not exited within ``grace_s``;
        its exit status (None if even SIGKILL did not end it within 5 s)."""
        for s, wait_s in ((sig, grace_s), (signal.SIGKILL, 5.0)):
            if self.proc.poll() is not None:
                break
            try:
                os.killpg(self.proc.pid, s)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(timeout=wait_s)
            except subprocess.TimeoutExpired:
                continue
        self._reader.join(timeout=2.0)
        return self.proc.poll()


class Processes:
    """Named child processes (:class:`Child`, in this process's folder and environment), stopped
    by name; :meth:`close` leaves none of them behind."""

    def __init__(self):
        self.children: list[Child] = []

    def start(self, name: str, argv: list[str], log_path: Path) -> subprocess.Popen:
        child = Child(name, argv, log_path, cwd=None, env=dict(os.environ))
        self.children.append(child)
        return child.proc

    def stop(self, name: str, timeout_s: float = 10.0) -> None:
        """SIGTERM to the processes called ``name``, SIGKILL after ``timeout_s``."""
        for c in self.children:
            if c.name == name:
                c.stop(grace_s=timeout_s)

    def close(self) -> None:
        for c in reversed(self.children):
            c.stop(grace_s=5.0)


class ControlPort:
    """Requests (JSON) and their replies on a simulator's UDP control port; ``what`` names the simulator."""

    def __init__(self, port: int, what: str, error: type[Exception] = ProcessError):
        self.what = what
        self.error = error
        self._lock = threading.Lock()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.connect(("127.0.0.1", port))

    def request(self, req: dict, timeout_s: float = 5.0) -> dict:
        with self._lock:
            self.sock.settimeout(timeout_s)
            self.sock.send(json.dumps(req).encode())
            reply = json.loads(self.sock.recv(1 << 20))
        if "error" in reply:
            raise self.error(f"{self.what} refused {req}: {reply['error']}")
        return reply

    def repair_motors(self) -> None:
        """Every motor running again at its file's thrust (the simulator's ``motor`` request, motors 1..4)."""
        for m in range(1, 5):
            self.request({"cmd": "motor", "motor": m, "failed": False})
            self.request({"cmd": "motor", "motor": m, "thrust_scale": 1.0})

    def close(self) -> None:
        self.sock.close()


class Daemon(Child):
    """``failsafe run`` as a child process on ``udpin://127.0.0.1:port`` (``args``: the autopilot
    and its options), logging JSON events to stderr (``failsafe-<name>.log`` in ``work_dir``) and
    its tlog to ``failsafe-<name>.tlog``.  Each event is stamped with the monotonic ns of its own
    ``ts`` (the daemon's wall clock, 1 ms resolution, mapped through this process's offset between
    the two clocks): the pipe delivers lines late under load, the daemon's stamp does not."""

    def __init__(self, port: int, args: list[str], *, config: Path, work_dir: Path, name: str,
                 error: type[Exception] = ProcessError):  # fmt: skip
        self.events: list[tuple[int, dict]] = []
        self._offset_s = time.time() - time.monotonic()
        self.tlog = Path(work_dir) / f"failsafe-{name}.tlog"
        self.stderr_path = Path(work_dir) / f"failsafe-{name}.log"
        cmd = [sys.executable, "-m", "failsafe", "run", "--config", str(config), "--connect", f"udpin://127.0.0.1:{port}",
               *args, "--log-format", "json", "--tlog", str(self.tlog), "--name", name]  # fmt: skip
        super().__init__(f"failsafe run {name}", cmd, self.stderr_path, stderr_only=True, error=error)

    def _take(self, line: str) -> None:
        super()._take(line)
        now = time.monotonic_ns()
        try:
            ev = json.loads(line)
            stamp = dt.datetime.fromisoformat(ev["ts"].replace("Z", "+00:00")).timestamp() + 0.0005  # mid-millisecond
            now = min(now, int((stamp - self._offset_s) * 1e9))
        except (ValueError, KeyError, TypeError):
            return
        self.events.append((now, ev))

    def first(self, name: str) -> tuple[int, dict] | None:
        with self._cond:
            return self._first(name)

    def _first(self, name: str) -> tuple[int, dict] | None:
        return next(((t, e) for t, e in self.events if e.get("event") == name), None)

    def wait(self, name: str, timeout_s: float) -> tuple[int, dict]:
        """The first event ``name`` (with its monotonic ns), waiting for it up to ``timeout_s``."""
        try:
            return self.wait_for(lambda: self._first(name), timeout_s, f"'{name}'")
        except self.error:
            if self.ended:
                raise self.error(f"failsafe run exited ({self.proc.poll()}) before '{name}'") from None
            raise self.error(
                f"no daemon event '{name}' within {timeout_s:g} s; last {[e.get('event') for _, e in self.events[-8:]]}"
            ) from None

    def stop(self, sig: int = signal.SIGTERM, grace_s: float = 10.0) -> int | None:
        return super().stop(sig, grace_s)
