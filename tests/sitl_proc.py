"""Start the real ``sitl run`` process for tests: log capture, teardown (free loopback ports:
:func:`sitl.harness.processes.free_udp_ports`).

Nothing here fakes the vehicle: it is the real console entry point in a subprocess,
talking MAVLink 2 over loopback UDP.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from failsafe.model.resources import data_dir

SITL_DATA = data_dir("sitl")

ROOT = Path(__file__).resolve().parents[1]
SITL_CONFIG = SITL_DATA / "sitl.toml"
READY = re.compile(r"ready: onboard bind ([\d.]+):(\d+) remote ([\d.]+):(\d+); gcs bind ([\d.]+):(\d+) remote ([\d.]+):(\d+)")


def ideal_config(tmp_path: Path, *, noise: bool = True) -> Path:
    """sitl/data/sitl.toml made ideal for exact checks: no rpm noise and no output, estimator or
    ESC telemetry latency (the shipped file has realistic ones); no sensor noise either
    unless ``noise``."""
    import tomllib

    import tomli_w

    from failsafe.model.resources import resolve

    cfg = tomllib.loads(SITL_CONFIG.read_text())
    cfg["vehicle"]["airframe"] = str(resolve(cfg["vehicle"]["airframe"], SITL_CONFIG.parent))
    cfg["vehicle"]["output_latency_s"] = 0.0
    cfg["estimator"] = {"attitude_latency_s": 0.0, "position_latency_s": 0.0}
    cfg["esc"]["telemetry_latency_s"] = 0.0
    cfg["esc"]["rpm_noise_sd_rpm"] = 0.0
    if not noise:
        cfg["noise"] = {k: 0.0 for k in cfg["noise"]}
    path = tmp_path / "sitl_ideal.toml"
    path.write_text(tomli_w.dumps(cfg))
    return path


class SitlProcess:
    """``sitl run`` in a subprocess; ``stop()`` (SIGTERM, then SIGKILL) always leaves no process behind."""

    def __init__(self, *args: str, onboard_remote: int, gcs_remote: int, config: Path = SITL_CONFIG):
        self.cmd = [
            sys.executable,
            "-m",
            "sitl",
            "run",
            "--config",
            str(config),
            "--onboard-bind",
            "127.0.0.1:0",
            "--gcs-bind",
            "127.0.0.1:0",
            "--onboard-remote",
            f"127.0.0.1:{onboard_remote}",
            "--gcs-remote",
            f"127.0.0.1:{gcs_remote}",
            *args,
        ]
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self.proc: subprocess.Popen | None = None
        self.onboard_port = self.gcs_port = 0
        self.returncode: int | None = None

    def start(self, timeout: float = 30.0) -> SitlProcess:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            self.cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True
        )
        threading.Thread(target=self._reader, daemon=True).start()
        m = self.wait_for(READY, timeout)
        self.onboard_port, self.gcs_port = int(m.group(2)), int(m.group(6))
        return self

    def _reader(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_for(self, pattern, timeout: float, start: int = 0):
        """The first match of ``pattern`` in the log lines from index ``start`` on, waiting up to ``timeout`` s."""
        rx = re.compile(pattern) if isinstance(pattern, str) else pattern
        deadline = time.monotonic() + timeout
        i = start
        with self._cond:
            while True:
                while i < len(self.lines):
                    m = rx.search(self.lines[i])
                    if m:
                        return m
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc is not None and self.proc.poll() is not None and i >= len(self.lines)):
                    tail = "\n".join(self.lines[-30:])
                    raise AssertionError(f"no log line matching {rx.pattern!r} within {timeout} s; log tail:\n{tail}")
                self._cond.wait(min(left, 0.1))

    def log_text(self) -> str:
        with self._cond:
            return "\n".join(self.lines)

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM and wait; SIGKILL the process group if it does not stop in time."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
        self.returncode = p.returncode
        return self.returncode

    def __enter__(self) -> SitlProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


class MavClient:
    """A plain pymavlink (generated-dialect) peer on its own UDP socket."""

    def __init__(self, system_id: int = 245, component_id: int = 190):
        from failsafe.mavlink import dialect, new_encoder, new_parser

        self.d = dialect
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.enc = new_encoder(system_id, component_id)
        self.parser = new_parser()
        self.target: tuple[str, int] | None = None
        self.system_id, self.component_id = system_id, component_id

    def connect(self, port: int) -> MavClient:
        self.target = ("127.0.0.1", port)
        return self

    def send(self, msg, drain: bool = False) -> None:
        """Send ``msg``; ``drain`` first empties the receive buffer so that the reply is not dropped."""
        if drain:
            self.drain()
        buf = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256
        self.sock.sendto(buf, self.target)

    def send_raw(self, data: bytes, port: int | None = None) -> None:
        self.sock.sendto(data, ("127.0.0.1", port) if port else self.target)

    def heartbeat(self) -> None:
        d = self.d
        self.send(
            d.MAVLink_heartbeat_message(d.MAV_TYPE_ONBOARD_CONTROLLER, d.MAV_AUTOPILOT_INVALID, 0, 0, d.MAV_STATE_ACTIVE, 3)
        )

    def recv(self, timeout: float):
        """Messages of the next datagram (or [] on timeout)."""
        from failsafe.mavlink import parse_datagram

        self.sock.settimeout(max(timeout, 1e-4))
        try:
            data, _ = self.sock.recvfrom(65535)
        except TimeoutError:
            return []
        return parse_datagram(self.parser, data).messages

    def drain(self) -> None:
        self.sock.setblocking(False)
        try:
            while True:
                self.sock.recvfrom(65535)
        except BlockingIOError:
            pass
        finally:
            self.sock.setblocking(True)

    def collect(self, seconds: float) -> list:
        out = []
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            out.extend(self.recv(left))
        return out

    def wait(self, mtype: str, pred=lambda m: True, timeout: float = 5.0, seen: list | None = None):
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            batch = self.recv(left)
            if seen is not None:
                seen += batch  # the whole batch: what came with the match must not be lost
            for m in batch:
                if m.get_type() == mtype and pred(m):
                    return m
        raise AssertionError(f"no {mtype} matching the condition within {timeout} s")

    def command(self, command: int, *params: float, timeout: float = 3.0, seen: list | None = None):
        p = list(params) + [0.0] * (7 - len(params))
        self.drain()  # a full receive buffer would drop the ACK
        self.send(self.d.MAVLink_command_long_message(1, 1, command, 0, *p))
        return self.wait("COMMAND_ACK", lambda m: m.command == command, timeout, seen)

    def close(self) -> None:
        self.sock.close()


def statustexts(msgs) -> list[str]:
    """STATUSTEXT texts in ``msgs``, with MAVLink 2 chunks (same nonzero id) joined."""
    out: list[str] = []
    chunks: dict[int, list] = {}
    for m in msgs:
        if m.get_type() != "STATUSTEXT":
            continue
        if m.id == 0:
            out.append(m.text)
            continue
        parts = chunks.setdefault(m.id, [])
        parts.append((m.chunk_seq, m.text))
        if len(m.text) < 50:
            out.append("".join(t for _, t in sorted(parts)))
            del chunks[m.id]
    return out
