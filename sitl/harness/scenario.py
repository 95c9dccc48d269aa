"""Scenario files: what to fly, from which start, under which failure and noise.

A scenario is a TOML file loaded strictly into :class:`Scenario`.  Paths inside it
(the airframe, the controller gains directory) are relative to the file.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

from failsafe.control.controllers import REGISTRY, load_gains
from failsafe.control.planner import Arc, Hold, Line, Plan, Septic
from failsafe.core.landing import plan_landing
from failsafe.core.settings import load_settings
from failsafe.model.airframe import Airframe, load_airframe
from failsafe.model.resources import data_file, resolve
from failsafe.model.specs import ConfigError, load_with_base_dir, spec
from sitl.harness.relay import Impairment
from sitl.model.mismatch import Mismatch
from sitl.model.physics import GYROSCOPICS
from sitl.model.sensors import StateNoise
from sitl.model.wind import WindConfig

NO_IMPAIRMENT = Impairment()

DAEMON_CONFIG = data_file("failsafe", "failsafe.toml")


REACTIONS = ("autopilot", "hold")  # who flies the reaction delay: the vehicle's autopilot, or the rotors held


@dataclass(frozen=True)
class StartSpec:
    """Initial state; in the air with the birotor already engaged, as the paper's cases."""

    pos_ned_m: tuple[float, ...] = spec(length=3, ge=-1e4, le=1e4, unit="m")
    vel_ned_m_s: tuple[float, ...] = spec(length=3, ge=-100.0, le=100.0, unit="m/s", default=(0.0, 0.0, 0.0))
    euler_deg: tuple[float, ...] = spec(length=3, ge=-180.0, le=180.0, unit="deg", default=(0.0, 0.0, 0.0))
    omega_frd_rad_s: tuple[float, ...] = spec(length=3, ge=-100.0, le=100.0, unit="rad/s", default=(0.0, 0.0, 0.0))
    # Failure transient: before the birotor engages, the failed motor is dead and the
    # other three hold their quad hover command for this long (0 = engaged at t = 0).
    reaction_delay_s: float = spec(ge=0.0, le=1.0, unit="s", default=0.0)
    # who flies during the reaction delay: the vehicle's own healthy-quad autopilot (holding
    # position, unaware of the dead motor, as the loopback SITL's does; gains from
    # sitl/data/sitl.toml [autopilot]) or nobody ("hold": three motors keep the quad hover command)
    reaction: str = spec(choices=REACTIONS, default="autopilot")
    # how the motor fails (with reaction_delay_s > 0): "propeller_loss" takes its thrust at
    # once (the rotor starts stopped, as before); "motor_off" lets it coast down from the
    # quad hover speed with the plant's spin-down constant (the ESC stops driving it)
    failure_kind: str = spec(choices=("propeller_loss", "motor_off"), default="propeller_loss")
    # a double failure offline: this motor stops too (its rotor spins down with the plant's lag), second_failure_at_s
    # of sim time after the start; offline only the failed motor's opposite (the birotor stops it anyway: the landing
    # must not notice), a flying-pair motor is the daemon's to judge (loopback's second_failed_motor)
    second_failed_motor: int | None = spec(ge=1, le=4, default=None)
    second_failure_at_s: float = spec(ge=0.0, le=3600.0, unit="s sim", default=0.0)


@dataclass(frozen=True)
class SegmentSpec:
    """One plan segment: ``line`` to ``to_ned_m``, ``semicircle`` to ``to_ned_m`` bulging
    towards ``via_direction_ned``, ``hold`` where the previous one ended, or ``septic``
    from the start's velocity to rest at ``to_ned_m`` (first segment only)."""

    kind: str = spec(choices=("line", "semicircle", "hold", "septic"))
    duration_s: float = spec(gt=0.0, le=3600.0, unit="s")
    to_ned_m: tuple[float, ...] | None = spec(length=3, ge=-1e4, le=1e4, unit="m", default=None)
    via_direction_ned: tuple[float, ...] | None = spec(length=3, ge=-1.0, le=1.0, default=None)


