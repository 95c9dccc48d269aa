"""Model-based motor-failure detection from the IMU and the commanded outputs (pure).

No ESC telemetry needed: the commanded motor outputs (fractions of w_max, as
ACTUATOR_OUTPUT_STATUS carries them) are passed through the airframe's first-order
motor-lag model to predicted rotor speeds, and from those to the body angular
acceleration and the body-z specific force the airframe model says the vehicle should
have.  The IMU measures both: the angular acceleration by differencing the gyro over
the sample interval, the specific force directly (an accelerometer does not see
gravity, so the attitude is not needed for the z channel).  The residual

    r = [alpha_x, alpha_y, alpha_z, f_z]_measured - [...]_predicted     (interval means)

of a motor i that lost ``dT`` newtons of thrust is ``dT * d_i`` with

    d_i = [y_i / Ix, -x_i / Iy, s_i (kQ/kT) / Iz, 1 / m]

(the physics' conventions, failsafe/model/airframe.py).  Each motor's lost thrust is the
weighted least-squares projection of the residual on its signature; as a fraction of
the per-motor hover thrust it feeds a one-sided CUSUM per motor, and the first motor
whose CUSUM crosses the threshold while it is also the best single-fault fit is
reported.  A slow baseline, frozen while any CUSUM is active, removes constant
biases (mass or centre-of-gravity mismatch, drag).

Time comes only from the samples' timestamps.  Thresholds are data:
failsafe/data/failsafe.toml ``[detection.model]``.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field

from failsafe.core.detection import Detection
from failsafe.core.settings import ModelDetectionSettings
from failsafe.model.airframe import Airframe


class _MotorModel:
    """First-order lag from commanded to predicted rotor speed, integrated exactly."""

    def __init__(self, af: Airframe):
        self.w_max = af.motor_speed_max_rad_s
        self.tau_up = af.motor_time_constant_up_s
        self.tau_down = af.motor_time_constant_down_s
        self.w = [0.0] * 4
        self.cmd = [0.0] * 4
        self.t: float | None = None
        # integrals since the last take(): of w^2 per motor, and elapsed time
        self.int_w2 = [0.0] * 4
        self.int_t = 0.0
        self.w_at_take = [0.0] * 4

    def reset(self, t: float, w) -> None:
        self.t = t
        self.w = list(w)
        self.w_at_take = list(w)
        self.int_w2 = [0.0] * 4
        self.int_t = 0.0

    def advance(self, t: float) -> None:
        if self.t is None:
            self.t = t
            return
        dt = t - self.t
        if dt <= 0.0:
            return
        for i in range(4):
            c, w0 = self.cmd[i], self.w[i]
            tau = self.tau_up if c > w0 else self.tau_down
            if tau <= 0.0:
                self.w[i] = c
                self.int_w2[i] += c * c * dt
                continue
            a = w0 - c
            e1 = math.exp(-dt / tau)
            self.int_w2[i] += c * c * dt + 2.0 * c * a * tau * (1.0 - e1) + a * a * 0.5 * tau * (1.0 - e1 * e1)
            self.w[i] = c + a * e1
        self.int_t += dt
        self.t = t

    def take(self):
        """Mean w^2 per motor and the speed change per motor since the last take."""
        n = self.int_t
        mean_w2 = [v / n for v in self.int_w2] if n > 0 else [w * w for w in self.w]
        dw = [w - w0 for w, w0 in zip(self.w, self.w_at_take)]
        self.int_w2 = [0.0] * 4
        self.int_t = 0.0
        self.w_at_take = list(self.w)
        return mean_w2, dw, n


@dataclass(frozen=True)
class Degradation:
    """A motor that flies short of its command: a warning, never a failure."""

    motor: int  # 1-based
    time_s: float
    lost_thrust_fraction: float  # of the motor's predicted (commanded) thrust
    explained: float  # of the residual baseline (weighted), by this motor's signature alone


@dataclass
class ModelDetectorState:
    """What the last IMU sample gave (for logs and tests)."""

    time_s: float = 0.0
    residual: tuple = (0.0, 0.0, 0.0, 0.0)
    lost_fraction: tuple = (0.0, 0.0, 0.0, 0.0)
    cusum_s: tuple = (0.0, 0.0, 0.0, 0.0)
    best_motor: int = 0
    judged: bool = False
    dt_s: float = 0.0  # the interval judged
    thrust_n: float = 0.0  # the rotors' total thrust over it, as the airframe file predicts it from the outputs
    specific_force_z_m_s2: float = 0.0  # measured (FRD)


@dataclass(frozen=True)
class Peak:
    """The highest CUSUM judged since the last :meth:`FusedDetector.take_peak`: a flight's margin to the
    threshold (the soak's and the real-firmware flights' statistic)."""

    cusum_s: float = 0.0
    motor: int = 0  # 0: no CUSUM rose above zero
    time_s: float = 0.0  # vehicle clock of the peak
    judged_s: float = 0.0  # seconds of samples the detector judged (in the air, above detection.model.min_height_m)
    lost_fraction: float = 0.0  # highest one-sample lost thrust of a motor (of its own); the CUSUM adds beyond the drift


class ModelDetector:
    """Detect and identify a dead motor from the IMU and the commanded outputs."""

    def __init__(self, settings: ModelDetectionSettings, airframe: Airframe):
        self.s = settings
        self.af = airframe
        motors = airframe.motors_by_number
        ix, iy, iz = airframe.inertia_diag_kg_m2
        self.inertia = (ix, iy, iz)
        kt, kq = airframe.thrust_coeff_n_s2, airframe.drag_coeff_n_m_s2
        self.kt, self.kq, self.ip = kt, kq, airframe.rotor_inertia_kg_m2
        self.mass = airframe.mass_kg
        self.geom = [(m.pos_frd_m[0], m.pos_frd_m[1], m.spin_sign) for m in motors]
        self.friction = airframe.body_friction_diag_n_m_s
        self.t_hover_n = airframe.mass_kg * airframe.gravity_m_s2 / 4.0
        sd = (
            settings.angular_accel_sd_rad_s2,
            settings.angular_accel_sd_rad_s2,
            settings.yaw_accel_sd_rad_s2,
            settings.specific_force_sd_m_s2,
        )
        self.weight = tuple(1.0 / (v * v) for v in sd)
        self.sig = [(y / ix, -x / iy, s * (kq / kt) / iz, 1.0 / self.mass) for x, y, s in self.geom]
        self.sig_norm = [sum(w * d * d for w, d in zip(self.weight, sig)) for sig in self.sig]
        self.reset()

    def reset(self) -> None:
        self.motor = _MotorModel(self.af)
        self.pending: deque[tuple[float, tuple]] = deque()
        self.have_outputs = False
        self.last_imu: tuple[float, tuple] | None = None
        self.baseline = [0.0] * 4
        self.cusum = [0.0] * 4
        self.reported: set[int] = set()
        self.state = ModelDetectorState()
        self.rejected = 0
        self.degraded: list[Degradation] = []  # reports not yet taken (take_degraded)
        self._degraded_reported: set[int] = set()
        self._degraded_since: tuple[int, float] | None = None  # (motor, first time_s) of the current candidate

    def forget(self, motor: int) -> None:
        self.reported.discard(motor)
        self.cusum = [0.0] * 4

    def clear_evidence(self) -> None:
        """Drop the residual baseline and the CUSUMs (near the ground: the gear's reaction, not in the model,
        would otherwise be learned as the baseline and read as a lost motor at lift-off)."""
        self.baseline = [0.0] * 4
        self.cusum = [0.0] * 4

    # ---- inputs -----------------------------------------------------------------

    def on_outputs(self, time_s: float, fractions) -> bool:
        """Commanded outputs (fractions of w_max, index i = motor i+1) at ``time_s``."""
        fr = tuple(float(v) for v in fractions[:4])
        if len(fr) < 4 or not all(math.isfinite(v) and -0.01 <= v <= 1.01 for v in fr) or not math.isfinite(time_s):
            self.rejected += 1
            return False
        fr = tuple(min(1.0, max(0.0, v)) for v in fr)
        if not self.have_outputs:
            # first command: assume the rotors are at it (the detector starts in steady flight)
            w = [v * self.motor.w_max for v in fr]
            self.motor.cmd = list(w)
            self.motor.reset(time_s, w)
            self.have_outputs = True
            return True
        self.pending.append((time_s + self.s.command_delay_s, fr))
        return True

    def _advance_motors(self, t: float) -> None:
        while self.pending and self.pending[0][0] <= t:
            te, fr = self.pending.popleft()
            self.motor.advance(te)
            self.motor.cmd = [v * self.motor.w_max for v in fr]
        self.motor.advance(t)

    def on_imu(self, time_s: float, gyro_frd_rad_s, specific_force_frd_m_s2) -> list[Detection]:
        """One IMU sample: body rates and specific force (accelerometer), both FRD."""
        gyro = tuple(float(v) for v in gyro_frd_rad_s)
        sf = tuple(float(v) for v in specific_force_frd_m_s2)
        if not (math.isfinite(time_s) and all(math.isfinite(v) for v in gyro + sf)) or len(gyro) != 3 or len(sf) != 3:
            self.rejected += 1
            return []
        if not self.have_outputs:
            self.last_imu = (time_s, gyro)
            return []
        prev = self.last_imu
        if prev is not None and time_s <= prev[0]:
            self.rejected += 1
            return []
        self._advance_motors(time_s)
        mean_w2, dw, span = self.motor.take()
        self.last_imu = (time_s, gyro)
        if prev is None or time_s - prev[0] > self.s.max_sample_gap_s or span <= 0.0:
            return []
        dt = time_s - prev[0]
        return self._judge(time_s, dt, prev[1], gyro, sf, mean_w2, dw)

    # ---- the test ----------------------------------------------------------------

    def motor_terms(self, dt: float, mean_w2, dw) -> tuple[float, float, float, float, float, float]:
        """What the rotors give over the interval, from the motor model: total thrust (N), the torques about
        body x, y, z (N m), the rotors' z momentum at its middle and its rate (sitl/analysis/soak.py replays it)."""
        kt, kq, ip = self.kt, self.kq, self.ip
        thrust = tx = ty = tz = hz = hdz = 0.0
        for (x, y, sgn), w2, dwi, wi in zip(self.geom, mean_w2, dw, self.motor.w):
            ti = kt * w2
            thrust += ti
            tx -= y * ti
            ty += x * ti
            tz -= sgn * kq * w2
            hz += sgn * ip * (wi - 0.5 * dwi)
            hdz += sgn * ip * dwi / dt
        return thrust, tx, ty, tz, hz, hdz

    def _judge(self, t, dt, g0, g1, sf, mean_w2, dw) -> list[Detection]:
        s = self.s
        ix, iy, iz = self.inertia
        kt = self.kt
        ox, oy, oz = ((a + b) * 0.5 for a, b in zip(g0, g1))
        thrust, tx, ty, tz, hz, hdz = self.motor_terms(dt, mean_w2, dw)
        fox, foy, foz = self.friction
        ax = (-(oy * iz * oz - oz * iy * oy) - oy * hz - fox * ox + tx) / ix
        ay = (-(oz * ix * ox - ox * iz * oz) + ox * hz - foy * oy + ty) / iy
        az = (-(ox * iy * oy - oy * ix * ox) - foz * oz + tz - hdz) / iz
        fz = -thrust / self.mass
        meas = ((g1[0] - g0[0]) / dt, (g1[1] - g0[1]) / dt, (g1[2] - g0[2]) / dt, sf[2])
        raw = (meas[0] - ax, meas[1] - ay, meas[2] - az, meas[3] - fz)
        r = [v - b for v, b in zip(raw, self.baseline)]
        judged = thrust >= s.min_thrust_fraction * 4.0 * self.t_hover_n
        lost = [0.0] * 4
        scores = [0.0] * 4
        for i, (sig, nrm, w2) in enumerate(zip(self.sig, self.sig_norm, mean_w2)):
            p = sum(w * d * v for w, d, v in zip(self.weight, sig, r))
            # of the motor's own predicted thrust, and of its hover share when it runs below that: a weak motor or a
            # chipped propeller misses a fixed fraction of its thrust, so under a hard manoeuvre's high command it
            # misses more newtons than the drift allows of a hover share (the soak engaged 15 % weak motors), while
            # a dead one misses all of it at any command
            lost[i] = p / nrm / max(kt * w2, self.t_hover_n)
            scores[i] = p * p / nrm if p > 0.0 else 0.0
        best = max(range(4), key=lambda i: scores[i])
        out = []
        if judged:
            for i in range(4):
                self.cusum[i] = max(0.0, self.cusum[i] + (lost[i] - s.cusum_drift) * dt)
            if self.cusum[best] > s.cusum_threshold_s and (best + 1) not in self.reported:
                self.reported.add(best + 1)
                out.append(
                    Detection(
                        best + 1,
                        "unknown",
                        "model",
                        t,
                        {
                            "lost_thrust_fraction": round(lost[best], 3),
                            "cusum_s": round(self.cusum[best], 5),
                            "residual": [round(v, 3) for v in r],
                        },
                    )
                )
        else:
            self.cusum = [0.0] * 4
        if not any(c > 0.0 for c in self.cusum):
            a = min(1.0, dt / s.baseline_time_constant_s)
            self.baseline = [b + a * (v - b) for b, v in zip(self.baseline, raw)]
        if s.degraded_fraction > 0.0:
            self._judge_degraded(t, judged, mean_w2)
        self.state = ModelDetectorState(t, tuple(r), tuple(lost), tuple(self.cusum), best + 1, judged, dt, thrust, sf[2])
        return out

    def _judge_degraded(self, t: float, judged: bool, mean_w2) -> None:
        """The slow baseline holds what the model persistently misses.  A weak motor or a chipped propeller
        leaves its own signature there (torque and thrust together); a wrong mass (thrust only) or centre of
        gravity (torque only) explains at most about half of it on any one motor."""
        s = self.s
        if judged and any(c > 0.0 for c in self.cusum):
            return  # the baseline is frozen while a CUSUM runs: nothing new to judge, nothing to forget
        b = self.baseline
        total = sum(w * v * v for w, v in zip(self.weight, b))
        candidate = None
        if judged and total > 0.0:
            fits = []
            for i, (sig, nrm) in enumerate(zip(self.sig, self.sig_norm)):
                p = sum(w * d * v for w, d, v in zip(self.weight, sig, b))
                if p > 0.0:
                    fits.append((p * p / nrm / total, p / nrm, i))
            if fits:
                explained, lost_n, i = max(fits)
                commanded_n = self.kt * mean_w2[i]
                fraction = lost_n / commanded_n if commanded_n > 0.0 else 0.0
                if explained >= s.degraded_explained and fraction >= s.degraded_fraction:
                    candidate = (i, fraction, explained)
        if candidate is None:
            self._degraded_since = None
            return
        i, fraction, explained = candidate
        if self._degraded_since is None or self._degraded_since[0] != i:
            self._degraded_since = (i, t)
        if t - self._degraded_since[1] >= s.degraded_hold_s and (i + 1) not in self._degraded_reported:
            self._degraded_reported.add(i + 1)
            self.degraded.append(Degradation(i + 1, t, round(fraction, 3), round(explained, 3)))

    def take_degraded(self) -> list[Degradation]:
        out, self.degraded = self.degraded, []
        return out


