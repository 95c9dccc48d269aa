"""PX4 over MAVLink (PX4 <= v1.13): SET_ACTUATOR_CONTROL_TARGET overrides in OFFBOARD.

Today's path, and the in-repo SITL's (it speaks as PX4):

* recognised by HEARTBEAT ``autopilot = MAV_AUTOPILOT_PX4``; AUTOPILOT_VERSION says whether the
  firmware still obeys SET_ACTUATOR_CONTROL_TARGET (up to v1.13);
* telemetry: ATTITUDE_QUATERNION + LOCAL_POSITION_NED (samples, closed by HIGHRES_IMU, which also
  feeds the model detector), ESC_INFO / ESC_STATUS (failure flags, rpm), ACTUATOR_OUTPUT_STATUS
  (the commanded outputs, asked for at 100 Hz), HEARTBEAT (PX4 main mode, armed),
  EXTENDED_SYS_STATE (landed state);
* engaging: DO_SET_MODE OFFBOARD (main mode 6: ``Status.companion``), confirmed by the
  HEARTBEAT or the COMMAND_ACK; the output stream: SET_ACTUATOR_CONTROL_TARGET, group 0, controls
  0..3 = motors 1..4 as fractions of full rotor speed; releasing: the stream stops (PX4's offboard
  loss failsafe takes over).
"""

from __future__ import annotations

import math

from failsafe.adapters.base import Adapter
from failsafe.core.messages import ActuatorOutputs, EscInfo, EscStatus, SampleClose, Status
from failsafe.mavlink import dialect as d
from failsafe.mavlink import px4_mode_from_custom
from failsafe.mavlink.codec import decode_common

# PX4 obeys SET_ACTUATOR_CONTROL_TARGET in OFFBOARD up to v1.13; v1.14 removed the handler
# (actuator_controls was replaced by the control allocator's actuator_motors).
PX4_LAST_OVERRIDE_VERSION = (1, 13)
PX4_MAIN_MODE_OFFBOARD = 6


def overrides_refused(autopilot: int, flight_sw_version: int) -> str | None:
    """Why the vehicle's autopilot cannot take the daemon's SET_ACTUATOR_CONTROL_TARGET, or None."""
    if autopilot != d.MAV_AUTOPILOT_PX4:
        name = d.enums["MAV_AUTOPILOT"][autopilot].name if autopilot in d.enums["MAV_AUTOPILOT"] else str(autopilot)
        return f"{name.removeprefix('MAV_AUTOPILOT_')} (only PX4 up to v1.13 obeys SET_ACTUATOR_CONTROL_TARGET)"
    major, minor, patch = flight_sw_version >> 24 & 0xFF, flight_sw_version >> 16 & 0xFF, flight_sw_version >> 8 & 0xFF
    if (major, minor) > PX4_LAST_OVERRIDE_VERSION:
        return f"PX4 v{major}.{minor}.{patch} (SET_ACTUATOR_CONTROL_TARGET was removed in v1.14)"
    return None


def _f(v) -> float:
    return float(v)


def decode_px4(msg):
    """The core object for a message from a PX4 vehicle, or None if the daemon does not use it."""
    mid = msg.get_msgId()
    if mid == d.MAVLINK_MSG_ID_HIGHRES_IMU:
        return SampleClose(msg.time_usec * 1e-6, int(msg.time_usec), (_f(msg.xgyro), _f(msg.ygyro), _f(msg.zgyro)),
                           (_f(msg.xacc), _f(msg.yacc), _f(msg.zacc)))  # fmt: skip
    if mid == d.MAVLINK_MSG_ID_ESC_INFO:
        return EscInfo(msg.time_usec * 1e-6, int(msg.index), int(msg.info), tuple(int(f) for f in msg.failure_flags))
    if mid == d.MAVLINK_MSG_ID_ESC_STATUS:
        return EscStatus(msg.time_usec * 1e-6, int(msg.index), tuple(int(r) for r in msg.rpm), tuple(_f(c) for c in msg.current))
    if mid == d.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS:
        n = bin(int(msg.active) & 0xFFFFFFFF).count("1")
        fr = tuple(_f(a) for a in msg.actuator[: max(n, 4)])
        if not all(math.isfinite(v) for v in fr):
            return None
        return ActuatorOutputs(msg.time_usec * 1e-6, fr)
    if mid == d.MAVLINK_MSG_ID_HEARTBEAT:
        main, _ = px4_mode_from_custom(int(msg.custom_mode))
        return Status(
            bool(msg.base_mode & d.MAV_MODE_FLAG_SAFETY_ARMED), main == PX4_MAIN_MODE_OFFBOARD, main, int(msg.autopilot)
        )
    return decode_common(msg)


class Px4MavlinkAdapter(Adapter):
    name = "px4"

    @staticmethod
    def recognises(autopilot: int) -> bool:
        return autopilot == d.MAV_AUTOPILOT_PX4

    def decode(self, msg) -> list:
        obj = decode_px4(msg)
        return [] if obj is None else [obj]

    def stream_requests(self, codec) -> list[bytes]:
        # the rpm-against-command check wants the commanded outputs at the ESC_STATUS rate
        frames = [codec.message_interval(d.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, 100.0)]
        # a daemon (re)started mid-flight must not wait up to 1 s for the 1 Hz HEARTBEAT (mode, armed)
        # or the 2 Hz landed state before it may act on a failure: ask for them, and the ESC flags, now
        for msg_id in (d.MAVLINK_MSG_ID_HEARTBEAT, d.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, d.MAVLINK_MSG_ID_ESC_INFO):
            frames.append(codec.command(d.MAV_CMD_REQUEST_MESSAGE, float(msg_id)))
        frames.append(codec.request_message(d.MAVLINK_MSG_ID_AUTOPILOT_VERSION))  # can it take overrides?
        return frames

    def output(self, codec, time_usec: int, controls) -> list[bytes]:
        return [codec.override(time_usec, controls)]

    def request_control(self, codec) -> list[bytes]:
        return [codec.set_mode_px4(PX4_MAIN_MODE_OFFBOARD)]

    def refuses(self, autopilot: int, flight_sw_version: int) -> str | None:
        return overrides_refused(autopilot, flight_sw_version)
