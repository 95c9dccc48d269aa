"""Sensors: white measurement noise, and the accelerometer's specific force.

**Noise.**  A reading's noise is zero-mean Gaussian and white: each reading draws all its
channels at once, ``standard_normal(n)`` from the sensor's own generator, in the order of
its :class:`NoiseLayout` (so a layout fixes which normal goes where, and a reading always
draws the same number of them).  A channel adds ``sd * n_i`` to each component of the true
value; the attitude channel turns the true attitude by the small rotation vector
``sd * (n_0, n_1, n_2)`` (rad, body axes) when ``sd > 0``.

**Specific force.**  What an accelerometer measures, in FRD body axes:
``f = R^T (a - g e3)`` with ``a`` the mean NED acceleration over the IMU interval
(:class:`MeanAcceleration`: the velocity difference over the interval's length) and ``R``
the attitude at its end; ``-g`` on z at rest, level.

Pure: numpy and math only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from failsafe.model.rotation import frd_from_ned, quat_from_rotvec, quat_multiply
from failsafe.model.specs import spec


@dataclass(frozen=True)
class StateNoise:
    """``[noise]`` of a scenario: white noise on the measured state, as variances per channel (0: none;
    the paper's case B gives them)."""

    pos_variance_m2: float = spec(ge=0.0, le=100.0, unit="m^2", default=0.0)
    vel_variance_m2_s2: float = spec(ge=0.0, le=100.0, unit="m^2/s^2", default=0.0)
    att_variance_rad2: float = spec(ge=0.0, le=1.0, unit="rad^2", default=0.0)
    omega_variance_rad2_s2: float = spec(ge=0.0, le=10.0, unit="rad^2/s^2", default=0.0)

    def layout(self) -> NoiseLayout:
        """The measured state's channels, in draw order: ``pos`` (m), ``vel`` (m/s), ``att`` (rad),
        ``omega`` (rad/s); 3 components each."""
        sp, sv, sa, sw = (math.sqrt(v) for v in (self.pos_variance_m2, self.vel_variance_m2_s2, self.att_variance_rad2,
                                                 self.omega_variance_rad2_s2))  # fmt: skip
        return NoiseLayout([("pos", 3, sp), ("vel", 3, sv), ("att", 3, sa), ("omega", 3, sw)])


@dataclass(frozen=True)
class NoiseConfig(StateNoise):
    """``[noise]`` of sitl/data/sitl.toml: white noise on every telemetry sample (and on what the SITL's
    own autopilot sees), the state's and the accelerometer's, as variances (0: none)."""

    accel_variance_m2_s4: float = spec(ge=0.0, le=100.0, unit="m^2/s^4", default=0.0)

    @property
    def sd(self) -> tuple[float, float, float, float, float]:
        """Standard deviations: position m, velocity m/s, attitude rad, rates rad/s, acceleration m/s^2."""
        return tuple(
            math.sqrt(v)
            for v in (self.pos_variance_m2, self.vel_variance_m2_s2, self.att_variance_rad2, self.omega_variance_rad2_s2,
                      self.accel_variance_m2_s4)
        )  # fmt: skip

    def layout(self) -> NoiseLayout:
        """A telemetry sample's channels, in draw order: the state's (:meth:`StateNoise.layout`), then
        ``accel`` (m/s^2, 3 components)."""
        return NoiseLayout([*super().layout().channels, ("accel", 3, self.sd[4])])


class NoiseLayout:
    """The channels of a reading in draw order: (name, components, standard deviation in the
    channel's unit)."""

    def __init__(self, channels: Sequence[tuple[str, int, float]]):
        self.channels = tuple(channels)
        self.slots: dict[str, tuple[int, int, float]] = {}
        offset = 0
        for name, size, sd in channels:
            if name in self.slots:
                raise ValueError(f"noise channel {name!r} is given twice (allowed: each name once)")
            if not (isinstance(size, int) and size >= 1):
                raise ValueError(f"noise channel {name!r} has {size!r} components (allowed: an integer >= 1)")
            if not (math.isfinite(sd) and sd >= 0.0):
                raise ValueError(f"noise channel {name!r} sd = {sd!r} is out of range (allowed: finite and >= 0)")
            self.slots[name] = (offset, size, float(sd))
            offset += size
        self.size = offset

    def sd(self, name: str) -> float:
        return self.slots[name][2]


class WhiteNoise:
    """A sensor's white noise: :meth:`draw` once per reading."""

    def __init__(self, layout: NoiseLayout, rng: np.random.Generator):
        self.layout = layout
        self.rng = rng

    def draw(self) -> NoiseDraw:
        return NoiseDraw(self.layout, self.rng.standard_normal(self.layout.size))


class NoiseDraw:
    """The normals of one reading, applied channel by channel (a channel may be applied to
    several true values: the same noise on each)."""

    def __init__(self, layout: NoiseLayout, normals: np.ndarray):
        self.layout = layout
        self.normals = normals

    def _slot(self, name: str) -> tuple[int, int, float]:
        try:
            return self.layout.slots[name]
        except KeyError:
            raise KeyError(f"noise channel {name!r} is not in the layout (allowed: {', '.join(self.layout.slots)})") from None

    def add(self, name: str, truth) -> tuple[float, ...]:
        """``truth + sd * n`` per component, as Python floats."""
        off, size, sd = self._slot(name)
        truth = np.asarray(truth, dtype=float)
        if truth.shape != (size,):
            raise ValueError(f"noise channel {name!r} has {size} components; the value has shape {truth.shape}")
        return tuple((truth + sd * self.normals[off : off + size]).tolist())

    def turn(self, name: str, quat_wxyz) -> tuple[float, float, float, float]:
        """The attitude ``quat_wxyz`` turned by the channel's small body rotation (unchanged if its sd is 0)."""
        off, size, sd = self._slot(name)
        if size != 3:
            raise ValueError(f"noise channel {name!r} has {size} components (allowed: 3 for a rotation)")
        q = tuple(float(v) for v in quat_wxyz)
        if sd > 0.0:
            return quat_multiply(q, quat_from_rotvec(tuple((sd * self.normals[off : off + 3]).tolist())))
        return q


def specific_force_frd(quat_wxyz, accel_ned_m_s2, gravity_m_s2: float) -> tuple[float, float, float]:
    """The accelerometer's noiseless reading (m/s^2, FRD): R^T (a - g e3)."""
    a = accel_ned_m_s2
    return frd_from_ned(quat_wxyz, (float(a[0]), float(a[1]), float(a[2]) - gravity_m_s2))


class MeanAcceleration:
    """The mean NED acceleration over an interval: (v_end - v_start) / length (m/s^2)."""

    def __init__(self, vel_ned_m_s):
        self.start(vel_ned_m_s)

    def start(self, vel_ned_m_s) -> None:
        """An interval starts at this velocity (m/s, NED; copied)."""
        self._v0 = np.array(vel_ned_m_s, dtype=float)

    def end(self, vel_ned_m_s, dt_s: float) -> np.ndarray:
        """The mean acceleration of the interval of ``dt_s`` seconds that ends at this velocity."""
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s = {dt_s!r} is out of range (allowed: finite and > 0 s)")
        return (np.asarray(vel_ned_m_s, dtype=float) - self._v0) / dt_s
