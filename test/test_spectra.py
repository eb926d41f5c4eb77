"""Welch PSD: streaming and batch against scipy.signal.welch, presets, Parseval, validation."""

from __future__ import annotations

import dataclasses
import gc
import math
import tracemalloc

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import signal

from npts_roll.analysis.spectra import RollingWelch, Spectrum, WelchConfig, adapt_welch, segments_in, welch
from npts_roll.core.errors import ParameterError

FS_HZ = 1000.0
# Same arithmetic in a different order (running sum vs numpy mean, numpy vs scipy FFT): the
# only differences are rounding, ~1e-15 relative; 1e-10 leaves five orders of margin.
RTOL = 1e-10


def _atol(psd: np.ndarray) -> float:
    # Bins that detrending empties sit at the rounding floor of the largest bin, where a
    # relative comparison is meaningless: 1e-13 of the peak is still 1000x that floor.
    return 1e-13 * float(np.max(psd))


def _push_in_random_chunks(rw: RollingWelch, x: np.ndarray, rng: np.random.Generator, max_chunk: int) -> int:
    completed = 0
    i = 0
    while i < x.size:
        n = int(rng.integers(1, max_chunk + 1))
        completed += rw.push(x[i : i + n])
        i += n
    return completed


CONFIGS = [
    pytest.param(WelchConfig.matlab(FS_HZ), id="matlab"),
    pytest.param(WelchConfig.scipy(FS_HZ), id="scipy"),
    pytest.param(
        WelchConfig(FS_HZ, nperseg=300, noverlap=100, nfft=1001, window="hann", symmetric_window=False, detrend="linear"),
        id="hann-linear-odd-nfft",
    ),
    pytest.param(WelchConfig(FS_HZ, nperseg=128, noverlap=0, nfft=128, window=("kaiser", 8.0)), id="kaiser-no-overlap"),
]


@pytest.mark.parametrize("config", CONFIGS)
def test_rolling_with_k_covering_everything_equals_scipy_welch(config: WelchConfig) -> None:
    rng = np.random.default_rng(20240611)
    x = rng.standard_normal(12_345) + 0.3 * np.sin(2 * np.pi * 9.0 * np.arange(12_345) / FS_HZ)
    n_total = (x.size - config.nperseg) // config.hop + 1
    config = dataclasses.replace(config, n_segments=n_total + 5)
    rw = RollingWelch(config, units="(m/s^2)^2/Hz", label="floor z")

    completed = _push_in_random_chunks(rw, x, rng, max_chunk=2 * config.nperseg)

    f_ref, p_ref = signal.welch(x, **config.scipy_welch_kwargs())
    spec = rw.spectrum
    assert spec is not None
    assert completed == n_total == spec.n_segments == rw.total_segments
    assert spec.units == "(m/s^2)^2/Hz" and spec.label == "floor z"
    assert_allclose(spec.freq_hz, f_ref, rtol=1e-15)
    assert_allclose(spec.psd, p_ref, rtol=RTOL, atol=_atol(p_ref))


@pytest.mark.parametrize("config", CONFIGS)
def test_batch_welch_equals_scipy_welch(config: WelchConfig) -> None:
    rng = np.random.default_rng(7)
    x = rng.standard_normal(20_000)
    spec = welch(x, config)
    _, p_ref = signal.welch(x, **config.scipy_welch_kwargs())
    assert spec.n_segments == (x.size - config.nperseg) // config.hop + 1
    assert_allclose(spec.psd, p_ref, rtol=RTOL, atol=_atol(p_ref))


def test_sliding_window_equals_scipy_on_the_last_k_segments_span() -> None:
    config = WelchConfig.matlab(FS_HZ, n_segments=7)
    rng = np.random.default_rng(3)
    x = rng.standard_normal(40_000) * (1.0 + 0.5 * np.sin(np.arange(40_000) / 3000.0))
    rw = RollingWelch(config)
    i = 0
    checked = 0
    while i < x.size:
        n = int(rng.integers(1, 1700))
        rw.push(x[i : i + n])
        i += n
        spec = rw.spectrum
        if spec is None:
            continue
        k = spec.n_segments
        assert k == min(rw.total_segments, config.n_segments)
        start = (rw.total_segments - k) * config.hop
        span = x[start : start + config.nperseg + (k - 1) * config.hop]
        _, p_ref = signal.welch(span, **config.scipy_welch_kwargs())
        assert_allclose(spec.psd, p_ref, rtol=RTOL, atol=_atol(p_ref))
        checked += 1
    # Many updates with the window full, so subtraction and periodic re-summing both ran.
    assert rw.total_segments > 10 * config.n_segments and checked > 20


