"""Optional dependencies: each comes with an extra of the distribution, and its absence is one clear error.

The base install is what the daemon needs on PX4 over MAVLink and on ArduPilot (pymavlink and
numpy).  Everything else is an extra (``pyproject.toml``): ``px4-dds`` (cyclonedds), ``inject``
(mavsdk), ``plots`` (matplotlib), ``sitl`` (the simulator: numba and the rest), ``analysis``,
``dask`` and ``test``.
"""

from __future__ import annotations

import importlib
from types import ModuleType

DISTRIBUTION = "birotor-failsafe"


class MissingExtra(ImportError):
    """An optional dependency is not installed; the message names the extra that brings it."""

    def __init__(self, module: str, extra: str, what: str):
        self.module, self.extra = module, extra
        super().__init__(f"{what} needs {module}, which comes with the [{extra}] extra: pip install '{DISTRIBUTION}[{extra}]'")


def require(module: str, extra: str, what: str) -> ModuleType:
    """Import ``module``, or raise :class:`MissingExtra` naming ``extra`` when it is not installed."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        top = module.split(".")[0]
        if exc.name in (module, top):
            raise MissingExtra(module, extra, what) from None
        raise
