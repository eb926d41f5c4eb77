"""ISO 2631-1 weighting filters and exposure metrics against tabulated values and closed forms."""

from __future__ import annotations

import gc
import math
import tracemalloc

import numpy as np
import pytest
from numpy.testing import assert_allclose

from npts_roll.analysis.iso2631 import (
    BAND_LIMIT_FRACTION,
    HGCZ_VDV_LOWER_M_S175,
    HGCZ_VDV_UPPER_M_S175,
    MIN_DURATION_S,
    MIN_FS_HZ,
    ExposureMeter,
    WeightingFilter,
    analog_weighting,
    band_limit_hz,
    design_sos,
    hgcz_bounds_m_s2,
    magnitude,
)
from npts_roll.core.errors import ParameterError

EIGHT_HOURS_S = 8 * 3600.0

# ISO 8041 tabulated weighting factors (the brief's reference set) at the one-third-octave
# band centres 10^(n/10) Hz; the table prints them rounded to the nominal 1, 3.981 (3.15 is
# n=5), 7.943, 15.85 Hz. (name, n, value, decimals printed).
ISO8041_TABLE = [
    ("Wk", 0, 0.4825, 4),
    ("Wk", 6, 0.9648, 4),
    ("Wk", 9, 1.037, 3),
    ("Wk", 12, 0.7743, 4),
    ("Wd", 0, 1.011, 3),
]
# ISO 8041 values at the reference frequency 100 rad/s (15.915 Hz), as listed by ZETLab's
# "Frequency weighting functions" page (zetlab.com/en/shop/virtual-devices/frequency-weighting-functions).
ISO8041_AT_100_RAD_S = [("Wd", 0.1261, 4), ("Wj", 1.019, 3)]


@pytest.mark.parametrize(("name", "n", "value", "decimals"), ISO8041_TABLE)
def test_analog_magnitude_matches_iso8041_table(name: str, n: int, value: float, decimals: int) -> None:
    # Tolerance: half a unit in the last printed digit, i.e. the table's own rounding.
    assert abs(float(magnitude(name, 10.0 ** (n / 10))) - value) <= 0.5 * 10.0**-decimals


@pytest.mark.parametrize(("name", "value", "decimals"), ISO8041_AT_100_RAD_S)
def test_analog_magnitude_at_iso8041_reference_frequency(name: str, value: float, decimals: int) -> None:
    assert abs(float(magnitude(name, 100.0 / (2 * math.pi))) - value) <= 0.5 * 10.0**-decimals


def test_analog_polynomials_agree_with_sectionwise_magnitude() -> None:
    f = np.geomspace(0.1, 400.0, 300)
    for name in ("Wk", "Wd", "Wj"):
        b, a = analog_weighting(name)
        s = 2j * np.pi * f
        # Evaluating one degree-8 polynomial instead of four quadratics: rounding only.
        assert_allclose(np.abs(np.polyval(b, s) / np.polyval(a, s)), magnitude(name, f), rtol=1e-10)


def _sine_gain(filt: WeightingFilter, f_hz: float) -> float:
    """RMS out / RMS in of a settled sinusoid over a whole number of periods."""
    fs = filt.fs_hz
    settle_s = 12.0  # slowest pole: f1 = 0.4 Hz, Q = 0.71, time constant 0.56 s; e^-21 left
    n_periods = math.floor(8.0 * f_hz)
    n_measure = round(n_periods * fs / f_hz)
    n_settle = round(settle_s * fs)
    t = np.arange(n_settle + n_measure) / fs
    x = np.sin(2 * np.pi * f_hz * t)
    y = filt.apply(x)
    x_m, y_m = x[n_settle:], y[n_settle:]
    return math.sqrt(float(np.mean(y_m**2)) / float(np.mean(x_m**2)))


@pytest.mark.parametrize("fs_hz", [1000.0, 200.0])
@pytest.mark.parametrize(("name", "n", "value", "decimals"), ISO8041_TABLE)
def test_digital_filter_gain_on_sinusoids_matches_iso8041(fs_hz: float, name: str, n: int, value: float, decimals: int) -> None:
    # 2 %: the project's acceptance tolerance; the design itself is within 0.9 % below 16 Hz
    # even at 200 Hz (docs/iso2631.md), and the table rounding is < 0.05 %.
    gain = _sine_gain(WeightingFilter(name, fs_hz), 10.0 ** (n / 10))
    assert gain == pytest.approx(value, rel=0.02)


