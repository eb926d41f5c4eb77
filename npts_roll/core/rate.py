"""Sample rate of a stream of time stamps, robust to jitter, duplicates, gaps and resets.

Real IMUs do not stamp samples on a perfect grid: a host-stamped 40 Hz VectorNav stream has
intervals anywhere between 22 and 78 ms, a looped or restarted recording jumps back in time,
drivers repeat a stamp, and radios drop a stretch of samples. ``1e9 / median(diff)`` is thrown
by all four in different ways (a skewed jitter distribution moves the median; a reset gives a
negative interval; a duplicate a zero one). :func:`estimate_rate_hz` is the one estimator the
analysis uses, offline (replay) and live (monitor, node):

1. Intervals ``d = diff(stamp_ns)``; ``d == 0`` is a duplicate, ``d < 0`` a reset. Both are
   counted and dropped; a reset also ends a *run* of stamps.
2. A first scale ``p0 = median(d > 0)``; an interval longer than ``GAP_PERIODS * p0`` is a gap:
   counted, dropped, and it ends a run too.
3. The rate is the number of intervals kept divided by their total duration, i.e. samples per
   second of recorded time inside the runs. Jitter cancels over a run (a late stamp makes one
   interval long and the next one short), so unlike the median this is unbiased for any jitter
   distribution; and it is the rate that makes ``samples / rate`` the recorded duration, which
   is what the spectra's frequency axis and the exposure's duration need when the samples are
   treated as uniformly spaced.

The jitter figure is the standard deviation of the kept intervals (duplicates, resets and gaps
already left out, so a few of those cannot inflate it), in seconds and relative to the period.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import ParameterError

#: An interval longer than this many typical periods is a gap, not jitter. The 22-78 ms spread of
#: a jittery 40 Hz stream reaches 3.1 periods, so 4 keeps such jitter inside the runs.
GAP_PERIODS: Final[float] = 4.0


@dataclass(frozen=True)
class RateEstimate:
    """A sample rate estimated from stamps, with what was left out and how regular they were."""

    #: Samples per second inside the runs of regular stamps [Hz].
    rate_hz: float
    #: ``1 / rate_hz`` [s].
    period_s: float
    #: ``1e9 / median`` of the positive intervals [Hz]: the nominal rate, for comparison.
    median_rate_hz: float
    #: Standard deviation of the kept intervals [s].
    jitter_s: float
    #: ``jitter_s / period_s``: 0 for a perfect grid, about 0.3 for the jittery VectorNav case.
    jitter_fraction: float
    #: Intervals that went into the rate.
    n_intervals: int
    #: Repeated stamps (interval 0), backward jumps (interval < 0), gaps (> GAP_PERIODS periods).
    n_duplicates: int
    n_resets: int
    n_gaps: int

    def as_dict(self) -> dict[str, float | int]:
        return {
            "rate_hz": self.rate_hz,
            "median_rate_hz": self.median_rate_hz,
            "jitter_s": self.jitter_s,
            "jitter_fraction": self.jitter_fraction,
            "n_intervals": self.n_intervals,
            "n_duplicates": self.n_duplicates,
            "n_resets": self.n_resets,
            "n_gaps": self.n_gaps,
        }


def estimate_rate_hz(stamp_ns: ArrayLike) -> RateEstimate:
    """Robust sample rate of ``stamp_ns`` (integer nanoseconds, in arrival order); see module doc.

    Raises :class:`ParameterError` when fewer than two distinct increasing stamps are given.
    """
    stamps = np.asarray(stamp_ns)
    if stamps.ndim != 1:
        raise ParameterError(f"estimate_rate_hz: stamps must be 1-D, got shape {stamps.shape}")
    # int64 differences are exact; float stamps (seconds * 1e9 from a CSV) are accepted too.
    d: NDArray[Any] = np.diff(
        stamps.astype(np.int64) if np.issubdtype(stamps.dtype, np.integer) else stamps.astype(np.float64)
    )
    positive = d[d > 0]
    if positive.size == 0:
        raise ParameterError(
            f"estimate_rate_hz: {stamps.size} stamps contain no increasing pair; a sample rate needs at least "
            "two distinct stamps in order"
        )
    p0 = float(np.median(positive))
    kept = positive[positive <= GAP_PERIODS * p0]
    # The median itself is a kept interval, so `kept` is never empty.
    total = float(np.sum(kept, dtype=np.float64))
    rate_hz = kept.size * 1e9 / total
    jitter_s = float(np.std(kept.astype(np.float64))) * 1e-9
    period_s = 1.0 / rate_hz
    return RateEstimate(
        rate_hz=rate_hz,
        period_s=period_s,
        median_rate_hz=1e9 / p0,
        jitter_s=jitter_s,
        jitter_fraction=jitter_s / period_s,
        n_intervals=int(kept.size),
        n_duplicates=int(np.count_nonzero(d == 0)),
        n_resets=int(np.count_nonzero(d < 0)),
        n_gaps=int(positive.size - kept.size),
    )

