"""What the daemon says happened: one frozen dataclass per kind of event.

The state machine and the daemon's policy return these among their actions.  The I/O layer
logs each as one line (``name`` and :meth:`Event.fields`), passes it to the autopilot adapter,
and sends the operator's GCS the STATUSTEXT of :meth:`Event.gcs_text` (``None``: the GCS hears
nothing of it).  Texts are in words a pilot reads at a glance; over 50 characters they go out
as MAVLink 2 chunks.  Callers match events by type, never by name.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import ClassVar

# MAV_SEVERITY (MAVLink common.xml), here so that the core stays free of pymavlink.
SEVERITY_EMERGENCY, SEVERITY_ALERT, SEVERITY_CRITICAL, SEVERITY_ERROR = 0, 1, 2, 3
SEVERITY_WARNING, SEVERITY_NOTICE, SEVERITY_INFO = 4, 5, 6

KIND_TEXT = {"motor_off": "stopped", "propeller_loss": "propeller lost", "unknown": "failed"}
SOURCE_TEXT = {"esc_failure_flags": "ESC flag", "esc_offline": "ESC offline", "rpm_low": "rpm low", "rpm_high": "rpm high",
               "statustext": "vehicle text"}  # fmt: skip


def _ne(v) -> str:
    return f"N{v[0]:+.1f} E{v[1]:+.1f} m"


@dataclass(frozen=True)
class Event:
    """An event: its log ``name`` and its fields.  Fields named in ``OPTIONAL`` are left out when None."""

    name: ClassVar[str] = "event"
    OPTIONAL: ClassVar[tuple[str, ...]] = ()

    def fields(self) -> dict:
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in self.OPTIONAL and v is None:
                continue
            if f.name == "evidence":
                out.update(v)
            else:
                out[f.name] = v
        return out

    def gcs_text(self) -> tuple[int, str] | None:
        """(MAV_SEVERITY, text) the GCS gets for this event, or None."""
        return None


# ---- the state machine ------------------------------------------------------------------------


@dataclass(frozen=True)
class Detected(Event):
    name: ClassVar[str] = "detected"
    motor: int
    kind: str
    source: str
    time_s: float
    evidence: dict = field(default_factory=dict)  # logged as fields of their own

    def gcs_text(self):
        how = KIND_TEXT.get(self.kind, self.kind)
        return SEVERITY_CRITICAL, f"Failsafe: motor {self.motor} {how} ({SOURCE_TEXT.get(self.source, self.source)})"


@dataclass(frozen=True)
class DetectionIgnored(Event):
    name: ClassVar[str] = "detection_ignored"
    OPTIONAL: ClassVar[tuple[str, ...]] = ("height_m",)
    motor: int
    source: str
    reason: str
    height_m: float | None = None


@dataclass(frozen=True)
class Engaging(Event):
    name: ClassVar[str] = "engaging"
    off_motors: list
    flying_motors: list
    controller: str

    def gcs_text(self):
        off, fly = self.off_motors, self.flying_motors
        return SEVERITY_CRITICAL, f"Failsafe engaged: motors {off[0]}+{off[1]} off, birotor on {fly[0]}+{fly[1]}"


@dataclass(frozen=True)
class ControlConfirmed(Event):
    """The vehicle confirmed that the companion flies it (PX4: OFFBOARD; ArduPilot: the script engaged)."""

    name: ClassVar[str] = "control_confirmed"
    mode_requests: int
    by: str
    engage_time_ms: float | None


@dataclass(frozen=True)
class ControlRefused(Event):
    name: ClassVar[str] = "control_refused"
    result: int
    requests: int
    action: str


@dataclass(frozen=True)
class ControlRetry(Event):
    name: ClassVar[str] = "control_retry"
    requests: int


@dataclass(frozen=True)
class HeartbeatBeforeMode(Event):
    """A HEARTBEAT still showing the old mode right after the ACK confirmed the companion's: asked again."""

    name: ClassVar[str] = "heartbeat_before_mode"
    main_mode: int
    after_ack_s: float
    action: str


@dataclass(frozen=True)
class BrakesFirst(Event):
    name: ClassVar[str] = "brakes_first"
    brake_s: float
    within_bound: bool
    speed_m_s: float


@dataclass(frozen=True)
class Planned(Event):
    name: ClassVar[str] = "planned"
    site_ned_m: list
    duration_s: float
    descent_start_s: float
    segments: int
    start_pos_ned_m: list
    start_vel_ned_m_s: list

    def gcs_text(self):
        return SEVERITY_WARNING, f"Failsafe landing at {_ne(self.site_ned_m)}, ETA {self.duration_s:.0f} s"


@dataclass(frozen=True)
class Replanned(Event):
    """The vehicle fell ``error_m`` behind its plan: planned again from its state (planning.replan_error_m)."""

    name: ClassVar[str] = "replanned"
    error_m: float
    plans: int  # made since the engagement, this one included
    site_ned_m: list
    duration_s: float
    start_pos_ned_m: list
    start_vel_ned_m_s: list

    def gcs_text(self):
        return SEVERITY_WARNING, f"Failsafe {self.error_m:.1f} m behind, new landing at {_ne(self.site_ned_m)}"


