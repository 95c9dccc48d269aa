"""ArduCopter with the Lua script ``failsafe/data/ardupilot/birotor_failsafe.lua``.

* Recognised by HEARTBEAT ``autopilot = MAV_AUTOPILOT_ARDUPILOTMEGA``.  AUTOPILOT_VERSION is read
  for the log; whether the script is loaded is asked directly: its parameter ``BRF_ENABLE``
  (PARAM_VALUE) exists only while it runs.
* Telemetry, asked for with SET_MESSAGE_INTERVAL at the control rate: ATTITUDE_QUATERNION and
  LOCAL_POSITION_NED (the controller's samples: ArduPilot sends no HIGHRES_IMU, so each attitude
  paired with a position within ``telemetry.max_sample_skew_s`` is one), SERVO_OUTPUT_RAW (the
  commanded outputs, PWM -> fraction of full rotor speed with ``detection.pwm_min_us`` ..
  ``pwm_max_us`` = MOT_PWM_MIN .. MOT_PWM_MAX), RAW_IMU / SCALED_IMU (mrad/s and mG -> SI, for the
  model detector); EXTENDED_SYS_STATE (landed state) at 10 Hz; HEARTBEAT ``custom_mode`` is the
  ArduCopter mode and ``base_mode`` the armed flag.  ESC_TELEMETRY_1_TO_4 (BLHeli/DShot ESC
  telemetry, in the daemon's dialect with ArduPilot's definition) at 10 Hz where the vehicle has
  it: its rpm and current become an :class:`EscStatus` for the rpm check (stamped with the last
  SERVO_OUTPUT_RAW time: the message carries no time of its own).  Without ESC telemetry (PWM
  ESCs, or ArduPilot SITL's JSON physics, which reports no rpm) the model detector (IMU against
  the commanded outputs) and STATUSTEXT judge.
* Engaging: the script engages on the companion's first valid command while the vehicle is armed,
  in any flight mode (it overrides the motor outputs underneath ArduPilot's own controllers), so
  the machine's "let the companion fly" request is no frame at all; the script's STATUSTEXT
  ``BRF: engaged`` confirms it (``Status.companion``, whatever ArduCopter's own mode), ``BRF: ... released``
  ends it.  The output stream is the message the script takes: SET_ACTUATOR_CONTROL_TARGET
  (#139), controls 0..3 = ArduPilot motors 1..4 as fractions of full rotor speed, which the script
  applies as MOT_PWM_MIN + f (MOT_PWM_MAX - MOT_PWM_MIN) us with SRV_Channels'
  ``set_output_pwm_chan_timeout``.  Releasing: the stream stops; BRF_TIMEOUT_MS (100 ms) later the
  outputs are ArduPilot's again.  The disarm at touchdown is MAV_CMD_COMPONENT_ARM_DISARM with
  the force magic 21196, which ArduCopter accepts in flight; the script then sets MOT_PWM_MIN.
* The reflex (``detection.reflex``): the daemon sets the script's BRF_RFX_* parameters (PARAM_SET; asked again
  each second until the vehicle echoes every value) from its airframe: BRF_RFX_ACC = kT w_max^2 l / I (the roll or
  pitch acceleration of one motor at full speed about the axis across its arm; I the mean of Ix and Iy, the
  script's quad-X model is symmetric), the motor lag up and down, and the reflex's threshold, drift and hold.  The
  script's "BRF: reflex: motor N lost" is a STATUSTEXT naming the motor, which the detector acts on; the first
  command then takes over from the script's hold ("BRF: engaged").  ``enabled = false`` sets BRF_RFX_EN 0.
"""

from __future__ import annotations

import math

from failsafe.adapters.base import Adapter
from failsafe.core.events import Event, ReflexConfigured
from failsafe.core.messages import ActuatorOutputs, EscStatus, Imu, ParamValue, Status, Text
from failsafe.mavlink import dialect as d
from failsafe.mavlink.codec import decode_common

