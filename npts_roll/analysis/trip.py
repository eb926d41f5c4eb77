"""A trip's exposure: ISO 2631-1 and Directive 2002/44/EC figures accumulated over a whole transport.

:class:`TripExposure` is fed the pipeline's predictions in order (:meth:`push`) and keeps, per axis
of :data:`TRIP_AXES`, an :class:`~npts_roll.analysis.exposure_limits.AxisDose`: sums and maxima
that add across interruptions. Its whole state is a small JSON-ready dict (:meth:`state`), so a
journal can store it every few seconds and a restarted node continue the same trip
(:meth:`from_state`): a_w combines as energy over measured time and the VDV as a fourth-power sum,
so the totals after a restart equal those of an uninterrupted run over the same samples.

Gaps are gaps: a model restart row (the pipeline's ``status != ACCEPTED``: a sensor gap, a stamp
jump, a divergence) restarts the weighting filters and the 1 s running r.m.s. at rest, as a new
record would, and the time between is neither measured nor counted as zero. The same happens
after a node restart, so a killed-and-resumed trip and an uninterrupted one whose input has the
same gaps agree to rounding. ``measured_s`` (samples / rate) is reported beside the span of the
stamps and the host's wall time.

Axes: the patient's vertical (Wk) and lateral (Wd) predictions, and, for the transmission, the
NPTS (incubator base) and floor vertical predictions (Wk). The roll-plane model predicts no
longitudinal (x) motion: the total value is over y and z only, and says so.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from ..core.conditioning import ACCEPTED
from ..core.errors import ParameterError
from ..core.pipeline import Predictions
from .exposure_limits import (
    EU_ACTION_A8_M_S2,
    RECUMBENT_K,
    RECUMBENT_K_NOTE,
    AxisDose,
    a8_m_s2,
    eu_zone,
    time_to_a8_s,
    total_value_m_s2,
    total_vdv_m_s175,
)
from .iso2631 import (
    CREST_FACTOR_LIMIT,
    HGCZ_MAX_DURATION_S,
    HGCZ_MIN_DURATION_S,
    HGCZ_VDV_LOWER_M_S175,
    HGCZ_VDV_UPPER_M_S175,
    MIN_DURATION_S,
    WeightingFilter,
    hgcz_bounds_m_s2,
)
from .rate_gate import RATE_ESTIMATE_SAMPLES as RATE_ESTIMATE_SAMPLES
from .rate_gate import RateGate
from .transmission import rms_ratio_from_energy

#: Axis -> (Predictions attribute, ISO 2631-1 weighting).
TRIP_AXES: Final[Mapping[str, tuple[str, str]]] = {
    "patient_vertical": ("patient_vertical_m_s2", "Wk"),
    "patient_lateral": ("patient_lateral_m_s2", "Wd"),
    "npts_vertical": ("npts_vertical_m_s2", "Wk"),
    "floor_vertical": ("floor_vertical_m_s2", "Wk"),
}
#: The patient's axes, with their k factor (recumbent, see exposure_limits.RECUMBENT_K).
PATIENT_AXES: Final[Mapping[str, float]] = {"patient_lateral": RECUMBENT_K[1], "patient_vertical": RECUMBENT_K[2]}
#: Integration time of the running r.m.s. behind MTVV and the time above the action value [s].
RUNNING_TAU_S: Final = 1.0
STATE_VERSION: Final = 1


class _AxisStream:
    """Weighting filter and 1 s running-r.m.s. ring of one axis (not persisted: restarts at rest)."""

    def __init__(self, weighting: str, fs_hz: float) -> None:
        self.filter = WeightingFilter(weighting, fs_hz)
        self.n_win = max(1, round(RUNNING_TAU_S * fs_hz))
        self.tail = np.zeros(self.n_win)

    def reset(self) -> None:
        self.filter.reset()
        self.tail[:] = 0.0

    def push(self, x: np.ndarray, dose: AxisDose, dt_s: float) -> None:
        y = self.filter.push(x)
        sq = y * y
        buf = np.concatenate((self.tail, sq))
        c = np.cumsum(buf)
        # Window sum ending at each new sample: N squares (zeros before a restart, ISO 2631-1 Eq. 2).
        ms = np.maximum(c[self.n_win:] - c[: sq.size], 0.0) / self.n_win
        self.tail = buf[-self.n_win:].copy()
        dose.add(sum_sq=float(np.sum(sq)), sum_q4=float(np.sum(sq * sq)), n=int(sq.size), dt_s=dt_s,
                 peak=float(np.max(np.abs(y))), mtvv=math.sqrt(float(np.max(ms))),
                 above_action_n=int(np.count_nonzero(ms > EU_ACTION_A8_M_S2 ** 2)))


@dataclass(frozen=True)
class _Columns:
    """Answered predictions as the columns a trip needs (see :meth:`TripExposure.push_series`)."""

    stamp_ns: np.ndarray
    status: np.ndarray
    series: Mapping[str, np.ndarray]

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


class TripExposure:
    """Exposure of one trip, fed predictions in order; see the module docstring.

    ``fs_hz``: the rate of the predictions [Hz]; None estimates it from the first
    :data:`RATE_ESTIMATE_SAMPLES` stamps of this process (a resumed trip estimates again: the
    sums are weighted by each part's own sample interval).
    """

    def __init__(self, fs_hz: float | None = None) -> None:
        if fs_hz is not None and not (math.isfinite(fs_hz) and fs_hz > 0):
            raise ParameterError(f"TripExposure.fs_hz must be > 0 or None (estimate), got {fs_hz!r}")
        self._fs_given = fs_hz
        self.doses: dict[str, AxisDose] = {name: AxisDose() for name in TRIP_AXES}
        self.first_stamp_ns: int | None = None
        self.last_stamp_ns: int | None = None
        #: Counts added by the caller (rejected.*, resets.*), carried with the state.
        self.counts: dict[str, int] = {}
        #: Model restarts seen in the predictions (each restarts the weighting).
        self.restarts = 0
        #: Why no exposure is accumulated (a rate below ISO 2631-1's minimum), else "".
        self.note = ""
        self.rates_hz: list[float] = []
        self._fs_hz: float | None = None
        self._streams: dict[str, _AxisStream] = {}
        self._gate: RateGate[_Columns] = RateGate(lambda p: p.stamp_ns, feed=self._feed,
                                                  on_rate=lambda rate: self._configure(rate.rate_hz),
                                                  rate_known=fs_hz is not None)
        if fs_hz is not None:
            self._configure(float(fs_hz))

    @property
    def fs_hz(self) -> float | None:
        return self._fs_hz

    def _configure(self, fs_hz: float) -> None:
        self._fs_hz = fs_hz
        if not self.rates_hz or not math.isclose(self.rates_hz[-1], fs_hz, rel_tol=1e-6):
            self.rates_hz.append(fs_hz)
        try:
            self._streams = {name: _AxisStream(w, fs_hz) for name, (_, w) in TRIP_AXES.items()}
        except ParameterError as exc:
            self._streams = {}
            self.note = f"no ISO 2631-1 exposure: {exc}"

    def push(self, pred: Predictions) -> None:
        """Add answered predictions (in stamp order)."""
        self.push_series(pred.stamp_ns, pred.status, {attr: getattr(pred, attr) for attr, _ in TRIP_AXES.values()})

    def push_series(self, stamp_ns: np.ndarray, status: np.ndarray, series: Mapping[str, np.ndarray]) -> None:
        """:meth:`push` of columns: stamps, outcome codes and the :data:`TRIP_AXES` series by attribute name.

        For readers that hold predictions as columns (the offline replay's pieces) rather than as
        :class:`~npts_roll.core.pipeline.Predictions`.
        """
        pred = _Columns(np.asarray(stamp_ns), np.asarray(status), dict(series))
        if len(pred) == 0:
            return
        self._gate.push(pred)

    def _feed(self, pred: _Columns) -> None:
        stamps = pred.stamp_ns
        if self.first_stamp_ns is None:
            self.first_stamp_ns = int(stamps[0])
        self.last_stamp_ns = int(stamps[-1])
        restarts = np.flatnonzero(pred.status != ACCEPTED)
        self.restarts += int(restarts.size)
        if not self._streams or self._fs_hz is None:
            return
        dt_s = 1.0 / self._fs_hz
        bounds = [0, *restarts.tolist(), len(pred)]
        for lo, hi in itertools.pairwise(bounds):
            if lo in restarts:
                for stream in self._streams.values():
                    stream.reset()
            if hi <= lo:
                continue
            for name, (attr, _) in TRIP_AXES.items():
                self._streams[name].push(np.asarray(pred.series[attr][lo:hi], dtype=np.float64), self.doses[name], dt_s)

    def add_counts(self, counts: Mapping[str, int]) -> None:
        for key, value in counts.items():
            if value:
                self.counts[key] = self.counts.get(key, 0) + int(value)

    # --- persistence -------------------------------------------------------------------------

    def state(self) -> dict[str, Any]:
        """Everything that survives a restart, JSON-ready (filter states excepted: see module doc)."""
        return {
            "version": STATE_VERSION,
            "doses": {name: dose.to_dict() for name, dose in self.doses.items()},
            "first_stamp_ns": self.first_stamp_ns,
            "last_stamp_ns": self.last_stamp_ns,
            "counts": dict(self.counts),
            "restarts": self.restarts,
            "rates_hz": list(self.rates_hz),
            "note": self.note,
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any], fs_hz: float | None = None) -> TripExposure:
        """A trip continued from :meth:`state` (raises ParameterError for a state it cannot read)."""
        if not isinstance(state, Mapping) or state.get("version") != STATE_VERSION:
            raise ParameterError(f"trip state of version {state.get('version') if isinstance(state, Mapping) else None!r}, "
                                 f"expected {STATE_VERSION}")
        trip = cls(fs_hz)
        doses = state.get("doses", {})
        for name in TRIP_AXES:
            if name in doses:
                trip.doses[name] = AxisDose.from_dict(doses[name])
        trip.first_stamp_ns = state.get("first_stamp_ns")
        trip.last_stamp_ns = state.get("last_stamp_ns")
        trip.counts = {str(k): int(v) for k, v in dict(state.get("counts", {})).items()}
        trip.restarts = int(state.get("restarts", 0))
        trip.rates_hz = [float(r) for r in state.get("rates_hz", [])] + trip.rates_hz
        trip.note = trip.note or str(state.get("note", ""))
        return trip

    # --- figures -------------------------------------------------------------------------------

    @property
    def measured_s(self) -> float:
        """Time actually measured on the patient's vertical axis [s] (samples over rate)."""
        return self.doses["patient_vertical"].measured_s

    @property
    def span_s(self) -> float:
        """From the first to the last stamp [s] (the sensor's clock; includes the gaps)."""
        if self.first_stamp_ns is None or self.last_stamp_ns is None:
            return 0.0
        return (self.last_stamp_ns - self.first_stamp_ns) / 1e9

    def summary(self) -> dict[str, Any]:
        """The trip's figures (units in the names) and the caveats that go with them."""
        axes = {name: dose.summary() for name, dose in self.doses.items()}
        pv, pl = self.doses["patient_vertical"], self.doses["patient_lateral"]
        measured = self.measured_s
        a_v = total_value_m_s2([pl.a_w_m_s2, pv.a_w_m_s2], list(PATIENT_AXES.values()))
        vdv_v = total_vdv_m_s175([pl.vdv_m_s175, pv.vdv_m_s175], list(PATIENT_AXES.values()))
        # Directive Annex B: A(8) is the highest of the per-axis k a_w values, not their vector sum.
        a8 = max(k * self.doses[name].a8_m_s2 for name, k in PATIENT_AXES.items())
        vdv_max = max(k * self.doses[name].vdv_m_s175 for name, k in PATIENT_AXES.items())
        zone = _health_zone(pv) if measured > 0 else "none"
        caveats = []
        if self.note:
            caveats.append(self.note)
        caveats.extend(STANDING_NOTES)
        gap_s = max(self.span_s - measured, 0.0)
        if self.restarts:
            caveats.append(f"{self.restarts} model restart(s): the weighting restarted at rest after each gap")
        if measured > 0 and gap_s > 0.01 * measured + 1.0:
            caveats.append(f"{gap_s:.1f} s of the trip's span is not measured (gaps are not zeros)")
        if 0 < measured < MIN_DURATION_S:
            caveats.append(f"only {measured:.1f} s measured: under the {MIN_DURATION_S:g} s ISO 2631-1 (clause 5.5) "
                           "asks for, the values are provisional and there is no health verdict (too short)")
        elif measured > 0 and measured < HGCZ_MIN_DURATION_S:
            caveats.append(f"{measured / 60:.1f} min measured: ISO 2631-1 Fig. B.1 starts at 10 min, so the caution "
                           "zone's bounds are those of 10 min")
        elif measured > HGCZ_MAX_DURATION_S:
            caveats.append(f"{measured / 3600:.1f} h measured: ISO 2631-1 Fig. B.1 ends at 24 h, so the caution "
                           "zone's bounds are those of 24 h")
        if len(self.rates_hz) > 1:
            caveats.append(f"sample rate changed during the trip: {', '.join(f'{r:.4g}' for r in self.rates_hz)} Hz")
        if self.rates_hz and min(self.rates_hz) < 200.0 * (1 - 1e-3):
            caveats.append(f"below 200 Hz the weighting covers 0.5-{0.4 * min(self.rates_hz):.3g} Hz, not 0.5-80 Hz")
        return {
            "measured_s": measured,
            # Under ISO 2631-1's least duration the figures are running ones, not a trip's verdict.
            "provisional": 0 < measured < MIN_DURATION_S,
            "span_s": self.span_s,
            "gap_s": gap_s,
            "restarts": self.restarts,
            "counts": dict(self.counts),
            "rates_hz": list(self.rates_hz),
            "axes": axes,
            "patient": {
                "a_w_rms_m_s2": pv.a_w_m_s2,
                "vdv_m_s175": pv.vdv_m_s175,
                "total_value_m_s2": a_v,
                "total_vdv_m_s175": vdv_v,
                "a8_m_s2": a8,
                "a8_total_value_m_s2": a8_m_s2(a_v, measured),
                "vdv_max_axis_m_s175": vdv_max,
                "time_above_action_s": pv.above_action_s,
                "time_to_action_s": time_to_a8_s(max(k * self.doses[n].a_w_m_s2 for n, k in PATIENT_AXES.items())),
                "eu_zone": eu_zone(a8, vdv_max),
                "health_zone": zone,
            },
            "transmission": {
                "npts_to_patient_vertical_rms_ratio": rms_ratio_from_energy(
                    self.doses["npts_vertical"].energy_m2_s3, pv.energy_m2_s3),
                "floor_to_patient_vertical_rms_ratio": rms_ratio_from_energy(
                    self.doses["floor_vertical"].energy_m2_s3, pv.energy_m2_s3),
                "source": "predicted (model), Wk-weighted",
            },
            "caveats": caveats,
        }


#: What every trip's figures stand on, listed in its caveats ahead of what is particular to it.
STANDING_NOTES: Final = (
    "ISO 2631-1 and Directive 2002/44/EC figures are for adults: indicators for a neonate, not a verdict",
    "total value over y and z only: the roll-plane model predicts no longitudinal (x) motion",
    RECUMBENT_K_NOTE,
)


def _health_zone(dose: AxisDose) -> str:
    """ISO 2631-1 Annex B zone of one axis over its measured time (as ExposureMeter's ``health_zone``):
    ``"too_short"`` under :data:`MIN_DURATION_S`, where the standard gives no verdict yet."""
    if dose.measured_s < MIN_DURATION_S:
        return "too_short"
    lower, upper = hgcz_bounds_m_s2(dose.measured_s)
    if dose.crest_factor <= CREST_FACTOR_LIMIT:
        value, lo, hi = dose.a_w_m_s2, lower, upper
    else:
        value, lo, hi = dose.vdv_m_s175, HGCZ_VDV_LOWER_M_S175, HGCZ_VDV_UPPER_M_S175
    return "below" if value < lo else "caution" if value <= hi else "above"


def record_exposure_limits(pred: Predictions, fs_hz: float,
                           measured: Callable[[str], bool] | None = None) -> dict[str, Any] | None:
    """A whole record's A(8), EU zone, total value, time above the action value and transmission.

    The offline replay's ``summary.json`` ``exposure_limits`` (and ``campaign.csv``'s columns of
    the same names): the same :class:`TripExposure` the node keeps a trip with, fed the record at
    once. None below ISO 2631-1's minimum rate (``iso2631`` says why). ``measured(axis)`` says
    whether an axis of :data:`TRIP_AXES` stands on measured floor channels
    (:meth:`npts_roll.core.measured.MeasuredChannels.measures`): a figure that needs an axis that
    was not measured is None, never computed from its zeros.
    """
    trip = TripExposure(fs_hz)
    trip.push(pred)
    return trip_exposure_limits(trip, measured)


def trip_exposure_limits(trip: TripExposure, measured: Callable[[str], bool] | None = None) -> dict[str, Any] | None:
    """:func:`record_exposure_limits` of a trip already fed (the offline replay feeds it in pieces)."""
    if trip.note:
        return None
    s = trip.summary()
    p = s["patient"]
    ok = measured or (lambda axis: True)
    both = ok("patient_vertical") and ok("patient_lateral")
    vertical = ok("patient_vertical")
    transmission = {k: (v if (vertical and (k.startswith("floor") or ok("npts_vertical"))) or not isinstance(v, float)
                        else None) for k, v in s["transmission"].items()}
    out: dict[str, Any] = {
        "measured_s": s["measured_s"],
        "a8_m_s2": p["a8_m_s2"],
        "eu_zone": p["eu_zone"],
        "total_value_m_s2": p["total_value_m_s2"],
        "total_vdv_m_s175": p["total_vdv_m_s175"],
        "time_above_action_s": p["time_above_action_s"],
        "time_to_action_s": p["time_to_action_s"] if math.isfinite(p["time_to_action_s"]) else None,
        **transmission,
        "k_factors": RECUMBENT_K_NOTE,
    }
    if not both:  # every figure but the vertical time above the action value takes both axes
        out.update(dict.fromkeys(("a8_m_s2", "eu_zone", "total_value_m_s2", "total_vdv_m_s175", "time_to_action_s")))
    if not vertical:
        out["time_above_action_s"] = None
    return out
