"""Double failures in loopback (the real daemon and the in-repo SITL, lockstep): the opposite pair lost together or one
after the other lands as a birotor; an adjacent pair cannot be flown, and the GCS hears so within 100 ms of the second
failure.  Every ordered pair is checked on the daemon's core in tests/test_daemon_core.py."""

import dataclasses

import pytest

from failsafe.daemon.tlog import read_tlog
from sitl.harness.loopback import run_loopback
from sitl.harness.scenario import load_scenario

from .conftest import SITL_DATA

pytestmark = pytest.mark.slow


def _scenario(second: int, *, air: bool, after_s: float = 0.0):
    sc = load_scenario(SITL_DATA / "scenarios" / "hover_failure.toml")  # '+' frame, 5 m, motor 2
    lb = dataclasses.replace(
        sc.loopback, start="air" if air else "ground", second_failed_motor=second, second_inject_after_s=after_s
    )
    return dataclasses.replace(sc, loopback=lb)


def _gcs_texts(out) -> list[str]:
    return [m.text for _, m in read_tlog(out / "failsafe.tlog") if m.get_type() == "STATUSTEXT"]


@pytest.mark.parametrize("air, after_s", [(True, 0.0), (False, 0.5)], ids=["together", "one_after_the_other"])
def test_the_opposite_pair_lost_lands_as_a_birotor(tmp_path, air, after_s):
    report, _ = run_loopback(_scenario(4, air=air, after_s=after_s), tmp_path, progress=lambda *a: None)
    second = report["second_failure"]
    print("opposite pair 2+4:", {k: report[k] for k in ("outcome", "touchdown_speed_m_s", "max_altitude_loss_m")}, second)
    assert report["outcome"] == "landed" and report["daemon_result"] == "done", report
    assert report["touchdown_speed_m_s"] < 0.5, report
    assert second["event"] == "second_failure_same_axis" and second["unflyable_after_ms"] is None, second


def test_an_adjacent_pair_lost_is_said_at_once_and_handed_back(tmp_path):
    """Motors 2 and 3 lost together: the daemon engages on the first it hears of (its opposite off), the second is on
    the flying pair; the GCS hears 'cannot be flown' within 100 ms, and once the tilt confirms it control goes back to
    the autopilot (aborted), with the record in the daemon's log."""
    report, _ = run_loopback(_scenario(3, air=True), tmp_path, progress=lambda *a: None)
    second = report["second_failure"]
    print("adjacent pair 2+3:", second, report["daemon_result"])
    assert second["event"] == "second_failure_out_of_scope", second
    assert second["reported_after_ms"] <= 100.0, second
    assert second["unflyable_after_ms"] is not None and second["unflyable_after_ms"] >= second["reported_after_ms"], second
    assert report["daemon_result"] == "aborted", report
    texts = _gcs_texts(tmp_path)
    assert any("failed too: cannot be flown" in t for t in texts), texts
    assert any(t.startswith("Failsafe aborted: motors") for t in texts), texts