@pytest.mark.parametrize(
    ("fs_hz", "bound"),
    # Worst relative |W| error over 0.5-80 Hz documented in docs/iso2631.md, rounded up.
    [(200.0, 3e-2), (250.0, 1.5e-2), (400.0, 2e-3), (1000.0, 1e-4), (2000.0, 1e-5), (4800.0, 1e-5), (100_000.0, 1e-5)],
)
def test_digital_response_tracks_analog_over_the_iso_band(fs_hz: float, bound: float) -> None:
    f = np.geomspace(0.5, 80.0, 500)
    for name in ("Wk", "Wd", "Wj"):
        filt = WeightingFilter(name, fs_hz)
        err = np.abs(filt.frequency_response(f)) / magnitude(name, f) - 1.0
        assert np.max(np.abs(err)) < bound, name
        for row in filt.sos:
            assert np.max(np.abs(np.roots(row[3:]))) < 1.0  # every section stable


def test_chunked_push_equals_batch_apply() -> None:
    rng = np.random.default_rng(2631)
    x = rng.standard_normal(30_000)
    for name in ("Wk", "Wd", "Wj"):
        filt = WeightingFilter(name, 500.0)
        batch = filt.apply(x)
        pieces = []
        i = 0
        while i < x.size:
            n = int(rng.integers(1, 900))
            pieces.append(filt.push(x[i : i + n]))
            i += n
        # Same recursion, same order of operations; 1e-12 allows for nothing but rounding.
        assert_allclose(np.concatenate(pieces), batch, rtol=0, atol=1e-12)
        filt.reset()
        assert_allclose(filt.push(x[:100]), batch[:100], rtol=0, atol=1e-12)


def test_weighting_names_and_sampling_rates_are_validated() -> None:
    assert WeightingFilter("wk", 1000.0).name == "Wk"
    with pytest.raises(ParameterError):
        WeightingFilter("Wx", 1000.0)
    with pytest.raises(ParameterError):
        magnitude("W", 1.0)
    for bad_fs in (MIN_FS_HZ - 1.0, 10.0, 0.0, float("nan"), float("inf")):
        with pytest.raises(ParameterError):
            WeightingFilter("Wk", bad_fs)
        with pytest.raises(ParameterError):
            design_sos("Wd", bad_fs)
        with pytest.raises(ParameterError):
            ExposureMeter(bad_fs, "Wk")
    with pytest.raises(ParameterError):
        WeightingFilter("Wk", 1000.0).push(np.array([1.0, np.inf]))


# Rates a real IMU has (30 Hz Husky, 50 Hz Jackal, 100 Hz), and the ISO 8041 table entries each
# band limit 0.4 fs keeps. 3 %: the documented worst |W| error below 200 Hz is 2.7 %
# (docs/iso2631.md); the table rounding is < 0.05 %.
LOW_RATE_TABLE = [
    pytest.param(fs, name, n, value, decimals, id=f"{fs:g}Hz-{name}-n{n}")
    for fs in (30.0, 50.0, 100.0)
    for name, n, value, decimals in ISO8041_TABLE
    if 10.0 ** (n / 10) <= 0.4 * fs
]


@pytest.mark.parametrize(("fs_hz", "name", "n", "value", "decimals"), LOW_RATE_TABLE)
def test_below_200_hz_the_weighting_matches_iso8041_up_to_the_band_limit(
    fs_hz: float, name: str, n: int, value: float, decimals: int
) -> None:
    gain = _sine_gain(WeightingFilter(name, fs_hz), 10.0 ** (n / 10))
    assert gain == pytest.approx(value, rel=0.03)


@pytest.mark.parametrize("fs_hz", [20.0, 30.0, 50.0, 100.0, 150.0, 199.0])
def test_below_200_hz_the_response_tracks_analog_up_to_the_band_limit(fs_hz: float) -> None:
    for name in ("Wk", "Wd", "Wj"):
        filt = WeightingFilter(name, fs_hz)
        assert filt.band_limit_hz == pytest.approx(0.4 * fs_hz, rel=1e-12)
        f = np.geomspace(0.5, filt.band_limit_hz, 400)
        err = np.abs(filt.frequency_response(f)) / magnitude(name, f) - 1.0
        assert np.max(np.abs(err)) < 2.8e-2, name  # docs/iso2631.md: worst 2.7 % (at 199 Hz)
        for row in filt.sos:
            assert np.max(np.abs(np.roots(row[3:]))) < 1.0


