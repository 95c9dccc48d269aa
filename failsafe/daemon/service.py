"""The failsafe daemon's I/O: an asyncio service around the sans-IO policy (:mod:`failsafe.daemon.policy`).

    async with FailsafeService(settings) as svc:
        await svc.run(stop_event)

It owns the sockets, the tasks, the timers, the files and the clock, and nothing else: every
datagram goes to :meth:`DaemonCore.receive` at once, in the protocol callback (so that a failure
flag becomes an override in well under a millisecond), every tick to its method, and the actions
that come back are carried out in order (:meth:`FailsafeService.execute`).  Named tasks in a
TaskGroup tick the heartbeat, the override stream, the counters, the blind warnings, the link-delay
probe, the restart bridge's expiry and the systemd watchdog.
"""

from __future__ import annotations

import asyncio
import os
import socket
import time
from pathlib import Path

from failsafe.control.controllers import load_gains
from failsafe.core.settings import FailsafeSettings
from failsafe.daemon import policy as p
from failsafe.daemon.eventlog import EventLog
from failsafe.daemon.resume import clear_state, process_age_s, write_state
from failsafe.daemon.tlog import TlogWriter
from failsafe.mavlink import bind_udp
from failsafe.model.airframe import load_airframe
from failsafe.model.extras import require


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, service: FailsafeService):
        self.service = service

    def datagram_received(self, data: bytes, addr) -> None:
        self.service.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        self.service.core.counters["socket_errors"] += 1


