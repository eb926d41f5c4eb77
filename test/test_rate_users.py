"""The fit and the heading inference take the sample rate from core.rate.estimate_rate_hz.

Stamps with a skewed jitter (two short intervals, one long, repeating) put the median interval
far from the mean one, so ``1e9 / median(diff)`` and the true rate disagree; the cases below are
chosen so that only the true rate gives the right answer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from npts_roll.analysis.identify import SpectralFit
from npts_roll.core.conditioning import ConditioningConfig
from npts_roll.core.errors import FitError
from npts_roll.core.gravity import forward_from_turns
from npts_roll.core.params import RollParams
from npts_roll.core.rate import estimate_rate_hz

T0_NS = 1_700_000_000_000_000_000


def skewed_stamps(short_ms: float, long_ms: float, n: int) -> np.ndarray:
    """Intervals short, short, long, short, short, long, ...: median short, mean (2 short + long) / 3."""
    steps = np.tile([short_ms, short_ms, long_ms], n // 3 + 1)[: n - 1] * 1e6
    return T0_NS + np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)


@dataclass(frozen=True)
class Series:
    stamp_ns: np.ndarray
    linear_acceleration: np.ndarray
    angular_velocity: np.ndarray


def test_the_skewed_stamps_have_the_rates_the_cases_rely_on() -> None:
    est = estimate_rate_hz(skewed_stamps(10.0, 30.0, 3001))
    assert est.rate_hz == pytest.approx(60.0)  # 3 samples per 50 ms
    assert est.median_rate_hz == pytest.approx(100.0)  # 1 / 10 ms
    assert est.n_gaps == 0  # 30 ms < GAP_PERIODS x 10 ms: jitter, not a gap


def test_fit_refuses_a_floor_imu_whose_true_rate_cannot_resolve_the_band() -> None:
    # 60 Hz of samples cannot resolve the default band up to 30 Hz (needs 2.2 x 30 = 66 Hz); the
    # median interval would claim 100 Hz and let it through.
    stamps = skewed_stamps(10.0, 30.0, 3001)
    rng = np.random.default_rng(0)
    acc = rng.normal(0.0, 0.1, (stamps.size, 3)) + np.array([0.0, 0.0, 9.81])
    gyro = rng.normal(0.0, 0.01, (stamps.size, 3))
    floor = Series(stamps, acc, gyro)
    with pytest.raises(FitError, match=r"floor IMU at 60 Hz cannot resolve the band up to 30"):
        SpectralFit(floor, npts=floor, patient=None, initial=RollParams())


def _turning_record(stamp_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """FLU IMU on a vehicle at 10 m/s weaving at 0.05 Hz: yaw rate r, centripetal v r to the left."""
    t = (stamp_ns - stamp_ns[0]) * 1e-9
    r = 0.2 * np.sin(2.0 * np.pi * 0.05 * t)
    acc = np.column_stack([np.zeros_like(t), 10.0 * r, np.full_like(t, 9.81)])
    gyro = np.column_stack([np.zeros_like(t), np.zeros_like(t), r])
    return acc, gyro


def test_heading_from_turns_needs_the_true_rate_for_its_filter() -> None:
    cfg = ConditioningConfig()
    up = np.array([0.0, 0.0, 1.0])
    regular = T0_NS + np.arange(0, 120_000_000_000, 20_000_000, dtype=np.int64)  # 50 Hz, 120 s
    acc, gyro = _turning_record(regular)
    # Forward = left x up = +x of a FLU sensor (REP-103).
    forward = forward_from_turns(regular, acc, gyro, cfg, up)
    assert forward is not None
    np.testing.assert_allclose(forward, [1.0, 0.0, 0.0], atol=1e-6)
    # 2.7 Hz of samples (intervals 0.2, 0.2, 0.7 s) are below the 4 Hz its 1 Hz low-pass needs:
    # no answer, where the median interval (5 Hz) would have filtered them as if regular.
    skewed = skewed_stamps(200.0, 700.0, 331)  # 110 whole patterns, 121 s
    assert estimate_rate_hz(skewed).rate_hz == pytest.approx(3.0 / 1.1, rel=1e-3)
    acc, gyro = _turning_record(skewed)
    assert forward_from_turns(skewed, acc, gyro, cfg, up) is None
