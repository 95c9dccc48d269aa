"""The online loop-delay estimate from TIMESYNC round trips (pure core)."""

import pytest

from failsafe.core.linkdelay import LinkDelayEstimator, needed_loop_delay_s


def test_round_trips_are_matched_by_their_stamp_and_summarised():
    e = LinkDelayEstimator(window=10)
    for k in range(12):
        e.sent(1000 + k, k * 1.0)
        assert e.reply(1000 + k, k * 1.0 + 0.02 + 0.001 * (k % 3)) == pytest.approx(0.02 + 0.001 * (k % 3))
    est = e.estimate()
    assert est.samples == 10
    assert est.rtt_median_s == pytest.approx(0.021)
    assert 0.021 - 1e-12 <= est.rtt_p95_s <= 0.022 + 1e-12
    assert est.one_way_s == pytest.approx(0.5 * est.rtt_p95_s)


def test_foreign_duplicate_and_lost_replies_are_not_round_trips():
    e = LinkDelayEstimator()
    e.sent(1, 0.0)
    assert e.reply(2, 0.01) is None  # not ours (e.g. another client's TIMESYNC)
    assert e.reply(1, 0.01) == pytest.approx(0.01)
    assert e.reply(1, 0.02) is None  # a duplicate of a reply already taken
    e.sent(3, 0.0)
    e.sent(4, 5.0)  # probe 3's reply never came: forgotten after max_rtt_s
    assert 3 not in e.pending
    assert e.reply(3, 5.1) is None
    assert e.unmatched == 3
    assert e.estimate() is None  # too few samples to say anything


@pytest.mark.parametrize("rtt_s, expected_s", [(0.0, 0.02), (0.001, 0.02), (0.012, 0.03), (0.04, 0.04), (0.061, 0.05)])
def test_the_delay_to_design_for(rtt_s, expected_s):
    e = LinkDelayEstimator()
    for k in range(10):
        e.sent(k, float(k))
        e.reply(k, k + rtt_s)
    # one-way = rtt/2, plus a 10 ms sample age and a 10 ms output period, to the nearest 10 ms
    assert needed_loop_delay_s(e.estimate(), 0.01, 0.01) == pytest.approx(expected_s)
