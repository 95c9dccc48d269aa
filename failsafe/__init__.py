"""Birotor failsafe: a MAVLink companion-computer daemon that lands a quadrotor as a spinning
birotor after a motor failure (Lippiello, Ruggiero, Serra 2014).

The version lives here only: ``pyproject.toml`` reads it, ``failsafe --version`` prints it, and the
daemon writes it into its event log, its flight log and its first STATUSTEXT.
"""

__version__ = "0.2.0"
