"""What the daemon needs from one autopilot: the :class:`Adapter` interface (the package's docstring tells the seam)."""

from __future__ import annotations

from abc import ABC, abstractmethod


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
