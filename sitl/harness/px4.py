"""Runner: the real PX4 v1.16.1 SITL on our physics (``sitl px4-sim``), optionally with the uXRCE-DDS agent.

:class:`Px4Sitl` starts, on 127.0.0.1 only:

1. ``sitl px4-sim --instance N`` (TCP 4560+N, a UDP JSON control port);
2. ``bin/px4 -i N`` through the folder's ``run_px4_sih.sh`` (which makes the ``px4-*`` command links in a
   private rootfs), with ``PX4_SYS_AUTOSTART=10016`` (``none_iris``: a quad-X for an external simulator,
   ``simulator_mavlink``) and ``PX4_SIMULATOR=mavlink`` so that ``px4-rc.simulator`` does not pick SIH;
   the parameters of :data:`PX4_PARAMS` go in as ``PX4_PARAM_<name>`` (``rcS`` sets them before the
   airframe's ``param set-default``);
3. optionally ``agent/MicroXRCEAgent udp4 -p P``, with PX4's client pointed at P (``PX4_UXRCE_DDS_PORT``) and
   the DDS domain ``ROS_DOMAIN_ID`` = its own number, so that two runs on one host do not see each other.

PX4's instance N listens for the shell client on ``/tmp/px4-sock-N`` and locks ``/tmp/px4_lock-N``; these
are shared by every PX4 on the host.  The runner picks an N whose files and ports are free, and removes
both files when it stops.  MAVSDK talks to the onboard MAVLink link of instance N at its UDP port 14580+N.
"""

from __future__ import annotations

import asyncio
import math
import os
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
from sitl.harness.metrics import judge_landing, moved_site, touchdown_figures
from sitl.harness.processes import (
    ROOT,
    Child,
    ControlPort,
    Daemon,
    ProcessError,
    first_free,
    free_udp_ports,
    log_tails,
    port_is_free,
)

# Our airframe (failsafe/data/airframes/paper_x.toml) for PX4's control allocation and thrust model:
# arm 0.21 m at 45 deg -> 0.1485 m in x and y; KM = drag/thrust coefficient = 8e-7 / 1.8e-5 = 0.0444 m,
# positive = CCW (PX4's CA_ROTORn_KM sign).  THR_MDL_FAC 1: the simulator maps outputs linearly onto rotor
# speed, so thrust ~ u^2.  MPC_THR_HOVER: hover thrust 1.2 kg x 9.81 / 4 = 2.94 N = (404 / 630 rad/s)^2 = 0.41
# of full thrust.  COM_RC_IN_MODE 4: no RC in these runs (stick input off, so no RC-loss failsafe).
PX4_PARAMS: dict[str, float] = {
    "CA_ROTOR0_PX": 0.1485, "CA_ROTOR0_PY": 0.1485, "CA_ROTOR0_KM": 0.0444,
    "CA_ROTOR1_PX": -0.1485, "CA_ROTOR1_PY": -0.1485, "CA_ROTOR1_KM": 0.0444,
    "CA_ROTOR2_PX": 0.1485, "CA_ROTOR2_PY": -0.1485, "CA_ROTOR2_KM": -0.0444,
    "CA_ROTOR3_PX": -0.1485, "CA_ROTOR3_PY": 0.1485, "CA_ROTOR3_KM": -0.0444,
    "THR_MDL_FAC": 1.0,
    "MPC_THR_HOVER": 0.41,
    "COM_RC_IN_MODE": 4,
    # EKF2's delay horizon (ms).  Its output predictor corrects the published attitude (and velocity, position)
    # in the body frame at the delayed horizon and applies that in today's body frame: at a body rate w the
    # correction is turned by w x EKF2_DELAY_MAX and pushes the wrong way past pi/2 (PX4 PR #28751).  The SITL
    # default, 200 ms, is past pi/2 in the birotor's 8-9 rad/s spin: vehicle_attitude drifted 20-60 deg from
    # the truth within 8-10 s and every landing crashed (measured); 100 ms is the least PX4 v1.16.1 takes (it read
    # back 100 when set to 30) and covers this SITL's sensor delays (EKF2_GPS_DELAY 10 ms): 0.9 rad at 9 rad/s
    "EKF2_DELAY_MAX": 100,
}  # fmt: skip
AIRFRAME_AUTOSTART = 10016  # etc/init.d-posix/airframes/10016_none_iris: simulator_mavlink, quad-X, no model launched