def test_band_limit_and_the_rate_tolerance_at_200_hz() -> None:
    assert band_limit_hz(1000.0) == 80.0
    assert band_limit_hz(200.0) == 80.0
    # A 200 Hz sensor whose stamps say 199.9998 Hz is weighted over the whole band, not refused.
    assert band_limit_hz(199.9998) == 80.0
    assert band_limit_hz(150.0) == 60.0
    assert band_limit_hz(50.0) == 20.0
    assert BAND_LIMIT_FRACTION * 200.0 == 80.0  # the two rules meet at 200 Hz
    assert band_limit_hz(MIN_FS_HZ * 0.9999) == pytest.approx(0.4 * MIN_FS_HZ * 0.9999)
    full = ExposureMeter(199.9998, "Wk")
    full.push(np.ones(400))
    assert full.metrics is not None and full.metrics.full_band and full.metrics.band_limit_hz == 80.0
    flat = ExposureMeter(50.0, None)
    flat.push(np.ones(10))
    assert flat.metrics is not None and flat.metrics.band_limit_hz == 25.0 and not flat.metrics.full_band


def test_a_4_hz_sine_at_50_hz_has_the_weighted_rms_of_the_iso_table() -> None:
    # 3.981 Hz (band centre n = 6): |Wk| = 0.9648 in ISO 8041. Ten minutes at 50 Hz; the start-up
    # transient (slowest pole 0.56 s) adds < 0.1 % of the energy; 3 % is the design bound above.
    fs_hz, f_hz, amplitude = 50.0, 10.0 ** 0.6, 0.7
    t = np.arange(round(600 * fs_hz)) / fs_hz
    meter = ExposureMeter(fs_hz, "Wk")
    meter.push(amplitude * np.sin(2 * np.pi * f_hz * t))
    m = meter.metrics
    assert m is not None
    assert m.a_w_rms_m_s2 == pytest.approx(0.9648 * amplitude / math.sqrt(2.0), rel=0.03)
    assert m.band_limit_hz == 20.0
    assert m.full_band is False


FS = 1000.0
F_SINE = 5.0  # 200 samples a period; a sample falls on every crest


def _sine(amplitude: float, duration_s: float) -> np.ndarray:
    return amplitude * np.sin(2 * np.pi * F_SINE * np.arange(round(duration_s * FS)) / FS)


@pytest.mark.parametrize("weighting", [None, "none"])
def test_vdv_and_rms_of_a_sine_on_the_unweighted_path(weighting: str | None) -> None:
    amplitude, duration_s = 1.7, 10.0
    meter = ExposureMeter(FS, weighting)
    meter.push(_sine(amplitude, duration_s))
    m = meter.metrics
    assert m is not None and m.weighting == "none"
    # Over whole periods sum(sin^4) = 3N/8 and sum(sin^2) = N/2 exactly (the cos(2x) and
    # cos(4x) sums vanish), so VDV = (3/8 A^4 T)^(1/4) and a_w = A/sqrt(2) up to rounding.
    assert m.vdv_m_s175 == pytest.approx((3 / 8 * amplitude**4 * duration_s) ** 0.25, rel=1e-12)
    assert m.a_w_rms_m_s2 == pytest.approx(amplitude / math.sqrt(2), rel=1e-12)
    assert m.crest_factor == pytest.approx(math.sqrt(2), rel=1e-12)
    assert m.peak_m_s2 == pytest.approx(amplitude, rel=1e-12)
    assert m.duration_s == pytest.approx(duration_s, rel=1e-15)


def test_linear_running_rms_of_a_sine_is_a_over_sqrt2_once_the_window_is_full() -> None:
    amplitude = 0.9
    x = _sine(amplitude, 6.0)
    meter = ExposureMeter(FS, None, tau_s=1.0)
    rng = np.random.default_rng(8)
    i = 0
    while i < x.size:
        n = int(rng.integers(1, 1500))
        meter.push(x[i : i + n])
        i += n
        m = meter.metrics
        assert m is not None
        if i >= 1000:
            # Any 1000 consecutive samples are 5 whole periods: the same identity as above.
            assert m.running_rms_linear_m_s2 == pytest.approx(amplitude / math.sqrt(2), rel=1e-12)


def test_running_rms_step_responses_follow_the_closed_forms() -> None:
    amplitude = 2.0
    for tau_s in (1.0, 0.25):
        meter = ExposureMeter(FS, None, tau_s=tau_s)
        n_done = 0
        for n in (1, 7, 100, 250, 1000, 3, 1639):
            meter.push(np.full(n, amplitude))
            n_done += n
            m = meter.metrics
            assert m is not None
            t = n_done / FS
            # Eq. (3) for a unit step held from t = 0: ms(t) = A^2 (1 - exp(-t/tau)); the
            # recursion is its exact sample-and-hold solution, so only rounding separates them.
            expected_exp = amplitude * math.sqrt(1.0 - math.exp(-t / tau_s))
            assert m.running_rms_exp_m_s2 == pytest.approx(expected_exp, rel=1e-12)
            assert m.mtvv_exp_m_s2 == pytest.approx(expected_exp, rel=1e-12)  # monotone rise
            # Eq. (2), rectangular window of tau: A sqrt(min(t, tau)/tau).
            expected_lin = amplitude * math.sqrt(min(t, tau_s) / tau_s)
            assert m.running_rms_linear_m_s2 == pytest.approx(expected_lin, rel=1e-12)
            assert m.mtvv_linear_m_s2 == pytest.approx(expected_lin, rel=1e-12)


