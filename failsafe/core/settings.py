"""The daemon's configuration (``failsafe/data/failsafe.toml``), loaded strictly.

Paths inside the file are relative to it.  Every value has a unit; the file says
where each comes from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from failsafe.control.controllers import REGISTRY
from failsafe.model.resources import resolve
from failsafe.model.specs import ConfigError, load_with_base_dir, spec


@dataclass(frozen=True)
class LinkSettings:
    listen_host: str = spec()
    listen_port: int = spec(ge=1, le=65535)
    system_id: int = spec(ge=1, le=255)
    component_id: int = spec(ge=1, le=255)
    vehicle_system_id: int = spec(ge=1, le=255)
    vehicle_component_id: int = spec(ge=1, le=255)
    heartbeat_hz: float = spec(gt=0.0, le=10.0, unit="Hz")
    lockstep: bool = spec()
    signing_key_hex: str = spec(default="")
    autopilot: str = spec(choices=("auto", "px4", "ardupilot", "px4-dds"), default="auto")

    def _validate(self, source: str, prefix: str) -> None:
        k = self.signing_key_hex
        ok = k == "" or (len(k) == 64 and all(c in "0123456789abcdefABCDEF" for c in k))
        if not ok:
            raise ConfigError(
                source,
                prefix + "signing_key_hex",
                "<hidden>",
                "empty (signing off) or 64 hex digits (a 32-byte key)",
                "is not a key",
            )

    @property
    def signing_key(self) -> bytes | None:
        return bytes.fromhex(self.signing_key_hex) if self.signing_key_hex else None


@dataclass(frozen=True)
class ModelDetectionSettings:
    """The model-based detector (failsafe/core/model_detector.py): IMU against the airframe model."""

    enabled: bool = spec(default=True)
    angular_accel_sd_rad_s2: float = spec(gt=0.0, le=1e4, unit="rad/s^2", default=10.0)
    yaw_accel_sd_rad_s2: float = spec(gt=0.0, le=1e4, unit="rad/s^2", default=40.0)
    specific_force_sd_m_s2: float = spec(gt=0.0, le=100.0, unit="m/s^2", default=0.5)
    cusum_drift: float = spec(gt=0.0, le=1.0, default=0.3)
    cusum_threshold_s: float = spec(gt=0.0, le=1.0, unit="s", default=0.003)
    baseline_time_constant_s: float = spec(gt=0.0, le=60.0, unit="s", default=0.5)
    min_thrust_fraction: float = spec(ge=0.0, le=2.0, default=0.3)
    command_delay_s: float = spec(ge=-0.1, le=0.5, unit="s", default=0.0)
    max_sample_gap_s: float = spec(gt=0.0, le=1.0, unit="s", default=0.05)
    # below this height above the ground (planning.ground_down_m) a model detection is ignored: the ground's
    # reaction on the gear at lift-off and touchdown is not in the model (0: judged at any height)
    min_height_m: float = spec(ge=0.0, le=100.0, unit="m", default=0.0)
    # degraded, not failed: a motor whose thrust, held against its command, stays this much short (fraction of its
    # predicted thrust) for degraded_hold_s, with the residual baseline explained by that motor alone to at least
    # degraded_explained, is reported (a warning), never engaged on (0: off)
    degraded_fraction: float = spec(ge=0.0, le=1.0, default=0.1)
    degraded_hold_s: float = spec(gt=0.0, le=60.0, unit="s", default=2.0)
    degraded_explained: float = spec(gt=0.0, le=1.0, default=0.8)
    # once engaged, the pair monitor: the same model held against the daemon's own birotor commands; a motor of the
    # flying pair short of more than this fraction of its own predicted thrust accumulates, to
    # second_failure_threshold_s (0: no pair monitor; then a second failure is reported by the ESC evidence alone and
    # never confirmed)
    second_failure_drift: float = spec(gt=0.0, le=1.0, default=0.7)
    second_failure_threshold_s: float = spec(ge=0.0, le=1.0, unit="s", default=0.01)


@dataclass(frozen=True)
class ReflexSettings:
    """ArduPilot only: the Lua script's own detector (failsafe/data/ardupilot/birotor_failsafe.lua, BRF_RFX_*).  The
    daemon sets the script's parameters from its airframe and these values; the script then judges ArduPilot's
    outputs against the IMU at the autopilot's loop rate and stops the lost motor's pair itself, without the link."""

    enabled: bool = spec(default=False)
    cusum_threshold_s: float = spec(ge=0.0001, le=0.1, unit="s", default=0.0005)
    cusum_drift: float = spec(ge=0.05, le=1.0, default=0.3)
    hold_s: float = spec(ge=0.02, le=2.0, unit="s", default=0.2)


@dataclass(frozen=True)
class DetectionSettings:
    flag_persistence: int = spec(ge=1, le=100)
    rpm_persistence: int = spec(ge=1, le=1000)
    rpm_low_fraction: float = spec(gt=0.0, lt=1.0)
    rpm_high_fraction: float = spec(gt=1.0, le=10.0)
    rpm_min_command: float = spec(ge=0.0, le=1.0)
    output_scale: str = spec(choices=("fraction", "pwm"))
    pwm_min_us: float = spec(ge=0.0, le=3000.0, unit="us")
    pwm_max_us: float = spec(ge=0.0, le=3000.0, unit="us")
    statustext: bool = spec()
    # the rpm is compared with the lag-filtered command over this window, so the output
    # and ESC-telemetry latencies cannot make a healthy transient look like a failure
    rpm_window_s: float = spec(ge=0.0, le=1.0, unit="s", default=0.05)
    model: ModelDetectionSettings = spec(default=ModelDetectionSettings())
    reflex: ReflexSettings = spec(default=ReflexSettings())

    def _validate(self, source: str, prefix: str) -> None:
        if self.pwm_max_us <= self.pwm_min_us:
            raise ConfigError(
                source, prefix + "pwm_max_us", self.pwm_max_us, f"> pwm_min_us = {self.pwm_min_us}", "is not above the minimum"
            )


@dataclass(frozen=True)
class TelemetrySettings:
    stale_after_s: float = spec(gt=0.0, le=5.0, unit="s")
    max_sample_skew_s: float = spec(ge=0.0, le=1.0, unit="s")
    max_position_m: float = spec(gt=0.0, le=1e6, unit="m")
    max_speed_m_s: float = spec(gt=0.0, le=1e3, unit="m/s")
    max_rate_rad_s: float = spec(gt=0.0, le=1e3, unit="rad/s")
    max_time_jump_s: float = spec(gt=0.0, le=60.0, unit="s")
    resync_samples: int = spec(ge=2, le=1000)
    resync_silence_s: float = spec(gt=0.0, le=10.0, unit="s")
    predict_max_s: float = spec(ge=0.0, le=1.0, unit="s", default=0.05)
    # with control.predict_state: a telemetry gap is flown on the model's prediction this long
    # (attitude control kept), then the safe descent thrust as without it
    model_predict_max_s: float = spec(ge=0.0, le=5.0, unit="s", default=0.05)


@dataclass(frozen=True)
class PlanningSettings:
    path: str = spec(choices=("line", "semicircle"))
    site: str = spec(choices=("below", "offset", "fixed"))
    site_ne_m: tuple[float, ...] = spec(length=2, ge=-1e5, le=1e5, unit="m")
    offset_ne_m: tuple[float, ...] = spec(length=2, ge=-1e4, le=1e4, unit="m")
    ground_down_m: float = spec(ge=-1e4, le=1e4, unit="m")
    approach_height_m: float = spec(ge=0.0, le=100.0, unit="m")
    duration_s: float = spec(ge=0.0, le=600.0, unit="s")
    descent_duration_s: float = spec(ge=0.0, le=600.0, unit="s")
    hold_s: float = spec(ge=0.0, le=600.0, unit="s")
    via_direction_ned: tuple[float, ...] = spec(length=3, ge=-1.0, le=1.0)
    max_speed_m_s: float = spec(gt=0.0, le=20.0, unit="m/s")
    max_descent_rate_m_s: float = spec(gt=0.0, le=10.0, unit="m/s")
    max_acceleration_m_s2: float = spec(gt=0.0, le=20.0, unit="m/s^2")
    touchdown_speed_m_s: float = spec(gt=0.0, le=2.0, unit="m/s")
    touchdown_overshoot_m: float = spec(ge=0.0, le=2.0, unit="m")
    max_braking_acceleration_m_s2: float = spec(gt=0.0, le=20.0, unit="m/s^2", default=1.5)
    # a vehicle this far from its plan's setpoint (one that cannot follow it: a plant heavier than its file, the
    # thrust saturated) is planned again from where it is, at most once per replan_interval_s; 0: never
    replan_error_m: float = spec(ge=0.0, le=100.0, unit="m", default=3.0)
    replan_interval_s: float = spec(ge=0.0, le=60.0, unit="s", default=1.0)


@dataclass(frozen=True)
class ControlSettings:
    controller: str = spec(choices=tuple(sorted(REGISTRY)))
    gains: str = spec()
    rate_hz: float = spec(ge=10.0, le=500.0, unit="Hz")
    safe_descent_thrust_fraction: float = spec(gt=0.5, lt=1.0)
    # the loop's delay the controller is designed for: estimator + downlink age of a sample,
    # uplink, the autopilot's output period and the ESC; it must be right within ~20 ms either
    # way (docs/results.md, "The controllers")
    loop_delay_s: float = spec(ge=0.0, le=0.2, unit="s", default=0.02)
    # online check of that delay (not in lockstep): TIMESYNC round trips every probe period;
    # the loop needs one-way + sample_age_s + output_period_s (the parts the link cannot see)
    link_probe_period_s: float = spec(ge=0.0, le=60.0, unit="s", default=1.0)
    sample_age_s: float = spec(ge=0.0, le=0.1, unit="s", default=0.01)
    output_period_s: float = spec(ge=0.0, le=0.1, unit="s", default=0.01)
    # predict each sample's state to when its command acts (failsafe/core/prediction.py) with the airframe's
    # model and the commands in flight, and design the controllers for no delay; then the loop
    # delay is the prediction's horizon (measured online: the whole round trip + age + output)
    predict_state: bool = spec(default=False)
    # with predict_state, the reduced-attitude LQR's torque weight r_torque is multiplied by this: a
    # softer loop, as the prediction's residual error under jitter is about one output tick
    predict_r_torque_scale: float = spec(ge=1.0, le=1e4, default=1.0)
    arrival_window: int = spec(ge=1, le=10000, default=200)  # samples whose arrival lag gives the nominal one


@dataclass(frozen=True)
class EngageSettings:
    mode_retry_s: float = spec(gt=0.0, le=10.0, unit="s")
    mode_retries: int = spec(ge=1, le=1000)
    request_datagrams: int = spec(ge=1, le=5, default=2)
    # after a COMMAND_ACK confirmed the mode, a HEARTBEAT still showing the old one this soon is PX4's older state,
    # not the pilot leaving: asked again, not handed back (until a HEARTBEAT has shown the companion's mode)
    ack_heartbeat_grace_s: float = spec(default=1.5, ge=0.0, le=10.0, unit="s")
    # after the pair monitor reported a second failure on the flying pair, a thrust axis tilted beyond this confirms
    # that the vehicle cannot be flown (as does a report of the same motor by another source): control goes back to
    # the autopilot.  The tilt alone confirms nothing: a hard capture passes it on a vehicle it lands
    unflyable_tilt_deg: float = spec(default=90.0, ge=45.0, le=180.0, unit="deg")


@dataclass(frozen=True)
class TouchdownSettings:
    landed_speed_m_s: float = spec(gt=0.0, le=1.0, unit="m/s")
    landed_hold_s: float = spec(ge=0.0, le=5.0, unit="s")
    ramp_s: float = spec(ge=0.0, le=10.0, unit="s")
    # at contact height this long, whatever the measured vertical speed, is a touchdown too (0: off): for an
    # estimator whose vertical speed is unreliable on the ground (PX4's EKF2 after the spin)
    contact_hold_s: float = spec(default=0.0, ge=0.0, le=5.0, unit="s")
    # the spin stopping near the ground is a touchdown too (0: off): ground friction brakes the birotor's spin
    # within ~0.2 s, and without the spin the pair has no roll/pitch authority left; below spin_stop_fraction
    # of the highest spin rate seen since the descent began, within spin_stop_height_m of contact height
    spin_stop_fraction: float = spec(default=0.0, ge=0.0, lt=1.0)
    spin_stop_height_m: float = spec(default=0.3, gt=0.0, le=2.0, unit="m")


@dataclass(frozen=True)
class ShutdownSettings:
    finish_landing_max_s: float = spec(ge=0.0, le=3600.0, unit="s")


@dataclass(frozen=True)
class ResumeSettings:
    state_file: str = spec()
    max_age_s: float = spec(gt=0.0, le=60.0, unit="s")
    bridge_thrust_fraction: float = spec(gt=0.5, le=1.2)


@dataclass(frozen=True)
class Px4DdsSettings:
    """The px4-dds adapter's DDS side (failsafe/adapters/px4_dds.py); only read with link.autopilot = "px4-dds"."""

    domain_id: int = spec(ge=0, le=232)  # PX4's UXRCE_DDS_DOM_ID (ROS_DOMAIN_ID in SITL)
    namespace: str = spec()  # "" = rt/fmu/...; "px4_N" for PX4 SITL instance N (uxrce_dds_client -n)
    thr_mdl_fac: float = spec(ge=0.0, le=1.0)  # the vehicle's THR_MDL_FAC
    offboard_rate_hz: float = spec(gt=2.0, le=1000.0, unit="Hz")
    loopback_only: bool = spec()  # Cyclone on lo with unicast discovery of 127.0.0.1 (agent on the companion)
    # the attitude the birotor loop flies on while engaged: PX4's own (ATTITUDE_QUATERNION), or its HIGHRES_IMU
    # gyros integrated from PX4's attitude at the engagement (failsafe/core/gyro_attitude.py)
    engaged_attitude: str = spec(default="autopilot", choices=("autopilot", "gyro"))
    gyro_max_gap_s: float = spec(default=0.05, gt=0.0, le=0.5, unit="s")  # a longer HIGHRES_IMU gap ends the gyro attitude
    # EKF2_DELAY_MAX check at start: the birotor's spin rate times PX4's delay horizon above this phase is warned about
    spin_rate_rad_s: float = spec(default=9.0, gt=0.0, le=100.0, unit="rad/s")
    max_predictor_phase_rad: float = spec(default=1.0, gt=0.0, le=math.pi, unit="rad")