class Px4Error(ProcessError):
    """PX4, the agent or the simulator did not start or answer."""


def find_px4_dir() -> Path | None:
    """``$PX4_SITL_DIR`` or ``../shared/px4`` next to the repository, if it holds ``bin/px4``."""
    for d in (os.environ.get("PX4_SITL_DIR"), ROOT.parent / "shared" / "px4"):
        if d and (Path(d) / "bin" / "px4").is_file() and (Path(d) / "run_px4_sih.sh").is_file():
            return Path(d).resolve()
    return None


def _instance_free(n: int) -> bool:
    if Path(f"/tmp/px4_lock-{n}").exists() or Path(f"/tmp/px4-sock-{n}").exists():
        return False
    tcp = (4560 + n,)
    udp = (14540 + n, 14580 + n, 18570 + n, 14280 + n, 13030 + n, 19450 + n)
    return all(port_is_free(socket.SOCK_STREAM, p) for p in tcp) and all(port_is_free(socket.SOCK_DGRAM, p) for p in udp)


def free_instance(lo: int = 12, hi: int = 40) -> int:
    """A PX4 instance number whose lock/socket files and ports are free (14550 = 14540 + 10 is skipped)."""
    return first_free(lo, hi, _instance_free, "PX4 instance", Px4Error)


