"""Wind: a mean wind plus first-order Gauss-Markov gusts per axis, blowing on the Plant.

The air moves at ``mean + gust`` (m/s, NED) and acts through the translational drag of
model (1)'s environment (:mod:`sitl.model.physics`, ``E_WIND``).  Each gust component
follows, over a step of ``dt`` seconds held constant,

    g(t + dt) = phi g(t) + sd sqrt(1 - phi^2) n,   phi = exp(-dt / tau),   n ~ N(0, 1)

so that it stays at standard deviation ``sd`` with correlation time ``tau``.  The three
normals of a step are drawn at once from the wind's own generator, and only while
``sd > 0``: a calm run draws nothing.

Per tick: :meth:`Wind.blow` advances the gusts and writes the wind into the Plant's
environment vector.  Pure: numpy and math only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from failsafe.model.specs import spec
from sitl.model.physics import E_WIND, Environment


@dataclass(frozen=True)
class WindConfig:
    """``[wind]`` of sitl/data/sitl.toml and of a scenario: the mean wind against the translational
    drag, with first-order Gauss-Markov gusts per axis.  Calm by default."""

    wind_ned_m_s: tuple[float, ...] = spec(length=3, ge=-50.0, le=50.0, unit="m/s", default=(0.0, 0.0, 0.0))
    linear_drag_n_s_m: float = spec(ge=0.0, le=10.0, unit="N s/m", default=0.0)
    gust_sd_m_s: float = spec(ge=0.0, le=20.0, unit="m/s", default=0.0)
    gust_time_constant_s: float = spec(gt=0.0, le=100.0, unit="s", default=2.0)

    def environment(self, ground_down_m: float | None) -> Environment:
        """Model (1)'s environment in this mean wind: drag, and the ground plane at ``ground_down_m``
        (m, NED z; None: no ground)."""
        return Environment(
            wind_ned_m_s=tuple(self.wind_ned_m_s),
            linear_drag_n_s_m=self.linear_drag_n_s_m,
            ground=ground_down_m is not None,
            ground_down_m=0.0 if ground_down_m is None else ground_down_m,
        )


class Wind:
    """The mean wind (m/s, NED) and its gusts, with the generator the gusts draw from.

    ``mean_ned_m_s`` and ``gust_sd_m_s`` may be changed between steps (a backend's control
    port does); the gust state carries on from where it is.
    """

    def __init__(self, mean_ned_m_s, gust_sd_m_s: float, gust_time_constant_s: float, rng: np.random.Generator):
        mean = np.array(mean_ned_m_s, dtype=float)
        if mean.shape != (3,) or not np.all(np.isfinite(mean)):
            raise ValueError(f"mean_ned_m_s = {mean_ned_m_s!r} (allowed: 3 finite numbers, m/s NED)")
        if not (math.isfinite(gust_sd_m_s) and gust_sd_m_s >= 0.0):
            raise ValueError(f"gust_sd_m_s = {gust_sd_m_s!r} is out of range (allowed: finite and >= 0 m/s)")
        if not (math.isfinite(gust_time_constant_s) and gust_time_constant_s > 0.0):
            raise ValueError(f"gust_time_constant_s = {gust_time_constant_s!r} is out of range (allowed: finite and > 0 s)")
        self.mean_ned_m_s = mean
        self.gust_sd_m_s = float(gust_sd_m_s)
        self.gust_time_constant_s = float(gust_time_constant_s)
        self.gust_ned_m_s = np.zeros(3)
        self.rng = rng
        self._coeffs: tuple[float, float, float, float] | None = None  # (dt, sd, phi, drive) of the last step

    @classmethod
    def from_config(cls, cfg: WindConfig, rng: np.random.Generator) -> Wind:
        return cls(cfg.wind_ned_m_s, cfg.gust_sd_m_s, cfg.gust_time_constant_s, rng)

    @property
    def velocity_ned_m_s(self) -> np.ndarray:
        """The wind now: mean + gust (m/s, NED)."""
        return self.mean_ned_m_s + self.gust_ned_m_s

    def _phi_drive(self, dt_s: float) -> tuple[float, float]:
        c = self._coeffs
        if c is None or c[0] != dt_s or c[1] != self.gust_sd_m_s:
            if not (math.isfinite(dt_s) and dt_s > 0.0):
                raise ValueError(f"dt_s = {dt_s!r} is out of range (allowed: finite and > 0 s)")
            phi = math.exp(-dt_s / self.gust_time_constant_s)
            c = self._coeffs = (dt_s, self.gust_sd_m_s, phi, self.gust_sd_m_s * math.sqrt(1.0 - phi * phi))
        return c[2], c[3]

    def step(self, dt_s: float) -> np.ndarray:
        """Advance the gusts over the next ``dt_s`` seconds; the wind held over them (m/s, NED)."""
        if self.gust_sd_m_s > 0.0:
            phi, drive = self._phi_drive(dt_s)
            self.gust_ned_m_s = phi * self.gust_ned_m_s + drive * self.rng.standard_normal(3)
        return self.velocity_ned_m_s

    def blow(self, env: np.ndarray, dt_s: float) -> None:
        """:meth:`step`, written into a Plant's environment vector ``env`` (``plant.env``)."""
        env[E_WIND : E_WIND + 3] = self.step(dt_s)
