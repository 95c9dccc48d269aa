"""Double failures in loopback (the real daemon and the in-repo SITL, lockstep): the opposite pair lost together or one
after the other lands as a birotor; an adjacent pair cannot be flown, and the GCS hears so within 100 ms of the second
failure.  Every ordered pair is checked on the daemon's core in tests/test_daemon_core.py."""

import dataclasses

import pytest
from numpy.testing import assert_allclose

from failsafe.daemon.tlog import read_tlog
from sitl.harness.loopback import LoopbackError, check_honoured, run_loopback
from sitl.harness.scenario import load_scenario

from .conftest import SITL_DATA


def _scenario(first: int, second: int, *, air: bool, after_s: float = 0.0):
    sc = load_scenario(SITL_DATA / "scenarios" / "hover_failure.toml")  # '+' frame, 5 m hover
    lb = dataclasses.replace(
        sc.loopback, start="air" if air else "ground", second_failed_motor=second, second_inject_after_s=after_s
    )
    return dataclasses.replace(sc, failed_motor=first, loopback=lb)


def _gcs_texts(out) -> list[str]:
    return [m.text for _, m in read_tlog(out / "failsafe.tlog") if m.get_type() == "STATUSTEXT"]


@pytest.mark.parametrize(
    "second, air, after_s, match",
    [
        (2, True, 0.0, r"second_failed_motor = 2 is failed_motor \(allowed: another motor, 1-4\)"),
        (4, True, 0.5, r"second_inject_after_s = 0\.5 with an air start.*allowed: 0, both together"),
        (4, False, 0.0, r"second_inject_after_s = 0\.0 s from a ground start \(allowed: >= control_period_s 0\.01 s"),
    ],
)
def test_a_second_failure_the_loopback_cannot_fly_is_refused_by_name(second, air, after_s, match):
    with pytest.raises(LoopbackError, match=match):
        check_honoured(_scenario(2, second, air=air, after_s=after_s))


@pytest.mark.slow
@pytest.mark.parametrize(
    "first, second, air, after_s",
    [(2, 4, True, 0.0), (1, 3, False, 0.5)],
    ids=["2_and_4_together", "1_then_3_after_0.5_s"],
)
def test_the_opposite_pair_lost_lands_as_a_birotor(tmp_path, first, second, air, after_s):
    report, _ = run_loopback(_scenario(first, second, air=air, after_s=after_s), tmp_path, progress=lambda *a: None)
    said = report["second_failure"]
    print(
        f"opposite pair {first}+{second}:",
        {k: report[k] for k in ("outcome", "touchdown_speed_m_s", "max_altitude_loss_m")},
        said,
    )
    assert report["outcome"] == "landed" and report["daemon_result"] == "done", report
    assert report["touchdown_speed_m_s"] < 0.5, report
    assert said["event"] == "second_failure_same_axis" and said["unflyable_after_ms"] is None, said


@pytest.mark.slow
@pytest.mark.parametrize("first, second", [(2, 3), (4, 1)], ids=["2_and_3", "4_and_1"])
def test_an_adjacent_pair_lost_is_said_at_once_and_handed_back(tmp_path, first, second):
    """Two adjacent motors lost together: the daemon engages on the first it hears of (its opposite off), the other
    is on the flying pair; the GCS hears 'cannot be flown' within 100 ms, and once the tilt confirms it control goes
    back to the autopilot (aborted), with the record in the daemon's log."""
    report, _ = run_loopback(_scenario(first, second, air=True), tmp_path, progress=lambda *a: None)
    said = report["second_failure"]
    print(f"adjacent pair {first}+{second}:", said, report["daemon_result"])
    assert said["event"] == "second_failure_out_of_scope", said
    assert said["reported_after_ms"] <= 100.0, said
    assert said["unflyable_after_ms"] is not None and said["unflyable_after_ms"] >= said["reported_after_ms"], said
    assert report["daemon_result"] == "aborted", report
    texts = _gcs_texts(tmp_path)
    assert any("failed too: cannot be flown" in t for t in texts), texts
    assert any(t.startswith("Failsafe aborted: motors") for t in texts), texts


# ---- offline (sitl/harness/offline.py): the same physics, no processes ---------------------------------------
def _offline(first: int, second: int | None, at_s: float = 0.0, name: str = "hover_failure_x"):
    from sitl.harness.offline import run_offline

    sc = load_scenario(SITL_DATA / "scenarios" / f"{name}.toml")
    start = dataclasses.replace(sc.start, second_failed_motor=second, second_failure_at_s=at_s)
    return run_offline(dataclasses.replace(sc, failed_motor=first, start=start))[0]


@pytest.mark.parametrize("name", ["hover_failure_x", "hover_failure"])
@pytest.mark.parametrize("first", [1, 2, 3, 4])
def test_the_opposite_pair_lost_lands_offline_together_or_one_after_the_other(name, first):
    """Every opposite pair, offline on both frames: lost together (the 20 ms reaction flown with both dead) or the
    opposite 0.5 s later (the birotor has it stopped already: the flight is the single failure's)."""
    from failsafe.model.airframe import load_airframe

    sc = load_scenario(SITL_DATA / "scenarios" / f"{name}.toml")
    second = load_airframe(sc.path(sc.airframe)).opposite(first)
    single = _offline(first, None, name=name)
    together = _offline(first, second, 0.0, name=name)
    later = _offline(first, second, 0.5, name=name)
    for r in (single, together, later):
        assert r["outcome"] == "landed" and r["touchdown_speed_m_s"] <= 0.5 and r["touchdown_position_error_m"] <= 0.5, r
    # its rotor is near rest by then (commanded 0 from the engagement, 20 ms in): a few 1e-9 of it left
    assert_allclose([later["touchdown_speed_m_s"], later["max_altitude_loss_m"]],
                    [single["touchdown_speed_m_s"], single["max_altitude_loss_m"]], rtol=1e-6)  # fmt: skip
    # lost together, the pair's torques cancel during the reaction: a smaller transient than the single failure's
    assert together["max_altitude_loss_m"] <= single["max_altitude_loss_m"]


def test_offline_a_second_failure_on_the_flying_pair_is_refused_by_name():
    from failsafe.model.specs import ConfigError

    with pytest.raises(ConfigError, match=r"start\.second_failed_motor.*3.*allowed: 2 offline \(motor 1's opposite\)"):
        _offline(1, 3)
