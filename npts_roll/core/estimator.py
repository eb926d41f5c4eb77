"""Online estimation: Eq. (25) driven by the floor IMU, corrected by IMUs on the NPTS and the patient.

A cubature Kalman filter (CKF) over the joint state::

    x = [ds, q2, dq3, sd, q2d, q3d, ln K, ln C, ln k, ln c]

The first six entries are the relative-form model state (:data:`npts_roll.core.model.RELATIVE_STATE_NAMES`)
with s and q3 taken from their static equilibrium, ``s = (M + m) g / 2K + ds`` and ``q3 = m g / k + dq3``:
a sigma point with a softer K is then not a body 3 mm out of its equilibrium, which would make
gravity, not the road, dominate the predicted spread. The last four are the natural logarithms of
the stiffness and damping parameters (SI: N/m, N s/m), random walks, so a parameter changes
relatively and stays positive.

Process model: the same compiled right-hand side and Runge-Kutta tableau the pipeline integrates
(:mod:`npts_roll.core.integrate`), driven by the pipeline's conditioned floor inputs, linearly
interpolated between floor samples. Measurements: a second IMU's specific force and roll rate,
conditioned by the same kernel as the floor IMU (:mod:`npts_roll.core.conditioning`: mounting,
FLU/FRD, leaky roll, tilt compensation, the same 0.05 Hz bias removal, which keeps measurement and
prediction filtered alike), as the point's lateral and vertical accelerations in the horizontal
frame and the body's roll rate. Each measurement is applied at its own stamp: the filter is
stepped to it between two floor samples (inputs interpolated), updated, and stepped on.

Why a cubature filter: joint state and parameter estimation is nonlinear even for a linear
plant (the parameters multiply the states), and the EKF's first-order linearization of it is
known to bias and even diverge as a parameter estimator (Ljung 1979). The third-degree spherical-
radial cubature rule propagates 2n equally weighted points (no tuning constants, weights always
positive, hence a covariance that stays positive definite where the scaled unscented transform
with n = 10 needs a negative centre weight); it is the unscented filter with alpha = 1, beta = 0,
kappa = 0. The cost is 20 propagations of the model per floor sample, each one RK4 step at 1 kHz:
tens of microseconds compiled (``bench/bench_estimator.py``).

Honest uncertainty: each parameter's variance is held at or below its prior variance, and a
parameter is *resolved* only when its posterior variance has fallen below
``resolved_variance_ratio`` of the prior variance. Without excitation (a parked vehicle), or for
the mattress parameters k and c from an NPTS IMU alone (the patient is 1 % of the mass), the
measurements carry almost no information about it, the gain stays near zero, the estimate stays
at its prior and says ``resolved: False``.

Guards, each because a joint filter that may move its parameters on anything will: the
parameters learn only while the floor's heave or roll rate exceeds ``min_excitation`` times its
IMU's noise (a parked vehicle's floor noise is no excitation, and read as motion the NPTS failed
to follow it would soften K); one update moves a log parameter by at most ``MAX_PARAM_STEP``
(the first seconds, when a 30 % prior meets a well-excited record, ask for more than the sigma
points explored); the log parameters stay within ``PARAM_BOX_SD`` prior deviations of the prior;
an update whose NIS passes ``GATE_NIS`` per component (a knock, a glitch) is skipped and counted.
The covariance update is written for the gain actually used (Joseph's form reduced to
P - G Pxy^T - Pxy G^T + G S G^T), which keeps it exact for a shortened step and for the zero rows
of parameters that do not learn in an interval (no excitation). A parameter not in
``estimate`` is held exactly at its prior (zero variance in the filter, its prior standard
deviation reported): carried as a Schmidt consider parameter through the cubature points, a 30 %
prior spreads them to x0.39 and x2.6 of the value, and the state mean becomes an average of
responses at resonances that far apart, which attenuates the patient's estimate (see
``EstimatorConfig.estimate``).

Fit diagnostic: the normalized innovation squared (NIS) ``nu^T S^-1 nu`` of every update, summed
over a window, is chi-square with (window updates x measurement dimension) degrees of freedom
when the model explains the measurements (Bar-Shalom, Li, Kirubarajan 2001, Sec. 5.4); the
two-sided bounds of that distribution are reported beside it, and the fit is flagged when the
window's NIS leaves the upper bound.

References
----------
I. Arasaratnam, S. Haykin, "Cubature Kalman Filters", IEEE Trans. Automatic Control 54(6),
1254-1269, 2009 (the cubature rule, Sec. IV, and the filter, Appendix).
E. A. Wan, R. van der Merwe, "The unscented Kalman filter for nonlinear estimation", IEEE AS-SPCC
2000 (joint state and parameter estimation with sigma-point filters, random-walk parameters).
L. Ljung, "Asymptotic behavior of the extended Kalman filter as a parameter estimator for linear
systems", IEEE Trans. Automatic Control 24(1), 36-50, 1979.
Y. Bar-Shalom, X. R. Li, T. Kirubarajan, *Estimation with Applications to Tracking and
Navigation*, Wiley, 2001, Sec. 5.4 (filter consistency, NIS tests).
R. Labbe, filterpy (``filterpy.kalman.UnscentedKalmanFilter``): the predict/update shape.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .conditioning import ACCEPTED, ANSWERED, CS_SIZE, STATUS_NAMES, ConditioningConfig
from .errors import ParameterError
from .estimator_config import EstimatorConfig, FitStatus, ParameterEstimate, chi2_bounds
from .estimator_kernel import (
    COL_DOF,
    COL_EXCITED,
    COL_NIS,
    COL_PARAM,
    COL_PARAM_RATIO,
    COL_PARAM_SD,
    COL_PATIENT_FROM_FILTER,
    COL_PATIENT_Y,
    ES_AT_RESTART,
    ES_GATED,
    ES_LAST_NS,
    ES_LATE,
    ES_RESTARTS,
    ES_S_GATED,
    ES_S_LAST_NS,
    ES_S_LATE,
    ES_S_UPDATES,
    ES_SITE,
    ES_SITE_SIZE,
    ES_SIZE,
    ES_STARTED,
    ES_UPDATES,
    MEAS_NAMES,
    MON_PP,
    MON_SIZE,
    MON_YP,
    MON_YY,
    N_EST_COLS,
    N_PARAM,
    N_X,
    N_Y,
    PARAM_NAMES,
    SITES,
    STATE_NAMES,
    condition_measured,
    run,
)
from .integrate import TABLEAUX, IntegratorConfig
from .params import RollParams
from .pipeline import COL_W, N_COLS

#: Window over which :meth:`Estimator.blind` compares the counters [s] (a WARN within 5 s needs
#: the window plus a 1 Hz status period to be under 5 s).
BLIND_WINDOW_S = 2.0
BLIND_WINDOW_NS = round(BLIND_WINDOW_S * 1e9)
BLIND_SNAPSHOT_NS = 250_000_000
#: Fewer usable measurements per second than this cannot follow the NPTS modes (1.5-15 Hz).
MIN_UPDATE_RATE_HZ = 20.0
#: A roll-rate correlation below this says the IMU is mounted reversed.
REVERSED_CORRELATION = -0.5


@dataclass(frozen=True)
class BlindReason:
    """One reason the filter cannot see through a measured IMU (site empty: the filter's own)."""

    site: str
    code: str
    message: str


@dataclass
class MeasuredCounters:
    by_status: dict[str, int] = field(default_factory=lambda: dict.fromkeys(STATUS_NAMES, 0))

    def add(self, status: np.ndarray) -> None:
        counts = np.bincount(status.astype(np.int64), minlength=len(STATUS_NAMES))
        for code, name in enumerate(STATUS_NAMES):
            self.by_status[name] += int(counts[code])


class Estimator:
    """Floor rows from the :class:`~npts_roll.core.pipeline.Pipeline` and measured IMU samples in,
    estimates out (filterpy's push/update shape: the object mutates its own state).

    * :meth:`push_measured` (or :meth:`push_measured_batch`) for the measured IMUs' samples,
      conditioned at once and queued by their aligned stamp;
    * :meth:`push_floor` with the pipeline's answered rows; floor rows wait (at most
      ``max_delay_s``) until every measured IMU has reached their stamp, then run through the
      filter, so a measurement is applied at its own time whatever order the two streams arrive in;
    * :meth:`take` returns the estimate rows produced since the last call (:data:`N_EST_COLS`
      columns, the pipeline's layout first); :meth:`flush` runs what waits, at the end of a record.
    """

    def __init__(
        self,
        params: RollParams | None = None,
        config: EstimatorConfig | None = None,
        *,
        integrator: IntegratorConfig | None = None,
        conditioning: dict[str, ConditioningConfig] | None = None,
    ) -> None:
        self.params = params or RollParams()
        self.config = config or EstimatorConfig()
        self.integrator = integrator or IntegratorConfig()
        cond = conditioning or {}
        unknown = set(cond) - set(SITES)
        if unknown:
            raise ParameterError(f"conditioning for unknown site(s) {sorted(unknown)}; sites: {', '.join(SITES)}")
        self.conditioning = {site: cond.get(site, ConditioningConfig()) for site in self.config.measure}
        cfg = self.config
        self._p = self.params.as_array()
        self._tab = TABLEAUX[self.integrator.scheme]
        self._prior = np.array([getattr(self.params, n) for n in PARAM_NAMES])
        self._prior_var = np.full(N_PARAM, cfg.prior_rel_sd**2)
        # Process noise per second: floor input noise over a nominal 1 kHz sample, the model's
        # unmodelled acceleration, and the parameters' random walk.
        fs_nominal = 1.0 / self.integrator.dt_s
        big_m, small_m, r, d, ix = (self.params.M_kg, self.params.m_kg, self.params.r_m, self.params.d_m,
                                    self.params.Ix_kg_m2)
        inertia = ix + big_m * r * r + small_m * self.params.h_m ** 2
        roll_acc_sd = (2.0 * self.params.C_ns_per_m * d * d * cfg.floor_gyro_noise_rad_s
                       + ix * cfg.floor_accel_noise_m_s2 / r) / inertia
        q_model = cfg.model_accel_m_s2_per_sqrt_hz ** 2
        self._q_rate = np.zeros(N_X)
        self._q_rate[3] = cfg.floor_accel_noise_m_s2 ** 2 / fs_nominal + q_model
        self._q_rate[4] = roll_acc_sd ** 2 / fs_nominal + q_model / (r * r)
        self._q_rate[5] = q_model
        self._estimated = np.array([n in cfg.estimate for n in PARAM_NAMES], dtype=np.bool_)
        self._q_rate[6:] = np.where(self._estimated, cfg.walk_rel_per_sqrt_s ** 2, 0.0)
        #: The estimated mattress parameters the patient estimate waits for (resolved).
        self.patient_gate = tuple(n for n in ("k_n_per_m", "c_ns_per_m") if n in cfg.estimate)
        self._gate_idx = np.array([PARAM_NAMES.index(n) for n in self.patient_gate], dtype=np.int64)
        self._gate_ratio = cfg.resolved_variance_ratio
        self._gate_cols = [COL_PARAM_RATIO.start + int(i) for i in self._gate_idx]
        #: Whether the last estimate row's patient outputs were the filter's.
        self.patient_from_filter = not self.patient_gate
        self._r_var = np.zeros((len(SITES), N_Y))
        self._r_var[:, 0:2] = cfg.accel_noise_m_s2 ** 2
        # The predicted lateral acceleration carries the floor's sway sample itself (_measure).
        self._r_var[:, 0] += cfg.floor_accel_noise_m_s2 ** 2
        self._r_var[:, 2] = cfg.gyro_noise_rad_s ** 2
        self._init_sd = np.array([1e-4, 1e-4, 1e-4, 1e-3, 1e-3, 1e-3])
        self._offset_ns = round(cfg.stamp_offset_s * 1e9)
        self._max_delay_ns = round(cfg.max_delay_s * 1e9)
        self._es = np.zeros(ES_SIZE, dtype=np.int64)
        self._mon = np.zeros((len(SITES), MON_SIZE))
        # Blindness: snapshots (floor stamp, kernel counters) every
        # BLIND_SNAPSHOT_S of floor time, compared over BLIND_WINDOW_S (:meth:`blind`).
        self._snaps: deque[tuple[int, np.ndarray]] = deque()
        self._excited = False
        self._first_ns = -1
        self._exc = np.zeros(2)
        self._exc_threshold = np.array([(cfg.min_excitation * cfg.floor_accel_noise_m_s2) ** 2,
                                        (cfg.min_excitation * cfg.floor_gyro_noise_rad_s) ** 2])
        self._z = np.zeros(N_X)
        self._z[6:] = np.log(self._prior)
        self._cov = np.zeros((N_X, N_X))
        # A parameter held at its prior is held exactly: zero variance in the filter (its prior
        # standard deviation is still what it reports). Spread over the cubature points, a 30 %
        # prior puts them at x0.39 and x2.6 of k, and the filter's patient state becomes the
        # average of responses at resonances that far apart: with the true k and c as priors
        # that average had a Wk a_w 9 % below the recorded patient's and 15 times the open-loop
        # error (bench/bench_estimator.py). Schmidt's linear consider filter propagates the
        # mean at the prior value; only the sigma-point propagation made it a mixture.
        self._cov[6:, 6:] = np.diag(self._prior_var * self._estimated)
        self._w = np.zeros(6)
        self._sites = {site: i for i, site in enumerate(SITES)}
        self._rot = {site: c.sensor_to_sae() for site, c in self.conditioning.items()}
        self._ccfg = {site: c.as_array() for site, c in self.conditioning.items()}
        self._mstate = {site: np.zeros(2, dtype=np.int64) for site in self.config.measure}
        self._cs = {site: np.zeros(CS_SIZE) for site in self.config.measure}
        #: Latest aligned stamp seen from each measured IMU (ns), -1 before its first sample.
        self._site_last_ns = dict.fromkeys(self.config.measure, -1)
        #: update_rate_hz: the interval between updates [ns] (0: every sample) and, per IMU, the
        #: aligned stamp from which its next sample updates the filter.
        self._update_ns = round(1e9 / cfg.update_rate_hz) if cfg.update_rate_hz > 0 else 0
        self._next_update_ns = dict.fromkeys(self.config.measure, -(2**62))
        self.measured_counters = {site: MeasuredCounters() for site in self.config.measure}
        # Queues: floor rows (stamp, status, inputs and the open loop's patient outputs) and
        # conditioned measurements (stamp, site, y).
        self._fl: deque[tuple[int, int, np.ndarray]] = deque()
        self._ms: list[tuple[int, int, np.ndarray]] = []
        self._ms_sorted = True
        self._ln_prior = np.log(self._prior)
        self._window_ns = round(cfg.fit_window_s * 1e9)
        self._out: list[np.ndarray] = []
        self._out_t: list[np.ndarray] = []
        self._ready = 0  # rows in _out
        # Fit window: (stamp, nis, dof) per floor row with updates.
        self._fit: deque[tuple[int, float, float]] = deque()
        self._fit_nis = 0.0
        self._fit_dof = 0.0
        self._last_ns = -1
        self._one = (np.zeros(1, dtype=np.int64), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1, dtype=np.int8),
                     np.zeros((1, N_Y)))

    # --- input ---------------------------------------------------------------------------------

    def push_measured(self, site: str, stamp_ns: int, linear_acceleration: np.ndarray | tuple[float, ...],
                      angular_velocity: np.ndarray | tuple[float, ...]) -> int:
        """One sample of the IMU at ``site``; returns its status code (conditioning.STATUS_NAMES)."""
        t, a, g, st, y = self._one
        t[0] = stamp_ns
        a[0] = linear_acceleration
        g[0] = angular_velocity
        self._condition(site, t, a, g, st, y)
        return int(st[0])

    def last_conditioned(self) -> np.ndarray:
        """The conditioned (lateral, vertical, roll rate) of the last :meth:`push_measured` sample
        (horizontal frame, SAE, as the floor's inputs), valid where its status was ACCEPTED."""
        return self._one[4][0]

    def push_measured_batch(self, site: str, stamp_ns: np.ndarray, linear_acceleration: np.ndarray,
                            angular_velocity: np.ndarray) -> np.ndarray:
        """Many samples of the IMU at ``site`` in arrival order; returns their status codes."""
        t = np.ascontiguousarray(stamp_ns, dtype=np.int64)
        n = t.shape[0]
        a = np.ascontiguousarray(linear_acceleration, dtype=np.float64).reshape(n, 3)
        g = np.ascontiguousarray(angular_velocity, dtype=np.float64).reshape(n, 3)
        st = np.zeros(n, dtype=np.int8)
        y = np.zeros((n, N_Y))
        self._condition(site, t, a, g, st, y)
        return st

    def _condition(self, site: str, t: np.ndarray, a: np.ndarray, g: np.ndarray, st: np.ndarray, y: np.ndarray) -> None:
        if site not in self._mstate:
            raise ParameterError(f"{site!r} is not measured; estimation measures {', '.join(self.config.measure)}")
        condition_measured(t, a, g, self._rot[site], self._ccfg[site], self._mstate[site], self._cs[site], st, y)
        idx = self._sites[site]
        if st.shape[0] == 1:  # the live path: no array machinery for one sample
            code = int(st[0])
            self.measured_counters[site].by_status[STATUS_NAMES[code]] += 1
            if code != ACCEPTED:
                return
            aligned_ns = int(t[0]) + self._offset_ns
            if self._due(site, aligned_ns):
                self._push_ms(aligned_ns, idx, y[0].copy())
            if aligned_ns > self._site_last_ns[site]:
                self._site_last_ns[site] = aligned_ns
            return
        self.measured_counters[site].add(st)
        ok = np.flatnonzero(st == ACCEPTED)
        if ok.size == 0:
            return
        aligned = t[ok] + self._offset_ns
        for s, i in zip(aligned.tolist(), ok.tolist(), strict=True):
            if self._due(site, s):
                self._push_ms(s, idx, y[i].copy())
        self._site_last_ns[site] = max(self._site_last_ns[site], int(aligned.max()))

    def _due(self, site: str, aligned_ns: int) -> bool:
        """Whether this sample updates the filter (``update_rate_hz``)."""
        if not self._update_ns:
            return True
        if aligned_ns < self._next_update_ns[site]:
            return False
        # The next slot on a grid from this sample: a late or missing sample shifts the grid
        # instead of letting two updates follow each other.
        self._next_update_ns[site] = aligned_ns + self._update_ns - self._update_ns // 10
        return True

    def _push_ms(self, stamp_ns: int, site: int, y: np.ndarray) -> None:
        if self._ms and stamp_ns < self._ms[-1][0]:
            self._ms_sorted = False
        self._ms.append((stamp_ns, site, y))

    def push_floor(self, stamp_ns: np.ndarray, status: np.ndarray, rows: np.ndarray) -> int:
        """The pipeline's answered rows (``Predictions.stamp_ns``, ``.status``, ``.raw``); returns
        how many estimate rows are ready (:meth:`take`)."""
        stamps = np.asarray(stamp_ns, dtype=np.int64).reshape(-1)
        codes = np.asarray(status).reshape(-1)
        r = np.asarray(rows, dtype=np.float64).reshape(-1, N_COLS)
        # The inputs and, beside them, the open loop's patient outputs (the patient gate).
        w = np.concatenate([r[:, COL_W], r[:, COL_PATIENT_Y]], axis=1)
        if stamps.shape[0] == 1 and codes.shape[0] == 1 and w.shape[0] == 1:  # the live path: a row per call
            self._push_row(int(stamps[0]), int(codes[0]), w[0])
        else:
            for s, c, wi in zip(stamps.tolist(), codes.tolist(), w, strict=True):
                self._push_row(s, c, wi)
        self._drain(final=False)
        return self._ready

    def _push_row(self, stamp_ns: int, code: int, w: np.ndarray) -> None:
        if code in ANSWERED:
            self._fl.append((stamp_ns, code, w))
            if stamp_ns > self._last_ns:
                self._last_ns = stamp_ns

    def flush(self) -> int:
        """Run every waiting floor row (end of a record); returns the rows ready."""
        self._drain(final=True)
        return self._ready

    def _drain(self, *, final: bool) -> None:
        if not self._fl:
            return
        if final:
            limit = self._fl[-1][0]
        else:
            watermark = min(self._site_last_ns.values())
            limit = max(watermark, self._last_ns - self._max_delay_ns)
        fl = self._fl
        if fl[0][0] > limit:
            return
        if len(fl) == 1 or fl[1][0] > limit:  # one row: the live path (the same arrays, built directly)
            n = 1
            s0, c0, w0 = fl.popleft()
            last = s0
            fl_t = np.array((s0,), dtype=np.int64)
            fl_s = np.array((c0,), dtype=np.int8)
            fl_w = w0.reshape(1, 6)
        else:
            n = 0
            for s, _, _ in fl:
                if s > limit:
                    break
                n += 1
            rows = [fl.popleft() for _ in range(n)]
            fl_t = np.array([r[0] for r in rows], dtype=np.int64)
            fl_s = np.array([r[1] for r in rows], dtype=np.int8)
            fl_w = np.array([r[2] for r in rows], dtype=np.float64).reshape(n, 6)
            last = int(fl_t[-1])
        if not self._ms_sorted:
            self._ms.sort(key=lambda m: m[0])
            self._ms_sorted = True
        m_use = 0
        while m_use < len(self._ms) and self._ms[m_use][0] <= last:
            m_use += 1
        ms = self._ms[:m_use]
        if m_use == 1:
            ms_t = np.array((ms[0][0],), dtype=np.int64)
            ms_site = np.array((ms[0][1],), dtype=np.int64)
            ms_y = ms[0][2].reshape(1, N_Y).astype(np.float64)
        else:
            ms_t = np.array([m[0] for m in ms], dtype=np.int64)
            ms_site = np.array([m[1] for m in ms], dtype=np.int64)
            ms_y = np.array([m[2] for m in ms], dtype=np.float64).reshape(m_use, N_Y)
        before_ns = int(self._es[ES_LAST_NS]) if self._es[ES_STARTED] else int(fl_t[0])
        if not self._snaps or before_ns - self._snaps[-1][0] >= BLIND_SNAPSHOT_NS:
            # The counters as the filter stands before this block: a block longer than the window
            # (a whole record at once) still has a start to compare with.
            self._snaps.append((before_ns, self._es.copy()))
        est = np.zeros((n, N_EST_COLS))
        nis = np.full(m_use, np.nan)
        a, b, c = self._tab
        fl_open = fl_w[:, 4:]
        fl_w = np.ascontiguousarray(fl_w[:, :4])
        used = run(fl_t, fl_s, fl_w, ms_t, ms_site, ms_y, self._p, self._q_rate, self._prior_var, self._r_var,
                   self._init_sd, self._ln_prior, self._estimated, self._exc_threshold, self.integrator.dt_s,
                   a, b, c, self._es, self._exc, self._z, self._cov, self._w, self._mon, est, nis)
        del self._ms[:used]
        if self._gate_idx.size and n == 1:  # the live path: the same test on one row's scalars
            row = est[0]
            one = all(row[self._gate_cols[i]] < self._gate_ratio for i in range(len(self._gate_cols)))
            row[COL_PATIENT_FROM_FILTER] = 1.0 if one else 0.0
            if not one:
                row[COL_PATIENT_Y] = fl_open[0]
            self.patient_from_filter = one
        elif self._gate_idx.size:
            ok = np.all(est[:, COL_PARAM_RATIO][:, self._gate_idx] < self._gate_ratio, axis=1)
            est[:, COL_PATIENT_FROM_FILTER] = ok
            if not ok.all():
                est[~ok, COL_PATIENT_Y] = fl_open[~ok]
            self.patient_from_filter = bool(ok[-1])
        else:
            est[:, COL_PATIENT_FROM_FILTER] = 1.0
        self._excited = bool(est[-1, COL_EXCITED])
        if self._first_ns < 0:
            self._first_ns = int(fl_t[0])
        if not self._snaps or last - self._snaps[-1][0] >= BLIND_SNAPSHOT_NS:
            self._snaps.append((last, self._es.copy()))
            while len(self._snaps) > 2 and self._snaps[1][0] <= last - BLIND_WINDOW_NS:
                self._snaps.popleft()
        self._out.append(est)
        self._out_t.append(fl_t)
        self._ready += n
        self._window(fl_t, est, last)

    def _window(self, fl_t: np.ndarray, est: np.ndarray, last_ns: int) -> None:
        # One row (the live path): its numbers as they are, without three tolist() copies.
        rows = (((last_ns, float(est[0, COL_NIS]), float(est[0, COL_DOF])),) if fl_t.shape[0] == 1
                else zip(fl_t.tolist(), est[:, COL_NIS].tolist(), est[:, COL_DOF].tolist(), strict=True))
        for s, v, d in rows:
            if d > 0:
                self._fit.append((s, v, d))
                self._fit_nis += v
                self._fit_dof += d
        horizon = last_ns - self._window_ns
        while self._fit and self._fit[0][0] <= horizon:
            _, v, d = self._fit.popleft()
            self._fit_nis -= v
            self._fit_dof -= d
        if not self._fit:
            self._fit_nis = self._fit_dof = 0.0

    # --- output --------------------------------------------------------------------------------

    def take(self) -> tuple[np.ndarray, np.ndarray]:
        """(stamps (N,), estimate rows (N, N_EST_COLS)) produced since the last call."""
        if not self._out:
            return np.zeros(0, dtype=np.int64), np.zeros((0, N_EST_COLS))
        if len(self._out) == 1:  # the live path: the one block as it is
            t, est = self._out_t[0], self._out[0]
        else:
            t = np.concatenate(self._out_t)
            est = np.concatenate(self._out)
        self._out.clear()
        self._out_t.clear()
        self._ready = 0
        return t, est

    @property
    def started(self) -> bool:
        return bool(self._es[ES_STARTED])

    @property
    def counts(self) -> dict[str, int]:
        """Measurements applied, gated out as outliers, dropped as late, and not used because the
        model (re)started at or after them."""
        return {"updates": int(self._es[ES_UPDATES]), "gated": int(self._es[ES_GATED]), "late": int(self._es[ES_LATE]),
                "at_restart": int(self._es[ES_AT_RESTART]), "numerical_restarts": int(self._es[ES_RESTARTS]),
                "waiting_floor_rows": len(self._fl), "waiting_measurements": len(self._ms)}

    def roll_rate_correlation(self, site: str) -> float:
        """Correlation of the measured and the predicted roll rate at ``site`` over the last
        seconds (NaN before any update): near +1 when the IMU is mounted as configured, near -1
        when it reads the roll reversed (mounted 180 deg off in yaw)."""
        m = self._mon[self._sites[site]]
        den = math.sqrt(m[MON_PP] * m[MON_YY])
        return float(m[MON_YP] / den) if den > 0 else math.nan

    def blind(self) -> list[BlindReason]:
        """Why the filter cannot see through a measured IMU now, per site (empty: it sees).

        Compared over the last :data:`BLIND_WINDOW_S` of floor time: an IMU silent (no accepted
        sample for that long, whatever the floor does); and, while the floor excites the model,
        its samples gated out as outliers, read reversed (the orientation monitor), late (its
        stamps behind the floor's by more than ``max_delay_s``), or too few to use (below
        :data:`MIN_UPDATE_RATE_HZ`). The numerical restarts in the window are a reason too.
        """
        if self._first_ns < 0 or not self._snaps:
            return []
        now = self._last_ns
        old_t, old_es = self._snaps[0]
        span_s = (now - old_t) * 1e-9
        out: list[BlindReason] = []
        restarts = int(self._es[ES_RESTARTS] - old_es[ES_RESTARTS])
        if restarts:
            out.append(BlindReason("", "numerical_restart",
                                   f"{restarts} numerical restarts in the last {span_s:.1f} s (the covariance lost "
                                   "positive definiteness; the states restarted at equilibrium)"))
        if (now - self._first_ns) < BLIND_WINDOW_NS:
            return out
        for site in self.config.measure:
            base = ES_SITE + ES_SITE_SIZE * self._sites[site]
            name = f"{site} IMU"
            d = self._es[base:base + ES_SITE_SIZE] - old_es[base:base + ES_SITE_SIZE]
            upd, gated, late = int(d[ES_S_UPDATES]), int(d[ES_S_GATED]), int(d[ES_S_LATE])
            seen = upd + gated + late
            if seen == 0:  # nothing of this IMU reached the filter in the window
                reached = int(self._es[base + ES_S_LAST_NS])
                silent_s = (now - reached if reached > 0 else now - self._first_ns) * 1e-9
                ahead_s = (self._site_last_ns[site] - now) * 1e-9
                rejected = {k: v for k, v in self.measured_counters[site].by_status.items() if v and k != "accepted"}
                why = f" (rejected: {', '.join(f'{k} {v}' for k, v in rejected.items())})" if rejected else ""
                if ahead_s > BLIND_WINDOW_S:
                    out.append(BlindReason(site, "ahead", f"the {name}'s stamps run {ahead_s:.1f} s ahead of the "
                                           "floor's: its samples wait for a floor time that has not come; set "
                                           "estimation.stamp_offset_s"))
                else:
                    out.append(BlindReason(site, "silent", f"no usable sample from the {name} for {silent_s:.1f} s"
                                           f"{why}: the estimates are the model's without it"))
                continue
            if not self._excited:
                continue
            rho = self.roll_rate_correlation(site)
            if rho < REVERSED_CORRELATION:
                out.append(BlindReason(site, "reversed",
                                       f"the {name} reads the roll rate reversed (correlation {rho:+.2f} with the "
                                       f"model's): mounted 180 deg off in yaw? set estimation.{site}_imu.mount_*"))
            if gated and gated >= upd:
                out.append(BlindReason(site, "gated", f"{gated} of {upd + gated} {name} updates in the last "
                                       f"{span_s:.1f} s gated out as outliers: it disagrees with the model far "
                                       "beyond its noise (mounting, frame, units?)"))
            if late and late >= upd:
                out.append(BlindReason(site, "late", f"{late} of {seen} {name} samples in the last {span_s:.1f} s "
                                       "came after the filter had passed their stamps: its stamps are behind the "
                                       f"floor's by more than estimation.max_delay_s ({self.config.max_delay_s:g} s); "
                                       "set estimation.stamp_offset_s"))
            rate = seen / span_s if span_s > 0 else 0.0
            # update_rate_hz thins the updates on purpose: below it, not below the modes' need.
            need = min(MIN_UPDATE_RATE_HZ, 0.5 * self.config.update_rate_hz) if self._update_ns else MIN_UPDATE_RATE_HZ
            if rate < need and not late:
                out.append(BlindReason(site, "rate", f"the {name} gives {rate:.1f} usable samples/s, below the "
                                       f"{need:g} the model's modes need"))
        return out

    def parameters(self) -> list[ParameterEstimate]:
        """The current estimates with standard deviations, and whether each is resolved."""
        out = []
        for i, name in enumerate(PARAM_NAMES):
            # Held at its prior: no variance in the filter, its prior's reported.
            var = float(max(self._cov[6 + i, 6 + i], 0.0)) if self._estimated[i] else float(self._prior_var[i])
            value = float(math.exp(self._z[6 + i]))
            ratio = var / float(self._prior_var[i])
            out.append(ParameterEstimate(
                name=name, value=value, sd=value * math.sqrt(var), prior=float(self._prior[i]),
                prior_sd=float(self._prior[i]) * self.config.prior_rel_sd, variance_ratio=ratio,
                resolved=bool(self._estimated[i]) and ratio < self.config.resolved_variance_ratio,
                estimated=bool(self._estimated[i])))
        return out

    def fit(self) -> FitStatus:
        """NIS over the last ``fit_window_s`` of updates, with its chi-square bounds."""
        dof = round(self._fit_dof)
        lo, hi = chi2_bounds(dof, self.config.fit_tail)
        return FitStatus(nis=float(self._fit_nis) if dof else 0.0, dof=dof, lower=lo, upper=hi,
                         window_s=self.config.fit_window_s)


