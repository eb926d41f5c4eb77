"""Vibration transmission from the incubator base to the patient: r.m.s. ratio and H1 estimate.

* **r.m.s. ratio** ``T = a_out / a_in`` of two records of the same length (the measure of
  Gajendragadkar et al. 2000, "Mechanical vibration in neonatal transport: a randomized study of
  different mattresses", J. Perinatol. 20(5): 307-310: vertical r.m.s. at a mannequin's forehead over that
  at the transport incubator's base). Weighted or
  not as its inputs are; 1 means nothing is gained or lost between the two points.
* **H1 transfer function** from the cross-spectra (Bendat and Piersol, "Random Data", 4th ed.,
  Sec. 9.2.2, Eq. 9.51): ``H1(f) = G_xy(f) / G_xx(f)``, with ``G_xy`` the one-sided
  cross-spectral density of input x and output y and ``G_xx`` the input's PSD, and the ordinary
  coherence ``gamma^2(f) = |G_xy|^2 / (G_xx G_yy)`` (Eq. 9.54) saying where H1 can be trusted
  (noise on the output lowers it, never biases H1; noise on the input biases H1 low). The
  segments, window and overlap are those of a :class:`~npts_roll.analysis.spectra.WelchConfig`,
  accumulated by :class:`~npts_roll.analysis.cross_spectra.CrossSpectra` (equal to
  ``scipy.signal.csd`` and ``scipy.signal.welch``), so H1 uses the same averaging as the node's
  PSDs, whole-record offline and over the last K segments live.

Use it where a second IMU is recorded on the NPTS or the patient: x is the measured base (or the
floor), y the measured output. Without one, the project's prediction gives the ratio of its own
predicted series, which is a property of the model, not a measurement (say which it is).
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
from numpy.typing import ArrayLike

from ..core.errors import ParameterError
from .cross_spectra import CrossSpectra, TransferEstimate
from .spectra import WelchConfig, as_finite_samples

__all__ = ["TransferEstimate", "h1_transfer", "rms_ratio", "rms_ratio_from_energy"]


#: Body samples farther apart than this many sample periods are a gap (one missing sample is one):
#: the floor stamps between them have no body value. 1.5 allows a jitter of half a period.
MAX_GAP_PERIODS: Final = 1.5
#: A floor stamp within this fraction of a body period of a body stamp is on it (stamp rounding).
ON_STAMP_FRACTION: Final = 1e-3

#: The measured transmission's pairs, input -> output (offline ``npts_roll.jobs.transmission``, live
#: :mod:`npts_roll.analysis.live_transmission`).
PAIRS: dict[str, tuple[str, str]] = {
    "floor_to_npts_vertical": ("floor", "npts"),
    "floor_to_patient_vertical": ("floor", "patient"),
    "npts_to_patient_vertical": ("npts", "patient"),
}


def rms_ratio(x_in: ArrayLike, y_out: ArrayLike) -> float:
    """``rms(y) / rms(x)`` of two records of the same length (mean kept: pass zero-mean records)."""
    x = as_finite_samples(x_in, "rms_ratio input", consequence="the ratio would be NaN")
    y = as_finite_samples(y_out, "rms_ratio output", consequence="the ratio would be NaN")
    if x.size != y.size or x.size == 0:
        raise ParameterError(f"rms_ratio: input and output must have the same non-zero length, got {x.size} and {y.size}")
    rx = math.sqrt(float(np.mean(x * x)))
    if rx == 0.0:
        raise ParameterError("rms_ratio: the input is all zeros; a transmission needs an input")
    return math.sqrt(float(np.mean(y * y))) / rx


def rms_ratio_from_energy(energy_in: float, energy_out: float) -> float:
    """The same ratio from two accumulated energies over the same measured time (NaN without input)."""
    return math.sqrt(energy_out / energy_in) if energy_in > 0.0 else math.nan


def h1_transfer(x_in: ArrayLike, y_out: ArrayLike, config: WelchConfig) -> TransferEstimate:
    """H1 = G_xy / G_xx and the coherence of input ``x_in`` and output ``y_out`` (module doc).

    Both records at ``config.fs_hz``, same length, at least one segment: the whole-record
    :class:`~npts_roll.analysis.cross_spectra.CrossSpectra` fed at once. Bins where the input has
    no power give NaN (nothing can be said there), never a division warning.
    """
    x = as_finite_samples(x_in, "h1_transfer input", consequence="the spectra would be NaN")
    y = as_finite_samples(y_out, "h1_transfer output", consequence="the spectra would be NaN")
    if x.size != y.size:
        raise ParameterError(f"h1_transfer: input and output lengths differ ({x.size} and {y.size})")
    if x.size < config.nperseg:
        raise ParameterError(f"h1_transfer: {x.size} samples are fewer than one segment of {config.nperseg}")
    acc = CrossSpectra(config)
    acc.push(x, y)
    est = acc.estimate()
    assert est is not None  # at least one segment, checked above
    return est
