"""The paper's case studies, offline, with the paper's gains (acceptance of the foundation)."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from sitl.harness.offline import run_offline
from sitl.harness.scenario import load_scenario

from .conftest import SITL_DATA

SCEN = SITL_DATA / "scenarios"


def run(name, **over):
    return run_offline(load_scenario(SCEN / f"{name}.toml").with_overrides(**over))[0]


@pytest.fixture(scope="module")
def case_a_paper():
    return run("case_a", controller="paper_pid", gyroscopics="paper")


def test_case_a_paper(case_a_paper):
    r = case_a_paper
    assert r["outcome"] == "landed"
    assert r["max_position_error_m"] <= 0.020
    assert r["max_abs_attitude_error_after_1s_deg"] <= 0.15
    assert abs(r["steady_yaw_rate_rad_s"] - 7.47) <= 0.15
    assert r["yaw_rate_settling_s"] <= 1.0
    assert r["max_abs_uncontrolled_angle_deg"] <= 0.25
    assert 5440.0 <= r["motor_speed_rpm_min"] <= r["motor_speed_rpm_max"] <= 5480.0
    assert r["saturated_steps"] == 0


def test_case_b_paper():
    r = run("case_b", controller="paper_pid", gyroscopics="paper")
    assert r["outcome"] == "landed"
    assert r["max_position_error_m"] <= 0.12


def test_case_c_paper():
    r = run("case_c", controller="paper_pid", gyroscopics="paper")
    assert r["outcome"] == "landed"
    assert r["max_position_error_m"] <= 0.08


@pytest.mark.parametrize("case", ["case_a", "case_c"])
def test_paper_pid_diverges_under_physical_gyroscopics(case):
    """Guard on the physics' sign: the paper's loop leaves roll to internal dynamics that the
    physical rotor momentum makes unstable (design.md)."""
    r, rec = run_offline(load_scenario(SCEN / f"{case}.toml").with_overrides(controller="paper_pid", gyroscopics="physical"))
    assert r["outcome"] in ("diverged", "crashed")
    a = rec.arrays()
    roll_deg = np.degrees(np.abs(a["uncontrolled_angle_rad"]))
    assert roll_deg.max() > 45.0
    assert a["t_s"][np.argmax(roll_deg > 45.0)] < 2.5


def test_same_seed_same_report():
    a = run("case_b", controller="paper_pid", gyroscopics="paper", seed=7)
    b = run("case_b", controller="paper_pid", gyroscopics="paper", seed=7)
    a.pop("wall_time_s"), b.pop("wall_time_s")
    assert a == b


def test_cli_writes_report_and_plots(tmp_path):
    report = tmp_path / "r.json"
    plots = tmp_path / "plots"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "sitl",
            "scenario",
            str(SCEN / "case_c.toml"),
            "--offline",
            "--gyroscopics",
            "paper",
            "--controller",
            "paper_pid",
            "--seed",
            "3",
            "--report",
            str(report),
            "--plots",
            str(plots),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert "max_position_error_m" in proc.stdout
    data = json.loads(report.read_text())
    keys = {
        "scenario",
        "controller",
        "gyroscopics",
        "mode",
        "outcome",
        "max_position_error_m",
        "rms_position_error_m",
        "max_position_error_after_1s_m",
        "max_abs_attitude_error_after_1s_deg",
        "max_abs_uncontrolled_angle_deg",
        "steady_yaw_rate_rad_s",
        "yaw_rate_settling_s",
        "motor_speed_rpm_min",
        "motor_speed_rpm_max",
        "saturated_steps",
        "touchdown_speed_m_s",
        "touchdown_position_error_m",
        "sim_time_s",
        "wall_time_s",
    }
    assert keys <= set(data)
    assert data["scenario"] == "case_c" and data["gyroscopics"] == "paper" and data["seed"] == 3 and data["mode"] == "offline"
    png = plots / "fig3.png"
    assert png.stat().st_size > 20_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_bad_scenario_names_field(tmp_path):
    bad = tmp_path / "bad.toml"
    text = (SCEN / "case_a.toml").read_text().replace("control_period_s = 0.01", "control_period_s = -0.01")
    bad.write_text(text)  # its airframe and gains are the shipped ones (failsafe:...), found from anywhere
    proc = subprocess.run([sys.executable, "-m", "sitl", "scenario", str(bad), "--offline"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "control_period_s = -0.01 is out of range" in proc.stderr


def test_touchdown_is_soft(case_a_paper):
    assert case_a_paper["touchdown_speed_m_s"] <= 0.5
    assert case_a_paper["touchdown_position_error_m"] <= 0.05
    assert math.isfinite(case_a_paper["wall_time_s"])
