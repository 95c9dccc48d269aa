"""The files that ship inside the packages, found with :mod:`importlib.resources`.

The daemon's defaults (its config, the airframes, the controller gains, the ArduPilot Lua
script) are package data of :mod:`failsafe` in ``failsafe/data/``; the SITL's (its config, the
scenarios, the start files, the firmware backends' configs) of :mod:`sitl` in ``sitl/data/``.
A checkout and a wheel install find them the same way.

A path in a config file or on a command line may name one of them as ``PACKAGE:PATH``, e.g.
``failsafe:airframes/paper_x.toml``; any other path is relative to the folder of the file it
is written in (or to the working directory on a command line).
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

PACKAGES = ("failsafe", "sitl")


def data_dir(package: str = "failsafe") -> Path:
    """The folder of ``package``'s shipped data (a real folder: pip installs unzipped)."""
    if package not in PACKAGES:
        raise ValueError(f"package = {package!r} is not allowed (allowed: {', '.join(PACKAGES)})")
    return Path(str(files(package).joinpath("data")))


def data_file(package: str, *parts: str) -> Path:
    """A file of ``package``'s shipped data, e.g. ``data_file("failsafe", "airframes", "paper_x.toml")``."""
    return data_dir(package).joinpath(*parts)


def resource_ref(text: str) -> Path | None:
    """The shipped file that ``text`` names as ``PACKAGE:PATH``, or None when it names none."""
    package, sep, rest = str(text).partition(":")
    if not sep or package not in PACKAGES or not rest:
        return None
    return data_dir(package) / rest


def resolve(text: str | Path, base_dir: str | Path = ".") -> Path:
    """``text`` as a path: a shipped file (``PACKAGE:PATH``), an absolute path, or relative to ``base_dir``."""
    ref = resource_ref(str(text))
    if ref is not None:
        return ref
    return (Path(base_dir) / text).resolve()