@dataclass(frozen=True)
class PlanFallback(Event):
    name: ClassVar[str] = "plan_fallback"
    error: str

    def gcs_text(self):
        return SEVERITY_WARNING, "Failsafe landing straight down (no plan in bounds)"


@dataclass(frozen=True)
class Touchdown(Event):
    name: ClassVar[str] = "touchdown"
    time_s: float
    pos_ned_m: list
    vertical_speed_m_s: float
    by: str
    spin_rad_s: float
    spin_peak_rad_s: float

    def gcs_text(self):
        return SEVERITY_NOTICE, f"Failsafe touchdown at {_ne(self.pos_ned_m)}, {abs(self.vertical_speed_m_s):.1f} m/s"


@dataclass(frozen=True)
class Done(Event):
    name: ClassVar[str] = "done"
    OPTIONAL: ClassVar[tuple[str, ...]] = ("time_s", "disarmed")
    time_s: float | None = None
    disarmed: bool | None = None

    def gcs_text(self):
        return SEVERITY_NOTICE, "Failsafe done: landed, motors stopped"


@dataclass(frozen=True)
class Aborted(Event):
    name: ClassVar[str] = "aborted"
    reason: str

    def gcs_text(self):
        return SEVERITY_CRITICAL, f"Failsafe aborted: {self.reason}"


@dataclass(frozen=True)
class Monitoring(Event):
    name: ClassVar[str] = "monitoring"
    reason: str


@dataclass(frozen=True)
class SecondFailureSameAxis(Event):
    name: ClassVar[str] = "second_failure_same_axis"
    motor: int
    note: str
    time_s: float  # the report's time (vehicle clock)


@dataclass(frozen=True)
class SecondFailureOutOfScope(Event):
    name: ClassVar[str] = "second_failure_out_of_scope"
    motor: int
    source: str
    note: str
    time_s: float  # the report's time (vehicle clock)

    def gcs_text(self):
        return SEVERITY_EMERGENCY, f"Failsafe: motor {self.motor} failed too: cannot be flown"


@dataclass(frozen=True)
class Unflyable(Event):
    """The loss of control after a second failure on the flying pair: the daemon stops fighting it (the
    :class:`Aborted` that follows tells the GCS)."""

    name: ClassVar[str] = "unflyable"
    motors: list  # every failed motor, the first one first
    tilt_deg: float
    after_s: float  # from the second failure's first report (vehicle clock)
    confirmed_by: str  # the two sources that agreed (the model, and a report of the same motor or the tilt)


@dataclass(frozen=True)
class TelemetryStale(Event):
    name: ClassVar[str] = "telemetry_stale"
    OPTIONAL: ClassVar[tuple[str, ...]] = ("for_at_most_s", "thrust_fraction_of_weight")
    age_s: float
    action: str
    for_at_most_s: float | None = None
    thrust_fraction_of_weight: float | None = None

    def gcs_text(self):
        return SEVERITY_CRITICAL, "Failsafe: telemetry lost, holding descent thrust"


@dataclass(frozen=True)
class TelemetryResumed(Event):
    name: ClassVar[str] = "telemetry_resumed"
    OPTIONAL: ClassVar[tuple[str, ...]] = ("flown_on",)
    time_s: float
    controller_reset: bool
    flown_on: str | None = None

    def gcs_text(self):
        return SEVERITY_WARNING, "Failsafe: telemetry back"


@dataclass(frozen=True)
class Shutdown(Event):
    name: ClassVar[str] = "shutdown"
    reason: str
    phase: str


# ---- the daemon's policy ----------------------------------------------------------------------


@dataclass(frozen=True)
class VehicleFound(Event):
    """The first frame from the vehicle: the daemon's first STATUSTEXT names the build that guards it."""

    name: ClassVar[str] = "vehicle_found"
    address: str
    version: str
    controller: str

    def gcs_text(self):
        return SEVERITY_INFO, f"Failsafe {self.version} monitoring ({self.controller})"


@dataclass(frozen=True)
class NoVehicle(Event):
    name: ClassVar[str] = "no_vehicle"
    silent_s: float
    connect: str
    note: str = "nothing from the vehicle: it cannot be protected"

    def gcs_text(self):
        return SEVERITY_WARNING, f"Failsafe: no vehicle heard for {self.silent_s:.0f} s"


@dataclass(frozen=True)
class MotorDegraded(Event):
    """A motor that flies short of its command (a chipped propeller, a weak motor): the autopilot still holds
    attitude on four, so the daemon warns and does not engage (detection.model.degraded_fraction)."""

    name: ClassVar[str] = "motor_degraded"
    motor: int
    lost_thrust_fraction: float  # of its commanded thrust, from the model detector's residual baseline
    explained: float
    time_s: float

    def gcs_text(self):
        return SEVERITY_WARNING, f"Failsafe: motor {self.motor} weak, {100 * self.lost_thrust_fraction:.0f} % thrust short"


