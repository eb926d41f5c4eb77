"""Resampling a floor IMU onto a uniform grid: values, gaps, resets and bad rows, checked by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from npts_roll.core.errors import ParameterError
from npts_roll.io.cdr import ImuBatch
from npts_roll.io.resample import resample_imu

G = 9.80665


def _imu(stamp_ns: np.ndarray, acc: np.ndarray, gyro: np.ndarray | None = None) -> ImuBatch:
    n = stamp_ns.size
    cov = np.zeros((n, 9))
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    return ImuBatch(stamp_ns=stamp_ns.astype(np.int64), orientation=quat, orientation_cov=cov,
                    angular_velocity=np.zeros((n, 3)) if gyro is None else gyro, angular_velocity_cov=cov,
                    linear_acceleration=acc, linear_acceleration_cov=cov, frame_id="imu")


def _jittered_40_hz(seconds: float) -> np.ndarray:
    # 22, 22, 22, 34 ms: 40 Hz on average, stamps the true sample instants.
    steps = np.resize(np.array([22, 22, 22, 34]) * 1_000_000, round(seconds * 40))
    return 5_000_000_000 + np.concatenate(([0], np.cumsum(steps)))


def test_a_jittered_sine_comes_out_on_an_exact_grid_with_its_values() -> None:
    t_ns = _jittered_40_hz(30.0)
    t_s = (t_ns - t_ns[0]) * 1e-9
    acc = np.column_stack((np.zeros_like(t_s), 0.3 * np.sin(2 * np.pi * 1.0 * t_s), G + np.zeros_like(t_s)))
    out, info = resample_imu(_imu(t_ns, acc), 100.0)
    assert (info.input_rate_hz, info.up, info.down) == (pytest.approx(40.0, rel=1e-12), 5, 2)
    assert np.all(np.diff(out.stamp_ns) == 10_000_000)  # exactly 100 Hz
    assert out.stamp_ns[0] == t_ns[0] and out.stamp_ns[-1] <= t_ns[-1]
    ts = (out.stamp_ns - t_ns[0]) * 1e-9
    inner = (ts > 1.0) & (ts < ts[-1] - 1.0)
    # Linear interpolation of a 1 Hz sine over <= 34 ms: error <= A (w dt)^2 / 8 = 0.3 * 0.0057.
    assert np.max(np.abs(out.linear_acceleration[inner, 1] - 0.3 * np.sin(2 * np.pi * ts[inner]))) < 0.3 * 0.0060
    # Gravity stays gravity up to the run ends (padtype="line"), no ringing.
    assert np.max(np.abs(out.linear_acceleration[:, 2] - G)) < 1e-9
    assert np.allclose(np.linalg.norm(out.orientation, axis=1), 1.0)


def test_a_gap_stays_a_gap_and_a_reset_starts_a_new_run() -> None:
    first = 10**9 + np.arange(200) * 20_000_000  # 50 Hz, 4 s
    second = first[-1] + 3 * 10**9 + np.arange(100) * 20_000_000  # after a 3 s hole
    again = 10**9 + np.arange(60) * 20_000_000  # the recording starts over
    t_ns = np.concatenate((first, second, again))
    acc = np.tile([0.0, 0.0, G], (t_ns.size, 1))
    out, info = resample_imu(_imu(t_ns, acc), 100.0)
    assert (info.runs, info.gaps, info.resets) == (3, 1, 1)
    hole = (out.stamp_ns > first[-1]) & (out.stamp_ns < second[0])
    assert not hole.any()
    # Each run keeps its span: 199 * 2 + 1, 99 * 2 + 1 and 59 * 2 + 1 samples at 100 Hz.
    assert info.samples_out == len(out) == 399 + 199 + 119


def test_bad_rows_are_dropped_and_counted_and_bad_rates_refused() -> None:
    t_ns = 10**9 + np.arange(100) * 20_000_000
    t_ns[51] = t_ns[50]  # a repeated stamp
    acc = np.tile([0.0, 0.0, G], (100, 1))
    acc[10, 0] = math.nan
    out, info = resample_imu(_imu(t_ns, acc), 50.0)
    assert (info.dropped_nonfinite, info.dropped_duplicate, info.samples_in) == (1, 1, 100)
    assert np.all(np.isfinite(out.linear_acceleration))
    for bad in (0.0, -5.0, math.inf, math.nan):
        with pytest.raises(ParameterError, match="--resample"):
            resample_imu(_imu(t_ns, acc), bad)
    with pytest.raises(ParameterError, match="--resample"):
        resample_imu(_imu(t_ns[:1], acc[:1]), 100.0)
