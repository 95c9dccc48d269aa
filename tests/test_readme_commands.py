"""Every command the README shows runs here as a fresh process, with its documented flags.

A fresh process is what catches an import cycle that the test suite's own import order
hides (``failsafe design`` crashed on one).  The loopback commands (``sitl scenario`` without
``--offline``, ``sitl run``, ``failsafe run``, ``failsafe inject``, ``failsafe plot``) run as
processes in ``test_loopback.py``, ``test_sitl_process.py`` and ``test_daemon_input.py``; the
dialect's regeneration check in ``test_mavlink_dialect.py``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess

import pytest

from sitl.harness.loopback import BIN

from .conftest import ROOT, SITL_DATA

README = (ROOT / "README.md").read_text()


def run(*args, timeout=300):
    return subprocess.run(list(args), cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_readme_names_the_commands_tested_here():
    for cmd in (
        "failsafe airframe",
        "failsafe design --airframe",
        "sitl scenario",
        "--offline",
        "sitl min-altitude",
        "sitl table",
    ):
        assert cmd in README, cmd


@pytest.mark.parametrize("tool", ["failsafe", "sitl"])
def test_help(tool):
    r = run(str(BIN / tool), "--help")
    assert r.returncode == 0, r.stderr
    assert "usage:" in r.stdout


@pytest.mark.parametrize("airframe", ["paper.toml", "paper_x.toml"])
def test_failsafe_airframe(airframe):
    r = run(str(BIN / "failsafe"), "airframe", f"failsafe/data/airframes/{airframe}")
    assert r.returncode == 0, r.stderr
    assert "birotor thrust-to-weight 1.214" in r.stdout
    assert "steady birotor spin" in r.stdout


@pytest.mark.parametrize(
    "args",
    [
        ["--airframe", "failsafe/data/airframes/paper.toml"],
        [
            "--airframe",
            "failsafe/data/airframes/paper_x.toml",
            "--failed-motor",
            "1",
            "--control-period",
            "0.01",
            "--loop-delay",
            "0.05",
        ],
        [
            "--airframe",
            "failsafe/data/airframes/paper_x.toml",
            "--gains",
            "failsafe/data/controllers/reduced_attitude.toml",
            "--failed-motor",
            "3",
        ],
    ],
)
def test_failsafe_design(args):
    r = run(str(BIN / "failsafe"), "design", *args)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
    out = r.stdout
    assert "stable over thrust 0.8-1.2 and mass +-10%: yes" in out
    assert re.search(r"margins at the torque input: gain x[0-9.]+ \.\. x\S+, phase [0-9.]+ deg", out)
    lag = re.search(
        r"true motor lag for which these gains stay stable: ([0-9.]+) \.\. ([0-9.]+) ms \(designed for ([0-9.]+) ms\)", out
    )
    assert lag and float(lag.group(1)) <= float(lag.group(3)) < float(lag.group(2))


def test_sitl_scenario_offline_with_every_documented_flag(tmp_path):
    r = run(
        str(BIN / "sitl"), "scenario", "sitl/data/scenarios/case_a.toml", "--offline",
        "--controller", "paper_pid", "--gyroscopics", "paper", "--seed", "0",
        "--report", str(tmp_path / "case_a.json"), "--plots", str(tmp_path / "case_a"),
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    report = json.loads((tmp_path / "case_a.json").read_text())
    assert report["outcome"] == "landed" and report["controller"] == "paper_pid" and report["gyroscopics"] == "paper"
    assert report["max_position_error_m"] <= 0.020
    assert list((tmp_path / "case_a").glob("*.png"))


def test_sitl_table_rewrites_the_readme_block(tmp_path):
    scen = tmp_path / "scenarios"
    scen.mkdir()
    for name in ("case_a.toml", "hover_transient.toml"):
        text = (SITL_DATA / "scenarios" / name).read_text()
        (scen / name).write_text(text)
    readme = tmp_path / "README.md"
    shutil.copy(ROOT / "README.md", readme)
    r = run(str(BIN / "sitl"), "table", "--scenarios", str(scen), "--readme", str(readme))
    assert r.returncode == 0, r.stdout + r.stderr
    block = readme.read_text().split("<!-- comparison-table:begin")[1].split("<!-- comparison-table:end")[0]
    assert "| `case_a` | offline |" in block and "| `hover_transient` | offline |" in block
    assert "`hover_failure`" not in block  # only the scenarios asked for


@pytest.mark.slow
def test_sitl_min_altitude(tmp_path):
    r = run(
        str(BIN / "sitl"), "min-altitude", "sitl/data/scenarios/hover_failure.toml",
        "--low", "1.0", "--high", "3.0", "--tolerance", "1.5", "--work-dir", str(tmp_path), timeout=900,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(r"^result: (survived from the lowest altitude tried|minimum survivable hover altitude)", r.stdout, re.M), (
        r.stdout
    )


@pytest.mark.slow
def test_sitl_envelope_rewrites_the_readme_block(tmp_path):
    readme = tmp_path / "README.md"
    shutil.copy(ROOT / "README.md", readme)
    r = run(str(BIN / "sitl"), "envelope", "--resolution-ms", "25", "--readme", str(readme), timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    block = readme.read_text().split("<!-- envelope-table:begin")[1].split("<!-- envelope-table:end")[0]
    assert "| 20 ms |" in block and "| 80 ms |" in block
    assert re.search(r"\| 30 ms \| \d+ ms \(\d\.\d\d m\)", block), block


@pytest.mark.slow
def test_make_demo_command_lands(tmp_path):
    """`make demo` runs exactly this: the quad-X hover failure with its motor lag, in wind, in loopback."""
    makefile = (ROOT / "Makefile").read_text()
    assert "sitl scenario sitl:scenarios/hover_failure_x.toml --report out/demo/hover_failure_x.json --plots out/demo" in makefile
    r = run(
        str(BIN / "sitl"), "scenario", "sitl:scenarios/hover_failure_x.toml",
        "--report", str(tmp_path / "demo.json"), "--plots", str(tmp_path), "--work-dir", str(tmp_path / "run"), timeout=900,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    report = json.loads((tmp_path / "demo.json").read_text())
    assert report["outcome"] == "landed" and report["touchdown_speed_m_s"] <= 0.5
    assert (tmp_path / "fig3.png").exists()


def test_bench_px4_failsafe_starts_as_a_fresh_process_and_refuses_bad_motors_by_name():
    """README, "PX4 v1.16": `bench/px4_failsafe.py --motors 1,2,3,4 --repeat 5` (the flights need the PX4 SITL and
    run outside the suite): the script imports and parses as its own process, and a bad motor list is one error."""
    import sys

    assert "bench/px4_failsafe.py --motors 1,2,3,4 --repeat 5" in README
    bench = str(ROOT / "bench" / "px4_failsafe.py")
    ok = subprocess.run([sys.executable, bench, "--help"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0 and "--engaged-attitude" in ok.stdout and "--param" in ok.stdout, ok.stderr
    bad = subprocess.run([sys.executable, bench, "--motors", "1,5"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--motors = '1,5'" in bad.stderr and "allowed: motors 1-4" in bad.stderr, bad.stderr


def test_sitl_bound_searches_and_reports(tmp_path):
    """`sitl bound` (README, "How close to the best"): a short search, its JSON and its plot."""
    out = tmp_path / "bound.json"
    png = tmp_path / "bound.png"
    r = run(
        str(BIN / "sitl"), "bound", "--tau-ms", "30", "--reaction-ms", "30", "--window-ms", "200",
        "--generations", "2", "--json", str(out), "--plot", str(png), timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(r"^shipped loop: landed, 0\.9\d\d m of altitude lost", r.stdout, re.M), r.stdout
    assert re.search(r"^best found: +\w+, \d\.\d{3} m of altitude lost", r.stdout, re.M), r.stdout
    res = json.loads(out.read_text())
    assert res["generations"] == 2 and len(res["best_corrections"]) == 20
    assert res["best"]["cost_m"] <= res["shipped"]["cost_m"]  # the shipped loop is a candidate, never lost
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize(
    "flags, match",
    [
        (["--tau-ms", "30", "--reaction-ms", "0"], r"reaction_s = 0\.0: allowed \(0, 0\.5\] s"),
        (["--tau-ms", "900", "--reaction-ms", "30"], r"tau_s = 0\.9: allowed 0-0\.5 s"),
        (
            ["--tau-ms", "30", "--reaction-ms", "30", "--window-ms", "2000"],
            r"window_s = 2\.0: allowed 0\.01 s to horizon_s - 1 s = 1\.5 s",
        ),
        (["--tau-ms", "30", "--reaction-ms", "30", "--generations", "0"], r"generations = 0: allowed >= 1"),
        (["--tau-ms", "30", "--reaction-ms", "30", "--sigma", "0"], r"sigma = 0\.0: allowed \(0, 1\]"),
    ],
)
def test_sitl_bound_refuses_out_of_range_flags(flags, match):
    r = run(str(BIN / "sitl"), "bound", *flags)
    assert r.returncode == 2, r.stdout + r.stderr
    assert re.search(match, r.stderr), r.stderr


def test_the_install_leaves_the_mavlink_dialect_compiled():
    """`make` byte-compiles the editable install (README, "On a companion computer"): without
    the bytecode every daemon restart compiles the 1.8 MB dialect again before it can fly."""
    import importlib.util

    import failsafe.mavlink.birotor as dialect

    src = dialect.__file__
    pyc = importlib.util.cache_from_source(src)
    assert (ROOT / "Makefile").read_text().count("compileall -q failsafe") == 1
    assert os.path.exists(pyc), f"{pyc} missing: run .venv/bin/python -m compileall -q failsafe"
    assert os.stat(pyc).st_mtime >= os.stat(src).st_mtime - 1.0


@pytest.mark.slow
def test_bench_resilience_flies_one_lossy_landing_as_a_fresh_process(tmp_path):
    """README, "Lossy links": `bench/resilience.py` runs the issue-11 cases; one 20 % loss run here, in
    real time with the real processes and the relay (about 30 s), and an unknown case refused."""
    import sys

    assert "bench/resilience.py" in README
    bench = str(ROOT / "bench" / "resilience.py")
    bad = subprocess.run([sys.executable, bench, "jitter"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "invalid choice: 'jitter'" in bad.stderr, bad.stderr
    rec = tmp_path / "runs.jsonl"
    r = subprocess.run([sys.executable, bench, "loss", "--loss", "0.2", "--runs", "1", "--json", str(rec)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "20% loss both ways: landed 1 of 1" in r.stdout, r.stdout
    row = json.loads(rec.read_text().splitlines()[0])
    assert row["outcome"] == "landed" and row["override_in_effect_ms"] <= 60.0, row
