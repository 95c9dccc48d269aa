"""The daemon's flight policy, sans-IO: datagrams and timer ticks in, actions out.

    core = DaemonCore(settings, airframe, gains, connect="udpin://127.0.0.1:14540", now_s=clock())
    actions = core.receive(data, addr, clock())     # a datagram from the vehicle's link
    actions = core.stream_tick(clock())             # and the other ticks: heartbeat, blind check, ...

Like h11 or wsproto, the core owns no socket, task, timer, file or clock: the caller
(:mod:`failsafe.daemon.service`) carries out what it returns, in order:

* :class:`Send`: one UDP datagram (the frames joined, sent ``copies`` times) to ``to``;
* :class:`Publish`: one motor command on the DDS transport (``px4-dds``);
* :class:`Log`: one event-log line (with the typed :class:`~failsafe.core.events.Event` when it is one);
* :class:`Record`: one frame for the flight log (.tlog), received or sent;
* :class:`SaveState` / :class:`ClearState`: the restart state file (:mod:`failsafe.daemon.resume`);
* :class:`StopFastPath`: stop the restart bridge (the daemon streams its own commands now);
* :class:`Redesign`: design the controllers for a measured loop delay, off the event loop, then
  :meth:`DaemonCore.redesigned`;
* :class:`PredictionTimer`: (re)arm the one-shot timer that calls :meth:`DaemonCore.prediction_due`
  (``after_s`` None: cancel it);
* :class:`UseTransport`: the adapter's output transport changed (``"dds"``: open the DDS transport);
* :class:`OffboardStream`: pause or resume the DDS transport's OffboardControlMode heartbeat (``px4-dds``: paused
  while another controller flies the vehicle in OFFBOARD, so that PX4 does not take our direct_actuator mode).

Time comes in with every call (``now_s``, monotonic seconds, for timeouts and the link's lateness);
the one exception is :attr:`DaemonCore.clock`, an injected callable read when the first override
leaves, so that the engagement latency includes the core's own work.  The controller's clock is the
vehicle's message timestamps.  Every frame of one batch of machine actions goes in one datagram, so
a request to fly the vehicle can never overtake the override stream it depends on.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from failsafe import __version__
from failsafe.adapters import make_adapter, name_for_heartbeat
from failsafe.adapters.base import DdsMotors
from failsafe.adapters.px4_mavlink import overrides_refused
from failsafe.core import events as ev
from failsafe.core.detection import FailureDetector
from failsafe.core.learning import HoverThrustEstimator, Learner
from failsafe.core.linkdelay import LinkDelayEstimator, needed_loop_delay_s
from failsafe.core.machine import ACTIVE_PHASES, Disarm, FailsafeMachine, Override, Phase, Release, RequestControl
from failsafe.core.messages import (
    Ack,
    ActuatorOutputs,
    Attitude,
    AutopilotVersion,
    EscInfo,
    EscStatus,
    Imu,
    Landed,
    ParamValue,
    Position,
    SampleClose,
    Status,
    Text,
    TimesyncReply,
)
from failsafe.core.model_detector import FusedDetector, ModelDetector
from failsafe.core.settings import FailsafeSettings
from failsafe.core.telemetry import StateAssembler, predict_sample
from failsafe.daemon.tlog import CONTROLLER_CODES, HEADER_PREFIX, PHASE_CODES
from failsafe.mavlink import dialect, new_parser, parse_connect, parse_datagram
from failsafe.mavlink.codec import Codec, sign
from failsafe.model.airframe import Airframe

HIGHRES_FRESH_S = 0.5  # wall: while HIGHRES_IMU arrives this often, it closes each sample
PEER_HOLD_S = 2.0  # wall: the vehicle's address changes only after it has been silent this long
REQUESTS_AGAIN_MAX = 30  # an unanswered request of the adapter's is sent again each second, this many times at most
STATS_PERIOD_S = 10.0  # wall: how often the counters are logged (when they changed), and handler errors at most
BLIND_AFTER_S = 5.0  # wall: no vehicle (or no ESC telemetry) for this long is worth a warning (assumed: 5 telemetry periods of a slow 1 Hz link)
BLIND_REPEAT_S = 30.0  # wall: and it is repeated this often while it lasts
RESUME_BRIDGE_S = 3.0  # wall: the longest the saved safe descent streams without the daemon re-engaging
STATE_REFRESH_S = 0.5  # wall: how often the state file is rewritten while the daemon flies (failsafe/daemon/resume.py)


# ---- actions --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Send:
    """One datagram: ``frames`` joined, to ``to``, ``copies`` times (a request to fly the vehicle goes more than once)."""

    frames: tuple[bytes, ...]
    to: tuple[str, int]
    copies: int = 1


@dataclass(frozen=True)
class Publish:
    """One motor command on the DDS transport (``ActuatorMotors.control``)."""

    values: tuple[float, ...]


@dataclass(frozen=True)
class Log:
    """One event-log line; ``event`` is the typed event it reports, if it is one."""

    name: str
    fields: dict
    event: ev.Event | None = None


@dataclass(frozen=True)
class Record:
    """One frame for the flight log (.tlog); the I/O layer stamps it with its wall clock."""

    frame: bytes


@dataclass(frozen=True)
class SaveState:
    data: dict
    fsync: bool


@dataclass(frozen=True)
class ClearState:
    pass


@dataclass(frozen=True)
class StopFastPath:
    reason: str


@dataclass(frozen=True)
class Redesign:
    """Design the controllers for this loop delay and learned hover thrust (None: the one in use), off the
    event loop, then :meth:`DaemonCore.redesigned`."""

    loop_delay_s: float
    hover_thrust_scale: float | None = None


@dataclass(frozen=True)
class PredictionTimer:
    after_s: float | None


@dataclass(frozen=True)
class UseTransport:
    transport: str  # the adapter's: "mavlink" (nothing to open) or "dds"


@dataclass(frozen=True)
class OffboardStream:
    on: bool


Address = tuple[str, int]


class DaemonCore:
    """The daemon's policy for one vehicle link (see the module docstring)."""

    def __init__(
        self,
        settings: FailsafeSettings,
        airframe: Airframe,
        gains,
        *,
        now_s: float,
        connect: str | None = None,
        resume: dict | None = None,
        fast_path: bool = False,
        exec_t0_s: float | None = None,
        flight_name: str | None = None,
        clock: Callable[[], float] | None = None,
    ):
        self.s = settings
        self.airframe = airframe
        self.flight_name = flight_name  # e.g. the scenario, for the flight log's header and plot titles
        self.clock = clock if clock is not None else (lambda: now_s)
        self.exec_t0_s = exec_t0_s  # the clock's reading at the process's exec (restart timings), if known
        self.machine = FailsafeMachine(settings, airframe, gains)
        af = airframe
        esc = FailureDetector(
            settings.detection, af.motor_speed_max_rad_s, 4, af.motor_time_constant_up_s, af.motor_time_constant_down_s
        )
        model = ModelDetector(settings.detection.model, af) if settings.detection.model.enabled else None
        self.detector = FusedDetector(esc, model)
        ls = settings.learning
        self.learner = Learner(ls, HoverThrustEstimator(ls, af)) if ls.enabled and model is not None else None
        self.learn_warned = False  # the GCS was told this flight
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
        self.adapter = make_adapter(ln.autopilot if self.autopilot_forced else "px4", settings, airframe)
        self.autopilot_known = self.autopilot_forced
        self.parser = new_parser()
        if ln.signing_key:
            sign(self.parser, ln.signing_key, outgoing=False)
        self.counters: Counter[str] = Counter()
        self.scheme, self.host, self.port = parse_connect(connect or f"udpin://{ln.listen_host}:{ln.listen_port}")
        self.peer: Address | None = (self.host, self.port) if self.scheme == "udpout" else None
        if resume is not None and self.scheme == "udpin":
            self.peer = (str(resume["peer"][0]), int(resume["peer"][1]))  # the vehicle's address before the restart
        self.peer_seen_s = -1e9
        self.fast_path = fast_path  # the restart bridge streams (failsafe/daemon/resume.py) until we do
        self.streaming = False
        self.last_override: Override | None = None
        self.last_override_s = 0.0
        self.last_sample_s: float | None = None
        self.highres_s = -1e9
        self.real_sample = None  # the last sample that came from the vehicle (not predicted)
        self.last_fed_s = -1e9  # when the machine last got a sample, real or predicted
        self.predicted_until_s: float | None = None  # sample time of the last prediction fed
        self.detected_s: float | None = None
        self.status = Status(False, False, 0, dialect.MAV_AUTOPILOT_PX4)
        self.seen_status = False  # lockstep registration waits for the vehicle's first HEARTBEAT
        self.lockstep_registered = False
        self._last_counters: dict = {}
        self._resyncs_seen = 0
        self._vehicle_seq: int | None = None  # MAVLink seq of the newest vehicle frame (reordering)
        self._state_written_s = -1e9
        self._state_phase: Phase | None = None
        self._handler_error_logged_s = -1e9
        self.started_s = now_s
        self.esc_seen_s = -1e9
        self.blind_warned: dict[str, float] = {}
        self.link_delay = LinkDelayEstimator()
        self._redesign_pending: float | None = None  # the loop delay a redesign is running for
        self._over_design = 0  # consecutive estimates above the design
        self._timer_armed = False  # a PredictionTimer is armed
        self.standing_off = False  # px4-dds: another controller flies OFFBOARD, our OffboardControlMode paused
        # restarted mid-landing (a state file): an OFFBOARD seen before we engage again is ours, not another's
        self.resumed_landing = resume is not None
        self._out: list = []  # the actions of the call under way
        self._bundle: list[bytes] | None = None  # the frames of the machine batch under way (one datagram)
        self._resume_note = self._resume_learned(resume)  # logged by start()

    # ---- the calls ------------------------------------------------------------------------------
    @property
    def where(self) -> str:
        return f"{self.scheme}://{self.host}:{self.port}"

    @property
    def flying(self) -> bool:
        """The daemon flies the vehicle (ENGAGING, LANDING or TOUCHDOWN): a stop waits for the landing."""
        return self.machine.phase in ACTIVE_PHASES

    def start(self, now_s: float, *, tlog: str = "") -> list:
        """At start: the log's first line, the flight log's header, the first HEARTBEAT (and the streams, when
        the vehicle's address is known: udpout, or a restart)."""
        out = self._begin()
        if self.adapter.transport != "mavlink":
            out.append(UseTransport(self.adapter.transport))
        for key, value in (("version", __version__), ("airframe", self.airframe.name), ("controller", self.s.control.controller),
                           ("name", self.flight_name or "")):  # fmt: skip
            if value:
                out.append(Record(self.codec.log_statustext(f"{HEADER_PREFIX}{key}={value}")))
        self._log("started", version=__version__, connect=self.where, autopilot=self.s.link.autopilot, controller=self.s.control.controller,
                  airframe=self.airframe.name, signing=bool(self.s.link.signing_key), rate_hz=self.s.control.rate_hz,
                  lockstep=self.s.link.lockstep, tlog=tlog, phase=self.machine.phase.value)  # fmt: skip
        if self._resume_note is not None:
            self._log(self._resume_note[0], **self._resume_note[1])
        self._send(self.codec.heartbeat(dialect.MAV_STATE_ACTIVE))
        if self.peer is not None:
            self._request_streams()
        return self._end()

    def receive(self, data: bytes, addr: Address, now_s: float) -> list:
        """A datagram from ``addr`` on the vehicle link.  Nothing in it can raise: a handler's error is counted."""
        self._begin()
        self.counters["datagrams"] += 1
        res = parse_datagram(self.parser, data)
        self.counters["bad_frames"] += res.bad
        self.counters["unknown_frames"] += res.unknown
        for msg in res.messages:
            self._out.append(Record(msg.get_msgbuf()))
            self._message(msg, addr, now_s)
        return self._end()

    def heartbeat(self, now_s: float) -> list:
        self._begin()
        state = dialect.MAV_STATE_ACTIVE if self.machine.phase is Phase.MONITORING else dialect.MAV_STATE_CRITICAL
        self._send(self.codec.heartbeat(state))
        return self._end()

    def stream_tick(self, now_s: float) -> list:
        """Every control period: the engagement handshake's retries, the state file, and the override stream
        kept alive (the safe descent thrust when telemetry is stale and no prediction may fly it)."""
        self._begin()
        if not self.streaming:
            return self._end()
        period = 1.0 / self.s.control.rate_hz
        self._act(self.machine.tick(now_s), now_s)
        self._save_state(now_s)
        age = now_s - (self.last_sample_s if self.last_sample_s is not None else now_s)
        blind_ok = self.machine.predictor is not None and age <= self.s.telemetry.model_predict_max_s
        if not self.s.link.lockstep and age > self.s.telemetry.stale_after_s and not blind_ok:
            self._act(self.machine.on_stale(age, now_s), now_s)  # else flown on the model's prediction
        elif now_s - self.last_override_s >= period and self.last_override is not None:
            self._output(self.last_override, now_s, into=None)
        return self._end()

    def prediction_due(self, now_s: float) -> list:
        """The prediction timer fired: the sample that was due has not come (lost or late)."""
        self._begin()
        self._timer_armed = False
        try:
            self._predict_if_due(now_s, 1.0 / self.s.control.rate_hz)
        except Exception as exc:  # noqa: BLE001 - a timer's work must not take the daemon down
            self.counters["handler_errors"] += 1
            self._log("handler_error", message="prediction", error=f"{type(exc).__name__}: {exc}")
        return self._end()

    def blind_check(self, now_s: float) -> list:
        """Warn while no vehicle is heard on the port, or the vehicle sends no ESC telemetry."""
        self._begin()
        vehicle_silent_s = now_s - max(self.started_s, self.peer_seen_s)
        esc_silent_s = now_s - max(self.started_s, self.esc_seen_s)
        if vehicle_silent_s >= BLIND_AFTER_S:
            self._warn_blind(ev.NoVehicle(round(vehicle_silent_s, 1), self.where), now_s)
        elif esc_silent_s >= BLIND_AFTER_S:
            self._warn_blind(ev.NoEscTelemetry(round(esc_silent_s, 1), self.s.detection.model.enabled), now_s)
        for name, silent in (("no_vehicle", vehicle_silent_s), ("no_esc_telemetry", esc_silent_s)):
            if silent < BLIND_AFTER_S and self.blind_warned.pop(name, None) is not None:
                self._log(f"{name}_cleared")
        if (
            self.counters["stream_requests"]
            and vehicle_silent_s < BLIND_AFTER_S
            and self.counters["requests_again"] < REQUESTS_AGAIN_MAX
        ):
            again = self.adapter.pending_requests(self.codec)  # a request whose answer was lost (UDP)
            if again:
                self.counters["requests_again"] += 1
                self._send_all(again)
        return self._end()

    def dds_publishers(self, others: dict[str, int], now_s: float) -> list:
        """The DDS transport's count of other writers on each command topic (``Px4DdsTransport.other_publishers``):
        the first on a topic is an event and a CRITICAL GCS text (repeated every BLIND_REPEAT_S while it lasts),
        its end is logged."""
        self._begin()
        for topic, n in others.items():
            key = f"dds_other_publisher:{topic}"
            if n > 0:
                self._warn_blind(ev.OtherDdsPublisher(topic, n), now_s, key)
            elif self.blind_warned.pop(key, None) is not None:
                self._log("dds_other_publisher_cleared", topic=topic)
        return self._end()

    def probe_link(self, now_s: float, stamp_ns: int) -> list:
        """A TIMESYNC round-trip probe; when the loop needs more delay than the controllers were designed
        for (three probes running), a :class:`Redesign` for it (while monitoring only)."""
        self._begin()
        if self.peer is None:
            return self._end()
        self.link_delay.sent(stamp_ns, now_s)
        self._send(self.codec.timesync_probe(stamp_ns))
        est = self.link_delay.estimate()
        if est is None:
            return self._end()
        c = self.s.control
        need = needed_loop_delay_s(est, c.sample_age_s, c.output_period_s, round_trip=c.predict_state)
        self._over_design = self._over_design + 1 if need > self.machine.loop_delay_s + 1e-9 else 0
        if self._over_design >= 3 and self._redesign_pending is None and self.machine.phase is Phase.MONITORING:
            self._redesign_pending = need
            self._log("link_delay_exceeds_design", rtt_median_ms=round(est.rtt_median_s * 1e3, 1), rtt_p95_ms=round(est.rtt_p95_s * 1e3, 1),
                      designed_ms=round(self.machine.loop_delay_s * 1e3, 1), redesign_ms=round(need * 1e3, 1))  # fmt: skip
            self._out.append(Redesign(need))
        return self._end()

    def design(self, loop_delay_s: float, hover_thrust_scale: float | None = None) -> dict:
        """The controllers for ``loop_delay_s`` and a learned hover thrust (pure, milliseconds each: the caller
        runs it off its event loop)."""
        return self.machine.design_controllers(loop_delay_s, hover_thrust_scale)

    def redesigned(self, controllers: dict, loop_delay_s: float, hover_thrust_scale: float | None = None) -> list:
        """The controllers a :class:`Redesign` designed: used unless a landing began meanwhile."""
        self._begin()
        if self.machine.use_controllers(controllers, loop_delay_s, hover_thrust_scale):
            self._log("loop_redesigned", loop_delay_ms=round(loop_delay_s * 1e3, 1),
                      hover_thrust_scale=round(self.machine.hover_thrust_scale, 4))  # fmt: skip
        self._redesign_pending = None
        self._over_design = 0
        return self._end()

    def fast_path_expired(self) -> list:
        """The restart bridge ran ``RESUME_BRIDGE_S`` and no failure showed up in telemetry: the vehicle is not
        ours to fly any more (its own failsafe acts)."""
        self._begin()
        if self.fast_path:
            self._stop_fast_path(f"no failure seen in {RESUME_BRIDGE_S:g} s of telemetry: handing back")
            self._out.append(ClearState())
            self._state_phase = None
        return self._end()

    def stats(self) -> list:
        """Every ``STATS_PERIOD_S``: the counters, when they changed."""
        self._begin()
        snap = {**self.counters, **{f"dropped_{k}": v for k, v in self.assembler.dropped.items()}}
        if snap != self._last_counters:
            self._last_counters = snap
            self._log("counters", **snap)
        return self._end()

    def shutdown(self, reason: str, now_s: float) -> list:
        """The daemon stops: what is handed back, and the last counters."""
        self._begin()
        self._stop_fast_path("daemon stopping")
        self._act(self.machine.shutdown(reason), now_s)
        self._report_peak("stopped", now_s)
        counters = {**self.counters, **getattr(self.adapter, "counters", {})}
        self._log("stopped", counters=counters, dropped=dict(self.assembler.dropped))
        return self._end()

    # ---- one message ---------------------------------------------------------------------------------
    def _message(self, msg, addr: Address, now_s: float) -> None:
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self.vehicle_id:
            self.counters["foreign_source"] += 1
            return
        if self.scheme == "udpin" and self.peer != addr:
            first = self.peer is None
            if not first and now_s - self.peer_seen_s < PEER_HOLD_S:
                self.counters["vehicle_id_other_address"] += 1
                return  # the vehicle's id from a second address while the first is alive: not the vehicle
            self.peer = addr
            if first:
                self._send(self.codec.heartbeat(dialect.MAV_STATE_ACTIVE))
                self._act([ev.VehicleFound(f"{addr[0]}:{addr[1]}", __version__, self.s.control.controller)], now_s)
                self._request_streams()
        if addr == self.peer:
            self.peer_seen_s = now_s
        # a reordering link can deliver an old HEARTBEAT after a newer COMMAND_ACK: its mode is
        # stale (it would abort an ACK-confirmed engagement), so a HEARTBEAT older than a frame
        # already seen (MAVLink seq, mod 256, less than half a wrap behind) is not acted on
        seq = msg.get_seq()
        behind = (self._vehicle_seq - seq) % 256 if self._vehicle_seq is not None else 0
        if 0 < behind < 128:
            if msg.get_type() == "HEARTBEAT":
                self.counters["heartbeat_out_of_order"] += 1
                return
        else:
            self._vehicle_seq = seq
        if not self.autopilot_known and msg.get_type() == "HEARTBEAT":
            self._identify(int(msg.autopilot))
        try:
            for obj in self.adapter.decode(msg):
                self._dispatch(obj, now_s)
        except Exception as exc:  # noqa: BLE001 - nothing from the network may stop the daemon
            self.counters["handler_errors"] += 1
            if now_s - self._handler_error_logged_s > STATS_PERIOD_S:
                self._handler_error_logged_s = now_s
                self._log("handler_error", message=msg.get_type(), error=f"{type(exc).__name__}: {exc}")

    def _identify(self, autopilot: int) -> None:
        """The first HEARTBEAT picks the adapter (link.autopilot = "auto")."""
        self.autopilot_known = True
        name = name_for_heartbeat(autopilot)
        switched = name != self.adapter.name
        if switched:
            self._use_adapter(name)
        self._log("autopilot_identified", autopilot=autopilot, adapter=self.adapter.name)
        if switched and self.peer is not None:
            self._request_streams()

    def _use_adapter(self, name: str) -> None:
        before = self.adapter.transport
        self.adapter = make_adapter(name, self.s, self.airframe)
        if self.adapter.transport != before:
            self._out.append(UseTransport(self.adapter.transport))

    def _dispatch(self, obj, now_s: float) -> None:
        m = self.machine
        if isinstance(obj, Attitude):
            ok = self.assembler.add_attitude(obj, now_s)
            self._check_reboot()
            if ok and (now_s - self.highres_s > HIGHRES_FRESH_S or self._pair_complete()):
                self._maybe_sample(now_s)
        elif isinstance(obj, Position):
            ok = self.assembler.add_position(obj, now_s)
            self._check_reboot()
            if ok and (now_s - self.highres_s > HIGHRES_FRESH_S or self._pair_complete()):
                self._maybe_sample(now_s)
        elif isinstance(obj, SampleClose):
            self.highres_s = now_s
            if obj.gyro_frd_rad_s is not None:
                self._model_imu(obj.time_s, obj.gyro_frd_rad_s, obj.specific_force_frd_m_s2, now_s)
            a = self.assembler.attitude
            if a is not None and abs(a.time_s - obj.time_s) < 1e-6:
                self._maybe_sample(now_s, obj.time_usec)
        elif isinstance(obj, Imu):  # an IMU that closes no sample (ArduPilot's RAW_IMU): the model detector only
            self._model_imu(obj.time_s, obj.gyro_frd_rad_s, obj.specific_force_frd_m_s2, now_s)
        elif isinstance(obj, EscInfo):
            self.esc_seen_s = now_s
            for det in self.detector.on_esc_info(obj):
                self._on_detection(det, now_s)
        elif isinstance(obj, EscStatus):
            self.esc_seen_s = now_s
            if m.phase is Phase.MONITORING:
                # the rpm check holds each motor's rpm against its smooth command under the vehicle's
                # own autopilot; the birotor's commands swing between 0 and full within a motor time
                # constant, and a lost ACTUATOR_OUTPUT_STATUS pairs a stale command with fresh rpm, so
                # once engaged a second failure is reported by ESC flags and STATUSTEXT only
                for det in self.detector.on_esc_status(obj):
                    self._on_detection(det, now_s)
        elif isinstance(obj, ActuatorOutputs):
            if not self.detector.on_outputs(obj):
                self.counters["outputs_out_of_scale"] += 1
            m.on_outputs(obj.time_s, obj.fractions)  # the state prediction's history before engagement
        elif isinstance(obj, Status):
            was_armed = self.seen_status and self.status.armed
            self.status = obj
            self.seen_status = True
            self._act(m.on_status(obj.armed, obj.companion, obj.mode, None, now_s), now_s)
            if was_armed and not obj.armed:
                self._report_peak("disarmed", now_s)
                if self.learner is not None:  # the next flight learns again (a battery, a payload): the loop keeps its design
                    self.learner.estimator.reset()
                    self.learner.told = False
                    self.learn_warned = False
            self._stand_off(obj, now_s)
        elif isinstance(obj, Landed):
            # only the landed state: arming and the mode come from HEARTBEATs (and ACKs), never from
            # what the machine last knew (that may be its initial 'disarmed' when reordered HEARTBEATs were dropped)
            m.on_landed_state(obj.landed_state)
        elif isinstance(obj, Text):
            t = self.assembler.attitude.time_s if self.assembler.attitude else 0.0
            self._log("vehicle_statustext", severity=obj.severity, text=obj.text)
            for det in self.detector.on_statustext(obj.text, t):
                self._on_detection(det, now_s)
        elif isinstance(obj, Ack):
            self._log("command_ack", command=obj.command, result=obj.result)
            self._act(m.on_ack(obj.command, obj.result, now_s), now_s)
        elif isinstance(obj, AutopilotVersion):
            self._judge_autopilot(obj, now_s)
        elif isinstance(obj, ParamValue):
            self._act(self.adapter.on_param(obj.name, obj.value), now_s)
        elif isinstance(obj, TimesyncReply):
            self.link_delay.reply(obj.ts1, now_s)

    def _model_imu(self, time_s: float, gyro, specific_force, now_s: float) -> None:
        """The model detector's IMU sample, judged while monitoring only: its model is the quad on four motors
        under its own autopilot's outputs, and held against a birotor it reads the flying pair as failed (an
        EMERGENCY text to the GCS in every landing); once engaged, the machine's pair monitor judges the IMU
        against our own commands instead.
        Judged before the sample closes, so a failure this IMU shows is answered by this sample's override
        (in lockstep the vehicle may otherwise tick on first: 30 ms, not 20)."""
        if self.machine.phase is not Phase.MONITORING:
            self._act(self.machine.on_imu(time_s, gyro, specific_force), now_s)  # the pair monitor (machine.py)
            return
        judge = self.machine.height_below_model_min_m() is None
        for det in self.detector.on_imu(time_s, gyro, specific_force, judge=judge):
            self._on_detection(det, now_s)
        last = self.machine.last_sample
        if (self.learner is not None and judge and last is not None
                and math.hypot(*last.state.vel_ned_m_s[:2]) <= self.s.learning.max_horizontal_speed_m_s
                and self.learner.estimator.update_from(self.detector.model.state, time_s)):  # fmt: skip
            self._maybe_learned(now_s)
        for d in self.detector.take_degraded():  # a warning: the autopilot still flies it as a quad
            self._act([ev.MotorDegraded(d.motor, d.lost_thrust_fraction, d.explained, d.time_s)], now_s)

    def _stand_off(self, status: Status, now_s: float) -> None:
        """OFFBOARD while we monitor is another controller's (a GCS, an offboard node): PX4 takes the latest
        OffboardControlMode of any source, so our direct_actuator heartbeat would take the attitude control from
        it (measured: PX4 flew on no allocator and flipped).  The heartbeat pauses until it leaves OFFBOARD, or
        until we engage (:meth:`_act_each`, RequestControl)."""
        if self.adapter.transport != "dds":
            return
        if self.resumed_landing:  # our own OFFBOARD from before the restart: the heartbeat holds it until we engage
            self.resumed_landing = status.companion
            return
        other = status.companion and self.machine.phase is Phase.MONITORING
        if other == self.standing_off:
            return
        self.standing_off = other
        self._out.append(OffboardStream(not other))
        self._act([ev.OffboardByAnother(other)], now_s)

    def _maybe_learned(self, now_s: float) -> None:
        """The hover thrust estimate, when it is worth telling: logged, designed for when it moved from what the
        loop is designed on (off the event loop: a :class:`Redesign`), and told to the GCS once per flight when
        it is learning.warn_fraction off the file."""
        if self._redesign_pending is not None:  # told when the design under way is in use
            return
        e = self.learner.learned(self.machine.hover_thrust_scale)
        if e is None:
            return
        ls = self.s.learning
        redesign = abs(e.scale - self.machine.hover_thrust_scale) >= ls.redesign_min_change
        tell = not self.learn_warned and abs(e.scale - 1.0) > ls.warn_fraction
        self.learn_warned = self.learn_warned or tell
        est = self.link_delay.estimate()
        self._act([ev.Learned(round(e.scale, 4), round(e.sd, 4), round(e.judged_s, 2), e.samples, redesign, tell,
                              round(est.rtt_median_s * 1e3, 2) if est else None, round(est.rtt_p95_s * 1e3, 2) if est else None)],
                  now_s)  # fmt: skip
        if redesign:
            self._redesign_pending = self.machine.loop_delay_s
            self._out.append(Redesign(self.machine.loop_delay_s, e.scale))

    def _report_peak(self, why: str, now_s: float) -> None:
        """The model detector's highest CUSUM since the last report (a flight's margin to a false alarm)."""
        if self.detector.model is None:
            return
        p = self.detector.take_peak()
        if p.judged_s <= 0.0:
            return
        md = self.s.detection.model
        thr = md.cusum_threshold_s
        self._act([ev.DetectorPeak(round(p.cusum_s, 6), thr, round(p.cusum_s / thr, 4), p.motor, round(p.time_s, 3),
                                   round(p.judged_s, 2), round(p.lost_fraction, 4), md.cusum_drift, why)], now_s)  # fmt: skip

    def _pair_complete(self) -> bool:
        """Real time: attitude and position of the same instant are both in, so the sample is
        complete without waiting for the HIGHRES_IMU that would close it (on a lossy link that
        message is lost as often as the others: waiting for it loses the whole sample).  In
        lockstep the sample waits for HIGHRES_IMU, whose exact time_usec the override answers."""
        a, p = self.assembler.attitude, self.assembler.position
        return not self.s.link.lockstep and a is not None and p is not None and abs(a.time_s - p.time_s) < 1e-6

    def _on_detection(self, det, now_s: float) -> None:
        self.detected_s = now_s
        acts = self.machine.on_detection(det, now_s)
        if any(isinstance(a, ev.DetectionIgnored) for a in acts):
            self.detector.forget(det.motor)  # judge it again once the vehicle is known to fly
        self._act(acts, now_s)

    def _maybe_sample(self, now_s: float, time_usec: int | None = None) -> None:
        sample = self.assembler.take()
        if sample is None:
            return
        if time_usec is not None:
            sample = type(sample)(sample.time_s, time_usec, sample.state)
        real, until = self.real_sample, self.predicted_until_s
        if until is not None and real is not None and real.time_s < sample.time_s <= until + 1e-6:  # float sums: 1 us
            self.counters["samples_late_after_prediction"] += 1  # its step was taken on the prediction
            return
        self.last_sample_s = now_s
        self.last_fed_s = now_s
        self.real_sample = sample
        self._feed(sample, now_s)

    def _predict_if_due(self, now_s: float, period: float) -> bool:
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
            or now_s - self.last_fed_s < 1.5 * period - 1e-4
        ):  # fmt: skip  (stale: the safe descent flies)
            return False
        dt = m.last_sample.time_s + period - real.time_s
        p = m.predictor  # control.predict_state: the airframe model over the commands in flight
        if p is not None:  # the sample due now, by the wall time since the last real one (timers run late)
            dt = max(dt, period * math.floor((now_s - self.last_sample_s) / period + 1e-6))
        if dt > (self.s.telemetry.model_predict_max_s if p is not None else self.s.telemetry.predict_max_s) + 1e-9:
            return False
        self.predicted_until_s = real.time_s + dt
        self.last_fed_s = now_s
        self.counters["samples_predicted"] += 1
        if p is not None:  # on from the newest sample fed (a blackout is predicted one period at a time)
            base = m.last_sample if m.last_sample.time_s >= real.time_s else real
            if not m.blind and now_s - self.last_sample_s > self.s.telemetry.stale_after_s:
                self._act(m.on_blind(now_s - self.last_sample_s), now_s)
            self._feed(p.predict_sample(base, real.time_s + dt - base.time_s), now_s, real=False)
        else:
            self._feed(predict_sample(real, dt), now_s, real=False)
        return True

    def _feed(self, sample, now_s: float, real: bool = True) -> None:
        acts = self.machine.on_sample(sample, now_s, real=real)
        self._arm_prediction()
        answered = any(isinstance(a, Override) and a.time_usec == sample.time_usec for a in acts)
        self._act(acts, now_s)
        i = self.machine.internals
        if i is not None and i.time_s == sample.time_s:
            b = self.machine.birotor
            vals = [i.time_s, i.plan_time_s, *i.ref_pos_ned_m, *i.pos_ned_m, *i.vel_ned_m_s, i.attitude_error_rad,
                    i.uncontrolled_angle_rad, i.yaw_rate_rad_s, *i.motor_cmd_rad_s, i.thrust_cmd_n, float(i.saturated),
                    float(PHASE_CODES[i.phase.value]), float(b.plus_motor), float(b.minus_motor),
                    CONTROLLER_CODES[self.s.control.controller]]  # fmt: skip
            self._out.append(Record(self.codec.ctrl_record(sample.time_usec, vals)))
        if self.s.link.lockstep and self.seen_status and (not answered or not self.lockstep_registered):
            # TIMESYNC registers us (the first time) and acknowledges a sample no override answered
            self._send(self.codec.lockstep_ack(sample.time_usec))
            self.lockstep_registered = True

    def _arm_prediction(self) -> None:
        """Real time, while flying the vehicle: a timer 1.5 control periods after this sample,
        re-armed by the next one; if it fires, the lost sample is predicted."""
        if self.s.link.lockstep or self.s.telemetry.predict_max_s <= 0.0 or self.machine.phase not in ACTIVE_PHASES:
            if self._timer_armed:
                self._timer_armed = False
                self._out.append(PredictionTimer(None))
        else:
            self._timer_armed = True
            self._out.append(PredictionTimer(1.5 / self.s.control.rate_hz))

    # ---- what the machine asks -------------------------------------------------------------------
    def _act(self, actions, now_s: float) -> None:
        """Carry out the machine's actions.  Their frames go out in one UDP datagram, in order:
        a datagram is delivered whole or not at all, so a request to fly the vehicle (which the
        machine puts behind an override) can never overtake the override stream it depends on; a
        request with no override of its own in the batch (a retry between samples) gets the last
        override again in front of it."""
        if not actions:
            return
        outer = self._bundle is None
        if outer:
            self._bundle = []
        try:
            self._act_each(actions, now_s)
        finally:
            if outer:
                frames, self._bundle = self._bundle, None
                copies = self.s.engage.request_datagrams if any(isinstance(a, RequestControl) for a in actions) else 1
                self._datagram(frames, copies)

    def _act_each(self, actions, now_s: float) -> None:
        overridden = False
        for a in actions:
            if isinstance(a, Override):
                first = not self.streaming
                self.streaming = True
                self._stop_fast_path("the daemon streams its own overrides")
                self._output(a, now_s, into=self._bundle)
                overridden = True
                self.last_override = a
                if first:
                    t = self.clock()
                    lat = None if self.detected_s is None else (t - self.detected_s) * 1e3
                    since_exec = None if self.exec_t0_s is None else round((t - self.exec_t0_s) * 1e3, 1)
                    self._log("first_override", answers_sample_time_s=a.time_usec * 1e-6, controls=[round(c, 4) for c in a.controls],
                              engage_latency_ms=None if lat is None else round(lat, 3), since_exec_ms=since_exec)  # fmt: skip
            elif isinstance(a, RequestControl):
                self.resumed_landing = False
                if self.standing_off:  # our engagement: the heartbeat again, before PX4 is asked for OFFBOARD
                    self.standing_off = False
                    self._out.append(OffboardStream(True))
                    self._log("offboard_stream_resumed", reason="engaging while another controller had OFFBOARD")
                if not overridden and self.last_override is not None:
                    self._output(self.last_override, now_s, into=self._bundle)
                    overridden = True
                self._send_all(self.adapter.request_control(self.codec))
                self._log("control_requested", adapter=self.adapter.name)
            elif isinstance(a, Disarm):
                self._send_all(self.adapter.disarm(self.codec))
                self._log("disarm_requested")
            elif isinstance(a, Release):
                self.streaming = False
                self._send_all(self.adapter.release(self.codec))
                self._log("released", reason=a.reason)
                self._out.append(ClearState())
                self._state_phase = None
            elif isinstance(a, ev.Event):
                if isinstance(a, ev.Monitoring):
                    self.detector.reset()  # a new flight: every motor may be reported again
                self.adapter.on_event(a)
                sim = self.machine.last_sample.time_s if self.machine.last_sample else None
                self._out.append(Log(a.name, {"sim_time_s": sim, "phase": self.machine.phase.value, **a.fields()}, a))
                said = a.gcs_text()
                if said is not None:  # STATUSTEXT on the vehicle link: the autopilot forwards it to the GCS
                    self._send_all(self.codec.statustext(*said))

    def _output(self, o: Override, now_s: float, into: list | None) -> None:
        """One motor command through the adapter: MAVLink frames into the batch's datagram (or a datagram of
        their own), DDS samples published."""
        frames = []
        for x in self.adapter.output(self.codec, o.time_usec, o.controls):
            if isinstance(x, DdsMotors):
                self._out.append(Publish(x.values))
            else:
                frames.append(x)
        if into is not None:
            into.extend(frames)
        else:
            self._datagram(frames, 1)
        self.last_override_s = now_s

    def _judge_autopilot(self, v: AutopilotVersion, now_s: float) -> None:
        self._maybe_px4_dds(v)
        why = self.adapter.refuses(self.status.autopilot, v.flight_sw_version)
        if why is not None and "overrides_unsupported" not in self.blind_warned:
            self.blind_warned["overrides_unsupported"] = now_s
            self._act([ev.OverridesUnsupported(why, f"0x{v.flight_sw_version:08x}")], now_s)

    def _maybe_px4_dds(self, v: AutopilotVersion) -> None:
        """link.autopilot = "auto": a PX4 of v1.14 or later takes no SET_ACTUATOR_CONTROL_TARGET, so with a
        [px4_dds] table in the config the daemon switches to the px4-dds adapter (only while monitoring)."""
        if (self.autopilot_forced or self.adapter.name != "px4" or self.s.px4_dds is None
                or self.machine.phase is not Phase.MONITORING):  # fmt: skip
            return
        if (
            self.status.autopilot != dialect.MAV_AUTOPILOT_PX4
            or overrides_refused(dialect.MAV_AUTOPILOT_PX4, v.flight_sw_version) is None
        ):
            return
        self._use_adapter("px4-dds")
        f = v.flight_sw_version
        self._log("autopilot_identified", autopilot=self.status.autopilot, adapter=self.adapter.name,
                  by=f"AUTOPILOT_VERSION v{f >> 24 & 0xFF}.{f >> 16 & 0xFF}.{f >> 8 & 0xFF}")  # fmt: skip
        if self.peer is not None:
            self._request_streams()

    def _warn_blind(self, event: ev.Event, now_s: float, key: str | None = None) -> None:
        """``event`` now, and again every BLIND_REPEAT_S while it lasts (``key``: what lasts; its name)."""
        key = event.name if key is None else key
        last = self.blind_warned.get(key)
        if last is None or now_s - last >= BLIND_REPEAT_S:
            self.blind_warned[key] = now_s
            self._act([event], now_s)

    def _check_reboot(self) -> None:
        if self.assembler.resyncs != self._resyncs_seen:
            self._resyncs_seen = self.assembler.resyncs
            self._log("vehicle_clock_resync",
                      note="its clock jumped and the new one persists (a reboot, or a backlog read after our restart): every stream is requested again")  # fmt: skip
            self._request_streams()

    def _request_streams(self) -> None:
        """Every stream the daemon needs beyond the vehicle's defaults (the adapter's); again after a vehicle reboot."""
        self.counters["stream_requests"] += 1
        self._send_all(self.adapter.stream_requests(self.codec))

    # ---- restart and resume (failsafe/daemon/resume.py) -------------------------------------------------
    def _save_state(self, now_s: float) -> None:
        """While flying the vehicle: the state file, at every phase change and every STATE_REFRESH_S."""
        m = self.machine
        if m.phase not in ACTIVE_PHASES or self.peer is None or m.birotor is None:
            return
        changed = m.phase is not self._state_phase
        if not changed and now_s - self._state_written_s < STATE_REFRESH_S:
            return
        t_usec = m.last_sample.time_usec if m.last_sample else 0
        data = {"phase": m.phase.value, "failed_motor": m.detection.motor if m.detection else None,
                "off_motors": list(m.birotor.off_motors), "site_ned_m": list(m.landing.site_ned_m) if m.landing else None,
                "peer": list(self.peer), "listen": [self.host, self.port], "hover_thrust_scale": m.hover_thrust_scale,
                "safe_override_hex": self.codec.override(t_usec, self._bridge_controls()).hex()}  # fmt: skip
        self._out.append(SaveState(data, changed))
        self._state_written_s = now_s
        self._state_phase = m.phase

    def _resume_learned(self, resume: dict | None) -> tuple[str, dict] | None:
        """A restart mid-landing designs the loop for the hover thrust learned before it (the state file's
        ``hover_thrust_scale``); a value outside learning.scale_range, or not a number, is not used.  The log line
        to say which (start() logs it)."""
        scale = None if resume is None else resume.get("hover_thrust_scale")
        if scale is None:
            return None
        lo, hi = self.s.learning.scale_range
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not (math.isfinite(scale) and lo <= scale <= hi):
            return "resume_learned_refused", {"hover_thrust_scale": repr(scale), "allowed": f"{lo:g}..{hi:g}"}
        m = self.machine
        m.use_controllers(m.design_controllers(m.loop_delay_s, float(scale)), m.loop_delay_s, float(scale))
        return "loop_redesigned", {"loop_delay_ms": round(m.loop_delay_s * 1e3, 1), "hover_thrust_scale": round(float(scale), 4),
                                   "why": "resumed"}  # fmt: skip

    def _bridge_controls(self) -> tuple:
        """The saved command for a restart: both running rotors equal at ``resume.bridge_thrust_fraction``
        of the weight (the machine's safe descent, at another thrust), the learned weight."""
        af, b = self.machine.airframe, self.machine.birotor
        w = math.sqrt(self.s.resume.bridge_thrust_fraction * af.mass_kg * af.gravity_m_s2 / (2.0 * af.thrust_coeff_n_s2))
        speeds = [0.0] * 4
        speeds[b.plus_motor - 1] = speeds[b.minus_motor - 1] = w
        return tuple(min(1.0, max(0.0, v / af.motor_speed_max_rad_s)) for v in speeds)

    def _stop_fast_path(self, why: str) -> None:
        if self.fast_path:
            self.fast_path = False
            self._out.append(StopFastPath(why))

    # ---- the output list ---------------------------------------------------------------------------
    def _begin(self) -> list:
        self._out = []
        return self._out

    def _end(self) -> list:
        out, self._out = self._out, []
        return out

    def _log(self, name: str, **fields) -> None:
        self._out.append(Log(name, fields))

    def _send_all(self, frames) -> None:
        for frame in frames:
            self._send(frame)

    def _send(self, frame: bytes) -> None:
        if self._bundle is not None:
            self._bundle.append(frame)  # inside _act: one datagram at its end
        else:
            self._datagram([frame], 1)

    def _datagram(self, frames: list[bytes], copies: int) -> None:
        if not frames:
            return
        if self.peer is None:
            self.counters["unsent_no_peer"] += len(frames)
            return
        self._out.append(Send(tuple(frames), self.peer, copies))