SCRIPT_PARAM = "BRF_ENABLE"
REFLEX_PREFIX = "BRF_RFX_"
G_M_S2 = 9.80665  # ArduPilot's GRAVITY_MSS: RAW_IMU accel is in mG of it
ENGAGED_TEXT = "BRF: engaged"
RELEASED_TEXT = "released"


class ArduPilotAdapter(Adapter):
    name = "ardupilot"

    def __init__(self, settings, airframe=None):
        super().__init__(settings, airframe)
        self.reflex = reflex_params(settings.detection.reflex, airframe, settings.detection.model.min_height_m)
        self.reflex_heard: dict[str, float] = {}  # the vehicle's echo of each BRF_RFX_* value
        self.reflex_told = False
        self.engaged = False  # the script says it applies our commands
        self.armed = False
        self.custom_mode = 0
        self.script_seen = False
        self.outputs_time_s: float | None = None  # vehicle clock of the last SERVO_OUTPUT_RAW

    @staticmethod
    def recognises(autopilot: int) -> bool:
        return autopilot == d.MAV_AUTOPILOT_ARDUPILOTMEGA

    def _status(self, autopilot: int = d.MAV_AUTOPILOT_ARDUPILOTMEGA) -> Status:
        return Status(self.armed, self.engaged, self.custom_mode, autopilot)

    def decode(self, msg) -> list:
        mid = msg.get_msgId()
        if mid == d.MAVLINK_MSG_ID_HEARTBEAT:
            self.armed = bool(msg.base_mode & d.MAV_MODE_FLAG_SAFETY_ARMED)
            self.custom_mode = int(msg.custom_mode)
            return [self._status(int(msg.autopilot))]
        if mid == d.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4:
            if self.outputs_time_s is None:
                return []  # no output yet to hold the rpm against (or to take the time from)
            return [EscStatus(self.outputs_time_s, 0, tuple(int(r) for r in msg.rpm), tuple(c * 0.01 for c in msg.current))]
        if mid == d.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            self.outputs_time_s = msg.time_usec * 1e-6
            lo, hi = self.s.detection.pwm_min_us, self.s.detection.pwm_max_us
            pwm = (msg.servo1_raw, msg.servo2_raw, msg.servo3_raw, msg.servo4_raw)
            fr = tuple((float(p) - lo) / (hi - lo) for p in pwm)
            return [ActuatorOutputs(msg.time_usec * 1e-6, fr)] if self.s.detection.output_scale == "fraction" else [
                ActuatorOutputs(msg.time_usec * 1e-6, tuple(float(p) for p in pwm))]  # fmt: skip
        if mid in (d.MAVLINK_MSG_ID_RAW_IMU, d.MAVLINK_MSG_ID_SCALED_IMU):
            t = msg.time_usec * 1e-6 if mid == d.MAVLINK_MSG_ID_RAW_IMU else msg.time_boot_ms * 1e-3
            gyro = tuple(float(v) * 1e-3 for v in (msg.xgyro, msg.ygyro, msg.zgyro))
            acc = tuple(float(v) * 1e-3 * G_M_S2 for v in (msg.xacc, msg.yacc, msg.zacc))
            if not all(math.isfinite(v) for v in gyro + acc):
                return []
            return [Imu(t, gyro, acc)]  # type: ignore[arg-type]
        if mid == d.MAVLINK_MSG_ID_PARAM_VALUE:
            name = msg.param_id if isinstance(msg.param_id, str) else bytes(msg.param_id).decode("ascii", "replace")
            name = name.rstrip("\0")
            if name == SCRIPT_PARAM and not self.script_seen:
                self.script_seen = True
                return [Text(d.MAV_SEVERITY_INFO, f"failsafe: ArduPilot script present ({SCRIPT_PARAM} = {msg.param_value:g})")]
            if name.startswith(REFLEX_PREFIX):
                return [ParamValue(name, float(msg.param_value))]
            return []
        obj = decode_common(msg)
        if obj is None:
            return []
        out = [obj]
        if isinstance(obj, Text) and obj.text.startswith("BRF: "):
            was = self.engaged
            if obj.text.startswith(ENGAGED_TEXT):
                self.engaged = True
            elif RELEASED_TEXT in obj.text:
                self.engaged = False
            if self.engaged != was:
                out.append(self._status())
        return out

    def stream_requests(self, codec) -> list[bytes]:
        rate = self.s.control.rate_hz
        frames = [codec.message_interval(mid, rate) for mid in (
            d.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, d.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            d.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, d.MAVLINK_MSG_ID_RAW_IMU)]  # fmt: skip
        frames.append(codec.message_interval(d.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 10.0))
        frames.append(codec.message_interval(d.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4, 10.0))  # if it has ESC telemetry
        frames.append(codec.command(d.MAV_CMD_REQUEST_MESSAGE, float(d.MAVLINK_MSG_ID_HEARTBEAT)))
        frames.append(codec.request_message(d.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
        frames.append(codec.param_request(SCRIPT_PARAM))  # is the script loaded?
        frames += [codec.param_set(name, value) for name, value in self.reflex.items()]
        return frames

    def on_param(self, name: str, value: float) -> list[Event]:
        """The echo of a reflex parameter: once every one holds the value set, the event says so (once)."""
        if name not in self.reflex or not math.isfinite(value):
            return []
        self.reflex_heard[name] = value
        if self.reflex_told or self.pending_reflex():
            return []
        self.reflex_told = True
        return [ReflexConfigured(dict(sorted(self.reflex_heard.items())))]

    def pending_reflex(self) -> list[str]:
        """The reflex parameters the vehicle has not yet echoed with the value set (float32 on the wire)."""
        return [
            n
            for n, v in self.reflex.items()
            if not math.isclose(self.reflex_heard.get(n, math.nan), v, rel_tol=1e-6, abs_tol=1e-6)
        ]

    def pending_requests(self, codec) -> list[bytes]:
        """A reflex parameter whose PARAM_SET or echo was lost (UDP), set again."""
        return [codec.param_set(n, self.reflex[n]) for n in self.pending_reflex()]

    def output(self, codec, time_usec: int, controls) -> list[bytes]:
        return [codec.override(time_usec, controls)]

    def request_control(self, codec) -> list[bytes]:
        return []  # the script engages on the first command; its STATUSTEXT confirms

    def refuses(self, autopilot: int, flight_sw_version: int) -> str | None:
        if autopilot != d.MAV_AUTOPILOT_ARDUPILOTMEGA:
            return f"autopilot {autopilot} is not ArduPilot (link.autopilot = 'ardupilot' forces this adapter)"
        return None


def reflex_params(reflex, airframe, min_height_m: float) -> dict[str, float]:
    """The script's BRF_RFX_* values for ``reflex`` (ReflexSettings), the daemon's airframe and the model detector's
    minimum height (above home: ArduPilot's origin is the rest pose); only BRF_RFX_EN 0 when the reflex is off or
    there is no airframe to derive the model from."""
    if not reflex.enabled or airframe is None:
        return {"BRF_RFX_EN": 0.0}
    motors = airframe.motors_by_number
    arm_m = sum(math.hypot(m.pos_frd_m[0], m.pos_frd_m[1]) for m in motors) / len(motors)
    ix, iy, _ = airframe.inertia_diag_kg_m2
    thrust_max_n = airframe.thrust_coeff_n_s2 * airframe.motor_speed_max_rad_s**2
    return {
        "BRF_RFX_ACC": round(thrust_max_n * arm_m / (0.5 * (ix + iy)), 3),
        "BRF_RFX_TUP": round(airframe.motor_time_constant_up_s * 1e3, 3),
        "BRF_RFX_TDN": round(airframe.motor_time_constant_down_s * 1e3, 3),
        "BRF_RFX_THR": round(reflex.cusum_threshold_s * 1e3, 3),
        "BRF_RFX_DRIFT": reflex.cusum_drift,
        "BRF_RFX_HOLD": round(reflex.hold_s * 1e3, 3),
        "BRF_RFX_MINH": min_height_m,
        "BRF_RFX_EN": 1.0,  # last: the model is in place before the script judges with it
    }
