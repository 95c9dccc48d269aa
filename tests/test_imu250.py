"""HIGHRES_IMU above the control rate (issue 10, item 2): the IMU instants between the 10 ms
ticks, each measured from the physics at that instant and sent at the tick in time order,
while the tick's own (sample-closing) HIGHRES_IMU stays exactly as at 100 Hz."""

from __future__ import annotations

import collections
import copy
import dataclasses
import math

import numpy as np
import pytest

from failsafe.model.specs import ConfigError
from sitl.model.config import load_sitl_config
from sitl.model.physics import X_OMEGA, X_QUAT, X_VEL
from sitl.vehicle.core import Vehicle

from .sitl_proc import SITL_CONFIG, MavClient, SitlProcess

BASE = load_sitl_config(SITL_CONFIG)


def _vehicle(hz: float, *, noise: bool = True, seed: int = 3) -> Vehicle:
    """In the air at 10 m with motor 1 failed: the body rates and the specific force change fast."""
    cfg = BASE.replace(
        telemetry=dataclasses.replace(BASE.telemetry, highres_imu_hz=hz),
        start=dataclasses.replace(BASE.start, kind="in_air", pos_ned_m=(0.0, 0.0, -10.0), failed_motors=(1,)),
    )
    if not noise:
        cfg = cfg.replace(noise=dataclasses.replace(cfg.noise, omega_variance_rad2_s2=0.0, accel_variance_m2_s4=0.0))
    return Vehicle(cfg, seed=seed)


@pytest.mark.parametrize("hz, between", [(100.0, []), (250.0, [4000, 8000, 12000, 16000])])
def test_imu_instants_between_ticks_and_the_tick_sample_unchanged(hz, between):
    ref, v = _vehicle(100.0), _vehicle(hz)
    times = []
    for _ in range(100):  # 1 s of sim time
        ref.step()
        v.step()
        # the sample-closing HIGHRES_IMU (and everything else measured at the tick) is bit for bit
        # what the 100 Hz vehicle measures: the same physics and the same noise draws
        assert v.sample == ref.sample
        assert np.array_equal(v.plant.x, ref.plant.x)
        got = [m.t_us for m in v.imu_samples]
        assert got == sorted(got) and all(v.t_us - v.period_us < t < v.t_us for t in got)
        times += got
    assert times[: len(between)] == between
    closing = list(range(10_000, 1_000_001, 10_000))
    wire = sorted(set(times) | set(closing))
    assert len(set(times) & set(closing)) == 0  # the tick's own instant is never sent twice
    if hz == 100.0:
        assert times == []
    else:
        # 1 s: the 4 ms grid has 250 instants, 50 of them on a tick (every 20 ms); the 50 ticks
        # off the grid add their sample-closing message: 300 HIGHRES_IMU on the wire
        grid = [t for t in wire if t % 4000 == 0]
        assert len(grid) == 250 and np.all(np.diff(grid) == 4000)
        assert len(times) == 200 and len(wire) == 300
        assert set(np.diff(wire)) == {2000, 4000}


def test_imu_values_are_the_physics_at_those_instants():
    """Against the plant stepped independently to each instant: the gyro is the true body rate
    plus the tick's white noise (same variance), the specific force the mean acceleration over
    the 4 ms IMU interval, less gravity, in body axes (the accelerometer noise is 0 in the config)."""
    v = _vehicle(250.0)
    sd_gyro = math.sqrt(BASE.noise.omega_variance_rad2_s2)
    g = v.af.gravity_m_s2
    gyro_err, n = [], 0
    prev_vel = v.plant.x[X_VEL : X_VEL + 3].copy()  # velocity at the last 4 ms instant
    for _ in range(150):
        plant = copy.deepcopy(v.plant)
        # the output latency is one period: the command in effect at the tick holds through it
        # (asking for it now pops what step() pops first thing)
        w = v._motor_speeds(v._output_at(v.t_us)[0])
        t_us = v.t_us
        v.step()
        expect = []
        for k in range(1, 11):  # 1 ms physics steps through the tick
            plant.advance(w, 1)
            t = t_us + k * 1000
            if t % 4000:
                continue
            x = plant.x
            vel = x[X_VEL : X_VEL + 3].copy()
            a = (vel - prev_vel) / 0.004
            prev_vel = vel
            if t < v.t_us:
                expect.append((t, x[X_OMEGA : X_OMEGA + 3].copy(), a, x[X_QUAT : X_QUAT + 4].copy()))
        assert np.array_equal(plant.x, v.plant.x)
        assert [m.t_us for m in v.imu_samples] == [e[0] for e in expect]
        for m, (_, om, a, q) in zip(v.imu_samples, expect):
            assert m.quat_wxyz == pytest.approx(tuple(q), abs=1e-12)
            gyro_err += list(np.array(m.gyro_frd_rad_s) - om)
            w_, x_, y_, z_ = q
            r = np.array(
                [
                    [1 - 2 * (y_ * y_ + z_ * z_), 2 * (x_ * y_ - w_ * z_), 2 * (x_ * z_ + w_ * y_)],
                    [2 * (x_ * y_ + w_ * z_), 1 - 2 * (x_ * x_ + z_ * z_), 2 * (y_ * z_ - w_ * x_)],
                    [2 * (x_ * z_ - w_ * y_), 2 * (y_ * z_ + w_ * x_), 1 - 2 * (x_ * x_ + y_ * y_)],
                ]
            )
            sf = r.T @ (a - np.array([0.0, 0.0, g]))
            assert m.specific_force_frd_m_s2 == pytest.approx(tuple(sf), abs=1e-9)
            n += 1
    assert n == 150 * 2
    err = np.array(gyro_err)
    assert abs(err.mean()) < 4 * sd_gyro / math.sqrt(err.size)
    assert err.std() == pytest.approx(sd_gyro, rel=0.1)  # 900 draws: the sd is known to about 2.4 %
    # the vehicle tumbled: the instants between ticks saw the body rates change within each tick
    assert max(abs(e) for e in np.concatenate([m.gyro_frd_rad_s for m in v.imu_samples])) > 1.0


