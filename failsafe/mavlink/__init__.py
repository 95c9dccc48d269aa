"""The project's MAVLink dialect and the small UDP/MAVLink helpers both sides use.

``dialect`` is the generated module of ``birotor.xml`` (common + ESC_INFO/ESC_STATUS),
MAVLink 2 only.  Importing this package sets ``MAVLINK20=1`` before pymavlink is
imported, so that anything that goes through ``pymavlink.mavutil`` speaks MAVLink 2
too.  The helpers build MAVLink encoder/parser objects straight from the generated
module on plain UDP sockets, without ``mavutil``'s process-wide dialect selection.

Also here: PX4's custom-mode encoding (``main << 16 | sub << 24``), which the SITL
sends and the daemon decodes.
"""

from __future__ import annotations

import errno
import os
import socket
from dataclasses import dataclass

os.environ["MAVLINK20"] = "1"

from failsafe.mavlink import birotor as dialect  # noqa: E402

__all__ = [
    "dialect",
    "PX4_MAIN_MODE",
    "PX4_AUTO_SUB_MODE",
    "px4_custom_mode",
    "px4_mode_from_custom",
    "new_encoder",
    "new_parser",
    "parse_datagram",
    "ParseResult",
    "bind_udp",
    "PortInUseError",
    "parse_host_port",
]

# PX4 commander's custom modes (px4_custom_mode.h)
PX4_MAIN_MODE = {
    "MANUAL": 1,
    "ALTCTL": 2,
    "POSCTL": 3,
    "AUTO": 4,
    "ACRO": 5,
    "OFFBOARD": 6,
    "STABILIZED": 7,
    "RATTITUDE": 8,
}
PX4_AUTO_SUB_MODE = {
    "READY": 1,
    "TAKEOFF": 2,
    "LOITER": 3,
    "MISSION": 4,
    "RTL": 5,
    "LAND": 6,
    "FOLLOW_TARGET": 8,
    "PRECLAND": 9,
}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT ``custom_mode`` of a PX4 main/sub mode."""
    return (main & 0xFF) << 16 | (sub & 0xFF) << 24


def px4_mode_from_custom(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 HEARTBEAT ``custom_mode``."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def new_encoder(system_id: int, component_id: int) -> dialect.MAVLink:
    """A MAVLink 2 encoder (``msg.pack(enc)``; keeps the sequence number) for one link."""
    enc = dialect.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    return enc


def new_parser() -> dialect.MAVLink:
    parser = dialect.MAVLink(None)
    parser.robust_parsing = True
    return parser


@dataclass
class ParseResult:
    messages: list
    bad: int  # frames dropped: BAD_DATA (CRC, prefix, length, signature), MAVLink 1, truncation
    unknown: int  # well-formed frames of message ids the dialect does not know


def parse_datagram(parser: dialect.MAVLink, data: bytes) -> ParseResult:
    """Parse one UDP datagram into MAVLink 2 messages.

    A datagram carries whole frames, so the parser starts afresh for each one: a
    truncated or garbled frame can never swallow the next datagram.  Nothing here
    raises; anything that is not a valid MAVLink 2 frame of the dialect is counted.
    """
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = dialect.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False
    messages = []
    bad = 0
    unknown = 0
    try:
        m = parser.parse_char(data)
        while m is not None:
            if isinstance(m, dialect.MAVLink_bad_data):
                bad += 1
            elif isinstance(m, dialect.MAVLink_unknown):
                unknown += 1
            elif m._msgbuf[0] != dialect.PROTOCOL_MARKER_V2:
                bad += 1  # MAVLink 1 frame: this project speaks MAVLink 2 only
            else:
                messages.append(m)
            m = parser.parse_char(b"")
        if parser.buf_len() > 0:
            bad += 1  # a frame cut short by the end of the datagram
    except Exception:  # noqa: BLE001 - hostile input must never escape the parser
        bad += 1
    return ParseResult(messages, bad, unknown)


class PortInUseError(OSError):
    """A UDP port to bind is already taken (or not bindable)."""


def bind_udp(host: str, port: int, what: str) -> socket.socket:
    """A non-blocking UDP socket bound to ``host:port`` *without* SO_REUSEADDR.

    SO_REUSEADDR on UDP would let a stale process silently share (steal) the port's
    traffic, so a taken port is an error that names the port.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise PortInUseError(
                exc.errno, f"{what}: UDP port {host}:{port} is already in use (another SITL or PX4 running?)"
            ) from None
        raise PortInUseError(exc.errno, f"{what}: cannot bind UDP {host}:{port}: {exc.strerror}") from None
    sock.setblocking(False)
    return sock


def parse_host_port(text: str, what: str, *, allow_zero: bool = False) -> tuple[str, int]:
    """``HOST:PORT`` (or ``:PORT`` / ``PORT`` for 127.0.0.1) -> (host, port); ValueError names the value."""
    host, sep, port_text = str(text).rpartition(":")
    if not sep:
        host, port_text = "127.0.0.1", str(text)
    host = host or "127.0.0.1"
    lo = 0 if allow_zero else 1
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"{what} = {text!r} is not HOST:PORT (allowed: a port {lo}..65535)") from None
    if not lo <= port <= 65535:
        raise ValueError(f"{what} = {text!r}: port {port} is out of range (allowed: {lo}..65535)")
    return host, port


class ConnectError(ValueError):
    """A bad --connect URL."""


def parse_connect(url: str) -> tuple[str, str, int]:
    """``udpin://HOST:PORT`` (listen) or ``udpout://HOST:PORT`` (send to the vehicle) -> (scheme, host, port)."""
    scheme, sep, rest = url.partition("://")
    if not sep or scheme not in ("udpin", "udpout"):
        raise ConnectError(f"--connect = {url!r} is not allowed (allowed: udpin://HOST:PORT or udpout://HOST:PORT)")
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise ConnectError(f"--connect = {url!r} has no HOST:PORT (allowed: e.g. udpin://0.0.0.0:14540)")
    try:
        port = int(port_text)
    except ValueError:
        raise ConnectError(f"--connect = {url!r}: port {port_text!r} is not a number (allowed: 1..65535)") from None
    if not 1 <= port <= 65535:
        raise ConnectError(f"--connect = {url!r}: port {port} is out of range (allowed: 1..65535)")
    return scheme, host, port
