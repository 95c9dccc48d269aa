"""The autopilot seam: one adapter per autopilot, between the daemon's I/O and its pure core.

Where a newcomer finds what:

* the daemon's I/O: :mod:`failsafe.daemon.service` (asyncio, sockets, timers), :mod:`failsafe.mavlink.codec`
  (pymavlink encoding of every frame the daemon sends, the autopilot-independent decoding);
* the adapters (this package): what differs between autopilots -- recognising the vehicle,
  the streams it is asked for, the mapping of its messages into the core's dataclasses
  (:mod:`failsafe.core.telemetry`, :mod:`failsafe.mavlink.codec`), and turning the machine's generic actions
  (:class:`~failsafe.core.machine.Override`, :class:`~failsafe.core.machine.SetMode` = "let the companion
  fly", :class:`~failsafe.core.machine.Disarm`) into that autopilot's frames;
* the maths: :mod:`failsafe.core.machine`, the detectors, the planner and the controllers, which know
  no autopilot.

The machine's mode is generic: :data:`failsafe.core.machine.COMPANION_MODE` while the companion flies
the vehicle; an adapter reports any other mode of its autopilot as a different number.

Adapters: :mod:`failsafe.adapters.px4_mavlink` (PX4 <= v1.13: SET_ACTUATOR_CONTROL_TARGET in
OFFBOARD) and :mod:`failsafe.adapters.ardupilot` (ArduCopter with the Lua script
``failsafe/data/ardupilot/birotor_failsafe.lua``).  A DDS adapter (PX4 >= v1.15, ``direct_actuator``)
implements the same interface with its own transport for the output stream (README, "The seam").
"""

from __future__ import annotations

from failsafe.adapters.ardupilot import ArduPilotAdapter
from failsafe.adapters.base import Adapter
from failsafe.adapters.px4_dds import Px4DdsAdapter  # cyclonedds is imported when its transport starts
from failsafe.adapters.px4_mavlink import Px4MavlinkAdapter
from failsafe.mavlink import dialect as d

AUTOPILOT_CHOICES = ("auto", "px4", "ardupilot", "px4-dds")


ADAPTERS: dict[str, type[Adapter]] = {"px4": Px4MavlinkAdapter, "ardupilot": ArduPilotAdapter, "px4-dds": Px4DdsAdapter}


def adapter_class(name: str) -> type[Adapter]:
    if name not in ADAPTERS:
        raise ValueError(f"autopilot = {name!r} is not allowed (allowed: {', '.join(AUTOPILOT_CHOICES)})")
    return ADAPTERS[name]


def name_for_heartbeat(autopilot: int) -> str:
    """The adapter for a vehicle's HEARTBEAT ``autopilot``: ArduPilot's, else PX4's (today's path)."""
    return "ardupilot" if autopilot == d.MAV_AUTOPILOT_ARDUPILOTMEGA else "px4"


def make_adapter(name: str, settings) -> Adapter:
    return adapter_class(name)(settings)
