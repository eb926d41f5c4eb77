"""The NPTS's own motion over a record: how far it and the mattress travel, the cost of a design.

A softer mattress or suspension lowers the patient's exposure and spends travel: the NPTS's
deflection from the floor pivot ``s = q1 - z`` (the suspension's working space) and the patient's
displacement on the mattress ``q3`` (the mattress's). For each, over the answered predictions:
the r.m.s. about the mean (the static deflection under gravity is no motion) and the range,
max - min, the *rattle space* a design needs so that nothing bottoms out. The roll angle ``q2``
likewise, in radians. Streamed piece by piece with sums shifted by the first value, so a long
record in pieces gives the whole record's numbers to rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: Channel -> (column of the relative-form state, :data:`~npts_roll.core.model.RELATIVE_STATE_NAMES`, unit suffix).
CHANNELS = {"npts_deflection": (0, "m"), "mattress_deflection": (2, "m"), "npts_roll": (1, "rad")}


@dataclass
class _Running:
    n: int = 0
    ref: float = 0.0
    s1: float = 0.0
    s2: float = 0.0
    lo: float = math.inf
    hi: float = -math.inf

    def push(self, x: np.ndarray) -> None:
        x = x[np.isfinite(x)]
        if x.size == 0:
            return
        if self.n == 0:
            self.ref = float(x[0])
        d = x - self.ref
        self.n += int(x.size)
        self.s1 += float(np.sum(d))
        # np.sum, not np.dot: BLAS's dot splits its sum by thread count, and a Dask worker runs
        # BLAS on one thread, so a campaign's row would differ from the single replay in the last bit.
        self.s2 += float(np.sum(d * d))
        self.lo = min(self.lo, float(np.min(x)))
        self.hi = max(self.hi, float(np.max(x)))

    def rms(self) -> float | None:
        if self.n == 0:
            return None
        mean = self.s1 / self.n
        return math.sqrt(max(self.s2 / self.n - mean * mean, 0.0))


@dataclass
class MotionMeter:
    """Push each piece's relative-form state rows (``Predictions.state``); :meth:`summary` at the end."""

    _runs: dict[str, _Running] = field(default_factory=lambda: {k: _Running() for k in CHANNELS})

    def push(self, state: np.ndarray) -> None:
        """``state``: (n, 6) relative-form state [s, q2, q3, sd, q2d, q3d] in SI units."""
        if state.shape[0] == 0:
            return
        for key, (col, _) in CHANNELS.items():
            self._runs[key].push(np.asarray(state[:, col], dtype=float))

    def summary(self) -> dict[str, float | None]:
        """``<channel>_rms_<unit>`` and ``<channel>_range_<unit>`` (max - min), None without samples."""
        out: dict[str, float | None] = {}
        for key, (_, unit) in CHANNELS.items():
            run = self._runs[key]
            out[f"{key}_rms_{unit}"] = run.rms()
            out[f"{key}_range_{unit}"] = (run.hi - run.lo) if run.n else None
        return out
