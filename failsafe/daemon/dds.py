"""The daemon's second transport: PX4 v1.15+ uXRCE-DDS (Cyclone DDS, the ``px4-dds`` extra).

It talks to PX4 through the Micro XRCE-DDS agent (``MicroXRCEAgent udp4 -p 8888`` on the companion):

* writes ``rt/<ns>fmu/in/offboard_control_mode`` with ``direct_actuator = true`` from a background
  thread at ``offboard_rate_hz`` (> 2 Hz: PX4 leaves OFFBOARD, and refuses it, once the signal is
  older than ``COM_OF_LOSS_T``), so that OFFBOARD can be entered at once;
* writes ``rt/<ns>fmu/in/actuator_motors`` on :meth:`publish_motors` (NaN = motor stopped);
* writes ``rt/<ns>fmu/in/vehicle_command`` (:meth:`set_offboard`, :meth:`command`);
* reads ``vehicle_odometry``, ``vehicle_attitude``, ``vehicle_status_v1``, ``vehicle_command_ack`` and
  ``esc_status`` (the last only if PX4 publishes it: not in v1.16.1's default ``dds_topics.yaml``) with
  :meth:`poll`.

``<ns>`` is ``""`` for PX4 instance 0 and ``"px4_N/"`` for ``px4 -i N`` (``rcS``: ``uxrce_dds_client
start -n px4_N``); the DDS domain is PX4's ``UXRCE_DDS_DOM_ID`` (``ROS_DOMAIN_ID`` in SITL).

The daemon's service opens it when its adapter is ``px4-dds`` (:mod:`failsafe.adapters.px4_dds`,
which encodes the commands) and publishes what the adapter returns.  No MAVLink here.  Every write
and read is wall-clock free: timestamps are the caller's (PX4 re-stamps what it receives from the
agent with its own clock, through the client's time sync).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

from failsafe.daemon.dds_types import (
    TOPICS_IN,
    TOPICS_OUT,
    ActuatorMotors,
    OffboardControlMode,
    VehicleCommand,
)

MAX_MOTORS = 12  # ActuatorMotors.control length
VEHICLE_CMD_DO_SET_MODE = 176
VEHICLE_CMD_COMPONENT_ARM_DISARM = 400
PX4_CUSTOM_MAIN_MODE_OFFBOARD = 6
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1

# Cyclone on loopback only, unicast discovery of the agent's participant (no multicast on lo needed).
LOOPBACK_CONFIG = (
    "<CycloneDDS><Domain id='any'><General><Interfaces><NetworkInterface name='lo'/></Interfaces>"
    "<AllowMulticast>false</AllowMulticast></General><Discovery><Peers><Peer address='127.0.0.1'/></Peers>"
    "<ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>30</MaxAutoParticipantIndex>"
    "</Discovery></Domain></CycloneDDS>"
)


WATCHED_TOPICS = ("actuator_motors", "offboard_control_mode")  # our command topics: another writer there is not us


class DdsInputError(ValueError):
    """A motor command or a setting out of its allowed range."""


def topic_prefix(instance: int | None = None, namespace: str | None = None) -> tuple[str, str]:
    """("rt/<ns>fmu/in/", "rt/<ns>fmu/out/") for PX4 instance N or an explicit namespace."""
    if namespace is None:
        namespace = "" if not instance else f"px4_{instance}"
    ns = f"{namespace.strip('/')}/" if namespace.strip("/") else ""
    return f"rt/{ns}fmu/in/", f"rt/{ns}fmu/out/"


def motors_message(controls: Sequence[float | None], timestamp_us: int = 0) -> ActuatorMotors:
    """ActuatorMotors from up to 12 commands in 0..1; None or NaN = stopped (NaN on the wire), the rest NaN."""
    if not 1 <= len(controls) <= MAX_MOTORS:
        raise DdsInputError(f"controls has {len(controls)} entries (allowed: 1..{MAX_MOTORS})")
    out = []
    for i, c in enumerate(controls):
        if c is None or (isinstance(c, float) and math.isnan(c)):
            out.append(math.nan)
            continue
        if not (isinstance(c, (int, float)) and 0.0 <= c <= 1.0):
            raise DdsInputError(f"controls[{i}] = {c!r} (allowed: 0..1, or None/NaN for a stopped motor)")
        out.append(float(c))
    out += [math.nan] * (MAX_MOTORS - len(out))
    return ActuatorMotors(timestamp=timestamp_us, timestamp_sample=timestamp_us, reversible_flags=0, control=out)


@dataclass
class Px4State:
    """The newest sample of each topic read (None until one arrived)."""

    odometry: object | None = None
    attitude: object | None = None
    status: object | None = None
    esc_status: object | None = None
    acks: list = field(default_factory=list)  # every VehicleCommandAck taken, oldest first (the caller may clear it)


class Px4DdsTransport:
    """Cyclone DDS writers/readers of the PX4 topics; :meth:`close` ends the heartbeat thread and the participant."""

    def __init__(
        self,
        *,
        domain_id: int = 0,
        instance: int | None = None,
        namespace: str | None = None,
        target_system: int | None = None,
        source_system: int = 245,
        source_component: int = 191,
        offboard_rate_hz: float = 10.0,
        config_xml: str | None = LOOPBACK_CONFIG,
    ):
        if not 0 <= domain_id <= 232:
            raise DdsInputError(f"domain_id = {domain_id!r} (allowed: 0..232)")
        if not 2.0 < offboard_rate_hz <= 1000.0:
            raise DdsInputError(f"offboard_rate_hz = {offboard_rate_hz!r} (allowed: > 2 .. 1000 Hz; PX4 needs > 2 Hz)")
        self.prefix_in, self.prefix_out = topic_prefix(instance, namespace)
        self.target_system = (instance or 0) + 1 if target_system is None else target_system
        self.source_system, self.source_component = source_system, source_component
        self.offboard_period_s = 1.0 / offboard_rate_hz
        self._domain = Domain(domain_id, config_xml) if config_xml else None
        self.participant = DomainParticipant(domain_id)
        wq = Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile, Policy.History.KeepLast(1))
        rq = Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile, Policy.History.KeepLast(8))
        topics_in = {name: Topic(self.participant, self.prefix_in + name, typ) for name, typ in TOPICS_IN.items()}
        self._writers = {name: DataWriter(self.participant, topic, qos=wq) for name, topic in topics_in.items()}
        # readers of our own command topics, to see who else publishes there (PX4 takes every publisher's samples);
        # they ignore this participant's writers, so our own stream is neither matched nor delivered to them
        watch_q = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1), Policy.IgnoreLocal.Participant)
        self._watch = {name: DataReader(self.participant, topics_in[name], qos=watch_q) for name in WATCHED_TOPICS}
        self._readers = {
            name: DataReader(self.participant, Topic(self.participant, self.prefix_out + name, typ), qos=rq)
            for name, typ in TOPICS_OUT.items()
        }
        self.state = Px4State()
        self.counters = {"offboard_mode": 0, "motors": 0, "commands": 0, "received": 0, "bad_samples": 0}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._paused = threading.Event()  # set: the heartbeat publishes nothing (set_offboard_heartbeat)
        self._heartbeat: threading.Thread | None = None

    # ---- writers -----------------------------------------------------------------------------

    def publish_offboard_mode(self, timestamp_us: int = 0) -> None:
        """One OffboardControlMode{direct_actuator=true} (the heartbeat thread calls this)."""
        self._writers["offboard_control_mode"].write(
            OffboardControlMode(timestamp_us, False, False, False, False, False, False, True)
        )
        with self._lock:
            self.counters["offboard_mode"] += 1

    def start_offboard_heartbeat(self) -> None:
        """Stream OffboardControlMode{direct_actuator} at offboard_rate_hz until :meth:`close`."""
        if self._heartbeat is not None:
            return

        stop = self._stop

        def run() -> None:
            while not stop.is_set():
                if not self._paused.is_set():
                    self.publish_offboard_mode()
                stop.wait(self.offboard_period_s)

        self._heartbeat = threading.Thread(target=run, name="px4-dds-offboard", daemon=True)
        self._heartbeat.start()

    def set_offboard_heartbeat(self, on: bool) -> None:
        """Pause (another controller flies OFFBOARD) or resume the heartbeat; resumed, one goes out at once."""
        if on:
            self._paused.clear()
            self.publish_offboard_mode()
        else:
            self._paused.set()
        with self._lock:
            self.counters["offboard_paused"] = int(not on)

    def publish_motors(self, controls: Sequence[float | None], timestamp_us: int = 0) -> ActuatorMotors:
        """ActuatorMotors with these commands (PX4 motor order, 0..1; None/NaN = stopped); returns what was sent.

        The values are thrust fractions: PX4 maps them through its thrust model (``THR_MDL_FAC``; with 1 the
        output is sqrt(value), measured: 0.2 -> 0.447) onto outputs in 0.001 steps; NaN becomes the disarmed
        output (the motor stops).  PX4 applies them only in OFFBOARD with ``direct_actuator``.
        """
        msg = motors_message(controls, timestamp_us)
        self._writers["actuator_motors"].write(msg)
        with self._lock:
            self.counters["motors"] += 1
        return msg

    def command(self, command: int, *params: float, timestamp_us: int = 0, target_component: int = 1) -> None:
        """A VehicleCommand (MAVLink MAV_CMD numbering) with up to 7 params."""
        if len(params) > 7:
            raise DdsInputError(f"{len(params)} params (allowed: 0..7)")
        p = list(params) + [0.0] * (7 - len(params))
        self._writers["vehicle_command"].write(
            VehicleCommand(
                timestamp=timestamp_us,
                param1=p[0],
                param2=p[1],
                param3=p[2],
                param4=p[3],
                param5=p[4],
                param6=p[5],
                param7=p[6],
                command=command,
                target_system=self.target_system,
                target_component=target_component,
                source_system=self.source_system,
                source_component=self.source_component,
                confirmation=0,
                from_external=True,
            )  # fmt: skip
        )
        with self._lock:
            self.counters["commands"] += 1

    def set_offboard(self, timestamp_us: int = 0) -> None:
        """Switch PX4 to OFFBOARD (VEHICLE_CMD_DO_SET_MODE, custom main mode 6)."""
        self.command(
            VEHICLE_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_CUSTOM_MAIN_MODE_OFFBOARD, timestamp_us=timestamp_us
        )

    def arm(self, arm: bool = True, *, force: bool = False, timestamp_us: int = 0) -> None:
        self.command(VEHICLE_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0, 21196.0 if force else 0.0, timestamp_us=timestamp_us)

    # ---- readers -----------------------------------------------------------------------------

    def _take(self, name: str) -> list:
        """Valid samples of one reader; a sample that does not decode is counted, never raised."""
        try:
            got = self._readers[name].take(N=64)
        except Exception:  # noqa: BLE001 - network input: a bad sample must not end the caller
            self.counters["bad_samples"] += 1
            return []
        ok = [s for s in got if isinstance(s, TOPICS_OUT[name])]
        self.counters["bad_samples"] += len(got) - len(ok)
        self.counters["received"] += len(ok)
        self.counters[f"rx_{name}"] = self.counters.get(f"rx_{name}", 0) + len(ok)
        return ok

    def poll(self) -> Px4State:
        """Take what arrived on the readers; the newest sample of each topic stays in :attr:`state`."""
        for name, attr in (("vehicle_odometry", "odometry"), ("vehicle_attitude", "attitude"),
                           ("vehicle_status_v1", "status"), ("esc_status", "esc_status")):  # fmt: skip
            samples = self._take(name)
            if samples:
                setattr(self.state, attr, samples[-1])
        self.state.acks += self._take("vehicle_command_ack")
        return self.state

    def other_publishers(self) -> dict[str, int]:
        """Per command topic we publish (actuator_motors, offboard_control_mode), how many other writers are
        matched on it: a second companion, a ROS 2 node or a replay would give PX4 commands that are not ours."""
        out = {}
        for name, reader in self._watch.items():
            out[self.prefix_in + name] = len(reader.get_matched_publications())
            try:
                got = reader.take(N=64)  # its samples are not read, only its matches: keep its queue empty
            except Exception:  # noqa: BLE001 - another writer's sample that does not decode must not end the daemon
                self.counters["bad_samples"] += 1
                continue
            self.counters["other_samples"] = self.counters.get("other_samples", 0) + len(got)
        return out

    def matched_px4(self) -> dict[str, bool]:
        """Whether PX4 (through the agent) is matched on each of our topics (discovery done)."""
        out = {}
        for name, w in self._writers.items():
            out[self.prefix_in + name] = bool(w.get_matched_subscriptions())
        for name, r in self._readers.items():
            out[self.prefix_out + name] = bool(r.get_matched_publications())
        return out

    def stop_offboard_heartbeat(self) -> None:
        """Stop the OffboardControlMode stream (PX4 leaves OFFBOARD after COM_OF_LOSS_T)."""
        self._stop.set()
        if self._heartbeat is not None:
            self._heartbeat.join(timeout=2.0)
            self._heartbeat = None
        self._stop.clear()

    def close(self) -> None:
        """End the heartbeat thread, then delete the readers, the writers, the participant and the
        domain in DDS, so that another transport on the same domain id can start in this process
        even while this object is still referenced (a traceback holds it)."""
        self.stop_offboard_heartbeat()
        entities = [*self._watch.values(), *self._readers.values(), *self._writers.values(), self.participant, self._domain]
        self._watch, self._readers, self._writers, self._domain = {}, {}, {}, None
        for ent in entities:
            if ent is not None:
                # cyclonedds-python has no public delete: its finaliser is dds_delete, and it
                # forgets the entity, so the garbage collector's later call does nothing
                ent.__del__()

    def __enter__(self) -> Px4DdsTransport:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
