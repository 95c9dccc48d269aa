"""The px4_msgs types the PX4 DDS transport needs, as Cyclone DDS IDL dataclasses.

Field order and types are PX4 v1.16.1's ``msg/*.msg`` (PX4/px4_msgs tag ``v1.16.1``, commit
392e831c1f659429ca83902e66820d7094591410); the DDS type names are what the uXRCE-DDS agent registers,
``px4_msgs::msg::dds_::<Type>_``.  Topic names (:data:`TOPICS`) are checked against the real PX4's
list through the agent by ``tests/test_px4_sitl.py``: in v1.16 a message with ``MESSAGE_VERSION`` > 0
gets a ``_v<N>`` suffix (``vehicle_status_v1``); version-0 messages have none.
"""

from dataclasses import dataclass

from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float32, float64, int8, int32, uint8, uint16, uint32, uint64


@dataclass
class OffboardControlMode(IdlStruct, typename="px4_msgs::msg::dds_::OffboardControlMode_"):
    timestamp: uint64
    position: bool
    velocity: bool
    acceleration: bool
    attitude: bool
    body_rate: bool
    thrust_and_torque: bool
    direct_actuator: bool


@dataclass
class ActuatorMotors(IdlStruct, typename="px4_msgs::msg::dds_::ActuatorMotors_"):
    timestamp: uint64
    timestamp_sample: uint64
    reversible_flags: uint16
    control: array[float32, 12]  # -1..1 (reversible) or 0..1; NaN = motor stopped (disarmed value)


@dataclass
class VehicleCommand(IdlStruct, typename="px4_msgs::msg::dds_::VehicleCommand_"):
    timestamp: uint64
    param1: float32
    param2: float32
    param3: float32
    param4: float32
    param5: float64
    param6: float64
    param7: float32
    command: uint32
    target_system: uint8
    target_component: uint8
    source_system: uint8
    source_component: uint16
    confirmation: uint8
    from_external: bool


@dataclass
class VehicleOdometry(IdlStruct, typename="px4_msgs::msg::dds_::VehicleOdometry_"):
    timestamp: uint64
    timestamp_sample: uint64
    pose_frame: uint8  # 1 = NED, 2 = FRD
    position: array[float32, 3]
    q: array[float32, 4]  # w, x, y, z: FRD body to the pose frame
    velocity_frame: uint8  # 1 = NED, 2 = FRD, 3 = body FRD
    velocity: array[float32, 3]
    angular_velocity: array[float32, 3]  # rad/s, body FRD
    position_variance: array[float32, 3]
    orientation_variance: array[float32, 3]
    velocity_variance: array[float32, 3]
    reset_counter: uint8
    quality: int8


@dataclass
class VehicleAttitude(IdlStruct, typename="px4_msgs::msg::dds_::VehicleAttitude_"):
    timestamp: uint64
    timestamp_sample: uint64
    q: array[float32, 4]  # w, x, y, z: FRD body to NED
    delta_q_reset: array[float32, 4]
    quat_reset_counter: uint8


@dataclass
class VehicleStatus(IdlStruct, typename="px4_msgs::msg::dds_::VehicleStatus_"):
    timestamp: uint64
    armed_time: uint64
    takeoff_time: uint64
    arming_state: uint8  # 1 = disarmed, 2 = armed
    latest_arming_reason: uint8
    latest_disarming_reason: uint8
    nav_state_timestamp: uint64
    nav_state_user_intention: uint8
    nav_state: uint8  # 14 = OFFBOARD
    executor_in_charge: uint8
    valid_nav_states_mask: uint32
    can_set_nav_states_mask: uint32
    failure_detector_status: uint16
    hil_state: uint8
    vehicle_type: uint8
    failsafe: bool
    failsafe_and_user_took_over: bool
    failsafe_defer_state: uint8
    gcs_connection_lost: bool
    gcs_connection_lost_counter: uint8
    high_latency_data_link_lost: bool
    is_vtol: bool
    is_vtol_tailsitter: bool
    in_transition_mode: bool
    in_transition_to_fw: bool
    system_type: uint8
    system_id: uint8
    component_id: uint8
    safety_button_available: bool
    safety_off: bool
    power_input_valid: bool
    usb_connected: bool
    open_drone_id_system_present: bool
    open_drone_id_system_healthy: bool
    parachute_system_present: bool
    parachute_system_healthy: bool
    rc_calibration_in_progress: bool
    calibration_enabled: bool
    pre_flight_checks_pass: bool


@dataclass
class EscReport(IdlStruct, typename="px4_msgs::msg::dds_::EscReport_"):
    timestamp: uint64
    esc_errorcount: uint32
    esc_rpm: int32
    esc_voltage: float32
    esc_current: float32
    esc_temperature: float32
    esc_address: uint8
    esc_cmdcount: uint8
    esc_state: uint8
    actuator_function: uint8
    failures: uint16
    esc_power: int8


@dataclass
class EscStatus(IdlStruct, typename="px4_msgs::msg::dds_::EscStatus_"):
    timestamp: uint64
    counter: uint16
    esc_count: uint8
    esc_connectiontype: uint8
    esc_online_flags: uint8
    esc_armed_flags: uint8
    esc: array[EscReport, 8]


@dataclass
class VehicleCommandAck(IdlStruct, typename="px4_msgs::msg::dds_::VehicleCommandAck_"):
    timestamp: uint64
    command: uint32
    result: uint8  # 0 = accepted
    result_param1: uint8
    result_param2: int32
    target_system: uint8
    target_component: uint16
    from_external: bool


# topic (without the rt/<namespace>/fmu/{in,out}/ prefix) -> type
TOPICS_IN = {
    "offboard_control_mode": OffboardControlMode,
    "actuator_motors": ActuatorMotors,
    "vehicle_command": VehicleCommand,
}
TOPICS_OUT = {
    "vehicle_odometry": VehicleOdometry,
    "vehicle_attitude": VehicleAttitude,
    "vehicle_status_v1": VehicleStatus,
    "vehicle_command_ack": VehicleCommandAck,
    "esc_status": EscStatus,  # not in PX4 v1.16.1's default dds_topics.yaml: read if PX4 publishes it
}
NAV_STATE_OFFBOARD = 14
ARMING_STATE_ARMED = 2