class FailsafeService:
    def __init__(
        self,
        settings: FailsafeSettings,
        *,
        connect: str | None = None,
        log: EventLog | None = None,
        tlog_path: str | Path | None = None,
        flight_name: str | None = None,
        sock: socket.socket | None = None,
        resume: dict | None = None,
        fast_path=None,
    ):
        self.s = settings
        self.log = log or EventLog(settings.log.format)
        airframe = load_airframe(settings.path(settings.airframe))
        gains = load_gains(settings.control.controller, settings.path(settings.control.gains))
        now = time.monotonic()
        age = process_age_s()
        self.core = p.DaemonCore(settings, airframe, gains, now_s=now, connect=connect, resume=resume, fast_path=fast_path is not None,
                                 exec_t0_s=None if age is None else now - age, flight_name=flight_name, clock=time.monotonic)  # fmt: skip
        if tlog_path is None:  # relative: to the working directory
            tlog_path = Path(settings.log.tlog_dir).resolve() / f"failsafe-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.tlog"
        self.tlog_path = Path(tlog_path)
        self.tlog: TlogWriter | None = None
        self.state_path = Path(settings.resume.state_file).resolve()  # relative: to the working directory
        self.transport: asyncio.DatagramTransport | None = None
        self.dds = None  # the DDS transport (failsafe.daemon.dds), open while the adapter's output needs it
        self._predict_timer: asyncio.TimerHandle | None = None
        self._redesigns: asyncio.Queue = asyncio.Queue()  # the policy's Redesign actions, for the design task
        # restart and resume (failsafe/daemon/resume.py): a pre-bound socket, the saved state, the fast path
        self._sock = sock
        self.resume_state = resume
        self.fast_path = fast_path
        self.stop_reason = "SIGTERM"  # the cli sets the signal's name
        self.signals = 0  # stop signals received (the cli counts them)

    @property
    def counters(self):
        return self.core.counters

    # ---- carrying out the policy's actions -----------------------------------------------------------
    def execute(self, actions: list) -> None:
        stamp_us = int(time.time() * 1e6)
        for a in actions:
            if isinstance(a, p.Send):
                if self.transport is None:
                    self.core.counters["unsent_no_transport"] += len(a.frames)
                    continue
                data = b"".join(a.frames)
                for _ in range(a.copies):
                    self.transport.sendto(data, a.to)
                for frame in a.frames:
                    self.tlog.write(frame, stamp_us)
            elif isinstance(a, p.Record):
                self.tlog.write(a.frame, stamp_us)
            elif isinstance(a, p.Log):
                self.log(a.name, **a.fields)
            elif isinstance(a, p.Publish):
                self.dds.publish_motors(list(a.values), timestamp_us=0)
                self.core.counters["actuator_motors_sent"] += 1
            elif isinstance(a, p.SaveState):
                try:
                    write_state(self.state_path, a.data, fsync=a.fsync)
                except OSError as exc:
                    self.core.counters["state_write_errors"] += 1
                    if a.fsync:  # a phase change: said once, not at every refresh
                        self.log("state_write_failed", path=str(self.state_path), error=str(exc))
            elif isinstance(a, p.ClearState):
                try:
                    clear_state(self.state_path)
                except OSError:
                    self.core.counters["state_write_errors"] += 1
            elif isinstance(a, p.StopFastPath):
                fp, self.fast_path = self.fast_path, None
                if fp is not None:
                    self.log("fast_path_stopped", reason=a.reason, frames=fp.stop())
            elif isinstance(a, p.PredictionTimer):
                self._arm_prediction(a.after_s)
            elif isinstance(a, p.UseTransport):
                self._use_transport(a.transport)
            elif isinstance(a, p.OffboardStream):
                if self.dds is not None:
                    self.dds.set_offboard_heartbeat(a.on)
            elif isinstance(a, p.Redesign):  # carried out by the design task, off the event loop
                self._redesigns.put_nowait(a)
            else:
                raise TypeError(f"action {a!r} cannot be carried out here")

    def on_datagram(self, data: bytes, addr) -> None:
        self.execute(self.core.receive(data, addr, time.monotonic()))

    def _arm_prediction(self, after_s: float | None) -> None:
        if self._predict_timer is not None:
            self._predict_timer.cancel()
            self._predict_timer = None
        if after_s is not None:
            self._predict_timer = asyncio.get_running_loop().call_later(after_s, self._on_predict_timer)

    def _on_predict_timer(self) -> None:
        self._predict_timer = None
        self.execute(self.core.prediction_due(time.monotonic()))

    def _use_transport(self, name: str) -> None:
        if self.dds is not None and name != "dds":
            self.dds.close()
            self.dds = None
        if name != "dds" or self.dds is not None:
            return
        require("cyclonedds", "px4-dds", "link.autopilot = 'px4-dds'")
        from failsafe.daemon.dds import Px4DdsTransport

        c, ln = self.s.px4_dds, self.s.link
        self.dds = Px4DdsTransport(
            domain_id=c.domain_id, namespace=c.namespace, target_system=ln.vehicle_system_id, source_system=ln.system_id,
            source_component=ln.component_id, offboard_rate_hz=c.offboard_rate_hz, **({} if c.loopback_only else {"config_xml": None}),
        )  # fmt: skip
        self.dds.start_offboard_heartbeat()  # OffboardControlMode{direct_actuator} from now on: OFFBOARD may be entered at once

    # ---- lifecycle ---------------------------------------------------------------------------
    async def __aenter__(self) -> FailsafeService:
        loop = asyncio.get_running_loop()
        core = self.core
        if self._sock is not None:
            sock = self._sock
            # what queued while we started is old: a plan from it would start from a stale state
            while True:
                try:
                    sock.recv(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    continue
                core.counters["backlog_discarded"] += 1
        elif core.scheme == "udpin":
            sock = bind_udp(core.host, core.port, "failsafe listen port")
        else:
            sock = bind_udp("0.0.0.0", 0, "failsafe local port")
        self.transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self), sock=sock)
        self.tlog = TlogWriter(self.tlog_path)
        self.execute(core.start(time.monotonic(), tlog=str(self.tlog_path)))
        if self.resume_state is not None:
            fp, st = self.fast_path, self.resume_state
            exec_ms = None if fp is None or fp.first_sent_since_exec_s is None else round(fp.first_sent_since_exec_s * 1e3, 1)
            age = process_age_s()
            self.log("resuming", state_age_s=round(st["age_s"], 3), phase_before=st.get("phase"), failed_motor=st.get("failed_motor"),
                     site_ned_m=st.get("site_ned_m"), fast_path=fp is not None, fast_path_frames=None if fp is None else fp.sent,
                     fast_path_first_frame_unix_s=None if fp is None else fp.first_sent_unix_s,
                     fast_path_first_frame_since_exec_ms=exec_ms, since_exec_ms=None if age is None else round(age * 1e3, 1),
                     note="the safe descent streams until telemetry shows the failure again; then the landing is planned anew")  # fmt: skip
        return self

    async def __aexit__(self, exc_type, exc, tb) -> None:
        reason = self.stop_reason if exc_type is None else f"{exc_type.__name__}"
        self._arm_prediction(None)
        self.execute(self.core.shutdown(reason, time.monotonic()))
        self._use_transport("mavlink")
        if self.transport is not None:
            self.transport.close()
        if self.tlog is not None:
            self.tlog.close()

    async def run(self, stop: asyncio.Event) -> None:
        async with asyncio.TaskGroup() as tg:
            tasks = [
                tg.create_task(self._every(1.0 / self.s.link.heartbeat_hz, self.core.heartbeat), name="heartbeat"),
                tg.create_task(self._every(1.0 / self.s.control.rate_hz, self.core.stream_tick), name="override-streamer"),
                tg.create_task(self._stats_task(), name="stats"),
                tg.create_task(self._watchdog_task(), name="sd-watchdog"),
                tg.create_task(self._every(1.0, self.core.blind_check), name="blind-warnings"),
                tg.create_task(self._link_delay_task(), name="link-delay-probe"),
                tg.create_task(self._design_task(), name="loop-design"),
                tg.create_task(self._every(1.0, self._dds_publishers), name="dds-publishers"),
            ]
            if self.fast_path is not None:
                tasks.append(tg.create_task(self._fast_path_task(), name="resume-fast-path"))
            await stop.wait()
            await self._finish_landing(stop)
            for t in tasks:
                t.cancel()

    async def _finish_landing(self, stop: asyncio.Event) -> None:
        """A stop never drops a landing: during ENGAGING, LANDING or TOUCHDOWN, go on until it is
        done (or aborted), at most ``shutdown.finish_landing_max_s``; a second signal cuts it short."""
        core = self.core
        if not core.flying:
            return
        bound = self.s.shutdown.finish_landing_max_s
        self.log("stop_deferred", phase=core.machine.phase.value, reason=self.stop_reason, bound_s=bound,
                 note="finishing the landing first; a second signal cuts it short")  # fmt: skip
        stop.clear()
        t0 = time.monotonic()
        while core.flying:
            left = bound - (time.monotonic() - t0)
            if left <= 0:
                self.stop_reason = f"{self.stop_reason}, then the {bound:g} s bound"
                self.log("stop_forced", by="bound", bound_s=bound, phase=core.machine.phase.value)
                return
            try:
                await asyncio.wait_for(stop.wait(), min(0.05, left))
            except TimeoutError:
                continue
            self.stop_reason = f"{self.stop_reason}, then a second signal"
            self.log("stop_forced", by="second signal", after_s=round(time.monotonic() - t0, 3), phase=core.machine.phase.value)
            return
        self.log("landing_finished_before_stop", phase=core.machine.phase.value, after_s=round(time.monotonic() - t0, 3))

    # ---- tasks ----------------------------------------------------------------------------------
    def _dds_publishers(self, now_s: float) -> list:
        """Who else writes on our DDS command topics (nothing without the DDS transport)."""
        if self.dds is None:
            return []
        return self.core.dds_publishers(self.dds.other_publishers(), now_s)

    async def _every(self, period_s: float, tick) -> None:
        while True:
            await asyncio.sleep(period_s)
            self.execute(tick(time.monotonic()))

    async def _link_delay_task(self) -> None:
        """Probe the link's round trip (a redesign it calls for goes to the design task)."""
        period = self.s.control.link_probe_period_s
        if period <= 0.0 or self.s.link.lockstep:  # lockstep reads TIMESYNC as sample acknowledgements
            return
        while True:
            await asyncio.sleep(period)
            self.execute(self.core.probe_link(time.monotonic(), time.monotonic_ns()))

    async def _design_task(self) -> None:
        """The redesigns the policy asks for (a measured link delay, a learned hover thrust) run in a thread:
        milliseconds of LQR design must not hold up the loop; then they go back to the policy."""
        while True:
            a = await self._redesigns.get()
            controllers = await asyncio.to_thread(self.core.design, a.loop_delay_s, a.hover_thrust_scale)
            self.execute(self.core.redesigned(controllers, a.loop_delay_s, a.hover_thrust_scale))

    async def _fast_path_task(self) -> None:
        """The saved safe descent bridges the start-up for at most ``RESUME_BRIDGE_S``."""
        await asyncio.sleep(p.RESUME_BRIDGE_S)
        self.execute(self.core.fast_path_expired())

    async def _stats_task(self) -> None:
        while True:
            await asyncio.sleep(p.STATS_PERIOD_S)
            self.execute(self.core.stats())
            if self.tlog is not None:
                self.tlog.flush()

    async def _watchdog_task(self) -> None:
        addr = os.environ.get("NOTIFY_SOCKET")
        if not addr:
            return
        if addr.startswith("@"):
            addr = "\0" + addr[1:]
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            sock.sendto(b"READY=1", addr)
            usec = int(os.environ.get("WATCHDOG_USEC", "10000000"))
            while True:
                await asyncio.sleep(usec / 2e6)
                sock.sendto(b"WATCHDOG=1", addr)
        finally:
            sock.close()
