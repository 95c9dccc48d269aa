"""The vehicle's telemetry: MAVLink messages from the core's state, and when each link sends them.

The encoders turn :class:`~sitl.vehicle.core.Vehicle`'s state into MAVLink messages; units
and frames are converted here, once, at the MAVLink boundary.  All timestamps are sim time.
:class:`Telemetry` keeps each link's streams on schedule (:data:`STREAMS`, at most one
message per control period, HIGHRES_IMU excepted), sends a HEARTBEAT at once when the armed
state or the mode changes, and ESC_INFO at once when the ESC telemetry changes.
"""

from __future__ import annotations

import math
import time

from failsafe.mavlink import PX4_AUTO_SUB_MODE, PX4_MAIN_MODE, dialect, px4_custom_mode
from sitl.vehicle.links import Stream

d = dialect

HEARTBEAT_BACKSTOP_S = 1.5  # wall s, a HEARTBEAT at least this often even when sim time stalls

# telemetry streams: config rate field -> message id, in send order within a tick.
# HIGHRES_IMU goes last: it closes each sample (lockstep companions wait for it).
STREAMS = (
    ("heartbeat_hz", d.MAVLINK_MSG_ID_HEARTBEAT),
    ("home_position_hz", d.MAVLINK_MSG_ID_HOME_POSITION),
    ("sys_status_hz", d.MAVLINK_MSG_ID_SYS_STATUS),
    ("extended_sys_state_hz", d.MAVLINK_MSG_ID_EXTENDED_SYS_STATE),
    ("global_position_int_hz", d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT),
    ("gps_raw_int_hz", d.MAVLINK_MSG_ID_GPS_RAW_INT),
    ("actuator_output_status_hz", d.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS),
    ("esc_info_hz", d.MAVLINK_MSG_ID_ESC_INFO),
    ("attitude_quaternion_hz", d.MAVLINK_MSG_ID_ATTITUDE_QUATERNION),
    ("attitude_hz", d.MAVLINK_MSG_ID_ATTITUDE),
    ("local_position_ned_hz", d.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    ("esc_status_hz", d.MAVLINK_MSG_ID_ESC_STATUS),
    ("highres_imu_hz", d.MAVLINK_MSG_ID_HIGHRES_IMU),
)
ESC_MSGS = (d.MAVLINK_MSG_ID_ESC_INFO, d.MAVLINK_MSG_ID_ESC_STATUS)  # none of them without ESC telemetry

LANDED_STATE = {
    "on_ground": d.MAV_LANDED_STATE_ON_GROUND,
    "in_air": d.MAV_LANDED_STATE_IN_AIR,
    "takeoff": d.MAV_LANDED_STATE_TAKEOFF,
    "landing": d.MAV_LANDED_STATE_LANDING,
}
# vehicle mode -> PX4 (main, sub)
PX4_MODE = {
    "hold": (PX4_MAIN_MODE["AUTO"], PX4_AUTO_SUB_MODE["LOITER"]),
    "takeoff": (PX4_MAIN_MODE["AUTO"], PX4_AUTO_SUB_MODE["TAKEOFF"]),
    "land": (PX4_MAIN_MODE["AUTO"], PX4_AUTO_SUB_MODE["LAND"]),
    "offboard": (PX4_MAIN_MODE["OFFBOARD"], 0),
}
CAPABILITIES = (
    d.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | d.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | d.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | d.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | d.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
)
# What it emulates: PX4 v1.13.3 (release), the last PX4 line that obeys SET_ACTUATOR_CONTROL_TARGET
# in OFFBOARD (v1.14 removed it), so that a client that checks the version sees overrides are possible.
FLIGHT_SW_VERSION = (1 << 24) | (13 << 16) | (3 << 8) | d.FIRMWARE_VERSION_TYPE_OFFICIAL
SENSORS = (
    d.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | d.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | d.MAV_SYS_STATUS_SENSOR_3D_MAG
    | d.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | d.MAV_SYS_STATUS_SENSOR_GPS
    | d.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | d.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | d.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | d.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | d.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | d.MAV_SYS_STATUS_AHRS
    | d.MAV_SYS_STATUS_SENSOR_BATTERY
    | d.MAV_SYS_STATUS_PREARM_CHECK
)
# issue 12: what a GCS notices
GPS_EPH_CM = 80  # GPS_RAW_INT eph/epv (cm, dimensionless HDOP/VDOP x 100): PX4 SITL's simulated GPS reports about 0.8
GPS_EPV_CM = 120
GPS_SATELLITES = 10  # assumed: a good open-sky fix
# built afresh on every request: these can change within one sim instant
UNCACHED = (d.MAVLINK_MSG_ID_HEARTBEAT, d.MAVLINK_MSG_ID_ESC_INFO, d.MAVLINK_MSG_ID_SYS_STATUS)


def streams(telemetry, period_us: int, unavailable=()) -> dict[int, Stream]:
    """One link's streams from the config's rates (``telemetry``: :class:`~sitl.model.config.TelemetryConfig`),
    without the messages in ``unavailable``; none faster than the control period but HIGHRES_IMU."""
    out = {}
    for rate_field, msgid in STREAMS:
        if msgid in unavailable:
            continue
        hz = getattr(telemetry, rate_field)
        iv = 0 if hz <= 0 else int(round(1e6 / hz))
        if msgid != d.MAVLINK_MSG_ID_HIGHRES_IMU:  # the IMU alone goes above the control rate
            iv = max(period_us, iv)
        out[msgid] = Stream(iv, iv)
    return out


class Telemetry:
    """Builds the messages of the vehicle's current state and sends them on ``links`` when due."""

    def __init__(self, vehicle, links):
        self.vehicle = vehicle
        self.links = links
        self.period_us = vehicle.period_us
        self._hb_key: tuple | None = None
        self._last_heartbeat_wall = -math.inf
        self._esc_info_counter = 0
        self._msg_cache: dict[int, object] = {}
        self._cache_t_us = -1
        self._imu_sent_us = -1  # time_usec of the last IMU sample between ticks sent

    # ---- schedule -----------------------------------------------------------------------

    def publish(self, force_all: bool = False) -> None:
        """Send every stream that is due at the current sim time (all of them if ``force_all``)."""
        v = self.vehicle
        t = v.t_us
        hb_key = (v.armed, v.mode)
        if hb_key != self._hb_key and not force_all:
            # a HEARTBEAT at once when the armed state or the mode changes, so a companion
            # that asked for OFFBOARD sees it within a sample, not within a second
            self._hb_key = hb_key
            for link in self.links:
                link.send(self.build(d.MAVLINK_MSG_ID_HEARTBEAT))
        self.send_esc_info_on_change(force_all)
        if not force_all and v.imu_samples and v.imu_samples[-1].t_us > self._imu_sent_us:
            # HIGHRES_IMU above the control rate: the IMU instants of the period just stepped,
            # in time order, before everything stamped with the tick's time; the tick's own
            # HIGHRES_IMU still goes last and closes the sample
            self._imu_sent_us = v.imu_samples[-1].t_us
            msgs = [imu_instant(v, m) for m in v.imu_samples]
            for link in self.links:
                st = link.streams.get(d.MAVLINK_MSG_ID_HIGHRES_IMU)
                if st is not None and 0 < st.interval_us < self.period_us:
                    for m in msgs:
                        link.send(m)
        for link in self.links:
            for msgid, st in link.streams.items():
                if st.interval_us <= 0:
                    continue
                if force_all:
                    link.send(self.build(msgid))
                    continue
                if t >= st.next_due_us:
                    link.send(self.build(msgid))
                    st.next_due_us += st.interval_us
                    if st.next_due_us <= t:
                        st.next_due_us = t + st.interval_us
                    if msgid == d.MAVLINK_MSG_ID_HEARTBEAT:
                        self._last_heartbeat_wall = time.monotonic()
        if force_all:
            self._last_heartbeat_wall = time.monotonic()

    def send_esc_info_on_change(self, force_all: bool = False) -> None:
        """ESC_INFO at once when what the ESC telemetry reports changes (never without it)."""
        v = self.vehicle
        if not v.esc_changed:
            return
        v.esc_changed = False
        for link in self.links:
            st = link.streams.get(d.MAVLINK_MSG_ID_ESC_INFO)
            if st is not None and (st.interval_us > 0 or force_all):
                link.send(self.build(d.MAVLINK_MSG_ID_ESC_INFO))

    def heartbeat_backstop(self, now: float) -> None:
        """A HEARTBEAT on every link that streams it when none went out for HEARTBEAT_BACKSTOP_S of wall time."""
        if now - self._last_heartbeat_wall >= HEARTBEAT_BACKSTOP_S:
            self._last_heartbeat_wall = now
            for link in self.links:
                if link.streams[d.MAVLINK_MSG_ID_HEARTBEAT].interval_us > 0:
                    link.send(self.build(d.MAVLINK_MSG_ID_HEARTBEAT))

    # ---- encoders -----------------------------------------------------------------------

    def build(self, msgid: int):
        """The message ``msgid`` for the current state (built once per sim time, shared by the links)."""
        v = self.vehicle
        if self._cache_t_us != v.t_us:
            self._cache_t_us = v.t_us
            self._msg_cache.clear()
        if msgid in UNCACHED:
            return self._make(msgid)
        m = self._msg_cache.get(msgid)
        if m is None:
            m = self._msg_cache[msgid] = self._make(msgid)
        return m

    def _make(self, msgid: int):
        v = self.vehicle
        if msgid == d.MAVLINK_MSG_ID_ESC_INFO:
            self._esc_info_counter = (self._esc_info_counter + 1) % 65536
            return esc_info(v, self._esc_info_counter)
        if msgid == d.MAVLINK_MSG_ID_SYS_STATUS:
            return sys_status(v, errors=min(65535, sum(link.stats.bad for link in self.links)))
        encoder = ENCODERS.get(msgid)
        if encoder is None:
            raise KeyError(msgid)
        return encoder(v)


def highres_imu(v):
    s = v.sample
    fx, fy, fz = s.specific_force_frd_m_s2
    ox, oy, oz = s.gyro_frd_rad_s or s.omega_frd_rad_s
    mx, my, mz = v.magnetic_field_frd_gauss()
    alt = v.cfg.vehicle.origin_alt_amsl_m - s.pos_ned_m[2]
    pressure_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
    return d.MAVLink_highres_imu_message(
        v.t_us, fx, fy, fz, ox, oy, oz, mx, my, mz, pressure_hpa, 0.0, alt, v.cfg.esc.temperature_degc, 0x1FFF, 0
    )


def imu_instant(v, m):
    """HIGHRES_IMU for an IMU instant between ticks (:class:`sitl.vehicle.core.ImuSample`), as the
    tick's: the magnetometer from the true attitude there, the baro from the true height."""
    fx, fy, fz = m.specific_force_frd_m_s2
    ox, oy, oz = m.gyro_frd_rad_s
    mx, my, mz = v.magnetic_field_frd_gauss(m.quat_wxyz)
    alt = v.cfg.vehicle.origin_alt_amsl_m - m.pos_down_m
    pressure_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
    return d.MAVLink_highres_imu_message(
        m.t_us, fx, fy, fz, ox, oy, oz, mx, my, mz, pressure_hpa, 0.0, alt, v.cfg.esc.temperature_degc, 0x1FFF, 0
    )


def attitude_quaternion(v):
    s = v.sample
    q = s.quat_wxyz
    ox, oy, oz = s.omega_frd_rad_s
    return d.MAVLink_attitude_quaternion_message(v.t_us // 1000, q[0], q[1], q[2], q[3], ox, oy, oz, (0.0, 0.0, 0.0, 0.0))


def attitude(v):
    s = v.sample
    roll, pitch, yaw = euler(s.quat_wxyz)
    ox, oy, oz = s.omega_frd_rad_s
    return d.MAVLink_attitude_message(v.t_us // 1000, roll, pitch, yaw, ox, oy, oz)


def local_position_ned(v):
    p, vv = v.sample.pos_ned_m, v.sample.vel_ned_m_s
    return d.MAVLink_local_position_ned_message(v.t_us // 1000, p[0], p[1], p[2], vv[0], vv[1], vv[2])


def esc_status(v):
    return d.MAVLink_esc_status_message(0, v.t_us, list(v.esc_rpm), list(v.esc_voltage_v), list(v.esc_current_a))


def esc_info(v, counter: int):
    temp = int(round(v.cfg.esc.temperature_degc * 100))
    return d.MAVLink_esc_info_message(
        0,
        v.t_us,
        counter,
        4,
        d.ESC_CONNECTION_TYPE_DSHOT,
        v.esc_online,
        list(v.esc_failure_flags),
        list(v.esc_error_count),
        [temp] * 4,
    )


def global_position_int(v):
    s = v.sample
    p, vv = s.pos_ned_m, s.vel_ned_m_s
    lat, lon, alt = v.geodetic(p)
    rel = v.home_ned_m[2] - p[2]
    hdg = int(round(math.degrees(euler(s.quat_wxyz)[2]) * 100)) % 36000
    return d.MAVLink_global_position_int_message(
        v.t_us // 1000,
        clamp_int(lat * 1e7, 32),
        clamp_int(lon * 1e7, 32),
        clamp_int(alt * 1000, 32),
        clamp_int(rel * 1000, 32),
        clamp_int(vv[0] * 100, 16),
        clamp_int(vv[1] * 100, 16),
        clamp_int(vv[2] * 100, 16),
        hdg,
    )


def gps_raw_int(v):
    """GPS_RAW_INT: a 3D fix at the (noisy) estimated position, as PX4 SITL's simulated GPS
    reports it, so MAVSDK's health checks and QGC see a fix."""
    s = v.sample
    lat, lon, alt = v.geodetic(s.pos_ned_m)
    vn, ve, vd = s.vel_ned_m_s
    ground_speed = math.hypot(vn, ve)
    cog = int(round(math.degrees(math.atan2(ve, vn)) * 100)) % 36000 if ground_speed > 0.1 else 65535
    return d.MAVLink_gps_raw_int_message(
        v.t_us, d.GPS_FIX_TYPE_3D_FIX, clamp_int(lat * 1e7, 32), clamp_int(lon * 1e7, 32), clamp_int(alt * 1000, 32),
        GPS_EPH_CM, GPS_EPV_CM, clamp_int(ground_speed * 100, 16) & 0xFFFF, cog, GPS_SATELLITES,
    )  # fmt: skip


def actuator_output_status(v):
    act = list(v.cmd_frac) + [0.0] * 28
    return d.MAVLink_actuator_output_status_message(v.t_us, 0b1111, act)


def heartbeat(v):
    main, sub = PX4_MODE[v.mode]
    base = d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | d.MAV_MODE_FLAG_STABILIZE_ENABLED | d.MAV_MODE_FLAG_GUIDED_ENABLED
    if main == PX4_MAIN_MODE["AUTO"]:
        base |= d.MAV_MODE_FLAG_AUTO_ENABLED
    if v.armed:
        base |= d.MAV_MODE_FLAG_SAFETY_ARMED
    if v.armed and v.known_failed_motors:
        status = d.MAV_STATE_CRITICAL
    else:
        status = d.MAV_STATE_ACTIVE if v.armed else d.MAV_STATE_STANDBY
    return d.MAVLink_heartbeat_message(d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_PX4, base, px4_custom_mode(main, sub), status, 3)


def sys_status(v, errors: int):
    """SYS_STATUS; ``errors``: the frames the links dropped (its ``errors_comm``)."""
    health = SENSORS
    if v.known_failed_motors:  # what the ESC telemetry tells the autopilot
        health &= ~(d.MAV_SYS_STATUS_PREARM_CHECK | d.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
    current_ca = clamp_int(sum(v.esc_current_a) * 100, 16)
    return d.MAVLink_sys_status_message(
        SENSORS, SENSORS, health, 100, int(v.cfg.esc.battery_voltage_v * 1000), current_ca, 100, 0, errors, 0, 0, 0, 0
    )


def extended_sys_state(v):
    return d.MAVLink_extended_sys_state_message(d.MAV_VTOL_STATE_UNDEFINED, LANDED_STATE[v.landed_state])


def home_position(v):
    h = v.home_ned_m
    lat, lon, alt = v.geodetic(h)
    return d.MAVLink_home_position_message(
        clamp_int(lat * 1e7, 32),
        clamp_int(lon * 1e7, 32),
        clamp_int(alt * 1000, 32),
        h[0],
        h[1],
        h[2],
        (1.0, 0.0, 0.0, 0.0),
        0.0,
        0.0,
        0.0,
        v.t_us,
    )


def autopilot_version(_v):
    return d.MAVLink_autopilot_version_message(
        CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5349544C, [0] * 18
    )


# message id -> encoder of the vehicle's state (ESC_INFO and SYS_STATUS need more: Telemetry._make)
ENCODERS = {
    d.MAVLINK_MSG_ID_GPS_RAW_INT: gps_raw_int,
    d.MAVLINK_MSG_ID_HIGHRES_IMU: highres_imu,
    d.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: attitude_quaternion,
    d.MAVLINK_MSG_ID_ATTITUDE: attitude,
    d.MAVLINK_MSG_ID_LOCAL_POSITION_NED: local_position_ned,
    d.MAVLINK_MSG_ID_ESC_STATUS: esc_status,
    d.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: global_position_int,
    d.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: actuator_output_status,
    d.MAVLINK_MSG_ID_HEARTBEAT: heartbeat,
    d.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: extended_sys_state,
    d.MAVLINK_MSG_ID_HOME_POSITION: home_position,
    d.MAVLINK_MSG_ID_AUTOPILOT_VERSION: autopilot_version,
}


def clamp_int(v: float, bits: int) -> int:
    lo, hi = -(2 ** (bits - 1)), 2 ** (bits - 1) - 1
    if not math.isfinite(v):
        return 0
    return max(lo, min(hi, int(round(v))))


def euler(q) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw
