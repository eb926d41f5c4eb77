"""Offline estimation: the replay's consumer of measured IMU chunks and prediction chunks.

A streaming consumer, like the node's :mod:`npts_roll.ros.estimation`, in memory that does not grow
with the record: the replay attaches each measured IMU's pieces (:meth:`OfflineEstimation.attach_measured`,
read lazily from its spill) and hands over the pipeline's predictions piece by piece
(:meth:`OfflineEstimation.push_predictions`); each piece first pulls the measured samples up to
its last stamp (and a second beyond), so the one :class:`npts_roll.core.estimator.Estimator`
aligns them by stamp as if it had the whole record, and gives the node's numbers. The estimates
of each piece go into ``predictions.mcap`` (``/estimate/*``) as they come; what the end needs
is summed on the way (:class:`EstimateTracks`: the parameter and fit tracks decimated for
``estimation.png``, the fit warnings and the patient's r.m.s. for ``summary.json``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..core.estimator import Estimator, EstimatorConfig, fit_track
from ..core.estimator_kernel import (
    COL_DOF,
    COL_EXCITED,
    COL_NIS,
    COL_PARAM,
    COL_PARAM_RATIO,
    COL_PARAM_SD,
    COL_PATIENT_FROM_FILTER,
    N_EST_COLS,
    N_PARAM,
    PARAM_NAMES,
)
from ..core.pipeline import N_COLS, Predictions
from ..io import cdr, topics
from ..io.cdr import ImuBatch
from .estimation_settings import EstimationSettings
from .estimation_status import EstimationStatus, parameter_values, status
from .settings import Settings

#: The estimate topics as absolute names in predictions.mcap.
ESTIMATE_TOPICS = {f"/{t}": topics.ACCEL_TYPE for t in (topics.ESTIMATE_NPTS_ACCEL, topics.ESTIMATE_PATIENT_ACCEL)}
#: The low-rate topics, written once per STATUS_PERIOD_NS of floor time as the node's 1 Hz timer.
PARAMETERS_TOPIC = "/" + topics.ESTIMATE_PARAMETERS
STATUS_TOPICS = {PARAMETERS_TOPIC: topics.METRICS_TYPE, topics.DIAGNOSTICS: topics.DIAGNOSTICS_TYPE}
STATUS_PERIOD_NS = 1_000_000_000
#: summary.json keeps at most this many warning episodes (the rest are counted).
MAX_WARNINGS = 200
#: summary.json's interval: the estimate +- this many standard deviations (95 %, normal).
INTERVAL_Z = 1.96
#: Points kept of each track for estimation.png (between this and twice it).
TRACK_POINTS = 4000
#: Measured samples are pulled this far beyond a piece's last floor stamp [ns], so that every
#: floor row of the piece finds the measurements at and after it whatever the two rates.
PULL_AHEAD_NS = 1_000_000_000


@dataclass
class EstimateTracks:
    """The estimate rows reduced as they come, in memory bounded by :data:`TRACK_POINTS`.

    Parameters and their standard deviations are sampled every ``stride`` rows; the fit track
    (NIS per dof over the trailing window, and its upper bound) keeps each bin's largest value,
    so a warning between two samples still shows. The stride doubles when the points fill up.
    """

    config: EstimatorConfig
    capacity: int = TRACK_POINTS
    stride: int = 1
    rows_seen: int = 0
    t_ns: list[np.ndarray] = field(default_factory=list)
    value: list[np.ndarray] = field(default_factory=list)
    sd: list[np.ndarray] = field(default_factory=list)
    fit_per_dof: list[np.ndarray] = field(default_factory=list)
    fit_upper: list[np.ndarray] = field(default_factory=list)
    #: 1 where every row of the point's bin had the floor exciting the model (parameters learn).
    excited: list[np.ndarray] = field(default_factory=list)
    #: Rows of the last window, carried so the next piece's fit track starts with its history.
    _tail_t: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    _tail_nd: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    t_first_ns: int | None = None
    warned_rows: int = 0
    first_warn_ns: int | None = None
    #: Per parameter, the stamp from which it has been resolved without a break (None: not now).
    resolved_since_ns: list[int | None] = field(default_factory=lambda: [None] * N_PARAM)
    #: The stamp from which the patient estimate has been the filter's without a break.
    patient_since_ns: int | None = None
    # The estimated patient vertical acceleration's count, mean and sum of squared deviations
    # (Chan et al.'s pairwise update), for its r.m.s. with the mean removed.
    _n: int = 0
    _mean: float = 0.0
    _m2: float = 0.0

    def add(self, t: np.ndarray, rows: np.ndarray, patient_vertical_m_s2: np.ndarray) -> None:
        if t.size == 0:
            return
        if self.t_first_ns is None:
            self.t_first_ns = int(t[0])
        per, upper = self._fit(t, rows)
        warned = np.isfinite(per) & (per > upper)
        if warned.any() and self.first_warn_ns is None:
            self.first_warn_ns = int(t[np.argmax(warned)])
        self.warned_rows += int(np.count_nonzero(warned))
        resolved = (rows[:, COL_PARAM_RATIO] < self.config.resolved_variance_ratio) & np.array(
            [n in self.config.estimate for n in PARAM_NAMES])
        for i in range(N_PARAM):
            self.resolved_since_ns[i] = _since(t, resolved[:, i], self.resolved_since_ns[i])
        self.patient_since_ns = _since(t, rows[:, COL_PATIENT_FROM_FILTER] > 0.5, self.patient_since_ns)
        x = np.asarray(patient_vertical_m_s2, dtype=np.float64)
        n_b, mean_b = x.size, float(np.mean(x))
        m2_b = float(np.sum((x - mean_b) ** 2))
        n = self._n + n_b
        delta = mean_b - self._mean
        self._m2 += m2_b + delta * delta * self._n * n_b / n
        self._mean += delta * n_b / n
        self._n = n
        self._sample(t, rows, per, upper)
        while sum(a.size for a in self.t_ns) > 2 * self.capacity:
            self._halve()

    def _fit(self, t: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:func:`~npts_roll.core.estimator.fit_track` of the piece, its window's history prepended."""
        nd = rows[:, [COL_NIS, COL_DOF]]
        tt = np.concatenate([self._tail_t, t])
        both = np.concatenate([self._tail_nd, nd])
        pad = np.zeros((tt.size, COL_DOF + 1))
        pad[:, COL_NIS] = both[:, 0]
        pad[:, COL_DOF] = both[:, 1]
        per, upper = fit_track(tt, pad, self.config)
        keep = tt > tt[-1] - round(self.config.fit_window_s * 1e9) - 1
        self._tail_t, self._tail_nd = tt[keep], both[keep]
        n_old = tt.size - t.size
        return per[n_old:], upper[n_old:]

    def _sample(self, t: np.ndarray, rows: np.ndarray, per: np.ndarray, upper: np.ndarray) -> None:
        g = self.rows_seen + np.arange(t.size)
        self.rows_seen += t.size
        bins = g // self.stride
        starts = np.flatnonzero(np.concatenate([[True], bins[1:] != bins[:-1]]))
        fit_max = np.fmax.reduceat(per, starts)
        up = np.fmax.reduceat(upper, starts)
        exc = np.minimum.reduceat(rows[:, COL_EXCITED], starts)
        first = g[starts] % self.stride == 0  # a bin whose first row is in this piece
        if not first[0] and self.t_ns:  # the rest of the last piece's last bin
            self.fit_per_dof[-1][-1] = np.fmax(self.fit_per_dof[-1][-1], fit_max[0])
            self.fit_upper[-1][-1] = np.fmax(self.fit_upper[-1][-1], up[0])
            self.excited[-1][-1] = min(self.excited[-1][-1], exc[0])
        s = starts[first]
        self.t_ns.append(t[s])
        self.value.append(rows[s][:, COL_PARAM])
        self.sd.append(rows[s][:, COL_PARAM_SD])
        self.fit_per_dof.append(fit_max[first])
        self.fit_upper.append(up[first])
        self.excited.append(exc[first])

    def _halve(self) -> None:
        """Double the stride: keep the samples on the new grid, merge the fit bins pairwise."""
        t, v, sd, f, u, e = (np.concatenate(x) for x in (self.t_ns, self.value, self.sd, self.fit_per_dof,
                                                          self.fit_upper, self.excited))
        even = np.arange(0, t.size, 2)
        odd = np.minimum(even + 1, t.size - 1)
        self.stride *= 2
        self.t_ns, self.value, self.sd = [t[even]], [v[even]], [sd[even]]
        self.fit_per_dof = [np.fmax(f[even], f[odd])]
        self.fit_upper = [np.fmax(u[even], u[odd])]
        self.excited = [np.minimum(e[even], e[odd])]

    def arrays(self) -> dict[str, np.ndarray]:
        """The kept points as arrays: t_ns, value and sd (N, 4), fit_per_dof, fit_upper, excited."""
        if not self.t_ns:
            return {"t_ns": np.zeros(0, dtype=np.int64), "value": np.zeros((0, N_PARAM)), "sd": np.zeros((0, N_PARAM)),
                    "fit_per_dof": np.zeros(0), "fit_upper": np.zeros(0), "excited": np.zeros(0)}
        return {"t_ns": np.concatenate(self.t_ns), "value": np.concatenate(self.value), "sd": np.concatenate(self.sd),
                "fit_per_dof": np.concatenate(self.fit_per_dof), "fit_upper": np.concatenate(self.fit_upper),
                "excited": np.concatenate(self.excited)}

    @property
    def rows(self) -> int:
        return self.rows_seen

    @property
    def patient_vertical_rms_m_s2(self) -> float | None:
        return math.sqrt(self._m2 / self._n) if self._n else None


