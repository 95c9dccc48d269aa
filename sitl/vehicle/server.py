"""The SITL vehicle process: MAVLink 2 over UDP around the pure :class:`~sitl.vehicle.core.Vehicle`.

This is the thin I/O layer that wires the parts: the two links (:mod:`sitl.vehicle.links`),
the clocks (:mod:`sitl.vehicle.clock`), the telemetry (:mod:`sitl.vehicle.telemetry`), the
command and parameter protocols (:mod:`sitl.vehicle.commands`, :mod:`sitl.vehicle.params`)
and the operator's log lines and STATUSTEXT (:mod:`sitl.vehicle.notices`).  It owns the
loop, the signals and the statistics, and decides who may do what on which link: the
onboard link accepts one companion (its first HEARTBEAT), and only that companion may
override the motors or register for lockstep.  Everything physical happens in
:mod:`sitl.vehicle.core`.
"""

from __future__ import annotations

import logging
import math
import os
import select
import signal
import socket
import time
import traceback
from dataclasses import dataclass

from failsafe.mavlink import dialect
from sitl.model.config import SitlConfig
from sitl.vehicle import telemetry
from sitl.vehicle.clock import FROZEN_REPUBLISH_S, Lockstep, RealtimePacer, Stops
from sitl.vehicle.commands import MISSION_MSGS, Commands
from sitl.vehicle.core import Vehicle
from sitl.vehicle.links import COMPONENT_ID, SYSTEM_ID, Link, addressed
from sitl.vehicle.notices import Notices
from sitl.vehicle.params import Params

d = dialect
log = logging.getLogger("sitl")

MAX_LOGGED_SOURCES = 64  # rejected sources (and GCS peers) logged once each, this many at most


