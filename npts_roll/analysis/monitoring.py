"""Rolling spectra and ISO 2631-1 exposure on top of the pipeline's predictions.

The node's :class:`Monitor` (published from a timer) and the offline replay compute the ISO 2631-1
exposure through one :class:`Exposure` (the meters of :data:`EXPOSURES`, fed the predictions),
so both report the same numbers: the Monitor feeds it chunk by chunk, the replay the whole
record at once. The spectra differ on purpose: the Monitor keeps rolling ones over a sliding
window, the replay takes whole-record Welch PSDs (:func:`prediction_spectra`). Spectra use the paper's Welch settings by default
(``WelchConfig.matlab``: 1000-point symmetric Hamming segments, 50 % overlap, nfft 1024), over a
sliding window of ``n_segments`` segments, shortened by the same rule as offline
(:func:`~npts_roll.analysis.spectra.adapt_welch`) for a record of :data:`LIVE_RECORD_S` seconds: at 30 Hz
a 1000-point segment would take 33 s to fill; 256 points give a first spectrum after 8.5 s.
The rate, when not given, is estimated from the first :data:`RATE_ESTIMATE_SAMPLES` stamps by
:func:`~npts_roll.core.rate.estimate_rate_hz`; the exposure meters' band limit
(:attr:`Monitor.band_limit_hz`) says how much of 0.5-80 Hz the metrics cover. Exposure follows ISO 2631-1: patient vertical with
Wk, patient lateral with Wd, k = 1 for both (``docs/iso2631.md``: indicators for a recumbent
neonate, not a verdict).

The spectra assume the predictions are uniformly sampled at ``fs_hz``; a model restart (sensor
gap, looped bag) restarts the spectral windows, because a PSD across a discontinuity would be
meaningless. The exposure accumulates across restarts: it is the patient's dose.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterable, Mapping

import numpy as np

from ..core.conditioning import ACCEPTED
from ..core.errors import ParameterError
from ..core.pipeline import Predictions
from ..core.rate import RateEstimate
from .iso2631 import ExposureMeter, ExposureMetrics
from .rate_gate import RATE_ESTIMATE_SAMPLES as RATE_ESTIMATE_SAMPLES
from .rate_gate import RateGate
from .spectra import RollingWelch, Spectrum, WelchChoice, WelchConfig, adapt_welch, welch

#: Spectrum name -> (Predictions attribute, units).
SPECTRA: dict[str, tuple[str, str]] = {
    "npts_vertical": ("npts_vertical_m_s2", "(m/s^2)^2/Hz"),
    "npts_roll": ("npts_roll_acc_rad_s2", "(rad/s^2)^2/Hz"),
    "patient_vertical": ("patient_vertical_m_s2", "(m/s^2)^2/Hz"),
    "floor_vertical": ("floor_vertical_m_s2", "(m/s^2)^2/Hz"),
}
def prediction_spectra(
    pred: Predictions, config: WelchConfig, keys: Iterable[str] = tuple(SPECTRA), *, label_suffix: str = ""
) -> dict[str, Spectrum]:
    """Whole-record Welch PSDs of the predicted series ``keys`` (of :data:`SPECTRA`), mean removed."""
    out = {}
    for key in keys:
        attr, units = SPECTRA[key]
        x = getattr(pred, attr)
        out[key] = welch(x - x.mean(), config, units=units, label=key + label_suffix)
    return out


#: Exposure name -> (Predictions attribute, ISO 2631-1 weighting).
EXPOSURES: dict[str, tuple[str, str]] = {
    "patient_vertical": ("patient_vertical_m_s2", "Wk"),
    "patient_lateral": ("patient_lateral_m_s2", "Wd"),
}
#: The record the live Welch settings are chosen for [s]: a minute, so that the rolling spectra
#: settle within about a minute at any rate from 20 Hz up (docs/iso2631.md, "Spectra").
LIVE_RECORD_S = 60.0


class Exposure:
    """ISO 2631-1 exposure of the axes of :data:`EXPOSURES` at ``fs_hz``, fed predictions in order.

    Below the ISO 2631-1 minimum rate there are no meters: :attr:`note` says why, :meth:`metrics`
    gives None per axis and :attr:`band_limit_hz` None. The exposure accumulates across model
    restarts: it is the patient's dose.
    """

    def __init__(self, fs_hz: float, *, exposure_duration_s: float | None = None) -> None:
        #: Why there are no meters (a rate below the ISO 2631-1 minimum), else "".
        self.note = ""
        self._meters: dict[str, ExposureMeter] = {}
        try:
            self._meters = {
                name: ExposureMeter(fs_hz, weighting, exposure_duration_s=exposure_duration_s)
                for name, (_, weighting) in EXPOSURES.items()
            }
        except ParameterError as exc:  # below 20 Hz: spectra yes, ISO 2631-1 metrics no
            self.note = str(exc)

    @property
    def band_limit_hz(self) -> float | None:
        """Top of the band the weighted exposure covers [Hz] (80 from 200 Hz up); None without meters."""
        return min((m.band_limit_hz for m in self._meters.values()), default=None)

    def push(self, pred: Predictions) -> None:
        for name, meter in self._meters.items():
            meter.push(getattr(pred, EXPOSURES[name][0]))

    def push_series(self, series: Mapping[str, np.ndarray]) -> None:
        """As :meth:`push`, from the series by their Predictions names (a record read back in pieces)."""
        for name, meter in self._meters.items():
            meter.push(series[EXPOSURES[name][0]])

    def reset(self) -> None:
        for meter in self._meters.values():
            meter.reset()

    def metrics(self) -> dict[str, ExposureMetrics | None]:
        """Metrics per axis; None before the first sample, or when the rate is too low to weight."""
        return {name: (self._meters[name].metrics if name in self._meters else None) for name in EXPOSURES}


class Monitor:
    """Feed it answered predictions in order; read spectra and exposure metrics at any time."""

    def __init__(
        self,
        *,
        fs_hz: float | None = None,
        welch: WelchConfig | None = None,
        n_segments: int = 30,
        exposure_duration_s: float | None = None,
    ) -> None:
        if fs_hz is not None and not (np.isfinite(fs_hz) and fs_hz > 0):
            raise ParameterError(f"fs_hz must be > 0 or None (estimate), got {fs_hz!r}")
        self._welch_template = welch
        self._n_segments = n_segments
        self._exposure_duration_s = exposure_duration_s
        self._gate: RateGate[Predictions] = RateGate(lambda p: p.stamp_ns, feed=self._feed, on_rate=self._rate_found,
                                                     rate_known=fs_hz is not None)
        self._fs_hz: float | None = None
        self._rate: RateEstimate | None = None
        self._choice: WelchChoice | None = None
        self._rolling: dict[str, RollingWelch] = {}
        self._exposure: Exposure | None = None
        if fs_hz is not None:
            self._configure(float(fs_hz))

    @property
    def fs_hz(self) -> float | None:
        """The sample rate in use (None while still estimating it)."""
        return self._fs_hz

    @property
    def welch(self) -> WelchConfig | None:
        return next(iter(self._rolling.values())).config if self._rolling else None

    @property
    def welch_choice(self) -> WelchChoice | None:
        """The Welch settings in use and why they were chosen (None while estimating the rate)."""
        return self._choice

    @property
    def rate(self) -> RateEstimate | None:
        """The rate estimate, when the rate was estimated from the stamps."""
        return self._rate

    @property
    def band_limit_hz(self) -> float | None:
        """Top of the band the weighted exposure covers [Hz] (80 from 200 Hz up); None before the rate."""
        return self._exposure.band_limit_hz if self._exposure is not None else None

    @property
    def exposure_note(self) -> str:
        """Why there are no exposure metrics (a rate below the ISO 2631-1 minimum), else ""."""
        return self._exposure.note if self._exposure is not None else ""

    def _configure(self, fs_hz: float) -> None:
        if self._welch_template is not None:
            template = dataclasses.replace(self._welch_template, fs_hz=fs_hz)
        else:
            template = WelchConfig.matlab(fs_hz, n_segments=self._n_segments)
        self._choice = adapt_welch(template, round(LIVE_RECORD_S * fs_hz))
        config = self._choice.config
        self._fs_hz = fs_hz
        self._rolling = {name: RollingWelch(config, units=units, label=name) for name, (_, units) in SPECTRA.items()}
        self._exposure = Exposure(fs_hz, exposure_duration_s=self._exposure_duration_s)

    def reset(self) -> None:
        """Forget spectra and exposure (a new recording)."""
        for rolling in self._rolling.values():
            rolling.reset()
        if self._exposure is not None:
            self._exposure.reset()

    def _rate_found(self, rate: RateEstimate) -> None:
        self._rate = rate
        self._configure(rate.rate_hz)

    def push(self, pred: Predictions) -> None:
        if len(pred) == 0:
            return
        self._gate.push(pred)

    def _feed(self, pred: Predictions) -> None:
        # Restart the spectral windows at every model restart within this chunk.
        restarts = np.flatnonzero(pred.status != ACCEPTED)
        bounds = [0, *restarts.tolist(), len(pred)]
        for lo, hi in itertools.pairwise(bounds):
            if hi <= lo:
                continue
            if lo in restarts:
                for rolling in self._rolling.values():
                    rolling.reset()
            for name, (attr, _) in SPECTRA.items():
                self._rolling[name].push(getattr(pred, attr)[lo:hi])
        if self._exposure is not None:
            self._exposure.push(pred)

    def spectra(self) -> dict[str, Spectrum | None]:
        if not self._rolling:
            return dict.fromkeys(SPECTRA)
        return {name: rolling.spectrum for name, rolling in self._rolling.items()}

    def exposure(self) -> dict[str, ExposureMetrics | None]:
        """Metrics per axis; None before the first sample, or when the rate is too low to weight."""
        return self._exposure.metrics() if self._exposure is not None else dict.fromkeys(EXPOSURES)
