from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from npts_roll.analysis.monitoring import Exposure, Monitor
from npts_roll.analysis.spectra import WelchConfig, welch
from npts_roll.core.conditioning import ConditioningConfig
from npts_roll.core.pipeline import Pipeline
from npts_roll.sim.imu_sim import floor_imu


def predictions(fs_hz: float = 1000.0, seconds: float = 40.0, gap_at_s: float | None = None):
    t = np.arange(0.0, seconds, 1 / fs_hz)
    om = 2 * np.pi * 8.2
    zdd = 0.8 * np.sin(om * t)
    acc, gyro = floor_imu(zdd, 0.1 * np.sin(2 * np.pi * 3 * t), np.zeros(t.size), np.zeros(t.size), ConditioningConfig())
    stamps = np.round(t * 1e9).astype(np.int64) + 10**18
    if gap_at_s is not None:
        stamps[t >= gap_at_s] += 2_000_000_000
    return Pipeline().push_batch(stamps, acc, gyro)[1]


def test_rolling_spectra_equal_batch_welch_of_the_same_predictions() -> None:
    pred = predictions()
    mon = Monitor(fs_hz=1000.0, n_segments=1000)
    for lo in range(0, len(pred), 777):  # arbitrary chunks, as callbacks deliver them
        mon.push(type(pred).from_rows(pred.stamp_ns[lo:lo + 777], pred.status[lo:lo + 777], pred.raw[lo:lo + 777]))
    spectra = mon.spectra()
    ref = welch(pred.patient_vertical_m_s2, WelchConfig.matlab(1000.0))
    got = spectra["patient_vertical"]
    assert got is not None and got.units == "(m/s^2)^2/Hz"
    np.testing.assert_allclose(got.psd, ref.psd, rtol=1e-10)
    _scipy_f, scipy_p = signal.welch(pred.npts_vertical_m_s2, **WelchConfig.matlab(1000.0).scipy_welch_kwargs())
    np.testing.assert_allclose(spectra["npts_vertical"].psd, scipy_p, rtol=1e-10)  # type: ignore[union-attr]
    assert spectra["npts_vertical"].peak_hz() == pytest.approx(8.2, abs=1000 / 1024)  # type: ignore[union-attr]


def test_rate_is_estimated_and_exposure_is_reported() -> None:
    pred = predictions(fs_hz=500.0, seconds=20.0)
    mon = Monitor()
    mon.push(pred)
    assert mon.fs_hz == pytest.approx(500.0)
    exp = mon.exposure()
    rms = np.sqrt(np.mean(pred.patient_vertical_m_s2**2))
    # Wk at 8.2 Hz is ~1.03 (ISO 8041): the weighted r.m.s. is close to the unweighted one.
    assert exp["patient_vertical"].a_w_rms_m_s2 == pytest.approx(rms, rel=0.08)
    # A settled sine: over whole periods mean(sin^4) = 3/8 and mean(sin^2) = 1/2, so
    # VDV = (3/8 A^4 T)^(1/4) = 1.5^(1/4) a_w T^(1/4); 2 % for the start-up transient.
    vertical = exp["patient_vertical"]
    assert vertical.vdv_m_s175 == pytest.approx(1.5**0.25 * vertical.a_w_rms_m_s2 * vertical.duration_s**0.25, rel=0.02)
    assert exp["patient_lateral"].duration_s == pytest.approx(20.0, abs=0.01)


def test_a_model_restart_restarts_the_spectral_window() -> None:
    pred = predictions(seconds=30.0, gap_at_s=20.0)
    mon = Monitor(fs_hz=1000.0, n_segments=1000)
    mon.push(pred)
    after = pred.stamp_ns >= pred.stamp_ns[pred.status != 0][0]
    ref = welch(pred.patient_vertical_m_s2[after], WelchConfig.matlab(1000.0))
    np.testing.assert_allclose(mon.spectra()["patient_vertical"].psd, ref.psd, rtol=1e-10)  # type: ignore[union-attr]


