"""The boundary between MAVLink and the daemon's core: decode to its records, encode its commands.

Units and frames are converted here, once: milliseconds and microseconds to seconds,
STATUSTEXT bytes to text, into the records of :mod:`failsafe.core.messages`.  What differs
between autopilots (their modes, their output and IMU messages) is decoded by the adapters
(:mod:`failsafe.adapters`).  Only the wire (:mod:`failsafe.mavlink`), the adapters and the
daemon touch pymavlink.
"""

from __future__ import annotations

from failsafe.core.messages import Ack, Attitude, AutopilotVersion, Landed, ParamValue, Position, Text, TimesyncReply
from failsafe.mavlink import dialect as d
from failsafe.mavlink import new_encoder


def _f(v) -> float:
    return float(v)


def decode_common(msg):
    """The core object for a message every MAVLink autopilot sends alike, or None (the adapters
    decode the rest: :mod:`failsafe.adapters`)."""
    mid = msg.get_msgId()
    if mid == d.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
        return Attitude(msg.time_boot_ms * 1e-3, (_f(msg.q1), _f(msg.q2), _f(msg.q3), _f(msg.q4)),
                        (_f(msg.rollspeed), _f(msg.pitchspeed), _f(msg.yawspeed)))  # fmt: skip
    if mid == d.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
        return Position(msg.time_boot_ms * 1e-3, (_f(msg.x), _f(msg.y), _f(msg.z)), (_f(msg.vx), _f(msg.vy), _f(msg.vz)))
    if mid == d.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
        return Landed(int(msg.landed_state))
    if mid == d.MAVLINK_MSG_ID_STATUSTEXT:
        raw = msg.text if isinstance(msg.text, (bytes, bytearray)) else str(msg.text).encode("utf-8", "replace")
        return Text(int(msg.severity), raw.split(b"\0", 1)[0].decode("utf-8", "replace"))
    if mid == d.MAVLINK_MSG_ID_COMMAND_ACK:
        return Ack(int(msg.command), int(msg.result))
    if mid == d.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
        return AutopilotVersion(int(msg.flight_sw_version))
    if mid == d.MAVLINK_MSG_ID_PARAM_VALUE:
        raw = msg.param_id if isinstance(msg.param_id, (bytes, bytearray)) else str(msg.param_id).encode("ascii", "replace")
        return ParamValue(raw.split(b"\0", 1)[0].decode("ascii", "replace"), _f(msg.param_value))
    if mid == d.MAVLINK_MSG_ID_TIMESYNC and int(msg.tc1) != 0:
        return TimesyncReply(int(msg.ts1))
    return None


def statustext_chunks(text: str, chunk_id: int) -> list[tuple[int, int, bytes]]:
    """(id, chunk_seq, bytes) of a STATUSTEXT: one frame with id 0 when it fits in 50 bytes,
    else MAVLink 2 chunks of 50 bytes with ``chunk_id``, the last one shorter than 50."""
    raw = text.encode("ascii", errors="replace")
    if len(raw) <= 50:
        return [(0, 0, raw)]
    pieces = [raw[i : i + 50] for i in range(0, len(raw), 50)]
    if len(pieces[-1]) == 50:
        pieces.append(b"")
    return [(chunk_id, seq, p) for seq, p in enumerate(pieces)]


SIGNING_EPOCH_S = 1420070400  # 2015-01-01, MAVLink 2 signing timestamps count 10 us from it


def sign(mav, key: bytes, *, outgoing: bool) -> None:
    """Set up MAVLink 2 signing on a pymavlink MAVLink object, as mavutil.setup_signing does.

    Incoming unsigned frames, and frames with a bad signature or an old timestamp, are then
    rejected by the parser (they arrive as BAD_DATA and are dropped).
    """
    import time

    mav.signing.secret_key = key
    mav.signing.link_id = 0
    mav.signing.sign_outgoing = outgoing
    mav.signing.allow_unsigned_callback = None
    mav.signing.timestamp = int((time.time() - SIGNING_EPOCH_S) * 100_000)


