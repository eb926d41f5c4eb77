"""Streaming Welch auto- and cross-spectra of an input and an output, and the H1 transfer function.

A :class:`CrossSpectra` accumulator is fed input and output samples in pieces (the same length
each time) and keeps, per segment, the one-sided densities

    G_xx = w |X|^2,   G_yy = w |Y|^2,   G_xy = w conj(X) Y

with ``X``, ``Y`` the windowed FFTs of one segment of x and y, and ``w`` the density scale and
one-sided doubling of :class:`~npts_roll.analysis.spectra.WelchConfig` (the very kernel the PSDs
use: same segments, window, 50 % overlap, detrending). Averaged over segments (Bendat and Piersol,
"Random Data", 4th ed., Wiley 2010: Sec. 11.5, segment-averaged spectral estimates; Ch. 6, the
single-input/single-output relations), they give

    H1(f) = G_xy(f) / G_xx(f)                       (the least-squares H with noise on the output)
    gamma^2(f) = |G_xy(f)|^2 / (G_xx(f) G_yy(f))     (the ordinary coherence, 0..1)

Two averages, one class:

* ``window_segments=None`` (the offline replay): the mean over every segment of the record, which
  equals ``scipy.signal.csd`` and ``scipy.signal.welch`` of the whole record with
  :meth:`~npts_roll.analysis.spectra.WelchConfig.scipy_welch_kwargs`;
* ``window_segments=K`` (the node): the mean over the last K segments, i.e. over the last
  ``nperseg + (K - 1) hop`` samples; the K rows are kept and summed when an estimate is asked
  for, so no rounding accumulates over hours of streaming.

:meth:`CrossSpectra.restart` drops the samples waiting for the next segment (a gap, a model
restart), so that no segment spans a discontinuity; the averages carry on.

Why H1: the floor (input) IMU's noise is small against the floor's vibration, while the output
carries everything the floor does not explain (sensor noise, patient movement, the other axes'
coupling). Noise on the output leaves H1 unbiased and shows only as a lower coherence; the H2
estimator ``G_yy / G_yx`` would be biased high by it, and H1 is biased low only by noise on the
input, by ``1 / (1 + G_nn / G_uu)`` (Bendat and Piersol, Ch. 6 and 9). ``docs/transmission.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.errors import ParameterError
from .segments import Segmenter
from .spectra import WelchConfig, _Periodogram, as_finite_samples

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]

#: A bin whose input power is below this fraction of the input's largest bin has no H1 (NaN).
NO_POWER_FRACTION = 1e-30


@dataclass(frozen=True, eq=False)
class TransferEstimate:
    """H1 estimate: frequency [Hz], complex H1 (output units per input unit), coherence (0..1).

    ``gxx``, ``gyy`` [(unit)^2/Hz] and ``gxy`` are the averaged densities behind them. Bins where
    the input (or, for the coherence, either signal) has no power are NaN: nothing can be said there.
    """

    freq_hz: FloatArray
    h1: ComplexArray
    coherence: FloatArray
    n_segments: int
    gxx: FloatArray | None = None
    gyy: FloatArray | None = None
    gxy: ComplexArray | None = None

    @property
    def gain(self) -> FloatArray:
        """|H1| (output units per input unit)."""
        return np.abs(self.h1)

    @property
    def phase_deg(self) -> FloatArray:
        """Phase of H1, output relative to input [deg] (positive: output leads)."""
        return np.degrees(np.angle(self.h1))

    def at(self, f_hz: float) -> tuple[complex, float]:
        """H1 and coherence at the bin nearest ``f_hz``."""
        i = int(np.argmin(np.abs(self.freq_hz - f_hz)))
        return complex(self.h1[i]), float(self.coherence[i])

    @classmethod
    def from_spectra(cls, freq_hz: FloatArray, gxx: FloatArray, gyy: FloatArray, gxy: ComplexArray,
                     n_segments: int) -> TransferEstimate:
        """H1 and the coherence of averaged densities (the module docstring's formulas)."""
        ok = gxx > NO_POWER_FRACTION * max(float(np.max(gxx)), 1e-300)
        h1 = np.full(gxy.shape, complex(math.nan, math.nan), dtype=np.complex128)
        h1[ok] = gxy[ok] / gxx[ok]
        both = ok & (gyy > NO_POWER_FRACTION * max(float(np.max(gyy)), 1e-300))
        coh = np.full(gxx.shape, math.nan)
        coh[both] = np.abs(gxy[both]) ** 2 / (gxx[both] * gyy[both])
        # |G_xy|^2 <= G_xx G_yy (Schwarz) holds for the averages; rounding can pass 1 by ~1e-16.
        return cls(freq_hz, h1, np.clip(coh, 0.0, 1.0), n_segments, gxx, gyy, gxy)


class CrossSpectra:
    """Welch G_xx, G_yy, G_xy of an input x and an output y pushed in pieces (module docstring).

    ``window_segments``: None for the mean over every segment (whole record), or K >= 1 for the
    mean over the last K segments (rolling). Memory: one segment of samples and, rolling, K rows.
    """

    def __init__(self, config: WelchConfig, *, window_segments: int | None = None) -> None:
        if window_segments is not None and (isinstance(window_segments, bool) or not isinstance(window_segments, int)
                                            or window_segments < 1):
            raise ParameterError(f"CrossSpectra.window_segments must be None or an integer >= 1, got {window_segments!r}")
        self._config = config
        self._kernel = _Periodogram(config)
        self._segmenter = Segmenter(config.nperseg, config.hop)
        self._k = window_segments
        n = config.n_freq
        self._freq_hz = config.freq_hz()
        self._freq_hz.setflags(write=False)
        if window_segments is None:
            self._sum = np.zeros((3, n), dtype=np.complex128)  # rows: Gxx, Gyy, Gxy
        else:
            self._ring = np.zeros((window_segments, 3, n), dtype=np.complex128)
            self._head = 0
        self._count = 0
        self._total = 0

    @property
    def config(self) -> WelchConfig:
        return self._config

    @property
    def window_segments(self) -> int | None:
        return self._k

    @property
    def total_segments(self) -> int:
        """Segments completed since construction or :meth:`reset`."""
        return self._total

    @property
    def n_averaged(self) -> int:
        """Segments in the current estimate."""
        return self._count

    def reset(self) -> None:
        """Forget every sample and segment."""
        self._segmenter.restart()
        if self._k is None:
            self._sum[:] = 0.0
        else:
            self._ring[:] = 0.0
            self._head = 0
        self._count = 0
        self._total = 0

    def restart(self) -> None:
        """Drop the samples waiting for the next segment (a gap): no segment spans it; averages kept."""
        self._segmenter.restart()

    def push(self, x_in: ArrayLike, y_out: ArrayLike) -> int:
        """Append input and output samples (same length, same instants); return the segments completed.

        ParameterError for a non-finite sample or unequal lengths (the accumulator is left unchanged).
        """
        x = as_finite_samples(x_in, "CrossSpectra.push input", consequence="they would poison every later spectrum")
        y = as_finite_samples(y_out, "CrossSpectra.push output", consequence="they would poison every later spectrum")
        if x.size != y.size:
            raise ParameterError(f"CrossSpectra.push: input and output lengths differ ({x.size} and {y.size}); "
                                 "push the samples of the same instants")
        w = self._kernel.weights
        n_new = 0
        for block in self._segmenter.push(np.stack((x, y))):
            spec = self._kernel.fft(block)  # (2, m, n_freq)
            fx, fy = spec[0], spec[1]
            rows = np.empty((fx.shape[0], 3, fx.shape[1]), dtype=np.complex128)
            rows[:, 0] = (np.square(fx.real) + np.square(fx.imag)) * w
            rows[:, 1] = (np.square(fy.real) + np.square(fy.imag)) * w
            rows[:, 2] = np.conj(fx) * fy * w
            self._add(rows)
            n_new += int(rows.shape[0])
        self._total += n_new
        return n_new

    def _add(self, rows: NDArray[np.complex128]) -> None:
        if self._k is None:
            self._sum += rows.sum(axis=0)
            self._count += int(rows.shape[0])
            return
        k = self._k
        for row in rows[-k:]:
            self._ring[self._head] = row
            self._head = (self._head + 1) % k
            self._count = min(self._count + 1, k)

    def estimate(self) -> TransferEstimate | None:
        """H1, coherence and the averaged densities; None before the first complete segment."""
        if self._count == 0:
            return None
        total = self._sum if self._k is None else self._ring[: self._count].sum(axis=0)
        mean = total / self._count
        return TransferEstimate.from_spectra(self._freq_hz, mean[0].real.copy(), mean[1].real.copy(), mean[2].copy(),
                                             self._count)


def push_runs(acc: CrossSpectra, x: np.ndarray, y: np.ndarray, valid: np.ndarray, restart: np.ndarray) -> None:
    """Push the runs of valid samples of ``x`` and ``y``; an invalid sample or a restart (a model
    restart, a gap) starts the segments afresh, so no segment spans it."""
    lo = 0
    for b in [*np.flatnonzero(~valid | restart).tolist(), x.size]:
        if b > lo:
            acc.push(x[lo:b], y[lo:b])
        if b < x.size:
            acc.restart()
            lo = b + 1 if not valid[b] else b  # a restart sample itself is valid: it opens the next run
