"""``sitl soak``: the model detector's false-alarm rate per flight hour, on healthy flights (issue 20).

Each drawn flight (``sitl/data/soak.toml``) is flown once by the healthy-quad harness
(sitl/analysis/detector_study.py: our physics, the autopilot's controller on the truth state):
aggressive full-speed legs between random waypoints with 3 m/s climbs and drops, mean wind and
gusts, a plant that is not its airframe file (mass, inertia, motor lag), a chipped propeller,
a weak motor, a battery that sags and a payload dropped in flight.  What the detector would
receive is recorded without noise: the truth gyro and specific force at the IMU rate, and the
commanded outputs.  The commands come from the truth state, so they do not depend on the noise.

The detector is then replayed ``replays`` times on each recording, each time with its own IMU
noise and frame vibration, all replays of a flight at once (:func:`replay`, the model
detector's test of failsafe/core/model_detector.py over numpy arrays; tests/test_soak.py holds
it to ``ModelDetector`` fed the same noisy samples).  A replay's CUSUM of its best-fitting motor
does not depend on the threshold, so its peak gives the false engagements at every threshold at
once: the false side of the ROC.  Its detection side comes from drawn real failures (every motor,
motor off and propeller lost, hover and 8 m/s) flown through the same harness, with the CUSUM
trace after the failure kept.

Not in the soak (said in the report): ground contact (the harness flies in the air only: the
daemon does not judge the model below ``detection.model.min_height_m``), and the weak-motor
warning (a warning, never an engagement).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from failsafe.core.model_detector import ModelDetector
from failsafe.core.settings import ModelDetectionSettings, load_settings
from failsafe.model.airframe import Airframe, load_airframe
from failsafe.model.resources import data_file, resolve
from failsafe.model.rotation import tilt_deg
from failsafe.model.specs import ConfigError, load, spec
from sitl.analysis.detector_study import ACCEL_SD_M_S2, GYRO_SD_RAD_S, Flight, Harness, next_waypoint, reached
from sitl.model.config import load_sitl_config
from sitl.model.physics import H_SCALE, P_MASS, X_POS, X_QUAT

CAMPAIGN = data_file("sitl", "soak.toml")
FAILSAFE_CONFIG = data_file("failsafe", "failsafe.toml")


@dataclass(frozen=True)
class SoakCampaign:
    """The drawn healthy flights (sitl/data/soak.toml; each value's unit and source are there)."""

    airframe: str = spec()
    flight_s: float = spec(gt=10.0, le=3600.0, unit="s")
    replays: int = spec(ge=1, le=10000)
    imu_hz: tuple[float, ...] = spec(choices=(100.0, 250.0), min_length=1, unit="Hz")
    wind_max_m_s: float = spec(ge=0.0, le=30.0, unit="m/s")
    gust_sd_max_m_s: float = spec(ge=0.0, le=10.0, unit="m/s")
    mass_scale_range: tuple[float, ...] = spec(length=2, ge=0.5, le=1.5)
    inertia_scale_range: tuple[float, ...] = spec(length=2, ge=0.5, le=1.5)
    motor_lag_scale_range: tuple[float, ...] = spec(length=2, ge=0.1, le=5.0)
    propeller_damage_max: float = spec(ge=0.0, le=0.5)
    propeller_damage_probability: float = spec(ge=0.0, le=1.0)
    weak_motor_loss: float = spec(ge=0.0, le=0.5)
    weak_motor_probability: float = spec(ge=0.0, le=1.0)
    battery_cell_v_range: tuple[float, ...] = spec(length=2, ge=3.0, le=4.35, unit="V")
    battery_sag_probability: float = spec(ge=0.0, le=1.0)
    payload_drop_range: tuple[float, ...] = spec(length=2, ge=0.0, le=0.5)
    payload_drop_probability: float = spec(ge=0.0, le=1.0)
    vibration_accel_max_m_s2: float = spec(ge=0.0, le=20.0, unit="m/s^2")
    vibration_gyro_max_rad_s: float = spec(ge=0.0, le=2.0, unit="rad/s")
    vibration_hz_range: tuple[float, ...] = spec(length=2, ge=1.0, le=2000.0, unit="Hz")


def load_campaign(path=CAMPAIGN) -> SoakCampaign:
    c = load(SoakCampaign, resolve(path))
    for name in ("mass_scale_range", "inertia_scale_range", "motor_lag_scale_range", "battery_cell_v_range",
                 "payload_drop_range", "vibration_hz_range"):  # fmt: skip
        v = getattr(c, name)
        if v[0] > v[1]:
            raise ConfigError(str(path), name, list(v), "[low, high] with low <= high", "is out of order")
    return c


# ---- one drawn flight --------------------------------------------------------------------------------------------
def draw_flight(c: SoakCampaign, seed: int, index: int) -> dict:
    """The conditions of flight ``index`` of campaign seed ``seed`` (JSON-ready, replayable)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, index]))
    u = lambda lo_hi: float(rng.uniform(*lo_hi))  # noqa: E731
    ang = rng.uniform(0.0, 2.0 * math.pi)
    wind = u((0.0, c.wind_max_m_s))
    d = {
        "index": index,
        "imu_hz": float(rng.choice(c.imu_hz)),
        "wind_ned_m_s": [round(wind * math.cos(ang), 3), round(wind * math.sin(ang), 3), 0.0],
        "gust_sd_m_s": round(u((0.0, c.gust_sd_max_m_s)), 3),
        "mass_scale": round(u(c.mass_scale_range), 4),
        "inertia_scale": round(u(c.inertia_scale_range), 4),
        "motor_lag_scale": round(u(c.motor_lag_scale_range), 4),
        "propeller_damage": None,
        "weak_motor": None,
        "battery_cell_v": None,
        "payload_drop": None,
        "flight_seed": int(rng.integers(0, 2**31)),
    }
    if rng.random() < c.propeller_damage_probability:
        d["propeller_damage"] = {"motor": int(rng.integers(1, 5)), "lost": round(u((0.0, c.propeller_damage_max)), 3)}
    if rng.random() < c.weak_motor_probability:
        d["weak_motor"] = {"motor": int(rng.integers(1, 5)), "lost": c.weak_motor_loss}
    if rng.random() < c.battery_sag_probability:
        d["battery_cell_v"] = list(c.battery_cell_v_range[::-1])  # full to sagged over the flight
    if rng.random() < c.payload_drop_probability:
        d["payload_drop"] = {"fraction": round(u(c.payload_drop_range), 3), "at_s": round(u((0.2, 0.8)) * c.flight_s, 1)}
    return d


def _thrust_scales(d: dict, t_s: float, flight_s: float) -> list[float]:
    """Each motor's thrust at its command against the file's: damage, weakness and the battery (thrust ~ V^2 at a
    given output; the autopilot's own voltage compensation is not modelled, so this is the harder case)."""
    s = [1.0] * 4
    for key in ("propeller_damage", "weak_motor"):
        if d[key]:
            s[d[key]["motor"] - 1] *= 1.0 - d[key]["lost"]
    if d["battery_cell_v"]:
        v0, v1 = d["battery_cell_v"]
        v = v0 + (v1 - v0) * min(1.0, t_s / flight_s)
        s = [x * (v / v0) ** 2 for x in s]
    return s


@dataclass
class Recording:
    """What the detector receives in one healthy flight, without noise (float64)."""

    imu_t_s: np.ndarray  # (N,)
    gyro_frd_rad_s: np.ndarray  # (N, 3)
    specific_force_frd_m_s2: np.ndarray  # (N, 3)
    outputs_t_s: np.ndarray  # (M,)
    outputs: np.ndarray  # (M, 4), fractions of w_max as MAVLink carries them (float32)
    events: list  # ("imu" | "out", index into the arrays above), in the order the harness fed them
    saturated_fraction: float = 0.0  # of the samples with a motor commanded at its maximum
    max_tilt_deg: float = 0.0


class _Recorder:
    """Stands in for the harness's detector: keeps what it is fed."""

    def __init__(self):
        self.imu: list = []
        self.out: list = []
        self.order: list = []

    def on_imu(self, t, gyro, sf):
        self.order.append(("imu", len(self.imu)))
        self.imu.append((t, tuple(gyro), tuple(sf)))
        return []

    def on_outputs(self, t, fr):
        self.order.append(("out", len(self.out)))
        self.out.append((t, tuple(fr)))
        return True

    def take_degraded(self):
        return []


def fly(model: Airframe, c: SoakCampaign, d: dict) -> Recording:
    """Fly drawn flight ``d`` once and record the detector's inputs (no noise)."""
    gains = load_sitl_config(data_file("sitl", "sitl.toml")).autopilot
    s = d["motor_lag_scale"]
    flight = Flight(
        imu_hz=d["imu_hz"],
        wind_ned_m_s=tuple(d["wind_ned_m_s"]),
        gust_sd_m_s=d["gust_sd_m_s"],
        mass_scale=d["mass_scale"],
        inertia_scale=d["inertia_scale"],
        motor_time_constant_up_s=model.motor_time_constant_up_s * s,
        motor_time_constant_down_s=model.motor_time_constant_down_s * s,
        gyro_sd_rad_s=0.0,
        accel_sd_m_s2=0.0,
        float32=False,
    )
    settings = load_settings(FAILSAFE_CONFIG).detection.model
    h = Harness(model, gains, settings, flight, d["flight_seed"])
    rec = _Recorder()
    h.detector = rec
    rec.on_outputs(0.0, h.cmd)  # the harness's first command, as its own detector got it
    rng = np.random.default_rng(np.random.SeedSequence(d["flight_seed"]).spawn(1)[0])
    target = np.array((0.0, 0.0, -20.0))
    mass0 = float(h.plant.p[P_MASS])
    dropped = False
    saturated, max_tilt = 0, 0.0
    n = int(round(c.flight_s / h.dt))
    for k in range(n):
        t = k * h.dt
        scales = _thrust_scales(d, t, c.flight_s)
        h.plant.health[:, H_SCALE] = scales
        if d["payload_drop"] and not dropped and t >= d["payload_drop"]["at_s"]:
            h.plant.p[P_MASS] = mass0 * (1.0 - d["payload_drop"]["fraction"])
            dropped = True
        pos = h.plant.x[X_POS : X_POS + 3]
        if reached(pos, target):
            target = next_waypoint(pos, rng)
        h.step(tuple(target), (0.0, 0.0, 0.0), yaw_sp=0.0)
        saturated += max(h.cmd) >= 0.999
        max_tilt = max(max_tilt, tilt_deg(h.plant.x[X_QUAT : X_QUAT + 4]))
    imu = rec.imu
    return Recording(
        np.array([r[0] for r in imu]),
        np.array([r[1] for r in imu]),
        np.array([r[2] for r in imu]),
        np.array([r[0] for r in rec.out]),
        np.array([r[1] for r in rec.out], dtype=np.float32).astype(float),  # ACTUATOR_OUTPUT_STATUS's float32
        rec.order,
        saturated / n,
        max_tilt,
    )


# ---- the detector over many noise draws at once ---------------------------------------------------------------
def noise_for(rec: Recording, d: dict, c: SoakCampaign, replay_seed: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """IMU noise and frame vibration for ``count`` replays: (count, N, 3) gyro and accelerometer additions.
    White noise as the harness draws it, plus each replay's vibration: a sinusoid per axis at a drawn frequency
    (sampled at the IMU rate, so aliased as a real IMU aliases it) with a drawn amplitude and phase."""
    rng = np.random.default_rng(np.random.SeedSequence([replay_seed, d["index"]]))
    t = rec.imu_t_s
    n = len(t)
    g = rng.normal(0.0, GYRO_SD_RAD_S, (count, n, 3))
    a = rng.normal(0.0, ACCEL_SD_M_S2, (count, n, 3))
    f = rng.uniform(*c.vibration_hz_range, (count, 1, 3))
    ph = rng.uniform(0.0, 2.0 * math.pi, (count, 1, 3))
    amp_a = rng.uniform(0.0, c.vibration_accel_max_m_s2, (count, 1, 1))
    amp_g = rng.uniform(0.0, c.vibration_gyro_max_rad_s, (count, 1, 1))
    wave = np.sin(2.0 * math.pi * f * t[None, :, None] + ph)
    return g + amp_g * wave, a + amp_a * wave


def replay(rec: Recording, model: Airframe, settings: ModelDetectionSettings, gyro_noise, accel_noise) -> dict:
    """The model detector's test (ModelDetector._judge) on ``R`` noisy copies of one recording at once.

    Returns per replay: ``peak_best_cusum_s`` (the highest CUSUM of the best-fitting motor while judged: a report at
    any threshold below it), the first report at the settings' threshold (time, motor) and the peak per motor."""
    r_count = gyro_noise.shape[0]
    f32 = lambda v: v.astype(np.float32).astype(np.float64)  # noqa: E731  (MAVLink's float fields)
    gyro = f32(rec.gyro_frd_rad_s[None, :, :] + gyro_noise)
    sf = f32(rec.specific_force_frd_m_s2[None, :, :] + accel_noise)
    det = ModelDetector(settings, model)
    terms = _motor_terms(det, rec)  # noise-free: the commands alone
    s = settings
    ix, iy, iz = det.inertia
    fox, foy, foz = det.friction
    w_sig = np.array(det.sig) * np.array(det.weight)[None, :]  # (4 motors, 4 channels)
    nrm = np.array(det.sig_norm)
    baseline = np.zeros((r_count, 4))
    cusum = np.zeros((r_count, 4))
    peak_best = np.zeros(r_count)
    peak = np.zeros((r_count, 4))
    first_t = np.full(r_count, np.nan)
    first_motor = np.zeros(r_count, dtype=int)
    for k, dt, thrust, tx, ty, tz, hz, hdz, share_n in terms:
        g0, g1 = gyro[:, k - 1, :], gyro[:, k, :]
        ox, oy, oz = ((g0 + g1) * 0.5).T
        ax = (-(oy * iz * oz - oz * iy * oy) - oy * hz - fox * ox + tx) / ix
        ay = (-(oz * ix * ox - ox * iz * oz) + ox * hz - foy * oy + ty) / iy
        az = (-(ox * iy * oy - oy * ix * ox) - foz * oz + tz - hdz) / iz
        raw = np.empty((r_count, 4))
        raw[:, :3] = (g1 - g0) / dt
        raw[:, 0] -= ax
        raw[:, 1] -= ay
        raw[:, 2] -= az
        raw[:, 3] = sf[:, k, 2] + thrust / det.mass
        r = raw - baseline
        p = r @ w_sig.T  # (R, 4 motors)
        lost = p / nrm / share_n
        if thrust >= s.min_thrust_fraction * 4.0 * det.t_hover_n:
            scores = np.where(p > 0.0, p * p / nrm, 0.0)
            best = np.argmax(scores, axis=1)
            cusum = np.maximum(0.0, cusum + (lost - s.cusum_drift) * dt)
            cb = cusum[np.arange(r_count), best]
            peak_best = np.maximum(peak_best, cb)
            peak = np.maximum(peak, cusum)
            new = np.isnan(first_t) & (cb > s.cusum_threshold_s)
            first_t[new] = rec.imu_t_s[k]
            first_motor[new] = best[new] + 1
        else:
            cusum[:] = 0.0
        calm = ~np.any(cusum > 0.0, axis=1)
        a = min(1.0, dt / s.baseline_time_constant_s)
        baseline[calm] += a * (raw[calm] - baseline[calm])
    return {"peak_best_cusum_s": peak_best, "first_report_t_s": first_t, "first_report_motor": first_motor, "peak_cusum_s": peak}


def _motor_terms(det: ModelDetector, rec: Recording) -> list:
    """Per judged IMU sample: (index, dt, thrust, torques, rotor momentum terms) from the commands through the
    detector's own motor model, fed in the order the harness fed it (on_outputs' delay and first-command rule)."""
    out = []
    captured = {}

    def judge(t, dt, g0, g1, sf, mean_w2, dw):
        share_n = np.array([max(det.kt * w2, det.t_hover_n) for w2 in mean_w2])
        out.append((captured["k"], dt, *det.motor_terms(dt, mean_w2, dw), share_n))
        return []

    det._judge = judge  # the same motor model and sample bookkeeping; the test itself is replay()'s
    for kind, i in rec.events:
        if kind == "out":
            det.on_outputs(float(rec.outputs_t_s[i]), rec.outputs[i])
        else:
            captured["k"] = i
            det.on_imu(float(rec.imu_t_s[i]), rec.gyro_frd_rad_s[i], rec.specific_force_frd_m_s2[i])
    return out


def soak_flight(seed: int, index: int, campaign_path: str | None = None, replay_seed: int | None = None) -> dict:
    """Fly drawn flight ``index`` once, replay the detector ``replays`` times: the per-replay peaks (a worker's job)."""
    c = load_campaign(campaign_path or CAMPAIGN)
    model = load_airframe(data_file("failsafe", c.airframe))
    settings = load_settings(FAILSAFE_CONFIG).detection.model
    d = draw_flight(c, seed, index)
    rec = fly(model, c, d)
    g, a = noise_for(rec, d, c, seed if replay_seed is None else replay_seed, c.replays)
    r = replay(rec, model, settings, g, a)
    return {
        "flight": d,
        "samples": int(len(rec.imu_t_s)),
        "saturated_fraction": round(rec.saturated_fraction, 4),
        "max_tilt_deg": round(rec.max_tilt_deg, 1),
        "peak_best_cusum_s": [round(float(v), 6) for v in r["peak_best_cusum_s"]],
        "first_report": [
            None if math.isnan(t) else [round(float(t), 3), int(m)]
            for t, m in zip(r["first_report_t_s"], r["first_report_motor"])
        ],  # fmt: skip
    }


# ---- the drawn real failures ----------------------------------------------------------------------------------------
FAILURE_MOTORS = (1, 2, 3, 4)
FAILURE_KINDS = ("motor_off", "propeller_loss")
FAILURE_SPEEDS_M_S = (0.0, 8.0)


def failure_trace(seed: int, index: int, campaign_path: str | None = None) -> dict:
    """One drawn real failure through the same harness, the detector's threshold out of reach: after the failure,
    per IMU sample, the best-fitting motor and its CUSUM (latency at any threshold), and the latency the shipped
    threshold gives."""
    c = load_campaign(campaign_path or CAMPAIGN)
    model = load_airframe(data_file("failsafe", c.airframe))
    shipped = load_settings(FAILSAFE_CONFIG).detection.model
    n_cases = len(FAILURE_MOTORS) * len(FAILURE_KINDS) * len(FAILURE_SPEEDS_M_S)
    motor = FAILURE_MOTORS[index % 4]
    kind = FAILURE_KINDS[(index // 4) % 2]
    speed = FAILURE_SPEEDS_M_S[(index // 8) % 2]
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1_000_000 + index]))
    imu_hz = float(rng.choice(c.imu_hz))
    gains = load_sitl_config(data_file("sitl", "sitl.toml")).autopilot
    settings = dataclasses.replace(shipped, cusum_threshold_s=1.0)
    flight = Flight(imu_hz=imu_hz, wind_ned_m_s=(5.0, 0.0, 0.0), gust_sd_m_s=1.0)
    ang = rng.uniform(0.0, 2.0 * math.pi)
    vel = (speed * math.cos(ang), speed * math.sin(ang), 0.0)
    h = Harness(model, gains, settings, flight, int(rng.integers(0, 2**31)), vel_ned_m_s=vel)
    p0, v = np.array((0.0, 0.0, -20.0)), np.array(vel)
    n_warm = int(round(1.0 / h.dt))
    trace = []
    for k in range(int(round(1.3 / h.dt))):
        h.step(tuple(p0 + v * k * h.dt), tuple(v), fail=(motor, kind) if k == n_warm else None)
        st = h.detector.state
        if h.failed is not None:
            trace.append((st.time_s - h.failed[2], st.best_motor, st.cusum_s[st.best_motor - 1] if st.judged else 0.0))
    lat = latency_at(trace, motor, shipped.cusum_threshold_s)
    return {"case": {"motor": motor, "kind": kind, "speed_m_s": speed, "imu_hz": imu_hz, "index": index % n_cases},
            "trace": [(round(t, 5), m, round(cs, 6)) for t, m, cs in trace], "latency_s": lat[0], "right_motor": lat[1]}  # fmt: skip


def latency_at(trace, motor: int, threshold_s: float) -> tuple[float | None, bool | None]:
    """The first sample whose best motor's CUSUM exceeds ``threshold_s``: (seconds after the failure, right motor)."""
    for t, best, cs in trace:
        if cs > threshold_s:
            return round(t, 5), best == motor
    return None, None


def upper95_per_hour(events: int, hours: float) -> float:
    """One-sided 95 % upper bound on a Poisson rate (zero events: 3.0/H)."""
    from scipy.stats import chi2

    return float(chi2.ppf(0.95, 2 * (events + 1)) / 2.0 / hours)


def build_report(flights: list[dict], failures: list[dict], c: SoakCampaign, threshold_s: float, seed: int,
                 campaign_path=None) -> dict:  # fmt: skip
    hours = sum(len(f["peak_best_cusum_s"]) for f in flights) * c.flight_s / 3600.0
    peaks = [(p, f["flight"], k) for f in flights for k, p in enumerate(f["peak_best_cusum_s"])]

    def false_at(th):
        return sum(p > th for p, _, _ in peaks)

    false = false_at(threshold_s)
    half = false_at(threshold_s / 2.0)
    near = sorted(((p, fl, k) for p, fl, k in peaks if p > threshold_s / 2.0), key=lambda x: -x[0])
    roc = []
    for scale in (0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0):
        th = threshold_s * scale
        lats = [latency_at(fr["trace"], fr["case"]["motor"], th) for fr in failures]
        got = [t for t, right in lats if t is not None and right]
        roc.append({
            "threshold_s": round(th, 6),
            "false_engagements": false_at(th),
            "false_rate_upper95_per_hour": round(upper95_per_hour(false_at(th), hours), 5),
            "detected_right_fraction": round(len(got) / len(failures), 4) if failures else None,
            "median_latency_ms": round(float(np.median(got)) * 1e3, 2) if got else None,
        })  # fmt: skip
    shipped = [fr for fr in failures if fr["latency_s"] is not None and fr["right_motor"]]
    lat_ms = sorted(fr["latency_s"] * 1e3 for fr in shipped)
    return {
        "seed": seed,
        "campaign": dataclasses.asdict(c),
        "threshold_s": threshold_s,
        "distinct_flights": len(flights),
        "replays_per_flight": c.replays,
        "flight_hours": round(hours, 3),
        "false_engagements": false,
        "false_rate_upper95_per_hour": round(upper95_per_hour(false, hours), 5),
        "half_threshold": {
            "threshold_s": threshold_s / 2.0,
            "false_engagements": half,
            "false_rate_upper95_per_hour": round(upper95_per_hour(half, hours), 5),
        },  # fmt: skip
        "peak_cusum_over_threshold_max": round(max((p for p, _, _ in peaks), default=0.0) / threshold_s, 4),
        "near_misses": [
            {
                "peak_cusum_s": p,
                "flight": fl,
                "replay": k,
                "replay_with": f"sitl soak --replay {fl['index']} --seed {seed}"
                + ("" if campaign_path is None else f" --campaign {campaign_path}"),
            }
            for p, fl, k in near[:50]
        ],  # fmt: skip
        "near_miss_count": len(near),
        "failures": {
            "cases": len(failures),
            "detected_right": len(shipped),
            "median_latency_ms": round(float(np.median(lat_ms)), 2) if lat_ms else None,
            "max_latency_ms": round(max(lat_ms), 2) if lat_ms else None,
        },
        "roc": roc,
        "flights": [
            {
                "index": f["flight"]["index"],
                "engaged_replays": sum(p > threshold_s for p in f["peak_best_cusum_s"]),
                "peak_cusum_s": max(f["peak_best_cusum_s"]),
                "saturated_fraction": f["saturated_fraction"],
                "max_tilt_deg": f["max_tilt_deg"],
                "conditions": f["flight"],
            }
            for f in flights
        ],  # fmt: skip
        "not_in_the_soak": [
            "ground contact: the harness flies in the air; the daemon does not judge the model below "
            "detection.model.min_height_m",
            "the weak-motor warning: never an engagement",
        ],  # fmt: skip
    }


def plot(report: dict, flights: list[dict], out_dir) -> list:
    """The ROC (false engagements per hour against the median detection latency, across thresholds) and the
    replays' peak CUSUM against the threshold."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    th = report["threshold_s"]
    fig, ax = plt.subplots(figsize=(6, 4))
    rows = [r for r in report["roc"] if r["median_latency_ms"] is not None]
    ax.plot([r["median_latency_ms"] for r in rows], [r["false_rate_upper95_per_hour"] for r in rows], "o-")
    for r in rows:
        ax.annotate(f"{r['threshold_s'] * 1e3:g} ms", (r["median_latency_ms"], r["false_rate_upper95_per_hour"]), fontsize=7)
        if abs(r["threshold_s"] - th) < 1e-12:
            ax.plot([r["median_latency_ms"]], [r["false_rate_upper95_per_hour"]], "o", color="r", ms=9, label="shipped threshold")
    ax.legend(fontsize=8)
    ax.set_yscale("log")
    ax.set_xlabel("median detection latency of the drawn failures (ms)")
    ax.set_ylabel("false engagements per hour, upper 95 %")
    ax.set_title(f"Model detector ROC over {report['flight_hours']:.0f} flight hours (labels: CUSUM threshold)", fontsize=9)
    fig.tight_layout()
    p1 = out / "soak_roc.png"
    fig.savefig(p1, dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4))
    peaks = np.array([p for f in flights for p in f["peak_best_cusum_s"]]) / th
    ax.hist(peaks, bins=60)
    ax.axvline(1.0, color="r", label="threshold (engages)")
    ax.axvline(0.5, color="orange", ls="--", label="half (near miss)")
    ax.set_xlabel("peak CUSUM of the best-fitting motor / threshold, per replayed flight")
    ax.set_ylabel("replays")
    ax.legend()
    fig.tight_layout()
    p2 = out / "soak_peaks.png"
    fig.savefig(p2, dpi=110)
    plt.close(fig)
    return [str(p1), str(p2)]


FAILURE_SEEDS = 4  # draws of each of the 16 failure cases (motor x kind x speed): 64 drawn real failures


def main_soak(hours: float, seed: int, jobs: int | None, dask_address: str | None, report_path, plots_dir,
              campaign_path=None, progress: bool = True) -> dict:  # fmt: skip
    """The soak: enough drawn flights for ``hours`` of replayed flight, the drawn failures, the report and plots."""
    import json
    import time
    from pathlib import Path

    from sitl.analysis.montecarlo import map_runs

    t0 = time.monotonic()
    c = load_campaign(campaign_path or CAMPAIGN)
    n = max(1, math.ceil(hours * 3600.0 / (c.flight_s * c.replays)))
    cp = None if campaign_path is None else str(campaign_path)
    flights = map_runs(soak_flight, [(seed, i, cp) for i in range(n)], jobs, dask_address, progress)
    n_fail = len(FAILURE_MOTORS) * len(FAILURE_KINDS) * len(FAILURE_SPEEDS_M_S) * FAILURE_SEEDS
    failures = map_runs(failure_trace, [(seed, i, cp) for i in range(n_fail)], jobs, dask_address, progress)
    threshold = load_settings(FAILSAFE_CONFIG).detection.model.cusum_threshold_s
    report = build_report(flights, failures, c, threshold, seed, cp)
    report["wall_s"] = round(time.monotonic() - t0, 1)
    report_path = Path(report_path)
    report_path.parent.mkdir(parents=True, exist_ok=True)
    if plots_dir is not None:
        report["plots"] = plot(report, flights, plots_dir)
    report_path.write_text(json.dumps(report, indent=1, sort_keys=True))
    return report
