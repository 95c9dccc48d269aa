"""What the daemon needs from one autopilot: the :class:`Adapter` interface (the package's docstring tells the seam)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

from failsafe.core.events import Event


@dataclass(frozen=True)
class DdsMotors:
    """One motor command for the DDS transport (PX4 ``ActuatorMotors.control``: 0..1, NaN = stopped), motor
    i+1 at index i.  An adapter whose output leaves on DDS returns these instead of MAVLink frames."""

    values: tuple[float, ...]


class Adapter(ABC):
    """What the daemon needs from one autopilot.  ``codec`` is the daemon's :class:`failsafe.mavlink.codec.Codec`
    (one MAVLink sequence per link); every method returns frames (bytes), DDS samples (:class:`DdsMotors`) or
    core records, and never sends, opens or waits: the daemon's I/O layer owns every transport."""

    name: str = "?"
    transport: str = "mavlink"  # "dds": the output stream leaves on DDS, which the daemon opens for this adapter

    def __init__(self, settings, airframe=None):
        self.s = settings  # FailsafeSettings
        self.airframe = airframe  # the daemon's Airframe (None: an adapter built without one, in a test)

    @staticmethod
    @abstractmethod
    def recognises(autopilot: int) -> bool:
        """Whether a HEARTBEAT with this ``autopilot`` (MAV_AUTOPILOT) is this adapter's vehicle."""

    @abstractmethod
    def decode(self, msg) -> list:
        """Core records (:mod:`failsafe.core.messages`) for one MAVLink message; [] if unused."""

    @abstractmethod
    def stream_requests(self, codec) -> list[bytes]:
        """Frames asking the vehicle for every stream the daemon needs beyond its defaults."""

    @abstractmethod
    def output(self, codec, time_usec: int, controls) -> list:
        """One motor command, motor i+1 at ``controls[i]`` of full rotor speed: MAVLink frames or DDS samples."""

    @abstractmethod
    def request_control(self, codec) -> list[bytes]:
        """Frames of one request to let the companion fly (sent behind an output, in one datagram)."""

    def disarm(self, codec) -> list[bytes]:
        return [codec.disarm()]

    def release(self, codec) -> list[bytes]:
        """Frames that hand control back (both autopilots take it back when the stream stops)."""
        return []

    def on_event(self, event: Event) -> None:  # noqa: B027 - optional hook: most adapters keep no flight state
        """The daemon's events as they happen (px4-dds: which motors are stopped)."""
        return None

    def on_param(self, name: str, value: float) -> list[Event]:
        """Events for a PARAM_VALUE the adapter asked for (a vehicle setting that would defeat the landing)."""
        return []

    def pending_requests(self, codec) -> list[bytes]:
        """Frames of the requests in :meth:`stream_requests` whose answer has not come (asked again each second)."""
        return []

    @abstractmethod
    def refuses(self, autopilot: int, flight_sw_version: int) -> str | None:
        """Why this vehicle cannot take the daemon's commands through this adapter, or None."""
