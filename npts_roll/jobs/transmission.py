"""The offline replay's measured transmission: H1 and coherence where a body IMU is recorded.

Where the recording has ``/npts/imu`` and/or ``/patient/imu``, :func:`measured_transmission`
takes the vertical H1 transfer function and its coherence (:mod:`npts_roll.analysis.cross_spectra`)
of three pairs, each input -> output:

* ``floor_to_npts_vertical``: the conditioned floor heave the model is driven by (the
  predictions' ``floor_vertical_m_s2``, up) -> the NPTS IMU's vertical;
* ``floor_to_patient_vertical``: the same floor -> the patient IMU's vertical;
* ``npts_to_patient_vertical``: the NPTS IMU -> the patient IMU (the mattress).

A body IMU's vertical is its body-z specific force, up, in the SAE axes of its mounting (the
run's ``estimation.<site>_imu.*`` where given, else the default, FLU z up), its stamps moved onto
the floor's clock by ``estimation.stamp_offset_s`` where given, linearly interpolated onto the
floor's answered stamps and put through the floor conditioning's own high-pass; floor stamps
between body samples more than :data:`MAX_GAP_PERIODS` body sample periods apart (a missing,
non-finite or out-of-order body sample makes such a gap; all three are counted) and a model
restart start the segments afresh (no segment spans a gap). Where the body's stamps are not the
floor's, the band reported as reliable stops where the interpolation's low-pass could bias |H1| by
more than :data:`INTERP_MAX_ATTENUATION` (:func:`interpolation_band_limit_hz`). Means are the
record's own, removed as the PSDs' are.
Everything is read in pieces from the replay's scratch files: memory is a few pieces and the
spectra, whatever the record's length.

Beside each measured H1 is the model's transmissibility at the same frequencies
(:func:`npts_roll.core.model.transmissibility`, the linearized Eq. 25 with the run's parameters),
so a recording says whether the model's resonance is where the vehicle's is. Where the coherence
is below :data:`COHERENCE_RELIABLE` the H1 there is called unreliable; the peak is taken over the
reliable bins only. Where no body IMU is recorded the summary says "not measured", never a zero.
"""

from __future__ import annotations

import math
import multiprocessing as mp
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

from ..analysis.cross_spectra import CrossSpectra, TransferEstimate, push_runs
from ..analysis.spectra import WelchConfig
from ..analysis.transmission import MAX_GAP_PERIODS as MAX_GAP_PERIODS
from ..analysis.transmission import ON_STAMP_FRACTION, rms_ratio_from_energy
from ..analysis.transmission import PAIRS as PAIRS
from ..core.conditioning import ACCEPTED, CS_SIZE, ConditioningConfig, condition_start, condition_step, sensor_to_sae
from ..core.errors import ParameterError
from ..core.model import transmissibility
from ..core.params import RollParams
from ..core.rate import estimate_rate_hz_chunked
from ..io.spill import Spill

#: Coherence below which a bin's H1 is called unreliable (random error of |H1| about 10 % or more
#: for 30 segments: Bendat and Piersol, Random Data, 4th ed., Eq. 9.90).
COHERENCE_RELIABLE = 0.8
#: Lowest frequency a peak is looked for at [Hz] (below: drift and the conditioning's high-pass).
PEAK_FMIN_HZ = 0.5
#: Unreliable ranges listed in summary.json at most (the rest counted).
MAX_RANGES = 12
#: Linear interpolation onto the floor's stamps attenuates a sine of frequency f at fractional
#: position w (0..1 between two body samples T apart) by |(1 - w) + w exp(-i 2 pi f T)|
#: = sqrt(1 - 2 w (1 - w) (1 - cos 2 pi f T)); the band reported as reliable stops where the
#: worst measured w attenuates by more than this fraction (w = 0.5: cos(pi f T) >= 0.98).
INTERP_MAX_ATTENUATION = 0.02


def interpolation_band_limit_hz(q_max: float, period_ns: float) -> float:
    """Highest frequency [Hz] linear interpolation at ``w (1 - w) <= q_max`` attenuates by at most
    :data:`INTERP_MAX_ATTENUATION` (``inf`` on the body's own stamps, ``q_max = 0``)."""
    if q_max <= 0.0:
        return math.inf
    cos_min = 1.0 - (1.0 - (1.0 - INTERP_MAX_ATTENUATION) ** 2) / (2.0 * q_max)
    return math.acos(max(cos_min, -1.0)) / (2.0 * math.pi * period_ns * 1e-9)