def test_mtvv_remembers_a_burst_after_it_has_passed() -> None:
    x = np.concatenate((np.zeros(2000), np.full(1000, 3.0), np.zeros(4000)))
    meter = ExposureMeter(FS, None)
    for start in range(0, x.size, 64):
        meter.push(x[start : start + 64])
    m = meter.metrics
    assert m is not None
    assert m.mtvv_linear_m_s2 == pytest.approx(3.0, rel=1e-12)  # window exactly on the burst
    assert m.mtvv_exp_m_s2 == pytest.approx(3.0 * math.sqrt(1 - math.exp(-1.0)), rel=1e-12)
    # Four seconds later the 1 s window holds only zeros; exactly zero, not a rounding residue.
    assert m.running_rms_linear_m_s2 == 0.0


def test_weighted_meter_running_rms_follows_the_weighting() -> None:
    f_hz, amplitude = 4.0, 1.0
    meter = ExposureMeter(FS, "Wk")
    meter.push(amplitude * np.sin(2 * np.pi * f_hz * np.arange(20_000) / FS))
    m = meter.metrics
    assert m is not None
    # The last 1 s window holds 4 whole periods of the settled output; the digital Wk is within
    # 1e-4 of the analog at 1 kHz (docs/iso2631.md), so 1e-3 is a loose bound.
    assert m.running_rms_linear_m_s2 == pytest.approx(amplitude / math.sqrt(2) * float(magnitude("Wk", f_hz)), rel=1e-3)


def test_k_factor_scales_accelerations_and_vdv_but_not_crest_factor() -> None:
    x = _sine(1.0, 4.0)
    plain, scaled = ExposureMeter(FS, None), ExposureMeter(FS, None, k_factor=1.4)
    plain.push(x)
    assert_allclose(scaled.push(x), 1.4 * x, rtol=1e-15)
    a, b = plain.metrics, scaled.metrics
    assert a is not None and b is not None
    for field in ("a_w_rms_m_s2", "vdv_m_s175", "peak_m_s2", "mtvv_linear_m_s2", "mtvv_exp_m_s2"):
        assert getattr(b, field) == pytest.approx(1.4 * getattr(a, field), rel=1e-12), field
    assert b.crest_factor == pytest.approx(a.crest_factor, rel=1e-12)
    assert b.k_factor == 1.4


def test_hgcz_bounds_follow_eq_b1_and_clamp_to_figure_b1() -> None:
    assert hgcz_bounds_m_s2(EIGHT_HOURS_S) == pytest.approx((0.45, 0.9), rel=1e-15)
    # a_w T^(1/2) constant: a quarter of the time doubles the boundaries.
    assert hgcz_bounds_m_s2(2 * 3600.0) == pytest.approx((0.9, 1.8), rel=1e-15)
    # Fig. B.1 covers 10 min .. 24 h: shorter and longer exposures use its end points.
    assert hgcz_bounds_m_s2(60.0) == pytest.approx(hgcz_bounds_m_s2(600.0), rel=1e-15)
    assert hgcz_bounds_m_s2(600.0) == pytest.approx((0.45 * math.sqrt(48), 0.9 * math.sqrt(48)), rel=1e-15)
    assert hgcz_bounds_m_s2(30 * 3600.0) == pytest.approx((0.45 / math.sqrt(3), 0.9 / math.sqrt(3)), rel=1e-15)
    with pytest.raises(ParameterError):
        hgcz_bounds_m_s2(0.0)


@pytest.mark.parametrize(("a_w", "zone"), [(0.3, "below"), (0.6, "caution"), (1.2, "above")])
def test_health_zone_of_a_steady_sine_over_an_8_h_day(a_w: float, zone: str) -> None:
    meter = ExposureMeter(FS, None, exposure_duration_s=EIGHT_HOURS_S)
    meter.push(_sine(a_w * math.sqrt(2), MIN_DURATION_S + 1.0))  # a verdict needs MIN_DURATION_S
    m = meter.metrics
    assert m is not None
    assert m.a_w_rms_m_s2 == pytest.approx(a_w, rel=1e-12)
    assert (m.hgcz_lower_m_s2, m.hgcz_upper_m_s2) == pytest.approx((0.45, 0.9), rel=1e-15)
    assert m.basic_method_valid and m.health_method == "rms"
    assert m.health_zone_rms == zone and m.health_zone == zone
    assert m.exposure_duration_s == EIGHT_HOURS_S