class Px4Sitl:
    """``sitl px4-sim`` + PX4 (+ the agent) as real processes; :meth:`stop` leaves none behind."""

    def __init__(
        self,
        px4_dir: Path,
        *,
        instance: int | None = None,
        params: dict[str, float] | None = None,
        sim_args: tuple[str, ...] = (),
        agent: bool = False,
        work_dir: Path | None = None,
    ):
        self.px4_dir = Path(px4_dir)
        self.instance = free_instance() if instance is None else instance
        self.params = {**PX4_PARAMS, **(params or {})}
        self.sim_args = tuple(sim_args)
        self.agent = agent
        self._own_dir = work_dir is None
        self.work_dir = Path(tempfile.mkdtemp(prefix=f"px4-{self.instance}-")) if work_dir is None else Path(work_dir)
        self.control_port, agent_port = free_udp_ports(2)
        self.agent_port = agent_port if agent else None
        self.dds_domain = self.instance  # ROS_DOMAIN_ID of PX4's client; the agent follows the client's domain
        # PX4's onboard (API) link listens on 14580+N; it sends to 14540+N (to 14549 for every N > 9, px4-rc.mavlink)
        # until a peer talks to it, then to that peer: so the client sends first (MAVSDK udpout)
        self.mavlink_local_port = 14580 + self.instance
        self.mavlink_url = f"udpout://127.0.0.1:{self.mavlink_local_port}"
        self.procs: dict[str, Child] = {}
        self.exited = threading.Event()  # set when one of the processes has exited
        self.control: ControlPort | None = None  # the simulator's control port, once started

    def _spawn(self, name: str, cmd: list[str], env: dict, cwd: Path) -> Child:
        p = Child(name, cmd, self.work_dir / f"{name}.log", cwd=cwd, env=env, error=Px4Error, on_exit=self.exited.set)
        self.procs[name] = p
        return p

    def wait_log(self, name: str, pattern: str, timeout_s: float) -> str:
        """The first line of ``name``'s log that matches ``pattern`` (the match), as soon as it is written."""
        try:
            return self.procs[name].wait_line(pattern, timeout_s).group(0)
        except Px4Error as exc:
            raise Px4Error(f"{exc}\n{self.logs()}") from None

    def start(self, timeout_s: float = 60.0) -> Px4Sitl:
        wd = self.work_dir
        wd.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self._spawn(
            "sim",
            [sys.executable, "-m", "sitl", "px4-sim", "--instance", str(self.instance),
             "--control", f"127.0.0.1:{self.control_port}", *self.sim_args],
            env, ROOT,
        )  # fmt: skip
        self.wait_log("sim", r"ready: waiting for PX4", 30.0)
        self.control = ControlPort(self.control_port, "simulator", Px4Error)
        if self.agent:
            self._spawn("agent", [str(self.px4_dir / "agent" / "MicroXRCEAgent"), "udp4", "-p", str(self.agent_port)], env, wd)
        penv = dict(env, PX4_SYS_AUTOSTART=str(AIRFRAME_AUTOSTART), PX4_SIMULATOR="mavlink", ROS_DOMAIN_ID=str(self.dds_domain))
        if self.agent_port is not None:
            penv["PX4_UXRCE_DDS_PORT"] = str(self.agent_port)
        for k, v in self.params.items():
            penv[f"PX4_PARAM_{k}"] = f"{v:g}" if isinstance(v, float) else str(v)
        self._spawn("px4", ["sh", str(self.px4_dir / "run_px4_sih.sh"), str(wd / "rootfs"), "-i", str(self.instance)], penv, wd)
        self.wait_log("px4", r"Startup script returned successfully", timeout_s)
        self.wait_log("sim", r"first HIL_ACTUATOR_CONTROLS", timeout_s)
        return self

    def shell(self, *args: str, timeout_s: float = 10.0) -> str:
        """A PX4 shell command through the ``px4-<cmd>`` client of this instance."""
        binp = self.work_dir / "rootfs" / "bin"
        r = subprocess.run([str(binp / f"px4-{args[0]}"), "--instance", str(self.instance), *args[1:]],
                           capture_output=True, text=True, timeout=timeout_s, cwd=self.work_dir / "rootfs")  # fmt: skip
        return r.stdout + r.stderr

    def stop(self) -> None:
        if self.procs.get("px4") is not None and self.procs["px4"].running():
            try:
                self.shell("shutdown", timeout_s=5.0)
            except (subprocess.TimeoutExpired, OSError):
                pass
        for name in ("px4", "agent", "sim"):
            p = self.procs.get(name)
            if p is None:
                continue
            try:
                p.proc.wait(timeout=3.0 if p.running() else 0.1)  # PX4 after its shutdown
            except subprocess.TimeoutExpired:
                pass
            p.stop(grace_s=5.0)
        for f in (f"/tmp/px4-sock-{self.instance}", f"/tmp/px4_lock-{self.instance}"):
            try:
                os.unlink(f)
            except FileNotFoundError:
                pass
        if self.control is not None:
            self.control.close()
            self.control = None
        if self._own_dir and not os.environ.get("PX4_KEEP_LOGS"):
            shutil.rmtree(self.work_dir, ignore_errors=True)

    def __enter__(self) -> Px4Sitl:
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc) -> None:
        self.stop()

    def logs(self, tail: int = 3000) -> str:
        return log_tails((self.work_dir / f"{name}.log" for name in ("sim", "px4", "agent")), tail)

    def sim_request(self, req: dict, timeout_s: float = 5.0) -> dict:
        """One request on the simulator's control port (status, motor, controls_log, truth_log)."""
        assert self.control is not None, "start() first"
        return self.control.request(req, timeout_s)


# ---- command line --------------------------------------------------------------------------


