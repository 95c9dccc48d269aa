"""Motor-failure detection from ESC and status telemetry (pure).

Evidence, each with a configurable persistence (consecutive samples) so that a
single bad sample does not trigger it:

* ESC_INFO: a ``failure_flags`` bit set, or the motor's ``info`` online bit cleared;
* ESC_STATUS rpm against the commanded output (ACTUATOR_OUTPUT_STATUS): far too
  low (a dead motor without a flag) or too high (a propeller lost: the motor spins
  up unloaded);
* the vehicle's STATUSTEXT naming a failed motor.

A detection carries the motor, the kind, the source and its evidence.
"""

from __future__ import annotations

import math
import re
from collections import deque
from dataclasses import dataclass, field

from failsafe.core.messages import ActuatorOutputs, EscInfo, EscStatus
from failsafe.core.settings import DetectionSettings
from failsafe.model.units import RAD_S_TO_RPM

STATUSTEXT_RE = re.compile(r"\b(?:motor|esc)\s*#?\s*(\d)\b.*?\b(fail\w*|off|offline|lost|dead)\b", re.IGNORECASE)
STATUSTEXT_CLEARED_RE = re.compile(r"\b(clear\w*|ok|restored|recovered|denied)\b", re.IGNORECASE)


@dataclass(frozen=True)
class Detection:
    motor: int  # 1-based
    kind: str  # "motor_off" | "propeller_loss" | "unknown"
    source: str  # "esc_failure_flags" | "esc_offline" | "rpm_low" | "rpm_high" | "statustext"
    time_s: float
    evidence: dict = field(default_factory=dict)


