"""The failsafe's state machine (pure: no sockets, no clock of its own).

    MONITORING -> ENGAGING -> LANDING -> TOUCHDOWN -> DONE
                      \\-> ABORTED (vehicle refused the companion, left it, or disarmed)

(``TRANSITIONS`` holds every edge; each phase change is checked against it.)

* MONITORING: detections are acted on only while the vehicle is armed and flying.
* ENGAGING: at once, an override with the failed motor and its opposite at 0; the
  stream goes on every sample.  The request to let the companion fly (PX4: OFFBOARD) goes
  with the first override and is repeated every ``engage.mode_retry_s`` until the vehicle's
  HEARTBEAT or a COMMAND_ACK (accepted) confirms it.  Every request follows an override in the action list,
  and the I/O layer sends the two in one datagram, so that no link can let the request
  overtake the stream it depends on.  The first
  override holds the current position; the landing plan is made from the next sample
  (it costs about a millisecond, so it is kept off the reaction path).
* LANDING: every sample gives a controller step along the plan, streamed as an
  override stamped with the sample time it answers.
* TOUCHDOWN: at ground contact the thrust ramps down, then the vehicle is disarmed.
* DONE: control released; a new flight (armed again) returns to MONITORING.

Edges: a second failure on the running pair is outside the method: the GCS hears at
once that it cannot be flown, and the descent goes on until a second source confirms it; then
control goes back to the autopilot (one report alone never ends a landing).  The pair monitor (the
model detector held against our own commands, ``detection.model.second_failure_*``) is one source
and must be one of the two: with an ESC, rpm or autopilot report of the same motor, or with the
thrust axis tilted beyond ``engage.unflyable_tilt_deg`` (a hard capture passes that tilt on a
vehicle it lands, so a report and the tilt alone confirm nothing).  A failure of the opposite motor changes nothing.  Stale telemetry gives a safe descent thrust
computed from the airframe, never a frozen last command.

Every entry point takes the wall time ``now_s`` (monotonic, for timeouts only) and
returns a list of actions for the I/O layer.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass
from enum import Enum

from failsafe.control.controllers import make_controller
from failsafe.control.planner import PlanError, Setpoint
from failsafe.core import events as ev
from failsafe.core.detection import Detection
from failsafe.core.landing import LandingPlan, plan_landing, replan
from failsafe.core.learning import adapted_airframe
from failsafe.core.linkdelay import ArrivalLag
from failsafe.core.model_detector import ModelDetector
from failsafe.core.prediction import StatePredictor
from failsafe.core.settings import FailsafeSettings
from failsafe.core.telemetry import Sample
from failsafe.model.airframe import Airframe
from failsafe.model.rotation import tilt_deg

# The machine knows no autopilot.  The adapter (failsafe/adapters/) tells it whether the companion
# flies the vehicle now (Status.companion: PX4 in OFFBOARD, the ArduPilot Lua script engaged) and
# turns RequestControl into its autopilot's frames (PX4: DO_SET_MODE OFFBOARD; ArduPilot: none).
MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
MAV_CMD_DO_SET_MODE = 176
MAV_RESULT_ACCEPTED = 0
# when the pair monitor does not know the rotors' speeds (engaged with no outputs of the vehicle's in the prediction's
# history, or after a telemetry gap flown on the safe descent) its rotor model starts at our next command: it judges
# after this many motor time constants, when the rotors are there
PAIR_SETTLE_TIME_CONSTANTS = 5.0


class Phase(Enum):
    MONITORING = "MONITORING"
    ENGAGING = "ENGAGING"
    LANDING = "LANDING"
    TOUCHDOWN = "TOUCHDOWN"
    DONE = "DONE"
    ABORTED = "ABORTED"


ACTIVE_PHASES = (Phase.ENGAGING, Phase.LANDING, Phase.TOUCHDOWN)  # the daemon flies the vehicle


@dataclass(frozen=True)
class Override:
    time_usec: int  # the sample this answers
    controls: tuple[float, float, float, float]  # motor i+1 as a fraction of w_max


@dataclass(frozen=True)
class RequestControl:
    """Ask the vehicle to let the companion fly; the adapter encodes it (PX4: OFFBOARD)."""


@dataclass(frozen=True)
class Disarm:
    pass


@dataclass(frozen=True)
class Release:
    """Stop streaming overrides: control goes back to the autopilot."""

    reason: str


EFFECT_WINDOW = 50  # echoes of our commands whose median corrects the effect times (0.5 s at 100 Hz); ours
EFFECT_MAX_ERROR_S = 0.05  # s, a larger error is a mismatched echo (the same command sent twice), not the link


@dataclass(frozen=True)
class Internals:
    """Controller internals of one step, for the flight log."""

    time_s: float
    plan_time_s: float
    ref_pos_ned_m: tuple
    pos_ned_m: tuple
    vel_ned_m_s: tuple
    attitude_error_rad: float
    uncontrolled_angle_rad: float
    yaw_rate_rad_s: float
    motor_cmd_rad_s: tuple
    thrust_cmd_n: float
    saturated: bool
    phase: Phase


@dataclass
class VehicleStatus:
    armed: bool = False
    companion: bool = False  # the companion flies the vehicle (the adapter's reading of its mode)
    mode: int = 0  # the autopilot's own mode number, for the log
    landed_state: int = 0


# Every phase change goes through FailsafeMachine._go, which holds it to this table.
TRANSITIONS: dict[Phase, frozenset[Phase]] = {
    Phase.MONITORING: frozenset({Phase.ENGAGING}),
    Phase.ENGAGING: frozenset({Phase.LANDING, Phase.TOUCHDOWN, Phase.ABORTED}),
    Phase.LANDING: frozenset({Phase.TOUCHDOWN, Phase.ABORTED}),
    Phase.TOUCHDOWN: frozenset({Phase.DONE, Phase.ABORTED}),
    Phase.DONE: frozenset({Phase.MONITORING}),
    Phase.ABORTED: frozenset({Phase.MONITORING}),
}


class FailsafeMachine:
    def __init__(self, settings: FailsafeSettings, airframe: Airframe, gains):
        self.s = settings
        self.file_airframe = airframe  # the airframe file's
        self.airframe = airframe  # what the loop is designed on: the file's, adapted to what was learned
        self.hover_thrust_scale = 1.0  # the learned hover thrust over the file's (failsafe/core/learning.py)
        self.gains = gains
        self.dt_s = 1.0 / settings.control.rate_hz
        # one controller per possible failure, designed now: the LQR design takes
        # milliseconds, which must not delay the first override
        self.loop_delay_s = settings.control.loop_delay_s
        # control.predict_state: each sample's state is predicted to when its command acts
        # (failsafe/core/prediction.py) and the controllers are designed for no delay
        self.predictor = StatePredictor(airframe) if settings.control.predict_state else None
        self.arrival = ArrivalLag(settings.control.arrival_window)
        self.lateness_s = 0.0  # the last sample's (real time only)
        # error of our effect times, measured from the vehicle's echo of our commands (real time)
        self._effect_errors: deque[float] = deque(maxlen=EFFECT_WINDOW)
        self.effect_offset_s = 0.0
        self.controllers = self.design_controllers(self.loop_delay_s)
        self.status = VehicleStatus()
        self.phase = Phase.MONITORING  # then only through _go
        self.last_sample: Sample | None = None
        self._reset_flight()

    def design_controllers(self, loop_delay_s: float, hover_thrust_scale: float | None = None) -> dict:
        """One controller per possible failure, designed for ``loop_delay_s`` and on the file's airframe adapted
        to ``hover_thrust_scale`` (default: the one in use) (pure; milliseconds each)."""
        scale = self.hover_thrust_scale if hover_thrust_scale is None else hover_thrust_scale
        af = adapted_airframe(self.file_airframe, scale)
        c = self.s.control
        design_delay_s = 0.0 if self.predictor is not None else loop_delay_s  # the prediction covers the delay
        gains = self.gains
        if self.predictor is not None and hasattr(gains, "r_torque"):
            gains = dataclasses.replace(gains, r_torque=gains.r_torque * c.predict_r_torque_scale)
        return {m.number: make_controller(c.controller, af, m.number, gains, self.dt_s, design_delay_s)
                for m in af.motors}  # fmt: skip

    def use_controllers(self, controllers: dict, loop_delay_s: float, hover_thrust_scale: float | None = None) -> bool:
        """Swap in controllers designed for a measured loop delay and a learned hover thrust (with the airframe
        they were designed on, for the plan, the pair monitor and the state prediction); only while monitoring
        (never mid-landing)."""
        if self.phase is not Phase.MONITORING:
            return False
        self.controllers, self.loop_delay_s = controllers, loop_delay_s
        if hover_thrust_scale is not None and hover_thrust_scale != self.hover_thrust_scale:
            self.hover_thrust_scale = hover_thrust_scale
            self.airframe = adapted_airframe(self.file_airframe, hover_thrust_scale)
            if self.predictor is not None:
                self.predictor.mass_kg = self.airframe.mass_kg
        return True

    def _reset_flight(self) -> None:
        self.detection: Detection | None = None
        self.second_failure: Detection | None = None  # the first one reported on the flying pair
        self.second_reports: dict[int, Detection] = {}  # motor -> the first ESC/rpm/autopilot report of it (flying pair)
        self.pair_monitor: ModelDetector | None = None  # from the engagement: the model against our own commands
        self.pair_model: dict[int, Detection] = {}  # motor -> the pair monitor's report of it
        # vehicle clock: its evidence counts from here; None: from PAIR_SETTLE_TIME_CONSTANTS after our next command
        self.pair_judge_from_s: float | None = -math.inf
        self.controller = None
        self.birotor = None
        self.landing: LandingPlan | None = None
        self.engage_time_s: float | None = None  # vehicle clock
        self.plan_origin_s: float | None = None  # vehicle clock of the current plan's t = 0
        self.plans = 0  # made since the engagement
        self.replan_tried_s = -math.inf  # vehicle clock of the last new plan refused (it could not brake in time)
        self.engage_pos_ned_m = None
        self.engaged_at: float | None = None  # wall
        self.mode_requested_at: float | None = None  # wall
        self.mode_requests = 0
        self.confirmed_at: float | None = None  # wall, when the companion's mode was confirmed
        self.mode_in_heartbeat = False  # a HEARTBEAT has shown the companion's mode since the engagement
        self.touchdown_time_s: float | None = None
        self.ramp_from: tuple | None = None
        self.landed_since_s: float | None = None
        self.contact_since_s: float | None = None
        self.spin_peak_rad_s = 0.0  # highest |body z rate| since the descent began (touchdown.spin_stop_fraction)
        self.stale = False
        self.blind = False  # a telemetry gap flown on the state prediction (control.predict_state)
        self.own_commands = False  # our commands are in the state predictor's history
        self._echoed: set[float] = set()  # effect times of our commands the vehicle has echoed
        self._raw_effect: dict[float, float] = {}  # our commands' effect times before the echo's correction
        self.last_controls: tuple | None = None
        self.internals: Internals | None = None

    # ---- helpers ---------------------------------------------------------------------
    def _fractions(self, speeds) -> tuple[float, float, float, float]:
        wmax = self.airframe.motor_speed_max_rad_s
        return tuple(min(1.0, max(0.0, w / wmax)) for w in speeds)  # type: ignore[return-value]

    def safe_descent_controls(self) -> tuple[float, float, float, float]:
        """Both running motors equal, thrust a fraction of the weight: a slow level-ish descent."""
        af = self.airframe
        w = math.sqrt(self.s.control.safe_descent_thrust_fraction * af.mass_kg * af.gravity_m_s2 / (2.0 * af.thrust_coeff_n_s2))
        speeds = [0.0] * 4
        speeds[self.birotor.plus_motor - 1] = w
        speeds[self.birotor.minus_motor - 1] = w
        return self._fractions(speeds)

    def height_below_model_min_m(self) -> float | None:
        """The height above the ground (planning.ground_down_m) while it is below detection.model.min_height_m,
        else None: the model detector's evidence is not judged down there (the gear's ground reaction)."""
        low = self.s.detection.model.min_height_m
        if low <= 0.0 or self.last_sample is None:
            return None
        height = self.s.planning.ground_down_m - self.last_sample.state.pos_ned_m[2]
        return height if height < low else None

    def _start_pair_monitor(self, sample: Sample | None) -> ModelDetector | None:
        """The model detector for the birotor: the quad's model held against the commands we stream (stamped
        with when they act), its CUSUM tolerating ``second_failure_drift`` (the flying pair carries twice a quad
        motor's hover thrust); its rotors start where the vehicle's own outputs left them."""
        s = self.s.detection.model
        if s.second_failure_threshold_s <= 0.0:
            return None
        pm = ModelDetector(dataclasses.replace(s, command_delay_s=0.0, cusum_drift=s.second_failure_drift,
                                               cusum_threshold_s=s.second_failure_threshold_s, degraded_fraction=0.0),
                           self.airframe)  # fmt: skip
        w = self.predictor.rotor_speeds_at(sample.time_s) if sample is not None and self.predictor is not None else None
        if w is not None:
            pm.on_outputs(sample.time_s, [v / self.airframe.motor_speed_max_rad_s for v in w])
            self.pair_judge_from_s = -math.inf
        else:
            self.pair_judge_from_s = None  # the rotors' speeds are not known: judged once ours have acted
        return pm

    def on_imu(self, time_s: float, gyro_frd_rad_s, specific_force_frd_m_s2) -> list:
        """HIGHRES_IMU while the daemon flies the birotor: the pair monitor judges the flying pair (not near the
        ground, whose reaction is not in its model, nor on the touchdown's ramp).  Its report is a second
        failure's report like any other, and the one a confirmation needs (``_judge_unflyable``)."""
        pm = self.pair_monitor
        if pm is None or self.phase not in (Phase.ENGAGING, Phase.LANDING):
            return []
        if self.height_below_model_min_m() is not None:
            pm.clear_evidence()
            return []
        dets = pm.on_imu(time_s, gyro_frd_rad_s, specific_force_frd_m_s2)
        if self.pair_judge_from_s is None or time_s < self.pair_judge_from_s:
            for det in dets:  # its rotor model is still catching up with the real rotors: no evidence yet
                pm.forget(det.motor)
            pm.clear_evidence()
            return []
        acts: list = []
        for det in dets:
            if det.motor in self.birotor.off_motors or det.motor in self.pair_model:
                continue  # the pair we turned off, or a motor it reported already
            self.pair_model[det.motor] = det
            acts += self.on_detection(det, math.nan)
            if self.phase not in ACTIVE_PHASES:
                break
        return acts

    def _judge_unflyable(self, time_s: float) -> list:
        """Control goes back to the autopilot once two sources agree that a motor of the flying pair is lost:
        the pair monitor and an ESC/rpm/autopilot report of the same motor, or the pair monitor and a thrust
        axis tilted beyond engage.unflyable_tilt_deg."""
        if not self.pair_model or self.phase not in ACTIVE_PHASES or self.second_failure is None:
            return []
        tilt = tilt_deg(self.last_sample.state.quat_wxyz) if self.last_sample is not None else 0.0
        agree = [m for m in self.pair_model if m in self.second_reports]
        if agree:
            second, by = agree[0], f"model and {self.second_reports[agree[0]].source}"
        elif tilt > self.s.engage.unflyable_tilt_deg:
            second, by = next(iter(self.pair_model)), f"model and tilt > {self.s.engage.unflyable_tilt_deg:g} deg"
        else:
            return []
        first = self.detection.motor
        after_s = time_s - self.second_failure.time_s
        why = (f"motors {first} and {second} lost ({by}), tilt {tilt:.0f} deg {after_s:.2f} s after the second's "
               "first report: cannot be flown, control back to the autopilot")  # fmt: skip
        return [ev.Unflyable([first, second], round(tilt, 1), round(after_s, 3), by)] + self._abort(why)

    def _flying(self) -> bool:
        if self.status.landed_state == MAV_LANDED_STATE_IN_AIR:
            return True
        return self.status.armed and self.status.landed_state != MAV_LANDED_STATE_ON_GROUND

    # ---- inputs --------------------------------------------------------------------------
    def _go(self, phase: Phase) -> None:
        if phase not in TRANSITIONS[self.phase]:
            raise RuntimeError(f"phase {self.phase.value} -> {phase.value} is not a transition of the machine")
        self.phase = phase

    def on_status(self, armed: bool, companion: bool, mode: int, landed_state: int | None, now_s: float) -> list:
        """HEARTBEAT as the adapter reads it: armed, whether the companion flies the vehicle, the autopilot's mode."""
        was_armed = self.status.armed
        self.status.armed = armed
        self.status.companion = companion
        self.status.mode = mode
        if landed_state is not None:
            self.status.landed_state = landed_state
        acts: list = []
        if self.phase in ACTIVE_PHASES and companion:
            self.mode_in_heartbeat = True
        if self.phase is Phase.ENGAGING and companion:
            acts += self._confirmed("heartbeat", now_s)
        elif self.phase in (Phase.LANDING, Phase.TOUCHDOWN) and not companion and armed:
            grace = self.s.engage.ack_heartbeat_grace_s
            if not self.mode_in_heartbeat and self.confirmed_at is not None and now_s - self.confirmed_at <= grace:
                # PX4 acked the switch, then sent a HEARTBEAT built from its state before it (measured on
                # v1.16.1: main mode 4 right after the ACK); handing back here crashed a birotor landing
                self.status.companion = True
                self.mode_requests += 1
                acts += [ev.HeartbeatBeforeMode(mode, round(now_s - self.confirmed_at, 3), "asked again"), RequestControl()]
            else:
                acts += self._abort(
                    f"vehicle left the companion's mode (mode {mode}) during {self.phase.value}: handing control back"
                )
        elif self.phase in (Phase.ENGAGING, Phase.LANDING) and not armed:
            acts += self._abort(f"vehicle disarmed during {self.phase.value}")
        elif self.phase is Phase.TOUCHDOWN and not armed:
            self._go(Phase.DONE)
            acts += [ev.Done(disarmed=True), Release("landed and disarmed")]
        elif self.phase in (Phase.DONE, Phase.ABORTED) and armed and not was_armed:
            self._go(Phase.MONITORING)
            self._reset_flight()
            acts.append(ev.Monitoring("vehicle armed again: new flight"))
        return acts

    def on_outputs(self, time_s: float, fractions) -> None:
        """The vehicle's own motor outputs (ACTUATOR_OUTPUT_STATUS, stamped ``time_s``): what the rotors
        have before our commands act, for the state prediction; ignored once ours are in flight."""
        if self.predictor is None or len(fractions) < 4:
            return
        if not all(math.isfinite(f) for f in fractions[:4]) or not math.isfinite(time_s):
            return
        wmax = self.airframe.motor_speed_max_rad_s
        effect = time_s + self.s.detection.model.command_delay_s
        if self.own_commands:
            self._calibrate_effect(effect, fractions)
            return
        if self.predictor.times_s and effect <= self.predictor.times_s[-1] - 1.0:
            self.predictor.reset()  # a clock jump back (a reboot): start the history again
        self.predictor.record(effect, [min(max(f, 0.0), 1.0) * wmax for f in fractions[:4]])

    def _calibrate_effect(self, applied_from_s: float, fractions) -> None:
        """The vehicle's echo of one of our commands: it acted from ``applied_from_s``; the first echo
        of each, less the time we assumed, is a sample of the error of our effect times; their median
        over the last ``EFFECT_WINDOW`` corrects the next ones (the link's real delay, and its tick)."""
        p = self.predictor
        wmax = self.airframe.motor_speed_max_rad_s
        for t_b, cmd in zip(reversed(p.times_s), reversed(p.speeds)):
            if t_b < applied_from_s - 0.2:
                return
            if t_b in self._echoed:
                continue
            if all(abs(c / wmax - f) < 2e-6 or k in p.failed for k, (c, f) in enumerate(zip(cmd, fractions[:4]))):
                self._echoed.add(t_b)
                raw = self._raw_effect.get(t_b)
                if raw is None:
                    return
                err = applied_from_s - raw
                if abs(err) <= EFFECT_MAX_ERROR_S:
                    self._effect_errors.append(err)
                    ordered = sorted(self._effect_errors)
                    self.effect_offset_s = ordered[len(ordered) // 2]
                return

    def on_landed_state(self, landed_state: int) -> None:
        """EXTENDED_SYS_STATE: the landed state alone (touchdown and 'flying' read it)."""
        self.status.landed_state = landed_state

    def on_detection(self, det: Detection, now_s: float) -> list:
        if self.phase is Phase.MONITORING:
            if not self._flying():
                return [ev.DetectionIgnored(det.motor, det.source, "vehicle not flying")]
            height = self.height_below_model_min_m()
            if det.source == "model" and height is not None:
                why = (f"{height:.2f} m above the ground, below detection.model.min_height_m "
                       f"{self.s.detection.model.min_height_m} m (the ground's reaction is not in the model)")  # fmt: skip
                return [ev.DetectionIgnored(det.motor, det.source, why, height_m=round(height, 3))]
            return self._engage(det, now_s)
        if self.phase in ACTIVE_PHASES:
            if det.motor in self.birotor.off_motors:
                return [ev.SecondFailureSameAxis(det.motor, "already off; no change", det.time_s)]
            if self.second_failure is None:
                self.second_failure = det
            if det.source != "model":
                if det.motor in self.second_reports:
                    return []
                self.second_reports[det.motor] = det
            note = ("a motor of the flying pair failed: outside the birotor method; the descent goes on until a second "
                    "source confirms it (the model, with this report or a thrust axis tilted beyond engage.unflyable_tilt_deg "
                    f"{self.s.engage.unflyable_tilt_deg:g} deg), then control goes back to the autopilot")  # fmt: skip
            acts = [ev.SecondFailureOutOfScope(det.motor, det.source, note, det.time_s)]
            return acts + self._judge_unflyable(det.time_s)
        return []

    def _engage(self, det: Detection, now_s: float) -> list:
        self.detection = det
        self.birotor = self.airframe.birotor(det.motor)
        self.controller = self.controllers[det.motor]
        self.controller.reset()
        if self.predictor is not None:
            # the vehicle's own outputs so far stay in its history (what the rotors had before ours act)
            self.predictor.set_failed([det.motor])
        self.pair_monitor = self._start_pair_monitor(self.last_sample)
        self.own_commands = False
        self._go(Phase.ENGAGING)
        acts: list = [ev.Detected(det.motor, det.kind, det.source, det.time_s, dict(det.evidence))]
        sample = self.last_sample
        if sample is not None:
            self.engage_time_s = sample.time_s
            self.engage_pos_ned_m = sample.state.pos_ned_m
            controls = self._step(sample)
            time_usec = sample.time_usec
        else:
            controls = self.safe_descent_controls()
            time_usec = 0
        self.last_controls = controls
        acts.append(Override(time_usec, controls))
        self.engaged_at = now_s
        self.mode_requested_at = None
        self.mode_requests = 0
        acts += self.tick(now_s)  # the first request, behind the first override (one datagram)
        b = self.birotor
        acts.append(ev.Engaging(list(b.off_motors), [b.plus_motor, b.minus_motor], self.s.control.controller))
        return acts

    def on_sample(self, sample: Sample, now_s: float, real: bool = True) -> list:
        """A sample; ``real`` False for one the I/O layer predicted (its lateness is not measured)."""
        if not self.s.link.lockstep:
            self.lateness_s = self.arrival.lateness_s(now_s, sample.time_s, learn=real)
        self.last_sample = sample
        if self.blind and real:
            self.blind = False
            acts_blind = [ev.TelemetryResumed(sample.time_s, False, flown_on="state prediction")]
        else:
            acts_blind = []
        acts: list = []
        if self.stale:
            self.stale = False
            # the controller's integrators and filters saw no sample for the whole gap: one step
            # over it would integrate the gap's error at once (and a saturated loop then never
            # unwinds it), so it starts again from the live state
            if self.controller is not None:
                self.controller.reset()
            if self.predictor is not None:
                self.predictor.reset()  # the safe descent's commands are not in its history
            if self.pair_monitor is not None:
                # nor in the pair monitor's: its rotors start at our next command and are judged once they are there
                self.pair_monitor.reset()
                self.pair_judge_from_s = None
            acts.append(ev.TelemetryResumed(sample.time_s, self.controller is not None))
        acts += acts_blind
        if self.phase in (Phase.ENGAGING, Phase.LANDING) and self.engage_time_s is None:
            # the first sample since the engagement (a restarted daemon can engage, and have its request acked,
            # before its first sample: it then plans from the next one all the same)
            self.engage_time_s = sample.time_s
            self.engage_pos_ned_m = sample.state.pos_ned_m
        unflyable = self._judge_unflyable(sample.time_s)
        if unflyable:
            return acts + unflyable
        if self.phase is Phase.ENGAGING:
            handshake = self.tick(now_s)  # a retry goes behind this sample's override
            if self.phase is not Phase.ENGAGING:
                return acts + handshake
        else:
            handshake = []
        if self.phase in (Phase.ENGAGING, Phase.LANDING):
            sp = None
            if self.landing is None and self.engage_time_s is not None and sample.time_s > self.engage_time_s:
                acts += self._make_plan(sample)
            elif self.landing is not None:
                replanned, sp = self._maybe_replan(sample)
                acts += replanned
            controls = self._step(sample, sp)
            acts += self._check_touchdown(sample)
            if self.phase is not Phase.TOUCHDOWN:
                self.last_controls = controls
                acts.append(Override(sample.time_usec, controls))
                return acts + handshake
        if self.phase is Phase.TOUCHDOWN:
            controls = self._ramp(sample)
            if controls is None:
                self._go(Phase.DONE)
                acts += [Override(sample.time_usec, (0.0, 0.0, 0.0, 0.0)), Disarm(), ev.Done(time_s=sample.time_s),
                         Release("landed: motors stopped, disarm sent")]  # fmt: skip
            else:
                self.last_controls = controls
                acts.append(Override(sample.time_usec, controls))
        return acts + handshake

    def tick(self, now_s: float) -> list:
        """The engagement handshake's clock (wall ``now_s``); called every sample and every
        stream period: the request to fly the vehicle, first at once (with the first override), then
        every ``mode_retry_s`` until confirmed.  The I/O layer sends each request in one
        datagram behind an override (this sample's, or the last one again)."""
        if self.phase is not Phase.ENGAGING or self.engaged_at is None:
            return []
        e = self.s.engage
        if self.mode_requests > 0 and now_s - self.mode_requested_at < e.mode_retry_s:
            return []
        if self.mode_requests >= e.mode_retries:
            return self._abort(f"vehicle did not let the companion fly after {self.mode_requests} requests "
                               f"over {now_s - self.engaged_at:.2f} s")  # fmt: skip
        self.mode_requests += 1
        self.mode_requested_at = now_s
        acts: list = [RequestControl()]
        if self.mode_requests > 1:
            acts.append(ev.ControlRetry(self.mode_requests))
        return acts

    def on_ack(self, command: int, result: int, now_s: float) -> list:
        """A COMMAND_ACK: an accepted DO_SET_MODE (the only command that asks to fly the vehicle) confirms it."""
        if self.phase is not Phase.ENGAGING or command != MAV_CMD_DO_SET_MODE:
            return []
        if result == MAV_RESULT_ACCEPTED:
            return self._confirmed("command_ack", now_s)
        return [ev.ControlRefused(result, self.mode_requests, "asking again")]

    def _confirmed(self, by: str, now_s: float) -> list:
        self._go(Phase.LANDING)
        self.confirmed_at = now_s
        self.status.companion = True  # an ACK confirms it before the next HEARTBEAT shows it
        ms = None if self.engaged_at is None else round((now_s - self.engaged_at) * 1e3, 1)
        return [ev.ControlConfirmed(self.mode_requests, by, ms)]

    def on_blind(self, age_s: float) -> list:
        """Telemetry stopped for ``age_s`` (wall) but the loop goes on, on the state prediction
        (control.predict_state, up to telemetry.model_predict_max_s): said once per gap."""
        if self.phase not in ACTIVE_PHASES or self.blind:
            return []
        self.blind = True
        return [ev.TelemetryStale(round(age_s, 3), "state prediction", for_at_most_s=self.s.telemetry.model_predict_max_s)]

    def on_stale(self, age_s: float, now_s: float) -> list:
        """Telemetry stopped for ``age_s`` (wall): hold the safe descent thrust."""
        if self.phase not in ACTIVE_PHASES:
            return []
        acts: list = []
        if not self.stale:
            self.stale = True
            fraction = self.s.control.safe_descent_thrust_fraction
            acts.append(ev.TelemetryStale(round(age_s, 3), "safe descent thrust", thrust_fraction_of_weight=fraction))
        controls = self.safe_descent_controls()
        self.last_controls = controls
        last = self.last_sample.time_usec if self.last_sample else 0
        acts.append(Override(last, controls))
        return acts

    def shutdown(self, reason: str) -> list:
        """The daemon is stopping: say what is handed back."""
        if self.phase in ACTIVE_PHASES:
            b = self.birotor
            return self._abort(f"{reason} during {self.phase.value}: handing control back to the autopilot "
                               f"(motors {b.off_motors[0]} and {b.off_motors[1]} off, the vehicle is a spinning birotor)")  # fmt: skip
        return [ev.Shutdown(reason, self.phase.value)]

    # ---- internals ------------------------------------------------------------------------
    def _abort(self, why: str) -> list:
        self._go(Phase.ABORTED)
        return [ev.Aborted(why), Release(why)]

    def _make_plan(self, sample: Sample) -> list:
        st = sample.state
        try:
            self.landing = plan_landing(self.s.planning, st.pos_ned_m, st.vel_ned_m_s, self.airframe.landing_gear_height_m)
        except PlanError as exc:
            # fall back to the bounds-chosen straight descent below the vehicle
            fallback = dataclasses.replace(self.s.planning, path="line", site="below", duration_s=0.0)
            self.landing = plan_landing(fallback, st.pos_ned_m, st.vel_ned_m_s, self.airframe.landing_gear_height_m)
            self.engage_time_s = self.plan_origin_s = sample.time_s
            self.plans = 1
            return [ev.PlanFallback(str(exc))]
        self.engage_time_s = self.plan_origin_s = sample.time_s
        self.plans = 1
        lp = self.landing
        acts = []
        if lp.brake_s > 0.0:
            acts.append(ev.BrakesFirst(round(lp.brake_s, 2), lp.brake_within_bound, round(math.hypot(*st.vel_ned_m_s), 2)))
        r3 = lambda v: [round(c, 3) for c in v]  # noqa: E731
        return acts + [ev.Planned(r3(lp.site_ned_m), round(lp.plan.duration_s, 2), round(lp.descent_start_s, 2), len(lp.plan.segments),
                                  r3(st.pos_ned_m), r3(st.vel_ned_m_s))]  # fmt: skip

    def _maybe_replan(self, sample: Sample) -> tuple[list, Setpoint]:
        """A vehicle that has fallen ``planning.replan_error_m`` behind is planned again from its state
        (failsafe.core.landing.replan), before the touchdown descent: that one starts low and slow.  The events,
        and the setpoint of the plan in force at the sample (the step flies it: computed once)."""
        sp = self._setpoint(sample)
        lp = self.landing
        if sample.time_s - self.plan_origin_s >= lp.descent_start_s:
            return [], sp
        st = sample.state
        new, self.replan_tried_s = replan(self.s.planning, sample.time_s, self.plan_origin_s, self.replan_tried_s,
                                          st.pos_ned_m, st.vel_ned_m_s, sp, self.airframe.landing_gear_height_m)  # fmt: skip
        if new is None:
            return [], sp
        self.landing, self.plan_origin_s = new, sample.time_s
        self.plans += 1
        r3 = lambda v: [round(c, 3) for c in v]  # noqa: E731
        return [ev.Replanned(round(math.dist(st.pos_ned_m, sp.pos_ned_m), 2), self.plans, r3(new.site_ned_m),
                             round(new.plan.duration_s, 2), r3(st.pos_ned_m), r3(st.vel_ned_m_s))], self._setpoint(sample)  # fmt: skip

    def _setpoint(self, sample: Sample) -> Setpoint:
        if self.landing is None:
            p = self.engage_pos_ned_m or sample.state.pos_ned_m
            return Setpoint(0.0, tuple(p), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        return self.landing.plan.update(sample.time_s - self.plan_origin_s)

    def effect_time_s(self, sample: Sample) -> float:
        return self._effect_times(sample)[0]

    def _effect_times(self, sample: Sample) -> tuple[float, float]:
        """When the command answering ``sample`` acts on the vehicle (its clock): the loop delay
        after the sample, plus how late it came (real time; held to [-1, 3] control periods)."""
        longest = max(3.0 * self.dt_s, self.s.telemetry.predict_max_s + self.dt_s)  # a lost sample is predicted this far
        late = 0.0 if self.s.link.lockstep else min(max(self.lateness_s, -self.dt_s), longest)
        raw = sample.time_s + self.loop_delay_s + late  # before the echo's correction
        if not self.s.link.lockstep:
            late += self.effect_offset_s
        grid = self.s.control.output_period_s
        if grid <= 0.0:
            return sample.time_s + self.loop_delay_s + late, raw
        # the autopilot applies a command at its next output tick: on the grid of its sample
        # times (the in-repo SITL stamps its samples on its ticks); the nearest tick, as measured
        return sample.time_s + grid * round((self.loop_delay_s + late) / grid), raw

    def _step(self, sample: Sample, sp: Setpoint | None = None) -> tuple:
        """``sp``: the setpoint at the sample, when the caller has it already."""
        sp = self._setpoint(sample) if sp is None else sp
        if self.predictor is None:
            out = self.controller.update(sample.time_s, sample.state, sp)
            t_eff = self._effect_times(sample)[0]
        else:
            t_eff, raw = self._effect_times(sample)
            self._raw_effect[t_eff] = raw
            if len(self._raw_effect) > 400:  # 4 s at 100 Hz: far longer than any echo takes
                for k in list(self._raw_effect)[:200]:
                    del self._raw_effect[k]
                    self._echoed.discard(k)
            state = self.predictor.predict(sample.state, sample.time_s, t_eff)
            ahead = Sample(t_eff, sample.time_usec, state)
            if getattr(self.controller, "t_row", ()) and self.predictor.times_s:
                # lagging rotors: the realised torque at t_eff from the predictor's rotor model (its own
                # per-step recursion assumes one step per period, which jitter breaks)
                w, b = self.predictor.rotor_speeds_at(t_eff), self.birotor
                kt = self.airframe.thrust_coeff_n_s2
                self.controller.torque_est_n_m = kt * (
                    b.plus_x_m * w[b.plus_motor - 1] ** 2 + b.minus_x_m * w[b.minus_motor - 1] ** 2
                )
            out = self.controller.update(t_eff, state, self._setpoint(ahead))
            self.predictor.record(t_eff, out.motor_speed_cmd_rad_s)
            self.own_commands = True
        if self.pair_monitor is not None:
            wmax = self.airframe.motor_speed_max_rad_s
            self.pair_monitor.on_outputs(t_eff, [min(max(w / wmax, 0.0), 1.0) for w in out.motor_speed_cmd_rad_s])
            if self.pair_judge_from_s is None:
                af = self.airframe
                settle_s = PAIR_SETTLE_TIME_CONSTANTS * max(af.motor_time_constant_up_s, af.motor_time_constant_down_s, self.dt_s)
                self.pair_judge_from_s = t_eff + settle_s
        st = sample.state
        self.internals = Internals(
            sample.time_s,
            sp.t_s,
            sp.pos_ned_m,
            st.pos_ned_m,
            st.vel_ned_m_s,
            out.attitude_error_rad,
            out.uncontrolled_angle_rad,
            st.omega_frd_rad_s[2],
            out.motor_speed_cmd_rad_s,
            out.thrust_cmd_n,
            out.saturated,
            self.phase,
        )
        return self._fractions(out.motor_speed_cmd_rad_s)

    def _check_touchdown(self, sample: Sample) -> list:
        lp = self.landing
        if lp is None or sample.time_s - self.plan_origin_s < lp.descent_start_s:
            return []
        st = sample.state
        on_ground = self.status.landed_state == MAV_LANDED_STATE_ON_GROUND
        td = self.s.touchdown
        at_contact = st.pos_ned_m[2] >= lp.contact_down_m - 0.03
        near = at_contact and abs(st.vel_ned_m_s[2]) < td.landed_speed_m_s
        if near:
            self.landed_since_s = self.landed_since_s if self.landed_since_s is not None else sample.time_s
        else:
            self.landed_since_s = None
        settled = self.landed_since_s is not None and sample.time_s - self.landed_since_s >= td.landed_hold_s
        # the plan aims below contact: staying at contact height is standing on the ground, whatever the speed reads
        self.contact_since_s = (
            (self.contact_since_s if self.contact_since_s is not None else sample.time_s) if at_contact else None
        )
        stalled = (
            td.contact_hold_s > 0.0
            and self.contact_since_s is not None
            and sample.time_s - self.contact_since_s >= td.contact_hold_s
        )
        spin = abs(st.omega_frd_rad_s[2])
        self.spin_peak_rad_s = max(self.spin_peak_rad_s, spin)
        # only with the running pair still near its hover speed: in the air the spin follows the rotors' drag torque
        # (~w^2), so the spin also sags when the loop cuts the thrust; on the ground friction stops it under full thrust
        pushing = self.last_controls is not None and (
            max(self.last_controls) * self.airframe.motor_speed_max_rad_s >= 0.9 * self.airframe.hover_motor_speed_birotor_rad_s
        )
        spin_stopped = (td.spin_stop_fraction > 0.0 and pushing and st.pos_ned_m[2] >= lp.contact_down_m - td.spin_stop_height_m
                        and spin < td.spin_stop_fraction * self.spin_peak_rad_s)  # fmt: skip
        if on_ground or settled or stalled or spin_stopped:
            self._go(Phase.TOUCHDOWN)
            self.touchdown_time_s = sample.time_s
            self.ramp_from = self.last_controls
            by = "landed_state" if on_ground else "position" if settled else "contact_height" if stalled else "spin_stopped"
            return [ev.Touchdown(sample.time_s, [round(v, 3) for v in st.pos_ned_m], round(st.vel_ned_m_s[2], 3), by,
                                 round(spin, 2), round(self.spin_peak_rad_s, 2))]  # fmt: skip
        return []

    def _ramp(self, sample: Sample):
        ramp = self.s.touchdown.ramp_s
        frac = 0.0 if ramp <= 0.0 else 1.0 - (sample.time_s - self.touchdown_time_s) / ramp
        if frac <= 0.0:
            return None
        k = math.sqrt(frac)  # thrust ~ speed^2 ramps linearly
        return tuple(c * k for c in self.ramp_from)
