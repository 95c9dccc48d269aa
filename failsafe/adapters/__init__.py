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

from abc import ABC, abstractmethod

from failsafe.mavlink import dialect as d

AUTOPILOT_CHOICES = ("auto", "px4", "ardupilot", "px4-dds")


class Adapter(ABC):
    """What the daemon needs from one autopilot.  ``codec`` is the daemon's :class:`failsafe.mavlink.codec.Codec`
    (one MAVLink sequence per link); every method returns frames (bytes) or core objects, never sends."""

    name: str = "?"

    def __init__(self, settings):
        self.s = settings  # FailsafeSettings

    @staticmethod
    @abstractmethod
    def recognises(autopilot: int) -> bool:
        """Whether a HEARTBEAT with this ``autopilot`` (MAV_AUTOPILOT) is this adapter's vehicle."""

    @abstractmethod
    def decode(self, msg) -> list:
        """Core objects (telemetry dataclasses, link records) for one MAVLink message; [] if unused."""

    @abstractmethod
    def stream_requests(self, codec) -> list[bytes]:
        """Frames asking the vehicle for every stream the daemon needs beyond its defaults."""

    @abstractmethod
    def output(self, codec, time_usec: int, controls) -> list[bytes]:
        """Frames of one motor command, motor i+1 at ``controls[i]`` of full rotor speed."""

    @abstractmethod
    def request_control(self, codec) -> list[bytes]:
        """Frames of one request to let the companion fly (sent behind an output, in one datagram)."""

    def disarm(self, codec) -> list[bytes]:
        return [codec.disarm()]

    def release(self, codec) -> list[bytes]:
        """Frames that hand control back (both autopilots take it back when the stream stops)."""
        return []

    # an adapter with its own output transport (px4-dds: DDS) opens it at daemon start, closes it at exit,
    # and hears the machine's events (which motors are stopped); the MAVLink adapters need none of it
    def start(self) -> None:  # noqa: B027 - optional hook, a no-op for MAVLink-only adapters
        return None

    def close(self) -> None:  # noqa: B027
        return None

    def on_event(self, name: str, fields: dict) -> None:  # noqa: B027
        return None

    def on_param(self, name: str, value: float) -> list[tuple[str, dict]]:
        """(event name, fields) to log and tell the GCS for a PARAM_VALUE the adapter asked for (a vehicle
        setting that would defeat the landing); none by default."""
        return []

    @abstractmethod
    def refuses(self, autopilot: int, flight_sw_version: int) -> str | None:
        """Why this vehicle cannot take the daemon's commands through this adapter, or None."""


def adapter_class(name: str):
    from failsafe.adapters.ardupilot import ArduPilotAdapter
    from failsafe.adapters.px4_mavlink import Px4MavlinkAdapter

    classes = {"px4": Px4MavlinkAdapter, "ardupilot": ArduPilotAdapter}
    if name == "px4-dds":
        from failsafe.adapters.px4_dds import Px4DdsAdapter  # imports cyclonedds only when chosen

        return Px4DdsAdapter
    if name not in classes:
        raise ValueError(f"autopilot = {name!r} is not allowed (allowed: {', '.join(AUTOPILOT_CHOICES)})")
    return classes[name]


def name_for_heartbeat(autopilot: int) -> str:
    """The adapter for a vehicle's HEARTBEAT ``autopilot``: ArduPilot's, else PX4's (today's path)."""
    return "ardupilot" if autopilot == d.MAV_AUTOPILOT_ARDUPILOTMEGA else "px4"


def make_adapter(name: str, settings) -> Adapter:
    return adapter_class(name)(settings)