class FailureDetector:
    """``motor_time_constant_up_s``/``_down_s``: the rotors' lag.  The rpm is judged against the
    speed the command would have produced by now through that lag, not the command itself,
    so a healthy rotor still coasting down after a fast drop is not a lost propeller."""

    def __init__(
        self,
        settings: DetectionSettings,
        motor_speed_max_rad_s: float,
        n_motors: int = 4,
        motor_time_constant_up_s: float = 0.0,
        motor_time_constant_down_s: float = 0.0,
    ):
        self.s = settings
        self.rpm_full = motor_speed_max_rad_s * RAD_S_TO_RPM
        self.n = n_motors
        self.tau_up_s = motor_time_constant_up_s
        self.tau_down_s = motor_time_constant_down_s
        self.reset()

    def reset(self) -> None:
        self._flag_count = [0] * self.n
        self._low_count = [0] * self.n
        self._high_count = [0] * self.n
        self._outputs: ActuatorOutputs | None = None
        self._expected: tuple[float, ...] | None = None  # lag-filtered command, fractions
        self._recent: deque[tuple[float, tuple[float, ...]]] = deque()  # (time_s, lag-filtered command)
        self._recent_raw: deque[tuple[float, tuple[float, ...]]] = deque()  # (time_s, command)
        self.reported: set[int] = set()
        self.rejected_outputs = 0

    def forget(self, motor: int) -> None:
        """Let ``motor`` be reported again (its detection was not acted on)."""
        self.reported.discard(motor)

    def _report(self, motor_index: int, kind: str, source: str, time_s: float, **evidence) -> Detection | None:
        motor = motor_index + 1
        if motor in self.reported:
            return None
        self.reported.add(motor)
        return Detection(motor, kind, source, time_s, evidence)

    def on_esc_info(self, m: EscInfo) -> list[Detection]:
        out = []
        for j, flags in enumerate(m.failure_flags):
            i = m.first_index + j
            if i >= self.n:
                break
            online = bool(m.online_mask >> j & 1)
            if flags or not online:
                self._flag_count[i] += 1
            else:
                self._flag_count[i] = 0
            if self._flag_count[i] >= self.s.flag_persistence:
                source = "esc_failure_flags" if flags else "esc_offline"
                d = self._report(
                    i, "motor_off", source, m.time_s, failure_flags=flags, online=online, samples=self._flag_count[i]
                )
                if d:
                    out.append(d)
        return out

    def on_outputs(self, m: ActuatorOutputs) -> bool:
        """Take the commanded outputs (converted to fractions of full speed); False if they are
        outside the configured scale, which would make every rpm comparison meaningless."""
        if self.s.output_scale == "pwm":
            lo, hi = self.s.pwm_min_us, self.s.pwm_max_us
            fr = tuple((v - lo) / (hi - lo) for v in m.fractions)
        else:
            fr = m.fractions
        if not all(-0.01 <= v <= 1.01 for v in fr[: self.n]):
            self.rejected_outputs += 1
            self._outputs = None  # judge nothing against a command we do not understand
            self._recent.clear()
            self._recent_raw.clear()
            self._low_count = [0] * self.n
            self._high_count = [0] * self.n
            return False
        cmd = tuple(min(1.0, max(0.0, v)) for v in fr)
        prev, before = self._outputs, self._expected
        if prev is None or before is None or self.tau_up_s <= 0.0 or not 0.0 <= m.time_s - prev.time_s <= 1.0:
            self._expected = cmd  # no lag to model, or no history: the command itself
        else:
            # the previous command was held since prev.time_s: first-order lag, up or down
            dt = m.time_s - prev.time_s
            self._expected = tuple(
                c + (e - c) * math.exp(-dt / (self.tau_up_s if c > e else self.tau_down_s))
                for c, e in zip(prev.fractions, before)
            )
        self._outputs = ActuatorOutputs(m.time_s, cmd)
        self._recent.append((m.time_s, self._expected))
        self._recent_raw.append((m.time_s, cmd))
        while self._recent and (m.time_s - self._recent[0][0] > self.s.rpm_window_s or m.time_s < self._recent[0][0]):
            self._recent.popleft()
            self._recent_raw.popleft()
        return True

    def on_esc_status(self, m: EscStatus) -> list[Detection]:
        out = []
        cmd = self._outputs
        if cmd is None:
            return out
        for j, rpm in enumerate(m.rpm):
            i = m.first_index + j
            if i >= self.n or i >= len(cmd.fractions):
                break
            frac = cmd.fractions[i]
            # the speeds a healthy rotor may be at now, given the lag model's error and the output and
            # telemetry latencies: anywhere between the lagged and the raw command over the window.
            # Too low is judged against the lowest of them, too high against the highest.
            window = [v for (_, e), (_, c) in zip(self._recent, self._recent_raw) for v in (e[i], c[i])] or [frac]
            lo, hi = min(window), max(window)
            if lo < self.s.rpm_min_command:
                self._low_count[i] = self._high_count[i] = 0
                continue
            expected = self._expected[i] * self.rpm_full if self._expected is not None else frac * self.rpm_full
            low_ratio, high_ratio = rpm / (lo * self.rpm_full), rpm / (hi * self.rpm_full)
            self._low_count[i] = self._low_count[i] + 1 if low_ratio < self.s.rpm_low_fraction else 0
            self._high_count[i] = self._high_count[i] + 1 if high_ratio > self.s.rpm_high_fraction else 0
            ev = {"rpm": rpm, "expected_rpm": round(expected, 1), "command": round(frac, 4)}
            if self._low_count[i] >= self.s.rpm_persistence:
                d = self._report(i, "motor_off", "rpm_low", m.time_s, samples=self._low_count[i], **ev)
                if d:
                    out.append(d)
            elif self._high_count[i] >= self.s.rpm_persistence:
                d = self._report(i, "propeller_loss", "rpm_high", m.time_s, samples=self._high_count[i], **ev)
                if d:
                    out.append(d)
        return out

    def on_statustext(self, text: str, time_s: float) -> list[Detection]:
        if not self.s.statustext:
            return []
        match = STATUSTEXT_RE.search(text)
        if not match or STATUSTEXT_CLEARED_RE.search(text):
            return []
        motor = int(match.group(1))
        if not 1 <= motor <= self.n:
            return []
        d = self._report(motor - 1, "unknown", "statustext", time_s, text=text)
        return [d] if d else []