@dataclass(frozen=True)
class OffboardByAnother(Event):
    """px4-dds: the vehicle is in OFFBOARD and we are not flying it: another controller is.  Our OffboardControlMode
    (direct_actuator) heartbeat pauses while it lasts (PX4 would take it from the other's setpoints and fly on no
    allocator) and comes back at our engagement."""

    name: ClassVar[str] = "offboard_by_another"
    started: bool  # False: the vehicle left OFFBOARD (or we engaged): the heartbeat streams again

    def gcs_text(self):
        if self.started:
            return SEVERITY_WARNING, "Failsafe: OFFBOARD by another, DDS stream paused"
        return None


@dataclass(frozen=True)
class DetectorPeak(Event):
    """A flight's margin to a false alarm: the model detector's highest CUSUM while it judged, against its
    threshold (detection.model.cusum_threshold_s); logged when the vehicle disarms and when the daemon stops."""

    name: ClassVar[str] = "detector_peak"
    peak_cusum_s: float
    threshold_s: float
    fraction_of_threshold: float
    motor: int  # the motor whose CUSUM peaked (0: none rose above zero)
    peak_time_s: float  # vehicle clock
    judged_s: float  # seconds of IMU samples judged (in the air, above detection.model.min_height_m)
    peak_lost_fraction: float  # the highest one-sample lost thrust (of a motor's own); the CUSUM grows above the drift
    drift: float  # detection.model.cusum_drift
    why: str  # "disarmed" or "stopped"


@dataclass(frozen=True)
class Learned(Event):
    """What the daemon has learned of the vehicle while monitoring (failsafe/core/learning.py): logged once it
    has judged long enough and whenever it moves beyond its uncertainty; ``redesign`` when the birotor loop is
    designed for it.  ``tell_gcs``: the first estimate of a flight that is more than learning.warn_fraction from
    the airframe file."""

    name: ClassVar[str] = "learned"
    OPTIONAL: ClassVar[tuple[str, ...]] = ("link_rtt_median_ms", "link_rtt_p95_ms")
    hover_thrust_scale: float  # the measured hover thrust over the file's prediction (1.12: 12 % heavier)
    hover_thrust_scale_sd: float
    judged_s: float
    samples: int
    redesign: bool
    tell_gcs: bool
    link_rtt_median_ms: float | None = None  # the link's round trip, as the TIMESYNC probes measured it
    link_rtt_p95_ms: float | None = None

    def gcs_text(self):
        if not self.tell_gcs:
            return None
        pct = (self.hover_thrust_scale - 1.0) * 100.0
        return SEVERITY_WARNING, f"Failsafe: hover thrust {pct:+.0f}% off the airframe file, loop adapted"


@dataclass(frozen=True)
class OtherDdsPublisher(Event):
    """Another writer on a DDS topic the daemon commands PX4 on: PX4 takes every publisher's samples, so the
    vehicle may get motor commands or offboard heartbeats that are not ours."""

    name: ClassVar[str] = "dds_other_publisher"
    topic: str
    publishers: int

    def gcs_text(self):
        return SEVERITY_CRITICAL, f"Failsafe: another DDS publisher on {self.topic.rsplit('/', 1)[-1]}"


@dataclass(frozen=True)
class NoEscTelemetry(Event):
    """No ESC_STATUS or ESC_INFO: only the IMU model detector (when it is on) can tell a lost motor."""

    name: ClassVar[str] = "no_esc_telemetry"
    silent_s: float
    model_detector: bool
    note: str = ""

    def __post_init__(self):
        if not self.note:
            said = "the IMU model detector alone judges" if self.model_detector else "motor failures cannot be detected"
            object.__setattr__(self, "note", f"no ESC_STATUS or ESC_INFO: {said}")

    def gcs_text(self):
        if self.model_detector:
            return SEVERITY_WARNING, f"Failsafe: no ESC telemetry for {self.silent_s:.0f} s, IMU detection only"
        return SEVERITY_WARNING, f"Failsafe blind: no ESC telemetry for {self.silent_s:.0f} s"


@dataclass(frozen=True)
class OverridesUnsupported(Event):
    name: ClassVar[str] = "overrides_unsupported"
    autopilot: str
    flight_sw_version: str

    def gcs_text(self):
        return SEVERITY_ERROR, f"Failsafe inoperative: {self.autopilot} takes no actuator overrides"


@dataclass(frozen=True)
class VehicleConfigChecked(Event):
    """A vehicle setting the adapter asked for is fine for the landing."""

    name: ClassVar[str] = "vehicle_config_checked"
    param: str
    value_ms: float
    phase_rad: float


@dataclass(frozen=True)
class ReflexConfigured(Event):
    """The ArduPilot script holds every reflex parameter the daemon set (BRF_RFX_*, as the vehicle echoed them)."""

    name: ClassVar[str] = "reflex_configured"
    params: dict


@dataclass(frozen=True)
class VehicleConfigWarning(Event):
    """A vehicle setting that would defeat the landing."""

    name: ClassVar[str] = "vehicle_config_warning"
    param: str
    value_ms: float
    phase_rad: float
    allowed_ms: float
    text: str

    def gcs_text(self):
        return SEVERITY_WARNING, f"Failsafe: {self.text}"
