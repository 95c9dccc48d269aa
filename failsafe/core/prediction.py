"""The state predicted to when a command acts (a Smith-predictor-like step; pure).

A sample is ``D`` old when the command it answers reaches the rotors (its age when sent,
the downlink, the uplink, the autopilot's output period).  The LQR of
:mod:`failsafe.control.design` models that delay linearly about the spinning hover, with the
commands in flight as states, but the failure transient is far from that hover: the
spin builds up from 0 and the vehicle tilts, so over a 60 ms loop the linear model of
what the commands in flight do is badly wrong (offline and in real time, 60 ms crashed).
Instead, the state is predicted forward to the time the next command acts, with the
airframe's nonlinear model (model (1): thrust, rotor torques and drag torque, body
friction, physical rotor gyroscopics, the motor lag) driven by the commands actually
in flight, and the controller is designed for no delay.

The commands are kept by the vehicle time at which each one acts (``effect_time_s``),
not by step: a burst of samples stepped at once sends commands of which the vehicle
applies only the last, and a gap holds the previous one; the history says what the
rotors had over time, whatever the arrival pattern.  No clock, no I/O: the caller says
when each command acts.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections import deque

from failsafe.control.controllers.base import VehicleState
from failsafe.core.telemetry import Sample
from failsafe.model.airframe import Airframe
from failsafe.model.rotation import quat_from_rotvec, quat_multiply, quat_to_rotmat

HISTORY_S = 0.5  # s of commands kept: several motor time constants and the longest loop delay


class StatePredictor:
    """Nonlinear prediction of the vehicle's state over the commands in flight.

    ``record(effect_time_s, speeds_rad_s)`` after each command, ``predict(state, t0_s, t1_s)``
    for the state at ``t1_s`` from the measured one at ``t0_s``.  Rotor speeds are not
    measured: they are the commands through the airframe's first-order lag.
    """

    def __init__(self, airframe: Airframe, step_s: float = 0.002):
        if not (math.isfinite(step_s) and 0.0 < step_s <= 0.02):
            raise ValueError(f"step_s = {step_s!r} is out of range (allowed: 0 < step_s <= 0.02 s)")
        af = airframe
        self.step_s = step_s
        self.mass_kg = af.mass_kg
        self.g = af.gravity_m_s2
        self.kt = af.thrust_coeff_n_s2
        self.kq = af.drag_coeff_n_m_s2
        self.ip = af.rotor_inertia_kg_m2
        self.inertia = tuple(af.inertia_diag_kg_m2)
        self.friction = tuple(af.body_friction_diag_n_m_s)
        self.tau_up = af.motor_time_constant_up_s
        self.tau_down = af.motor_time_constant_down_s
        self.wmax = af.motor_speed_max_rad_s
        self.motors = tuple((m.pos_frd_m[0], m.pos_frd_m[1], float(m.spin_sign)) for m in af.motors_by_number)
        self.reset()

    def reset(self) -> None:
        self.times_s: deque[float] = deque()
        self.speeds: deque[tuple] = deque()
        self.failed: frozenset[int] = frozenset()  # 0-based motors that produce nothing whatever they are told

    def set_failed(self, motors) -> None:
        """Motors (1-based) that have failed: their command is 0 from now on, in the whole history."""
        self.failed = frozenset(m - 1 for m in motors)
        self.speeds = deque(tuple(0.0 if i in self.failed else w for i, w in enumerate(c)) for c in self.speeds)

    def record(self, effect_time_s: float, speeds_rad_s) -> None:
        """The command ``speeds_rad_s`` (motors 1..4) acts from ``effect_time_s`` (vehicle clock) on,
        until a later one; one acting no later than the newest kept replaces what it overtakes."""
        if not math.isfinite(effect_time_s):
            raise ValueError(f"effect_time_s = {effect_time_s!r} is not finite")
        cmd = tuple(0.0 if i in self.failed else min(max(float(w), 0.0), self.wmax) for i, w in enumerate(speeds_rad_s))
        while self.times_s and self.times_s[-1] >= effect_time_s:
            self.times_s.pop()  # a command that would act before one already kept: the newer wins from now on
            self.speeds.pop()
        self.times_s.append(effect_time_s)
        self.speeds.append(cmd)
        while len(self.times_s) > 2 and self.times_s[1] < effect_time_s - HISTORY_S:
            self.times_s.popleft()
            self.speeds.popleft()

    def command_at(self, t_s: float):
        """The command in force at ``t_s``; before the first one, the first (None when empty)."""
        if not self.times_s:
            return None
        i = bisect_right(self.times_s, t_s) - 1
        return self.speeds[max(i, 0)]

    def rotor_speeds_at(self, t_s: float):
        """The rotor speeds at ``t_s``: the commands through the lag, from the oldest one kept."""
        if not self.times_s:
            return None
        w = list(self.speeds[0])
        if self.tau_up <= 0.0:
            return tuple(self.command_at(t_s))
        times = self.times_s
        for i in range(1, len(times) + 1):
            t_a = times[i - 1]
            if t_a >= t_s:
                break
            t_b = min(times[i], t_s) if i < len(times) else t_s
            self._lag(w, self.speeds[i - 1], t_b - t_a)
        return tuple(w)

    def _lag(self, w: list, cmd, dt: float) -> None:
        for i in range(4):
            tau = self.tau_up if cmd[i] > w[i] else self.tau_down
            w[i] = cmd[i] + (w[i] - cmd[i]) * math.exp(-dt / tau)

    def predict(self, state: VehicleState, t0_s: float, t1_s: float) -> VehicleState:
        """The state at ``t1_s`` from ``state`` measured at ``t0_s`` (``t1_s <= t0_s``: unchanged)."""
        if not (math.isfinite(t0_s) and math.isfinite(t1_s)):
            raise ValueError(f"t0_s = {t0_s!r}, t1_s = {t1_s!r}: both must be finite")
        if t1_s <= t0_s or not self.times_s:
            return state
        w = list(self.rotor_speeds_at(t0_s))
        px, py, pz = state.pos_ned_m
        vx, vy, vz = state.vel_ned_m_s
        q = state.quat_wxyz
        ox, oy, oz = state.omega_frd_rad_s
        ix, iy, iz = self.inertia
        fox, foy, foz = self.friction
        kt, kq, ip, m, g = self.kt, self.kq, self.ip, self.mass_kg, self.g
        lag = self.tau_up > 0.0
        t = t0_s
        while t < t1_s - 1e-12:
            cmd = self.command_at(t)
            # the step ends at the next command change or at t1
            i = bisect_right(self.times_s, t)
            t_next = self.times_s[i] if i < len(self.times_s) else math.inf
            dt = min(self.step_s, t1_s - t, max(t_next - t, 1e-6))
            if lag:
                w_old = list(w)
                self._lag(w, cmd, dt)
                wm = [0.5 * (a + b) for a, b in zip(w_old, w)]
                wdot = [(b - a) / dt for a, b in zip(w_old, w)]
            else:
                wm = w = list(cmd)
                wdot = (0.0, 0.0, 0.0, 0.0)
            thrust = tx = ty = tz = hz = hdz = 0.0
            for (mx, my, s), wi, wdi in zip(self.motors, wm, wdot):
                ti = kt * wi * wi
                thrust += ti
                tx -= my * ti
                ty += mx * ti
                tz -= s * kq * wi * wi
                hz += s * ip * wi
                hdz += s * ip * wdi
            r = quat_to_rotmat(q)
            ax = -r[2] * thrust / m
            ay = -r[5] * thrust / m
            az = -r[8] * thrust / m + g
            dox = (-(oy * iz * oz - oz * iy * oy) - oy * hz - fox * ox + tx) / ix
            doy = (-(oz * ix * ox - ox * iz * oz) + ox * hz - foy * oy + ty) / iy
            doz = (-(ox * iy * oy - oy * ix * ox) - foz * oz + tz - hdz) / iz
            # rates and velocity first, then attitude and position with the step's mean ones
            ox0, oy0, oz0 = ox, oy, oz
            ox, oy, oz = ox + dox * dt, oy + doy * dt, oz + doz * dt
            vx0, vy0, vz0 = vx, vy, vz
            vx, vy, vz = vx + ax * dt, vy + ay * dt, vz + az * dt
            px += 0.5 * (vx0 + vx) * dt
            py += 0.5 * (vy0 + vy) * dt
            pz += 0.5 * (vz0 + vz) * dt
            h = 0.5 * dt
            q = quat_multiply(q, quat_from_rotvec(((ox0 + ox) * h, (oy0 + oy) * h, (oz0 + oz) * h)))
            t += dt
        n = math.sqrt(sum(c * c for c in q))
        return VehicleState((px, py, pz), (vx, vy, vz), tuple(c / n for c in q), (ox, oy, oz))  # type: ignore[arg-type]

    def predict_sample(self, sample: Sample, dt_s: float) -> Sample:
        """A lost sample: ``sample`` predicted ``dt_s`` later (the model's stand-in for
        :func:`failsafe.core.telemetry.predict_sample`'s constant rates)."""
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f"dt_s = {dt_s!r} is out of range (allowed: finite and >= 0 s)")
        t = sample.time_s + dt_s
        return Sample(t, int(round(t * 1e6)), self.predict(sample.state, sample.time_s, t))