@dataclass(frozen=True)
class TouchdownSpec:
    """After the plan: descend onto the ground at the landing site, then cut the motors."""

    ground_down_m: float = spec(ge=-1e4, le=1e4, unit="m")
    descent_speed_m_s: float = spec(gt=0.0, le=3.0, unit="m/s", default=0.3)
    overshoot_m: float = spec(ge=0.0, le=1.0, unit="m", default=0.1)
    thrust_ramp_s: float = spec(ge=0.0, le=5.0, unit="s", default=0.5)
    settle_s: float = spec(ge=0.0, le=30.0, unit="s", default=1.0)


@dataclass(frozen=True)
class ActuationSpec:
    """The rotors' lag and the loop's delays (offline runs; loopback has the SITL's and the link's own).

    ``measurement_delay_s`` is the age of the state the controller sees (estimator and
    downlink latency), a whole number of control periods; ``command_delay_s`` is the time
    from the command to the rotors (uplink, autopilot output period, ESC), at the physics
    step's resolution.  The controller is designed for ``design_delay_s`` (default: their
    sum, as the daemon is configured for its link).  The motor time constants, when given,
    replace the airframe's for the model and the plant alike (a mismatch goes in [mismatch]).
    """

    motor_time_constant_up_s: float | None = spec(ge=0.0, le=1.0, unit="s", default=None)
    motor_time_constant_down_s: float | None = spec(ge=0.0, le=1.0, unit="s", default=None)
    measurement_delay_s: float = spec(ge=0.0, le=0.5, unit="s", default=0.0)
    command_delay_s: float = spec(ge=0.0, le=0.5, unit="s", default=0.0)
    design_delay_s: float | None = spec(ge=0.0, le=0.5, unit="s", default=None)
    # the link's jitter and loss (seeded from the scenario's seed): each command waits
    # command_delay_s plus a uniform 0..command_jitter_s (in order); a lost sample or
    # command leaves the previous one in force (held)
    command_jitter_s: float = spec(ge=0.0, le=0.5, unit="s", default=0.0)
    loss_fraction: float = spec(ge=0.0, lt=1.0, default=0.0)

    @property
    def loop_delay_s(self) -> float:
        return self.measurement_delay_s + self.command_delay_s if self.design_delay_s is None else self.design_delay_s


@dataclass(frozen=True)
class LinkSpec:
    """``[loopback.link]``: a ``sitl relay`` on the onboard link, between the SITL and the daemon.

    ``to_daemon`` impairs the vehicle's telemetry, ``to_vehicle`` the daemon's overrides
    and commands (keys of :class:`sitl.harness.relay.Impairment`: loss, duplicate, delay_s,
    jitter_s, reorder).  ``blackout_s`` > 0 drops everything going ``blackout_direction``
    (default ``to_daemon``: a telemetry gap) for that long, ``blackout_after_plan_s`` of
    wall time after the daemon's ``planned`` event.
    """

    to_daemon: Impairment = spec(default=NO_IMPAIRMENT)
    to_vehicle: Impairment = spec(default=NO_IMPAIRMENT)
    seed: int = spec(ge=0, le=2**32 - 1, default=0)
    blackout_s: float = spec(ge=0.0, le=600.0, unit="s wall", default=0.0)
    blackout_after_plan_s: float = spec(ge=0.0, le=600.0, unit="s wall", default=1.0)
    blackout_direction: str = spec(choices=("to_daemon", "to_vehicle", "both"), default="to_daemon")


