"""The autopilot seam: one adapter per autopilot, between the wire and the daemon's pure core.

Where a newcomer finds what:

* the daemon's I/O: :mod:`failsafe.daemon.service` (asyncio, sockets, timers, the DDS transport) around
  the sans-IO :mod:`failsafe.daemon.policy`; :mod:`failsafe.mavlink.codec` encodes every frame the daemon
  sends and decodes what all autopilots send alike;
* the adapters (this package): what differs between autopilots -- recognising the vehicle, the streams
  it is asked for, the mapping of its messages into the core's records (:mod:`failsafe.core.messages`),
  and turning the machine's generic actions (:class:`~failsafe.core.machine.Override`,
  :class:`~failsafe.core.machine.RequestControl` = "let the companion fly",
  :class:`~failsafe.core.machine.Disarm`) into that autopilot's frames or DDS samples;
* the maths: :mod:`failsafe.core.machine`, the detectors, the planner and the controllers, which know
  no autopilot.

The machine knows no autopilot's modes: an adapter tells it whether the companion flies the vehicle
(:class:`failsafe.core.messages.Status` ``companion``), and its autopilot's mode number for the log.

Adapters: :mod:`failsafe.adapters.px4_mavlink` (PX4 <= v1.13: SET_ACTUATOR_CONTROL_TARGET in
OFFBOARD), :mod:`failsafe.adapters.ardupilot` (ArduCopter with the Lua script
``failsafe/data/ardupilot/birotor_failsafe.lua``) and :mod:`failsafe.adapters.px4_dds` (PX4 >= v1.15,
``direct_actuator`` over uXRCE-DDS, its output stream on the daemon's DDS transport).
Adapters do no I/O: they encode and decode.
"""

from __future__ import annotations

from failsafe.adapters.ardupilot import ArduPilotAdapter
from failsafe.adapters.base import Adapter
from failsafe.adapters.px4_dds import Px4DdsAdapter  # cyclonedds is imported when its transport starts
from failsafe.adapters.px4_mavlink import Px4MavlinkAdapter

AUTOPILOT_CHOICES = ("auto", "px4", "ardupilot", "px4-dds")


ADAPTERS: dict[str, type[Adapter]] = {"px4": Px4MavlinkAdapter, "ardupilot": ArduPilotAdapter, "px4-dds": Px4DdsAdapter}


def adapter_class(name: str) -> type[Adapter]:
    if name not in ADAPTERS:
        raise ValueError(f"autopilot = {name!r} is not allowed (allowed: {', '.join(AUTOPILOT_CHOICES)})")
    return ADAPTERS[name]


def name_for_heartbeat(autopilot: int) -> str:
    """The adapter for a vehicle's HEARTBEAT ``autopilot``: ArduPilot's, else PX4's (today's path)."""
    return "ardupilot" if ArduPilotAdapter.recognises(autopilot) else "px4"


def make_adapter(name: str, settings, airframe=None) -> Adapter:
    return adapter_class(name)(settings, airframe)
