"""PX4 v1.14+ over uXRCE-DDS (``direct_actuator``), with the MAVLink link kept: ``--autopilot px4-dds``.

PX4 since v1.14 ignores SET_ACTUATOR_CONTROL_TARGET; a companion commands single motors through the
uXRCE-DDS client: ``OffboardControlMode{direct_actuator}`` and ``ActuatorMotors`` in OFFBOARD.  This
adapter encodes that output (:class:`~failsafe.adapters.base.DdsMotors`), and the daemon publishes it on its
DDS transport (:class:`failsafe.daemon.dds.Px4DdsTransport`); everything else stays on the daemon's MAVLink link, as measured against PX4 v1.16.1 (docs/results.md, "PX4 v1.16.1"):

* recognition: HEARTBEAT ``autopilot = MAV_AUTOPILOT_PX4`` cannot tell v1.13 from v1.16, so the adapter
  is chosen with ``link.autopilot = "px4-dds"`` / ``--autopilot px4-dds``; AUTOPILOT_VERSION is checked
  (:meth:`refuses`);
* telemetry over MAVLink (DDS ``vehicle_odometry`` gave no latency gain over MAVLink ATTITUDE, measured):
  ATTITUDE_QUATERNION + LOCAL_POSITION_NED at the control rate, paired within
  ``telemetry.max_sample_skew_s`` into samples (PX4 stamps each stream with its own topic's time, so no
  HIGHRES_IMU closes them), HIGHRES_IMU for the model detector only (:class:`failsafe.mavlink.codec.Imu`),
  ACTUATOR_OUTPUT_STATUS (the commanded outputs, for the model detector), ESC_INFO / ESC_STATUS if the
  vehicle has ESC telemetry, HEARTBEAT (main mode, armed), EXTENDED_SYS_STATE;
* the mode switch: MAVLink DO_SET_MODE OFFBOARD (faster than DDS VehicleCommand, measured);
* the output stream: DDS ``ActuatorMotors``.  The core's controls are fractions ``u`` of full rotor speed;
  PX4 takes thrust fractions ``t`` and outputs the ``u`` that solves its thrust model
  ``t = f u^2 + (1 - f) u`` (``f`` = ``THR_MDL_FAC``, measured: 0.2 -> 0.447 with f = 1), so the adapter
  sends ``t = f u^2 + (1 - f) u`` with ``px4_dds.thr_mdl_fac`` = the vehicle's ``THR_MDL_FAC``: PX4 then
  outputs exactly ``u``.  With f = 1 this is ``(w / w_max)^2``.  The stopped motors of the birotor (the
  machine's ``engaging`` event names them) go as NaN: PX4 outputs its disarmed value, the motor stops
  (a 0.0 would be the armed idle output);
* ``OffboardControlMode{direct_actuator}`` streams from the transport's opening (daemon start) at
  ``px4_dds.offboard_rate_hz`` (> 2 Hz), so PX4 may enter OFFBOARD at once when a failure comes; it pauses
  while another controller flies the vehicle in OFFBOARD (PX4 takes the latest OffboardControlMode of any
  source: ours put a healthy PX4 on outputs it makes only on ActuatorMotors, and it flipped), and streams again
  at the engagement (:meth:`failsafe.daemon.policy.DaemonCore._stand_off`);
* the attitude while engaged (``px4_dds.engaged_attitude = "gyro"``): PX4's HIGHRES_IMU gyros integrated
  from PX4's own attitude at the engagement (:mod:`failsafe.core.gyro_attitude`), in place of ATTITUDE_QUATERNION's
  quaternion (its rates are kept).  Measured on PX4 v1.16.1: EKF2 under-estimates the tilt by up to 20 deg
  within 8 s of the birotor's spin, and every landing on it crashed on tilt; the integrated gyros stayed
  within 4.4 deg of the truth (docs/results.md, "PX4 v1.16.1").  Before the engagement every ATTITUDE_QUATERNION
  re-seeds the integration; a HIGHRES_IMU gap over ``px4_dds.gyro_max_gap_s`` ends it (PX4's attitude again);
* releasing: ActuatorMotors stop; the OffboardControlMode heartbeat goes on (PX4 would otherwise refuse
  a later OFFBOARD), so the release also asks PX4 for HOLD (AUTO.LOITER) over MAVLink.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import replace

from failsafe.adapters.base import Adapter, DdsMotors
from failsafe.adapters.px4_mavlink import decode_px4
from failsafe.core import gyro_attitude
from failsafe.core.events import Aborted, Done, Engaging, Event, VehicleConfigChecked, VehicleConfigWarning
from failsafe.core.messages import Attitude, Imu, SampleClose
from failsafe.mavlink import dialect as d

PX4_MAIN_MODE_OFFBOARD = 6
PX4_MAIN_MODE_AUTO, PX4_SUB_MODE_AUTO_LOITER = 4, 3  # px4_custom_mode.h
PX4_FIRST_DDS_VERSION = (1, 14)  # uxrce_dds_client and OffboardControlMode.direct_actuator (tested on v1.16.1 only)


class Px4DdsAdapterError(ValueError):
    """The adapter cannot be built from these settings."""


def thrust_of_output(u: float, thr_mdl_fac: float) -> float:
    """The thrust fraction PX4 maps onto output ``u`` (0..1) through THR_MDL_FAC: t = f u^2 + (1 - f) u."""
    return thr_mdl_fac * u * u + (1.0 - thr_mdl_fac) * u


class Px4DdsAdapter(Adapter):
    name = "px4-dds"
    transport = "dds"  # the output stream does not go on the MAVLink link

    def __init__(self, settings, airframe=None):
        super().__init__(settings, airframe)
        cfg = getattr(settings, "px4_dds", None)
        if cfg is None:
            raise Px4DdsAdapterError(
                "link.autopilot = 'px4-dds' needs a [px4_dds] table in the config (failsafe/data/failsafe_px4_dds.toml)"
            )
        self.cfg = cfg
        self.off_motors: frozenset[int] = frozenset()  # 1-based motors sent as NaN while engaged
        self.sent = 0
        self.gyro: gyro_attitude.GyroAttitude | None = None  # the gyro-integrated attitude (engaged_attitude = "gyro")
        self.counters: Counter[str] = Counter()
        self.delay_max_heard = False  # PX4's EKF2_DELAY_MAX answered (on_param): asked again each second until it is

    def on_event(self, event: Event) -> None:
        if isinstance(event, Engaging):
            self.off_motors = frozenset(int(m) for m in event.off_motors)
        elif isinstance(event, (Done, Aborted)):
            self.off_motors = frozenset()

    @property
    def engaged(self) -> bool:
        return bool(self.off_motors)

    def _attitude(self, att: Attitude) -> Attitude:
        """PX4's attitude, or while engaged the gyro-integrated one at its stamp (module docstring)."""
        if self.cfg.engaged_attitude != "gyro":
            return att
        try:
            if not self.engaged:
                self.gyro = gyro_attitude.seed(att.time_s, att.quat_wxyz, att.omega_frd_rad_s)
                return att
            if self.gyro is None:
                self.counters["gyro_attitude_unavailable"] += 1
                return att
            q = gyro_attitude.at(self.gyro, att.time_s)
        except gyro_attitude.GyroAttitudeError:  # corrupt telemetry: the assembler judges (and drops) the sample itself
            self.counters["gyro_attitude_bad_input"] += 1
            return att
        self.counters["gyro_attitude_used"] += 1
        return replace(att, quat_wxyz=q)

    def _gyro(self, imu: Imu) -> None:
        if self.cfg.engaged_attitude != "gyro" or self.gyro is None:
            return
        try:
            nxt = gyro_attitude.propagate(self.gyro, imu.time_s, imu.gyro_frd_rad_s, max_gap_s=self.cfg.gyro_max_gap_s)
        except gyro_attitude.GyroAttitudeError:  # a corrupt IMU sample is skipped; the next one covers its interval
            self.counters["gyro_attitude_bad_input"] += 1
            return
        if nxt is None:
            self.counters["gyro_attitude_gap_ended"] += 1  # PX4's attitude again (re-seeded only before an engagement)
        self.gyro = nxt

    # ---- the interface ---------------------------------------------------------------------------
    @staticmethod
    def recognises(autopilot: int) -> bool:
        return autopilot == d.MAV_AUTOPILOT_PX4

    def decode(self, msg) -> list:
        obj = decode_px4(msg)
        if isinstance(obj, SampleClose):
            # PX4 stamps HIGHRES_IMU, ATTITUDE_QUATERNION and LOCAL_POSITION_NED from different topics:
            # the IMU closes no sample here, it feeds the model detector (and the engaged attitude)
            imu = Imu(obj.time_s, obj.gyro_frd_rad_s, obj.specific_force_frd_m_s2)
            self._gyro(imu)
            return [imu]
        if isinstance(obj, Attitude):
            return [self._attitude(obj)]
        return [] if obj is None else [obj]

    def stream_requests(self, codec) -> list[bytes]:
        rate = self.s.control.rate_hz
        frames = [codec.message_interval(mid, rate) for mid in (
            d.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, d.MAVLINK_MSG_ID_LOCAL_POSITION_NED, d.MAVLINK_MSG_ID_HIGHRES_IMU,
            d.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS)]  # fmt: skip
        frames.append(codec.message_interval(d.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 10.0))
        for msg_id in (d.MAVLINK_MSG_ID_HEARTBEAT, d.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, d.MAVLINK_MSG_ID_ESC_INFO):
            frames.append(codec.command(d.MAV_CMD_REQUEST_MESSAGE, float(msg_id)))
        frames.append(codec.request_message(d.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
        frames.append(codec.param_request("EKF2_DELAY_MAX"))  # judged in on_param
        return frames

    def on_param(self, name: str, value: float) -> list[Event]:
        """EKF2_DELAY_MAX (ms): EKF2's output predictor turns its attitude correction by the body rate times
        this horizon; past ~pi/2 it corrects the wrong way and the published attitude, velocity and position
        diverge (PX4 PR #28751; measured here: the SITL's 200 ms in the 8-9 rad/s spin crashed every landing)."""
        if name != "EKF2_DELAY_MAX" or not math.isfinite(value):
            return []
        self.delay_max_heard = True
        c = self.cfg
        phase = c.spin_rate_rad_s * value * 1e-3
        if phase <= c.max_predictor_phase_rad:
            return [VehicleConfigChecked(name, value, round(phase, 3))]
        most = c.max_predictor_phase_rad / c.spin_rate_rad_s * 1e3
        text = f"EKF2_DELAY_MAX {value:.0f} ms too long for a {c.spin_rate_rad_s:g} rad/s spin: set <= {most:.0f} ms"
        return [VehicleConfigWarning(name, value, round(phase, 3), round(most, 1), text)]

    def pending_requests(self, codec) -> list[bytes]:
        """EKF2_DELAY_MAX until PX4 has answered (one request lost, and the check never ran: seen in a CI run)."""
        return [] if self.delay_max_heard else [codec.param_request("EKF2_DELAY_MAX")]

    def motor_values(self, controls) -> list[float]:
        """ActuatorMotors values for the core's controls (fractions of full rotor speed), NaN = stopped."""
        f = self.cfg.thr_mdl_fac
        out = []
        for i, u in enumerate(controls):
            if i + 1 in self.off_motors or not math.isfinite(u):
                out.append(math.nan)
            else:
                out.append(thrust_of_output(min(1.0, max(0.0, float(u))), f))
        return out

    def output(self, codec, time_usec: int, controls) -> list:
        self.sent += 1
        return [DdsMotors(tuple(self.motor_values(controls)))]  # nothing on the MAVLink link

    def request_control(self, codec) -> list[bytes]:
        return [codec.set_mode_px4(PX4_MAIN_MODE_OFFBOARD)]

    def disarm(self, codec) -> list[bytes]:
        return [codec.disarm()]

    def release(self, codec) -> list[bytes]:
        self.off_motors = frozenset()
        self.gyro = None
        return [
            codec.command(
                d.MAV_CMD_DO_SET_MODE, d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_MODE_AUTO, PX4_SUB_MODE_AUTO_LOITER
            )
        ]

    def refuses(self, autopilot: int, flight_sw_version: int) -> str | None:
        if autopilot != d.MAV_AUTOPILOT_PX4:
            return f"autopilot {autopilot} is not PX4 (link.autopilot = 'px4-dds' forces this adapter)"
        major, minor, patch = flight_sw_version >> 24 & 0xFF, flight_sw_version >> 16 & 0xFF, flight_sw_version >> 8 & 0xFF
        if (major, minor) < PX4_FIRST_DDS_VERSION:
            return f"PX4 v{major}.{minor}.{patch} (no uXRCE-DDS direct_actuator before v1.14: use link.autopilot = 'px4')"
        return None
