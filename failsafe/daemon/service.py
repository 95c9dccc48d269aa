"""The failsafe daemon: an asyncio service around the pure core.

    async with FailsafeService(settings) as svc:
        await svc.run(stop_event)

Received datagrams are handled at once, in the protocol callback, so that a failure
flag becomes an override in well under a millisecond.  Named tasks in a TaskGroup
send the heartbeat, keep the override stream alive at the control rate (and hold a
safe descent thrust if telemetry goes stale), log counters and feed the systemd
watchdog.  Link-loss timing uses ``time.monotonic()``; the controller's clock is the
vehicle's message timestamps.
"""

from __future__ import annotations

import asyncio
import math
import os
import socket
import time
from collections import Counter
from pathlib import Path

from failsafe import __version__
from failsafe.adapters import make_adapter, name_for_heartbeat
from failsafe.adapters.px4_mavlink import overrides_refused
from failsafe.control.controllers import load_gains
from failsafe.core.detection import FailureDetector
from failsafe.core.linkdelay import LinkDelayEstimator, needed_loop_delay_s
from failsafe.core.machine import ACTIVE_PHASES, Disarm, Event, FailsafeMachine, Override, Phase, Release, SetMode
from failsafe.core.model_detector import FusedDetector, ModelDetector
from failsafe.core.settings import FailsafeSettings
from failsafe.core.telemetry import ActuatorOutputs, Attitude, EscInfo, EscStatus, Position, StateAssembler, predict_sample
from failsafe.daemon.eventlog import EventLog, gcs_text
from failsafe.daemon.tlog import CONTROLLER_CODES, HEADER_PREFIX, PHASE_CODES, TlogWriter
from failsafe.mavlink import bind_udp, dialect, new_parser, parse_datagram
from failsafe.mavlink.codec import (
    Ack,
    AutopilotVersion,
    Codec,
    Imu,
    Landed,
    ParamValue,
    SampleClose,
    Status,
    Text,
    TimesyncReply,
    sign,
)
from failsafe.model.airframe import load_airframe

HIGHRES_FRESH_S = 0.5  # wall: while HIGHRES_IMU arrives this often, it closes each sample
PEER_HOLD_S = 2.0  # wall: the vehicle's address changes only after it has been silent this long
STATS_PERIOD_S = 10.0
BLIND_AFTER_S = 5.0  # wall: no vehicle (or no ESC telemetry) for this long is worth a warning (assumed: 5 telemetry periods of a slow 1 Hz link)
BLIND_REPEAT_S = 30.0  # wall: and it is repeated this often while it lasts
RESUME_BRIDGE_S = 3.0  # wall: the longest the saved safe descent streams without the daemon re-engaging


class ConnectError(ValueError):
    """A bad --connect URL."""


