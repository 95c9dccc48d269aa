"""Real ArduCopter SITL on our JSON physics: the two processes.

:class:`ArduPilotSitl` starts ``sitl ardupilot-json`` (our physics, with a UDP control port)
and ``arducopter --model JSON:127.0.0.1`` in a scratch working directory (``eeprom.bin``,
``logs/`` and Lua ``scripts/`` live there), with MAVLink on loopback only:

  SERIAL0 ``udpclient:127.0.0.1:<gcs port>``        the ground station (:class:`sitl.harness.ardupilot_gcs.Gcs`)
  SERIAL1 ``udpclient:127.0.0.1:<companion port>``  the companion computer (the failsafe daemon)
  SERIAL2 ``udpclient:127.0.0.1:<spare port>``      unused (SITL would otherwise listen on TCP 5762+)

A ``udpclient`` socket is connected to its peer, so it takes datagrams from that loopback
address only.  The parameters are ArduPilot's ``copter.parm`` (beside the binary), then
``sitl/data/ardupilot/birotor_quad.parm``, then the run's extra parameters.

What is flown on it, and how it is judged: :mod:`sitl.harness.ardupilot_flights`.
"""

from __future__ import annotations

import os
import shutil
import socket
import sys
import tempfile
from pathlib import Path

from failsafe.model.resources import data_file
from sitl.harness.processes import ROOT, Child, ControlPort, ProcessError, first_free, free_udp_ports, log_tails, port_is_free

PARM = data_file("sitl", "ardupilot", "birotor_quad.parm")
SCRIPT = data_file("failsafe", "ardupilot", "birotor_failsafe.lua")
BUILD_HINT = (
    "ArduCopter SITL binary not found: set $ARDUPILOT_SITL to an `arducopter` SITL build or put it at "
    "<repo>/../shared/ardupilot/bin/arducopter (build: ArduPilot commit 90700977, `./waf configure --board sitl "
    "--no-submodule-update && ./waf copter`, see ../shared/ardupilot/BUILD.md)"
)


class ArduPilotError(ProcessError):
    pass


def find_arducopter() -> Path | None:
    """``$ARDUPILOT_SITL``, else ``<repo>/../shared/ardupilot/bin/arducopter``; None when neither is a file."""
    env = os.environ.get("ARDUPILOT_SITL")
    cands = [Path(env)] if env else []
    cands.append(ROOT.parent / "shared" / "ardupilot" / "bin" / "arducopter")
    for c in cands:
        if c.is_file():
            return c.resolve()
    return None


def executable(binary: Path) -> Path:
    """``binary`` itself, or an executable copy of it in the temp folder when a copy lost its mode bits."""
    if os.access(binary, os.X_OK):
        return binary
    st = binary.stat()
    copy = Path(tempfile.gettempdir()) / f"arducopter-exec-{st.st_size}-{int(st.st_mtime)}" / binary.name
    if not copy.exists():
        copy.parent.mkdir(parents=True, exist_ok=True)
        tmp = copy.with_suffix(".part")
        shutil.copyfile(binary, tmp)
        tmp.chmod(0o755)
        tmp.replace(copy)
    return copy


def copter_parm_for(binary: Path) -> Path:
    """ArduPilot's Tools/autotest/default_params/copter.parm: beside bin/ (shared/ardupilot/copter.parm)."""
    for c in (binary.parent.parent / "copter.parm", binary.parent / "copter.parm"):
        if c.is_file():
            return c
    raise ArduPilotError(f"copter.parm not found beside {binary} (expected {binary.parent.parent / 'copter.parm'})")


def free_instance(lo: int = 1, hi: int = 40) -> int:
    """An ArduPilot instance N whose JSON port 9002 + 10 N is free on loopback now."""
    return first_free(
        lo, hi, lambda n: port_is_free(socket.SOCK_DGRAM, 9002 + 10 * n), "JSON port 9002 + 10 N for N", ArduPilotError
    )