def test_noise_free_imu_between_ticks_is_the_true_rate():
    v = _vehicle(250.0, noise=False)
    plant = copy.deepcopy(v.plant)
    w = v._motor_speeds(v._output_at(v.t_us)[0])
    v.step()
    plant.advance(w, 4)
    assert v.imu_samples[0].t_us == 4000
    assert v.imu_samples[0].gyro_frd_rad_s == tuple(float(o) for o in plant.x[X_OMEGA : X_OMEGA + 3])


@pytest.mark.parametrize("hz", [250.0, 333.333, 500.0, 1000.0, 125.0, 100.0, 50.0, 0.0])
def test_honourable_rates_are_accepted(hz):
    BASE.replace(telemetry=dataclasses.replace(BASE.telemetry, highres_imu_hz=hz))._validate("t", "")


@pytest.mark.parametrize("hz", [300.0, 150.0, 101.0, 999.0])
def test_rates_that_cannot_be_honoured_are_refused(hz):
    cfg = BASE.replace(telemetry=dataclasses.replace(BASE.telemetry, highres_imu_hz=hz))
    with pytest.raises(ConfigError) as e:
        cfg._validate("sitl.toml", "")
    text = str(e.value)
    assert "telemetry.highres_imu_hz" in text and f"{hz}" in text
    assert "1000, 500, 333.333, 250, 200" in text and "100 Hz" in text


@pytest.mark.exclusive  # real time: its timing must not share the cores with another test
@pytest.mark.slow
def test_sitl_run_sends_the_imu_at_250_hz(tmp_path):
    """The real `sitl run` process at highres_imu_hz = 250, real time, over loopback UDP."""
    text = SITL_CONFIG.read_text()
    assert "highres_imu_hz = 100.0" in text
    cfg = tmp_path / "sitl_250.toml"
    cfg.write_text(text.replace("highres_imu_hz = 100.0", "highres_imu_hz = 250.0"))  # its airframe is a shipped file
    gcs, onboard = MavClient(245, 190), MavClient(1, 191)
    sitl = SitlProcess(onboard_remote=onboard.port, gcs_remote=gcs.port, config=cfg)
    try:
        sitl.start()
        msgs = gcs.collect(3.0)
    finally:
        rc = sitl.stop()
        gcs.close()
        onboard.close()
    assert rc == 0, sitl.log_text()
    by_type = collections.defaultdict(list)
    for m in msgs:
        by_type[m.get_type()].append(m)
    t = [m.time_usec for m in by_type["HIGHRES_IMU"]]
    assert all(b > a for a, b in zip(t, t[1:])), "time_usec strictly increasing"
    span_s = (t[-1] - t[0]) * 1e-6
    assert span_s > 2.0
    grid = [x for x in t if x % 4000 == 0]
    closing = [x for x in t if x % 10_000 == 0]
    # 250 Hz on the 4 ms grid (a lost datagram on loopback would show here), plus every tick's
    # sample-closing message: 300 per second of sim time in all
    assert abs(len(grid) - 250 * span_s) <= 2, (len(grid), span_s)
    assert abs(len(closing) - 100 * span_s) <= 2, (len(closing), span_s)
    assert abs(len(t) - 300 * span_s) <= 3, (len(t), span_s)
    # the other streams keep their rates, and the tick's message closes each sample: it follows
    # the tick's ATTITUDE_QUATERNION, and no IMU sample between ticks comes after it
    att = by_type["ATTITUDE_QUATERNION"]
    assert abs(len(att) - 100 * span_s) <= 2
    order = [m for m in msgs if m.get_type() in ("HIGHRES_IMU", "ATTITUDE_QUATERNION")]
    for a, b in zip(order, order[1:]):
        if a.get_type() == "ATTITUDE_QUATERNION":
            assert b.get_type() == "HIGHRES_IMU" and b.time_usec == a.time_boot_ms * 1000


@pytest.mark.slow
def test_loopback_model_detector_uses_the_imu_between_ticks(tmp_path):
    """The real sitl and failsafe processes in lockstep, hover_failure with PWM ESCs (no ESC
    telemetry) at highres_imu_hz = 250: the daemon's model detector names motor 2 on an IMU
    sample between two ticks (its stamp is on the 4 ms grid, not a 10 ms sample), and it lands."""
    import json

    from sitl.harness.loopback import run_loopback
    from sitl.harness.scenario import load_scenario

    sc = load_scenario(SITL_CONFIG.parent / "scenarios" / "hover_failure.toml")
    sitl = {"esc": {"telemetry": "none"}, "telemetry": {"highres_imu_hz": 250.0}, "wind": dict(sc.loopback.sitl["wind"])}
    r = run_loopback(
        dataclasses.replace(sc, loopback=dataclasses.replace(sc.loopback, sitl=sitl)), tmp_path, progress=lambda *a: None
    )[0]
    events = [json.loads(x) for x in (tmp_path / "failsafe.jsonl").read_text().splitlines() if x.startswith("{")]
    det = [e for e in events if e["event"] == "detected"]
    assert len(det) == 1 and det[0]["source"] == "model" and det[0]["motor"] == sc.failed_motor, det
    t_us = round(det[0]["time_s"] * 1e6)
    assert t_us % 4000 == 0 and t_us % 10_000 != 0, t_us
    assert 0.0 < r["detection_latency_ms"] < 10.0, r["detection_latency_ms"]
    assert r["outcome"] == "landed", r
