"""The measured transmission, live: H1 and coherence of the floor and the body IMUs over the last K segments.

Where the node measures a body IMU (``estimation.measure``), :class:`LiveTransmission` takes the
floor heave of each answered floor row and each body IMU's conditioned vertical, lines the body
samples up on the floor's stamps and feeds rolling cross-spectra (:class:`CrossSpectra` with
``window_segments`` = the rolling PSDs' ``n_segments``) of the pairs of :data:`PAIRS` that are
measured: floor -> NPTS, floor -> patient, NPTS -> patient. It is the offline replay's measured
transmission (``npts_roll.jobs.transmission``) as a running estimate, on the same rules:

* a body value at a floor stamp is the linear interpolation of the two body samples around it,
  the body's own value on its stamp; none where those two are more than :data:`MAX_GAP_PERIODS`
  body periods apart (the period: the median spacing of its first :data:`PERIOD_SAMPLES`
  stamps), where the body's conditioning restarted between them, or before its first sample;
* a floor row without a value of every body of a pair, a restart of the floor's model, or a new
  run of a body (its conditioning restarted) starts that pair's segments afresh: no segment
  spans a gap;
* a floor row waits for the bodies to pass its stamp, at most ``max_delay_ns`` behind the newest
  floor row; then it goes with what it has (counted per body in :attr:`without_body`).

Both verticals are the conditioning's own (the same high-pass, the same horizontal frame and sign),
so H1 is 1 in phase where the body moves with the floor. Memory: a few body samples per site, the
floor rows waiting for them (at most ``max_delay_ns`` of them) and K rows of spectra per pair.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import Final

import numpy as np

from ..core.errors import ParameterError
from .cross_spectra import CrossSpectra, TransferEstimate, push_runs
from .spectra import WelchConfig
from .transmission import MAX_GAP_PERIODS, ON_STAMP_FRACTION, PAIRS

#: Stamps whose median spacing is taken as a body IMU's period.
PERIOD_SAMPLES: Final = 64
#: Floor rows gathered before they are pushed to the spectra (one numpy push per pair, not per row).
PUSH_ROWS: Final = 256


class _Body:
    """One body IMU's recent samples: (stamp, value, run) in stamp order; a run is a stretch of its
    conditioning without a restart (a new run after a gap or a stamp that went back)."""

    def __init__(self) -> None:
        # Bounded: with the floor stopped, the oldest go (8 s of a 1 kHz body IMU).
        self.samples: deque[tuple[int, float, int]] = deque(maxlen=8192)
        self.last_ns = -1
        self.run = 0
        self.restart_next = True
        self.dropped = 0
        self._diffs: list[int] = []
        self.period_ns = math.nan
        #: Largest w (1 - w) of the interpolations made (0: every floor stamp on a body stamp).
        self.q_max = 0.0

    def push(self, t_ns: int, value: float) -> None:
        if self.last_ns >= 0 and t_ns <= self.last_ns:
            self.dropped += 1  # out of order or repeated: dropped, as its conditioning drops it
            return
        if self.last_ns >= 0 and len(self._diffs) < PERIOD_SAMPLES:
            self._diffs.append(t_ns - self.last_ns)
            if len(self._diffs) == PERIOD_SAMPLES:
                self.period_ns = float(np.median(self._diffs))
        if self.restart_next:
            self.run += 1
            self.restart_next = False
        self.samples.append((t_ns, value, self.run))
        self.last_ns = t_ns

    def spacing_ns(self) -> float:
        """The period, and before it is known the median spacing so far (0 before two stamps)."""
        if math.isnan(self.period_ns):
            return float(np.median(self._diffs)) if self._diffs else 0.0
        return self.period_ns

    def at(self, t_ns: int) -> tuple[float, int] | None:
        """The body's value at floor stamp ``t_ns`` and the run it comes from (floor stamps come in
        increasing order); None where it has none."""
        s = self.samples
        while len(s) >= 2 and s[1][0] <= t_ns:
            s.popleft()
        if not s or s[0][0] > t_ns:
            return None
        t0, v0, run = s[0]
        if t0 == t_ns:
            return v0, run
        if len(s) < 2:
            return None
        t1, v1, run1 = s[1]
        spacing = self.spacing_ns()
        if run1 != run or t1 - t0 > MAX_GAP_PERIODS * spacing:
            return None
        w = (t_ns - t0) / (t1 - t0)
        if min(w, 1.0 - w) * (t1 - t0) >= ON_STAMP_FRACTION * spacing:  # not a rounded body stamp
            self.q_max = max(self.q_max, w * (1.0 - w))
        return v0 + w * (v1 - v0), run


class LiveTransmission:
    """Rolling H1 of the measured pairs among ``sites`` (``"npts"``, ``"patient"``); module docstring."""

    def __init__(self, config: WelchConfig, sites: Sequence[str], *, window_segments: int, max_delay_ns: int) -> None:
        unknown = sorted(set(sites) - {"npts", "patient"})
        if unknown or not sites:
            raise ParameterError(f"LiveTransmission measures npts and/or patient, got {list(sites)}")
        if max_delay_ns < 0:
            raise ParameterError(f"max_delay_ns must be >= 0, got {max_delay_ns}")
        self.config = config
        self.pairs = {name: (a, b) for name, (a, b) in PAIRS.items() if (a == "floor" or a in sites) and b in sites}
        self._acc = {name: CrossSpectra(config, window_segments=window_segments) for name in self.pairs}
        self._bodies = {site: _Body() for site in sites}
        self._pending: deque[tuple[int, float, bool]] = deque()
        self._newest_floor_ns = -1
        self._max_delay_ns = max_delay_ns
        # Released floor rows: (heave, per site its value or None, per site whether a new run of it
        # or a floor restart starts there).
        self._rows: list[tuple[float, dict[str, float | None], dict[str, bool]]] = []
        self._last_run = dict.fromkeys(sites, 0)
        #: Floor rows that went to the spectra without a value of this body.
        self.without_body = dict.fromkeys(sites, 0)
        #: Floor rows handed on (with or without body values).
        self.floor_rows = 0

    def push_floor(self, t_ns: int, heave_m_s2: float, restart: bool) -> None:
        """One answered floor row: its stamp, the conditioned heave, whether the model restarted there."""
        self._pending.append((t_ns, heave_m_s2, restart))
        if t_ns > self._newest_floor_ns:
            self._newest_floor_ns = t_ns
        self._release()

    def push_body(self, site: str, t_ns: int, vertical_m_s2: float | None) -> None:
        """One sample of a body IMU on the floor's clock: its conditioned vertical, or None where its
        conditioning restarted (a gap or a stamp that went back: nothing bridges it). A sample its
        conditioning rejected is not pushed at all: the gap rule says whether the floor stamps
        around it get a value."""
        body = self._bodies[site]
        if vertical_m_s2 is None or not math.isfinite(vertical_m_s2):
            body.restart_next = True
        else:
            body.push(t_ns, vertical_m_s2)
        self._release()

    def _release(self) -> None:
        pending = self._pending
        if not pending:
            return
        watermark = min(b.last_ns for b in self._bodies.values())
        limit = max(watermark, self._newest_floor_ns - self._max_delay_ns)
        while pending and pending[0][0] <= limit:
            t, x, restart = pending.popleft()
            values: dict[str, float | None] = {}
            starts: dict[str, bool] = {"floor": restart}
            for site, body in self._bodies.items():
                got = body.at(t)
                if got is None:
                    values[site], starts[site] = None, restart
                    self.without_body[site] += 1
                else:
                    values[site], run = got
                    starts[site] = restart or run != self._last_run[site]
                    self._last_run[site] = run
            self._rows.append((x, values, starts))
            self.floor_rows += 1
        if len(self._rows) >= PUSH_ROWS:
            self.flush()

    def flush(self) -> None:
        """Push the rows gathered so far to the spectra (:meth:`estimates` does it first)."""
        rows, self._rows = self._rows, []
        if not rows:
            return
        series = {"floor": np.fromiter((r[0] for r in rows), dtype=np.float64, count=len(rows))}
        ok = {"floor": np.ones(len(rows), dtype=bool)}
        for site in self._bodies:
            v = [r[1][site] for r in rows]
            ok[site] = np.fromiter((x is not None for x in v), dtype=bool, count=len(rows))
            series[site] = np.fromiter((0.0 if x is None else x for x in v), dtype=np.float64, count=len(rows))
        starts = {site: np.fromiter((r[2][site] for r in rows), dtype=bool, count=len(rows))
                  for site in ("floor", *self._bodies)}
        for name, (a, b) in self.pairs.items():
            push_runs(self._acc[name], series[a], series[b], ok[a] & ok[b], starts[a] | starts[b])

    def estimates(self) -> dict[str, TransferEstimate]:
        """Each pair's H1 and coherence over the last K segments (pairs without a segment left out)."""
        self.flush()
        return {name: est for name, acc in self._acc.items() if (est := acc.estimate()) is not None}

    def body_period_ns(self, site: str) -> float:
        """The body IMU's period [ns] (NaN before :data:`PERIOD_SAMPLES` stamps)."""
        return self._bodies[site].period_ns

    def body_dropped(self, site: str) -> int:
        """Body samples dropped for a stamp at or before the last one."""
        return self._bodies[site].dropped

    def body_q_max(self, site: str) -> float:
        """The largest ``w (1 - w)`` of the body's interpolations (bounds its low-pass, as offline)."""
        return self._bodies[site].q_max

    @property
    def sites(self) -> tuple[str, ...]:
        return tuple(self._bodies)

