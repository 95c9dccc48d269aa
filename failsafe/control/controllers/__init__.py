"""Birotor controllers, by name.  All share the interface of :mod:`failsafe.control.controllers.base`."""

from __future__ import annotations

from pathlib import Path

from failsafe.control.controllers.base import ControlOutput, NonFiniteInput, VehicleState
from failsafe.control.controllers.paper_pid import PaperPid, PaperPidGains
from failsafe.control.controllers.reduced_attitude import ReducedAttitude, ReducedAttitudeGains
from failsafe.model.airframe import Airframe
from failsafe.model.specs import load

REGISTRY = {
    "paper_pid": (PaperPid, PaperPidGains),
    "reduced_attitude": (ReducedAttitude, ReducedAttitudeGains),
}
DEFAULT_CONTROLLER = "reduced_attitude"

__all__ = ["REGISTRY", "DEFAULT_CONTROLLER", "ControlOutput", "NonFiniteInput", "VehicleState", "make_controller", "load_gains"]


def _entry(name: str):
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(f"controller = {name!r} is not known (allowed: {', '.join(sorted(REGISTRY))})") from None


def load_gains(name: str, path: str | Path):
    """Load the gains file of controller ``name``."""
    return load(_entry(name)[1], path)


def make_controller(name: str, airframe: Airframe, failed_motor: int, gains, dt_s: float, delay_s: float = 0.0):
    """A fresh controller ``name`` for the birotor left after ``failed_motor`` fails.

    ``delay_s`` is the loop's delay beyond the zero-order hold: from the time of the state
    the controller sees to its command taking effect at the rotors (estimator and link
    latency, autopilot output period).  The rotors' lag comes from the airframe."""
    cls, gains_cls = _entry(name)
    if not isinstance(gains, gains_cls):
        raise TypeError(f"controller {name!r} needs {gains_cls.__name__}, got {type(gains).__name__}")
    if not (0.0 < dt_s <= 0.1):
        raise ValueError(f"control period dt_s = {dt_s!r} is out of range (allowed: 0 < dt_s <= 0.1 s)")
    if not (0.0 <= delay_s <= 0.5):
        raise ValueError(f"loop delay delay_s = {delay_s!r} is out of range (allowed: 0 <= delay_s <= 0.5 s)")
    if name == "paper_pid":
        return cls(airframe, airframe.birotor(failed_motor), gains, dt_s)  # the paper's loop knows no delay
    return cls(airframe, airframe.birotor(failed_motor), gains, dt_s, delay_s)
