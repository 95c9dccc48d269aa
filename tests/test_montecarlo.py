"""sitl montecarlo: draws, determinism across jobs and Dask, exact replay of a failed case."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from sitl.analysis.montecarlo import (
    build_report,
    build_scenario,
    by_factor,
    campaign,
    draw_case,
    run_case,
    scenario_dict,
    wilson,
    write_failed,
)

ROOT = Path(__file__).resolve().parent.parent
SITL = Path(sys.executable).parent / "sitl"
RUNS = 6


def test_draws_are_per_run_and_inside_the_envelope():
    cases = [draw_case(7, i) for i in range(300)]
    assert draw_case(7, 123) == cases[123]  # depends on (seed, index) alone
    assert draw_case(8, 123) != cases[123]
    for c in cases:
        assert 5.0 <= c["altitude_m"] <= 30.0
        assert 0.0 <= c["horizontal_speed_m_s"] <= 10.0 and abs(c["vertical_speed_m_s"]) <= 2.0
        assert c["tilt_deg"] <= 20.0 and math.hypot(*c["omega_frd_rad_s"]) <= 2.0 + 1e-9
        assert 0.0 <= c["wind_m_s"] <= 6.0 and 0.9 <= c["mass_scale"] <= 1.1
        assert all(0.8 <= s <= 1.2 for s in c["inertia_scale"])
        assert 0.02 <= c["motor_time_constant_s"] <= 0.06
        assert 0.0 <= c["link_delay_s"] <= 0.03 and 0.0 <= c["link_loss"] <= 0.1
    assert {c["frame"] for c in cases} == {"+", "x"}
    assert {c["failure_kind"] for c in cases} == {"motor_off", "propeller_loss"}
    assert {c["esc_rate_hz"] > 0 for c in cases} == {True, False}
    assert sum(c["horizontal_speed_m_s"] == 0.0 for c in cases) > 30  # hover cases


def test_wilson_interval():
    lo, hi = wilson(990, 1000)
    # the closed form, as a check of the library call
    n, p, z = 1000, 0.99, 1.959963984540054
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert lo == pytest.approx(c - h, abs=1e-9) and hi == pytest.approx(c + h, abs=1e-9)


@pytest.fixture(scope="module")
def local_results():
    return campaign(RUNS, 11, jobs=1, progress=False)


@pytest.mark.slow
def test_same_report_for_any_jobs(local_results):
    two = campaign(RUNS, 11, jobs=2, progress=False)
    assert json.dumps(build_report(two, 11, []), sort_keys=True) == json.dumps(
        build_report(local_results, 11, []), sort_keys=True
    )
    table = by_factor([r["row"] for r in local_results])
    for name, cells in table.items():
        assert sum(c["runs"] for c in cells.values()) == RUNS, name


@pytest.mark.slow
def test_dask_local_cluster_gives_the_same_report(local_results):
    distributed = pytest.importorskip("dask.distributed", reason="dask is not installed: pip install -e '.[dask]'")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        via_dask = campaign(RUNS, 11, dask_address=cluster.scheduler_address, progress=False)
    assert json.dumps(build_report(via_dask, 11, []), sort_keys=True) == json.dumps(
        build_report(local_results, 11, []), sort_keys=True
    )


@pytest.mark.slow
def test_a_failed_case_replays_exactly(tmp_path):
    # campaign seed 1, run 2 is a crash (a 6 m failure with a 35 ms motor, 55 ms reaction)
    r = run_case(1, 2)
    assert not r["row"]["survived"], r["row"]
    (path,) = write_failed([r], tmp_path / "failed")
    out = tmp_path / "replay.json"
    proc = subprocess.run(
        [str(SITL), "scenario", path, "--offline", "--report", str(out)], cwd=tmp_path, capture_output=True, text=True
    )
    assert proc.returncode == 1, proc.stderr  # `sitl scenario` exits 1 when the vehicle did not land
    replay = json.loads(out.read_text())
    assert replay["outcome"] == r["row"]["outcome"]
    assert replay["touchdown_speed_m_s"] == r["row"]["touchdown_speed_m_s"]
    assert replay["max_altitude_loss_m"] == r["row"]["altitude_lost_m"]


@pytest.mark.slow
def test_cli_writes_report_plots_and_rejects_bad_runs(tmp_path):
    report = tmp_path / "mc" / "report.json"
    r = subprocess.run(
        [
            str(SITL),
            "montecarlo",
            "--runs",
            "2",
            "--seed",
            "5",
            "--jobs",
            "1",
            "--report",
            str(report),
            "--plots",
            str(tmp_path / "plots"),
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert "Wilson 95 %" in r.stdout
    data = json.loads(report.read_text())
    assert data["runs"] == 2 and len(data["cases"]) == 2
    assert len(data["failed_cases"]) == 2 - data["survived"]
    assert (tmp_path / "plots" / "survival_vs_factors.png").stat().st_size > 1000
    assert (tmp_path / "plots" / "cases_projection.png").stat().st_size > 1000
    bad = subprocess.run([str(SITL), "montecarlo", "--runs", "0", "--report", str(report)], capture_output=True, text=True)
    assert bad.returncode != 0 and "runs = 0 is out of range" in bad.stderr


def test_a_loopback_case_is_the_drawn_case_on_the_relay(tmp_path):
    """--loopback's scenario: the drawn case as an in-air start, the drawn link on the relay
    both ways (delay + uniform 0..jitter as offline), loadable and flyable as written."""
    from sitl.analysis.montecarlo import (
        build_scenario,
        loopback_design_delay_s,
        loopback_indices,
        loopback_lockstep,
        loopback_scenario_dict,
    )
    from sitl.harness.loopback import check_honoured

    assert loopback_indices(1000, 5) == [0, 250, 500, 749, 999]
    assert loopback_indices(7, 1) == [0] and loopback_indices(3, 3) == [0, 1, 2] and loopback_indices(9, 0) == []
    with pytest.raises(ValueError, match="loopback = 4 is out of range"):
        loopback_indices(3, 4)
    c = draw_case(1, 0)
    sc = build_scenario(loopback_scenario_dict(c, 1, tmp_path), tmp_path)
    check_honoured(sc)  # nothing the real processes could not fly as written
    lb = sc.loopback
    assert lb.start == "air" and lb.failure_kind == c["failure_kind"] and sc.failed_motor == c["failed_motor"]
    assert sc.start.reaction_delay_s == 0.0 and sc.actuation.command_delay_s == 0.0 and sc.actuation.loss_fraction == 0.0
    assert sc.actuation.motor_time_constant_up_s == c["motor_time_constant_s"]
    assert sc.mismatch.mass_scale == c["mass_scale"]
    for imp in (lb.link.to_daemon, lb.link.to_vehicle):
        assert imp.delay_s - imp.jitter_s == pytest.approx(c["link_delay_s"], abs=1e-4)
        assert imp.delay_s + imp.jitter_s == pytest.approx(c["link_delay_s"] + c["link_jitter_s"], abs=2e-4)
        assert imp.loss == pytest.approx(c["link_loss"], abs=1e-4)
    assert lb.sitl["wind"]["wind_ned_m_s"] == c["wind_ned_m_s"] and lb.sitl["wind"]["gust_sd_m_s"] == c["gust_sd_m_s"]
    assert lb.sitl["esc"]["telemetry"] == ("none" if c["esc_rate_hz"] == 0.0 else "dshot")
    assert lb.sitl["telemetry"]["highres_imu_hz"] == c["imu_hz"]
    assert (
        lb.sitl["telemetry"]["actuator_output_status_hz"] == 100.0
    )  # as the daemon asks for it, long before a failure in flight
    # 20.9 ms + up to 5.5 ms each way: the daemon would have redesigned for 50 ms while monitoring
    assert lb.failsafe["control"]["loop_delay_s"] == loopback_design_delay_s(c) == pytest.approx(0.05)
    assert not loopback_lockstep(c)  # a lossy, delaying link flies in real time
    assert loopback_lockstep({**c, "link_loss": 0.0, "link_delay_s": 0.001, "link_jitter_s": 0.0005})


@pytest.mark.exclusive  # real time: its timing must not share the cores with another test
@pytest.mark.slow
def test_cli_loopback_flies_a_drawn_case_with_the_real_processes(tmp_path):
    """`sitl montecarlo --loopback 1`: run 0 of seed 1 (5.8 m, 3 m/s, '+' frame, propeller lost,
    no ESC telemetry, 21 ms +- 5.5 ms and 4 % loss each way) flown by `sitl run`, `sitl relay`
    and `failsafe run` in real time; the offline part of the report is the one without it."""
    report = tmp_path / "lb" / "report.json"
    r = subprocess.run(
        [str(SITL), "montecarlo", "--runs", "1", "--seed", "1", "--jobs", "1", "--loopback", "1", "--report", str(report)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=400,
    )
    assert r.returncode == 0, r.stderr
    assert "loopback: " in r.stdout and "cases agree with offline" in r.stdout
    data = json.loads(report.read_text())
    lb = data.pop("loopback")
    (row,) = lb["cases"]
    assert row["index"] == 0 and row["clock"] == "real time" and row["error"] == "", row
    assert row["offline_outcome"] == data["cases"][0]["outcome"]
    assert row["loopback_outcome"] in ("landed", "crashed", "diverged", "timeout")
    assert row["agree"] == ((row["loopback_outcome"] == "landed") == data["cases"][0]["survived"])
    assert row["loopback_detected_motor"] == row["failed_motor"], row  # the daemon's own detector, no ESC telemetry
    assert 0.0 < row["loopback_detection_latency_ms"] <= 500.0
    assert row["relay_dropped_to_daemon"] > 0  # the drawn loss is on the relay
    assert row["false_second_failures"] == [] and lb["false_second_failures"] == 0  # one motor failed, one reported
    assert "false second failures 0" in r.stdout
    assert (
        lb["runs"] == 1 and lb["both_landed"] + lb["offline_only_landed"] + lb["loopback_only_landed"] + lb["neither_landed"] == 1
    )
    assert Path(row["scenario"]).exists()
    # the offline part does not depend on --loopback
    plain = campaign(1, 1, jobs=1, progress=False)
    assert json.dumps(build_report(plain, 1, data["failed_cases"]), sort_keys=True) == json.dumps(data, sort_keys=True)


@pytest.mark.slow
def test_cli_bound_says_which_cases_were_survivable(tmp_path):
    """`sitl montecarlo --bound K` (docs/sitl.md): the bound of one drawn case, classified, in the
    report's bound section, with the loop's survival of the survivable cases (about 30 s)."""
    pytest.importorskip("casadi", reason="the [analysis] extra (casadi) is not installed")
    report = tmp_path / "mc" / "report.json"
    r = subprocess.run(
        [str(SITL), "montecarlo", "--runs", "2", "--seed", "2026", "--jobs", "1", "--bound", "1", "--report", str(report)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert re.search(r"^bound: \d of 1 solved cases were survivable", r.stdout, re.M), r.stdout
    b = json.loads(report.read_text())["bound"]
    (case,) = b["cases_detail"]
    assert case["index"] == 0 and case["error"] == "" and case["solve_status"] == "Solve_Succeeded"
    assert b["survivable"] + b["not_survivable"] + b["errors"] == 1
    assert case["survivable"] == (case["recoverable"] and case["clearance_m"] > 0.0)
    assert abs(case["resimulated_altitude_loss_m"] - case["bound_altitude_loss_m"]) < 0.01
    assert case["bound_altitude_loss_m"] <= case["loop_altitude_loss_m"] + 1e-6
    bad = subprocess.run(
        [str(SITL), "montecarlo", "--runs", "2", "--bound", "3", "--report", str(report)], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "bound = 3 is out of range (allowed: 0..2 (at most --runs))" in bad.stderr, bad.stderr


WIDE_KEYS = (
    "mass_scale",
    "thrust_coeff_scale",
    "inertia_scale",
    "lag_up_scale",
    "lag_down_scale",
    "hover_thrust_scale",
    "model_error",
)


def test_wide_model_error_redraws_only_the_plant_and_is_flown_as_drawn():
    """Issue 18: --model-error wide draws mass and thrust coefficient +-15 %, inertia +-25 % and the lag +-50 % from a
    second stream; every other factor is the shipped draw's, and the scenario's plant carries them."""
    for i in range(20):
        a, b = draw_case(2026, i), draw_case(2026, i, "wide")
        same = {k: v for k, v in a.items() if k not in WIDE_KEYS}
        assert same == {k: v for k, v in b.items() if k not in WIDE_KEYS}
        assert 0.85 <= b["mass_scale"] <= 1.15 and 0.85 <= b["thrust_coeff_scale"] <= 1.15
        assert all(0.75 <= v <= 1.25 for v in b["inertia_scale"]) and 0.5 <= b["lag_up_scale"] <= 1.5
        assert b["hover_thrust_scale"] == pytest.approx(b["mass_scale"] / b["thrust_coeff_scale"])
        assert a["thrust_coeff_scale"] == 1.0 and a["lag_up_scale"] == a["lag_down_scale"] == 1.0
    c = draw_case(2026, 3, "wide")
    sc = build_scenario(scenario_dict(c, 2026, 0.03))
    tau = c["motor_time_constant_s"]
    assert sc.mismatch.thrust_coeff_scale == c["thrust_coeff_scale"] and sc.mismatch.mass_scale == c["mass_scale"]
    assert sc.mismatch.motor_time_constant_up_s == pytest.approx(tau * c["lag_up_scale"])
    assert sc.mismatch.motor_time_constant_down_s == pytest.approx(tau * c["lag_down_scale"])
    assert sc.actuation.motor_time_constant_up_s == tau  # the daemon's file keeps the drawn lag
    with pytest.raises(ValueError, match="model_error = 'huge' is not one of"):
        draw_case(1, 0, "huge")


@pytest.mark.slow
def test_a_learned_model_is_what_the_estimator_finds_in_the_plant(tmp_path):
    """--model learned: the loop is designed on the file with the hover thrust the daemon's estimator learns in the
    case's plant (6 s of hover in its wind) -- within 3 % of the truth here -- and --model plant on the plant."""
    learned = run_case(2026, 4, "wide", "learned")["row"]
    assert learned["model"] == "learned"
    assert learned["learned_hover_thrust_scale"] == pytest.approx(learned["hover_thrust_scale"], rel=0.03)
    plant = run_case(2026, 4, "wide", "plant")["row"]
    assert plant["model"] == "plant" and "learned_hover_thrust_scale" not in plant
    with pytest.raises(ValueError, match="model = 'guess' is not one of"):
        run_case(2026, 4, "wide", "guess")


@pytest.mark.slow
def test_cli_flies_the_wide_model_error_with_the_learned_model_as_a_fresh_process(tmp_path):
    report = tmp_path / "mc" / "report.json"
    cmd = [str(SITL), "montecarlo", "--runs", "2", "--seed", "2026", "--jobs", "1", "--model-error", "wide", "--model", "learned"]
    r = subprocess.run([*cmd, "--report", str(report)], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "heavier (needs >= the file's thrust per weight)" in r.stdout and "lighter" in r.stdout
    data = json.loads(report.read_text())
    assert data["model_error"] == "wide" and data["model"] == "learned"
    hl = data["heavier_lighter"]
    assert hl["heavier"]["runs"] + hl["lighter"]["runs"] == 2
    assert all("learned_hover_thrust_scale" in c for c in data["cases"])
    bad = subprocess.run([*cmd[:-1], "perfect", "--report", str(report)], capture_output=True, text=True)
    assert bad.returncode == 2 and "--model: invalid choice: 'perfect'" in bad.stderr
