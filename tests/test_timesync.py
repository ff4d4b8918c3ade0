"""TIMESYNC offset estimation (pure)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.timesync import TimesyncEstimator

MS = 1_000_000


def exchange(
    est: TimesyncEstimator, t_local_ns: int, offset_ns: int, up_ns: int, down_ns: int
) -> None:
    tc1, ts1 = est.request(t_local_ns)
    assert tc1 == 0
    remote = t_local_ns + up_ns + offset_ns
    est.handle(remote, ts1, t_local_ns + up_ns + down_ns)


def test_symmetric_delay_gives_the_exact_offset() -> None:
    est = TimesyncEstimator()
    exchange(est, 1_000 * MS, offset_ns=-700 * MS, up_ns=2 * MS, down_ns=2 * MS)
    assert est.offset_ns == pytest.approx(-700 * MS)
    assert est.last_rtt_ns == 4 * MS
    assert est.remote_s(10.0) == pytest.approx(9.3)


def test_asymmetric_delay_error_is_half_the_asymmetry() -> None:
    est = TimesyncEstimator(alpha=1.0)
    exchange(est, 0, offset_ns=5 * MS, up_ns=3 * MS, down_ns=1 * MS)
    assert est.offset_ns == pytest.approx(5 * MS + 1 * MS)


def test_jitter_is_averaged() -> None:
    rng = np.random.default_rng(1)
    est = TimesyncEstimator(alpha=0.1)
    for k in range(200):
        up, down = (int(x) for x in rng.uniform(0.2, 3.0, 2) * MS)
        exchange(est, k * 100 * MS, offset_ns=123 * MS, up_ns=up, down_ns=down)
    assert est.offset_ns is not None
    assert abs(est.offset_ns - 123 * MS) < 0.5 * MS


def test_slow_answers_are_refused() -> None:
    est = TimesyncEstimator(max_rtt_ns=10 * MS)
    exchange(est, 0, offset_ns=0, up_ns=20 * MS, down_ns=1 * MS)
    assert est.offset_ns is None and est.refused == 1
    assert est.remote_ns(5) is None


def test_a_clock_jump_resets_after_consecutive_outliers() -> None:
    est = TimesyncEstimator(reset_threshold_ns=50 * MS, reset_after=3)
    exchange(est, 0, offset_ns=0, up_ns=MS, down_ns=MS)
    for k in range(1, 3):
        exchange(est, k * 100 * MS, offset_ns=-5_000 * MS, up_ns=MS, down_ns=MS)
        assert est.offset_ns == pytest.approx(0.0)  # a single glitch does not move it
    exchange(est, 300 * MS, offset_ns=-5_000 * MS, up_ns=MS, down_ns=MS)
    assert est.offset_ns == pytest.approx(-5_000 * MS) and est.resets == 1


def test_remote_requests_are_answered_with_our_time() -> None:
    est = TimesyncEstimator()
    assert est.handle(0, 777, 42) == (42, 777)
    assert est.offset_ns is None


def test_bad_parameters_name_the_field() -> None:
    with pytest.raises(ValueError, match="alpha"):
        TimesyncEstimator(alpha=0.0)
