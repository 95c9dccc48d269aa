"""`sitl soak` (sitl/analysis/soak.py): the vectorised replay of the model detector is held to ModelDetector fed the
same noisy samples, the campaign file is strict, and the command runs as a fresh process."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
from numpy.testing import assert_allclose

from failsafe.core.model_detector import ModelDetector
from failsafe.core.settings import load_settings
from failsafe.model.airframe import load_airframe
from failsafe.model.specs import ConfigError
from sitl.analysis.soak import (
    CAMPAIGN,
    draw_flight,
    fly,
    latency_at,
    load_campaign,
    noise_for,
    replay,
    upper95_per_hour,
)

from .conftest import FAILSAFE_DATA, SITL_DATA

SETTINGS = load_settings(FAILSAFE_DATA / "failsafe.toml").detection.model


def _short(tmp_path, **changes):
    text = CAMPAIGN.read_text()
    for key, value in changes.items():
        lines = [ln for ln in text.splitlines() if not ln.startswith(f"{key} ")]
        text = "\n".join(lines) + f"\n{key} = {value}\n"
    path = tmp_path / "soak.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("index", [0, 3])  # a 100 Hz and a 250 Hz draw of seed 5
def test_the_vectorised_replay_is_the_model_detector(index):
    """Three noisy copies of a drawn flight (20 s, wind, a mismatched plant, vibration): replay() gives the same peak
    CUSUMs and the same first report as ModelDetector fed each copy sample by sample, at a threshold low enough
    that it reports."""
    c = dataclasses.replace(load_campaign(), flight_s=20.0)
    model = load_airframe(FAILSAFE_DATA / c.airframe)
    d = draw_flight(c, 5, index)
    rec = fly(model, c, d)
    g, a = noise_for(rec, d, c, 11, 3)
    settings = dataclasses.replace(SETTINGS, cusum_threshold_s=2e-4, cusum_drift=0.15, degraded_fraction=0.0)
    got = replay(rec, model, settings, g, a)
    for r in range(3):
        det = ModelDetector(settings, model)
        peak, first = np.zeros(4), None
        for kind, i in rec.events:
            if kind == "out":
                det.on_outputs(float(rec.outputs_t_s[i]), rec.outputs[i])
                continue
            gyro = (rec.gyro_frd_rad_s[i] + g[r, i]).astype(np.float32).astype(float)
            sf = (rec.specific_force_frd_m_s2[i] + a[r, i]).astype(np.float32).astype(float)
            reports = det.on_imu(float(rec.imu_t_s[i]), tuple(gyro), tuple(sf))
            if det.state.judged:
                peak = np.maximum(peak, det.state.cusum_s)
            if reports and first is None:
                first = (reports[0].time_s, reports[0].motor)
        assert_allclose(got["peak_cusum_s"][r], peak, rtol=1e-9, atol=1e-12)
        assert first is not None, "the low threshold should report"
        assert (got["first_report_t_s"][r], got["first_report_motor"][r]) == pytest.approx(first)
    print(d["imu_hz"], "Hz: peaks", got["peak_best_cusum_s"])


def test_the_rate_bound_and_the_latency_of_a_trace():
    assert upper95_per_hour(0, 200.0) == pytest.approx(2.9957 / 200.0, rel=1e-4)  # zero events: about 3/H
    assert upper95_per_hour(1, 100.0) == pytest.approx(4.7439 / 100.0, rel=1e-4)
    trace = [(0.004, 2, 0.001), (0.008, 3, 0.004), (0.012, 2, 0.02)]
    assert latency_at(trace, 2, 0.003) == (0.008, False)  # the first crossing named motor 3
    assert latency_at(trace, 2, 0.01) == (0.012, True)
    assert latency_at(trace, 2, 1.0) == (None, None)


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("replays", "0", r"replays = 0 is out of range"),
        ("imu_hz", "[100.0, 200.0]", r"imu_hz\[1\] = 200.0"),
        ("mass_scale_range", "[1.1, 0.9]", r"mass_scale_range = \[1.1, 0.9\] is out of order \(allowed: \[low, high\]"),
        ("wind_max_m_s", "40.0", r"wind_max_m_s = 40.0 is out of range"),
        ("gusts", "1.0", r"gusts = 1.0 is an unknown key"),
    ],
)
def test_a_bad_campaign_names_the_key(tmp_path, key, value, match):
    with pytest.raises(ConfigError, match=match):
        load_campaign(_short(tmp_path, **{key: value}))


@pytest.mark.slow
def test_sitl_soak_reports_rates_near_misses_roc_and_plots_as_a_fresh_process(tmp_path):
    """`sitl soak` on a short campaign (20 s flights, 4 replays): 0.1 flight hours from 5 drawn flights, the
    rate's upper bound, the half-threshold rate, the ROC, the 64 drawn real failures and both plots; `--replay`
    flies one again; bad flags are named."""
    campaign = _short(tmp_path, flight_s="20.0", replays="4")
    report = tmp_path / "soak.json"
    cmd = [sys.executable, "-m", "sitl", "soak", "--campaign", str(campaign), "--seed", "3", "--jobs", "2"]
    r = subprocess.run([*cmd, "--hours", "0.1", "--report", str(report), "--plots", str(tmp_path / "plots")],
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    print(r.stdout)
    data = json.loads(report.read_text())
    assert data["distinct_flights"] == 5 and data["flight_hours"] == pytest.approx(5 * 4 * 20 / 3600.0, abs=1e-3)
    rate = upper95_per_hour(data["false_engagements"], data["flight_hours"])
    assert data["false_rate_upper95_per_hour"] == pytest.approx(rate, rel=1e-2)
    assert data["half_threshold"]["false_engagements"] >= data["false_engagements"]
    assert data["near_miss_count"] == len(data["near_misses"]) or data["near_miss_count"] > 50
    assert len(data["roc"]) == 9 and data["threshold_s"] == SETTINGS.cusum_threshold_s
    falses = [row["false_engagements"] for row in data["roc"]]
    assert falses == sorted(falses, reverse=True)  # a higher threshold never engages more
    assert data["failures"]["cases"] == 64 and data["failures"]["detected_right"] == 64, data["failures"]
    assert all((tmp_path / "plots" / name).stat().st_size > 10_000 for name in ("soak_roc.png", "soak_peaks.png"))
    assert f"soak: {data['flight_hours']:.1f} flight hours (5 drawn flights x 4 replays of 20 s)" in r.stdout
    one = subprocess.run([*cmd, "--replay", "2"], capture_output=True, text=True, timeout=120)
    assert one.returncode == 0, one.stderr
    assert json.loads(one.stdout.splitlines()[0])["index"] == 2 and len(one.stdout.splitlines()) == 5
    for flags, match in ((["--hours", "0", "--report", str(report)], "--hours: hours = 0.0 is out of range"),
                         (["--hours", "1"], "--report: report = None is missing"),
                         (["--replay", "-1"], "--replay: replay = -1 is out of range"),
                         (["--campaign", str(tmp_path / "nope.toml"), "--hours", "1", "--report", str(report)],
                          "nope.toml' does not exist (allowed: an existing TOML file)")):  # fmt: skip
        bad = subprocess.run([*cmd, *flags], capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and match in bad.stderr, bad.stderr


def test_the_shipped_campaign_loads():
    c = load_campaign(SITL_DATA / "soak.toml")
    assert c.flight_s == 120.0 and c.replays == 50 and set(c.imu_hz) == {100.0, 250.0}