@dataclass(frozen=True)
class LogSettings:
    tlog_dir: str = spec()
    format: str = spec(choices=("text", "json"))


@dataclass(frozen=True)
class LearningSettings:
    """What the daemon learns while it monitors (failsafe/core/learning.py): the hover thrust against the file."""

    enabled: bool = spec(default=True)
    hover_thrust_prior_sd: float = spec(gt=0.0, le=1.0, default=0.2)
    hover_thrust_process_sd_per_sqrt_s: float = spec(ge=0.0, le=1.0, unit="1/sqrt(s)", default=0.002)
    specific_force_sd_m_s2: float = spec(gt=0.0, le=100.0, unit="m/s^2", default=1.0)
    min_specific_force_m_s2: float = spec(ge=0.0, le=30.0, unit="m/s^2", default=4.0)
    max_horizontal_speed_m_s: float = spec(ge=0.0, le=50.0, unit="m/s", default=3.0)
    gate_sd: float = spec(gt=0.0, le=100.0, default=5.0)
    min_judged_s: float = spec(ge=0.0, le=600.0, unit="s", default=5.0)
    redesign_sd: float = spec(ge=0.0, le=100.0, default=3.0)
    redesign_min_change: float = spec(ge=0.0, le=1.0, default=0.01)
    scale_range: tuple[float, ...] = spec(length=2, gt=0.1, le=10.0, default=(0.7, 1.3))
    warn_fraction: float = spec(ge=0.0, le=1.0, default=0.10)

    def _validate(self, source: str, prefix: str) -> None:
        lo, hi = self.scale_range
        if not lo < 1.0 < hi:
            raise ConfigError(
                source, prefix + "scale_range", list(self.scale_range), "[lo, hi] with lo < 1 < hi", "does not hold 1"
            )


@dataclass(frozen=True)
class FailsafeSettings:
    airframe: str = spec()
    link: LinkSettings = spec()
    detection: DetectionSettings = spec()
    telemetry: TelemetrySettings = spec()
    planning: PlanningSettings = spec()
    control: ControlSettings = spec()
    engage: EngageSettings = spec()
    touchdown: TouchdownSettings = spec()
    shutdown: ShutdownSettings = spec()
    resume: ResumeSettings = spec()
    log: LogSettings = spec()
    learning: LearningSettings = spec(default=LearningSettings())
    px4_dds: Px4DdsSettings | None = spec(default=None)
    base_dir: str = spec(default=".")

    def path(self, rel: str) -> Path:
        return resolve(rel, self.base_dir)


def load_settings(path: str | Path) -> FailsafeSettings:
    s = load_with_base_dir(FailsafeSettings, path)
    if s.planning.path == "semicircle" and not any(s.planning.via_direction_ned):
        raise ConfigError(
            str(path), "planning.via_direction_ned", s.planning.via_direction_ned, "a non-zero direction", "is zero"
        )
    return s
