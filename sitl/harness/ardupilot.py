"""Real ArduCopter SITL on our JSON physics: start both processes, fly through pymavlink.

:class:`ArduPilotSitl` starts ``sitl ardupilot-json`` (our physics, with a UDP control port)
and ``arducopter --model JSON:127.0.0.1`` in a scratch working directory (``eeprom.bin``,
``logs/`` and Lua ``scripts/`` live there), with MAVLink on loopback only:

  SERIAL0 ``udpclient:127.0.0.1:<gcs port>``        the ground station (this module's :class:`Gcs`)
  SERIAL1 ``udpclient:127.0.0.1:<companion port>``  the companion computer (the failsafe daemon)
  SERIAL2 ``udpclient:127.0.0.1:<spare port>``      unused (SITL would otherwise listen on TCP 5762+)

A ``udpclient`` socket is connected to its peer, so it takes datagrams from that loopback
address only.  The parameters are ArduPilot's ``copter.parm`` (beside the binary), then
``sitl/data/ardupilot/birotor_quad.parm``, then the run's extra parameters.

``sitl ardupilot-fly`` is the healthy demo: EKF/GPS, arm, GUIDED takeoff to 5 m, LOITER hold,
a GUIDED 10 m move, and the figures from the physics' true state.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from failsafe.model.resources import data_file
from sitl.harness.processes import free_udp_ports

ROOT = Path(__file__).resolve().parents[2]
PARM = data_file("sitl", "ardupilot", "birotor_quad.parm")
SCRIPT = data_file("failsafe", "ardupilot", "birotor_failsafe.lua")
BUILD_HINT = (
    "ArduCopter SITL binary not found: set $ARDUPILOT_SITL to an `arducopter` SITL build or put it at "
    "<repo>/../shared/ardupilot/bin/arducopter (build: ArduPilot commit 90700977, `./waf configure --board sitl "
    "--no-submodule-update && ./waf copter`, see ../shared/ardupilot/BUILD.md)"
)
COPTER_MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9}
GCS_SYSID = 255  # ArduPilot's MAV_GCS_SYSID default: RC overrides are taken from this system only


class ArduPilotError(RuntimeError):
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
    for n in range(lo, hi):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", 9002 + 10 * n))
            except OSError:
                continue
            return n
    raise ArduPilotError(f"no free JSON port 9002 + 10 N for N in {lo}..{hi - 1}")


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
        self.backend: subprocess.Popen | None = None
        self.autopilot: subprocess.Popen | None = None
        self._ctrl: socket.socket | None = None
        self._ctrl_lock = threading.Lock()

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
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self._backend_log = open(wd / "backend.log", "w")  # noqa: SIM115 - closed in stop()
        self.backend = subprocess.Popen(
            [
                sys.executable, "-m", "sitl", "ardupilot-json",
                "--instance", str(self.instance), "--control", f"127.0.0.1:{self.control_port}",
                *self.backend_args,
            ],
            cwd=ROOT, stdout=self._backend_log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
        )  # fmt: skip
        self._wait_log(wd / "backend.log", r"ready: json bind", timeout_s, self.backend)
        self._ctrl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._ctrl.bind(("127.0.0.1", 0))
        self._ctrl.connect(("127.0.0.1", self.control_port))
        lat, lon, alt, yaw = self.home
        cmd = [
            str(executable(self.binary)), "--wipe", "--model", "JSON:127.0.0.1", "--speedup", f"{self.speedup:g}", "-I", str(self.instance),
            "--home", f"{lat},{lon},{alt},{yaw}",
            "--defaults", f"{self.copter_parm},{PARM},{extra}",
            "--serial0", f"udpclient:127.0.0.1:{self.gcs_port}",
            "--serial1", f"udpclient:127.0.0.1:{self.companion_port}",
            "--serial2", f"udpclient:127.0.0.1:{self.spare_port}",
        ]  # fmt: skip
        self._ap_log = open(wd / "arducopter.log", "w")  # noqa: SIM115 - closed in stop()
        self.autopilot = subprocess.Popen(
            cmd, cwd=wd, stdout=self._ap_log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True
        )
        return self

    @staticmethod
    def _wait_log(path: Path, pattern: str, timeout_s: float, proc: subprocess.Popen) -> None:
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if rx.search(path.read_text(errors="replace")):
                return
            if proc.poll() is not None:
                raise ArduPilotError(f"{proc.args[:4]} exited with {proc.returncode}: {path.read_text()[-2000:]}")
            time.sleep(0.05)
        raise ArduPilotError(f"no {pattern!r} in {path} within {timeout_s} s")

    def stop(self) -> None:
        # ArduPilot first: without its physics it blocks in the JSON receive and ignores SIGTERM's flag
        for p, wait_s in ((self.autopilot, 3.0), (self.backend, 5.0)):
            if p is None:
                continue
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
            try:
                p.wait(timeout=wait_s)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(timeout=5)
        if self._ctrl is not None:
            self._ctrl.close()
            self._ctrl = None
        for f in ("_backend_log", "_ap_log"):
            fh = getattr(self, f, None)
            if fh is not None:
                fh.close()
        if self._own_dir:
            shutil.rmtree(self.work_dir, ignore_errors=True)

    def __enter__(self) -> ArduPilotSitl:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def logs(self, tail: int = 3000) -> str:
        out = []
        for name in ("backend.log", "arducopter.log"):
            p = self.work_dir / name
            if p.exists():
                out.append(f"--- {name}\n{p.read_text(errors='replace')[-tail:]}")
        return "\n".join(out)

    # ---- the backend's control port ----------------------------------------------------------

    def backend_request(self, req: dict, timeout_s: float = 5.0) -> dict:
        assert self._ctrl is not None, "start() first"
        with self._ctrl_lock:
            self._ctrl.settimeout(timeout_s)
            self._ctrl.send(json.dumps(req).encode())
            reply = json.loads(self._ctrl.recv(65535))
        if "error" in reply:
            raise ArduPilotError(f"backend refused {req}: {reply['error']}")
        return reply

    def truth(self) -> dict:
        return self.backend_request({"cmd": "status"})


class Gcs:
    """A pymavlink ground station on SERIAL0 (system 255): a reader thread keeps the latest
    message of each type and every STATUSTEXT; it sends a 1 Hz HEARTBEAT (ArduPilot sends
    STATUSTEXT only on channels it has heard from) and, when set, RC_CHANNELS_OVERRIDE at 10 Hz."""

    def __init__(self, port: int, *, sysid: int = GCS_SYSID, compid: int = 190):
        os.environ["MAVLINK20"] = "1"
        from pymavlink import mavutil

        self.mavutil = mavutil
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=sysid, source_component=compid, dialect="ardupilotmega"
        )
        self.mav = self.conn.mav
        self.latest: dict[str, object] = {}
        self.texts: list[tuple[float, str]] = []
        self.acks: list[object] = []
        self.params: dict[str, float] = {}
        self.named: dict[str, list[tuple[float, float]]] = {}  # NAMED_VALUE_FLOAT name -> (monotonic s, value)
        self.rc_override: list[int] | None = None
        self.target_system = 1
        self._lock = threading.Lock()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._streams_requested = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_hb = next_rc = 0.0
        while not self._stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            now = time.monotonic()
            if m is not None and m.get_type() != "BAD_DATA":
                t = m.get_type()
                with self._cond:
                    self.latest[t] = m
                    if t == "STATUSTEXT":
                        self.texts.append((now, m.text))
                    elif t == "COMMAND_ACK":
                        self.acks.append(m)
                    elif t == "NAMED_VALUE_FLOAT":
                        self.named.setdefault(m.name, []).append((now, m.value))
                    elif t == "PARAM_VALUE":
                        self.params[m.param_id] = m.param_value
                    self._cond.notify_all()
            if not getattr(self.conn, "clients", None):
                continue  # udpin: nobody to answer yet
            if not self._streams_requested:
                self.send("request_data_stream_send", self.target_system, 1, 0, 10, 1)  # all streams at 10 Hz
                self._streams_requested = True
            if now >= next_hb:
                self.send(
                    "heartbeat_send", self.mavutil.mavlink.MAV_TYPE_GCS, self.mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
                )
                next_hb = now + 1.0
            if self.rc_override is not None and now >= next_rc:
                self.send("rc_channels_override_send", self.target_system, 1, *self.rc_override)
                next_rc = now + 0.1

    def send(self, name: str, *args) -> None:
        with self._lock:
            getattr(self.mav, name)(*args)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.conn.close()

    # ---- waiting -----------------------------------------------------------------------------

    def wait(self, pred, timeout_s: float, what: str):
        """Wait until ``pred()`` returns something truthy (checked on every message)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                r = pred()
                if r:
                    return r
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ArduPilotError(f"timed out after {timeout_s:.0f} s waiting for {what}; last texts: {self.texts[-8:]}")
                self._cond.wait(min(left, 0.2))

    def wait_text(self, pattern: str, timeout_s: float, since: float = 0.0) -> str:
        rx = re.compile(pattern)
        return self.wait(
            lambda: next((t for ts, t in self.texts if ts >= since and rx.search(t)), None), timeout_s, f"STATUSTEXT {pattern!r}"
        )

    def heartbeat(self, timeout_s: float = 60.0):
        return self.wait(lambda: self.latest.get("HEARTBEAT"), timeout_s, "the autopilot's HEARTBEAT")

    def mode(self) -> int | None:
        hb = self.latest.get("HEARTBEAT")
        return None if hb is None else hb.custom_mode

    def armed(self) -> bool:
        hb = self.latest.get("HEARTBEAT")
        return bool(hb and hb.base_mode & self.mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    # ---- commands ------------------------------------------------------------------------------

    def command(self, cmd: int, *params: float, timeout_s: float = 5.0, retries: int = 3) -> int:
        """COMMAND_LONG; returns the COMMAND_ACK result (0 accepted)."""
        p = list(params) + [0.0] * (7 - len(params))
        for _ in range(retries):
            n = len(self.acks)
            self.send("command_long_send", self.target_system, 1, cmd, 0, *p)
            try:
                ack = self.wait(
                    lambda n=n: next((a for a in self.acks[n:] if a.command == cmd), None), timeout_s / retries, f"ack of {cmd}"
                )
                return ack.result
            except ArduPilotError:
                continue
        raise ArduPilotError(f"no COMMAND_ACK for command {cmd} after {retries} tries; last texts {self.texts[-8:]}")

    def set_mode(self, name: str, timeout_s: float = 5.0) -> None:
        r = self.command(self.mavutil.mavlink.MAV_CMD_DO_SET_MODE, 1, COPTER_MODES[name])
        if r != 0:
            raise ArduPilotError(f"mode {name} refused (result {r}); last texts {self.texts[-5:]}")
        self.wait(lambda: self.mode() == COPTER_MODES[name], timeout_s, f"mode {name} in HEARTBEAT")

    def arm(self, timeout_s: float = 20.0) -> None:
        """Arm, asking again once a second while the pre-arm checks still refuse (e.g. "Need Position Estimate")."""
        deadline = time.monotonic() + timeout_s
        while True:
            r = self.command(self.mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            if r == 0:
                break
            if time.monotonic() > deadline:
                raise ArduPilotError(f"arming refused (result {r}); last texts {self.texts[-5:]}")
            time.sleep(1.0)
        self.wait(self.armed, 5.0, "armed in HEARTBEAT")

    def set_param(self, name: str, value: float, timeout_s: float = 3.0) -> None:
        for _ in range(3):
            self.params.pop(name, None)
            self.send(
                "param_set_send", self.target_system, 1, name.encode(), float(value), self.mavutil.mavlink.MAV_PARAM_TYPE_REAL32
            )
            try:
                got = self.wait(lambda: name in self.params and self.params[name], timeout_s / 3, f"PARAM_VALUE {name}")
            except ArduPilotError:
                got = self.params.get(name)
            if got is not None and math.isclose(self.params.get(name, math.nan), value, rel_tol=1e-6, abs_tol=1e-6):
                return
        raise ArduPilotError(f"parameter {name} = {value} not confirmed (got {self.params.get(name)})")

    def get_param(self, name: str, timeout_s: float = 3.0) -> float:
        self.params.pop(name, None)
        self.send("param_request_read_send", self.target_system, 1, name.encode(), -1)
        return self.wait(lambda: name in self.params and (self.params[name],), timeout_s, f"PARAM_VALUE {name}")[0]

    def request_interval(self, msg_id: int, hz: float) -> None:
        self.command(self.mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

    def goto_local(self, north_m: float, east_m: float, down_m: float) -> None:
        """GUIDED position target in LOCAL_NED (relative to the EKF origin)."""
        self.send(
            "set_position_target_local_ned_send", 0, self.target_system, 1, self.mavutil.mavlink.MAV_FRAME_LOCAL_NED,
            0b0000_1111_1111_1000, north_m, east_m, down_m, 0, 0, 0, 0, 0, 0, 0, 0,
        )  # fmt: skip


def wait_ready_to_fly(gcs: Gcs, timeout_s: float = 150.0) -> float:
    """Wait for EKF3 to use GPS (ArduPilot's own STATUSTEXT) and for the pre-arm checks to pass; wall s taken."""
    t0 = time.monotonic()
    gcs.heartbeat(timeout_s)
    gcs.request_interval(33, 20.0)  # GLOBAL_POSITION_INT
    gcs.request_interval(32, 20.0)  # LOCAL_POSITION_NED
    gcs.wait_text(r"EKF3 IMU0 is using GPS", timeout_s - (time.monotonic() - t0))
    # EKF_STATUS_REPORT: attitude, horizontal/vertical velocity and position (absolute) all good
    need = 1 | 2 | 4 | 16 | 32  # EKF_ATTITUDE, VELOCITY_HORIZ, VELOCITY_VERT, POS_HORIZ_ABS, POS_VERT_ABS

    def ok():
        e = gcs.latest.get("EKF_STATUS_REPORT")
        return e is not None and (e.flags & need) == need and not e.flags & 1024  # not EKF_UNINITIALIZED

    gcs.wait(ok, max(5.0, timeout_s - (time.monotonic() - t0)), "EKF_STATUS_REPORT with position")
    return time.monotonic() - t0


def sim_wait(sitl: ArduPilotSitl, seconds: float, *, every_s: float = 0.05, sample=None) -> list[dict]:
    """Wait ``seconds`` of sim time (the backend's clock), sampling the truth every ``every_s`` wall s."""
    st = sitl.truth()
    t_end = st["sim_time_s"] + seconds
    rows = [st]
    while st["sim_time_s"] < t_end:
        time.sleep(every_s)
        st = sitl.truth()
        rows.append(st)
        if sample is not None:
            sample(st)
    return rows


def rest_down_m(sitl: ArduPilotSitl) -> float:
    return sitl.truth()["pos_ned_m"][2]


def fly_healthy(
    sitl: ArduPilotSitl, gcs: Gcs, *, alt_m: float = 5.0, hold_s: float = 10.0, move_m: float = 10.0, log=print
) -> dict:
    """The healthy acceptance flight; every figure from the physics' true state (the backend's status)."""
    out: dict = {}
    home_down = rest_down_m(sitl)
    out["ready_wall_s"] = wait_ready_to_fly(gcs)
    log(f"EKF3 uses GPS and pre-arm passes after {out['ready_wall_s']:.1f} s wall (sim {sitl.truth()['sim_time_s']:.1f} s)")
    gcs.set_mode("GUIDED")
    gcs.arm()
    r = gcs.command(gcs.mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m)
    if r != 0:
        raise ArduPilotError(f"takeoff refused (result {r}); {gcs.texts[-5:]}")
    t_take = sitl.truth()["sim_time_s"]

    def height(st):
        return home_down - st["pos_ned_m"][2]

    def wait_height():
        while True:
            st = sitl.truth()
            if abs(height(st) - alt_m) < 0.1 and abs(st["vel_ned_m_s"][2]) < 0.2:
                return st
            if st["sim_time_s"] - t_take > 30.0:
                raise ArduPilotError(f"takeoff to {alt_m} m not reached in 30 s sim (height {height(st):.2f} m)")
            time.sleep(0.05)

    wait_height()
    sim_wait(sitl, 3.0)
    log(f"at {alt_m:g} m after {sitl.truth()['sim_time_s'] - t_take:.1f} s sim; LOITER")
    gcs.rc_override = [1500, 1500, 1500, 1500, 0, 0, 0, 0]  # mid sticks: LOITER holds
    time.sleep(0.3)
    gcs.set_mode("LOITER")
    sim_wait(sitl, 1.0)
    rows = sim_wait(sitl, hold_s)
    hs = [height(s) for s in rows]
    p0 = rows[0]["pos_ned_m"]
    out["loiter_height_min_m"], out["loiter_height_max_m"] = min(hs), max(hs)
    out["loiter_max_height_error_m"] = max(abs(h - alt_m) for h in hs)
    out["loiter_max_horizontal_drift_m"] = max(math.dist(s["pos_ned_m"][:2], p0[:2]) for s in rows)
    out["loiter_samples"] = len(rows)
    log(
        f"LOITER {hold_s:g} s: height {out['loiter_height_min_m']:.3f}..{out['loiter_height_max_m']:.3f} m "
        f"(max error {out['loiter_max_height_error_m']:.3f} m), horizontal drift {out['loiter_max_horizontal_drift_m']:.3f} m"
    )
    gcs.set_mode("GUIDED")
    start = sitl.truth()["pos_ned_m"]
    target = (start[0] + move_m, start[1], -alt_m)
    gcs.goto_local(*target)
    t_move = sitl.truth()["sim_time_s"]

    def err(st):
        p = st["pos_ned_m"]
        return math.dist((p[0], p[1], height(st)), (target[0], target[1], alt_m))

    while True:
        st = sitl.truth()
        if err(st) < 0.5 and math.hypot(*st["vel_ned_m_s"][:2]) < 0.1:
            break
        if st["sim_time_s"] - t_move > 30.0:
            raise ArduPilotError(f"GUIDED move not arrived in 30 s sim (error {err(st):.2f} m)")
        time.sleep(0.05)
    out["move_arrival_s"] = st["sim_time_s"] - t_move
    rows = sim_wait(sitl, 3.0)
    out["move_final_error_m"] = err(rows[-1])
    out["move_max_error_after_arrival_m"] = max(err(s) for s in rows)
    log(
        f"GUIDED {move_m:g} m move: arrived (< 0.5 m, < 0.1 m/s) after {out['move_arrival_s']:.1f} s sim; "
        f"error over the next 3 s <= {out['move_max_error_after_arrival_m']:.3f} m"
    )
    st = sitl.truth()
    out["sim_time_s"] = st["sim_time_s"]
    out["wall_frames_per_s"] = st.get("wall_frames_per_s")
    out["touchdowns"] = st["touchdowns"]
    return out


# ---- the failsafe daemon against the real ArduCopter ---------------------------------------

DAEMON_CONFIG = data_file("failsafe", "failsafe_ardupilot.toml")


class Daemon:
    """``failsafe run --autopilot ardupilot`` as a real process on the companion port (SERIAL1);
    a thread reads its JSON event log.  Each event is stamped with the monotonic ns of its own
    ``ts`` (the daemon's wall clock, 1 ms resolution, mapped through this process's offset between
    the two clocks): the pipe delivers lines late under load, the daemon's stamp does not."""

    def __init__(self, port: int, *, config: Path = DAEMON_CONFIG, work_dir: Path, name: str = "ardupilot"):
        self.events: list[tuple[int, dict]] = []
        self._offset_s = time.time() - time.monotonic()
        self._cond = threading.Condition()
        self.tlog = Path(work_dir) / f"failsafe-{name}.tlog"
        self.stderr_path = Path(work_dir) / f"failsafe-{name}.log"
        cmd = [sys.executable, "-m", "failsafe", "run", "--config", str(config), "--connect", f"udpin://127.0.0.1:{port}",
               "--autopilot", "ardupilot", "--log-format", "json", "--tlog", str(self.tlog), "--name", name]  # fmt: skip
        self._log = open(self.stderr_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)  # fmt: skip
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            now = time.monotonic_ns()
            self._log.write(line)
            try:
                ev = json.loads(line)
                stamp = dt.datetime.fromisoformat(ev["ts"].replace("Z", "+00:00")).timestamp() + 0.0005  # mid-millisecond
                now = min(now, int((stamp - self._offset_s) * 1e9))
            except (ValueError, KeyError, TypeError):
                continue
            with self._cond:
                self.events.append((now, ev))
                self._cond.notify_all()

    def first(self, name: str) -> tuple[int, dict] | None:
        with self._cond:
            return next(((t, e) for t, e in self.events if e.get("event") == name), None)

    def wait(self, name: str, timeout_s: float) -> tuple[int, dict]:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                hit = next(((t, e) for t, e in self.events if e.get("event") == name), None)
                if hit is not None:
                    return hit
                if self.proc.poll() is not None:
                    raise ArduPilotError(f"failsafe run exited ({self.proc.returncode}) before '{name}'")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ArduPilotError(
                        f"no daemon event '{name}' within {timeout_s:g} s; last {[e.get('event') for _, e in self.events[-8:]]}"
                    )
                self._cond.wait(min(left, 0.2))

    def stop(self, sig: int = signal.SIGTERM) -> int:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=5)
        self._thread.join(timeout=2)
        self._log.close()
        return self.proc.returncode


def _sim_at(rows: list, mono_ns: int) -> float | None:
    """The backend's sim time of the last JSON frame received at or before ``mono_ns``."""
    t = None
    for m, _f, sim, _p in rows:
        if m > mono_ns:
            break
        t = sim
    return t


def landing_accepted(out: dict, motor: int) -> bool:
    """Issues 9 and 13's landing acceptance: the failed motor named, a touchdown at <= 0.5 m/s,
    <= 0.5 m from the site and <= 30 deg of tilt, and the vehicle still upright (<= 30 deg) at rest
    after the daemon is done: a birotor that touches down well and then hops on and flips is a crash
    (the ArduPilot and the PX4 runners)."""
    return bool(out["touchdown_speed_m_s"] <= 0.5 and out["touchdown_distance_m"] <= 0.5 and out["touchdown_tilt_deg"] <= 30.0
                and out["detected_motor"] == motor and out["rest_tilt_deg"] <= 30.0)  # fmt: skip


def rest_tilt_deg(status: dict) -> float:
    """The physics' tilt (deg) from a simulator status (its ``quat_wxyz``)."""
    from failsafe.model.rotation import tilt_deg

    return float(tilt_deg(status["quat_wxyz"]))


def fly_failure(
    sitl: ArduPilotSitl,
    gcs: Gcs,
    motor: int,
    *,
    alt_m: float = 5.0,
    hover_s: float = 3.0,
    via: str = "backend",
    config: Path = DAEMON_CONFIG,
    log=print,
    name: str | None = None,
    kill_after_s: float | None = None,
) -> dict:
    """One acceptance flight: the daemon (ArduPilot adapter) monitors; GUIDED takeoff to ``alt_m``;
    ``motor`` fails (``via`` "backend": the physics' side, at a known sim time; "param": ArduPilot's
    SIM_ENGINE_MUL 0 + SIM_ENGINE_FAIL); the daemon detects it, engages through the Lua script and
    lands.  Every outcome figure is the physics' own (touchdown speed, tilt, position).

    ``kill_after_s``: SIGKILL the daemon that long (wall) after its detection, mid-landing: the
    script must release the motors within BRF_TIMEOUT_MS; what ArduPilot then does is reported."""
    if not 1 <= motor <= 4:
        raise ArduPilotError(f"motor = {motor} out of range (allowed: 1..4)")
    if via not in ("backend", "param"):
        raise ArduPilotError(f"via = {via!r} (allowed: backend, param)")
    out: dict = {"motor": motor, "via": via}
    for m in range(1, 5):
        sitl.backend_request({"cmd": "motor", "motor": m, "failed": False})
    if gcs.armed():
        gcs.command(gcs.mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
        gcs.wait(lambda: not gcs.armed(), 10.0, "disarmed before the flight")
    daemon = Daemon(sitl.companion_port, config=config, work_dir=sitl.work_dir, name=name or f"motor{motor}")
    try:
        daemon.wait("vehicle_found", 30.0)
        home_down = rest_down_m(sitl)
        n_td = len(sitl.truth()["touchdowns"])
        gcs.set_mode("GUIDED")
        gcs.arm()
        r = gcs.command(gcs.mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m)
        if r != 0:
            raise ArduPilotError(f"takeoff refused (result {r}); {gcs.texts[-5:]}")
        t_take = sitl.truth()["sim_time_s"]
        while True:
            st = sitl.truth()
            if abs(home_down - st["pos_ned_m"][2] - alt_m) < 0.1 and abs(st["vel_ned_m_s"][2]) < 0.2:
                break
            if st["sim_time_s"] - t_take > 30.0:
                raise ArduPilotError(f"takeoff to {alt_m} m not reached in 30 s sim")
            time.sleep(0.05)
        sim_wait(sitl, hover_s)
        st = sitl.truth()
        site = st["pos_ned_m"]
        out["failure_height_m"] = home_down - site[2]
        t_fail_mono = time.monotonic_ns()
        if via == "backend":
            out["failure_sim_s"] = sitl.backend_request({"cmd": "motor", "motor": motor, "failed": True})["sim_time_s"]
        else:
            gcs.set_param("SIM_ENGINE_MUL", 0)
            t_fail_mono = time.monotonic_ns()
            gcs.set_param("SIM_ENGINE_FAIL", 1 << (motor - 1))
        log(f"motor {motor} failed ({via}) at {out['failure_height_m']:.2f} m")
        t_det_mono, det = daemon.wait("detected", 10.0)
        time.sleep(0.6)
        rows = sitl.backend_request({"cmd": "servo_log", "since_mono_ns": t_fail_mono, "limit": 1500})["rows"]
        off = daemon.wait("engaging", 2.0)[1]["off_motors"]
        b_opposite = next(m for m in off if m != det["motor"])  # the daemon's other stopped motor (the failed one's partner)
        engage = next((row for row in rows if row[0] >= t_det_mono and row[3][b_opposite - 1] < 1100), None)
        if via == "param":
            fail_row = next((row for row in rows if row[3][motor - 1] <= 1000), None)
            out["failure_sim_s"] = None if fail_row is None else fail_row[2]
        det_sim = _sim_at(rows, t_det_mono)
        out["detected_motor"] = det["motor"]
        out["detection_source"] = det.get("source")
        out["detection_latency_ms"] = (
            None if det_sim is None or out["failure_sim_s"] is None else (det_sim - out["failure_sim_s"]) * 1e3
        )
        out["detection_latency_wall_ms"] = (t_det_mono - t_fail_mono) * 1e-6
        out["engagement_latency_ms"] = None if engage is None else (engage[0] - t_det_mono) * 1e-6
        out["engagement_latency_sim_ms"] = None if engage is None or det_sim is None else (engage[2] - det_sim) * 1e3
        log(f"detected motor {det['motor']} ({det.get('source')}) after {out['detection_latency_ms']} ms sim; "
            f"first PWM change {out['engagement_latency_ms']} ms after it")  # fmt: skip
        if kill_after_s is not None:
            time.sleep(max(0.0, kill_after_s - (time.monotonic_ns() - t_det_mono) * 1e-9))
            t_kill = time.monotonic_ns()
            daemon.stop(signal.SIGKILL)
            out["killed_at_height_m"] = home_down - sitl.truth()["pos_ned_m"][2]
            time.sleep(0.5)
            rows = sitl.backend_request({"cmd": "servo_log", "since_mono_ns": t_kill, "limit": 1500})["rows"]
            # ArduPilot's own mixer never puts a motor at MOT_PWM_MIN in flight (MOT_SPIN_MIN 0.15 -> 1150 us)
            back = next((row for row in rows if row[3][b_opposite - 1] >= 1100), None)
            out["release_after_kill_ms"] = None if back is None else (back[0] - t_kill) * 1e-6
            out["release_after_kill_sim_ms"] = None if back is None else (back[2] - rows[0][2]) * 1e3
            log(
                f"daemon killed at {out['killed_at_height_m']:.2f} m; ArduPilot's outputs back after {out['release_after_kill_ms']} ms"
            )
            # what ArduPilot does with the vehicle then (its mode is still GUIDED; one rotor is dead)
            after = sim_wait(sitl, 8.0)
            tilts = [
                math.degrees(math.acos(max(-1.0, min(1.0, 1 - 2 * (q[1] ** 2 + q[2] ** 2)))))
                for q in (r["quat_wxyz"] for r in after)
            ]
            out["after_kill_max_tilt_deg"] = max(tilts)
            out["after_kill_min_height_m"] = min(home_down - r["pos_ned_m"][2] for r in after)
            out["after_kill_max_yaw_rate_rad_s"] = max(abs(r["omega_frd_rad_s"][2]) for r in after)
            tds = sitl.truth()["touchdowns"][n_td:]
            out["after_kill_touchdown"] = tds[0] if tds else None
            out["script_texts"] = [t for _, t in gcs.texts if t.startswith("BRF: ")][-3:]
            log(f"after the kill: tilt up to {out['after_kill_max_tilt_deg']:.0f} deg, yaw rate up to "
                f"{out['after_kill_max_yaw_rate_rad_s']:.1f} rad/s, lowest {out['after_kill_min_height_m']:.2f} m, touchdown {tds[:1]}")  # fmt: skip
            return out
        deadline = time.monotonic() + 60.0
        while len(sitl.truth()["touchdowns"]) <= n_td:
            if time.monotonic() > deadline:
                raise ArduPilotError(
                    f"no touchdown within 60 s of the failure; daemon {[e.get('event') for _, e in daemon.events[-10:]]}"
                )
            time.sleep(0.05)
        td = sitl.truth()["touchdowns"][n_td]
        out["touchdown_speed_m_s"] = abs(td["vertical_speed_m_s"])
        out["touchdown_tilt_deg"] = td["tilt_deg"]
        out["touchdown_outcome"] = td["outcome"]
        out["touchdown_distance_m"] = math.dist(td["pos_ned_m"][:2], site[:2])
        out["descent_s"] = td["t_s"] - (out["failure_sim_s"] or td["t_s"])
        try:
            daemon.wait("done", 15.0)
            out["daemon_done"] = True
        except ArduPilotError:
            out["daemon_done"] = False
        texts = [t for _, t in gcs.texts if t.startswith("BRF: ")]
        out["script_texts"] = texts[-4:]
        ab = daemon.first("aborted")
        out["daemon_aborted"] = None if ab is None else ab[1].get("reason")
        conf = daemon.first("offboard_confirmed")
        out["engage_confirmed_ms"] = None if conf is None else conf[1].get("engage_time_ms")
        time.sleep(1.0)  # at rest: the daemon is done, the motors are stopped
        st = sitl.truth()
        out["bounces"] = len(st["touchdowns"][n_td + 1 :])
        out["rest_tilt_deg"] = rest_tilt_deg(st)
        out["ok"] = landing_accepted(out, motor)
        log(f"touchdown {out['touchdown_speed_m_s']:.2f} m/s, tilt {out['touchdown_tilt_deg']:.1f} deg, "
            f"{out['touchdown_distance_m']:.2f} m from the site ({td['outcome']}); daemon done={out['daemon_done']}")  # fmt: skip
        return out
    finally:
        daemon.stop()
        for m in range(1, 5):
            sitl.backend_request({"cmd": "motor", "motor": m, "failed": False})
        if via == "param":
            gcs.set_param("SIM_ENGINE_FAIL", 0)
        if gcs.armed():
            gcs.command(gcs.mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)


# ---- command line --------------------------------------------------------------------------


def cmd_ardupilot_fly(args) -> int:
    binary = Path(args.binary) if args.binary else find_arducopter()
    if binary is None or not binary.is_file():
        print(f"error: {f'--binary {binary} is not a file; ' if binary else ''}{BUILD_HINT}", file=sys.stderr)
        return 2
    if not 0.1 <= args.speedup <= 100:
        print(f"error: --speedup {args.speedup} out of range (allowed: 0.1..100)", file=sys.stderr)
        return 2
    work = Path(args.work_dir) if args.work_dir else None
    backend_args = ("--airframe", str(Path(args.airframe).resolve())) if args.airframe else ()
    if args.sitl:
        backend_args += ("--sitl", str(Path(args.sitl).resolve()))
    sitl = ArduPilotSitl(binary, work_dir=work, speedup=args.speedup, instance=args.instance, backend_args=backend_args)
    print(f"work dir {sitl.work_dir}; ArduCopter instance {sitl.instance}, speedup {args.speedup:g}")
    gcs = None
    try:
        sitl.start()
        gcs = Gcs(sitl.gcs_port)
        report = fly_healthy(sitl, gcs)
        gcs.rc_override = None
        gcs.set_mode("LAND")
        print("LAND")
    except ArduPilotError as exc:
        print(f"error: {exc}\n{sitl.logs()}", file=sys.stderr)
        return 1
    finally:
        if gcs is not None:
            gcs.close()
        sitl.stop()
    ok = report["loiter_max_height_error_m"] <= 0.2 and report["move_max_error_after_arrival_m"] <= 0.5
    print(json.dumps(report, indent=2))
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
    return 0 if ok else 1


FAILSAFE_PARAMS = {
    "SCR_ENABLE": 1,  # Lua scripting on; birotor_failsafe.lua is in the instance's scripts/
    "DISARM_DELAY": 0,  # harness: the runner disarms between flights itself
    "LOG_BACKEND_TYPE": 0,  # harness: no dataflash logs in the work folder
}


def spread(rows: list[dict], keys=("detection_latency_ms", "engagement_latency_ms", "touchdown_speed_m_s", "touchdown_tilt_deg",
                                    "touchdown_distance_m")) -> dict:  # fmt: skip
    """min / median / max of each figure over the runs that produced it."""
    import statistics

    out = {}
    for k in keys:
        vals = [r[k] for r in rows if isinstance(r.get(k), (int, float))]
        if vals:
            out[k] = {"min": min(vals), "median": statistics.median(vals), "max": max(vals), "n": len(vals)}
    return out


def run_failsafe_campaign(binary: Path, motors: list[int], runs: int, *, via: str = "backend", work_dir: Path | None = None,
                          boot_speedup: float = 4.0, backend_args: tuple[str, ...] = (), log=print) -> dict:  # fmt: skip
    """One booted ArduCopter (EKF ready once, at ``boot_speedup``), then every motor ``runs`` times at speedup 1."""
    sitl = ArduPilotSitl(binary, work_dir=work_dir, speedup=boot_speedup, params=FAILSAFE_PARAMS, scripts=(SCRIPT,),
                         backend_args=backend_args)  # fmt: skip
    gcs = None
    rows: list[dict] = []
    try:
        sitl.start()
        gcs = Gcs(sitl.gcs_port)
        ready = wait_ready_to_fly(gcs)
        log(f"ArduCopter ready (EKF3 on GPS) after {ready:.1f} s wall at speedup {boot_speedup:g}")
        gcs.set_param("SIM_SPEEDUP", 1)  # the daemon and the script run on the wall clock
        for motor in motors:
            for k in range(runs):
                try:
                    rows.append(fly_failure(sitl, gcs, motor, via=via, log=log, name=f"motor{motor}-run{k + 1}"))
                except ArduPilotError as exc:
                    log(f"motor {motor} run {k + 1}: {exc}")
                    rows.append({"motor": motor, "run": k + 1, "error": str(exc), "ok": False})
    finally:
        if gcs is not None:
            gcs.close()
        sitl.stop()
    by_motor = {str(m): spread([r for r in rows if r["motor"] == m]) for m in motors}
    return {"runs": rows, "spread_by_motor": by_motor, "all_ok": all(r.get("ok") for r in rows)}


def cmd_ardupilot_failsafe(args) -> int:
    binary = Path(args.binary) if args.binary else find_arducopter()
    if binary is None or not binary.is_file():
        print(f"error: {f'--binary {binary} is not a file; ' if binary else ''}{BUILD_HINT}", file=sys.stderr)
        return 2
    motors = args.motor or [1, 2, 3, 4]
    bad = [m for m in motors if not 1 <= m <= 4]
    if bad or not 1 <= args.runs <= 50:
        print(f"error: --motor {bad} / --runs {args.runs} out of range (allowed: motors 1..4, runs 1..50)", file=sys.stderr)
        return 2
    work = Path(args.work_dir) if args.work_dir else None
    backend_args = ("--sitl", str(Path(args.sitl).resolve())) if args.sitl else ()
    report = run_failsafe_campaign(binary, motors, args.runs, via=args.via, work_dir=work, backend_args=backend_args)
    print(json.dumps(report["spread_by_motor"], indent=2))
    print(f"acceptance (<= 0.5 m/s, <= 0.5 m, <= 30 deg, the right motor): {'all met' if report['all_ok'] else 'NOT all met'}")
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
    return 0 if report["all_ok"] else 1


def add_cli(sub) -> None:
    """``sitl ardupilot-json`` (the physics backend) and ``sitl ardupilot-fly`` (the healthy demo)."""
    from sitl.backends.ardupilot_json import add_cli as add_json

    add_json(sub)
    p = sub.add_parser("ardupilot-fly", help="real ArduCopter SITL on our JSON physics: takeoff, LOITER hold, GUIDED move")
    p.add_argument("--binary", help="arducopter SITL binary (default: $ARDUPILOT_SITL or ../shared/ardupilot/bin/arducopter)")
    p.add_argument("--speedup", type=float, default=1.0, help="ArduPilot --speedup (sim s per wall s)")
    p.add_argument("--instance", type=int, help="ArduPilot -I N (default: the first with a free JSON port)")
    p.add_argument("--work-dir", help="ArduPilot's working directory (default: a new temporary folder)")
    p.add_argument("--airframe", help="airframe TOML for the physics instead of json_backend.toml's")
    p.add_argument("--sitl", help="SITL config TOML (noise, wind, gusts) for the physics instead of sitl/data/sitl.toml")
    p.add_argument("--report", help="write the figures (JSON) here")
    p.set_defaults(func=cmd_ardupilot_fly)
    p = sub.add_parser(
        "ardupilot-failsafe",
        help="real ArduCopter SITL + our daemon (ArduPilot adapter): 5 m hover, a motor fails, the daemon lands it",
    )
    p.add_argument("--binary", help="arducopter SITL binary (default: $ARDUPILOT_SITL or ../shared/ardupilot/bin/arducopter)")
    p.add_argument("--motor", type=int, action="append", help="motor to fail (1-4; repeat for several; default all four)")
    p.add_argument("--runs", type=int, default=1, help="flights per motor on the one booted instance (the spread)")
    p.add_argument(
        "--via",
        choices=("backend", "param"),
        default="backend",
        help="backend: the physics stops the rotor at a known sim time; param: ArduPilot's SIM_ENGINE_MUL/SIM_ENGINE_FAIL",
    )
    p.add_argument(
        "--work-dir", help="ArduPilot's working directory, with the daemon logs and tlogs (default: a temporary folder)"
    )
    p.add_argument("--sitl", help="SITL config TOML (noise, wind, gusts) for the physics instead of sitl/data/sitl.toml")
    p.add_argument("--report", help="write every run and the spread (JSON) here")
    p.set_defaults(func=cmd_ardupilot_failsafe)
