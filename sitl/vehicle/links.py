"""The vehicle's two MAVLink links and what they know of their peers.

Links (PX4 SITL layout): the *onboard* link (companion computer: the daemon, MAVSDK
as a companion) and the *GCS* link.  Each binds a UDP port without SO_REUSEADDR and
sends telemetry to its configured remote and to whatever address last sent to it
(up to :data:`MAX_PEERS`, each until it has been silent for :data:`PEER_TIMEOUT_S`).

A link counts what it receives and sends (:class:`LinkStats`) and keeps its own
telemetry streams (:class:`Stream`, built by :mod:`sitl.vehicle.telemetry`); what the
messages mean is the server's business.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from failsafe.mavlink import bind_udp, new_encoder, new_parser, parse_datagram
from sitl.model.config import LinkConfig

SYSTEM_ID = 1
COMPONENT_ID = 1
MAX_DATAGRAMS_PER_POLL = 256  # per socket; a flood cannot starve the physics ticks
PEER_TIMEOUT_S = 5.0  # wall s, a peer that sent nothing for this long gets no more telemetry
MAX_PEERS = 8  # peers served per link, besides the configured remote


@dataclass
class Stream:
    """One telemetry stream of a link: its interval (0 = off) and when it is next due, in sim time."""

    default_interval_us: int
    interval_us: int
    next_due_us: int = 0


@dataclass
class LinkStats:
    """What a link received (datagrams, MAVLink 2 messages, bad frames, unknown message ids) and sent."""

    datagrams: int = 0
    messages: int = 0
    bad: int = 0
    unknown: int = 0
    sent: int = 0
    send_errors: int = 0


class Link:
    """One UDP link: socket, MAVLink encoder/parser, remotes and telemetry streams."""

    def __init__(self, name: str, cfg: LinkConfig, streams: dict[int, Stream], bind=None, remote=None):
        self.name = name
        host, port = bind or (cfg.bind_host, cfg.bind_port)
        self.sock = bind_udp(host, port, f"{name} link")
        self.bound = self.sock.getsockname()
        self.remote = remote or (cfg.remote_host, cfg.remote_port)
        self.peers: dict[tuple[str, int], float] = {}  # address -> wall time it last sent a valid frame
        self.enc = new_encoder(SYSTEM_ID, COMPONENT_ID)
        self.parser = new_parser()
        self.stats = LinkStats()
        self.streams = streams

    def saw_peer(self, addr, now: float) -> None:
        if addr not in self.peers and len(self.peers) >= MAX_PEERS:
            oldest = min(self.peers, key=self.peers.get)
            del self.peers[oldest]
        self.peers[addr] = now

    def targets(self):
        """The configured remote and every peer heard from recently (QGC, MAVSDK and an
        operator's `failsafe inject` can share the GCS link, as with mavlink-router)."""
        now = time.monotonic()
        stale = [a for a, t in self.peers.items() if now - t > PEER_TIMEOUT_S]
        for a in stale:
            del self.peers[a]
        return (self.remote, *(a for a in self.peers if a != self.remote))

    def send(self, msg, addr=None) -> None:
        """``msg`` from this vehicle (its own sequence number) to ``addr``, or to every target."""
        buf = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256
        self._sendto(buf, (addr,) if addr is not None else self.targets())

    def forward(self, msg) -> None:
        """``msg`` as it arrived (its sender's identity and sequence number) to every target."""
        self._sendto(msg.get_msgbuf(), self.targets())

    def _sendto(self, buf: bytes, addrs) -> None:
        for a in addrs:
            try:
                self.sock.sendto(buf, a)
                self.stats.sent += 1
            except OSError:  # ECONNREFUSED from an earlier ICMP, ENOBUFS, EAGAIN: UDP is lossy anyway
                self.stats.send_errors += 1

    def receive(self):
        """Yield ``(message, sender address)`` for every MAVLink 2 message of the datagrams waiting
        (at most MAX_DATAGRAMS_PER_POLL of them), counting datagrams, messages and bad frames."""
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ECONNREFUSED queued by an ICMP error for an earlier send
                continue
            self.stats.datagrams += 1
            res = parse_datagram(self.parser, data)
            self.stats.bad += res.bad
            self.stats.unknown += res.unknown
            if res.messages:
                self.saw_peer(addr, time.monotonic())
            for msg in res.messages:
                self.stats.messages += 1
                yield msg, addr

    def close(self) -> None:
        self.sock.close()


def addressed(msg) -> bool:
    """True when ``msg`` targets this vehicle (its system and component, or broadcast)."""
    return msg.target_system in (0, SYSTEM_ID) and msg.target_component in (0, COMPONENT_ID)
