"""What the daemon learns while monitoring (failsafe/core/learning.py): the hover thrust against the file."""

import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from failsafe.core.learning import HoverThrustEstimator, Learner, adapted_airframe
from failsafe.core.model_detector import ModelDetector
from failsafe.core.settings import LearningSettings, load_settings
from failsafe.model.airframe import load_airframe
from failsafe.model.specs import ConfigError, from_dict

from .conftest import FAILSAFE_DATA

SETTINGS = load_settings(FAILSAFE_DATA / "failsafe.toml")
AIRFRAME = load_airframe(FAILSAFE_DATA / "airframes" / "paper_x.toml")


def _hover(estimator, scale, seconds, rate_hz=100.0, sd=0.3, seed=0, thrust_wobble=0.2):
    """A vehicle ``scale`` times the file's thrust per newton of weight: its autopilot commands that much more of the
    file's thrust for the accelerometer's -g (wobbling, as it manoeuvres: the ratio is what is measured)."""
    rng = np.random.default_rng(seed)
    af = AIRFRAME
    dt = 1.0 / rate_hz
    for k in range(int(seconds * rate_hz)):
        fz = af.gravity_m_s2 * (1.0 + thrust_wobble * math.sin(0.7 * k * dt))  # climbs and sinks
        thrust = scale * af.mass_kg * fz
        estimator.update(dt, thrust, -fz + rng.normal(0.0, sd))


@pytest.mark.parametrize("scale", [0.85, 1.0, 1.12, 1.0 / 0.88])
def test_the_hover_thrust_scale_is_found_within_a_percent_in_twenty_seconds(scale):
    est = HoverThrustEstimator(SETTINGS.learning, AIRFRAME)
    _hover(est, scale, 20.0)
    e = est.estimate()
    assert_allclose(e.scale, scale, rtol=0.01)
    assert 0.0 < e.sd < 0.01 and abs(e.scale - scale) < 4.0 * e.sd + 1e-3
    assert e.judged_s == pytest.approx(20.0, abs=0.02) and e.samples == 2000


def test_what_is_not_a_thrust_measurement_is_not_taken():
    est = HoverThrustEstimator(SETTINGS.learning, AIRFRAME)
    _hover(est, 1.1, 10.0, sd=0.05)
    before = est.estimate()
    w = AIRFRAME.mass_kg * AIRFRAME.gravity_m_s2
    assert not est.update(0.01, w * 1.1, -30.0 * AIRFRAME.gravity_m_s2 / 9.81 * 3)  # a jolt: gated out
    assert not est.update(0.01, w, -1.0)  # near free fall: below min_specific_force_m_s2
    assert not est.update(0.01, math.nan, -9.81) and not est.update(0.0, w, -9.81) and not est.update(0.01, 0.0, -9.81)
    assert est.estimate() == before


def test_the_learner_tells_once_judged_and_again_only_when_it_moves_beyond_its_uncertainty():
    ls = SETTINGS.learning
    lr = Learner(ls, HoverThrustEstimator(ls, AIRFRAME))
    _hover(lr.estimator, 1.12, ls.min_judged_s * 0.9)
    assert lr.learned() is None  # not judged long enough
    _hover(lr.estimator, 1.12, ls.min_judged_s * 0.2, seed=1)
    first = lr.learned()
    assert first is not None and first.scale == pytest.approx(1.12, rel=0.02)
    _hover(lr.estimator, 1.12, 2.0, seed=2)
    assert lr.learned(first.scale) is None  # within its uncertainty of the design
    assert lr.learned(1.0) is not None  # a design that is now far off the estimate
    far = Learner(ls, HoverThrustEstimator(ls, AIRFRAME))
    _hover(far.estimator, 1.6, 30.0)
    assert far.learned().scale == ls.scale_range[1]  # the loop is designed for at most the range's end


def test_the_adapted_airframe_carries_the_learned_mass_and_the_detector_reports_the_file_thrust():
    assert adapted_airframe(AIRFRAME, 1.0) is AIRFRAME
    af = adapted_airframe(AIRFRAME, 1.12)
    assert af.mass_kg == pytest.approx(1.12 * AIRFRAME.mass_kg) and af.thrust_coeff_n_s2 == AIRFRAME.thrust_coeff_n_s2
    md = ModelDetector(SETTINGS.detection.model, AIRFRAME)
    w = AIRFRAME.hover_motor_speed_quad_rad_s / AIRFRAME.motor_speed_max_rad_s
    md.on_outputs(0.0, [w] * 4)
    md.on_imu(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, -9.81))
    md.on_imu(0.01, (0.0, 0.0, 0.0), (0.0, 0.0, -9.81))
    st = md.state
    assert st.dt_s == pytest.approx(0.01) and st.specific_force_z_m_s2 == -9.81
    assert st.thrust_n == pytest.approx(AIRFRAME.mass_kg * AIRFRAME.gravity_m_s2, rel=1e-9)  # the file's hover


@pytest.mark.parametrize(
    "key, value, match",
    [
        (
            "scale_range",
            [1.05, 1.3],
            r"learning.scale_range = \[1.05, 1.3\] does not hold 1 \(allowed: \[lo, hi\] with lo < 1 < hi\)",
        ),
        ("specific_force_sd_m_s2", 0.0, r"learning.specific_force_sd_m_s2 = 0.0"),
        ("min_judged_s", -1.0, r"learning.min_judged_s = -1.0"),
        ("hover_thrust_gain", 1.0, r"hover_thrust_gain"),
    ],
)
def test_bad_learning_settings_are_named(key, value, match):
    good = dataclasses.asdict(SETTINGS.learning)
    with pytest.raises(ConfigError, match=match):
        from_dict(LearningSettings, {**good, key: value}, "failsafe.toml", prefix="learning.")


@pytest.mark.parametrize(
    "saved, used, logged",
    [
        (1.12, 1.12, "loop_redesigned"),
        (5.0, 1.0, "resume_learned_refused"),
        ("x", 1.0, "resume_learned_refused"),
        (math.nan, 1.0, "resume_learned_refused"),
        (None, 1.0, None),
    ],
)
def test_a_restart_mid_landing_designs_for_the_hover_thrust_learned_before_it(saved, used, logged):
    """The state file carries the learned hover thrust; a restarted daemon designs its loop for it (and bridges at
    that weight), and a value out of learning.scale_range or not a number is refused by name, never used."""
    from failsafe.control.controllers import load_gains
    from failsafe.daemon import policy as p

    gains = load_gains(SETTINGS.control.controller, SETTINGS.path(SETTINGS.control.gains))
    resume = {"peer": ["127.0.0.1", 14580]} | ({} if saved is None else {"hover_thrust_scale": saved})
    core = p.DaemonCore(SETTINGS, AIRFRAME, gains, now_s=0.0, connect="udpin://127.0.0.1:14540", resume=resume)
    assert core.machine.hover_thrust_scale == used
    assert core.machine.airframe.mass_kg == pytest.approx(AIRFRAME.mass_kg * used)
    assert core.machine.controllers[2].airframe.mass_kg == pytest.approx(AIRFRAME.mass_kg * used)
    logs = {a.name: a.fields for a in core.start(0.0) if isinstance(a, p.Log)}
    if logged is None:
        assert "loop_redesigned" not in logs and "resume_learned_refused" not in logs
    else:
        assert logged in logs, logs
    if logged == "resume_learned_refused":
        assert logs[logged]["hover_thrust_scale"] == repr(saved) and logs[logged]["allowed"] == "0.7..1.3"