@dataclass(frozen=True)
class LoopbackSpec:
    """How to fly the scenario with the real processes (``sitl scenario FILE`` without --offline).

    ``start = "air"``: the SITL starts in the [start] state with ``failed_motor`` already
    failed, frozen until the daemon registers for lockstep.  ``"ground"``: MAVSDK arms
    and takes off to ``takeoff_altitude_m`` and ``failsafe inject`` fails
    ``failed_motor``: in lockstep at sim time ``inject_at_s`` (the SITL holds its clock
    at 0 until the takeoff command and at ``inject_at_s`` until the injection, so the
    run is reproducible), in real time after ``settle_s`` of settled hover.
    ``failsafe`` and ``sitl`` hold dotted overrides of failsafe/data/failsafe.toml and
    sitl/data/sitl.toml (checked when those load).
    ``link`` puts the impairment relay on the onboard link (:class:`LinkSpec`).
    ``second_failed_motor`` fails too: with an air start at the start (both together), with a ground
    start ``second_inject_after_s`` after the first injection (lockstep: a second hold there).
    """

    start: str = spec(choices=("air", "ground"))
    failure_kind: str = spec(choices=("motor_off", "propeller_loss"), default="motor_off")
    takeoff_altitude_m: float = spec(gt=0.5, le=100.0, unit="m", default=5.0)
    inject_at_s: float = spec(gt=0.0, le=3600.0, unit="s sim", default=10.0)
    settle_s: float = spec(ge=0.0, le=60.0, unit="s wall", default=1.0)
    timeout_s: float = spec(gt=0.0, le=3600.0, unit="s wall", default=300.0)
    failsafe: dict | None = spec(default=None)
    sitl: dict | None = spec(default=None)
    link: LinkSpec | None = spec(default=None)
    second_failed_motor: int | None = spec(ge=1, le=4, default=None)
    second_inject_after_s: float = spec(ge=0.0, le=60.0, unit="s sim", default=0.0)


