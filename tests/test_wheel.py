"""The daemon as a companion computer gets it: a wheel (``python -m build``) in a fresh venv with the base
install only, then that install's ``failsafe run`` landing the loopback ``hover_failure_x`` against this
checkout's SITL (installed with every extra).  Each command runs as a fresh process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import ROOT

pytestmark = pytest.mark.slow

BASE_MAX_MB = 300  # issue 21's ceiling for the base install in a fresh venv


def _run(*args, timeout=600, cwd=None) -> subprocess.CompletedProcess:
    # a clean environment: a PYTHONPATH pointing at a checkout would show pip this package as installed already
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env)


def _size_mb(path: Path) -> float:
    total = 0
    for dirpath, _, files in os.walk(path):
        for f in files:
            p = Path(dirpath) / f
            if not p.is_symlink():
                total += p.stat().st_size
    return total / 1e6


@pytest.fixture(scope="module")
def base_venv(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wheel")
    r = _run(sys.executable, "-m", "build", "--wheel", "--outdir", tmp / "dist", ROOT, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    (wheel,) = (tmp / "dist").glob("birotor_failsafe-*.whl")
    venv = tmp / "venv"
    r = _run(sys.executable, "-m", "venv", venv)
    assert r.returncode == 0, r.stderr
    r = _run(venv / "bin" / "pip", "install", "--quiet", wheel, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return venv


def test_the_base_install_is_small_and_has_only_what_the_daemon_imports(base_venv):
    size = _size_mb(base_venv)
    print(f"fresh venv with the base wheel install: {size:.0f} MB", file=sys.stderr)
    assert size <= BASE_MAX_MB, size
    r = _run(base_venv / "bin" / "pip", "list", "--format", "json")
    names = {p["name"].lower() for p in json.loads(r.stdout)}
    assert {"birotor-failsafe", "pymavlink", "numpy"} <= names
    assert not names & {"scipy", "numba", "llvmlite", "matplotlib", "mavsdk", "cyclonedds", "dask"}, names


def test_the_wheel_runs_from_its_packaged_data_and_names_every_missing_extra(base_venv, tmp_path):
    from failsafe import __version__

    bin_ = base_venv / "bin"
    r = _run(bin_ / "failsafe", "--version", cwd=tmp_path)  # not in a checkout: the data must come from the package
    assert r.returncode == 0 and r.stdout.strip() == f"failsafe {__version__}", r.stdout + r.stderr
    r = _run(bin_ / "failsafe", "airframe", "failsafe:airframes/paper_x.toml", cwd=tmp_path)
    assert r.returncode == 0 and "can hover as a birotor" in r.stdout, r.stdout + r.stderr
    for argv, extra in (
        (["inject", "--motor", "1", "--timeout", "1"], "inject"),
        (["plot", str(tmp_path / "x.tlog"), "--out", str(tmp_path)], "plots"),
    ):
        if extra == "plots":
            (tmp_path / "x.tlog").write_bytes(b"")
        r = _run(bin_ / "failsafe", *argv, cwd=tmp_path, timeout=60)
        assert r.returncode == 1 and f"[{extra}] extra: pip install 'birotor-failsafe[{extra}]'" in r.stderr, (argv, r.stderr)
        assert "Traceback" not in r.stderr
    r = _run(bin_ / "sitl", "--help", cwd=tmp_path)
    assert r.returncode == 1 and "[sitl] extra" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_the_wheels_daemon_lands_hover_failure_x_against_the_sitl(base_venv, tmp_path):
    """The companion computer's install (the base wheel) flies the product's demo against this checkout's SITL."""
    sitl = Path(sys.executable).parent / "sitl"
    r = _run(sitl, "scenario", "sitl:scenarios/hover_failure_x.toml", "--failsafe", base_venv / "bin" / "failsafe",
             "--report", tmp_path / "r.json", "--work-dir", tmp_path / "run", cwd=tmp_path, timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["outcome"] == "landed" and report["touchdown_speed_m_s"] <= 0.5, report
    started = [json.loads(x) for x in (tmp_path / "run" / "failsafe.jsonl").read_text().splitlines() if '"started"' in x]
    assert started and started[0]["version"]  # the daemon that flew says which build it is
