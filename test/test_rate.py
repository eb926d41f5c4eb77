"""The one sample-rate estimator, on stamp patterns written by hand."""

from __future__ import annotations

import numpy as np
import pytest

from npts_roll.core.errors import ParameterError
from npts_roll.core.rate import GAP_PERIODS, estimate_rate_hz

MS = 1_000_000  # ns


def _stamps(intervals_ms: list[float], start_ns: int = 1_700_000_000 * 10**9) -> np.ndarray:
    return start_ns + np.concatenate(([0], np.cumsum(np.asarray(intervals_ms) * MS))).astype(np.int64)


def test_a_perfect_40_hz_grid_is_40_hz_with_no_jitter() -> None:
    est = estimate_rate_hz(_stamps([25.0] * 400))
    assert est.rate_hz == pytest.approx(40.0, rel=1e-12)
    assert est.median_rate_hz == pytest.approx(40.0, rel=1e-12)
    assert est.jitter_s == 0.0
    assert (est.n_intervals, est.n_duplicates, est.n_resets, est.n_gaps) == (400, 0, 0, 0)


def test_skewed_jitter_does_not_bias_the_rate_as_the_median_does() -> None:
    # Three short intervals and one long, 100 ms every four samples: 40 Hz. The median
    # interval is 22 ms (45.45 Hz), 14 % off.
    est = estimate_rate_hz(_stamps([22.0, 22.0, 22.0, 34.0] * 250))
    assert est.rate_hz == pytest.approx(40.0, rel=1e-12)
    assert est.median_rate_hz == pytest.approx(1000.0 / 22.0, rel=1e-12)
    # Deviations -3, -3, -3, +9 ms from the 25 ms mean: sqrt(27) ms.
    assert est.jitter_s == pytest.approx(np.sqrt(27.0) * 1e-3, rel=1e-9)
    assert est.jitter_fraction == pytest.approx(np.sqrt(27.0) / 25.0, rel=1e-9)
    assert est.n_gaps == 0


def test_vectornav_like_22_to_78_ms_intervals_count_as_jitter_not_gaps() -> None:
    # Seventeen 22 ms intervals then one of 78 ms (3.1 periods): 18 intervals in 452 ms.
    rng = np.random.default_rng(40)
    blocks = [rng.permutation([22.0] * 17 + [78.0]).tolist() for _ in range(60)]
    est = estimate_rate_hz(_stamps([d for b in blocks for d in b]))
    assert est.rate_hz == pytest.approx(18 / 0.452, rel=1e-12)
    assert est.n_gaps == 0
    assert GAP_PERIODS > 78.0 / 22.0


def test_duplicates_resets_and_gaps_are_counted_and_left_out() -> None:
    run = _stamps([25.0] * 200)
    dup = np.insert(run, [50, 120, 120], run[[50, 120, 120]])  # three repeated stamps
    gap = run[-1] + 10_000 * MS + _stamps([25.0] * 100, start_ns=0)  # 10 s hole, then 40 Hz again
    back = run[0] + _stamps([25.0] * 80, start_ns=0)  # the recording starts over
    est = estimate_rate_hz(np.concatenate((dup, gap, back)))
    assert est.rate_hz == pytest.approx(40.0, rel=1e-12)
    assert est.n_duplicates == 3
    assert est.n_gaps == 1
    assert est.n_resets == 1
    assert est.n_intervals == 200 + 100 + 80


def test_float_stamps_and_too_few_stamps() -> None:
    assert estimate_rate_hz(np.arange(100) * 0.02e9).rate_hz == pytest.approx(50.0, rel=1e-12)
    for bad in ([], [5], [7, 7, 7], [9, 8]):
        with pytest.raises(ParameterError, match="distinct"):
            estimate_rate_hz(np.asarray(bad, dtype=np.int64))
    with pytest.raises(ParameterError):
        estimate_rate_hz(np.zeros((3, 2), dtype=np.int64))
