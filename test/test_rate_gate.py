"""Without a given rate, the first pushes wait at the rate gate until 64 stamps are seen, then all go on in order.

The node's Monitor and a trip's exposure, fed a record in pieces of 10 predictions, must end with
the numbers they give when told the rate and fed the whole record at once (a path that never
passes the gate): a piece lost at the gate, fed twice or out of order would change them.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import asdict

import numpy as np
import pytest

from npts_roll.analysis.monitoring import Monitor
from npts_roll.analysis.trip import TRIP_AXES, TripExposure
from npts_roll.core.conditioning import ConditioningConfig
from npts_roll.core.pipeline import Pipeline, Predictions
from npts_roll.sim.imu_sim import floor_imu

FS_HZ = 500.0  # stamps exactly 2 ms apart: the rate a hand reads off them
PIECE = 10  # predictions a push; 64 stamps arrive with the 7th push


def _predictions(seconds: float = 12.0) -> Predictions:
    t = np.arange(0.0, seconds, 1 / FS_HZ)
    acc, gyro = floor_imu(0.8 * np.sin(2 * np.pi * 8.2 * t), 0.1 * np.sin(2 * np.pi * 3 * t), np.zeros(t.size),
                          np.zeros(t.size), ConditioningConfig())
    stamps = 10**18 + np.arange(t.size, dtype=np.int64) * 2_000_000
    return Pipeline().push_batch(stamps, acc, gyro)[1]


def _pieces(pred: Predictions) -> Iterator[Predictions]:
    for lo in range(0, len(pred), PIECE):
        yield Predictions.from_rows(pred.stamp_ns[lo:lo + PIECE], pred.status[lo:lo + PIECE], pred.raw[lo:lo + PIECE])


def test_the_monitor_waits_for_64_stamps_then_takes_every_push_in_order() -> None:
    pred = _predictions()
    gated = Monitor(exposure_duration_s=3600.0)
    for k, piece in enumerate(_pieces(pred), 1):
        gated.push(piece)
        assert (gated.fs_hz is None) == (k * PIECE < 64), k
    assert gated.fs_hz == pytest.approx(FS_HZ, rel=1e-12)
    given = Monitor(fs_hz=FS_HZ, exposure_duration_s=3600.0)
    given.push(pred)
    for axis, metrics in given.exposure().items():
        got = gated.exposure()[axis]
        assert metrics is not None and got is not None
        for key, value in asdict(metrics).items():
            assert getattr(got, key) == (pytest.approx(value, rel=1e-9) if isinstance(value, float) else value), (axis, key)
    for name, spectrum in given.spectra().items():
        got_spectrum = gated.spectra()[name]
        assert spectrum is not None and got_spectrum is not None
        np.testing.assert_allclose(got_spectrum.psd, spectrum.psd, rtol=1e-9, err_msg=name)


def test_a_trip_waits_for_64_stamps_then_takes_every_push_in_order() -> None:
    pred = _predictions()
    gated = TripExposure()
    for k, piece in enumerate(_pieces(pred), 1):
        gated.push(piece)
        assert (gated.fs_hz is None) == (k * PIECE < 64), k
    assert gated.rates_hz == [pytest.approx(FS_HZ, rel=1e-12)]
    given = TripExposure(FS_HZ)
    given.push(pred)
    assert (gated.first_stamp_ns, gated.last_stamp_ns) == (int(pred.stamp_ns[0]), int(pred.stamp_ns[-1]))
    for name in TRIP_AXES:
        want = given.doses[name].to_dict()
        assert gated.doses[name].samples == len(pred), name  # every prediction counted, once
        for key, value in gated.doses[name].to_dict().items():
            assert value == pytest.approx(want[key], rel=1e-9), (name, key)