SITES = {"npts": "/npts/imu", "patient": "/patient/imu"}
NOT_MEASURED = "not measured"


def body_vertical(rec: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Stamps and body-z specific force, up [m/s^2], of a spilled body IMU piece (non-finite rows dropped)."""
    acc = np.asarray(rec["acc"], dtype=np.float64) @ rot.T
    v = -acc[:, 2]
    good = np.isfinite(v)
    return np.asarray(rec["t"], dtype=np.int64)[good], v[good]


class _BodyOnFloor:
    """One body IMU's vertical, read from its spill in pieces and interpolated onto floor stamps."""

    def __init__(self, spill: Spill, mean: float, period_ns: float, chunk_samples: int, *,
                 conditioning: ConditioningConfig | None = None, stamp_offset_ns: int = 0) -> None:
        self._chunks: Iterator[np.ndarray] = spill.chunks(chunk_samples)
        self._rot = sensor_to_sae(conditioning or ConditioningConfig())
        self._offset_ns = stamp_offset_ns
        self._mean = mean
        self._max_gap_ns = MAX_GAP_PERIODS * period_ns
        self._t = np.zeros(0, dtype=np.int64)
        self._v = np.zeros(0)
        self._done = False
        self.period_ns = period_ns
        self.out_of_order = 0
        self.nonfinite = 0
        self.held_max = 0  # most body samples held at once (memory: a piece or two)
        #: Floor stamps given a body value, those of them between two body samples, and the largest
        #: w (1 - w) of their fractional positions w (0: on the body's stamps; 0.25: half way).
        self.valued = 0
        self.without = 0  # floor stamps with no body value (before, after or in a gap of the body's)
        self.interpolated = 0
        self.q_max = 0.0

    def _pull(self, first_ns: int) -> None:
        """Read the next piece; keep only the samples from the one just before ``first_ns`` (the
        floor piece's first stamp) on, so a body record starting long before the floor's, or a long
        floor gap, does not pile up."""
        rec = next(self._chunks, None)
        if rec is None:
            self._done = True
            return
        t, v = body_vertical(rec, self._rot)
        t = t + self._offset_ns  # on the floor's clock
        self.nonfinite += rec.shape[0] - t.size
        # Stamps must increase for interpolation; a sample not after the last one kept is dropped.
        last = self._t[-1] if self._t.size else np.iinfo(np.int64).min
        keep = t > np.maximum.accumulate(np.concatenate(([last], t)))[:-1]
        self.out_of_order += int(np.count_nonzero(~keep))
        self._t = np.concatenate((self._t, t[keep]))
        self._v = np.concatenate((self._v, v[keep] - self._mean))
        drop = max(int(np.searchsorted(self._t, first_ns, side="right")) - 1, 0)
        if drop:
            # The last sample before first_ns stays: it may bracket the first floor stamp.
            self._t, self._v = self._t[drop:], self._v[drop:]
        self.held_max = max(self.held_max, self._t.size)

    def at(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values at the floor stamps ``t_ns`` (increasing) and where they exist."""
        while not self._done and (self._t.size == 0 or self._t[-1] < t_ns[-1]):
            self._pull(int(t_ns[0]))
        if self._t.size < 2:
            self.without += t_ns.size
            return np.zeros(t_ns.shape), np.zeros(t_ns.shape, dtype=bool)
        tf = t_ns.astype(np.float64)
        tb = self._t.astype(np.float64)
        v = np.interp(tf, tb, self._v)
        # The bracketing body samples tb[j-1] <= t < tb[j]: a floor stamp on a body sample has its
        # value; one between two samples too far apart (a missing one) has none.
        j = np.clip(np.searchsorted(self._t, t_ns, side="right"), 1, self._t.size - 1)
        on_sample = self._t[j - 1] == t_ns
        ok = (t_ns >= self._t[0]) & (t_ns <= self._t[-1]) & (on_sample | ((tb[j] - tb[j - 1]) <= self._max_gap_ns))
        w = np.clip((tf - tb[j - 1]) / (tb[j] - tb[j - 1]), 0.0, 1.0)[ok]
        off = np.minimum(w, 1.0 - w) * (tb[j] - tb[j - 1])[ok] >= ON_STAMP_FRACTION * self.period_ns
        self.valued += int(np.count_nonzero(ok))
        self.without += int(ok.size - np.count_nonzero(ok))
        self.interpolated += int(np.count_nonzero(off))
        if np.any(off):
            self.q_max = max(self.q_max, float(np.max(w[off] * (1.0 - w[off]))))
        # Keep the sample before the last floor stamp: the next piece interpolates from it.
        drop = max(int(np.searchsorted(self._t, t_ns[-1])) - 1, 0)
        self._t, self._v = self._t[drop:], self._v[drop:]
        return v, ok


@njit(cache=True)
def _highpass_into(v: np.ndarray, t_ns: np.ndarray, ok: np.ndarray, start: np.ndarray, cfg: np.ndarray,
                   cs: np.ndarray, last: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """The floor conditioning's own bias/drift high-pass (core.conditioning.condition_step, the
    heave channel) run over a vertical ``v`` [m/s^2, up] at stamps ``t_ns``; ``start`` (re)starts it
    (its output there is 0, as the floor's). A sample without a value (``ok`` false) is skipped: the
    bias is held across it and the next step spans it. ``cs`` and ``last = [last stamp, started]``
    carry the state from piece to piece."""
    f = np.zeros(3)
    om = np.zeros(3)
    w = np.zeros(6)
    for i in range(v.size):
        out[i] = 0.0
        if start[i]:
            last[1] = 0.0
        if not ok[i]:
            continue
        f[2] = -v[i]  # SAE z is down; the heave channel is -f_z - g, the g cancels in the output
        if last[1] == 0.0:
            condition_start(f, om, 0.0, cfg, cs, w)
            last[1] = 1.0
        else:
            condition_step(f, om, 0.0, (t_ns[i] - last[0]) * 1e-9, cfg, cs, w)
        last[0] = float(t_ns[i])
        out[i] = -w[2]


class _HighPass:
    """A body vertical on the floor's stamps through the floor's conditioning high-pass, piece by piece."""

    def __init__(self, conditioning: ConditioningConfig) -> None:
        # theta_o = 0 (not NaN) keeps the roll channel out of it; only the heave's bias tracker runs.
        self._cfg = conditioning.as_array()
        self._cs = np.zeros(CS_SIZE)
        self._last = np.zeros(2)

    def __call__(self, v: np.ndarray, t_ns: np.ndarray, ok: np.ndarray, start: np.ndarray) -> np.ndarray:
        out = np.empty(v.size)
        _highpass_into(np.ascontiguousarray(v, dtype=np.float64), np.ascontiguousarray(t_ns, dtype=np.int64),
                       np.ascontiguousarray(ok, dtype=np.bool_), np.ascontiguousarray(start, dtype=np.bool_),
                       self._cfg, self._cs, self._last, out)
        return out


def _first_pass(spill: Spill, chunk_samples: int, rot: np.ndarray) -> tuple[int, float, float]:
    """Samples, mean vertical and sample period [ns] (the whole record's rate rule) of a body IMU."""
    n, total = 0, 0.0
    for rec in spill.chunks(chunk_samples):
        _, v = body_vertical(rec, rot)
        n += v.size
        total += float(np.sum(v))
    if n < 2:
        return n, 0.0, math.nan
    try:
        rate = estimate_rate_hz_chunked(lambda: (body_vertical(rec, rot)[0] for rec in spill.chunks(chunk_samples)))
    except ParameterError:  # stamps that never increase: no rate, no interpolation
        return n, total / n, math.nan
    return n, total / n, 1e9 / rate.rate_hz


@dataclass
class TransmissionResult:
    """The pairs' H1 estimates, the model's transmissibility and what summary.json says."""

    summary: dict[str, Any]
    estimates: dict[str, TransferEstimate] = field(default_factory=dict)
    model_gain: dict[str, np.ndarray] = field(default_factory=dict)
    band_hz: tuple[float, float] | None = None
    #: Per pair, the band reported as reliable (``band_hz`` or less where a body IMU is interpolated).
    pair_band_hz: dict[str, tuple[float, float]] = field(default_factory=dict)

    @property
    def measured(self) -> bool:
        return bool(self.estimates)


def _not_measured(why: str) -> TransmissionResult:
    return TransmissionResult({"status": NOT_MEASURED, "note": f"{NOT_MEASURED}: {why}", "pairs": {}})


def _ranges(freq: np.ndarray, mask: np.ndarray) -> list[list[float]]:
    """Contiguous runs of ``mask`` as [first, last] bin frequencies [Hz]."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(idx) > 1)
    starts = np.concatenate(([idx[0]], idx[cuts + 1]))
    ends = np.concatenate((idx[cuts], [idx[-1]]))
    return [[float(freq[a]), float(freq[b])] for a, b in zip(starts, ends, strict=True)]


def _peak(freq: np.ndarray, gain: np.ndarray, where: np.ndarray) -> tuple[float | None, float | None, int | None]:
    idx = np.flatnonzero(where & np.isfinite(gain))
    if idx.size == 0:
        return None, None, None
    i = int(idx[np.argmax(gain[idx])])
    return float(freq[i]), float(gain[i]), i


def _mounting(cond: ConditioningConfig | None, site: str) -> str | dict[str, Any]:
    """What summary.json says of a body IMU's mounting."""
    if cond is None:
        return "not given: assumed mounted as the default (FLU, z up)"
    return {"from": f"estimation.{site}_imu.*", "sensor_frame": cond.sensor_frame,
            "mount_roll_rad": cond.mount_roll_rad, "mount_pitch_rad": cond.mount_pitch_rad,
            "mount_yaw_rad": cond.mount_yaw_rad}


def _interpolation_summary(r: _BodyOnFloor, limit_hz: float) -> dict[str, Any]:
    """How a body IMU was put on the floor's stamps, and the band limit that sets."""
    q = r.q_max
    worst = math.sqrt(max(1.0 - 2.0 * q * (1.0 - math.cos(2.0 * math.pi * limit_hz * r.period_ns * 1e-9)), 0.0)) \
        if math.isfinite(limit_hz) else 1.0
    return {
        "mode": "interpolated" if r.interpolated else "on floor stamps",
        "floor_samples_valued": r.valued,
        "floor_samples_interpolated": r.interpolated,
        "worst_fractional_position": 0.5 - math.sqrt(max(0.25 - q, 0.0)) if q > 0 else 0.0,
        "max_attenuation_in_band": 1.0 - worst,
        "band_limit_hz": limit_hz if math.isfinite(limit_hz) else None,
    }


def _band_rms_ratio(est: TransferEstimate, in_band: np.ndarray) -> float | None:
    """r.m.s. of the output over that of the input within ``in_band`` (None without the densities)."""
    if est.gxx is None or est.gyy is None:
        return None
    ratio = rms_ratio_from_energy(float(np.nansum(est.gxx[in_band])), float(np.nansum(est.gyy[in_band])))
    return ratio if math.isfinite(ratio) else None


def model_gains(params: RollParams, freq_hz: np.ndarray) -> dict[str, np.ndarray]:
    """The model's transmissibility of each pair of :data:`PAIRS` at ``freq_hz`` (linearized Eq. 25)."""
    model = transmissibility(params, freq_hz)
    with np.errstate(divide="ignore", invalid="ignore"):
        return {"floor_to_npts_vertical": model["npts_vertical"],
                "floor_to_patient_vertical": model["patient_vertical"],
                "npts_to_patient_vertical": model["patient_vertical"] / model["npts_vertical"]}


def band_top_hz(fs_hz: float, periods_ns: Iterable[float], limits_hz: Iterable[float] = ()) -> float:
    """Top of the reliable band [Hz]: 0.4 of the slowest IMU's rate (its anti-alias corner; the
    floor at ``fs_hz`` and every body IMU, by its period, unknown ones left out), and at most each of
    ``limits_hz`` (:func:`interpolation_band_limit_hz` of a pair's interpolated bodies)."""
    slowest_hz = min([fs_hz, *(1e9 / p for p in periods_ns if p > 0 and math.isfinite(p))])
    return min([0.4 * slowest_hz, *limits_hz])


def pair_summary(est: TransferEstimate, model: np.ndarray, band: tuple[float, float]) -> dict[str, Any]:
    """One pair's figures: peak (over the reliable bins), coherence there, the model's peak, unreliable ranges."""
    f = est.freq_hz
    in_band = (f >= band[0]) & (f <= band[1])
    coh = np.nan_to_num(est.coherence, nan=0.0)
    reliable = in_band & (coh >= COHERENCE_RELIABLE)
    peak_hz, peak_gain, i = _peak(f, est.gain, reliable)
    model_hz, model_peak, _ = _peak(f, model, in_band)
    unreliable = _ranges(f, in_band & ~reliable)
    out: dict[str, Any] = {
        "peak_hz": peak_hz,
        "peak_gain": peak_gain,
        "peak_phase_deg": None if i is None else float(est.phase_deg[i]),
        "coherence_at_peak": None if i is None else float(est.coherence[i]),
        "model_peak_hz": model_hz,
        "model_peak_gain": model_peak,
        "model_gain_at_peak": None if i is None else float(model[i]),
        "segments_averaged": est.n_segments,
        "band_hz": [band[0], band[1]],
        # The r.m.s. ratio of the two verticals over band_hz (unweighted): sqrt(sum G_yy / sum G_xx)
        # of the bins, Parseval over the same segments as H1 (the base-to-patient ratio of
        # Gajendragadkar et al. 2000, measured; trip/current's is of the predictions, Wk-weighted).
        "rms_ratio": _band_rms_ratio(est, in_band),
        "reliable_fraction": int(np.count_nonzero(reliable)) / max(int(np.count_nonzero(in_band)), 1),
        "unreliable_hz": unreliable[:MAX_RANGES],
        "unreliable_ranges_not_listed": max(len(unreliable) - MAX_RANGES, 0),
    }
    if i is None:
        out["note"] = f"no frequency in {band[0]:g}-{band[1]:.3g} Hz has coherence >= {COHERENCE_RELIABLE:g}: no peak"
    return out


def measured_transmission(
    pred: Spill,
    bodies: Mapping[str, Spill],
    config: WelchConfig,
    params: RollParams,
    *,
    floor_mean_m_s2: float,
    floor_measured: bool,
    chunk_samples: int,
    body_conditioning: Mapping[str, ConditioningConfig] | None = None,
    stamp_offset_s: float | None = None,
    floor_conditioning: ConditioningConfig | None = None,
) -> TransmissionResult:
    """The pairs of :data:`PAIRS` whose IMUs are recorded, from the spilled predictions and body IMUs.

    ``body_conditioning``: per site (``npts``, ``patient``), the body IMU's mounting and sensor frame
    (the run's ``estimation.<site>_imu.*``); ``stamp_offset_s``: body stamp + this = floor time (the
    run's ``estimation.stamp_offset_s``). Where not given, a body IMU is assumed mounted as the
    default (FLU, z up) on the floor's clock, and summary.json says so. ``floor_conditioning``: the
    floor's (its ``highpass_hz``): each body vertical goes through the same high-pass as the floor
    heave, restarted where the floor's is (held across stamps without a body value), so H1 is not
    biased at the band's low edge.
    """
    given = dict(body_conditioning or {})
    present = {site: bodies[topic] for site, topic in SITES.items() if topic in bodies}
    if not present:
        return _not_measured("the recording has no body IMU (/npts/imu or /patient/imu)")
    if not floor_measured:
        return _not_measured("the floor IMU does not measure the vertical acceleration (heave) the H1 needs as input")
    readers: dict[str, _BodyOnFloor] = {}
    periods: list[float] = []
    offset_ns = round((stamp_offset_s or 0.0) * 1e9)
    for site, spill in present.items():
        cond = given.get(site)
        n, mean, period = _first_pass(spill, chunk_samples, sensor_to_sae(cond or ConditioningConfig()))
        if n >= 2 and math.isfinite(period):
            readers[site] = _BodyOnFloor(spill, mean, period, chunk_samples, conditioning=cond,
                                         stamp_offset_ns=offset_ns)
            periods.append(period)
    if not readers:
        return _not_measured("the body IMUs have fewer than two usable samples")
    pairs = {name: (a, b) for name, (a, b) in PAIRS.items() if (a == "floor" or a in readers) and b in readers}
    accs = {name: CrossSpectra(config) for name in pairs}
    highpass = {site: _HighPass(floor_conditioning or ConditioningConfig()) for site in readers}
    for rec in pred.chunks(chunk_samples):
        t = rec["t"]
        if t.size == 0:
            continue
        series = {"floor": (rec["floor_vertical_m_s2"] - floor_mean_m_s2, np.ones(t.size, dtype=bool))}
        restart = rec["status"] != ACCEPTED
        for site, reader in readers.items():
            v, ok = reader.at(t)
            # (Re)started where the floor's filter is; held across stamps without a body value.
            series[site] = (highpass[site](v, t, ok, restart), ok)
        for name, (a, b) in pairs.items():
            (x, ok_x), (y, ok_y) = series[a], series[b]
            push_runs(accs[name], x, y, ok_x & ok_y, restart)
    # The band both IMUs measured: below the slower one's anti-alias corner (0.4 of its rate).
    band = (PEAK_FMIN_HZ, band_top_hz(config.fs_hz, periods))
    # Where a body IMU is interpolated between its samples, the band stops where the interpolation's
    # low-pass could bias |H1| by more than INTERP_MAX_ATTENUATION (the coherence does not show it).
    limit_hz = {site: interpolation_band_limit_hz(r.q_max, r.period_ns) for site, r in readers.items()}
    interpolation = {site: _interpolation_summary(r, limit_hz[site]) for site, r in readers.items()}
    pair_band = {name: (band[0], band_top_hz(config.fs_hz, periods, [limit_hz[s] for s in (a, b) if s in limit_hz]))
                 for name, (a, b) in pairs.items()}
    estimates = {name: est for name, acc in accs.items() if (est := acc.estimate()) is not None}
    if not estimates:
        return _not_measured(f"fewer than one segment ({config.nperseg} samples) of floor and body samples "
                             "recorded together")
    model_gain = model_gains(params, config.freq_hz())
    out_of_order = {site: r.out_of_order for site, r in readers.items() if r.out_of_order}
    nonfinite = {site: r.nonfinite for site, r in readers.items() if r.nonfinite}
    summary: dict[str, Any] = {
        "status": "measured",
        "source": "H1 = G_xy / G_xx of the recorded IMUs' vertical accelerations (docs/transmission.md)",
        "coherence_reliable": COHERENCE_RELIABLE,
        "band_hz": [band[0], band[1]],
        "resolution_hz": config.fs_hz / config.nperseg,
        "bodies": sorted(SITES[s] for s in readers),
        "interpolation": interpolation,
        # Floor stamps left out of the pairs with that body IMU: no body value there.
        "floor_samples_without_body": {site: r.without for site, r in readers.items()},
        "body_mounting": {site: _mounting(given.get(site), site) for site in readers},
        "body_stamp_offset_s": (stamp_offset_s if stamp_offset_s is not None
                                else "not given: the body IMUs' stamps are taken as on the floor's clock"),
        "pairs": {name: pair_summary(est, model_gain[name], pair_band[name]) for name, est in estimates.items()},
        "model": "linearized Eq. 25 with the run's parameters (core.model.transmissibility)",
    }
    if out_of_order:
        summary["body_samples_out_of_order"] = out_of_order
    if nonfinite:
        summary["body_samples_nonfinite"] = nonfinite
    missing = [name for name in PAIRS if name not in estimates]
    if missing:
        summary["not_measured"] = missing
    return TransmissionResult(summary, estimates, {k: model_gain[k] for k in estimates}, band,
                              {k: pair_band[k] for k in estimates})


def csv_columns(pair: str) -> tuple[str, str, str, str]:
    """transmission.csv's columns of one pair."""
    return (f"{pair}_h1_gain", f"{pair}_h1_phase_deg", f"{pair}_coherence", f"{pair}_model_gain")


def write_csv(path: Path, result: TransmissionResult) -> None:
    """``transmission.csv``: frequency_hz, then per pair |H1|, phase [deg], coherence and the model's |H|."""
    first = next(iter(result.estimates.values()))
    columns: dict[str, np.ndarray] = {"frequency_hz": first.freq_hz}
    for name, est in result.estimates.items():
        gain, phase, coh, model = csv_columns(name)
        columns[gain] = est.gain
        columns[phase] = est.phase_deg
        columns[coh] = est.coherence
        columns[model] = result.model_gain[name]
    np.savetxt(path, np.column_stack(list(columns.values())), delimiter=",", header=",".join(columns), comments="",
               fmt="%.8g")


def read_csv(path: Path) -> dict[str, np.ndarray]:
    with path.open() as fh:
        header = fh.readline().strip().split(",")
        data = np.loadtxt(fh, delimiter=",", ndmin=2)
    return {name: data[:, i] for i, name in enumerate(header)}


def plot_aside(path: Path, result: TransmissionResult, *, title: str, in_process: bool = False) -> Callable[[], None]:
    """Start drawing ``transmission.png`` in a forked process; returns ``wait(timeout_s=None)``,
    which blocks until it is drawn (at most ``timeout_s`` where given, then the process is killed)
    and raises if it failed.

    As report.png (:class:`~npts_roll.jobs.report.ReportWorker`): matplotlib stays out of the
    replay's own process, and the figure is drawn while the replay writes its other outputs. With
    ``in_process`` (where report.png is drawn in-process too: a campaign worker, which has
    matplotlib loaded already), in a daemonic process or without fork, it is drawn here at once.
    """
    if in_process or "fork" not in mp.get_all_start_methods() or mp.current_process().daemon:
        plot(path, result, title=title)
        return lambda: None
    proc = mp.get_context("fork").Process(target=plot, args=(path, result), kwargs={"title": title}, daemon=True)
    proc.start()

    # No deadline of its own by default: it is drawn beside report.png and waited for after it, and a
    # fixed limit on a loaded machine would throw the whole run's outputs away for a slow figure.
    # The process is daemonic: it never outlives the command.
    def wait(timeout_s: float | None = None) -> None:
        proc.join(timeout_s)
        if proc.is_alive():
            proc.kill()
            proc.join()
            raise RuntimeError(f"{path.name} was not drawn within {timeout_s} s")
        if proc.exitcode != 0 or not path.exists():
            raise RuntimeError(f"drawing {path.name} failed (exit code {proc.exitcode})")

    return wait


def plot(path: Path, result: TransmissionResult, *, title: str) -> None:
    """``transmission.png``: |H1| against the model's, coherence below, unreliable bins greyed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    assert result.band_hz is not None
    lo, hi = result.band_hz
    fig, (ax_g, ax_c) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, height_ratios=(2, 1))
    for k, (name, est) in enumerate(result.estimates.items()):
        f = est.freq_hz
        keep = (f >= lo) & (f <= hi)
        top = result.pair_band_hz.get(name, (lo, hi))[1]
        reliable = keep & (f <= top) & (np.nan_to_num(est.coherence) >= COHERENCE_RELIABLE)
        color = f"C{k}"
        label = name.replace("_", " ")
        ax_g.semilogy(f[keep], np.where(reliable, est.gain, np.nan)[keep], color=color, lw=1.2,
                      label=f"{label} (measured H1)")
        ax_g.semilogy(f[keep], est.gain[keep], color=color, lw=0.6, alpha=0.3)
        ax_g.semilogy(f[keep], result.model_gain[name][keep], color=color, ls="--", lw=1.0, label=f"{label} (model)")
        ax_c.plot(f[keep], est.coherence[keep], color=color, lw=1.0)
    ax_c.axhline(COHERENCE_RELIABLE, color="0.4", ls=":", lw=0.8)
    ax_c.set_ylim(0.0, 1.05)
    ax_c.set_ylabel("coherence")
    ax_c.set_xlabel("frequency [Hz]")
    ax_g.set_ylabel("|H| [(m/s^2)/(m/s^2)]")
    ax_g.set_title(f"{title}\nfaint: coherence < {COHERENCE_RELIABLE:g} (unreliable)", fontsize=9)
    ax_g.legend(fontsize=7, loc="lower left")
    ax_g.set_xscale("log")
    ax_g.set_xlim(lo, hi)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
