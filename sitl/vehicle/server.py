"""The SITL vehicle process: MAVLink 2 over UDP around the pure :class:`~sitl.vehicle.core.Vehicle`.

This is the thin I/O layer.  It owns the sockets, the clocks (real-time pacing or
lockstep), the telemetry schedule, the command/parameter protocols, logging and
signals; everything physical happens in :mod:`sitl.vehicle.core`.  Units and frames are
converted here, once, at the MAVLink boundary.

Links (PX4 SITL layout): the *onboard* link (companion computer: the daemon, MAVSDK
as a companion) and the *GCS* link.  Each binds a UDP port without SO_REUSEADDR and
sends telemetry to its configured remote and to whatever address last sent to it.

Clocks.  Real time: one control period of sim time per ``period / speed`` of wall
time, paced by ``select()`` timeouts.  Lockstep: as fast as possible; when a companion
has registered (TIMESYNC, see :meth:`Server._on_timesync`), every tick first waits,
up to ``clock.lockstep_timeout_s`` of wall time, for that companion's acknowledgement
of the previous sample.  All telemetry timestamps are sim time.
"""

from __future__ import annotations

import logging
import math
import os
import select
import signal
import socket
import struct
import time
import traceback
from dataclasses import dataclass, field

from failsafe.mavlink import (
    PX4_AUTO_SUB_MODE,
    PX4_MAIN_MODE,
    bind_udp,
    dialect,
    new_encoder,
    new_parser,
    parse_datagram,
    px4_custom_mode,
)
from sitl.model.config import LinkConfig, SitlConfig
from sitl.vehicle.autopilot import ACCEPTED, DENIED, TEMPORARILY_REJECTED, UNSUPPORTED, Result
from sitl.vehicle.core import PARAM_NAMES, PARAM_SPECS, Event, Vehicle

d = dialect
log = logging.getLogger("sitl")