@dataclass(frozen=True)
class Scenario:
    name: str = spec()
    description: str = spec()
    airframe: str = spec()
    controller: str = spec(choices=tuple(sorted(REGISTRY)))
    controllers_dir: str = spec()
    gyroscopics: str = spec(choices=GYROSCOPICS)
    failed_motor: int = spec(ge=1, le=4)
    control_period_s: float = spec(gt=0.0, le=0.1, unit="s")
    physics_dt_s: float = spec(gt=0.0, le=0.01, unit="s")
    seed: int = spec(ge=0, le=2**32 - 1)
    start: StartSpec = spec()
    touchdown: TouchdownSpec = spec()
    plan: tuple[SegmentSpec, ...] = spec(default=())
    # "file": the [[plan]] segments; "daemon": what the daemon plans from the start state
    # (failsafe/data/failsafe.toml [planning], with the ground at touchdown.ground_down_m)
    plan_source: str = spec(choices=("file", "daemon"), default="file")
    noise: StateNoise = spec(default=StateNoise())
    mismatch: Mismatch = spec(default=Mismatch())
    # what the daemon designs its loop on: the airframe file with the mass its hover-thrust estimator learned
    # (failsafe/core/learning.py; 1: the file as it is), or "plant": the plant exactly (a study's ideal)
    learned_hover_thrust_scale: float = spec(ge=0.5, le=2.0, default=1.0)
    design_model: str = spec(choices=("file", "plant"), default="file")
    actuation: ActuationSpec = spec(default=ActuationSpec())
    wind: WindConfig = spec(default=WindConfig())
    max_acceleration_m_s2: float = spec(gt=0.0, le=50.0, unit="m/s^2", default=3.0)
    loopback: LoopbackSpec | None = spec(default=None)
    # where the file lives; paths above are relative to it
    base_dir: str = spec(default=".")

    def _validate(self, source: str, prefix: str) -> None:
        if (self.plan_source == "file") != bool(self.plan):
            raise ConfigError(
                source,
                "plan",
                f"{len(self.plan)} segments",
                "at least one [[plan]] segment with plan_source = 'file', none with 'daemon'",
                f"does not fit plan_source = {self.plan_source!r}",
            )
        for i, seg in enumerate(self.plan):
            if seg.kind in ("line", "semicircle", "septic") and seg.to_ned_m is None:
                raise ConfigError(source, f"plan[{i}].to_ned_m", None, "a 3-vector in m", f"is missing for a {seg.kind}")
            if seg.kind == "semicircle" and seg.via_direction_ned is None:
                raise ConfigError(source, f"plan[{i}].via_direction_ned", None, "a 3-vector", "is missing for a semicircle")
            if seg.kind == "septic" and i != 0:
                raise ConfigError(
                    source,
                    f"plan[{i}].kind",
                    seg.kind,
                    "'septic' as the first segment only (it starts from the start state)",
                    "is not first",
                )
            if seg.kind == "hold" and seg.to_ned_m is not None:
                raise ConfigError(source, f"plan[{i}].to_ned_m", seg.to_ned_m, "no value (a hold stays put)", "is not allowed")
        ac = self.actuation
        periods = ac.measurement_delay_s / self.control_period_s
        if abs(periods - round(periods)) > 1e-6:
            raise ConfigError(
                source,
                "actuation.measurement_delay_s",
                ac.measurement_delay_s,
                f"a whole number of control periods ({self.control_period_s} s)",
                "is not a whole number of samples",
            )
        if ac.motor_time_constant_down_s is not None and ac.motor_time_constant_up_s is None:
            raise ConfigError(
                source,
                "actuation.motor_time_constant_down_s",
                ac.motor_time_constant_down_s,
                "only with actuation.motor_time_constant_up_s",
                "is given alone",
            )

    def path(self, rel: str) -> Path:
        return resolve(rel, self.base_dir)

    def load_airframe(self) -> Airframe:
        """The airframe the controller is designed on, with [actuation]'s motor lag if given."""
        af = load_airframe(self.path(self.airframe))
        ac = self.actuation
        if ac.motor_time_constant_up_s is not None:
            down = ac.motor_time_constant_up_s if ac.motor_time_constant_down_s is None else ac.motor_time_constant_down_s
            af = dataclasses.replace(af, motor_time_constant_up_s=ac.motor_time_constant_up_s, motor_time_constant_down_s=down)
        return af

    def load_gains(self, controller: str | None = None):
        name = controller or self.controller
        return load_gains(name, self.path(self.controllers_dir) / f"{name}.toml")

    def daemon_planning(self):
        """The daemon's planning settings (failsafe:failsafe.toml [planning]) with this scenario's ground."""
        settings = load_settings(DAEMON_CONFIG).planning
        return dataclasses.replace(settings, ground_down_m=self.touchdown.ground_down_m)

    def daemon_plan(self, airframe: Airframe):
        """The daemon's landing plan from the start state (plan_source = "daemon")."""
        return plan_landing(self.daemon_planning(), self.start.pos_ned_m, self.start.vel_ned_m_s, airframe.landing_gear_height_m)

    def build_plan(self) -> Plan:
        segments = []
        here = tuple(self.start.pos_ned_m)
        for seg in self.plan:
            if seg.kind == "line":
                s = Line(here, seg.to_ned_m, seg.duration_s)
            elif seg.kind == "septic":
                s = Septic(here, tuple(self.start.vel_ned_m_s), (0.0, 0.0, 0.0), seg.to_ned_m, seg.duration_s)
            elif seg.kind == "semicircle":
                s = Arc.semicircle(here, seg.to_ned_m, seg.via_direction_ned, seg.duration_s)
            else:
                s = Hold(here, seg.duration_s)
            segments.append(s)
            here = s.end_ned_m
        return Plan(segments, max_acceleration_m_s2=self.max_acceleration_m_s2)

    def with_overrides(self, **changes) -> Scenario:
        """A copy with command-line overrides (controller, gyroscopics, seed...) applied."""
        clean = {k: v for k, v in changes.items() if v is not None}
        if "controller" in clean and clean["controller"] not in REGISTRY:
            raise ConfigError("--controller", "controller", clean["controller"], ", ".join(sorted(REGISTRY)), "is not known")
        if "gyroscopics" in clean and clean["gyroscopics"] not in GYROSCOPICS:
            raise ConfigError("--gyroscopics", "gyroscopics", clean["gyroscopics"], ", ".join(GYROSCOPICS), "is not allowed")
        return dataclasses.replace(self, **clean)


def load_scenario(path: str | Path) -> Scenario:
    sc = load_with_base_dir(Scenario, path)
    if not math.isclose(sc.control_period_s / sc.physics_dt_s, round(sc.control_period_s / sc.physics_dt_s), abs_tol=1e-9):
        raise ConfigError(
            str(path),
            "control_period_s",
            sc.control_period_s,
            f"a whole multiple of physics_dt_s = {sc.physics_dt_s}",
            "is not a multiple of the physics step",
        )
    return sc