def cmd_px4_run(args) -> int:
    px4_dir = Path(args.px4_dir) if args.px4_dir else find_px4_dir()
    if px4_dir is None or not (px4_dir / "bin" / "px4").is_file():
        print("error: PX4 SITL not found: set PX4_SITL_DIR, pass --px4-dir, or place it at ../shared/px4", file=sys.stderr)
        return 2
    if args.instance is not None and not 0 <= args.instance <= 100:
        print(f"error: --instance = {args.instance} (allowed: 0..100)", file=sys.stderr)
        return 2
    sim_args = tuple(args.sim_arg or ())
    work = Path(args.work_dir) if args.work_dir else None
    px = Px4Sitl(px4_dir, instance=args.instance, sim_args=sim_args, agent=args.agent, work_dir=work)
    stop: list[int] = []

    def on_signal(signum, _frame) -> None:
        stop.append(signum)
        px.exited.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        px.start()
        print(
            f"px4-run: PX4 v1.16 instance {px.instance} on our physics; MAVLink (MAVSDK) {px.mavlink_url}; "
            f"simulator control udp 127.0.0.1:{px.control_port}"
            + (
                f"; DDS domain {px.dds_domain}, topics rt/px4_{px.instance}/fmu/..., agent udp {px.agent_port}"
                if px.agent
                else ""
            )
            + f"; logs in {px.work_dir}",
            flush=True,
        )
        px.exited.wait()  # a signal, or one of the processes exited
        dead = [n for n, p in px.procs.items() if p.ended]
        if dead and not stop:
            print(f"px4-run: {', '.join(dead)} exited; stopping\n{px.logs(1500)}", file=sys.stderr)
            return 1
        return 0
    except Px4Error as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        px.stop()
        for s, h in old.items():
            signal.signal(s, h)


def add_cli(sub) -> None:
    """Register ``sitl px4-run`` on the ``sitl`` command's subparsers."""
    p = sub.add_parser("px4-run", help="the real PX4 v1.16 SITL (airframe 10016) on our physics, optionally with the DDS agent")
    p.add_argument("--px4-dir", help="PX4 SITL folder (default: $PX4_SITL_DIR or ../shared/px4)")
    p.add_argument("--instance", type=int, help="PX4 instance N (default: the first free from 12)")
    p.add_argument("--agent", action="store_true", help="also start the Micro XRCE-DDS agent (DDS domain = N)")
    p.add_argument(
        "--sim-arg",
        action="append",
        metavar="ARG",
        help="extra argument for sitl px4-sim (repeatable), e.g. --sim-arg=--fail-at=1@60",
    )
    p.add_argument("--work-dir", help="keep the rootfs and logs here (default: a temporary folder, removed at exit)")
    p.set_defaults(func=cmd_px4_run)


# ---- the failsafe daemon (px4-dds adapter) on this PX4 --------------------------------------

DDS_DAEMON_CONFIG = data_file("failsafe", "failsafe_px4_dds.toml")


def add_companion_link(px4: Px4Sitl, daemon_port: int, *, rate_bytes_s: int = 400_000) -> int:
    """A MAVLink instance of PX4 for the companion (like TELEM2 on a vehicle: ``mavlink start -m onboard``),
    sending to 127.0.0.1:``daemon_port``; returns PX4's local UDP port.  PX4's API link (14580+N) is MAVSDK's,
    and each PX4 link answers only the first peer that talks to it."""
    (local,) = free_udp_ports(1)
    out = px4.shell("mavlink", "start", "-u", str(local), "-r", str(rate_bytes_s), "-m", "onboard", "-o", str(daemon_port))
    if "ERROR" in out or "rror" in out:
        raise Px4Error(f"mavlink start for the companion failed: {out}")
    return local


def start_dds_daemon(px4: Px4Sitl, port: int, *, name: str, config: Path = DDS_DAEMON_CONFIG):
    """``failsafe run --autopilot px4-dds`` on ``udpin://127.0.0.1:port``, DDS domain and namespace of this instance."""
    args = ["--autopilot", "px4-dds", "--system-id", str(px4.instance + 1), "--dds-domain", str(px4.dds_domain),
            "--dds-namespace", f"px4_{px4.instance}" if px4.instance else ""]  # fmt: skip
    return Daemon(port, args, config=config, work_dir=px4.work_dir, name=name, error=Px4Error)