def test_loud_transient_leaving_the_window_does_not_leave_rounding_behind() -> None:
    # A 1e4 amplitude ratio is a 1e8 power ratio: subtracting the loud periodograms without a
    # re-sum would leave errors of ~K * eps * 1e8 ~ 1e-6 relative in the quiet estimate.
    config = WelchConfig.matlab(FS_HZ, n_segments=10)
    rng = np.random.default_rng(11)
    x = rng.standard_normal(30_000)
    x[: 10_000] *= 1e4
    rw = RollingWelch(config)
    for start in range(0, x.size, config.hop):
        rw.push(x[start : start + config.hop])
        spec = rw.spectrum
        if spec is None:
            continue
        first = (rw.total_segments - spec.n_segments) * config.hop
        span = x[first : first + config.nperseg + (spec.n_segments - 1) * config.hop]
        _, p_ref = signal.welch(span, **config.scipy_welch_kwargs())
        assert_allclose(spec.psd, p_ref, rtol=RTOL, atol=_atol(p_ref))


def test_one_push_of_many_segments_equals_many_small_pushes() -> None:
    config = WelchConfig.matlab(FS_HZ, n_segments=30)
    x = np.random.default_rng(5).standard_normal(100_250)
    big = RollingWelch(config)
    assert big.push(x) == (x.size - config.nperseg) // config.hop + 1
    small = RollingWelch(config)
    for start in range(0, x.size, 333):
        small.push(x[start : start + 333])
    assert big.spectrum is not None and small.spectrum is not None
    assert big.total_segments == small.total_segments
    assert_allclose(big.spectrum.psd, small.spectrum.psd, rtol=RTOL, atol=_atol(big.spectrum.psd))


def test_matlab_preset_is_pwelch_1000_500_default_nfft() -> None:
    config = WelchConfig.matlab(FS_HZ)
    n = np.arange(1000)
    # MATLAB hamming(N) documentation: w(n) = 0.54 - 0.46 cos(2 pi n / (N - 1)), symmetric.
    assert_allclose(config.window_array, 0.54 - 0.46 * np.cos(2 * np.pi * n / 999), rtol=0, atol=1e-15)
    assert_allclose(config.window_array, config.window_array[::-1], rtol=0, atol=1e-15)
    assert (config.nperseg, config.noverlap, config.nfft, config.detrend) == (1000, 500, 1024, "none")
    # nfft = max(256, 2^nextpow2(nperseg)) (pwelch documentation).
    assert WelchConfig.matlab(FS_HZ, nperseg=100).nfft == 256
    assert WelchConfig.matlab(FS_HZ, nperseg=1024).nfft == 1024
    assert WelchConfig.matlab(FS_HZ, nperseg=1025).nfft == 2048


def test_matlab_preset_white_noise_integrates_to_its_variance() -> None:
    config = WelchConfig.matlab(FS_HZ)
    sigma = 0.7
    x = sigma * np.random.default_rng(1234).standard_normal(200_000)
    spec = welch(x, config, units="(m/s^2)^2/Hz")
    power = spec.band_power()

    # Parseval, exactly: the integral is sum_n c_n x_n^2 with c_n the normalised window
    # energy that the segments covering sample n give it.
    w2 = config.window_array**2
    c = np.zeros(x.size)
    for m in range(spec.n_segments):
        c[m * config.hop : m * config.hop + config.nperseg] += w2
    c /= spec.n_segments * w2.sum()
    assert_allclose(power, float(np.dot(c, x * x)), rtol=1e-12)

    # Statistically: for i.i.d. Gaussian samples Var(sum c_n x_n^2) = 2 sigma^4 sum c_n^2, so the
    # estimate lies within 5 standard errors of sigma^2 (false-failure odds ~6e-7; seeded anyway).
    standard_error = sigma**2 * math.sqrt(2.0 * float(np.sum(c * c)))
    assert abs(power - sigma**2) < 5.0 * standard_error
    assert standard_error < 0.01 * sigma**2  # the check is meaningful: 5 SE is under 5 %