def _since(t: np.ndarray, flag: np.ndarray, since: int | None) -> int | None:
    """The stamp from which ``flag`` has held without a break, carried over a new piece."""
    if not flag[-1]:
        return None
    off = np.flatnonzero(~flag)
    if off.size:
        return int(t[off[-1] + 1])
    return since if since is not None else int(t[0])


@dataclass
class WarningLog:
    """The status's warnings as episodes (code, site, start and end in s of the record, first
    message), as the 1 Hz statuses show them; at most :data:`MAX_WARNINGS` kept."""

    t0_ns: int | None = None
    episodes: list[dict[str, Any]] = field(default_factory=list)
    dropped: int = 0
    _open: dict[tuple[str, str], dict[str, Any]] = field(default_factory=dict)

    def add(self, stamp_ns: int, st: EstimationStatus, t0_ns: int) -> None:
        """The status at ``stamp_ns``; times are kept from ``t0_ns`` (the record's first row)."""
        if self.t0_ns is None:
            self.t0_ns = t0_ns
        t_s = (stamp_ns - self.t0_ns) * 1e-9
        now = {(code, site): msg for code, site, msg in st.warnings}
        for key in list(self._open):
            if key not in now:
                del self._open[key]
        for key, msg in now.items():
            ep = self._open.get(key)
            if ep is None:
                ep = {"code": key[0], "site": key[1], "start_s": t_s, "end_s": t_s, "message": msg}
                if len(self.episodes) < MAX_WARNINGS:
                    self.episodes.append(ep)
                else:
                    self.dropped += 1
                self._open[key] = ep
            ep["end_s"] = t_s