class Codec:
    """Encodes the daemon's outgoing messages (one MAVLink sequence per link)."""

    def __init__(
        self,
        system_id: int,
        component_id: int,
        vehicle_system_id: int,
        vehicle_component_id: int,
        signing_key: bytes | None = None,
    ):
        self.enc = new_encoder(system_id, component_id)
        self._log_enc = new_encoder(system_id, component_id)  # log-only frames must not use the wire's sequence
        self.target = (vehicle_system_id, vehicle_component_id)
        self._text_id = 0  # STATUSTEXT chunk id
        if signing_key:
            sign(self.enc, signing_key, outgoing=True)

    def _pack(self, msg) -> bytes:
        return msg.pack(self.enc)

    def heartbeat(self, system_status: int) -> bytes:
        return self._pack(
            d.MAVLink_heartbeat_message(d.MAV_TYPE_ONBOARD_CONTROLLER, d.MAV_AUTOPILOT_INVALID, 0, 0, system_status, 3)
        )

    def override(self, time_usec: int, controls) -> bytes:
        c = [float(v) for v in controls] + [0.0] * (8 - len(controls))
        return self._pack(d.MAVLink_set_actuator_control_target_message(time_usec, 0, self.target[0], self.target[1], c))

    def command(self, command: int, *params: float) -> bytes:
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        return self._pack(d.MAVLink_command_long_message(self.target[0], self.target[1], command, 0, *p))

    def param_request(self, name: str) -> bytes:
        return self._pack(d.MAVLink_param_request_read_message(self.target[0], self.target[1], name.encode("ascii"), -1))

    def param_set(self, name: str, value: float) -> bytes:
        return self._pack(d.MAVLink_param_set_message(self.target[0], self.target[1], name.encode("ascii"), float(value),
                                                      d.MAV_PARAM_TYPE_REAL32))  # fmt: skip

    def set_mode_px4(self, main_mode: int) -> bytes:
        return self.command(d.MAV_CMD_DO_SET_MODE, d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main_mode)

    def disarm(self) -> bytes:
        return self.command(d.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)  # 21196: force, as PX4 accepts in flight

    def message_interval(self, message_id: int, rate_hz: float) -> bytes:
        return self.command(d.MAV_CMD_SET_MESSAGE_INTERVAL, message_id, 1e6 / rate_hz)

    def request_message(self, message_id: int) -> bytes:
        return self.command(d.MAV_CMD_REQUEST_MESSAGE, message_id)

    def statustext(self, severity: int, text: str) -> list[bytes]:
        """A STATUSTEXT, as MAVLink 2 chunks (one id) when longer than 50 characters."""
        self._text_id = self._text_id % 65535 + 1
        return [self._pack(d.MAVLink_statustext_message(severity, piece, sid, seq))
                for sid, seq, piece in statustext_chunks(text, self._text_id)]  # fmt: skip

    def lockstep_ack(self, time_usec: int) -> bytes:
        return self._pack(d.MAVLink_timesync_message(0, time_usec))

    def timesync_probe(self, stamp_ns: int) -> bytes:
        """A TIMESYNC request (tc1 = 0) the vehicle answers with ``ts1`` echoed: a round-trip probe."""
        return self._pack(d.MAVLink_timesync_message(0, stamp_ns))

    def log_statustext(self, text: str) -> bytes:
        """A log-only STATUSTEXT (never sent): the flight's header in the .tlog."""
        return d.MAVLink_statustext_message(d.MAV_SEVERITY_INFO, text.encode("ascii", "replace")[:50], 0, 0).pack(self._log_enc)

    def ctrl_record(self, time_usec: int, values) -> bytes:
        data = [float(v) for v in values][:58]
        data += [0.0] * (58 - len(data))
        return d.MAVLink_debug_float_array_message(time_usec, b"ctrl", 0, data).pack(self._log_enc)
