"""The operator's fault injection: MAV_CMD_INJECT_FAILURE through MAVSDK's Failure plugin.

The same command works against a real PX4 with ``SYS_FAILURE_EN = 1``.  It prints
the vehicle's answer and raises :class:`InjectError` (exit status 1) on refusal.
"""

from __future__ import annotations

import asyncio
import math
import time

from failsafe.model.extras import require

MAX_MOTOR = 8
KINDS = ("off", "ok")


class InjectError(RuntimeError):
    """The vehicle refused, or could not be reached.  ``result`` is MAVSDK's FailureResult name."""

    def __init__(self, result: str, message: str):
        self.result = result
        super().__init__(message)


def check_args(motor: int, kind: str, connect: str, timeout_s: float = 10.0) -> None:
    if not (math.isfinite(timeout_s) and 0.0 < timeout_s <= 600.0):
        raise ValueError(f"--timeout = {timeout_s} is out of range (allowed: 0 < timeout <= 600 s)")
    if not 0 <= motor <= MAX_MOTOR:
        raise ValueError(f"--motor = {motor} is out of range (allowed: 1..{MAX_MOTOR}, or 0 for all motors)")
    if kind not in KINDS:
        raise ValueError(f"--kind = {kind!r} is not allowed (allowed: {', '.join(KINDS)})")
    scheme = connect.partition("://")[0]
    if scheme not in ("udpin", "udpout", "udp", "tcpin", "tcpout", "serial"):
        raise ValueError(
            f"--connect = {connect!r} is not a MAVSDK connection URL (allowed: e.g. udpin://0.0.0.0:14550, udpout://127.0.0.1:18570)"
        )


async def inject(motor: int, kind: str, connect: str, timeout_s: float = 10.0) -> str:
    """Inject (kind ``off``) or clear (``ok``) a motor failure; returns the result text."""
    check_args(motor, kind, connect, timeout_s)
    require("mavsdk", "inject", "failsafe inject")
    from mavsdk import LogLevel, log_subscribe
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
    from mavsdk.asyncio.plugins.failure import FailureAsync, FailureError, FailureType, FailureUnit
    from mavsdk.asyncio.plugins.param import ParamAsync, ParamError

    # MAVSDK's own log: only its warnings and errors reach the operator's terminal
    log_subscribe(lambda level, message, file, line: level not in (LogLevel.WARN, LogLevel.ERROR))
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as drone:
        try:
            await drone.add_any_connection(connect)
        except MavsdkConnectionError as exc:
            raise InjectError("CONNECTION_ERROR", f"cannot open {connect}: {exc}") from None
        t0 = time.monotonic()
        system = await drone.first_autopilot(timeout_s=timeout_s)
        if system is None:
            raise InjectError("NO_SYSTEM", f"no autopilot answered on {connect} within {timeout_s:g} s")
        try:
            # as MAVSDK's Failure plugin would once it has read the parameter: say plainly when injection is off
            enabled = await ParamAsync(system).get_param_int("SYS_FAILURE_EN")
        except ParamError:
            enabled = None  # not a PX4-like vehicle, or no answer: let the command speak for itself
        if enabled == 0:
            raise InjectError(
                "DISABLED", "vehicle answered DISABLED: it has SYS_FAILURE_EN = 0; set it to 1 to allow failure injection"
            )
        failure = FailureAsync(system)
        ftype = FailureType.OFF if kind == "off" else FailureType.OK
        try:
            # never cancel this call (a cancelled MAVSDK call hangs the process at exit)
            await failure.inject(FailureUnit.SYSTEM_MOTOR, ftype, motor)
        except FailureError as exc:
            name = exc.result.name
            hints = {"DISABLED": "the vehicle has SYS_FAILURE_EN = 0; set it to 1 to allow failure injection",
                     "DENIED": "the vehicle denied the command",
                     "TIMEOUT": "the vehicle did not acknowledge the command"}  # fmt: skip
            raise InjectError(name, f"vehicle answered {name}: {hints.get(name, str(exc))}") from None
        what = "all motors" if motor == 0 else f"motor {motor}"
        return f"vehicle answered SUCCESS: {what} {kind.upper()} ({time.monotonic() - t0:.2f} s)"


def run_inject(motor: int, kind: str, connect: str, timeout_s: float = 10.0) -> str:
    return asyncio.run(inject(motor, kind, connect, timeout_s))