@dataclass(frozen=True)
class EstimationResult:
    tracks: EstimateTracks
    estimator: Estimator
    warnings: WarningLog = field(default_factory=WarningLog)

    def summary(self) -> dict[str, Any]:
        """``summary.json``'s ``estimation``: final parameters, 95 % intervals, resolution, fit."""
        est = self.estimator
        fit = est.fit()
        tr = self.tracks
        params = {}
        t0 = tr.t_first_ns
        for i, p in enumerate(est.parameters()):
            since = tr.resolved_since_ns[i]
            params[p.name] = {**p.as_dict(), "interval_95": [p.value * math.exp(-INTERVAL_Z * p.sd / p.value),
                                                             p.value * math.exp(INTERVAL_Z * p.sd / p.value)],
                              "converged_s": None if since is None or t0 is None else (since - t0) * 1e-9}
        first_warn = None
        if tr.first_warn_ns is not None and tr.t_first_ns is not None:
            first_warn = (tr.first_warn_ns - tr.t_first_ns) * 1e-9
        return {
            "measure": list(est.config.measure),
            "estimated": list(est.config.estimate),
            "parameters": params,
            "fit": {"ok": fit.ok, "nis_per_dof": fit.nis_per_dof if fit.dof else None, "dof": fit.dof,
                    "bounds_per_dof": [fit.lower / fit.dof, fit.upper / fit.dof] if fit.dof else None,
                    "window_s": fit.window_s, "message": fit.message,
                    "warn_fraction": tr.warned_rows / tr.rows if tr.rows else 0.0,
                    "first_warn_s": first_warn},
            "measurements": est.counts,
            "measured_rejected": {site: {k: v for k, v in c.by_status.items() if v and k != "accepted"}
                                  for site, c in est.measured_counters.items()},
            "patient_vertical_rms_m_s2": tr.patient_vertical_rms_m_s2,
            "patient_from_filter_s": (None if tr.patient_since_ns is None or t0 is None
                                      else (tr.patient_since_ns - t0) * 1e-9),
            "patient_source": "filter" if est.patient_from_filter else "open loop",
            "numerical_restarts": est.counts["numerical_restarts"],
            "warnings": self.warnings.episodes,
            "warnings_dropped": self.warnings.dropped,
        }

    def columns(self) -> dict[str, float | bool]:
        """Final parameters as flat columns (batch tables): value, sd and resolved per parameter."""
        out: dict[str, float | bool] = {}
        for p in self.estimator.parameters():
            out[f"estimate.{p.name}"] = p.value
            out[f"estimate.{p.name}.sd"] = p.sd
            out[f"estimate.{p.name}.resolved"] = p.resolved
        out["estimate.fit_ok"] = self.estimator.fit().ok
        return out