def parse_connect(url: str) -> tuple[str, str, int]:
    """``udpin://HOST:PORT`` (listen) or ``udpout://HOST:PORT`` (send to the vehicle)."""
    scheme, sep, rest = url.partition("://")
    if not sep or scheme not in ("udpin", "udpout"):
        raise ConnectError(f"--connect = {url!r} is not allowed (allowed: udpin://HOST:PORT or udpout://HOST:PORT)")
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise ConnectError(f"--connect = {url!r} has no HOST:PORT (allowed: e.g. udpin://0.0.0.0:14540)")
    try:
        port = int(port_text)
    except ValueError:
        raise ConnectError(f"--connect = {url!r}: port {port_text!r} is not a number (allowed: 1..65535)") from None
    if not 1 <= port <= 65535:
        raise ConnectError(f"--connect = {url!r}: port {port} is out of range (allowed: 1..65535)")
    return scheme, host, port


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, service: FailsafeService):
        self.service = service

    def datagram_received(self, data: bytes, addr) -> None:
        self.service.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        self.service.counters["socket_errors"] += 1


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
        self.flight_name = flight_name  # e.g. the scenario, for the flight log's header and plot titles
        self.log = log or EventLog(settings.log.format)
        self.airframe = load_airframe(settings.path(settings.airframe))
        self.gains = load_gains(settings.control.controller, settings.path(settings.control.gains))
        self.machine = FailsafeMachine(settings, self.airframe, self.gains)
        af = self.airframe
        esc = FailureDetector(
            settings.detection, af.motor_speed_max_rad_s, 4, af.motor_time_constant_up_s, af.motor_time_constant_down_s
        )
        model = ModelDetector(settings.detection.model, af) if settings.detection.model.enabled else None
        self.detector = FusedDetector(esc, model)
        t = settings.telemetry
        self.assembler = StateAssembler(
            t.max_sample_skew_s, t.max_position_m, t.max_speed_m_s, t.max_rate_rad_s, t.max_time_jump_s, t.resync_samples
        )
        ln = settings.link
        self.codec = Codec(ln.system_id, ln.component_id, ln.vehicle_system_id, ln.vehicle_component_id, ln.signing_key)
        self.vehicle_id = (ln.vehicle_system_id, ln.vehicle_component_id)
        # the autopilot seam (failsafe/adapters/): forced by link.autopilot, or chosen from the first
        # HEARTBEAT; until then PX4's (today's path, and the in-repo SITL's)
        self.autopilot_forced = ln.autopilot != "auto"
        self.adapter = make_adapter(ln.autopilot if self.autopilot_forced else "px4", settings)
        self.autopilot_known = self.autopilot_forced
        self.parser = new_parser()
        if ln.signing_key:
            sign(self.parser, ln.signing_key, outgoing=False)
        self.counters: Counter[str] = Counter()
        self.scheme, self.host, self.port = parse_connect(connect or f"udpin://{ln.listen_host}:{ln.listen_port}")
        self.peer: tuple[str, int] | None = (self.host, self.port) if self.scheme == "udpout" else None
        self.peer_seen_wall = -1e9
        if tlog_path is None:
            stamp = time.strftime("%Y%m%d-%H%M%S")
            tlog_path = (
                Path(settings.log.tlog_dir).resolve() / f"failsafe-{stamp}-{os.getpid()}.tlog"
            )  # relative: to the working directory
        self.tlog_path = Path(tlog_path)
        self.tlog: TlogWriter | None = None
        self.transport: asyncio.DatagramTransport | None = None
        self.streaming = False
        self.last_override: Override | None = None
        self.last_override_wall = 0.0
        self.last_sample_wall: float | None = None
        self.highres_wall = -1e9
        self._bundle: list[bytes] | None = None  # frames of the _act call under way (one datagram)
        self.real_sample = None  # the last sample that came from the vehicle (not predicted)
        self.last_fed_wall = -1e9  # wall time the machine last got a sample, real or predicted
        self.predicted_until_s: float | None = None  # sample time of the last prediction fed
        self._predict_timer: asyncio.TimerHandle | None = None
        self.detected_wall: float | None = None
        self.status = Status(False, 0)
        self.seen_status = False  # lockstep registration waits for the vehicle's first HEARTBEAT
        self.lockstep_registered = False
        self._last_counters: dict = {}
        self.stop_reason = "SIGTERM"  # the cli sets the signal's name
        self.signals = 0  # stop signals received (the cli counts them)
        self._resyncs_seen = 0
        self._vehicle_seq: int | None = None  # MAVLink seq of the newest vehicle frame (reordering)
        # restart and resume (failsafe/daemon/resume.py): a pre-bound socket, the saved state, the fast path
        self._sock = sock
        self.resume_state = resume
        self.fast_path = fast_path
        self.state_path = Path(settings.resume.state_file).resolve()  # relative: to the working directory
        self._state_written = -1e9
        self._state_phase: Phase | None = None
        if resume is not None and self.scheme == "udpin":
            self.peer = (str(resume["peer"][0]), int(resume["peer"][1]))  # the vehicle's address before the restart
        self._handler_error_logged = 0.0
        self.started_wall = time.monotonic()
        self.esc_seen_wall = -1e9
        self.blind_warned: dict[str, float] = {}
        self.link_delay = LinkDelayEstimator()
        self._redesign_pending: float | None = None  # the loop delay a redesign is running for
        self._over_design = 0  # consecutive estimates above the design

    # ---- lifecycle ---------------------------------------------------------------------------
    async def __aenter__(self) -> FailsafeService:
        loop = asyncio.get_running_loop()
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
                self.counters["backlog_discarded"] += 1
        elif self.scheme == "udpin":
            sock = bind_udp(self.host, self.port, "failsafe listen port")
        else:
            sock = bind_udp("0.0.0.0", 0, "failsafe local port")
        self.transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self), sock=sock)
        self.adapter.start()  # an adapter with its own output transport (px4-dds) opens it now
        self.tlog = TlogWriter(self.tlog_path)
        self._write_header()
        where = f"{self.scheme}://{self.host}:{self.port}"
        self.log("started", version=__version__, connect=where, autopilot=self.s.link.autopilot, controller=self.s.control.controller, airframe=self.airframe.name, signing=bool(self.s.link.signing_key),
                 rate_hz=self.s.control.rate_hz, lockstep=self.s.link.lockstep, tlog=str(self.tlog_path), phase=self.machine.phase.value)  # fmt: skip
        self._send(self.codec.heartbeat(dialect.MAV_STATE_ACTIVE))
        if self.resume_state is not None:
            fp = self.fast_path
            exec_ms = None if fp is None or fp.first_sent_since_exec_s is None else round(fp.first_sent_since_exec_s * 1e3, 1)
            self.log("resuming", state_age_s=round(self.resume_state["age_s"], 3), phase_before=self.resume_state.get("phase"),
                     failed_motor=self.resume_state.get("failed_motor"), site_ned_m=self.resume_state.get("site_ned_m"),
                     fast_path=fp is not None, fast_path_frames=None if fp is None else fp.sent,
                     fast_path_first_frame_unix_s=None if fp is None else fp.first_sent_unix_s,
                     fast_path_first_frame_since_exec_ms=exec_ms, since_exec_ms=self._since_exec_ms(),
                     note="the safe descent streams until telemetry shows the failure again; then the landing is planned anew")  # fmt: skip
        return self

    @staticmethod
    def _since_exec_ms() -> float | None:
        from failsafe.daemon.resume import process_age_s

        age = process_age_s()
        return None if age is None else round(age * 1e3, 1)

    async def __aexit__(self, exc_type, exc, tb) -> None:
        reason = self.stop_reason if exc_type is None else f"{exc_type.__name__}"
        self._stop_fast_path("daemon stopping")
        self._act(self.machine.shutdown(reason))
        self.adapter.close()
        self.log(
            "stopped", counters={**self.counters, **getattr(self.adapter, "counters", {})}, dropped=dict(self.assembler.dropped)
        )
        if self.transport is not None:
            self.transport.close()
        if self.tlog is not None:
            self.tlog.close()

    async def run(self, stop: asyncio.Event) -> None:
        async with asyncio.TaskGroup() as tg:
            tasks = [
                tg.create_task(self._heartbeat_task(), name="heartbeat"),
                tg.create_task(self._stream_task(), name="override-streamer"),
                tg.create_task(self._stats_task(), name="stats"),
                tg.create_task(self._watchdog_task(), name="sd-watchdog"),
                tg.create_task(self._blind_task(), name="blind-warnings"),
                tg.create_task(self._link_delay_task(), name="link-delay-probe"),
            ]
            if self.fast_path is not None:
                tasks.append(tg.create_task(self._fast_path_task(), name="resume-fast-path"))
            if self.peer is not None:
                self._request_streams()
            await stop.wait()
            await self._finish_landing(stop)
            for t in tasks:
                t.cancel()

    async def _finish_landing(self, stop: asyncio.Event) -> None:
        """A stop never drops a landing: during ENGAGING, LANDING or TOUCHDOWN, go on until it is
        done (or aborted), at most ``shutdown.finish_landing_max_s``; a second signal cuts it short."""
        if self.machine.phase not in ACTIVE_PHASES:
            return
        bound = self.s.shutdown.finish_landing_max_s
        self.log("stop_deferred", phase=self.machine.phase.value, reason=self.stop_reason, bound_s=bound,
                 note="finishing the landing first; a second signal cuts it short")  # fmt: skip
        stop.clear()
        t0 = time.monotonic()
        while self.machine.phase in ACTIVE_PHASES:
            left = bound - (time.monotonic() - t0)
            if left <= 0:
                self.stop_reason = f"{self.stop_reason}, then the {bound:g} s bound"
                self.log("stop_forced", by="bound", bound_s=bound, phase=self.machine.phase.value)
                return
            try:
                await asyncio.wait_for(stop.wait(), min(0.05, left))
            except TimeoutError:
                continue
            self.stop_reason = f"{self.stop_reason}, then a second signal"
            self.log("stop_forced", by="second signal", after_s=round(time.monotonic() - t0, 3), phase=self.machine.phase.value)
            return
        self.log("landing_finished_before_stop", phase=self.machine.phase.value, after_s=round(time.monotonic() - t0, 3))

    # ---- receive ----------------------------------------------------------------------------
    def on_datagram(self, data: bytes, addr) -> None:
        now = time.monotonic()
        self.counters["datagrams"] += 1
        res = parse_datagram(self.parser, data)
        self.counters["bad_frames"] += res.bad
        self.counters["unknown_frames"] += res.unknown
        wall_us = int(time.time() * 1e6)
        for msg in res.messages:
            self.tlog.write(msg.get_msgbuf(), wall_us)
            if (msg.get_srcSystem(), msg.get_srcComponent()) != self.vehicle_id:
                self.counters["foreign_source"] += 1
                continue
            if self.scheme == "udpin" and self.peer != addr:
                first = self.peer is None
                if not first and now - self.peer_seen_wall < PEER_HOLD_S:
                    self.counters["vehicle_id_other_address"] += 1
                    continue  # the vehicle's id from a second address while the first is alive: not the vehicle
                self.peer = addr
                if first:
                    self.log("vehicle_found", address=f"{addr[0]}:{addr[1]}")
                    self._send(self.codec.heartbeat(dialect.MAV_STATE_ACTIVE))
                    self._tell_gcs("vehicle_found", {"version": __version__, "controller": self.s.control.controller})
                    self._request_streams()
            if addr == self.peer:
                self.peer_seen_wall = now
            # a reordering link can deliver an old HEARTBEAT after a newer COMMAND_ACK: its mode is
            # stale (it would abort an ACK-confirmed OFFBOARD), so a HEARTBEAT older than a frame
            # already seen (MAVLink seq, mod 256, less than half a wrap behind) is not acted on
            seq = msg.get_seq()
            behind = (self._vehicle_seq - seq) % 256 if self._vehicle_seq is not None else 0
            if 0 < behind < 128:
                if msg.get_type() == "HEARTBEAT":
                    self.counters["heartbeat_out_of_order"] += 1
                    continue
            else:
                self._vehicle_seq = seq
            if not self.autopilot_known and msg.get_type() == "HEARTBEAT":
                self._identify(int(msg.autopilot))
            try:
                for obj in self.adapter.decode(msg):
                    self._dispatch(obj, now)
            except Exception as exc:  # noqa: BLE001 - nothing from the network may stop the daemon
                self.counters["handler_errors"] += 1
                if now - self._handler_error_logged > STATS_PERIOD_S:
                    self._handler_error_logged = now
                    self.log("handler_error", message=msg.get_type(), error=f"{type(exc).__name__}: {exc}")

    def _identify(self, autopilot: int) -> None:
        """The first HEARTBEAT picks the adapter (link.autopilot = "auto")."""
        self.autopilot_known = True
        name = name_for_heartbeat(autopilot)
        switched = name != self.adapter.name
        if switched:
            self.adapter = make_adapter(name, self.s)
        self.log("autopilot_identified", autopilot=autopilot, adapter=self.adapter.name)
        if switched and self.peer is not None:
            self._request_streams()

    def _dispatch(self, obj, now: float) -> None:
        if obj is None:
            return
        if isinstance(obj, Attitude):
            ok = self.assembler.add_attitude(obj, now)
            self._check_reboot()
            if ok and (now - self.highres_wall > HIGHRES_FRESH_S or self._pair_complete()):
                self._maybe_sample(now)
        elif isinstance(obj, Position):
            ok = self.assembler.add_position(obj, now)
            self._check_reboot()
            if ok and (now - self.highres_wall > HIGHRES_FRESH_S or self._pair_complete()):
                self._maybe_sample(now)
        elif isinstance(obj, SampleClose):
            self.highres_wall = now
            if obj.gyro_frd_rad_s is not None and self.machine.phase is Phase.MONITORING:
                # the model detector's model is the quad on four motors under its own autopilot: held
                # against a birotor it reads the flying pair as failed (an EMERGENCY text to the GCS in
                # every landing); once engaged, a second failure is the ESC evidence's to report.
                # Judged before the sample closes, so a failure this IMU shows is answered by this
                # sample's override (in lockstep the vehicle may otherwise tick on first: 30 ms, not 20)
                for det in self.detector.on_imu(obj.time_s, obj.gyro_frd_rad_s, obj.specific_force_frd_m_s2,
                                                judge=self.machine.height_below_model_min_m() is None):  # fmt: skip
                    self._on_detection(det, now)
            a = self.assembler.attitude
            if a is not None and abs(a.time_s - obj.time_s) < 1e-6:
                self._maybe_sample(now, obj.time_usec)
        elif isinstance(obj, Imu):  # an IMU that closes no sample (ArduPilot's RAW_IMU): the model detector only
            if self.machine.phase is Phase.MONITORING:  # as HIGHRES_IMU: the model is the quad under its own autopilot
                for det in self.detector.on_imu(obj.time_s, obj.gyro_frd_rad_s, obj.specific_force_frd_m_s2,
                                                judge=self.machine.height_below_model_min_m() is None):  # fmt: skip
                    self._on_detection(det, now)
        elif isinstance(obj, EscInfo):
            self.esc_seen_wall = now
            for det in self.detector.on_esc_info(obj):
                self._on_detection(det, now)
        elif isinstance(obj, EscStatus):
            self.esc_seen_wall = now
            if self.machine.phase is Phase.MONITORING:
                # the rpm check holds each motor's rpm against its smooth command under the vehicle's
                # own autopilot; the birotor's commands swing between 0 and full within a motor time
                # constant, and a lost ACTUATOR_OUTPUT_STATUS pairs a stale command with fresh rpm, so
                # once engaged a second failure is reported by ESC flags and STATUSTEXT only
                for det in self.detector.on_esc_status(obj):
                    self._on_detection(det, now)
        elif isinstance(obj, ActuatorOutputs):
            if not self.detector.on_outputs(obj):
                self.counters["outputs_out_of_scale"] += 1
            self.machine.on_outputs(obj.time_s, obj.fractions)  # the state prediction's history before engagement
        elif isinstance(obj, Status):
            self.status = obj
            self.seen_status = True
            self._act(self.machine.on_status(obj.armed, obj.main_mode, None, now))
        elif isinstance(obj, Landed):
            # only the landed state: arming and the mode come from HEARTBEATs (and ACKs), never from
            # what the machine last knew (that may be its initial 'disarmed' when reordered HEARTBEATs were dropped)
            self.machine.on_landed_state(obj.landed_state)
        elif isinstance(obj, Text):
            t = self.assembler.attitude.time_s if self.assembler.attitude else 0.0
            self.log("vehicle_statustext", severity=obj.severity, text=obj.text)
            for det in self.detector.on_statustext(obj.text, t):
                self._on_detection(det, now)
        elif isinstance(obj, Ack):
            self.log("command_ack", command=obj.command, result=obj.result)
            self._act(self.machine.on_ack(obj.command, obj.result, now))
        elif isinstance(obj, AutopilotVersion):
            self._judge_autopilot(obj)
        elif isinstance(obj, ParamValue):
            self._act([Event(name, fields) for name, fields in self.adapter.on_param(obj.name, obj.value)])
        elif isinstance(obj, TimesyncReply):
            self.link_delay.reply(obj.ts1, now)

    def _pair_complete(self) -> bool:
        """Real time: attitude and position of the same instant are both in, so the sample is
        complete without waiting for the HIGHRES_IMU that would close it (on a lossy link that
        message is lost as often as the others: waiting for it loses the whole sample).  In
        lockstep the sample waits for HIGHRES_IMU, whose exact time_usec the override answers."""
        a, p = self.assembler.attitude, self.assembler.position
        return not self.s.link.lockstep and a is not None and p is not None and abs(a.time_s - p.time_s) < 1e-6

    def _on_detection(self, det, now: float) -> None:
        self.detected_wall = now
        acts = self.machine.on_detection(det, now)
        if any(isinstance(a, Event) and a.name == "detection_ignored" for a in acts):
            self.detector.forget(det.motor)  # judge it again once the vehicle is known to fly
        self._act(acts)

    def _maybe_sample(self, now: float, time_usec: int | None = None) -> None:
        sample = self.assembler.take()
        if sample is None:
            return
        if time_usec is not None:
            sample = type(sample)(sample.time_s, time_usec, sample.state)
        real, until = self.real_sample, self.predicted_until_s
        if until is not None and real is not None and real.time_s < sample.time_s <= until + 1e-6:  # float sums: 1 us
            self.counters["samples_late_after_prediction"] += 1  # its step was taken on the prediction
            return
        self.last_sample_wall = now
        self.last_fed_wall = now
        self.real_sample = sample
        self._feed(sample, now)

    def _predict_if_due(self, now: float, period: float) -> bool:
        """Real time, while flying the vehicle: the sample due 1.5 periods after the last one fed
        has not come (lost or late), so the loop steps on a dead-reckoned one (predict_sample)
        for up to telemetry.predict_max_s past the last real sample."""
        m, real = self.machine, self.real_sample
        if (
            self.s.link.lockstep
            or real is None
            or m.last_sample is None
            or m.phase not in ACTIVE_PHASES
            or m.stale
            or now - self.last_fed_wall < 1.5 * period - 1e-4
        ):  # fmt: skip  (stale: the safe descent flies)
            return False
        dt = m.last_sample.time_s + period - real.time_s
        p = m.predictor  # control.predict_state: the airframe model over the commands in flight
        if p is not None:  # the sample due now, by the wall time since the last real one (timers run late)
            dt = max(dt, period * math.floor((now - self.last_sample_wall) / period + 1e-6))
        if dt > (self.s.telemetry.model_predict_max_s if p is not None else self.s.telemetry.predict_max_s) + 1e-9:
            return False
        self.predicted_until_s = real.time_s + dt
        self.last_fed_wall = now
        self.counters["samples_predicted"] += 1
        if p is not None:  # on from the newest sample fed (a blackout is predicted one period at a time)
            base = m.last_sample if m.last_sample.time_s >= real.time_s else real
            if not m.blind and now - self.last_sample_wall > self.s.telemetry.stale_after_s:
                self._act(m.on_blind(now - self.last_sample_wall))
            self._feed(p.predict_sample(base, real.time_s + dt - base.time_s), now, real=False)
        else:
            self._feed(predict_sample(real, dt), now, real=False)
        return True

    def _arm_prediction(self) -> None:
        """Real time, while flying the vehicle: a timer 1.5 control periods after this sample,
        cancelled by the next one; if it fires, the lost sample is predicted."""
        if self._predict_timer is not None:
            self._predict_timer.cancel()
            self._predict_timer = None
        if self.s.link.lockstep or self.s.telemetry.predict_max_s <= 0.0 or self.machine.phase not in ACTIVE_PHASES:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return  # not serving (a sample fed outside the event loop): nothing to time
        period = 1.0 / self.s.control.rate_hz
        self._predict_timer = loop.call_later(1.5 * period, self._on_predict_timer, period)

    def _on_predict_timer(self, period: float) -> None:
        self._predict_timer = None
        try:
            self._predict_if_due(time.monotonic(), period)
        except Exception as exc:  # noqa: BLE001 - a timer callback must not take the loop down
            self.counters["handler_errors"] += 1
            self.log("handler_error", message="prediction", error=f"{type(exc).__name__}: {exc}")

    def _feed(self, sample, now: float, real: bool = True) -> None:
        acts = self.machine.on_sample(sample, now, real=real)
        self._arm_prediction()
        answered = any(isinstance(a, Override) and a.time_usec == sample.time_usec for a in acts)
        self._act(acts)
        if self.machine.internals is not None and self.machine.internals.time_s == sample.time_s:
            self._log_internals(sample.time_usec)
        if self.s.link.lockstep and self.seen_status and (not answered or not self.lockstep_registered):
            # TIMESYNC registers us (the first time) and acknowledges a sample no override answered
            self._send(self.codec.lockstep_ack(sample.time_usec))
            self.lockstep_registered = True

    # ---- act ----------------------------------------------------------------------------------
    def _send_all(self, frames: list[bytes]) -> None:
        for frame in frames:
            self._send(frame)

    def _send(self, frame: bytes) -> None:
        if self._bundle is not None:
            self._bundle.append(frame)  # inside _act: one datagram at its end
            return
        if self.transport is None or self.peer is None:
            self.counters["unsent_no_peer"] += 1
            return
        self.transport.sendto(frame, self.peer)
        self.tlog.write(frame, int(time.time() * 1e6))

    def _act(self, actions) -> None:
        """Carry out the machine's actions.  Their frames go out in one UDP datagram, in order:
        a datagram is delivered whole or not at all, so a mode request (which the machine puts
        behind an override) can never overtake the override stream it depends on; a request
        with no override of its own in the batch (a retry between samples) gets the last
        override again in front of it."""
        if not actions:
            return
        outer = self._bundle is None
        if outer:
            self._bundle = []
        try:
            self._act_each(actions)
        finally:
            if outer:
                frames, self._bundle = self._bundle, None
                copies = self.s.engage.request_datagrams if any(isinstance(a, SetMode) for a in actions) else 1
                self._send_datagram(frames, copies)

    def _send_datagram(self, frames: list[bytes], copies: int = 1) -> None:
        if not frames:
            return
        if self.transport is None or self.peer is None:
            self.counters["unsent_no_peer"] += len(frames)
            return
        data = b"".join(frames)
        for _ in range(copies):
            self.transport.sendto(data, self.peer)
        stamp = int(time.time() * 1e6)
        for frame in frames:
            self.tlog.write(frame, stamp)

    def _act_each(self, actions) -> None:
        overridden = False
        for a in actions:
            if isinstance(a, Event) and a.name == "monitoring":
                self.detector.reset()  # a new flight: every motor may be reported again
            if isinstance(a, Override):
                first = not self.streaming
                self.streaming = True
                self._stop_fast_path("the daemon streams its own overrides")
                self._send_all(self.adapter.output(self.codec, a.time_usec, a.controls))
                overridden = True
                self.last_override = a
                self.last_override_wall = time.monotonic()
                if first:
                    lat = None if self.detected_wall is None else (self.last_override_wall - self.detected_wall) * 1e3
                    self.log("first_override", answers_sample_time_s=a.time_usec * 1e-6, controls=[round(c, 4) for c in a.controls],
                             engage_latency_ms=None if lat is None else round(lat, 3), since_exec_ms=self._since_exec_ms())  # fmt: skip
            elif isinstance(a, SetMode):
                if not overridden and self.last_override is not None:
                    self._send_all(self.adapter.output(self.codec, self.last_override.time_usec, self.last_override.controls))
                    self.last_override_wall = time.monotonic()
                    overridden = True
                self._send_all(self.adapter.request_control(self.codec))
                self.log("set_mode_requested", main_mode=a.main_mode, adapter=self.adapter.name)
            elif isinstance(a, Disarm):
                self._send_all(self.adapter.disarm(self.codec))
                self.log("disarm_requested")
            elif isinstance(a, Release):
                self.streaming = False
                self._send_all(self.adapter.release(self.codec))
                self.log("released", reason=a.reason)
                self._clear_state()
            elif isinstance(a, Event):
                self.adapter.on_event(a.name, a.fields)
                sim = self.machine.last_sample.time_s if self.machine.last_sample else None
                self.log(a.name, **{"sim_time_s": sim, "phase": self.machine.phase.value, **a.fields})
                self._tell_gcs(a.name, a.fields)

    # ---- restart and resume (failsafe/daemon/resume.py) --------------------------------------------
    def _save_state(self, now: float) -> None:
        """While flying the vehicle: the state file, at every phase change and every REFRESH_S."""
        from failsafe.daemon.resume import REFRESH_S, write_state

        m = self.machine
        if m.phase not in ACTIVE_PHASES or self.peer is None or m.birotor is None:
            return
        changed = m.phase is not self._state_phase
        if not changed and now - self._state_written < REFRESH_S:
            return
        t_usec = m.last_sample.time_usec if m.last_sample else 0
        data = {"phase": m.phase.value, "failed_motor": m.detection.motor if m.detection else None,
                "off_motors": list(m.birotor.off_motors), "site_ned_m": list(m.landing.site_ned_m) if m.landing else None,
                "peer": list(self.peer), "listen": [self.host, self.port], "safe_override_hex": self.codec.override(t_usec, self._bridge_controls()).hex()}  # fmt: skip
        try:
            write_state(self.state_path, data, fsync=changed)
        except OSError as exc:
            self.counters["state_write_errors"] += 1
            if changed:
                self.log("state_write_failed", path=str(self.state_path), error=str(exc))
        self._state_written = now
        self._state_phase = m.phase

    def _bridge_controls(self) -> tuple:
        """The saved command for a restart: both running rotors equal at ``resume.bridge_thrust_fraction``
        of the weight (the machine's safe descent, at another thrust)."""
        import math

        af, b = self.airframe, self.machine.birotor
        w = math.sqrt(self.s.resume.bridge_thrust_fraction * af.mass_kg * af.gravity_m_s2 / (2.0 * af.thrust_coeff_n_s2))
        speeds = [0.0] * 4
        speeds[b.plus_motor - 1] = speeds[b.minus_motor - 1] = w
        return tuple(min(1.0, max(0.0, v / af.motor_speed_max_rad_s)) for v in speeds)

    def _clear_state(self) -> None:
        from failsafe.daemon.resume import clear_state

        try:
            clear_state(self.state_path)
        except OSError:
            self.counters["state_write_errors"] += 1
        self._state_phase = None

    def _stop_fast_path(self, why: str) -> None:
        fp, self.fast_path = self.fast_path, None
        if fp is not None:
            sent = fp.stop()
            self.log("fast_path_stopped", reason=why, frames=sent)

    async def _fast_path_task(self) -> None:
        """The saved safe descent bridges the start-up; if no failure shows up in telemetry within
        a few seconds, the vehicle is not ours to fly any more: stop it (the vehicle's own failsafe acts)."""
        await asyncio.sleep(RESUME_BRIDGE_S)
        if self.fast_path is not None:
            self._stop_fast_path(f"no failure seen in {RESUME_BRIDGE_S:g} s of telemetry: handing back")
            self._clear_state()

    def _log_internals(self, time_usec: int) -> None:
        i = self.machine.internals
        b = self.machine.birotor
        vals = [i.time_s, i.plan_time_s, *i.ref_pos_ned_m, *i.pos_ned_m, *i.vel_ned_m_s, i.attitude_error_rad, i.uncontrolled_angle_rad,
                i.yaw_rate_rad_s, *i.motor_cmd_rad_s, i.thrust_cmd_n, float(i.saturated), float(PHASE_CODES[i.phase.value]),
                float(b.plus_motor), float(b.minus_motor), CONTROLLER_CODES[self.s.control.controller]]  # fmt: skip
        self.tlog.write(self.codec.ctrl_record(time_usec, vals), int(time.time() * 1e6))

    def _request_streams(self) -> None:
        """Every stream the daemon needs beyond the vehicle's defaults (the adapter's); again after a vehicle reboot."""
        self.counters["stream_requests"] += 1
        self._send_all(self.adapter.stream_requests(self.codec))

    def _write_header(self) -> None:
        """The flight log's header (log-only STATUSTEXTs): what `failsafe plot` puts in its title."""
        for key, value in (("version", __version__), ("airframe", self.airframe.name), ("controller", self.s.control.controller),
                           ("name", self.flight_name or "")):  # fmt: skip
            if value:
                self.tlog.write(self.codec.log_statustext(f"{HEADER_PREFIX}{key}={value}"), int(time.time() * 1e6))

    # ---- what the GCS hears -----------------------------------------------------------------
    def _tell_gcs(self, event: str, fields: dict) -> None:
        """STATUSTEXT for an event, on the vehicle link: the autopilot forwards it to the GCS."""
        said = gcs_text(event, fields)
        if said is not None:
            for frame in self.codec.statustext(*said):
                self._send(frame)

    def _judge_autopilot(self, v: AutopilotVersion) -> None:
        self._maybe_px4_dds(v)
        why = self.adapter.refuses(self.status.autopilot, v.flight_sw_version)
        if why is not None and "overrides_unsupported" not in self.blind_warned:
            self.blind_warned["overrides_unsupported"] = time.monotonic()
            self._act([Event("overrides_unsupported", {"autopilot": why, "flight_sw_version": f"0x{v.flight_sw_version:08x}"})])

    def _maybe_px4_dds(self, v: AutopilotVersion) -> None:
        """link.autopilot = "auto": a PX4 of v1.14 or later takes no SET_ACTUATOR_CONTROL_TARGET, so with a
        [px4_dds] table in the config the daemon switches to the px4-dds adapter (only while monitoring)."""
        if (
            self.autopilot_forced
            or self.adapter.name != "px4"
            or self.s.px4_dds is None
            or self.machine.phase is not Phase.MONITORING
        ):
            return
        if (
            self.status.autopilot != dialect.MAV_AUTOPILOT_PX4
            or overrides_refused(dialect.MAV_AUTOPILOT_PX4, v.flight_sw_version) is None
        ):
            return
        self.adapter.close()
        self.adapter = make_adapter("px4-dds", self.s)
        self.adapter.start()
        f = v.flight_sw_version
        self.log("autopilot_identified", autopilot=self.status.autopilot, adapter=self.adapter.name,
                 by=f"AUTOPILOT_VERSION v{f >> 24 & 0xFF}.{f >> 16 & 0xFF}.{f >> 8 & 0xFF}")  # fmt: skip
        if self.peer is not None:
            self._request_streams()

    def _blind_check(self, now: float) -> None:
        """Warn while no vehicle is heard on the port, or the vehicle sends no ESC telemetry."""
        vehicle_silent_s = now - max(self.started_wall, self.peer_seen_wall)
        esc_silent_s = now - max(self.started_wall, self.esc_seen_wall)
        if vehicle_silent_s >= BLIND_AFTER_S:
            where = f"{self.scheme}://{self.host}:{self.port}"
            self._warn_blind("no_vehicle", now, {"silent_s": round(vehicle_silent_s, 1), "connect": where,
                                                 "note": "nothing from the vehicle: it cannot be protected"})  # fmt: skip
        elif esc_silent_s >= BLIND_AFTER_S:
            self._warn_blind("no_esc_telemetry", now, {"silent_s": round(esc_silent_s, 1),
                                                       "note": "no ESC_STATUS or ESC_INFO: motor failures cannot be detected"})  # fmt: skip
        for name, silent in (("no_vehicle", vehicle_silent_s), ("no_esc_telemetry", esc_silent_s)):
            if silent < BLIND_AFTER_S and self.blind_warned.pop(name, None) is not None:
                self.log(f"{name}_cleared")

    def _warn_blind(self, name: str, now: float, fields: dict) -> None:
        last = self.blind_warned.get(name)
        if last is None or now - last >= BLIND_REPEAT_S:
            self.blind_warned[name] = now
            self._act([Event(name, fields)])

    def _check_reboot(self) -> None:
        if self.assembler.resyncs != self._resyncs_seen:
            self._resyncs_seen = self.assembler.resyncs
            self.log(
                "vehicle_clock_resync",
                note="its clock jumped and the new one persists (a reboot, or a backlog read after our restart): every stream is requested again",
            )
            self._request_streams()

    # ---- tasks ----------------------------------------------------------------------------------
    async def _heartbeat_task(self) -> None:
        period = 1.0 / self.s.link.heartbeat_hz
        while True:
            await asyncio.sleep(period)
            state = dialect.MAV_STATE_ACTIVE if self.machine.phase is Phase.MONITORING else dialect.MAV_STATE_CRITICAL
            self._send(self.codec.heartbeat(state))

    async def _stream_task(self) -> None:
        period = 1.0 / self.s.control.rate_hz
        stale_after = self.s.telemetry.stale_after_s
        while True:
            await asyncio.sleep(period)
            if not self.streaming:
                continue
            now = time.monotonic()
            self._act(self.machine.tick(now))  # the OFFBOARD request and its retries, with or without samples
            self._save_state(now)
            age = now - (self.last_sample_wall or now)
            blind_ok = self.machine.predictor is not None and age <= self.s.telemetry.model_predict_max_s
            if not self.s.link.lockstep and age > stale_after and not blind_ok:  # else flown on the model's prediction
                self._act(self.machine.on_stale(age, now))
            elif now - self.last_override_wall >= period and self.last_override is not None:
                self._send_all(self.adapter.output(self.codec, self.last_override.time_usec, self.last_override.controls))
                self.last_override_wall = now

    async def _link_delay_task(self) -> None:
        """Probe the link's round trip; when the loop needs more delay than the controllers were
        designed for, design them again for it (in a thread, while monitoring only)."""
        period = self.s.control.link_probe_period_s
        if period <= 0.0 or self.s.link.lockstep:  # lockstep reads TIMESYNC as sample acknowledgements
            return
        while True:
            await asyncio.sleep(period)
            if self.peer is None:
                continue
            now = time.monotonic()
            stamp = time.monotonic_ns()
            self.link_delay.sent(stamp, now)
            self._send(self.codec.timesync_probe(stamp))
            est = self.link_delay.estimate()
            if est is None:
                continue
            c = self.s.control
            need = needed_loop_delay_s(est, c.sample_age_s, c.output_period_s, round_trip=c.predict_state)
            self._over_design = self._over_design + 1 if need > self.machine.loop_delay_s + 1e-9 else 0
            if self._over_design >= 3 and self._redesign_pending is None and self.machine.phase is Phase.MONITORING:
                self._redesign_pending = need
                self.log("link_delay_exceeds_design", rtt_median_ms=round(est.rtt_median_s * 1e3, 1),
                         rtt_p95_ms=round(est.rtt_p95_s * 1e3, 1), designed_ms=round(self.machine.loop_delay_s * 1e3, 1),
                         redesign_ms=round(need * 1e3, 1))  # fmt: skip
                controllers = await asyncio.to_thread(self.machine.design_controllers, need)
                if self.machine.use_controllers(controllers, need):
                    self.log("loop_redesigned", loop_delay_ms=round(need * 1e3, 1))
                self._redesign_pending = None
                self._over_design = 0

    async def _blind_task(self) -> None:
        while True:
            await asyncio.sleep(1.0)
            self._blind_check(time.monotonic())

    async def _stats_task(self) -> None:
        while True:
            await asyncio.sleep(STATS_PERIOD_S)
            snap = {**self.counters, **{f"dropped_{k}": v for k, v in self.assembler.dropped.items()}}
            if snap != self._last_counters:
                self._last_counters = snap
                self.log("counters", **snap)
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