async def mavsdk_takeoff(tel, act, alt_m: float, *, arm_attempts: int = 40, health_timeout_s: float = 90.0) -> None:
    """MAVSDK (``TelemetryAsync``, ``ActionAsync``): wait until PX4 is armable with a global and a home position,
    arm (PX4 says "Arming denied" for a few seconds after boot or a landing: retried every 0.5 s) and take off
    to ``alt_m``.  The take-off the PX4 tests and ``bench/px4_failsafe.py`` fly."""
    from contextlib import aclosing

    from mavsdk.asyncio.plugins.action import ActionError

    async def healthy() -> None:
        async with aclosing(tel.subscribe_health()) as g:
            async for h in g:
                if h.is_armable and h.is_global_position_ok and h.is_home_position_ok:
                    return

    await asyncio.wait_for(healthy(), health_timeout_s)
    await act.set_takeoff_altitude(alt_m)
    for attempt in range(arm_attempts):
        try:
            await act.arm()
            break
        except ActionError:
            if attempt == arm_attempts - 1:
                raise
            await asyncio.sleep(0.5)
    await act.takeoff()


def _sim_wait(px4: Px4Sitl, seconds: float) -> dict:
    st = px4.sim_request({"cmd": "status"})
    t_end = st["sim_time_s"] + seconds
    while st["sim_time_s"] < t_end:
        time.sleep(0.05)
        st = px4.sim_request({"cmd": "status"})
    return st


def _controls_since(px4: Px4Sitl, since_mono_ns: int) -> list:
    rows, since = [], since_mono_ns
    while True:
        part = px4.sim_request({"cmd": "controls_log", "since_mono_ns": since, "limit": 600})["rows"]
        rows += part
        if len(part) < 600:
            return rows
        since = part[-1][0] + 1


