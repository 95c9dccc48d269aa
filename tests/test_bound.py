"""sitl.analysis.bound: the search's corrected controller is the shipped loop at zero correction."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from sitl.analysis.bound import fly, transient_scenario
from sitl.harness.offline import run_offline


def test_zero_correction_flies_exactly_the_shipped_loop():
    sc = transient_scenario(0.03, 0.03)
    plain, rec_plain = run_offline(sc, stop_at_s=2.0)
    _, hooked, rec_hooked, _ = fly(sc, np.zeros(40), 2.0)
    assert hooked["max_altitude_loss_m"] == plain["max_altitude_loss_m"]
    assert_allclose(np.array(rec_hooked.pos_ned_m), np.array(rec_plain.pos_ned_m), rtol=0, atol=0)


def test_stop_at_ends_the_flight_at_that_sim_time():
    rep, rec = run_offline(transient_scenario(0.03, 0.03), stop_at_s=1.0)
    assert rep["outcome"] == "timeout"
    assert rec.t_s[-1] == pytest.approx(0.99)


@pytest.mark.parametrize("d", [0.2, -0.2, 0.9, -2.0])
def test_a_correction_moves_torque_between_the_running_rotors(d):
    """The first engaged command, corrected by d, against the shipped loop's own first command."""
    sc = transient_scenario(0.03, 0.03)
    k = 3  # the first birotor period: the reaction delay is 3 control periods
    _, plain, _ = fly(sc, np.zeros(1), 0.1)[1:]
    _, rec, _ = fly(sc, np.array([d]), 0.1)[1:]
    af = sc.load_airframe()
    b = af.birotor(sc.failed_motor)
    wmax = af.motor_speed_max_rad_s
    ip, im = b.plus_motor - 1, b.minus_motor - 1
    assert rec.motor_cmd_rad_s[k - 1] == plain.motor_cmd_rad_s[k - 1]  # the autopilot's last period: untouched
    w0, w1 = plain.motor_cmd_rad_s[k], rec.motor_cmd_rad_s[k]
    cp, cm = (w0[ip] / wmax) ** 2 + d, (w0[im] / wmax) ** 2 - d
    shift = max(cp, cm) - 1.0 if max(cp, cm) > 1.0 else min(cp, cm, 0.0)
    want = [min(max(cp - shift, 0.0), 1.0), min(max(cm - shift, 0.0), 1.0)]
    assert_allclose([(w1[ip] / wmax) ** 2, (w1[im] / wmax) ** 2], want, atol=1e-12)
    assert max(want) == pytest.approx(1.0) or abs(d) < 0.5  # a large correction pins one rotor at the limit
    assert all(0.0 <= v <= wmax for v in w1)
    # the loop's first command is the full differential (one rotor at wmax, the other off):
    # a correction that adds to it changes nothing, one against it moves torque back
    assert (w1 == w0) == (d * (w0[ip] - w0[im]) > 0)