class OfflineEstimation:
    """Pieces in, estimates out as they come (see the module docstring).

    ``sink``: an open bag writer for ``/estimate/*`` (none: the estimates are only reduced);
    ``keep_rows``: also keep every estimate row (:attr:`stamp_ns`, :attr:`rows`), for tests and
    short records, memory growing with the record.
    """

    def __init__(self, settings: Settings, *, sink: Any = None, npts_frame: str = topics.NPTS_FRAME,
                 patient_frame: str = topics.PATIENT_FRAME, keep_rows: bool = False) -> None:
        if settings.estimation is None:
            raise ValueError("settings without estimation.measure")
        self.settings: EstimationSettings = settings.estimation
        self.estimator = self.settings.make_estimator(settings.params, settings.integrator)
        cfg = self.estimator.config
        self.tracks = EstimateTracks(cfg)
        self._sink = sink
        self._frames = (npts_frame, patient_frame)
        if sink is not None:
            for topic, msgtype in {**ESTIMATE_TOPICS, **STATUS_TOPICS}.items():
                sink.add_topic(topic, msgtype)
        self.written = 0
        self.warnings = WarningLog()
        self._next_status_ns: int | None = None
        self._last_est_ns = -1
        self._param_names = topics.estimate_parameter_names(PARAM_NAMES)
        #: The node's name in the /diagnostics entries written (``<name>: estimation``).
        self.node_name = "npts_roll"
        self._offset_ns = round(cfg.stamp_offset_s * 1e9)
        self._pending: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
        self._sources: dict[str, Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
        self._keep = keep_rows
        self._t: list[np.ndarray] = []
        self._rows: list[np.ndarray] = []

    def attach_measured(self, site: str, pieces: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> None:
        """The IMU at ``site`` as (stamp_ns, acc, gyro) pieces in arrival order, sensor frame; pulled
        as the floor's pieces need them."""
        self._sources[site] = iter(pieces)
        self._pending[site] = []

    def push_measured(self, site: str, imu: ImuBatch) -> None:
        self.push_measured_arrays(site, imu.stamp_ns, imu.linear_acceleration, imu.angular_velocity)

    def push_measured_arrays(self, site: str, stamp_ns: np.ndarray, acc: np.ndarray, gyro: np.ndarray) -> None:
        """Measured samples now (a whole record, or a live-like interleaving)."""
        self.estimator.push_measured_batch(site, stamp_ns, acc, gyro)
        self._collect()

    def _pull(self, until_ns: int) -> None:
        """Push each attached IMU's samples, in arrival order, up to the first stamp past ``until_ns``."""
        for site, source in self._sources.items():
            pending = self._pending[site]
            while True:
                if not pending:
                    nxt = next(source, None)
                    if nxt is None:
                        break
                    pending.append(nxt)
                t, a, g = pending[0]
                past = np.flatnonzero(t + self._offset_ns > until_ns)
                cut = int(past[0]) if past.size else t.size
                if cut:
                    self.estimator.push_measured_batch(site, t[:cut], a[:cut], g[:cut])
                if cut < t.size:
                    pending[0] = (t[cut:], a[cut:], g[cut:])
                    break
                pending.pop(0)

    def push_predictions(self, pred: Predictions) -> int:
        """One piece of the pipeline's predictions; returns the estimate messages written.

        The piece runs through the filter in slices cut at each whole :data:`STATUS_PERIOD_NS` of
        floor time, and after each the parameters and the status are taken, as the node's 1 Hz
        timer takes them from the filter where it stands."""
        if not len(pred):
            return 0
        self._pull(int(np.max(pred.stamp_ns)) + PULL_AHEAD_NS)
        t = pred.stamp_ns
        if self._next_status_ns is None:
            self._next_status_ns = int(t[0]) + STATUS_PERIOD_NS
        n = 0
        start = 0
        while start < t.size:
            cut = int(np.searchsorted(t, self._next_status_ns, side="right"))
            cut = max(cut, start)
            if cut > start:
                self.estimator.push_floor(t[start:cut], pred.status[start:cut], pred.raw[start:cut])
                n += self._collect()
                start = cut
            if start < t.size or (cut == t.size and int(t[-1]) >= self._next_status_ns):
                n += self._status()
        return n

    def _status(self) -> int:
        """The parameters and the status now (stamped with the last estimate row), next period armed."""
        assert self._next_status_ns is not None
        while self._next_status_ns <= max(self._last_est_ns, self._next_status_ns - 1):
            self._next_status_ns += STATUS_PERIOD_NS
        if self._last_est_ns < 0:
            return 0
        stamp = self._last_est_ns
        st = status(self.estimator)
        self.warnings.add(stamp, st, self.tracks.t_first_ns if self.tracks.t_first_ns is not None else stamp)
        if self._sink is None:
            return 0
        self._sink.write_raw(PARAMETERS_TOPIC, stamp, parameters_message(
            stamp, self._frames[0], self._param_names, parameter_values(self.estimator)))
        self._sink.write_raw(topics.DIAGNOSTICS, stamp, diagnostics_message(stamp, f"{self.node_name}: "
                                                                         f"{topics.ESTIMATION_DIAGNOSTIC_SUFFIX}", st))
        self.written += 2
        return 2

    def _collect(self) -> int:
        t, rows = self.estimator.take()
        if not t.size:
            return 0
        pred = Predictions.from_rows(t, np.zeros(t.size, dtype=np.int8), rows[:, :N_COLS])
        self._last_est_ns = int(t[-1])
        self.tracks.add(t, rows, pred.patient_vertical_m_s2)
        if self._keep:
            self._t.append(t)
            self._rows.append(rows)
        if self._sink is None:
            return 0
        n = write_estimates(self._sink, pred, npts_frame=self._frames[0], patient_frame=self._frames[1])
        self.written += n
        return n

    def finish(self) -> EstimationResult:
        """Every measured sample still unread, then what waits; the result for the summary and plot."""
        for site, source in self._sources.items():
            for t, a, g in [*self._pending[site], *source]:
                self.estimator.push_measured_batch(site, t, a, g)
            self._pending[site] = []
        self.estimator.flush()
        self._collect()
        if self._next_status_ns is not None:
            self._status()  # the state at the end, as the last status
        return EstimationResult(self.tracks, self.estimator, self.warnings)

    @property
    def stamp_ns(self) -> np.ndarray:
        return np.concatenate(self._t) if self._t else np.zeros(0, dtype=np.int64)

    @property
    def rows(self) -> np.ndarray:
        return np.concatenate(self._rows) if self._rows else np.zeros((0, N_EST_COLS))


def measured_topic(settings: Settings, topic: str, present: Iterable[str]) -> str:
    """The record's topic of an ``estimation.measure`` entry; a topic the record lacks is refused."""
    name = "/" + topic
    if name not in set(present):
        from ..core.errors import BagError

        raise BagError(f"estimation.measure names {topic}, but the record has no sensor_msgs/Imu /{topic}")
    return name


def run(settings: Settings, bodies: dict[str, ImuBatch], pred: Predictions) -> OfflineEstimation:
    """The whole record at once, every row kept: every measured IMU of ``bodies`` (keyed
    ``/npts/imu``...), then the predictions. A measured topic the record lacks is refused: estimates
    without their measurement would be open-loop predictions under another name."""
    est = OfflineEstimation(settings, keep_rows=True)
    for site, topic in est.settings.topics.items():
        est.push_measured(site, bodies[measured_topic(settings, topic, bodies)])
    est.push_predictions(pred)
    est.finish()
    return est


def write_estimates(sink: Any, pred: Predictions, *, npts_frame: str, patient_frame: str) -> int:
    """One piece of estimates as ``/estimate/npts/accel`` and ``/estimate/patient/accel`` (topics added)."""
    from ..io.cdr_encode import pack_accel_stamped

    n = len(pred)
    zeros = np.zeros(n)
    sink.write_raw_batch("/" + topics.ESTIMATE_NPTS_ACCEL, pred.stamp_ns, pack_accel_stamped(
        pred.stamp_ns, npts_frame, np.column_stack([zeros, pred.npts_lateral_m_s2, pred.npts_vertical_m_s2]),
        np.column_stack([pred.npts_roll_acc_rad_s2, zeros, zeros])))
    sink.write_raw_batch("/" + topics.ESTIMATE_PATIENT_ACCEL, pred.stamp_ns, pack_accel_stamped(
        pred.stamp_ns, patient_frame, np.column_stack([zeros, pred.patient_lateral_m_s2, pred.patient_vertical_m_s2]),
        np.zeros((n, 3))))
    return 2 * n


def _stamp(stamp_ns: int) -> Any:
    store = cdr.jazzy_typestore()
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return store.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def parameters_message(stamp_ns: int, frame_id: str, names: list[str], values: list[float]) -> bytes:
    """``estimate/parameters`` as the node publishes it (JointState, positions only)."""
    store = cdr.jazzy_typestore()
    header = store.types["std_msgs/msg/Header"](stamp=_stamp(stamp_ns), frame_id=frame_id)
    msg = store.types[topics.METRICS_TYPE](header=header, name=list(names), position=np.asarray(values, dtype=np.float64),
                                           velocity=np.zeros(0), effort=np.zeros(0))
    return cdr.encode_message(msg, topics.METRICS_TYPE)


def diagnostics_message(stamp_ns: int, name: str, st: EstimationStatus) -> bytes:
    """``/diagnostics`` with the one estimation status, stamped with the floor time it describes."""
    store = cdr.jazzy_typestore()
    kv = store.types["diagnostic_msgs/msg/KeyValue"]
    entry = store.types["diagnostic_msgs/msg/DiagnosticStatus"](
        level=st.level, name=name, message=st.message, hardware_id="",
        values=[kv(key=k, value=v) for k, v in st.values.items()])
    header = store.types["std_msgs/msg/Header"](stamp=_stamp(stamp_ns), frame_id="")
    msg = store.types[topics.DIAGNOSTICS_TYPE](header=header, status=[entry])
    return cdr.encode_message(msg, topics.DIAGNOSTICS_TYPE)


def headline(result: EstimationResult) -> str:
    """One line for report.png's title: the estimated parameters against their priors and the fit."""
    parts = []
    for p in result.estimator.parameters():
        if p.estimated:
            state = "" if p.resolved else ", unresolved"
            parts.append(f"{p.name.split('_')[0]} {p.value / p.prior - 1:+.1%} of prior (+-{p.sd / p.value:.1%}{state})")
    fit = result.estimator.fit()
    verdict = "fits" if fit.ok else "NO LONGER FITS"
    return f"estimation: {'; '.join(parts)}; model {verdict}; tracks in estimation.png"


def plot_tracks(path: Path, result: EstimationResult, *, title: str) -> None:
    """``estimation.png``: each parameter's track against its prior (in % of it, the 95 % band
    shaded), grey where the floor did not excite the model (the parameters did not learn there),
    and the fit track against its bound with the first warning marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = result.tracks.arrays()
    t0 = result.tracks.t_first_ns
    t = (tr["t_ns"] - t0) * 1e-9 if t0 is not None else np.zeros(0)
    fig, axes = plt.subplots(len(PARAM_NAMES) + 1, 1, figsize=(9, 10.5), sharex=True)
    params = {p.name: p for p in result.estimator.parameters()}
    still = tr["excited"] < 0.5
    first_warn = result.summary()["fit"]["first_warn_s"]
    for i, name in enumerate(PARAM_NAMES):
        ax = axes[i]
        p = params[name]
        rel = 100.0 * (tr["value"][:, i] / p.prior - 1.0)
        band = 100.0 * INTERVAL_Z * tr["sd"][:, i] / p.prior
        ax.plot(t, rel, color="C0", lw=1.0, label="estimate")
        ax.fill_between(t, rel - band, rel + band, color="C0", alpha=0.2, label="95 %")
        ax.axhline(0.0, color="0.5", ls="--", lw=0.8, label=f"prior {p.prior:.4g}")
        if still.any():
            ax.fill_between(t, 0, 1, where=still, transform=ax.get_xaxis_transform(), color="0.85", step="mid",
                            label="no excitation: held")
        if first_warn is not None:
            ax.axvline(first_warn, color="C3", lw=0.8)
        state = "resolved" if p.resolved else ("unresolved" if p.estimated else "held at its prior")
        ax.set_ylabel(f"{name.split('_')[0]} [% of prior]")
        ax.set_title(f"{name}: {p.value:.4g} +- {p.sd:.2g} ({p.value / p.prior - 1:+.1%} of the prior; {state})",
                     fontsize=9, loc="left")
        ax.legend(fontsize=7, loc="upper right")
    ax = axes[-1]
    ax.plot(t, tr["fit_per_dof"], lw=1.0, label="NIS per dof over the window (largest per point)")
    ax.plot(t, tr["fit_upper"], color="C3", ls="--", lw=0.8, label="upper bound")
    if first_warn is not None:
        ax.axvline(first_warn, color="C3", lw=0.8, label=f"first warning {first_warn:.1f} s")
    ax.set_yscale("log")
    ax.set_ylabel("fit")
    ax.set_xlabel("time [s]")
    ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"{title}\n{headline(result)}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
