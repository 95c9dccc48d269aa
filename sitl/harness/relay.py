"""A UDP impairment relay for loopback runs: loss, delay, jitter, duplication, reordering.

    vehicle (sitl run) --> listen port [relay] --(forward)--> target (failsafe run)
    vehicle            <-- listen port [relay] <--(back)----- relay's target-side socket

The vehicle sends to the relay's listen port; the relay sends each datagram on from
its own target-side socket to the target, so the target answers the relay, which
sends the answer back to the address the vehicle last sent from.  Each direction has
its own :class:`Impairment`; every random draw comes from a per-direction generator
seeded from ``seed``, so the same seed and the same datagrams give the same drops,
copies and delays (the wall clock still decides what arrives when).

Only loopback addresses are accepted: this is a test tool, it never relays off the
machine.  ``blackout(duration_s, directions)`` drops everything going one or both ways
for a while (``sitl relay`` does it on SIGUSR1).
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import random
from collections import Counter, deque
from dataclasses import dataclass, field

from failsafe.mavlink import bind_udp
from failsafe.model.specs import ConfigError, from_dict, spec

DIRECTIONS = ("forward", "back")


@dataclass(frozen=True)
class Impairment:
    """What one direction does to each datagram (in this order: loss, duplication, delay)."""

    loss: float = spec(ge=0.0, le=1.0, default=0.0)  # probability a datagram is dropped
    duplicate: float = spec(ge=0.0, le=1.0, default=0.0)  # probability a kept datagram is sent twice
    delay_s: float = spec(ge=0.0, le=5.0, unit="s", default=0.0)  # mean one-way delay
    jitter_s: float = spec(ge=0.0, le=5.0, unit="s", default=0.0)  # delay is uniform in delay_s +- jitter_s (floored at 0)
    # True: each datagram's delay is drawn on its own, so under jitter later ones overtake
    # earlier ones (netem's behaviour).  False: the order of arrival is kept (FIFO).
    reorder: bool = spec(default=False)

    @property
    def transparent(self) -> bool:
        return self.loss == 0.0 and self.duplicate == 0.0 and self.delay_s == 0.0 and self.jitter_s == 0.0


def parse_impairment(text: str, what: str) -> Impairment:
    """``loss=0.2,delay_s=0.02,jitter_s=0.01,duplicate=0,reorder=true`` -> Impairment (strict)."""
    data: dict = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        key, sep, value = part.partition("=")
        if not sep:
            raise ConfigError(what, part, part, "KEY=VALUE pairs separated by commas", "is not KEY=VALUE")
        key = key.strip()
        value = value.strip()
        if key == "reorder":
            if value.lower() not in ("true", "false", "1", "0"):
                raise ConfigError(what, key, value, "true or false", "is not a boolean")
            data[key] = value.lower() in ("true", "1")
        else:
            try:
                data[key] = float(value)
            except ValueError:
                raise ConfigError(what, key, value, "a number", "is not a number") from None
    return from_dict(Impairment, data, what)


def check_loopback(host: str, what: str) -> str:
    try:
        ok = ipaddress.ip_address(host).is_loopback
    except ValueError:
        ok = False
    if not ok:
        raise ConfigError(what, "host", host, "a loopback address (127.0.0.0/8 or ::1)", "is not a loopback address")
    return host


@dataclass
class _Direction:
    imp: Impairment
    rng: random.Random
    last_due: float = 0.0
    counts: Counter = field(default_factory=Counter)
    fifo: deque = field(default_factory=deque)  # (due, data, dest) in order, when not reordering
    blackout_until: float = -1.0  # loop time


class _Side(asyncio.DatagramProtocol):
    def __init__(self, relay: Relay, side: str):
        self.relay = relay
        self.side = side

    def datagram_received(self, data: bytes, addr) -> None:
        self.relay._received(self.side, data, addr)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable while the target restarts
        self.relay.counters["socket_errors"] += 1


class Relay:
    """The relay on an asyncio loop: ``await relay.start()``, ``relay.close()``."""

    def __init__(
        self,
        listen: tuple[str, int],
        target: tuple[str, int],
        forward: Impairment = Impairment(),
        back: Impairment = Impairment(),
        seed: int = 0,
    ):
        self.listen = (check_loopback(listen[0], "relay listen"), listen[1])
        self.target = (check_loopback(target[0], "relay target"), target[1])
        self.dirs = {
            "forward": _Direction(forward, random.Random(f"{seed}/forward")),
            "back": _Direction(back, random.Random(f"{seed}/back")),
        }
        self.counters: Counter[str] = Counter()
        self.vehicle_addr: tuple[str, int] | None = None
        self._listen_t: asyncio.DatagramTransport | None = None
        self._target_t: asyncio.DatagramTransport | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    async def start(self) -> Relay:
        self._loop = asyncio.get_running_loop()
        a = bind_udp(self.listen[0], self.listen[1], "relay listen port")
        b = bind_udp(self.target[0], 0, "relay target-side port")
        self._listen_t, _ = await self._loop.create_datagram_endpoint(lambda: _Side(self, "listen"), sock=a)
        self._target_t, _ = await self._loop.create_datagram_endpoint(lambda: _Side(self, "target"), sock=b)
        self.listen = a.getsockname()[:2]
        return self

    @property
    def target_side_addr(self) -> tuple[str, int]:
        return self._target_t.get_extra_info("sockname")[:2]

    def close(self) -> None:
        for t in (self._listen_t, self._target_t):
            if t is not None:
                t.close()

    def blackout(self, duration_s: float, directions: tuple[str, ...] = DIRECTIONS) -> None:
        """Drop every datagram going ``directions`` (forward, back) for ``duration_s`` seconds from now."""
        until = self._loop.time() + duration_s
        for name in directions:
            self.dirs[name].blackout_until = until
        self.counters["blackouts"] += 1

    def stats(self) -> dict:
        return {
            **dict(self.counters),
            **{f"{name}_{k}": v for name, d in self.dirs.items() for k, v in sorted(d.counts.items())},
        }

    # ---- datapath -------------------------------------------------------------------------
    def _received(self, side: str, data: bytes, addr) -> None:
        if side == "listen":
            self.vehicle_addr = addr
            name, transport, dest = "forward", self._target_t, self.target
        else:
            if addr[:2] != self.target:
                self.counters["back_foreign_source"] += 1
                return
            name, transport, dest = "back", self._listen_t, self.vehicle_addr
            if dest is None:
                self.counters["back_no_vehicle_yet"] += 1
                return
        d = self.dirs[name]
        d.counts["received"] += 1
        now = self._loop.time()
        if now < d.blackout_until:
            d.counts["blackout_dropped"] += 1
            return
        imp = d.imp
        # every draw is made for every datagram, so the n-th datagram's fate depends only on the seed
        lost = d.rng.random() < imp.loss
        dup = d.rng.random() < imp.duplicate
        delays = [d.rng.uniform(-imp.jitter_s, imp.jitter_s) for _ in range(2)]
        if lost:
            d.counts["dropped"] += 1
            return
        copies = 2 if dup else 1
        if copies == 2:
            d.counts["duplicated"] += 1
        for i in range(copies):
            delay = max(0.0, imp.delay_s + delays[i])
            due = now + delay
            if not imp.reorder:
                due = max(due, d.last_due)
            d.last_due = max(d.last_due, due)
            if due <= now and not d.fifo:
                self._deliver(d, transport, data, dest)
            elif imp.reorder:
                self._loop.call_at(due, self._deliver, d, transport, data, dest)
            else:
                # asyncio's timers do not keep the order of equal deadlines: a queue does
                d.fifo.append((due, data, dest))
                self._loop.call_at(due, self._flush, d, transport)

    def _flush(self, d: _Direction, transport) -> None:
        now = self._loop.time()
        while d.fifo and d.fifo[0][0] <= now:
            _, data, dest = d.fifo.popleft()
            self._deliver(d, transport, data, dest)

    @staticmethod
    def _deliver(d: _Direction, transport, data: bytes, dest) -> None:
        if transport.is_closing():
            return
        transport.sendto(data, dest)
        d.counts["sent"] += 1


async def serve(relay: Relay, stop: asyncio.Event, ready=None) -> None:
    await relay.start()
    if ready is not None:
        ready(relay)
    try:
        await stop.wait()
    finally:
        relay.close()


def relay_main(
    listen,
    target,
    forward: Impairment,
    back: Impairment,
    seed: int,
    blackout_s: float,
    stats_path: str | None,
    blackout_directions: tuple[str, ...] = DIRECTIONS,
) -> int:
    """``sitl relay``: run until SIGTERM/SIGINT; SIGUSR1 starts a blackout of ``blackout_s`` (``blackout_directions``)."""
    import signal
    import sys

    relay = Relay(listen, target, forward, back, seed)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)

        def on_usr1() -> None:
            relay.blackout(blackout_s, blackout_directions)
            print(
                json.dumps({"event": "blackout", "duration_s": blackout_s, "directions": list(blackout_directions)}), flush=True
            )

        loop.add_signal_handler(signal.SIGUSR1, on_usr1)

        def ready(r: Relay) -> None:
            print(json.dumps({"event": "relay_started", "listen": f"{r.listen[0]}:{r.listen[1]}",
                              "target": f"{r.target[0]}:{r.target[1]}", "forward": forward.__dict__, "back": back.__dict__,
                              "seed": seed}), flush=True)  # fmt: skip

        await serve(relay, stop, ready)

    try:
        asyncio.run(main())
    finally:
        stats = relay.stats()
        print(json.dumps({"event": "relay_stopped", **stats}), flush=True)
        if stats_path:
            with open(stats_path, "w") as fh:
                json.dump(stats, fh, indent=1)
    sys.stdout.flush()
    return 0