def test_sine_gives_its_peak_and_integrated_power_a2_over_2() -> None:
    config = WelchConfig.matlab(FS_HZ)
    amplitude = 0.8
    t = np.arange(60_000) / FS_HZ
    for f0 in (9 * config.df_hz, 9.0, 4.11):
        x = amplitude * np.sin(2 * np.pi * f0 * t + 0.3)
        rw = RollingWelch(config)
        rw.push(x)
        spec = rw.spectrum
        assert spec is not None
        assert abs(spec.peak_hz() - f0) <= config.df_hz / 2
        # The whole-spectrum integral is the window-weighted mean square (Parseval):
        # A^2/2 * (1 - Re(e^{2i phi} sum w^2 e^{2i w n}) / sum w^2) for each segment, so it is
        # off A^2/2 by at most the window-energy spectrum at 2 f0, relative.
        w2 = config.window_array**2
        n = np.arange(config.nperseg)
        leakage = abs(np.sum(w2 * np.exp(2j * np.pi * 2 * f0 * n / FS_HZ))) / w2.sum()
        assert abs(spec.band_power() - amplitude**2 / 2) <= amplitude**2 / 2 * leakage + 1e-12


def test_scipy_preset_equals_scipy_welch_defaults() -> None:
    x = np.random.default_rng(99).standard_normal(5000) + 2.0  # an offset the detrend removes
    f_ref, p_ref = signal.welch(x, FS_HZ)
    config = WelchConfig.scipy(FS_HZ, n_segments=1000)
    spec = welch(x, config)
    assert_allclose(spec.freq_hz, f_ref, rtol=1e-15)
    assert_allclose(spec.psd, p_ref, rtol=RTOL, atol=_atol(p_ref))
    rw = RollingWelch(config)
    rw.push(x)
    assert rw.spectrum is not None
    assert_allclose(rw.spectrum.psd, p_ref, rtol=RTOL, atol=_atol(p_ref))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"fs_hz": 0.0},
        {"fs_hz": -1.0},
        {"fs_hz": float("nan")},
        {"fs_hz": float("inf")},
        {"nperseg": 0},
        {"nperseg": 100.0},
        {"noverlap": -1},
        {"noverlap": 1000},
        {"nfft": 999},
        {"n_segments": 0},
        {"detrend": "quadratic"},
        {"window": "no-such-window"},
        {"symmetric_window": 1},
    ],
)
def test_invalid_config_raises_parameter_error(kwargs: dict[str, object]) -> None:
    base: dict[str, object] = {"fs_hz": FS_HZ}
    base.update(kwargs)
    with pytest.raises(ParameterError):
        WelchConfig(**base)  # type: ignore[arg-type]


def test_stream_lifecycle_and_bad_input() -> None:
    config = WelchConfig.matlab(FS_HZ, n_segments=3)
    rw = RollingWelch(config)
    assert rw.spectrum is None
    assert rw.push(np.zeros(999)) == 0 and rw.spectrum is None
    assert rw.push(np.zeros(1)) == 1
    spec = rw.spectrum
    assert spec is not None and spec.n_segments == 1 and np.all(spec.psd == 0.0)
    with pytest.raises(ParameterError):
        rw.push(np.array([0.0, np.nan]))
    with pytest.raises(ParameterError):
        rw.push(np.zeros((2, 2)))
    assert rw.total_segments == 1  # a rejected push changes nothing
    rw.reset()
    assert rw.spectrum is None and rw.total_segments == 0
    with pytest.raises(ParameterError):
        welch(np.zeros(999), config)


def test_spectrum_peak_band_and_validation() -> None:
    f = np.linspace(0.0, 10.0, 11)
    psd = np.where(f == 0.0, 100.0, np.where(f == 4.0, 3.0, 1.0))
    spec = Spectrum(f, psd, "(m/s^2)^2/Hz", 1, 20.0)
    assert spec.peak_hz() == 4.0  # DC excluded by the 0.5 Hz default
    assert spec.peak_hz(fmin_hz=0.0) == 0.0
    assert spec.band_power(3.5, 4.5) == 3.0
    assert not spec.psd.flags.writeable
    with pytest.raises(ParameterError):
        spec.peak_hz(fmin_hz=20.0)
    with pytest.raises(ParameterError):
        Spectrum(f, psd[:-1], "", 1, 20.0)


