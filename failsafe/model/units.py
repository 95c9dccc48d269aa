"""Unit conversions used at the boundaries (the core works in SI)."""

import math

RAD_S_TO_RPM = 60.0 / (2.0 * math.pi)  # rotor speed: rad/s -> rpm (ESC telemetry, summaries)