@dataclass
class FusedDetector:
    """The ESC evidence (failsafe/core/detection.py) and the model detector side by side.

    Fusion: either source may report a motor; the first report wins and is returned,
    a later report of the same motor by the other source is only logged."""

    esc: object
    model: ModelDetector | None
    log: list = field(default_factory=list)
    acted: set = field(default_factory=set)
    peak: Peak = field(default_factory=Peak)
    _peak_last_s: float | None = None  # the last judged sample's time (the judged seconds count from it)

    def reset(self) -> None:
        self.esc.reset()
        if self.model is not None:
            self.model.reset()
        self.acted.clear()

    def forget(self, motor: int) -> None:
        self.esc.forget(motor)
        if self.model is not None:
            self.model.forget(motor)
        self.acted.discard(motor)

    def _take(self, detections) -> list[Detection]:
        out = []
        for d in detections:
            self.log.append(d)
            if d.motor not in self.acted:
                self.acted.add(d.motor)
                out.append(d)
        return out

    def on_outputs(self, m) -> bool:
        ok = self.esc.on_outputs(m)
        if self.model is not None:
            fr = self.esc._outputs.fractions if ok and self.esc._outputs is not None else m.fractions
            self.model.on_outputs(m.time_s, fr)
        return ok

    def on_imu(self, time_s, gyro_frd_rad_s, specific_force_frd_m_s2, *, judge: bool = True) -> list[Detection]:
        """``judge`` False (near the ground): the sample keeps the model's timeline, its evidence is dropped."""
        if self.model is None:
            return []
        found = self.model.on_imu(time_s, gyro_frd_rad_s, specific_force_frd_m_s2)
        if not judge:
            self.model.clear_evidence()
            self._peak_last_s = None
            return []
        self._note_peak(time_s)
        return self._take(found)

    def _note_peak(self, time_s: float) -> None:
        st = self.model.state
        if st.time_s != time_s or not st.judged:
            self._peak_last_s = None
            return
        p = self.peak
        gap = 0.0 if self._peak_last_s is None else time_s - self._peak_last_s
        judged_s = p.judged_s + (gap if 0.0 < gap <= self.model.s.max_sample_gap_s else 0.0)
        self._peak_last_s = time_s
        lost = max(p.lost_fraction, max(st.lost_fraction))
        i = max(range(4), key=lambda k: st.cusum_s[k])
        if st.cusum_s[i] > p.cusum_s:
            self.peak = Peak(st.cusum_s[i], i + 1, time_s, judged_s, lost)
        else:
            self.peak = dataclasses.replace(p, judged_s=judged_s, lost_fraction=lost)

    def take_peak(self) -> Peak:
        """The highest CUSUM judged since the last call, and the judged seconds; counting starts again."""
        out, self.peak, self._peak_last_s = self.peak, Peak(), None
        return out

    def on_esc_info(self, m) -> list[Detection]:
        return self._take(self.esc.on_esc_info(m))

    def on_esc_status(self, m) -> list[Detection]:
        return self._take(self.esc.on_esc_status(m))

    def on_statustext(self, text, time_s) -> list[Detection]:
        return self._take(self.esc.on_statustext(text, time_s))

    def take_degraded(self) -> list:
        """The model detector's degraded-motor reports since the last call (warnings, never detections)."""
        return [] if self.model is None else self.model.take_degraded()