def test_live_at_30_hz_with_jittered_stamps_the_rate_segments_and_band_follow_the_record() -> None:
    pred = predictions(fs_hz=1000.0, seconds=41.0)
    # Samples 30, 30, 40 ms apart: 100 ms every three samples, 30 Hz; by the median interval it
    # would be 33.3 Hz. 1200 intervals: a whole number of patterns.
    index = np.concatenate(([0], np.cumsum(np.resize([30, 30, 40], 1200))))
    slow = type(pred).from_rows(pred.stamp_ns[index], pred.status[index], pred.raw[index])
    mon = Monitor()
    assert mon.band_limit_hz is None and mon.welch_choice is None
    mon.push(slow)
    assert mon.fs_hz == pytest.approx(30.0, rel=1e-12)
    assert mon.rate is not None and mon.rate.median_rate_hz == pytest.approx(1000 / 30, rel=1e-12)
    # A minute at 30 Hz is 1800 samples: 1000 points give 2 segments, 512 give 6, 256 give
    # (1800 - 256) // 128 + 1 = 13 >= 8 at 0.117 Hz (docs/iso2631.md, "Spectra").
    choice = mon.welch_choice
    assert choice is not None and choice.config.nperseg == 256 and choice.rule == "shortened"
    spectrum = mon.spectra()["patient_vertical"]
    assert spectrum is not None and spectrum.freq_hz[-1] == pytest.approx(15.0, rel=1e-12)
    # Weighted metrics cover 0.5-12 Hz (0.4 fs) and say so.
    assert mon.band_limit_hz == pytest.approx(12.0, rel=1e-12)
    vertical = mon.exposure()["patient_vertical"]
    assert vertical is not None and vertical.band_limit_hz == pytest.approx(12.0) and not vertical.full_band


def test_a_given_shorter_segment_is_never_lengthened_live() -> None:
    mon = Monitor(fs_hz=40.0, welch=WelchConfig(fs_hz=1.0, nperseg=128, noverlap=64, nfft=256, n_segments=8))
    assert mon.welch is not None and (mon.welch.nperseg, mon.welch.fs_hz) == (128, 40.0)
    assert mon.welch_choice is not None and mon.welch_choice.rule == "configured"


def test_below_20_hz_the_spectra_go_on_and_the_metrics_say_why_they_are_off() -> None:
    pred = predictions(fs_hz=1000.0, seconds=30.0)
    index = np.arange(0, len(pred), 100)  # 10 Hz
    slow = type(pred).from_rows(pred.stamp_ns[index], pred.status[index], pred.raw[index])
    mon = Monitor()
    mon.push(slow)
    assert mon.fs_hz == pytest.approx(10.0, rel=1e-12)
    assert mon.exposure() == {"patient_vertical": None, "patient_lateral": None}
    assert mon.band_limit_hz is None and "20 Hz minimum" in mon.exposure_note
    spectrum = mon.spectra()["floor_vertical"]
    assert spectrum is not None and spectrum.freq_hz[-1] == pytest.approx(5.0, rel=1e-12)


def test_replay_exposure_is_the_monitors_fed_in_chunks() -> None:
    # One exposure path: the node's Monitor, fed chunk by chunk across a model restart, and the
    # offline replay's _exposure, fed the whole record, give the same metrics.
    from dataclasses import asdict

    from npts_roll.jobs.replay_stages import _band_limit, _exposure_rows

    pred = predictions(fs_hz=500.0, seconds=30.0, gap_at_s=12.0)
    mon = Monitor(fs_hz=500.0, exposure_duration_s=3600.0)
    for lo in range(0, len(pred), 613):
        mon.push(type(pred).from_rows(pred.stamp_ns[lo:lo + 613], pred.status[lo:lo + 613], pred.raw[lo:lo + 613]))
    band_hz = _band_limit(500.0, 500.0)
    whole = Exposure(500.0, exposure_duration_s=3600.0)
    whole.push(pred)
    offline = _exposure_rows(whole, band_hz)
    assert band_hz == 80.0 and mon.band_limit_hz == 80.0  # ISO 2631-1's 0.5-80 Hz from 200 Hz up
    for axis, live in mon.exposure().items():
        row = offline[axis]
        assert live is not None and row is not None
        for key, value in asdict(live).items():
            if isinstance(value, float):
                assert row[key] == pytest.approx(value, rel=1e-12, abs=1e-15), (axis, key)
            else:  # the weighting's name, flags
                assert row[key] == value, (axis, key)
    # The 8.2 Hz heave shows in the vertical dose, not in the lateral one (3 Hz sway, smaller).
    assert offline["patient_vertical"]["a_w_rms_m_s2"] > 2.0 * offline["patient_lateral"]["a_w_rms_m_s2"]  # type: ignore[operator]


def test_exposure_below_the_iso_minimum_rate_says_why_and_has_no_metrics() -> None:
    from npts_roll.analysis.monitoring import EXPOSURES, Exposure

    pred = predictions(fs_hz=15.0, seconds=30.0)
    exposure = Exposure(15.0)
    exposure.push(pred)
    assert exposure.metrics() == dict.fromkeys(EXPOSURES)
    assert exposure.band_limit_hz is None and "20 Hz minimum" in exposure.note