def test_memory_stays_constant_while_streaming() -> None:
    # Hours of data must not grow the estimator: one float kept per sample would be 8 B x
    # 600 000 = 4.8 MB here; 64 kB is what the interpreter's own bookkeeping can wander.
    config = WelchConfig.matlab(FS_HZ)
    rw = RollingWelch(config)
    chunk = np.random.default_rng(0).standard_normal(500)
    tracemalloc.start()
    try:
        # Warm up under tracing, so lazily built caches count before the baseline.
        for _ in range(100):
            rw.push(chunk)
            _ = rw.spectrum
        gc.collect()  # count live memory only, not garbage awaiting the cycle collector
        before, _ = tracemalloc.get_traced_memory()
        for _ in range(1200):
            rw.push(chunk)
            _ = rw.spectrum
        gc.collect()
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert after - before < 64_000


# --- segments that fit the record (adapt_welch) ---------------------------------------------------


def test_the_preset_is_kept_while_the_record_gives_eight_segments() -> None:
    preset = WelchConfig.matlab(1000.0)
    # (4500 - 1000) // 500 + 1 = 8 segments.
    choice = adapt_welch(preset, 4500)
    assert choice.config is preset and choice.rule == "configured" and choice.n_segments_record == 8
    assert segments_in(4500, preset) == 8 and segments_in(999, preset) == 0


def test_a_6_s_record_at_50_hz_gets_eight_64_point_segments() -> None:
    # 300 samples: 512 and 256 points give 0 and 1 segments, 128 gives (300-128)//64+1 = 3, 64 gives
    # (300-64)//32+1 = 8 at 50/64 = 0.78 Hz <= 1 Hz; MATLAB pads to max(256, 64).
    choice = adapt_welch(WelchConfig.matlab(50.0), 300)
    c = choice.config
    assert (c.nperseg, c.noverlap, c.nfft, c.window, c.symmetric_window, c.detrend) == (64, 32, 256, "hamming", True, "none")
    assert choice.rule == "shortened" and choice.n_segments_record == 8
    spec = welch(np.random.default_rng(6).standard_normal(300), c)
    assert spec.freq_hz[-1] == 25.0 and spec.n_segments == 8


def test_resolution_wins_over_the_segment_count_and_a_tiny_record_is_coarse() -> None:
    # 3000 samples at 1 kHz: the preset gives 5 segments; 512 points would give 10 but at 1.95 Hz.
    choice = adapt_welch(WelchConfig.matlab(1000.0), 3000)
    assert choice.rule == "fewer segments" and choice.config.nperseg == 1000 and choice.n_segments_record == 5
    # 30 samples at 20 Hz: 1 Hz needs 20-point segments, and 32 do not fit; 16 points (1.25 Hz) fit twice.
    choice = adapt_welch(WelchConfig.matlab(20.0), 30)
    assert choice.rule == "coarse" and choice.config.nperseg == 16 and choice.n_segments_record == 2
    with pytest.raises(ParameterError, match="too short"):
        adapt_welch(WelchConfig.matlab(20.0), 15)
    with pytest.raises(ParameterError):
        adapt_welch(WelchConfig.matlab(20.0), -1)


def test_a_template_without_padding_keeps_none_and_its_overlap_fraction() -> None:
    template = WelchConfig(50.0, nperseg=400, noverlap=100, nfft=400, window="hann", symmetric_window=False,
                           detrend="constant")
    choice = adapt_welch(template, 600)
    # 400 gives 1 segment; 256 (hop 192): 2; 128 (hop 96): 5; 64 (hop 48): (600-64)//48+1 = 12.
    c = choice.config
    assert (c.nperseg, c.noverlap, c.nfft, c.window, c.detrend) == (64, 16, 64, "hann", "constant")
    assert choice.as_dict()["resolution_hz"] == 50.0 / 64