def test_shocks_with_crest_factor_above_9_are_judged_by_vdv() -> None:
    # 80 spikes of 20 m/s^2 in 240 s: a_w = sqrt(80 * 400 / 240000) = 0.37 m/s^2 ("below" over
    # 8 h by r.m.s.), but VDV over 8 h = (120 * 80 * 20^4 / 1000)^(1/4) = 35 m/s^1.75 ("above").
    x = np.zeros(240_000)
    x[1500::3000] = 20.0
    meter = ExposureMeter(FS, None, exposure_duration_s=EIGHT_HOURS_S)
    meter.push(x)
    m = meter.metrics
    assert m is not None
    assert m.a_w_rms_m_s2 == pytest.approx(math.sqrt(80 * 400 / 240_000), rel=1e-12)
    assert m.crest_factor > 9.0 and not m.basic_method_valid and m.health_method == "vdv"
    assert m.vdv_exposure_m_s175 == pytest.approx((480 * 20 * 20.0**4 / FS) ** 0.25, rel=1e-12)
    assert m.vdv_exposure_m_s175 > HGCZ_VDV_UPPER_M_S175 > HGCZ_VDV_LOWER_M_S175
    assert m.health_zone_rms == "below"
    assert m.health_zone_vdv == "above" and m.health_zone == "above"


def test_a_short_record_is_too_short_for_a_verdict_and_its_values_are_provisional() -> None:
    # The case: 1.8 s of strong vibration, scored "above" before. ISO 2631-1:1997
    # clause 5.5 (note): 227 s for an error under 3 dB at 90 % confidence down to 0.5 Hz.
    assert MIN_DURATION_S == 227.0
    meter = ExposureMeter(FS, None)
    meter.push(_sine(8.0 * math.sqrt(2), 1.8))  # a_w 8 m/s^2: above even the 10 min zone (6.2 m/s^2)
    m = meter.metrics
    assert m is not None and m.provisional and m.health_zone == "too_short"
    # No field carries a verdict the record cannot support (a reader of _rms alone saw "above").
    assert m.health_zone_rms == m.health_zone_vdv == "too_short"
    # The exposure is the record's 1.8 s: outside Fig. B.1, the clamp is said, not silent.
    assert m.hgcz_clamped and (m.hgcz_lower_m_s2, m.hgcz_upper_m_s2) == pytest.approx(hgcz_bounds_m_s2(600.0))
    meter.push(_sine(8.0 * math.sqrt(2), 600.0))  # now long enough, and inside Fig. B.1
    m = meter.metrics
    assert m is not None and not m.provisional and m.health_zone == "above" and not m.hgcz_clamped


def test_meter_lifecycle_and_validation() -> None:
    meter = ExposureMeter(FS, "Wd")
    assert meter.metrics is None
    assert meter.push(np.array([])).size == 0 and meter.metrics is None
    meter.push(np.ones(10))
    assert meter.metrics is not None
    meter.reset()
    assert meter.metrics is None
    with pytest.raises(ParameterError):
        meter.push(np.array([np.nan]))
    for kwargs in ({"k_factor": 0.0}, {"tau_s": 0.0}, {"tau_s": 1e-4}, {"exposure_duration_s": -1.0}):
        with pytest.raises(ParameterError):
            ExposureMeter(FS, None, **kwargs)
    with pytest.raises(ParameterError):
        ExposureMeter(FS, "Wz")


def test_meter_memory_is_constant_over_half_an_hour() -> None:
    # One float kept per sample would be 8 B x 360 000 = 2.9 MB; 64 kB is interpreter noise.
    fs = 200.0
    meter = ExposureMeter(fs, "Wk")
    chunk = np.random.default_rng(1).standard_normal(200)
    tracemalloc.start()
    try:
        # Warm up under tracing, so lazily built caches count before the baseline.
        for _ in range(60):
            meter.push(chunk)
            _ = meter.metrics
        gc.collect()  # count live memory only, not garbage awaiting the cycle collector
        before, _ = tracemalloc.get_traced_memory()
        for _ in range(1800):
            meter.push(chunk)
            _ = meter.metrics
        gc.collect()
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert after - before < 64_000