def fly_dds_failure(px4: Px4Sitl, action, daemon_port: int, motor: int, *, alt_m: float = 5.0, hover_s: float = 3.0,
                    kill_after_s: float | None = None, log=print, name: str | None = None,
                    config: Path = DDS_DAEMON_CONFIG) -> dict:  # fmt: skip
    """One flight on the real PX4: the daemon (px4-dds) monitors from before takeoff; MAVSDK takes off to
    ``alt_m`` (``action`` is a coroutine runner: ``action("takeoff", alt_m)``); ``motor`` stops in our physics;
    the daemon detects it, switches PX4 to OFFBOARD (MAVLink) and lands over DDS ActuatorMotors.  Every outcome
    figure is the physics' own.  ``kill_after_s``: SIGKILL the daemon that long (wall) after its detection."""
    if not 1 <= motor <= 4:
        raise Px4Error(f"motor = {motor} out of range (allowed: 1..4)")
    out: dict = {"motor": motor}
    px4.control.repair_motors()
    daemon = start_dds_daemon(px4, daemon_port, name=name or f"px4dds-motor{motor}", config=config)
    try:
        daemon.wait("vehicle_found", 30.0)
        home_down = px4.sim_request({"cmd": "status"})["pos_ned_m"][2]
        n_td = len(px4.sim_request({"cmd": "status"})["touchdowns"])
        action("takeoff", alt_m)
        t0 = time.monotonic()
        while True:
            st = px4.sim_request({"cmd": "status"})
            if abs(home_down - st["pos_ned_m"][2] - alt_m) < 0.15 and abs(st["vel_ned_m_s"][2]) < 0.2:
                break
            if time.monotonic() - t0 > 60.0:
                raise Px4Error(f"takeoff to {alt_m} m not reached in 60 s: {st['pos_ned_m']}")
            time.sleep(0.05)
        st = _sim_wait(px4, hover_s)
        site = st["pos_ned_m"]
        out["failure_height_m"] = home_down - site[2]
        n_td = len(st["touchdowns"])
        t_fail_mono = time.monotonic_ns()
        out["failure_sim_s"] = px4.sim_request({"cmd": "motor", "motor": motor, "failed": True})["sim_time_s"]
        log(f"motor {motor} failed at {out['failure_height_m']:.2f} m, sim {out['failure_sim_s']:.3f} s")
        t_det_mono, det = daemon.wait("detected", 10.0)
        off = daemon.wait("engaging", 2.0)[1]["off_motors"]
        partner = next(m for m in off if m != det["motor"])
        time.sleep(0.5)
        rows = _controls_since(px4, t_fail_mono)
        # PX4's outputs with the daemon's NaN on both stopped motors: PX4's own allocator never outputs 0 on the
        # motor that failed (it pushes that one up) together with its diagonal partner
        applied = next((r for r in rows if r[0] >= t_det_mono - 1_000_000 and r[2][det["motor"] - 1] == 0.0
                        and r[2][partner - 1] == 0.0 and max(r[2]) > 0.0), None)  # fmt: skip
        out["detected_motor"] = det["motor"]
        out["detection_source"] = det.get("source")
        out["detection_kind"] = det.get("kind")
        out["detection_latency_sim_ms"] = (det["time_s"] - out["failure_sim_s"]) * 1e3
        out["detection_latency_wall_ms"] = (t_det_mono - t_fail_mono) * 1e-6
        out["applied_after_detection_wall_ms"] = None if applied is None else (applied[0] - t_det_mono) * 1e-6
        out["applied_after_detection_sim_ms"] = None if applied is None else (applied[1] * 1e-6 - det["time_s"]) * 1e3
        # the whole chain, in the simulator's time: the failure -> the first motor outputs with the pair stopped
        out["failure_to_output_ms"] = None if applied is None else (applied[1] * 1e-6 - out["failure_sim_s"]) * 1e3
        fo = daemon.first("first_override")
        out["daemon_engage_latency_ms"] = None if fo is None else fo[1].get("engage_latency_ms")
        log(f"detected motor {det['motor']} ({det.get('source')}) {out['detection_latency_sim_ms']:.1f} ms sim after the failure; "
            f"PX4 applied the first ActuatorMotors {out['applied_after_detection_sim_ms']} ms sim / {out['applied_after_detection_wall_ms']} ms wall later")  # fmt: skip
        if kill_after_s is not None:
            time.sleep(max(0.0, kill_after_s - (time.monotonic_ns() - t_det_mono) * 1e-9))
            t_kill = time.monotonic_ns()
            st = px4.sim_request({"cmd": "status"})
            out["killed_at_height_m"], kill_sim = home_down - st["pos_ned_m"][2], st["sim_time_s"]
            daemon.stop(signal.SIGKILL)
            after = []
            while px4.sim_request({"cmd": "status"})["sim_time_s"] < kill_sim + 8.0:
                s = px4.sim_request({"cmd": "status"})
                after.append(s)
                if len(s["touchdowns"]) > n_td:
                    break
                time.sleep(0.05)
            rows = _controls_since(px4, t_kill)
            back = next((r for r in rows if r[2][partner - 1] > 0.0), None)  # PX4's allocator spins the partner again
            out["px4_outputs_back_after_kill_sim_s"] = None if back is None else back[1] * 1e-6 - kill_sim
            held = [r for r in rows if back is None or r[0] < back[0]]
            out["outputs_while_offboard_after_kill"] = sorted({tuple(r[2]) for r in held})[:3]
            tds = px4.sim_request({"cmd": "status"})["touchdowns"][n_td:]
            out["after_kill_touchdown"] = tds[0] if tds else None
            out["after_kill_min_height_m"] = min(home_down - s["pos_ned_m"][2] for s in after) if after else None
            log(f"daemon killed at {out['killed_at_height_m']:.2f} m: PX4's outputs back after "
                f"{out['px4_outputs_back_after_kill_sim_s']} s sim; touchdown {out['after_kill_touchdown']}")  # fmt: skip
            return out
        deadline = time.monotonic() + 60.0
        while len(px4.sim_request({"cmd": "status"})["touchdowns"]) <= n_td:
            if time.monotonic() > deadline:
                raise Px4Error(
                    f"no touchdown within 60 s of the failure; daemon {[e.get('event') for _, e in daemon.events[-10:]]}"
                )
            time.sleep(0.05)
        td = px4.sim_request({"cmd": "status"})["touchdowns"][n_td]
        # PX4's outputs carrying the daemon's command (both stopped motors at 0) from the detection to the
        # touchdown, and how often they changed: the ActuatorMotors rate that reached the rotors
        birotor = [r for r in _controls_since(px4, t_det_mono) if r[1] * 1e-6 <= td["t_s"] and r[2][det["motor"] - 1] == 0.0
                   and r[2][partner - 1] == 0.0 and max(r[2]) > 0.0]  # fmt: skip
        changes = sum(1 for a, b in zip(birotor, birotor[1:]) if a[2] != b[2])
        span_s = (birotor[-1][1] - birotor[0][1]) * 1e-6 if len(birotor) > 1 else 0.0
        out["px4_outputs_hz"] = len(birotor) / span_s if span_s > 0 else None
        out["px4_output_changes_hz"] = changes / span_s if span_s > 0 else None
        # to the site of the daemon's last plan (a vehicle that fell behind was planned again from where it was)
        out.update(touchdown_figures(td, moved_site(site, [e for _, e in list(daemon.events)]), out["failure_sim_s"]))
        out["touchdown_distance_from_failure_m"] = math.dist(td["pos_ned_m"][:2], site[:2])
        learned = [e for _, e in list(daemon.events) if e.get("event") == "learned"]
        out["learned_hover_thrust_scale"] = learned[-1]["hover_thrust_scale"] if learned else None
        out["learned_hover_thrust_sd"] = learned[-1]["hover_thrust_scale_sd"] if learned else None
        out["replans"] = sum(e.get("event") == "replanned" for _, e in list(daemon.events))
        try:
            daemon.wait("done", 15.0)
            out["daemon_done"] = True
        except Px4Error:  # reported, not raised
            out["daemon_done"] = False
        ab = daemon.first("aborted")
        out["daemon_aborted"] = None if ab is None else ab[1].get("reason")
        other = daemon.first("dds_other_publisher")  # PX4's agent only reads our topics: another writer is not PX4
        out["dds_other_publisher"] = None if other is None else other[1]
        second = daemon.first("second_failure_out_of_scope")  # one motor failed: a 'failed too' is false
        out["second_failure_out_of_scope"] = None if second is None else second[1]
        weak = daemon.first("motor_degraded")  # the file's airframe against our physics: a weak-motor warning is false
        out["motor_degraded"] = None if weak is None else weak[1]
        conf = daemon.first("control_confirmed")
        out["control_confirmed"] = None if conf is None else conf[1]
        vc = daemon.first("vehicle_config_warning") or daemon.first("vehicle_config_checked")
        out["vehicle_config"] = None if vc is None else vc[1]  # the daemon's EKF2_DELAY_MAX check
        st = _sim_wait(px4, 1.0)  # at rest: the daemon is done, the motors are stopped
        judge_landing(out, st, n_td, motor)
        log(f"touchdown {out['touchdown_speed_m_s']:.2f} m/s, tilt {out['touchdown_tilt_deg']:.1f} deg, "
            f"{out['touchdown_distance_m']:.2f} m from the site ({td['outcome']}), {out['bounces']} bounces, "
            f"{out['rest_tilt_deg']:.0f} deg at rest; daemon done={out['daemon_done']}")  # fmt: skip
        return out
    finally:
        daemon.stop()
        px4.control.repair_motors()