def resolved_mask(variance_ratio: np.ndarray, config: EstimatorConfig) -> np.ndarray:
    """Resolved flags from estimate rows' variance ratios (``COL_PARAM_RATIO``), per PARAM_NAMES."""
    estimated = np.array([n in config.estimate for n in PARAM_NAMES])
    return (np.asarray(variance_ratio) < config.resolved_variance_ratio) & estimated


def fit_track(stamp_ns: np.ndarray, est: np.ndarray, config: EstimatorConfig) -> tuple[np.ndarray, np.ndarray]:
    """The fit diagnostic at every estimate row, offline: (NIS per dof over the trailing window,
    its upper bound per dof). NaN where the window holds no update."""
    t = np.asarray(stamp_ns, dtype=np.int64)
    nis_c = np.concatenate([[0.0], np.cumsum(est[:, COL_NIS])])
    dof_c = np.concatenate([[0.0], np.cumsum(est[:, COL_DOF])])
    start = np.searchsorted(t, t - round(config.fit_window_s * 1e9), side="right")
    nis = nis_c[1:] - nis_c[start]
    dof = dof_c[1:] - dof_c[start]
    from scipy.stats import chi2

    with np.errstate(invalid="ignore", divide="ignore"):
        per = np.where(dof > 0, nis / dof, np.nan)
        upper = np.where(dof > 0, chi2.isf(config.fit_tail, np.maximum(dof, 1)) / np.maximum(dof, 1), np.nan)
    return per, upper


__all__ = [
    "COL_DOF",
    "COL_EXCITED",
    "COL_NIS",
    "COL_PARAM",
    "COL_PARAM_RATIO",
    "COL_PARAM_SD",
    "COL_PATIENT_FROM_FILTER",
    "MEAS_NAMES",
    "N_EST_COLS",
    "PARAM_NAMES",
    "SITES",
    "STATE_NAMES",
    "BlindReason",
    "Estimator",
    "EstimatorConfig",
    "FitStatus",
    "ParameterEstimate",
    "fit_track",
]
