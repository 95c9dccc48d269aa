"""The loop delay measured online (pure: no sockets, no clock; times are passed in).

The birotor loop is designed for ``control.loop_delay_s``.  What the link really adds is
measured while the daemon monitors: it sends TIMESYNC requests (``tc1 = 0``, ``ts1`` its own
monotonic time) and the vehicle echoes ``ts1`` in its reply, as PX4, ArduPilot and the SITL
do.  Half the round trip is the one-way link delay; the loop delay is that plus the age of a
sample when it is sent and the autopilot's output period (both configured: the link cannot
see them).  When the measured loop delay, to the nearest 10 ms, stays above the one designed
for, the daemon designs its controllers again for it before any failure (docs/operator.md, "Engagement and the landing").
"""

from __future__ import annotations

from bisect import bisect_left, insort
from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DelayEstimate:
    samples: int
    rtt_median_s: float
    rtt_p95_s: float

    @property
    def one_way_s(self) -> float:
        """A cautious one-way delay: half the 95th-percentile round trip."""
        return 0.5 * self.rtt_p95_s


class LinkDelayEstimator:
    """Round trips of the TIMESYNC probes, over the last ``window`` replies."""

    def __init__(self, window: int = 30, max_rtt_s: float = 2.0):
        self.window = window
        self.max_rtt_s = max_rtt_s
        self.pending: dict[int, float] = {}  # ts1 stamp (ns) -> time sent, s
        self.rtts_s: deque[float] = deque(maxlen=window)
        self.unmatched = 0

    def sent(self, stamp_ns: int, now_s: float) -> None:
        self.pending[stamp_ns] = now_s
        # forget probes whose reply never came (lost), so the table cannot grow without bound
        for k in [k for k, t in self.pending.items() if now_s - t > self.max_rtt_s]:
            del self.pending[k]

    def reply(self, stamp_ns: int, now_s: float) -> float | None:
        """A TIMESYNC reply echoing ``stamp_ns``: the round trip, or None if it is no probe of ours."""
        t = self.pending.pop(stamp_ns, None)
        if t is None or not 0.0 <= now_s - t <= self.max_rtt_s:
            self.unmatched += 1
            return None
        rtt = now_s - t
        self.rtts_s.append(rtt)
        return rtt

    def estimate(self, min_samples: int = 5) -> DelayEstimate | None:
        if len(self.rtts_s) < min_samples:
            return None
        r = np.asarray(self.rtts_s)
        return DelayEstimate(len(r), float(np.median(r)), float(np.percentile(r, 95)))


def needed_loop_delay_s(
    est: DelayEstimate, sample_age_s: float, output_period_s: float, step_s: float = 0.01, round_trip: bool = False
) -> float:
    """The loop delay to design for: the measured one-way link delay plus the sample's age and the
    autopilot's output period, rounded to the nearest ``step_s`` (designs are kept to a few values).
    Not rounded up: a design for a longer delay than the real one loses the vehicle too (a 30 ms
    design on a 20 ms loop crashed the real-time hover failure).

    ``round_trip``: the horizon of the state prediction (``control.predict_state``): the whole
    median round trip (downlink and uplink) plus the age and the output period, which is the
    loop's delay; a sample's own lateness is added per sample (:class:`ArrivalLag`)."""
    link = est.rtt_median_s if round_trip else est.one_way_s
    raw = link + sample_age_s + output_period_s
    return float(np.round(raw / step_s) * step_s)


class ArrivalLag:
    """How late a sample arrives compared with the recent ones (pure; times passed in).

    ``lag = arrival wall time - the sample's vehicle time`` is the clock offset plus the
    sample's age and its downlink delay; its median over the last ``window`` samples is
    the nominal one, and a sample's lateness is its lag less the median (a sample held up
    by jitter: > 0).  A lag more than ``resync_s`` from the median (a vehicle reboot, a
    clock jump) starts the window again."""

    def __init__(self, window: int = 200, resync_s: float = 1.0):
        self.window = window
        self.resync_s = resync_s
        self._lags: deque[float] = deque()
        self._sorted: list[float] = []

    def lateness_s(self, arrival_s: float, sample_time_s: float, learn: bool = True) -> float:
        """This sample's lateness (0 for the first), then it joins the window (``learn``; not for a
        sample the daemon predicted, whose 'arrival' is when it was due)."""
        lag = arrival_s - sample_time_s
        if not learn:
            return lag - self.median_s if self._sorted else 0.0
        if self._sorted and abs(lag - self.median_s) > self.resync_s:
            self._lags.clear()
            self._sorted.clear()
        late = lag - self.median_s if self._sorted else 0.0
        self._lags.append(lag)
        insort(self._sorted, lag)
        if len(self._lags) > self.window:
            old = self._lags.popleft()
            del self._sorted[bisect_left(self._sorted, old)]
        return late

    @property
    def median_s(self) -> float:
        s = self._sorted
        return s[len(s) // 2] if s else 0.0