SYSTEM_ID = 1
COMPONENT_ID = 1
MAX_DATAGRAMS_PER_POLL = 256  # per socket; a flood cannot starve the physics ticks
FROZEN_REPUBLISH_S = 0.1  # wall s, telemetry period while an in-air start waits for a companion
FROZEN_MAX_WAIT_S = (
    10.0  # wall s, a real-time in-air start waits this long after the companion's first HEARTBEAT for its first override
)
HEARTBEAT_BACKSTOP_S = 1.5  # wall s, a HEARTBEAT at least this often even when sim time stalls
PEER_TIMEOUT_S = 5.0  # wall s, a peer that sent nothing for this long gets no more telemetry
MAX_PEERS = 8  # peers served per link, besides the configured remote
RELATIVE_ALT_FRAMES = (d.MAV_FRAME_GLOBAL_RELATIVE_ALT, d.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
STATUSTEXT_REPEAT_S = 1.0  # wall s, identical STATUSTEXTs are sent at most this often
NOTICE_REPEAT_S = 1.0  # wall s, a refusal of the same kind is logged (and STATUSTEXTed) at most this often
NOTICES_PER_S = 20  # and at most this many refusals of any kind per wall second; the rest are counted
FORCE_DISARM_MAGIC = 21196  # PX4: param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces

RESULT_CODES = {
    ACCEPTED: d.MAV_RESULT_ACCEPTED,
    TEMPORARILY_REJECTED: d.MAV_RESULT_TEMPORARILY_REJECTED,
    DENIED: d.MAV_RESULT_DENIED,
    UNSUPPORTED: d.MAV_RESULT_UNSUPPORTED,
}
SEVERITY = {
    "emergency": d.MAV_SEVERITY_EMERGENCY,
    "alert": d.MAV_SEVERITY_ALERT,
    "critical": d.MAV_SEVERITY_CRITICAL,
    "error": d.MAV_SEVERITY_ERROR,
    "warning": d.MAV_SEVERITY_WARNING,
    "notice": d.MAV_SEVERITY_NOTICE,
    "info": d.MAV_SEVERITY_INFO,
    "debug": d.MAV_SEVERITY_DEBUG,
}
LANDED_STATE = {
    "on_ground": d.MAV_LANDED_STATE_ON_GROUND,
    "in_air": d.MAV_LANDED_STATE_IN_AIR,
    "takeoff": d.MAV_LANDED_STATE_TAKEOFF,
    "landing": d.MAV_LANDED_STATE_LANDING,
}
# vehicle mode -> PX4 (main, sub)
PX4_MODE = {
    "hold": (PX4_MAIN_MODE["AUTO"], PX4_AUTO_SUB_MODE["LOITER"]),
    "takeoff": (PX4_MAIN_MODE["AUTO"], PX4_AUTO_SUB_MODE["TAKEOFF"]),
    "land": (PX4_MAIN_MODE["AUTO"], PX4_AUTO_SUB_MODE["LAND"]),
    "offboard": (PX4_MAIN_MODE["OFFBOARD"], 0),
}
CAPABILITIES = (
    d.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | d.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | d.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | d.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | d.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
)
# What it emulates: PX4 v1.13.3 (release), the last PX4 line that obeys SET_ACTUATOR_CONTROL_TARGET
# in OFFBOARD (v1.14 removed it), so that a client that checks the version sees overrides are possible.
FLIGHT_SW_VERSION = (1 << 24) | (13 << 16) | (3 << 8) | d.FIRMWARE_VERSION_TYPE_OFFICIAL
SENSORS = (
    d.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | d.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | d.MAV_SYS_STATUS_SENSOR_3D_MAG
    | d.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | d.MAV_SYS_STATUS_SENSOR_GPS
    | d.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | d.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | d.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | d.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | d.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | d.MAV_SYS_STATUS_AHRS
    | d.MAV_SYS_STATUS_SENSOR_BATTERY
    | d.MAV_SYS_STATUS_PREARM_CHECK
)
INT_PARAM_TYPES = (
    d.MAV_PARAM_TYPE_UINT8,
    d.MAV_PARAM_TYPE_INT8,
    d.MAV_PARAM_TYPE_UINT16,
    d.MAV_PARAM_TYPE_INT16,
    d.MAV_PARAM_TYPE_UINT32,
    d.MAV_PARAM_TYPE_INT32,
)

# telemetry streams: config rate field -> message id, in send order within a tick.
# HIGHRES_IMU goes last: it closes each sample (lockstep companions wait for it).
STREAMS = (
    ("heartbeat_hz", d.MAVLINK_MSG_ID_HEARTBEAT),
    ("home_position_hz", d.MAVLINK_MSG_ID_HOME_POSITION),
    ("sys_status_hz", d.MAVLINK_MSG_ID_SYS_STATUS),
    ("extended_sys_state_hz", d.MAVLINK_MSG_ID_EXTENDED_SYS_STATE),
    ("global_position_int_hz", d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT),
    ("gps_raw_int_hz", d.MAVLINK_MSG_ID_GPS_RAW_INT),
    ("actuator_output_status_hz", d.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS),
    ("esc_info_hz", d.MAVLINK_MSG_ID_ESC_INFO),
    ("attitude_quaternion_hz", d.MAVLINK_MSG_ID_ATTITUDE_QUATERNION),
    ("attitude_hz", d.MAVLINK_MSG_ID_ATTITUDE),
    ("local_position_ned_hz", d.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    ("esc_status_hz", d.MAVLINK_MSG_ID_ESC_STATUS),
    ("highres_imu_hz", d.MAVLINK_MSG_ID_HIGHRES_IMU),
)
SAMPLE_CLOSING_MSG = d.MAVLINK_MSG_ID_HIGHRES_IMU
ESC_MSGS = (d.MAVLINK_MSG_ID_ESC_INFO, d.MAVLINK_MSG_ID_ESC_STATUS)  # none of them without ESC telemetry

# issue 12: what a GCS notices
GPS_EPH_CM = 80  # GPS_RAW_INT eph/epv (cm, dimensionless HDOP/VDOP x 100): PX4 SITL's simulated GPS reports about 0.8
GPS_EPV_CM = 120
GPS_SATELLITES = 10  # assumed: a good open-sky fix
MISSION_UPLOAD_MSGS = (
    d.MAVLINK_MSG_ID_MISSION_COUNT,
    d.MAVLINK_MSG_ID_MISSION_ITEM,
    d.MAVLINK_MSG_ID_MISSION_ITEM_INT,
    d.MAVLINK_MSG_ID_MISSION_WRITE_PARTIAL_LIST,
)
MISSION_DOWNLOAD_MSGS = (d.MAVLINK_MSG_ID_MISSION_REQUEST_LIST, d.MAVLINK_MSG_ID_MISSION_CLEAR_ALL)


@dataclass
class Stream:
    default_interval_us: int
    interval_us: int
    next_due_us: int = 0


@dataclass
class LinkStats:
    datagrams: int = 0
    messages: int = 0
    bad: int = 0
    unknown: int = 0
    sent: int = 0
    send_errors: int = 0


class Link:
    """One UDP link: socket, MAVLink encoder/parser, remotes and telemetry streams."""

    def __init__(self, name: str, cfg: LinkConfig, telemetry, period_us: int, bind=None, remote=None, unavailable=()):
        self.name = name
        host, port = bind or (cfg.bind_host, cfg.bind_port)
        self.sock = bind_udp(host, port, f"{name} link")
        self.bound = self.sock.getsockname()
        self.remote = remote or (cfg.remote_host, cfg.remote_port)
        self.peers: dict[tuple[str, int], float] = {}  # address -> wall time it last sent a valid frame
        self.enc = new_encoder(SYSTEM_ID, COMPONENT_ID)
        self.parser = new_parser()
        self.stats = LinkStats()
        self.streams: dict[int, Stream] = {}
        for rate_field, msgid in STREAMS:
            if msgid in unavailable:
                continue
            hz = getattr(telemetry, rate_field)
            iv = 0 if hz <= 0 else int(round(1e6 / hz))
            if msgid != d.MAVLINK_MSG_ID_HIGHRES_IMU:  # the IMU alone goes above the control rate
                iv = max(period_us, iv)
            self.streams[msgid] = Stream(iv, iv)

    def saw_peer(self, addr, now: float) -> None:
        if addr not in self.peers and len(self.peers) >= MAX_PEERS:
            oldest = min(self.peers, key=self.peers.get)
            del self.peers[oldest]
        self.peers[addr] = now

    def targets(self):
        """The configured remote and every peer heard from recently (QGC, MAVSDK and an
        operator's `failsafe inject` can share the GCS link, as with mavlink-router)."""
        now = time.monotonic()
        stale = [a for a, t in self.peers.items() if now - t > PEER_TIMEOUT_S]
        for a in stale:
            del self.peers[a]
        return (self.remote, *(a for a in self.peers if a != self.remote))

    def send(self, msg, addr=None) -> None:
        buf = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256
        for a in (addr,) if addr is not None else self.targets():
            try:
                self.sock.sendto(buf, a)
                self.stats.sent += 1
            except OSError:  # ECONNREFUSED from an earlier ICMP, ENOBUFS, EAGAIN: UDP is lossy anyway
                self.stats.send_errors += 1

    def close(self) -> None:
        self.sock.close()


@dataclass
class Lockstep:
    peer: tuple[int, int] | None = None  # (sysid, compid) of the registered companion
    acked_us: int = -1  # time_usec of the latest sample it acknowledged
    wait_started: float = 0.0
    consecutive_timeouts: int = 0
    timeouts: int = 0
    registrations: int = 0
    drops: int = 0


@dataclass
class Counters:
    overrides_rejected_source: int = 0
    overrides_rejected_target: int = 0
    overrides_other_group: int = 0
    handler_errors: int = 0
    realtime_skips: int = 0
    extra: dict = field(default_factory=dict)


class Server:
    def __init__(
        self,
        cfg: SitlConfig,
        *,
        lockstep: bool = False,
        speed: float = 1.0,
        seed: int | None = None,
        duration_s: float | None = None,
        binds: dict | None = None,
        remotes: dict | None = None,
        record_truth: bool = False,
    ):
        self.cfg = cfg
        self.lockstep_mode = lockstep
        self.speed = speed
        self.duration_us = None if duration_s is None else int(round(duration_s * 1e6))
        self.vehicle = Vehicle(cfg, seed=seed, record_truth=record_truth)
        v = self.vehicle
        v.warm_up()  # before "ready": the first tick must not stall on loading the compiled physics
        if not lockstep:
            v.override_loss_clock = "wall"  # judged in _realtime_before_tick
        self._override_wall = -math.inf  # wall time of the last accepted override
        self._companion_wall: float | None = None  # wall time a frozen start first saw the companion
        self._poll_wall = time.monotonic()  # wall time the sockets were last looked at
        self.period_us = v.period_us
        binds = binds or {}
        remotes = remotes or {}
        tel = cfg.telemetry
        na = () if v.esc_telemetry else ESC_MSGS
        self.onboard = Link("onboard", cfg.links.onboard, tel, self.period_us, binds.get("onboard"), remotes.get("onboard"), na)
        try:
            self.gcs = Link("gcs", cfg.links.gcs, tel, self.period_us, binds.get("gcs"), remotes.get("gcs"), na)
        except OSError:
            self.onboard.close()
            raise
        self.links = (self.onboard, self.gcs)
        self.companion: tuple[int, int] | None = None
        self.gcs_peers: set[tuple[int, int]] = set()
        self.lock = Lockstep()
        self.counters = Counters()
        self.stop_reason: str | None = None
        self.frozen = cfg.start.kind == "in_air" and bool(cfg.start.failed_motors)
        self._holds = [(int(round(h.t_s * 1e6)), h.until_command) for h in cfg.clock.holds]
        self.hold: tuple[int, int] | None = None  # (t_us, command) while sim time is held
        self._hold_released = False
        self._statustext_last: dict[str, float] = {}
        self._notice_last: dict[tuple, float] = {}
        self._notice_window = (0.0, 0)
        self.suppressed_notices = 0
        self._statustext_id = 0
        self._rejected_sources_seen: set = set()
        self._error_kinds_seen: set[str] = set()
        self._last_heartbeat_wall = -math.inf
        self._hb_key: tuple | None = None
        self._esc_info_counter = 0
        self._msg_cache: dict[int, object] = {}
        self._imu_sent_us = -1  # time_usec of the last IMU sample between ticks sent
        self._cache_t_us = -1
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._wall0 = time.monotonic()
        self._loop_wall0 = self._wall0
        self._stats_last: tuple = ()
        self._stats_next = self._wall0 + cfg.clock.stats_interval_s

    # ---- lifecycle -----------------------------------------------------------------

    def describe(self) -> str:
        def hp(a):
            return f"{a[0]}:{a[1]}"

        clock = "lockstep" if self.lockstep_mode else f"realtime x{self.speed:g}"
        return (
            f"onboard bind {hp(self.onboard.bound)} remote {hp(self.onboard.remote)}; "
            f"gcs bind {hp(self.gcs.bound)} remote {hp(self.gcs.remote)}; "
            f"clock {clock}; start {self.cfg.start.kind}; seed {self.vehicle.seed}"
        )

    def log(self, text: str, level: int = logging.INFO) -> None:
        log.log(level, "t=%.3f %s", self.vehicle.t_s, text)

    def request_stop(self, reason: str) -> None:
        self.stop_reason = reason
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass

    def close(self) -> None:
        for link in self.links:
            link.close()
        self._wake_r.close()
        self._wake_w.close()

    def run(self) -> None:
        """Serve until SIGINT/SIGTERM (or ``duration_s`` of sim time)."""
        old = {}

        def handler(signum, _frame):
            self.request_stop(signal.Signals(signum).name)

        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, handler)
        try:
            self.log("ready: " + self.describe())
            if self.frozen:
                wait = "a lockstep companion registers" if self.lockstep_mode else "the companion's first override"
                self.log(f"in-air start with motors {list(self.cfg.start.failed_motors)} failed: frozen until {wait}")
            self._emit_events()
            self._loop_wall0 = time.monotonic()
            self.publish()
            self._enter_hold_if_due()
            self._loop()
            self._log_stats(only_if_changed=False)
            self.log(f"stopped ({self.stop_reason})")
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)

    def _loop(self) -> None:
        v = self.vehicle
        period_wall = self.period_us * 1e-6 / self.speed
        next_tick = time.monotonic() + period_wall
        next_frozen = time.monotonic() + FROZEN_REPUBLISH_S
        clock = self.cfg.clock
        while self.stop_reason is None:
            now = time.monotonic()
            self._housekeeping(now)
            if self.frozen or self.hold is not None:
                self.poll(max(0.0, next_frozen - now))
                if self._release_frozen_or_hold():
                    self._loop_wall0 = time.monotonic()
                    next_tick = time.monotonic() + period_wall
                    self._arm_lockstep_wait()
                elif time.monotonic() >= next_frozen:
                    self.publish(force_all=True)
                    next_frozen = time.monotonic() + FROZEN_REPUBLISH_S
                continue
            if self.lockstep_mode:
                lk = self.lock
                if lk.peer is not None and lk.acked_us < v.t_us:
                    deadline = lk.wait_started + clock.lockstep_timeout_s
                    self.poll(max(0.0, deadline - now))
                    if lk.peer is None or lk.acked_us >= v.t_us:
                        lk.consecutive_timeouts = 0
                    elif time.monotonic() >= deadline:
                        lk.timeouts += 1
                        lk.consecutive_timeouts += 1
                        if lk.consecutive_timeouts >= clock.lockstep_max_timeouts:
                            self.log(
                                f"lockstep: companion {lk.peer[0]}/{lk.peer[1]} missed {lk.consecutive_timeouts} acks "
                                f"in a row ({clock.lockstep_timeout_s:g} s each): registration dropped, running free",
                                logging.WARNING,
                            )
                            lk.peer = None
                            lk.drops += 1
                    else:
                        continue
                else:
                    self.poll(0.0)
            else:
                if now < next_tick:
                    self.poll(next_tick - now)
                    continue
                next_tick = self._realtime_next_tick(now, next_tick, period_wall)
                self._realtime_before_tick()
            if self.stop_reason is not None:
                break
            self.tick()
            if self.duration_us is not None and v.t_us >= self.duration_us:
                self.stop_reason = f"duration {self.duration_us * 1e-6:g} s reached"

    # ---- real-time pacing (kept apart from the lockstep logic) ------------------------------

    def _realtime_next_tick(self, now: float, next_tick: float, period_wall: float) -> float:
        """The wall time of the tick after this one; skips ahead (and logs) when far behind."""
        if now - next_tick > self.cfg.clock.realtime_max_lag_s:
            self.counters.realtime_skips += 1
            if self.counters.realtime_skips in (1, 10, 100) or self.counters.realtime_skips % 1000 == 0:
                self.log(f"real time: {now - next_tick:.3f} s behind, skipping ahead ({self.counters.realtime_skips} times)")
            next_tick = now
        return next_tick + period_wall

    def _realtime_before_tick(self) -> None:
        """Serve the sockets before every tick, also when catching up after a stall (a burst of
        ticks must not run on one stale override), then judge the override stream's loss by
        the wall clock, as PX4 judges COM_OF_LOSS_T (scaled by --speed)."""
        self.poll(0.0)
        # the age as of the moment the socket was last looked at: if this process itself is
        # descheduled after that (a loaded machine), it must not blame the companion for it
        age_s = (self._poll_wall - self._override_wall) * self.speed
        self.vehicle.check_override_stream(age_s)
        self._emit_events()

    # ---- holds: sim time stopped at a fixed time until a command (reproducible scenario runs) --

    def _enter_hold_if_due(self) -> None:
        v = self.vehicle
        if self.hold is None and self._holds and v.t_us >= self._holds[0][0]:
            self.hold = self._holds.pop(0)
            self._hold_released = False
            cmd = self.hold[1]
            name = d.enums["MAV_CMD"][cmd].name if cmd in d.enums["MAV_CMD"] else str(cmd)
            self.log(f"hold: sim time stopped until {name} is accepted")

    def _release_frozen_or_hold(self) -> bool:
        """Release what keeps sim time still; True once nothing does."""
        if self.frozen and self._frozen_released():
            self.frozen = False
            self.log("frozen start released: sim time runs")
        if self.hold is not None and self._hold_released:
            self.hold = None
            self.log("hold released: sim time runs")
        return not self.frozen and self.hold is None

    def _frozen_released(self) -> bool:
        """Lockstep: once the companion registers.  Real time: at the companion's first
        override, so that the birotor loop starts at sim time 0 as in the paper's in-air cases
        (releasing at its first HEARTBEAT let the vehicle fall for as long as the daemon took
        to see a sample and detect the failure: 0.2-0.5 m of error in case_a); a companion
        that sends none is given FROZEN_MAX_WAIT_S after its first HEARTBEAT."""
        if self.lockstep_mode:
            return self.lock.peer is not None
        if self.companion is None:
            return False
        if self._override_wall > -math.inf:
            return True
        if self._companion_wall is None:
            self._companion_wall = time.monotonic()
        if time.monotonic() - self._companion_wall >= FROZEN_MAX_WAIT_S:
            self.log(f"frozen start: no override from the companion in {FROZEN_MAX_WAIT_S:g} s: sim time runs", logging.WARNING)
            return True
        return False

    def _arm_lockstep_wait(self) -> None:
        self.lock.wait_started = time.monotonic()

    def tick(self) -> None:
        v = self.vehicle
        v.step()
        self._send_esc_info_on_change()  # the ESC telemetry first, then what the autopilot makes of it
        self._emit_events()
        self.publish()
        self._arm_lockstep_wait()
        self._enter_hold_if_due()

    # ---- telemetry ----------------------------------------------------------------------

    def publish(self, force_all: bool = False) -> None:
        """Send every stream that is due at the current sim time (all of them if ``force_all``)."""
        v = self.vehicle
        t = v.t_us
        hb_key = (v.armed, v.mode)
        if hb_key != self._hb_key and not force_all:
            # a HEARTBEAT at once when the armed state or the mode changes, so a companion
            # that asked for OFFBOARD sees it within a sample, not within a second
            self._hb_key = hb_key
            for link in self.links:
                link.send(self._build(d.MAVLINK_MSG_ID_HEARTBEAT))
        self._send_esc_info_on_change(force_all)
        if not force_all and v.imu_samples and v.imu_samples[-1].t_us > self._imu_sent_us:
            # HIGHRES_IMU above the control rate: the IMU instants of the period just stepped,
            # in time order, before everything stamped with the tick's time; the tick's own
            # HIGHRES_IMU still goes last and closes the sample
            self._imu_sent_us = v.imu_samples[-1].t_us
            msgs = [self._make_highres_imu(m) for m in v.imu_samples]
            for link in self.links:
                st = link.streams.get(d.MAVLINK_MSG_ID_HIGHRES_IMU)
                if st is not None and 0 < st.interval_us < self.period_us:
                    for m in msgs:
                        link.send(m)
        for link in self.links:
            for msgid, st in link.streams.items():
                if st.interval_us <= 0:
                    continue
                if force_all:
                    link.send(self._build(msgid))
                    continue
                if t >= st.next_due_us:
                    link.send(self._build(msgid))
                    st.next_due_us += st.interval_us
                    if st.next_due_us <= t:
                        st.next_due_us = t + st.interval_us
                    if msgid == d.MAVLINK_MSG_ID_HEARTBEAT:
                        self._last_heartbeat_wall = time.monotonic()
        if force_all:
            self._last_heartbeat_wall = time.monotonic()

    def _send_esc_info_on_change(self, force_all: bool = False) -> None:
        """ESC_INFO at once when what the ESC telemetry reports changes (never without it)."""
        v = self.vehicle
        if not v.esc_changed:
            return
        v.esc_changed = False
        for link in self.links:
            st = link.streams.get(d.MAVLINK_MSG_ID_ESC_INFO)
            if st is not None and (st.interval_us > 0 or force_all):
                link.send(self._build(d.MAVLINK_MSG_ID_ESC_INFO))

    def _housekeeping(self, now: float) -> None:
        if now - self._last_heartbeat_wall >= HEARTBEAT_BACKSTOP_S:
            self._last_heartbeat_wall = now
            for link in self.links:
                if link.streams[d.MAVLINK_MSG_ID_HEARTBEAT].interval_us > 0:
                    link.send(self._build(d.MAVLINK_MSG_ID_HEARTBEAT))
        if now >= self._stats_next:
            self._stats_next = now + self.cfg.clock.stats_interval_s
            self._log_stats(only_if_changed=True)

    def _stats_tuple(self):
        c = self.counters
        o = self.vehicle.counters
        return (
            tuple((s.datagrams, s.bad, s.unknown, s.send_errors) for s in (link.stats for link in self.links)),
            c.overrides_rejected_source,
            c.overrides_rejected_target,
            c.overrides_other_group,
            o["overrides_invalid"],
            c.handler_errors,
            self.lock.timeouts,
            self.suppressed_notices,
        )

    def _log_stats(self, only_if_changed: bool) -> None:
        cur = self._stats_tuple()
        if only_if_changed and cur == self._stats_last:
            return
        self._stats_last = cur
        parts = []
        for link in self.links:
            s = link.stats
            parts.append(
                f"{link.name} rx {s.datagrams} datagrams, {s.messages} msgs, {s.bad} bad, {s.unknown} unknown; tx {s.sent}"
            )
        c = self.counters
        parts.append(
            f"overrides rejected: {c.overrides_rejected_source} source, {c.overrides_rejected_target} target, "
            f"{self.vehicle.counters['overrides_invalid']} invalid; lockstep timeouts {self.lock.timeouts}; "
            f"handler errors {c.handler_errors}; notices suppressed {self.suppressed_notices}"
        )
        self.log("stats: " + "; ".join(parts))

    def _build(self, msgid: int):
        """The message ``msgid`` for the current state (built once per sim time, shared by the links)."""
        v = self.vehicle
        if self._cache_t_us != v.t_us:
            self._cache_t_us = v.t_us
            self._msg_cache.clear()
        if msgid in (d.MAVLINK_MSG_ID_HEARTBEAT, d.MAVLINK_MSG_ID_ESC_INFO, d.MAVLINK_MSG_ID_SYS_STATUS):
            return self._make(msgid)  # these can change within one sim instant
        m = self._msg_cache.get(msgid)
        if m is None:
            m = self._msg_cache[msgid] = self._make(msgid)
        return m

    def _make(self, msgid: int):
        v = self.vehicle
        s = v.sample
        t_us = v.t_us
        t_ms = t_us // 1000
        if msgid == d.MAVLINK_MSG_ID_GPS_RAW_INT:
            return self._make_gps_raw_int()
        if msgid == d.MAVLINK_MSG_ID_HIGHRES_IMU:
            fx, fy, fz = s.specific_force_frd_m_s2
            ox, oy, oz = s.gyro_frd_rad_s or s.omega_frd_rad_s
            mx, my, mz = v.magnetic_field_frd_gauss()
            alt = v.cfg.vehicle.origin_alt_amsl_m - s.pos_ned_m[2]
            pressure_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
            return d.MAVLink_highres_imu_message(
                t_us, fx, fy, fz, ox, oy, oz, mx, my, mz, pressure_hpa, 0.0, alt, v.cfg.esc.temperature_degc, 0x1FFF, 0
            )
        if msgid == d.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            q = s.quat_wxyz
            ox, oy, oz = s.omega_frd_rad_s
            return d.MAVLink_attitude_quaternion_message(t_ms, q[0], q[1], q[2], q[3], ox, oy, oz, (0.0, 0.0, 0.0, 0.0))
        if msgid == d.MAVLINK_MSG_ID_ATTITUDE:
            roll, pitch, yaw = _euler(s.quat_wxyz)
            ox, oy, oz = s.omega_frd_rad_s
            return d.MAVLink_attitude_message(t_ms, roll, pitch, yaw, ox, oy, oz)
        if msgid == d.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p, vv = s.pos_ned_m, s.vel_ned_m_s
            return d.MAVLink_local_position_ned_message(t_ms, p[0], p[1], p[2], vv[0], vv[1], vv[2])
        if msgid == d.MAVLINK_MSG_ID_ESC_STATUS:
            return d.MAVLink_esc_status_message(0, t_us, list(v.esc_rpm), list(v.esc_voltage_v), list(v.esc_current_a))
        if msgid == d.MAVLINK_MSG_ID_ESC_INFO:
            self._esc_info_counter = (self._esc_info_counter + 1) % 65536
            temp = int(round(v.cfg.esc.temperature_degc * 100))
            return d.MAVLink_esc_info_message(
                0,
                t_us,
                self._esc_info_counter,
                4,
                d.ESC_CONNECTION_TYPE_DSHOT,
                v.esc_online,
                list(v.esc_failure_flags),
                list(v.esc_error_count),
                [temp] * 4,
            )
        if msgid == d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            p, vv = s.pos_ned_m, s.vel_ned_m_s
            lat, lon, alt = v.geodetic(p)
            rel = v.home_ned_m[2] - p[2]
            hdg = int(round(math.degrees(_euler(s.quat_wxyz)[2]) * 100)) % 36000
            return d.MAVLink_global_position_int_message(
                t_ms,
                _clamp_int(lat * 1e7, 32),
                _clamp_int(lon * 1e7, 32),
                _clamp_int(alt * 1000, 32),
                _clamp_int(rel * 1000, 32),
                _clamp_int(vv[0] * 100, 16),
                _clamp_int(vv[1] * 100, 16),
                _clamp_int(vv[2] * 100, 16),
                hdg,
            )
        if msgid == d.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS:
            act = list(v.cmd_frac) + [0.0] * 28
            return d.MAVLink_actuator_output_status_message(t_us, 0b1111, act)
        if msgid == d.MAVLINK_MSG_ID_HEARTBEAT:
            return self._heartbeat()
        if msgid == d.MAVLINK_MSG_ID_SYS_STATUS:
            health = SENSORS
            if v.known_failed_motors:  # what the ESC telemetry tells the autopilot
                health &= ~(d.MAV_SYS_STATUS_PREARM_CHECK | d.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
            current_ca = _clamp_int(sum(v.esc_current_a) * 100, 16)
            errors = min(65535, sum(link.stats.bad for link in self.links))
            return d.MAVLink_sys_status_message(
                SENSORS, SENSORS, health, 100, int(v.cfg.esc.battery_voltage_v * 1000), current_ca, 100, 0, errors, 0, 0, 0, 0
            )
        if msgid == d.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return d.MAVLink_extended_sys_state_message(d.MAV_VTOL_STATE_UNDEFINED, LANDED_STATE[v.landed_state])
        if msgid == d.MAVLINK_MSG_ID_HOME_POSITION:
            h = v.home_ned_m
            lat, lon, alt = v.geodetic(h)
            return d.MAVLink_home_position_message(
                _clamp_int(lat * 1e7, 32),
                _clamp_int(lon * 1e7, 32),
                _clamp_int(alt * 1000, 32),
                h[0],
                h[1],
                h[2],
                (1.0, 0.0, 0.0, 0.0),
                0.0,
                0.0,
                0.0,
                t_us,
            )
        if msgid == d.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return d.MAVLink_autopilot_version_message(
                CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5349544C, [0] * 18
            )
        raise KeyError(msgid)

    def _make_highres_imu(self, m):
        """HIGHRES_IMU for an IMU instant between ticks (:class:`sitl.vehicle.core.ImuSample`), as the
        tick's: the magnetometer from the true attitude there, the baro from the true height."""
        fx, fy, fz = m.specific_force_frd_m_s2
        ox, oy, oz = m.gyro_frd_rad_s
        mx, my, mz = self.vehicle.magnetic_field_frd_gauss(m.quat_wxyz)
        alt = self.cfg.vehicle.origin_alt_amsl_m - m.pos_down_m
        pressure_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
        return d.MAVLink_highres_imu_message(
            m.t_us, fx, fy, fz, ox, oy, oz, mx, my, mz, pressure_hpa, 0.0, alt, self.cfg.esc.temperature_degc, 0x1FFF, 0
        )

    def _heartbeat(self):
        v = self.vehicle
        main, sub = PX4_MODE[v.mode]
        base = d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | d.MAV_MODE_FLAG_STABILIZE_ENABLED | d.MAV_MODE_FLAG_GUIDED_ENABLED
        if main == PX4_MAIN_MODE["AUTO"]:
            base |= d.MAV_MODE_FLAG_AUTO_ENABLED
        if v.armed:
            base |= d.MAV_MODE_FLAG_SAFETY_ARMED
        if v.armed and v.known_failed_motors:
            status = d.MAV_STATE_CRITICAL
        else:
            status = d.MAV_STATE_ACTIVE if v.armed else d.MAV_STATE_STANDBY
        return d.MAVLink_heartbeat_message(d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_PX4, base, px4_custom_mode(main, sub), status, 3)

    def notice(self, key: tuple, text: str, severity: str = "warning", status: str | None = "") -> None:
        """Log (and STATUSTEXT) a refusal or a reaction to input, rate-limited so that a flood of
        hostile input cannot flood the log or the links: same ``key`` at most once per
        NOTICE_REPEAT_S, and at most NOTICES_PER_S in all; the rest are only counted.
        ``status`` is the STATUSTEXT to send ("" = ``text``, None = none)."""
        now = time.monotonic()
        start, n = self._notice_window
        if now - start >= 1.0:
            start, n = now, 0
        last = self._notice_last.get(key)
        if n >= NOTICES_PER_S or (last is not None and now - last < NOTICE_REPEAT_S):
            self.suppressed_notices += 1
            self._notice_window = (start, n)
            return
        self._notice_window = (start, n + 1)
        if len(self._notice_last) > 4096:
            self._notice_last = {k: t for k, t in self._notice_last.items() if now - t < NOTICE_REPEAT_S}
        self._notice_last[key] = now
        self.log(text, logging.WARNING if severity == "warning" else logging.INFO)
        if status is not None:
            self.statustext(severity, status or text)

    def statustext(self, severity: str, text: str) -> None:
        now = time.monotonic()
        last = self._statustext_last.get(text)
        if last is not None and now - last < STATUSTEXT_REPEAT_S:
            return
        self._statustext_last[text] = now
        if len(self._statustext_last) > 1000:
            self._statustext_last = {k: t for k, t in self._statustext_last.items() if now - t < STATUSTEXT_REPEAT_S}
        raw = text.encode("ascii", errors="replace")
        sev = SEVERITY.get(severity, d.MAV_SEVERITY_INFO)
        if len(raw) < 50:
            chunks = [(0, raw)]
        else:  # MAVLink 2 chunked STATUSTEXT: same id, chunk_seq 0.., the last chunk shorter than 50
            self._statustext_id = self._statustext_id % 65535 + 1
            pieces = [raw[i : i + 50] for i in range(0, len(raw), 50)]
            if len(pieces[-1]) == 50:
                pieces.append(b"")
            chunks = [(self._statustext_id, p) for p in pieces]
        for seq, (sid, piece) in enumerate(chunks):
            msg = d.MAVLink_statustext_message(sev, piece, sid, seq)
            for link in self.links:
                link.send(msg)

    def _emit_events(self) -> None:
        for ev in self.vehicle.drain_events():
            self._emit(ev)

    def _emit(self, ev: Event) -> None:
        level = logging.WARNING if ev.severity in ("warning", "critical", "error", "alert", "emergency") else logging.INFO
        self.log(ev.text, level)
        if ev.statustext:
            self.statustext(ev.severity, ev.text)

    # ---- input ----------------------------------------------------------------------------

    def poll(self, timeout: float) -> None:
        """Wait up to ``timeout`` s for input and handle everything that is there."""
        socks = [self.onboard.sock, self.gcs.sock, self._wake_r]
        try:
            readable, _, _ = select.select(socks, [], [], timeout)
        except InterruptedError:  # pragma: no cover - PEP 475 retries select itself
            return
        self._poll_wall = time.monotonic()  # everything that arrived before now is read below
        if self._wake_r in readable:
            try:
                while self._wake_r.recv(64):
                    pass
            except OSError:
                pass
        for link in self.links:
            if link.sock in readable:
                self._drain(link)

    def _drain(self, link: Link) -> None:
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data, addr = link.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ECONNREFUSED queued by an ICMP error for an earlier send
                continue
            link.stats.datagrams += 1
            res = parse_datagram(link.parser, data)
            link.stats.bad += res.bad
            link.stats.unknown += res.unknown
            if res.messages:
                link.saw_peer(addr, time.monotonic())
            for msg in res.messages:
                link.stats.messages += 1
                try:
                    self.handle(msg, link, addr)
                except Exception as exc:  # noqa: BLE001 - one bad message must never stop the vehicle
                    self.counters.handler_errors += 1
                    kind = f"{msg.get_type()}:{type(exc).__name__}"
                    if kind not in self._error_kinds_seen:
                        self._error_kinds_seen.add(kind)
                        self.log(f"error handling {msg.get_type()} from {addr}: {exc!r}\n{traceback.format_exc()}", logging.ERROR)

    def handle(self, msg, link: Link, addr) -> None:
        mid = msg.get_msgId()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mid == d.MAVLINK_MSG_ID_HEARTBEAT:
            self._on_heartbeat(src, link)
        elif mid == d.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET:
            self._on_override(msg, src, link)
        elif mid == d.MAVLINK_MSG_ID_COMMAND_LONG:
            if _addressed(msg):
                p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
                self._on_command(msg.command, p, src, link, addr)
        elif mid == d.MAVLINK_MSG_ID_COMMAND_INT:
            if _addressed(msg):
                x, y = float(msg.x), float(msg.y)
                if msg.command == d.MAV_CMD_DO_REPOSITION:
                    x, y = x * 1e-7, y * 1e-7  # COMMAND_INT carries lat/lon in degE7
                p = (msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z)
                self._on_command(msg.command, p, src, link, addr, frame=msg.frame)
        elif mid == d.MAVLINK_MSG_ID_TIMESYNC:
            self._on_timesync(msg, src, link, addr)
        elif mid == d.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            if _addressed(msg):
                self._on_param_read(msg, link, addr)
        elif mid == d.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            if _addressed(msg):
                for i in range(len(PARAM_NAMES)):
                    link.send(self._param_value(i), addr)
        elif mid == d.MAVLINK_MSG_ID_PARAM_SET:
            if _addressed(msg):
                self._on_param_set(msg, link, addr)
        elif mid == d.MAVLINK_MSG_ID_STATUSTEXT:
            self._forward_companion_statustext(msg, src, link)
        elif mid in MISSION_UPLOAD_MSGS or mid in MISSION_DOWNLOAD_MSGS:
            if _addressed(msg):
                self._on_mission_protocol(msg, src, link, addr)

    # ---- operator-facing behaviour (issue 12) ------------------------------------------------
    def _param_refused(self, msg, link: Link, addr, error: int) -> None:
        """PARAM_ERROR (MAVLink's answer to a refused PARAM_SET, which QGC and MAVSDK read) before
        the PARAM_VALUE with the unchanged value, so a client knows at once why it was refused."""
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        raw = msg.param_id.encode("ascii", errors="replace")[:16]
        link.send(d.MAVLink_param_error_message(src[0], src[1], raw, -1, error), addr)

    def _make_gps_raw_int(self):
        """GPS_RAW_INT: a 3D fix at the (noisy) estimated position, as PX4 SITL's simulated GPS
        reports it, so MAVSDK's health checks and QGC see a fix."""
        v = self.vehicle
        s = v.sample
        lat, lon, alt = v.geodetic(s.pos_ned_m)
        vn, ve, vd = s.vel_ned_m_s
        ground_speed = math.hypot(vn, ve)
        cog = int(round(math.degrees(math.atan2(ve, vn)) * 100)) % 36000 if ground_speed > 0.1 else 65535
        return d.MAVLink_gps_raw_int_message(
            v.t_us, d.GPS_FIX_TYPE_3D_FIX, _clamp_int(lat * 1e7, 32), _clamp_int(lon * 1e7, 32), _clamp_int(alt * 1000, 32),
            GPS_EPH_CM, GPS_EPV_CM, _clamp_int(ground_speed * 100, 16) & 0xFFFF, cog, GPS_SATELLITES,
        )  # fmt: skip

    def _on_mission_protocol(self, msg, src, link: Link, addr) -> None:
        """Missions, geofences and rally points are not supported: answer at once, as the
        mission protocol allows, instead of letting the client time out.  An upload gets a
        MISSION_ACK with MAV_MISSION_UNSUPPORTED; a download gets MISSION_COUNT 0 (the
        vehicle holds none); a clear gets MAV_MISSION_ACCEPTED (there is nothing to clear)."""
        mid = msg.get_msgId()
        mtype = int(getattr(msg, "mission_type", d.MAV_MISSION_TYPE_MISSION))
        kind = (
            d.enums["MAV_MISSION_TYPE"][mtype].name.removeprefix("MAV_MISSION_TYPE_").lower()
            if mtype in d.enums["MAV_MISSION_TYPE"]
            else str(mtype)
        )
        if mid == d.MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
            link.send(d.MAVLink_mission_count_message(src[0], src[1], 0, mtype), addr)
            return
        if mid == d.MAVLINK_MSG_ID_MISSION_CLEAR_ALL:
            link.send(d.MAVLink_mission_ack_message(src[0], src[1], d.MAV_MISSION_ACCEPTED, mtype), addr)
            return
        link.send(d.MAVLink_mission_ack_message(src[0], src[1], d.MAV_MISSION_UNSUPPORTED, mtype), addr)
        text = f"Mission upload refused: {kind} items are not supported by this vehicle"
        self.notice(("mission", link.name, mtype), f"{link.name} {src[0]}/{src[1]}: {text}", status=text)

    def _forward_companion_statustext(self, msg, src, link: Link) -> None:
        """PX4 forwards a message from a component of its own system, unchanged, to its other
        MAVLink instances (``Mavlink::forward_message``; SITL starts both links with ``-f``):
        so a companion's STATUSTEXT on the onboard link reaches the GCS as the companion's."""
        if link is not self.onboard or src[0] != SYSTEM_ID or src == (SYSTEM_ID, COMPONENT_ID):
            return
        buf = msg.get_msgbuf()
        for a in self.gcs.targets():
            try:
                self.gcs.sock.sendto(buf, a)
                self.gcs.stats.sent += 1
            except OSError:
                self.gcs.stats.send_errors += 1

    def _on_heartbeat(self, src, link: Link) -> None:
        if src == (SYSTEM_ID, COMPONENT_ID):
            return  # our own identity: a loop or a spoof
        if link is self.onboard:
            if self.companion is None:
                self.companion = src
                self.log(f"onboard: companion {src[0]}/{src[1]} accepted (first HEARTBEAT on the onboard link)")
                link.send(self._build(d.MAVLINK_MSG_ID_HEARTBEAT))  # so it knows our state at once
        elif src not in self.gcs_peers and len(self.gcs_peers) < 64:
            self.gcs_peers.add(src)
            self.log(f"gcs: {src[0]}/{src[1]} connected")

    def _on_override(self, msg, src, link: Link) -> None:
        c = self.counters
        if link is not self.onboard or src != self.companion:
            c.overrides_rejected_source += 1
            key = (link.name, src)
            if key not in self._rejected_sources_seen and len(self._rejected_sources_seen) < 64:
                self._rejected_sources_seen.add(key)
                who = "the accepted companion" if self.companion is None else f"companion {self.companion[0]}/{self.companion[1]}"
                self.log(f"{link.name}: override from {src[0]}/{src[1]} rejected: only {who} on the onboard link may override")
            return
        if msg.target_system not in (0, SYSTEM_ID) or msg.target_component not in (0, COMPONENT_ID):
            c.overrides_rejected_target += 1
            return
        lk = self.lock
        if self.lockstep_mode and lk.peer == src and msg.time_usec == self.vehicle.t_us:
            lk.acked_us = msg.time_usec
        if msg.group_mlx != 0:
            c.overrides_other_group += 1
            return
        if self.vehicle.set_override(msg.controls) != "invalid":
            self._override_wall = time.monotonic()

    def _on_timesync(self, msg, src, link: Link, addr) -> None:
        """Lockstep registration/acknowledgement, else a normal (PX4-like) timesync reply.

        A TIMESYNC with ``tc1 == 0`` from the accepted companion on the onboard link whose
        ``ts1`` is the time_usec of a published sample (0 <= ts1 <= now, a multiple of the
        control period) registers that companion for lockstep (lockstep mode only) and
        acknowledges the sample ``ts1``.
        """
        if msg.tc1 != 0:
            return  # a response to someone else's request
        v = self.vehicle
        ts1 = msg.ts1
        is_sample_time = 0 <= ts1 <= v.t_us and ts1 % self.period_us == 0
        if self.lockstep_mode and link is self.onboard and is_sample_time:
            if src != self.companion:
                key = ("timesync", src)
                if key not in self._rejected_sources_seen and len(self._rejected_sources_seen) < 64:
                    self._rejected_sources_seen.add(key)
                    self.log(f"lockstep: registration from {src[0]}/{src[1]} ignored (not the accepted companion)")
                return
            lk = self.lock
            if lk.peer != src:
                lk.peer = src
                lk.registrations += 1
                lk.consecutive_timeouts = 0
                lk.acked_us = -1
                lk.wait_started = time.monotonic()
                self.log(f"lockstep: companion {src[0]}/{src[1]} registered (acknowledged sample t={ts1 * 1e-6:.3f} s)")
            lk.acked_us = max(lk.acked_us, ts1)
            return
        reply = d.MAVLink_timesync_message(v.t_us * 1000, ts1)
        link.send(reply, addr)

    # ---- parameters ---------------------------------------------------------------------

    def _param_value(self, index: int):
        name = PARAM_NAMES[index]
        kind = PARAM_SPECS[name][0]
        value = self.vehicle.params[name]
        if kind == "int":
            raw = struct.unpack("<f", struct.pack("<i", int(value)))[0]  # PX4 bytewise encoding
            ptype = d.MAV_PARAM_TYPE_INT32
        else:
            raw = float(value)
            ptype = d.MAV_PARAM_TYPE_REAL32
        return d.MAVLink_param_value_message(name.encode(), raw, ptype, len(PARAM_NAMES), index)

    def _on_param_read(self, msg, link: Link, addr) -> None:
        if msg.param_index >= 0:
            if msg.param_index < len(PARAM_NAMES):
                link.send(self._param_value(msg.param_index), addr)
            return
        name = msg.param_id
        if name in PARAM_SPECS:
            link.send(self._param_value(PARAM_NAMES.index(name)), addr)

    def _on_param_set(self, msg, link: Link, addr) -> None:
        name = msg.param_id
        if name not in PARAM_SPECS:
            self._param_refused(msg, link, addr, d.MAV_PARAM_ERROR_DOES_NOT_EXIST)
            self.notice(("param", "unknown"), f"Parameter {name!r} unknown")
            return
        if msg.param_type in INT_PARAM_TYPES:
            value = float(struct.unpack("<i", struct.pack("<f", msg.param_value))[0])
        else:
            value = float(msg.param_value)
        before = self.vehicle.params[name]
        res = self.vehicle.set_param(name, value)
        if res.ok:
            if self.vehicle.params[name] != before:
                self.notice(("param", name, "ok"), f"param {res.text}", "info", status=None)
        else:
            self._param_refused(msg, link, addr, d.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
            self.notice(("param", name), res.text)
        link.send(self._param_value(PARAM_NAMES.index(name)), addr)

    # ---- commands ----------------------------------------------------------------------

    def _on_command(self, command: int, p, src, link: Link, addr, frame: int = 0) -> None:
        v = self.vehicle
        after = None
        if command == d.MAV_CMD_COMPONENT_ARM_DISARM:
            res = v.arm(p[0], force=p[1] == FORCE_DISARM_MAGIC)
        elif command == d.MAV_CMD_NAV_TAKEOFF:
            res = v.takeoff(p[6])
        elif command == d.MAV_CMD_NAV_LAND:
            res = v.land()
        elif command == d.MAV_CMD_DO_REPOSITION:
            res = v.reposition(p[4], p[5], p[6], relative_alt=frame in RELATIVE_ALT_FRAMES)
        elif command == d.MAV_CMD_DO_SET_MODE:
            res = self._set_mode(p)
        elif command == d.MAV_CMD_INJECT_FAILURE:
            res = v.inject_failure(p[0], p[1], p[2])
        elif command == d.MAV_CMD_REQUEST_MESSAGE:
            res, after = self._request_message(p[0])
        elif command == d.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            if p[0] == 1.0:
                res, after = Result(ACCEPTED), d.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            else:
                res = Result(DENIED, f"Autopilot capabilities: param1 = {p[0]:g} (allowed: 1)")
        elif command == d.MAV_CMD_SET_MESSAGE_INTERVAL:
            res = self._set_message_interval(link, p[0], p[1])
        else:
            res = Result(UNSUPPORTED, f"Command {command} unsupported")
        if res.ok and self.hold is not None and command == self.hold[1]:
            self._hold_released = True
        ack = d.MAVLink_command_ack_message(command, RESULT_CODES[res.code], 0, 0, src[0], src[1])
        link.send(ack, addr)
        if after is not None:
            link.send(self._build(after), addr)
        self._send_esc_info_on_change()  # e.g. an injected failure: at once, not at the next 10 Hz slot
        name = d.enums["MAV_CMD"][command].name if command in d.enums["MAV_CMD"] else str(command)
        who = f"{link.name} {src[0]}/{src[1]}: {name}"
        if res.ok:
            if res.text and not res.text.startswith("already"):
                self.notice(("cmd", link.name, command, res.text), f"{who}: {res.text}", "info", status=None)
        else:
            text = res.text or f"{name}: {res.code}"
            self.notice(("cmd", link.name, command, text), f"{who}: {text}", status=text)
        self._emit_events()

    def _set_mode(self, p) -> Result:
        base, main, sub = p[0], p[1], p[2]
        if not (_is_int(base) and int(base) & d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return Result(DENIED, f"Set mode denied: base mode {base:g} (allowed: custom mode flag set, PX4 modes)")
        if not (_is_int(main) and _is_int(sub)):
            return Result(DENIED, f"Set mode denied: mode {main:g}/{sub:g} (allowed: PX4 main/sub mode numbers)")
        want = (int(main), int(sub))
        if want[0] == PX4_MAIN_MODE["OFFBOARD"]:
            want = (want[0], 0)
        if want[0] == PX4_MAIN_MODE["POSCTL"]:  # MAVSDK's "hold" on some paths; no RC here
            want = PX4_MODE["hold"]
        for mode, pm in PX4_MODE.items():
            if pm == want:
                return self.vehicle.set_mode(mode)
        return Result(
            DENIED,
            f"Mode {px4_mode_name(int(main), int(sub))} ({int(main)}/{int(sub)}) not supported (allowed: AUTO.LOITER, AUTO.TAKEOFF, AUTO.LAND, OFFBOARD)",
        )

    def _request_message(self, msgid: float):
        if not (_is_int(msgid) and 0 <= msgid < 2**24):
            return Result(DENIED, f"Request message denied: id {msgid:g} (allowed: a message id 0..16777215)"), None
        mid = int(msgid)
        if mid in (d.MAVLINK_MSG_ID_AUTOPILOT_VERSION, d.MAVLINK_MSG_ID_HOME_POSITION) or mid in self.onboard.streams:
            return Result(ACCEPTED), mid
        if mid in ESC_MSGS:
            return Result(UNSUPPORTED, f"Request message {mid}: no ESC telemetry (esc.telemetry = none)"), None
        return Result(UNSUPPORTED, f"Request message {mid} unsupported"), None

    def _set_message_interval(self, link: Link, msgid: float, interval_us: float) -> Result:
        if not (_is_int(msgid) and 0 <= msgid < 2**24):
            return Result(DENIED, f"Message interval denied: id {msgid:g} (allowed: a message id)")
        mid = int(msgid)
        if mid in ESC_MSGS and mid not in link.streams:
            return Result(UNSUPPORTED, f"Message interval: message {mid}: no ESC telemetry (esc.telemetry = none)")
        if mid not in link.streams:
            return Result(UNSUPPORTED, f"Message interval: message {mid} is not streamed")
        if not (_is_int(interval_us) and (interval_us in (-1.0, 0.0) or 1.0 <= interval_us <= 1e8)):
            return Result(DENIED, f"Message interval denied: {interval_us:g} us (allowed: -1 off, 0 default, 1..1e8 us)")
        st = link.streams[mid]
        iv = int(interval_us)
        if iv == -1:
            st.interval_us = 0
        elif iv == 0:
            st.interval_us = st.default_interval_us
        else:
            st.interval_us = max(self.period_us, iv)
        st.next_due_us = self.vehicle.t_us
        hz = 0.0 if st.interval_us == 0 else 1e6 / st.interval_us
        return Result(ACCEPTED, f"{link.name}: message {mid} at {hz:g} Hz")

    # ---- report -----------------------------------------------------------------------------

    def report(self) -> dict:
        rep = self.vehicle.report()
        wall = time.monotonic() - self._loop_wall0
        c = self.counters
        rep["clock"] = "lockstep" if self.lockstep_mode else "realtime"
        rep["runtime"] = {
            "wall_time_s": wall,
            "real_time_factor": (self.vehicle.t_s / wall) if wall > 0 else None,
            "speed": self.speed,
            "links": {link.name: vars(link.stats).copy() for link in self.links},
            "overrides_rejected_source": c.overrides_rejected_source,
            "overrides_rejected_target": c.overrides_rejected_target,
            "overrides_other_group": c.overrides_other_group,
            "handler_errors": c.handler_errors,
            "suppressed_notices": self.suppressed_notices,
            "realtime_skips": c.realtime_skips,
            "companion": list(self.companion) if self.companion else None,
            "lockstep": {
                "peer": list(self.lock.peer) if self.lock.peer else None,
                "registrations": self.lock.registrations,
                "timeouts": self.lock.timeouts,
                "drops": self.lock.drops,
            },
            "stop_reason": self.stop_reason,
            "pid": os.getpid(),
        }
        return rep


def px4_mode_name(main: int, sub: int) -> str:
    """PX4's name for a custom mode, e.g. 4/4 -> ``AUTO.MISSION``, 6/0 -> ``OFFBOARD``."""
    mains = {v: k for k, v in PX4_MAIN_MODE.items()}
    subs = {v: k for k, v in PX4_AUTO_SUB_MODE.items()}
    name = mains.get(main, f"main mode {main}")
    if main == PX4_MAIN_MODE["AUTO"]:
        name += "." + subs.get(sub, f"sub mode {sub}")
    return name


def _addressed(msg) -> bool:
    return msg.target_system in (0, SYSTEM_ID) and msg.target_component in (0, COMPONENT_ID)


def _is_int(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v) and float(v) == int(v)


def _clamp_int(v: float, bits: int) -> int:
    lo, hi = -(2 ** (bits - 1)), 2 ** (bits - 1) - 1
    if not math.isfinite(v):
        return 0
    return max(lo, min(hi, int(round(v))))


def _euler(q) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw
