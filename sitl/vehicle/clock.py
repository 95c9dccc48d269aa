"""When sim time advances: real-time pacing, lockstep with a companion, and what holds sim time still.

Real time (:class:`RealtimePacer`): one control period of sim time per ``period / speed`` of
wall time, paced by the server's ``select()`` timeouts.  Lockstep (:class:`Lockstep`): as
fast as possible; when a companion has registered (TIMESYNC), every tick first waits, up to
``clock.lockstep_timeout_s`` of wall time, for that companion's acknowledgement of the
previous sample.  :class:`Stops`: an in-air start with failed motors is frozen until the
companion is there, and the config's holds stop sim time at fixed times until a command.

These are the state machines; the server's loop waits on its sockets for as long as they say.
"""

from __future__ import annotations

import logging
import time

from sitl.model.config import SitlConfig
from sitl.vehicle.notices import command_name

FROZEN_REPUBLISH_S = 0.1  # wall s, telemetry period while an in-air start waits for a companion
FROZEN_MAX_WAIT_S = (
    10.0  # wall s, a real-time in-air start waits this long after the companion's first HEARTBEAT for its first override
)


class RealtimePacer:
    """The wall time of the next real-time tick; skips ahead (and logs) when far behind."""

    def __init__(self, period_us: int, speed: float, max_lag_s: float, log):
        self.period_wall = period_us * 1e-6 / speed
        self.max_lag_s = max_lag_s
        self.log = log
        self.skips = 0
        self.next_tick = time.monotonic() + self.period_wall

    def restart(self) -> None:
        """The next tick one period from now (sim time starts, or runs again)."""
        self.next_tick = time.monotonic() + self.period_wall

    def advance(self, now: float) -> None:
        """A tick runs now: the next one a period after this one was due, or after ``now`` when
        more than ``max_lag_s`` behind."""
        if now - self.next_tick > self.max_lag_s:
            self.skips += 1
            if self.skips in (1, 10, 100) or self.skips % 1000 == 0:
                self.log(f"real time: {now - self.next_tick:.3f} s behind, skipping ahead ({self.skips} times)")
            self.next_tick = now
        self.next_tick += self.period_wall


class Lockstep:
    """The lockstep companion: unregistered (``peer`` None) until its TIMESYNC registers it; while
    registered, each tick waits for its acknowledgement of the previous sample (``acked_us``) for up
    to ``timeout_s`` of wall time; ``max_timeouts`` timeouts in a row drop the registration."""

    def __init__(self, timeout_s: float, max_timeouts: int, log):
        self.timeout_s = timeout_s
        self.max_timeouts = max_timeouts
        self.log = log
        self.peer: tuple[int, int] | None = None  # (sysid, compid) of the registered companion
        self.acked_us = -1  # time_usec of the latest sample it acknowledged
        self.wait_started = 0.0
        self.consecutive_timeouts = 0
        self.timeouts = 0
        self.registrations = 0
        self.drops = 0

    def arm(self) -> None:
        """A sample went out: the wait for its acknowledgement starts now."""
        self.wait_started = time.monotonic()

    def waiting(self, t_us: int) -> bool:
        """True while the registered companion has not acknowledged the sample ``t_us``."""
        return self.peer is not None and self.acked_us < t_us

    def deadline(self) -> float:
        return self.wait_started + self.timeout_s

    def register(self, src: tuple[int, int], ts1: int) -> None:
        """``src``'s registration TIMESYNC, which acknowledges the sample ``ts1``."""
        if self.peer != src:
            self.peer = src
            self.registrations += 1
            self.consecutive_timeouts = 0
            self.acked_us = -1
            self.wait_started = time.monotonic()
            self.log(f"lockstep: companion {src[0]}/{src[1]} registered (acknowledged sample t={ts1 * 1e-6:.3f} s)")
        self.acked_us = max(self.acked_us, ts1)

    def ack(self, src: tuple[int, int], time_usec: int, t_us: int) -> None:
        """An override from ``src`` stamped with the current sample ``t_us`` acknowledges it."""
        if self.peer == src and time_usec == t_us:
            self.acked_us = time_usec

    def wait_over(self, t_us: int, deadline: float) -> bool:
        """After waiting for the acknowledgement of ``t_us`` until ``deadline`` at most: True when the
        tick may run (acknowledged, or timed out), False to wait on."""
        if self.peer is None or self.acked_us >= t_us:
            self.consecutive_timeouts = 0
            return True
        if time.monotonic() < deadline:
            return False
        self.timeouts += 1
        self.consecutive_timeouts += 1
        if self.consecutive_timeouts >= self.max_timeouts:
            self.log(
                f"lockstep: companion {self.peer[0]}/{self.peer[1]} missed {self.consecutive_timeouts} acks "
                f"in a row ({self.timeout_s:g} s each): registration dropped, running free",
                logging.WARNING,
            )
            self.peer = None
            self.drops += 1
        return True


class Stops:
    """What keeps sim time still: an in-air start with failed motors (*frozen* until the companion
    is there) and the config's holds (sim time stopped at ``t_s`` until a command is accepted)."""

    def __init__(self, cfg: SitlConfig, lockstep: bool, log):
        self.lockstep = lockstep
        self.log = log
        self.frozen = cfg.start.kind == "in_air" and bool(cfg.start.failed_motors)
        self._holds = [(int(round(h.t_s * 1e6)), h.until_command) for h in cfg.clock.holds]
        self.hold: tuple[int, int] | None = None  # (t_us, command) while sim time is held
        self._hold_released = False
        self._companion_wall: float | None = None  # wall time a frozen start first saw the companion

    @property
    def still(self) -> bool:
        return self.frozen or self.hold is not None

    def enter_hold_if_due(self, t_us: int) -> None:
        if self.hold is None and self._holds and t_us >= self._holds[0][0]:
            self.hold = self._holds.pop(0)
            self._hold_released = False
            self.log(f"hold: sim time stopped until {command_name(self.hold[1])} is accepted")

    def command_accepted(self, command: int) -> None:
        if self.hold is not None and command == self.hold[1]:
            self._hold_released = True

    def release(self, *, registered: bool, companion: bool, overridden: bool) -> bool:
        """Release what keeps sim time still; True once nothing does.  ``registered``: a lockstep
        companion is registered; ``companion``: the onboard link has accepted one; ``overridden``:
        it has sent an accepted override."""
        if self.frozen and self._frozen_released(registered, companion, overridden):
            self.frozen = False
            self.log("frozen start released: sim time runs")
        if self.hold is not None and self._hold_released:
            self.hold = None
            self.log("hold released: sim time runs")
        return not self.still

    def _frozen_released(self, registered: bool, companion: bool, overridden: bool) -> bool:
        """Lockstep: once the companion registers.  Real time: at the companion's first
        override, so that the birotor loop starts at sim time 0 as in the paper's in-air cases
        (releasing at its first HEARTBEAT let the vehicle fall for as long as the daemon took
        to see a sample and detect the failure: 0.2-0.5 m of error in case_a); a companion
        that sends none is given FROZEN_MAX_WAIT_S after its first HEARTBEAT."""
        if self.lockstep:
            return registered
        if not companion:
            return False
        if overridden:
            return True
        if self._companion_wall is None:
            self._companion_wall = time.monotonic()
        if time.monotonic() - self._companion_wall >= FROZEN_MAX_WAIT_S:
            self.log(f"frozen start: no override from the companion in {FROZEN_MAX_WAIT_S:g} s: sim time runs", logging.WARNING)
            return True
        return False
