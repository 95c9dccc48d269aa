"""The commands README.md and docs/*.md show, run here as fresh processes with their documented flags.

A fresh process is what catches an import cycle that the test suite's own import order
hides (``failsafe design`` crashed on one).  ``test_docs_commands.py`` finds every command in the
docs' code blocks and holds each to a test in its registry: most are here; the loopback commands
(``sitl run``, ``failsafe run`` against a vehicle, ``failsafe inject``, ``failsafe plot``) run as
processes in ``test_loopback.py``, ``test_operator.py``, ``test_sitl_process.py`` and
``test_daemon_input.py``; the dialect's regeneration check in ``test_mavlink_dialect.py``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from failsafe import __version__
from sitl.harness.loopback import BIN
from sitl.harness.processes import free_udp_ports

from .conftest import ROOT, SITL_DATA

pytestmark = pytest.mark.slow  # every test here starts the documented commands as fresh processes

GENERATED = {"configuration.md", "sitl-configuration.md"}  # the config references, kept by test_docs.py
DOCS = "\n".join(p.read_text() for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))] if p.name not in GENERATED)
RESULTS = ROOT / "docs" / "results.md"  # where the tables that sitl table and sitl envelope rewrite live


def run(*args, timeout=300):
    return subprocess.run(list(args), cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_the_docs_name_the_commands_tested_here():
    for cmd in (
        "failsafe airframe",
        "failsafe design --airframe",
        "failsafe init",
        "failsafe config-reference",
        "sitl scenario",
        "--offline",
        "sitl min-altitude",
        "sitl table --loopback --readme docs/results.md",
        "sitl envelope --readme docs/results.md",
    ):
        assert cmd in DOCS, cmd


def _subcommands(tool):
    import argparse

    if tool == "failsafe":
        from failsafe.tools.cli import build_parser
    else:
        from sitl.cli import build_parser
    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return sorted(sub.choices)


@pytest.mark.parametrize("argv", [[tool] for tool in ("failsafe", "sitl")] + [[t, s] for t in ("failsafe", "sitl") for s in _subcommands(t)],
                         ids=" ".join)  # fmt: skip
def test_help(argv):
    """Every command and subcommand starts as its own process: its imports resolve and its parser builds."""
    r = run(str(BIN / argv[0]), *argv[1:], "--help", timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"usage: {' '.join(argv)}"), r.stdout[:200]


@pytest.mark.parametrize("argv", [["failsafe"], ["sitl"], [sys.executable, "-m", "failsafe"], [sys.executable, "-m", "sitl"]],
                         ids=["failsafe", "sitl", "python -m failsafe", "python -m sitl"])  # fmt: skip
def test_version(argv):
    cmd = [str(BIN / argv[0])] if len(argv) == 1 else argv
    r = run(*cmd, "--version", timeout=60)
    name = "sitl" if argv[-1] == "sitl" else "failsafe"
    assert r.returncode == 0 and r.stdout == f"{name} {__version__}\n", (r.stdout, r.stderr)


@pytest.mark.parametrize("airframe", ["failsafe/data/airframes/paper.toml", "failsafe/data/airframes/paper_x.toml",
                                      "failsafe:airframes/paper_x.toml"])  # fmt: skip
def test_failsafe_airframe(airframe):
    r = run(str(BIN / "failsafe"), "airframe", airframe)
    assert r.returncode == 0, r.stderr
    assert "birotor thrust-to-weight 1.214" in r.stdout
    assert "steady birotor spin" in r.stdout
    # the paper's airframe models instant motors: the model detector's false alarms on real ones are said
    assert ("warning: motor_time_constant_up_s/down_s are 0" in r.stdout) == airframe.endswith("/paper.toml"), r.stdout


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
        str(BIN / "sitl"), "scenario", "sitl:scenarios/case_a.toml", "--offline",
        "--controller", "paper_pid", "--gyroscopics", "paper", "--seed", "0",
        "--report", str(tmp_path / "case_a.json"), "--plots", str(tmp_path / "case_a"),
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    report = json.loads((tmp_path / "case_a.json").read_text())
    assert report["outcome"] == "landed" and report["controller"] == "paper_pid" and report["gyroscopics"] == "paper"
    assert report["max_position_error_m"] <= 0.020
    assert list((tmp_path / "case_a").glob("*.png"))


@pytest.mark.parametrize("scenario", ["case_a", "hover_failure_x", "moving_failure"])
def test_sitl_scenario_offline_lands_a_shipped_case(scenario, tmp_path):
    """`sitl scenario sitl:scenarios/NAME.toml --offline` for shipped scenarios: the paper's case A, the demo's
    flight and the failure in motion (about a second each)."""
    r = run(str(BIN / "sitl"), "scenario", f"sitl:scenarios/{scenario}.toml", "--offline", "--report", str(tmp_path / "r.json"))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert json.loads((tmp_path / "r.json").read_text())["outcome"] == "landed"


def test_sitl_table_rewrites_the_results_block(tmp_path):
    scen = tmp_path / "scenarios"
    scen.mkdir()
    for name in ("case_a.toml", "hover_transient.toml"):
        text = (SITL_DATA / "scenarios" / name).read_text()
        (scen / name).write_text(text)
    assert "<!-- comparison-table:begin" in RESULTS.read_text()
    readme = tmp_path / "results.md"
    shutil.copy(RESULTS, readme)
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
def test_sitl_envelope_rewrites_the_results_block(tmp_path):
    assert "<!-- envelope-table:begin" in RESULTS.read_text()
    readme = tmp_path / "results.md"
    shutil.copy(RESULTS, readme)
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
    """docs/autopilots.md, "PX4 v1.16": `bench/px4_failsafe.py --motors 1,2,3,4 --repeat 5` (the flights need the PX4
    SITL and run outside the suite): the script imports and parses as its own process, and a bad motor list is one error."""
    assert "bench/px4_failsafe.py --motors 1,2,3,4 --repeat 5" in DOCS
    bench = str(ROOT / "bench" / "px4_failsafe.py")
    ok = subprocess.run([sys.executable, bench, "--help"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0 and "--engaged-attitude" in ok.stdout and "--param" in ok.stdout, ok.stderr
    bad = subprocess.run([sys.executable, bench, "--motors", "1,5"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--motors = '1,5'" in bad.stderr and "allowed: motors 1-4" in bad.stderr, bad.stderr


@pytest.mark.slow
def test_sitl_bound_solves_and_reports(tmp_path):
    """`sitl bound` (docs/results.md, "How close to the best"): one start of the 30/30 hover with the
    rotors held, its summary, its JSON and its plot (about 30 s).  Issue 19's independent optimum there
    is 0.61 m: the bound is within 0.02 m of it, ends recoverable, and its commands flown in the
    physics lose the same."""
    pytest.importorskip("casadi", reason="the [analysis] extra (casadi) is not installed")
    out = tmp_path / "bound.json"
    png = tmp_path / "bound.png"
    r = run(
        str(BIN / "sitl"), "bound", "--tau-ms", "30", "--reaction-ms", "30", "--during-reaction", "hold",
        "--starts", "1", "--horizon-s", "1.5", "--report", str(out), "--plot", str(png), timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(r"^bound: +0\.6[0-2]\d m of altitude lost \(recoverable at 1\.5 s", r.stdout, re.M), r.stdout
    assert re.search(r"^re-simulated: 0\.6[0-2]\d m in the project's physics", r.stdout, re.M), r.stdout
    assert re.search(r"^shipped loop: 1\.\d{3} m over the same window, landed", r.stdout, re.M), r.stdout
    res = json.loads(out.read_text())
    assert res["strategy"] == "birotor" and res["during_reaction"] == "hold" and res["recoverable"] is True
    for key in ("bound_altitude_loss_m", "resimulated_altitude_loss_m", "loop_altitude_loss_m"):
        assert 0.0 < res[key] < 2.0, (key, res[key])
    assert len(res["starts"]) == 1 and res["starts"][0]["status"] == "Solve_Succeeded"
    assert res["bound_altitude_loss_m"] <= 0.63, res["bound_altitude_loss_m"]  # 0.612 measured
    assert abs(res["resimulated_altitude_loss_m"] - res["bound_altitude_loss_m"]) < 0.002
    t = res["resimulated_terminal"]
    assert t["tilt_deg"] <= 15.1 and t["down_speed_m_s"] <= 0.01 and t["axis_rate_rad_s"] <= 1.01, t
    assert res["loop_altitude_loss_m"] > res["bound_altitude_loss_m"]  # a bound: the loop cannot beat it
    assert png.stat().st_size > 10_000


@pytest.mark.slow
def test_sitl_min_altitude_from_the_bound(tmp_path):
    """`sitl min-altitude --bound` (docs/sitl.md): the height below which no controller saves the paper's
    airframe at 30 ms lag and 30 ms reaction, with the rotors held, on the 10 ms grid (about 10 s; the
    1 ms grid's figure is test_sitl_bound_solves_and_reports')."""
    pytest.importorskip("casadi", reason="the [analysis] extra (casadi) is not installed")
    out = tmp_path / "min.json"
    r = run(
        str(BIN / "sitl"), "min-altitude", "--bound", "--tau-ms", "30", "--reaction-ms", "30", "--during-reaction", "hold",
        "--starts", "1", "--fine-interval-ms", "10", "--report", str(out), timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    m = re.search(r"lag 30 ms, reaction 30 ms: no controller saves it below (\d\.\d\d) m \(bound (\d\.\d{3}) m lost", r.stdout)
    assert m, r.stdout
    (row,) = json.loads(out.read_text())["min_altitude"]
    assert float(m.group(1)) == pytest.approx(row["min_altitude_m"], abs=0.005)
    assert row["min_altitude_m"] == pytest.approx(row["bound_altitude_loss_m"] + 0.10)  # the paper airframe's gear
    assert 0.60 < row["bound_altitude_loss_m"] < 0.70  # 0.686 m measured (0.612 m on the 1 ms grid)
    bad = run(str(BIN / "sitl"), "min-altitude", "--bound", "--tau-ms", "30,x", "--reaction-ms", "30")
    assert bad.returncode == 2 and "tau_ms = '30,x' is not a list of numbers" in bad.stderr, bad.stderr
    bad = run(str(BIN / "sitl"), "min-altitude", "--bound", "--tau-ms", "30", "--reaction-ms", "30", "--fine-interval-ms", "0.5")
    assert bad.returncode == 2 and "fine_interval_ms = 0.5 is out of range (allowed: 1..10 ms)" in bad.stderr, bad.stderr
    bad = run(str(BIN / "sitl"), "min-altitude", "--bound", "--reaction-ms", "30")
    assert bad.returncode == 2 and "tau_ms = None is missing (with --bound)" in bad.stderr, bad.stderr


@pytest.mark.parametrize(
    "flags, match",
    [
        (["--tau-ms", "30"], r"tau_ms/reaction_ms = None are missing \(allowed: a SCENARIO file, or --tau-ms and --reaction-ms"),
        (["--tau-ms", "900", "--reaction-ms", "30"], r"tau_s = 0\.9: allowed \(0, 0\.5\] s"),
        (["--tau-ms", "30", "--reaction-ms", "600"], r"reaction_s = 0\.6: allowed 0-0\.5 s"),
        (["--tau-ms", "30", "--reaction-ms", "30", "--starts", "0"], r"starts = 0 is out of range \(allowed: 1\.\.20\)"),
        (
            ["--tau-ms", "30", "--reaction-ms", "30", "--horizon-s", "9"],
            r"horizon_s = 9\.0 is out of range \(allowed: 0\.5\.\.5 s\)",
        ),
        (
            ["sitl:scenarios/hover_transient.toml", "--tau-ms", "30"],
            r"tau_ms = 30\.0 is given with a SCENARIO file \(allowed: either SCENARIO or the shortcuts\)",
        ),
        (["sitl:scenarios/hover_transient.toml"], r"motor lag 0(\.0)? s up.*allowed > 0 s"),
        (["--tau-ms", "30", "--reaction-ms", "30", "--strategy", "quad"], r"invalid choice: 'quad'"),
        (
            ["--tau-ms", "30", "--reaction-ms", "30", "--fine-interval-ms", "20"],
            r"fine_interval_ms = 20\.0 is out of range \(allowed: 1\.\.10 ms\)",
        ),
    ],
)
def test_sitl_bound_refuses_bad_input_by_name(tmp_path, flags, match):
    pytest.importorskip("casadi", reason="the [analysis] extra (casadi) is not installed")
    r = run(str(BIN / "sitl"), "bound", *flags, "--report", str(tmp_path / "r.json"))
    assert r.returncode == 2, r.stdout + r.stderr
    assert re.search(match, r.stderr), r.stderr
    assert not (tmp_path / "r.json").exists()


def test_the_install_leaves_the_mavlink_dialect_compiled():
    """`make` byte-compiles the editable install (docs/operator.md, "Installing"): without
    the bytecode every daemon restart compiles the 1.8 MB dialect again before it can fly."""
    import importlib.util

    import failsafe.mavlink.birotor as dialect

    src = dialect.__file__
    pyc = importlib.util.cache_from_source(src)
    assert (ROOT / "Makefile").read_text().count("compileall -q failsafe") == 1
    assert os.path.exists(pyc), f"{pyc} missing: run .venv/bin/python -m compileall -q failsafe"
    assert os.stat(pyc).st_mtime >= os.stat(src).st_mtime - 1.0


@pytest.mark.exclusive  # real time: its timing must not share the cores with another test
@pytest.mark.slow
def test_bench_resilience_flies_one_lossy_landing_as_a_fresh_process(tmp_path):
    """docs/results.md, "Lossy links": `bench/resilience.py` runs the issue-11 cases; one 20 % loss run here, in
    real time with the real processes and the relay (about 30 s), and an unknown case refused.  The run is the
    real-time lossy landing of the suite: the handshake asks again until confirmed and the landing goes on."""
    assert "bench/resilience.py" in DOCS
    bench = str(ROOT / "bench" / "resilience.py")
    bad = subprocess.run([sys.executable, bench, "jitter"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "invalid choice: 'jitter'" in bad.stderr, bad.stderr
    rec = tmp_path / "runs.jsonl"
    r = subprocess.run([sys.executable, bench, "loss", "--loss", "0.2", "--runs", "1", "--seed0", "2", "--json", str(rec)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "20% loss both ways: landed 1 of 1" in r.stdout, r.stdout
    row = json.loads(rec.read_text().splitlines()[0])
    assert row["outcome"] == "landed" and row["override_in_effect_ms"] <= 60.0, row
    assert row["engage_time_ms"] < 100, row
    relay = row["relay"]
    assert 0.15 < relay["forward_dropped"] / relay["forward_received"] < 0.25, relay
    names = [json.loads(line)["event"] for line in (Path(row["out"]) / "failsafe.jsonl").read_text().splitlines()]
    assert "second_failure_out_of_scope" not in names  # the model detector judges only the quad it models


@pytest.mark.slow
def test_bench_pair_monitor_runs_as_a_fresh_process():
    """docs/results.md, "Benchmarks": `bench/pair_monitor.py` flies its 10 landings and prints both costs (the
    figures are the benchmark's to print, not this test's to judge) and a pair monitor that stayed quiet."""
    assert "bench/pair_monitor.py" in DOCS
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "pair_monitor.py")], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout[r.stdout.index("{") :])
    assert out["on"]["samples"] == out["off"]["samples"] > 1000, out
    assert out["pair_monitor_peak_cusum_s"] == 0.0, out


def _daemon_starts_and_stops(argv, cwd, timeout=60):
    """`failsafe run ...` as its own process: it logs `started`, then SIGTERM stops it with exit 0."""
    p = subprocess.Popen(argv, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + timeout
        lines = []
        while time.monotonic() < deadline:
            line = p.stderr.readline()
            if not line:
                break
            lines.append(line)
            if " started " in line:
                break
        p.send_signal(signal.SIGTERM)
        _, rest = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    log = "".join(lines) + rest
    assert p.returncode == 0, log
    (started,) = [ln for ln in lines if " started " in ln]
    return started, log


@pytest.mark.parametrize(("config", "autopilot"), [("failsafe.toml", "auto"), ("failsafe_ardupilot.toml", "ardupilot"),
                                                   ("failsafe_px4_dds.toml", "px4-dds")])  # fmt: skip
def test_failsafe_init_writes_editable_copies_that_check_and_run(config, autopilot, tmp_path):
    """The operator's quick start (README, "On a real vehicle"): `failsafe init DIR`, then `failsafe airframe` and
    `failsafe design` on the copied airframe, then `failsafe run --config DIR/<config>`, which reads the copies
    (paths relative to the config file) and writes its flight log under the working directory."""
    etc = tmp_path / "etc" / "failsafe"
    r = run(str(BIN / "failsafe"), "init", str(etc))
    assert r.returncode == 0, r.stderr
    for f in ("failsafe.toml", "failsafe_ardupilot.toml", "failsafe_px4_dds.toml", "flyability.toml", "failsafe.service",
              "airframes/paper_x.toml", "airframes/paper.toml", "controllers/reduced_attitude.toml",
              "ardupilot/birotor_failsafe.lua", "ardupilot/birotor_failsafe.md"):  # fmt: skip
        assert (etc / f).is_file(), f
    again = run(str(BIN / "failsafe"), "init", str(etc))
    assert again.returncode == 2 and "exist already" in again.stderr and "--force" in again.stderr, again.stderr
    # the copy is the operator's: rename the airframe and the daemon flies that one
    frame = etc / "airframes" / "paper_x.toml"
    frame.write_text(frame.read_text().replace('name = "paper_x"', 'name = "my_quad"', 1))
    r = run(str(BIN / "failsafe"), "airframe", str(frame))
    assert r.returncode == 0 and "airframe my_quad" in r.stdout, r.stdout + r.stderr
    r = run(str(BIN / "failsafe"), "design", "--airframe", str(frame))
    assert r.returncode == 0 and "stable over thrust 0.8-1.2 and mass +-10%: yes" in r.stdout, r.stdout + r.stderr
    work = tmp_path / "work"
    work.mkdir()
    started, _ = _daemon_starts_and_stops(
        [str(BIN / "failsafe"), "run", "--config", str(etc / config), "--connect", f"udpin://127.0.0.1:{free_udp_ports(1)[0]}"],
        work,
    )
    assert f"version={__version__}" in started and f"autopilot={autopilot}" in started and "airframe=my_quad" in started, started
    assert f"tlog={work / 'out' / 'logs'}" in started, started  # log.tlog_dir: relative to the working directory
    assert list((work / "out" / "logs").glob("failsafe-*.tlog"))


def test_failsafe_run_px4_dds_with_its_documented_flags(tmp_path):
    """docs/autopilots.md: `failsafe run --config failsafe:failsafe_px4_dds.toml [--connect ...] [--system-id N]
    [--dds-domain N] [--dds-namespace px4_N]` from the shipped file: the DDS transport opens, the daemon stops cleanly."""
    started, log = _daemon_starts_and_stops(
        [str(BIN / "failsafe"), "run", "--config", "failsafe:failsafe_px4_dds.toml", "--connect", f"udpin://127.0.0.1:{free_udp_ports(1)[0]}",
         "--system-id", "2", "--dds-domain", "7", "--dds-namespace", "px4_1"], tmp_path,
    )  # fmt: skip
    assert "autopilot=px4-dds" in started, started
    assert "Traceback" not in log, log


def _free_px4_instance() -> int:
    for n in range(20, 100):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", 4560 + n))
            except OSError:
                continue
            return n
    pytest.skip("no free PX4 simulator port in 4580-4659")


def test_sitl_px4_sim_serves_its_control_port_with_its_documented_flags(tmp_path):
    """docs/autopilots.md: `sitl px4-sim [--instance N] [--control 127.0.0.1:PORT] [--fail-motor N] [--fail-at N@SIM_S]
    [--seed N]` without PX4: it listens for PX4, answers its control port with the motor failed, stops on SIGTERM."""
    n, (ctrl,) = _free_px4_instance(), free_udp_ports(1)
    p = subprocess.Popen(
        [str(BIN / "sitl"), "px4-sim", "--instance", str(n), "--control", f"127.0.0.1:{ctrl}", "--fail-motor", "2",
         "--fail-at", "3@5", "--seed", "7", "--report", str(tmp_path / "px4sim.json")],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        ready = ""
        while "ready:" not in ready:
            ready = p.stderr.readline()
            assert ready, p.communicate(timeout=10)
        assert f"tcp 127.0.0.1:{4560 + n}; control 127.0.0.1:{ctrl}" in ready, ready
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(5)
            s.sendto(json.dumps({"cmd": "status"}).encode(), ("127.0.0.1", ctrl))
            status = json.loads(s.recv(65535))
        assert status["failed_motors"] == [2] and status["sim_time_s"] == 0.0, status
        p.send_signal(signal.SIGTERM)
        p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0
    assert json.loads((tmp_path / "px4sim.json").read_text())["failed_motors"] == [2]


@pytest.mark.parametrize(
    ("target", "recipe"),
    [
        ("check", [".venv/bin/ruff check .", ".venv/bin/ruff format --check .", ".venv/bin/lint-imports",
                   '.venv/bin/python -m pytest -m "not slow" -q -n 2']),
        ("test", [".venv/bin/ruff check .", ".venv/bin/ruff format --check .", ".venv/bin/lint-imports",
                  ".venv/bin/python -m pytest -n 3 --dist loadfile --durations=25"]),
        ("demo", [".venv/bin/sitl scenario sitl:scenarios/hover_failure_x.toml --report out/demo/hover_failure_x.json --plots out/demo"]),
        ("demo-ardupilot", [".venv/bin/sitl ardupilot-fly --speedup 4 --work-dir out/ardupilot/run --report out/ardupilot/healthy.json"]),
        ("demo-ardupilot-failsafe", [".venv/bin/sitl ardupilot-failsafe --work-dir out/ardupilot/failsafe --report out/ardupilot/failsafe.json"]),
    ],
)  # fmt: skip
def test_make_targets_run_what_the_docs_say(target, recipe):
    """`make check`, `make test` and the lint they start cannot run inside the suite they run (CI runs `make test`);
    `make demo` runs its command in test_make_demo_command_lands and the firmware demos need the firmware.  A dry
    run (`make -n`, its own process) holds each recipe to what the docs say it runs."""
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MAKELEVEL", "MFLAGS")}  # CI runs this under make
    r = subprocess.run(
        ["make", "--no-print-directory", "-n", target], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    lines = [ln.strip() for ln in r.stdout.splitlines()]
    tail = lines[-len(recipe) :]  # after the venv's set-up, when pyproject.toml is newer than the stamp
    assert tail == recipe, r.stdout


@pytest.mark.parametrize(
    "args, match",
    [
        (["--flights", "0"], r"--flights 0 out of range \(allowed: 1\.\.200\)"),
        (["--plant-airframe", "/nonexistent/plant.toml"], r"--plant-airframe /nonexistent/plant\.toml: .*plant\.toml"),
    ],
)
def test_sitl_firmware_soak_names_a_bad_flag_before_it_boots_anything(args, match):
    """`sitl firmware-soak` (docs/sitl.md) as a fresh process: a bad flight count or plant airframe is refused with
    exit 2 and the flag named, before any firmware starts (without the firmware it says where to get it)."""
    from sitl.harness.ardupilot import find_arducopter

    r = subprocess.run([str(BIN / "sitl"), "firmware-soak", "--autopilot", "ardupilot", *args], capture_output=True,
                       text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2, (r.stdout, r.stderr)
    if find_arducopter() is None and "--flights" not in args:
        assert "ArduCopter" in r.stderr or "arducopter" in r.stderr, r.stderr
    else:
        assert re.search(match, r.stderr), r.stderr
    assert "ready after" not in r.stdout  # nothing booted