class ArduPilotSitl:
    """``sitl ardupilot-json`` + ``arducopter`` as real processes; :meth:`stop` always leaves none behind."""

    def __init__(
        self,
        binary: Path,
        *,
        work_dir: Path | None = None,
        instance: int | None = None,
        speedup: float = 1.0,
        params: dict[str, float] | None = None,
        scripts: tuple[Path, ...] = (),
        backend_args: tuple[str, ...] = (),
        home: tuple[float, float, float, float] | None = None,
    ):
        self.binary = Path(binary)
        self.copter_parm = copter_parm_for(self.binary)
        self._own_dir = work_dir is None
        self.work_dir = Path(tempfile.mkdtemp(prefix="arducopter-")) if work_dir is None else Path(work_dir)
        self.instance = free_instance() if instance is None else instance
        self.speedup = speedup
        self.params = dict(params or {})
        self.scripts = tuple(Path(s) for s in scripts)
        self.backend_args = tuple(backend_args)
        self.home = home
        self.gcs_port, self.companion_port, self.spare_port, self.control_port = free_udp_ports(4)
        self.backend: Child | None = None
        self.autopilot: Child | None = None
        self.control: ControlPort | None = None  # the simulator's control port, once started

    # ---- processes ------------------------------------------------------------------------

    def start(self, timeout_s: float = 30.0) -> ArduPilotSitl:
        wd = self.work_dir
        wd.mkdir(parents=True, exist_ok=True)
        if self.scripts:
            (wd / "scripts").mkdir(exist_ok=True)
            for s in self.scripts:
                shutil.copy(s, wd / "scripts" / s.name)
        extra = wd / "run.parm"
        extra.write_text("".join(f"{k} {v}\n" for k, v in self.params.items()))
        if self.home is None:
            from sitl.backends.ardupilot_json import load_backend_config

            v = load_backend_config().load_sitl().vehicle
            self.home = (v.origin_lat_deg, v.origin_lon_deg, v.origin_alt_amsl_m, 0.0)
        backend = [
            sys.executable, "-m", "sitl", "ardupilot-json",
            "--instance", str(self.instance), "--control", f"127.0.0.1:{self.control_port}", *self.backend_args,
        ]  # fmt: skip
        self.backend = Child("sitl ardupilot-json", backend, wd / "backend.log", error=ArduPilotError)
        self.backend.wait_line(r"ready: json bind", timeout_s)
        self.control = ControlPort(self.control_port, "backend", ArduPilotError)
        lat, lon, alt, yaw = self.home
        cmd = [
            str(executable(self.binary)), "--wipe", "--model", "JSON:127.0.0.1", "--speedup", f"{self.speedup:g}", "-I", str(self.instance),
            "--home", f"{lat},{lon},{alt},{yaw}",
            "--defaults", f"{self.copter_parm},{PARM},{extra}",
            "--serial0", f"udpclient:127.0.0.1:{self.gcs_port}",
            "--serial1", f"udpclient:127.0.0.1:{self.companion_port}",
            "--serial2", f"udpclient:127.0.0.1:{self.spare_port}",
        ]  # fmt: skip
        self.autopilot = Child("arducopter", cmd, wd / "arducopter.log", cwd=wd, error=ArduPilotError)
        return self

    def stop(self) -> None:
        # ArduPilot first: without its physics it blocks in the JSON receive and ignores SIGTERM's flag
        for p, grace_s in ((self.autopilot, 3.0), (self.backend, 5.0)):
            if p is not None:
                p.stop(grace_s=grace_s)
        if self.control is not None:
            self.control.close()
            self.control = None
        if self._own_dir:
            shutil.rmtree(self.work_dir, ignore_errors=True)

    def __enter__(self) -> ArduPilotSitl:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def logs(self, tail: int = 3000) -> str:
        return log_tails((self.work_dir / name for name in ("backend.log", "arducopter.log")), tail)

    # ---- the backend's control port ----------------------------------------------------------

    def backend_request(self, req: dict, timeout_s: float = 5.0) -> dict:
        assert self.control is not None, "start() first"
        return self.control.request(req, timeout_s)

    def truth(self) -> dict:
        return self.backend_request({"cmd": "status"})