@dataclass
class Counters:
    """What the server refused or could not handle (in the stats lines and the report)."""

    overrides_rejected_source: int = 0  # not from the accepted companion on the onboard link
    overrides_rejected_target: int = 0  # addressed to another system or component
    overrides_other_group: int = 0  # group_mlx other than 0 (an acknowledgement at most, in lockstep)
    handler_errors: int = 0  # messages whose handler raised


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
        self._poll_wall = time.monotonic()  # wall time the sockets were last looked at
        self.period_us = v.period_us
        binds = binds or {}
        remotes = remotes or {}
        na = () if v.esc_telemetry else telemetry.ESC_MSGS

        def link(name: str) -> Link:
            streams = telemetry.streams(cfg.telemetry, self.period_us, na)
            return Link(name, getattr(cfg.links, name), streams, binds.get(name), remotes.get(name))

        self.onboard = link("onboard")
        try:
            self.gcs = link("gcs")
        except OSError:
            self.onboard.close()
            raise
        self.links = (self.onboard, self.gcs)
        self.companion: tuple[int, int] | None = None
        self.gcs_peers: set[tuple[int, int]] = set()
        clock = cfg.clock
        self.lock = Lockstep(clock.lockstep_timeout_s, clock.lockstep_max_timeouts, self.log)
        self.pacer = RealtimePacer(self.period_us, speed, clock.realtime_max_lag_s, self.log)
        self.stops = Stops(cfg, lockstep, self.log)
        self.telemetry = telemetry.Telemetry(v, self.links)
        self.notices = Notices(self.links, self.log)
        self.params = Params(v, self.notices)
        self.commands = Commands(v, self.telemetry, self.notices, self.stops, self.onboard, self._emit_events)
        # the messages served only when addressed to this vehicle (or broadcast): handler(msg, src, link, addr)
        self._addressed_handlers = {
            d.MAVLINK_MSG_ID_COMMAND_LONG: self.commands.on_command_long,
            d.MAVLINK_MSG_ID_COMMAND_INT: self.commands.on_command_int,
            d.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self.params.on_read,
            d.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self.params.on_list,
            d.MAVLINK_MSG_ID_PARAM_SET: self.params.on_set,
            **dict.fromkeys(MISSION_MSGS, self.commands.on_mission),
        }
        self.counters = Counters()
        self.stop_reason: str | None = None
        self._logged_sources: set = set()
        self._error_kinds_seen: set[str] = set()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._loop_wall0 = time.monotonic()
        self._stats_last: tuple = ()
        self._stats_next = self._loop_wall0 + clock.stats_interval_s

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
            if self.stops.frozen:
                wait = "a lockstep companion registers" if self.lockstep_mode else "the companion's first override"
                self.log(f"in-air start with motors {list(self.cfg.start.failed_motors)} failed: frozen until {wait}")
            self._emit_events()
            self._loop_wall0 = time.monotonic()
            self.telemetry.publish()
            self.stops.enter_hold_if_due(self.vehicle.t_us)
            self._loop()
            self._log_stats(only_if_changed=False)
            self.log(f"stopped ({self.stop_reason})")
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)

    def _loop(self) -> None:
        v = self.vehicle
        lk = self.lock
        self.pacer.restart()
        next_frozen = time.monotonic() + FROZEN_REPUBLISH_S
        while self.stop_reason is None:
            now = time.monotonic()
            self._housekeeping(now)
            if self.stops.still:
                self.poll(max(0.0, next_frozen - now))
                released = self.stops.release(
                    registered=lk.peer is not None,
                    companion=self.companion is not None,
                    overridden=self._override_wall > -math.inf,
                )
                if released:
                    self._loop_wall0 = time.monotonic()
                    self.pacer.restart()
                    lk.arm()
                elif time.monotonic() >= next_frozen:
                    self.telemetry.publish(force_all=True)
                    next_frozen = time.monotonic() + FROZEN_REPUBLISH_S
                continue
            if self.lockstep_mode:
                if lk.waiting(v.t_us):
                    deadline = lk.deadline()
                    self.poll(max(0.0, deadline - now))
                    if not lk.wait_over(v.t_us, deadline):
                        continue
                else:
                    self.poll(0.0)
            else:
                if now < self.pacer.next_tick:
                    self.poll(self.pacer.next_tick - now)
                    continue
                self.pacer.advance(now)
                self._realtime_before_tick()
            if self.stop_reason is not None:
                break
            self.tick()
            if self.duration_us is not None and v.t_us >= self.duration_us:
                self.stop_reason = f"duration {self.duration_us * 1e-6:g} s reached"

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

    def tick(self) -> None:
        self.vehicle.step()
        self.telemetry.send_esc_info_on_change()  # the ESC telemetry first, then what the autopilot makes of it
        self._emit_events()
        self.telemetry.publish()
        self.lock.arm()
        self.stops.enter_hold_if_due(self.vehicle.t_us)

    def _emit_events(self) -> None:
        for ev in self.vehicle.drain_events():
            self.notices.event(ev)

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
        for msg, addr in link.receive():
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
        elif mid == d.MAVLINK_MSG_ID_TIMESYNC:
            self._on_timesync(msg, src, link, addr)
        elif mid == d.MAVLINK_MSG_ID_STATUSTEXT:
            self._forward_companion_statustext(msg, src, link)
        else:
            handler = self._addressed_handlers.get(mid)
            if handler is not None and addressed(msg):
                handler(msg, src, link, addr)

    def _first_time(self, key) -> bool:
        """True the first time ``key`` (a rejected source) is seen, for the first MAX_LOGGED_SOURCES keys."""
        if key in self._logged_sources or len(self._logged_sources) >= MAX_LOGGED_SOURCES:
            return False
        self._logged_sources.add(key)
        return True

    def _forward_companion_statustext(self, msg, src, link: Link) -> None:
        """PX4 forwards a message from a component of its own system, unchanged, to its other
        MAVLink instances (``Mavlink::forward_message``; SITL starts both links with ``-f``):
        so a companion's STATUSTEXT on the onboard link reaches the GCS as the companion's."""
        if link is not self.onboard or src[0] != SYSTEM_ID or src == (SYSTEM_ID, COMPONENT_ID):
            return
        self.gcs.forward(msg)

    def _on_heartbeat(self, src, link: Link) -> None:
        if src == (SYSTEM_ID, COMPONENT_ID):
            return  # our own identity: a loop or a spoof
        if link is self.onboard:
            if self.companion is None:
                self.companion = src
                self.log(f"onboard: companion {src[0]}/{src[1]} accepted (first HEARTBEAT on the onboard link)")
                link.send(self.telemetry.build(d.MAVLINK_MSG_ID_HEARTBEAT))  # so it knows our state at once
        elif src not in self.gcs_peers and len(self.gcs_peers) < MAX_LOGGED_SOURCES:
            self.gcs_peers.add(src)
            self.log(f"gcs: {src[0]}/{src[1]} connected")

    def _on_override(self, msg, src, link: Link) -> None:
        c = self.counters
        if link is not self.onboard or src != self.companion:
            c.overrides_rejected_source += 1
            if self._first_time((link.name, src)):
                who = "the accepted companion" if self.companion is None else f"companion {self.companion[0]}/{self.companion[1]}"
                self.log(f"{link.name}: override from {src[0]}/{src[1]} rejected: only {who} on the onboard link may override")
            return
        if not addressed(msg):
            c.overrides_rejected_target += 1
            return
        if self.lockstep_mode:
            self.lock.ack(src, msg.time_usec, self.vehicle.t_us)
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
                if self._first_time(("timesync", src)):
                    self.log(f"lockstep: registration from {src[0]}/{src[1]} ignored (not the accepted companion)")
                return
            self.lock.register(src, ts1)
            return
        link.send(d.MAVLink_timesync_message(v.t_us * 1000, ts1), addr)

    # ---- statistics and report ------------------------------------------------------------

    def _housekeeping(self, now: float) -> None:
        self.telemetry.heartbeat_backstop(now)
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
            self.notices.suppressed,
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
            f"handler errors {c.handler_errors}; notices suppressed {self.notices.suppressed}"
        )
        self.log("stats: " + "; ".join(parts))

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
            "suppressed_notices": self.notices.suppressed,
            "realtime_skips": self.pacer.skips,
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
