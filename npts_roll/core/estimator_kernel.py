"""The compiled kernel of the online estimator (:mod:`npts_roll.core.estimator`): a cubature Kalman
filter over Eq. (25) with K, C, k, c as log random walks, and the conditioning of a measured IMU.

The design, its state layout and the references are in :mod:`npts_roll.core.estimator`; this
module holds the numbers the kernel and its callers share and the compiled functions, so that
the streaming object and its configuration read apart from the arithmetic.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .conditioning import (
    ACCEPTED,
    BAD_STAMP,
    CF_TIMEOUT,
    DUPLICATE,
    OUT_OF_ORDER,
    condition_start,
    condition_step,
    screen,
    stamp_verdict,
)
from .integrate import rk_step, substeps
from .model import RELATIVE, outputs
from .pipeline import N_COLS

#: Estimated parameters, in the order of the filter's parameter states (RollParams field names).
PARAM_NAMES = ("K_n_per_m", "C_ns_per_m", "k_n_per_m", "c_ns_per_m")
#: Their indices into RollParams.as_array().
_P_INDEX = np.array([6, 8, 7, 9], dtype=np.int64)
_M, _m, _G = 0, 1, 10
_K_IDX, _k_IDX = 6, 7
N_PARAM = 4
N_X = 6 + N_PARAM
#: Names of the filter state entries, in order.
STATE_NAMES = ("ds", "q2", "dq3", "sd", "q2d", "q3d", "ln_K", "ln_C", "ln_k", "ln_c")

#: Measured sites, their index in the kernel.
SITES = ("npts", "patient")
SITE_NPTS, SITE_PATIENT = 0, 1
#: Components of one site's measurement: SAE horizontal-frame lateral and vertical acceleration
#: (kinematic, gravity removed) [m/s^2] and the body's roll rate [rad/s].
MEAS_NAMES = ("lateral_m_s2", "vertical_m_s2", "roll_rate_rad_s")
N_Y = 3

# Columns of an estimate row: the pipeline's layout (state, SAE outputs, inputs), so that
# Predictions.from_rows turns it into the same ROS-convention quantities, then the parameters.
COL_PARAM = slice(N_COLS, N_COLS + N_PARAM)  # parameter estimates, SI
COL_PARAM_SD = slice(N_COLS + N_PARAM, N_COLS + 2 * N_PARAM)  # their standard deviations, SI
COL_PARAM_RATIO = slice(N_COLS + 2 * N_PARAM, N_COLS + 3 * N_PARAM)  # posterior / prior variance
COL_NIS = N_COLS + 3 * N_PARAM  # sum of the NIS of the updates in this floor interval
COL_DOF = COL_NIS + 1  # their degrees of freedom (measurement components)
COL_EXCITED = COL_DOF + 1  # 1 when the floor excites the model above its IMU's noise (parameters learn)
#: 1 when the row's patient outputs are the filter's, 0 when they are the open loop's (the
#: pipeline's at the priors) because the mattress is not resolved yet (Estimator.patient_gate).
COL_PATIENT_FROM_FILTER = COL_EXCITED + 1
N_EST_COLS = COL_PATIENT_FROM_FILTER + 1
#: The patient's outputs (lateral, vertical; model.OUTPUT_NAMES, SAE) in a row.
COL_PATIENT_Y = slice(12, 14)

# Excitation: running mean squares of the floor inputs [zdd, thetad] and their thresholds.
EX_ZDD, EX_THETAD = 0, 1
#: Time constant of the running mean squares [s].
EXCITATION_TAU_S = 1.0

# Kernel integer state: totals, then per measured site (SITES order) its updates, gated and late
# measurements and the stamp of its last measurement reached by the filter.
ES_STARTED, ES_LAST_NS, ES_LATE, ES_UPDATES, ES_GATED, ES_AT_RESTART, ES_RESTARTS = range(7)
ES_SITE = 7
ES_S_UPDATES, ES_S_GATED, ES_S_LATE, ES_S_LAST_NS = range(4)
ES_SITE_SIZE = 4
ES_SIZE = ES_SITE + 2 * ES_SITE_SIZE

# Orientation monitor, per site: decayed sums of the measured and the predicted roll rate's
# product and squares (before the update). A measured IMU mounted reversed (180 deg in yaw, or
# its x axis backwards) reads the roll rate with the opposite sign: the correlation goes to -1
# whatever the parameters, so it says "mounted wrong" where the gate only says "outlier".
MON_YP, MON_PP, MON_YY = range(3)
MON_SIZE = 3
#: Time constant of the orientation monitor's sums [s].
MONITOR_TAU_S = 2.0

#: Mahalanobis gate: an update whose NIS exceeds this multiple of its dimension's chi-square
#: 1e-6 tail is an outlier (a knock on the incubator), not information, and is skipped (counted).
GATE_NIS = 40.0
#: Largest change of a log parameter in one update (see _update).
MAX_PARAM_STEP = 0.01
#: The log parameters are kept within this many prior standard deviations of the prior.
PARAM_BOX_SD = 4.0


# --- compiled kernel -------------------------------------------------------------------------------


@njit(cache=True)
def _params_into(p_base: np.ndarray, z: np.ndarray, p: np.ndarray) -> None:  # pragma: no cover - compiled
    for j in range(p_base.shape[0]):
        p[j] = p_base[j]
    for j in range(N_PARAM):
        p[_P_INDEX[j]] = math.exp(z[6 + j])


@njit(cache=True)
def _to_model(z: np.ndarray, p: np.ndarray, x: np.ndarray) -> None:  # pragma: no cover - compiled
    """Filter state (deviations from equilibrium) -> relative-form model state."""
    x[0] = z[0] + (p[_M] + p[_m]) * p[_G] / (2.0 * p[_K_IDX])
    x[1] = z[1]
    x[2] = z[2] + p[_m] * p[_G] / p[_k_IDX]
    x[3] = z[3]
    x[4] = z[4]
    x[5] = z[5]


@njit(cache=True)
def _from_model(x: np.ndarray, p: np.ndarray, z: np.ndarray) -> None:  # pragma: no cover - compiled
    z[0] = x[0] - (p[_M] + p[_m]) * p[_G] / (2.0 * p[_K_IDX])
    z[1] = x[1]
    z[2] = x[2] - p[_m] * p[_G] / p[_k_IDX]
    z[3] = x[3]
    z[4] = x[4]
    z[5] = x[5]


@njit(cache=True)
def _cholesky(a: np.ndarray, out: np.ndarray) -> bool:  # pragma: no cover - compiled
    """Lower Cholesky factor of the symmetric part of ``a`` into ``out`` (Cholesky-Banachiewicz),
    with a relative jitter on the diagonal; False when ``a`` is not positive definite. Loops,
    not LAPACK: for n = 10 the call overhead and allocation would cost more than the arithmetic."""
    n = a.shape[0]
    for i in range(n):
        for j in range(i + 1):
            acc = 0.5 * (a[i, j] + a[j, i])
            if i == j:
                acc += 1e-18 + 1e-12 * abs(a[i, i])
            for k in range(j):
                acc -= out[i, k] * out[j, k]
            if i == j:
                if not acc > 0.0:
                    return False
                out[i, i] = math.sqrt(acc)
            else:
                out[i, j] = acc / out[j, j]
        for j in range(i + 1, n):
            out[i, j] = 0.0
    return True


@njit(cache=True)
def _sigma_points(mean: np.ndarray, cov: np.ndarray, pts: np.ndarray, chol: np.ndarray) -> bool:  # pragma: no cover
    """The 2n cubature points mean +- sqrt(n) S e_i, S S^T = cov (Arasaratnam & Haykin, Eq. 36)."""
    n = mean.shape[0]
    if not _cholesky(cov, chol):
        return False
    scale = math.sqrt(n)
    for i in range(n):
        for j in range(n):
            pts[i, j] = mean[j] + scale * chol[j, i]
            pts[n + i, j] = mean[j] - scale * chol[j, i]
    return True


@njit(cache=True)
def _mean_cov(pts: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> None:  # pragma: no cover - compiled
    m = pts.shape[0]
    n = pts.shape[1]
    for j in range(n):
        acc = 0.0
        for i in range(m):
            acc += pts[i, j]
        mean[j] = acc / m
    for a in range(n):
        for b in range(a, n):
            acc = 0.0
            for i in range(m):
                acc += (pts[i, a] - mean[a]) * (pts[i, b] - mean[b])
            cov[a, b] = acc / m
            cov[b, a] = cov[a, b]


@njit(cache=True)
def _predict(  # pragma: no cover - compiled
    z: np.ndarray, cov: np.ndarray, w0: np.ndarray, w1: np.ndarray, interval_s: float, f0: float, f1: float,
    dt_s: float, p_base: np.ndarray, tab_a: np.ndarray, tab_b: np.ndarray, tab_c: np.ndarray, q_rate: np.ndarray,
    prior_var: np.ndarray, pts: np.ndarray, chol: np.ndarray, p: np.ndarray, xm: np.ndarray, k: np.ndarray,
    xs: np.ndarray, ws: np.ndarray,
) -> bool:
    """Propagate mean and covariance over the fraction [f0, f1] of a floor interval.

    ``q_rate`` is the diagonal process noise per second; parameter variances are capped at their
    prior (``prior_var``), so an unexcited parameter's uncertainty never exceeds what was assumed.
    """
    h_total = (f1 - f0) * interval_s
    if h_total <= 0.0:
        return True
    if not _sigma_points(z, cov, pts, chol):
        return False
    n_sub = substeps(h_total, dt_s)
    h = h_total / n_sub
    for i in range(pts.shape[0]):
        zi = pts[i]
        _params_into(p_base, zi, p)
        _to_model(zi, p, xm)
        for j in range(n_sub):
            g0 = f0 + (f1 - f0) * j / n_sub
            g1 = f0 + (f1 - f0) * (j + 1) / n_sub
            rk_step(xm, w0, w1, g0, g1, h, p, RELATIVE, tab_a, tab_b, tab_c, k, xs, ws)
        _from_model(xm, p, zi)
    _mean_cov(pts, z, cov)
    for j in range(N_X):
        cov[j, j] += q_rate[j] * h_total
    for j in range(N_PARAM):
        jj = 6 + j
        if cov[jj, jj] > prior_var[j]:
            f = math.sqrt(prior_var[j] / cov[jj, jj])
            for a in range(N_X):
                cov[jj, a] *= f
                cov[a, jj] *= f
    for j in range(N_X):  # noqa: SIM110 - numba compiles no generator in all()
        if not math.isfinite(z[j]):
            return False
    return True


@njit(cache=True)
def _measure(z: np.ndarray, w: np.ndarray, p_base: np.ndarray, site: int, p: np.ndarray, xm: np.ndarray,
             y: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Predicted measurement of ``site``: Eqs. (8)-(9) rotated by q2 into the horizontal frame,
    with the floor's sway added (the body accelerations are relative to the floor pivot)."""
    _params_into(p_base, z, p)
    _to_model(z, p, xm)
    outputs(xm, w, p, RELATIVE, y)
    q2 = xm[1]
    c = math.cos(q2)
    s = math.sin(q2)
    col = 4 if site == SITE_NPTS else 6
    a_by = y[col]
    a_bz = y[col + 1]
    out[0] = w[3] + c * a_by - s * a_bz
    out[1] = s * a_by + c * a_bz
    out[2] = xm[4]


@njit(cache=True)
def _update(  # pragma: no cover - compiled
    z: np.ndarray, cov: np.ndarray, w: np.ndarray, y_meas: np.ndarray, r_var: np.ndarray, site: int,
    p_base: np.ndarray, ln_prior: np.ndarray, sd_prior: np.ndarray, estimated: np.ndarray, pts: np.ndarray,
    chol: np.ndarray, ypts: np.ndarray, p: np.ndarray, xm: np.ndarray, yout: np.ndarray, s_cov: np.ndarray, s_inv: np.ndarray,
    pxy: np.ndarray, gain: np.ndarray, y_mean: np.ndarray,
) -> float:
    """Cubature measurement update; returns the NIS, -1 when gated out, NaN when not possible
    (``y_mean``: the predicted measurement, written when the NIS is not NaN)."""
    if not _sigma_points(z, cov, pts, chol):
        return math.nan
    m = pts.shape[0]
    for i in range(m):
        _measure(pts[i], w, p_base, site, p, xm, yout, ypts[i])
    _mean_cov(ypts, y_mean, s_cov)
    for j in range(N_Y):
        s_cov[j, j] += r_var[j]
    for a in range(N_X):
        for b in range(N_Y):
            acc = 0.0
            for i in range(m):
                acc += (pts[i, a] - z[a]) * (ypts[i, b] - y_mean[b])
            pxy[a, b] = acc / m
    nu = y_meas - y_mean
    # 3 x 3 inverse by cofactors.
    s00, s01, s02 = s_cov[0, 0], s_cov[0, 1], s_cov[0, 2]
    s11, s12, s22 = s_cov[1, 1], s_cov[1, 2], s_cov[2, 2]
    c00 = s11 * s22 - s12 * s12
    c01 = s02 * s12 - s01 * s22
    c02 = s01 * s12 - s02 * s11
    det = s00 * c00 + s01 * c01 + s02 * c02
    if not det > 0.0:
        return math.nan
    s_inv[0, 0] = c00 / det
    s_inv[0, 1] = s_inv[1, 0] = c01 / det
    s_inv[0, 2] = s_inv[2, 0] = c02 / det
    s_inv[1, 1] = (s00 * s22 - s02 * s02) / det
    s_inv[1, 2] = s_inv[2, 1] = (s01 * s02 - s00 * s12) / det
    s_inv[2, 2] = (s00 * s11 - s01 * s01) / det
    nis = 0.0
    for a in range(N_Y):
        for b in range(N_Y):
            nis += nu[a] * s_inv[a, b] * nu[b]
    if nis > GATE_NIS * N_Y:
        return -1.0
    for a in range(N_X):
        for b in range(N_Y):
            acc = 0.0
            if a < 6 or estimated[a - 6]:
                for c in range(N_Y):
                    acc += pxy[a, c] * s_inv[c, b]
            gain[a, b] = acc
    # A sigma-point update is a linearization too: with the spread of a 30 % prior, one
    # update can ask for a parameter jump far beyond what its sigma points explored. Such a step
    # is shortened (as a larger measurement noise would), to at most MAX_PARAM_STEP in ln p.
    biggest = 0.0
    for j in range(N_PARAM):
        acc = 0.0
        for b in range(N_Y):
            acc += gain[6 + j, b] * nu[b]
        biggest = max(biggest, abs(acc))
    shrink = MAX_PARAM_STEP / biggest if biggest > MAX_PARAM_STEP else 1.0
    for a in range(N_X):
        acc = 0.0
        for b in range(N_Y):
            acc += gain[a, b] * nu[b]
        z[a] += shrink * acc
    # P+ = P - G Pxy^T - Pxy G^T + G S G^T for the gain G = shrink K used (exact for any gain:
    # a shortened step, and the zero rows of parameters that do not learn in this interval).
    for a in range(N_X):
        for b in range(a, N_X):
            d1 = 0.0
            d2 = 0.0
            ksk = 0.0
            for c in range(N_Y):
                d1 += gain[a, c] * pxy[b, c]
                d2 += gain[b, c] * pxy[a, c]
                kc = 0.0
                for e in range(N_Y):
                    kc += s_cov[c, e] * gain[b, e]
                ksk += gain[a, c] * kc
            cov[a, b] += -shrink * (d1 + d2) + shrink * shrink * ksk
            cov[b, a] = cov[a, b]
    for j in range(N_PARAM):
        lo = ln_prior[j] - PARAM_BOX_SD * sd_prior[j]
        hi = ln_prior[j] + PARAM_BOX_SD * sd_prior[j]
        if z[6 + j] < lo:
            z[6 + j] = lo
        elif z[6 + j] > hi:
            z[6 + j] = hi
    return nis


@njit(cache=True)
def _restart(z: np.ndarray, cov: np.ndarray, w: np.ndarray, p_base: np.ndarray, init_sd: np.ndarray,
             p: np.ndarray, xm: np.ndarray) -> None:  # pragma: no cover - compiled
    """Dynamic states to the equilibrium of the current parameter estimate; parameters kept."""
    _params_into(p_base, z, p)
    big_m = p[_M]
    kd2 = 2.0 * p[_K_IDX] * p_base[4] * p_base[4]
    s_eq = (big_m + p[_m]) * p[_G] / (2.0 * p[_K_IDX])
    # Roll equilibrium for a steady tilt and sway (model.equilibrium_into, row 2).
    z[0] = 0.0
    z[1] = (kd2 * math.sin(w[4]) - p_base[5] * w[3] / (p_base[2] - s_eq)) / kd2
    for j in range(2, 6):
        z[j] = 0.0
    for a in range(6):
        for b in range(N_X):
            cov[a, b] = 0.0
            cov[b, a] = 0.0
        cov[a, a] = init_sd[a] * init_sd[a]


@njit(cache=True)
def _repair(cov: np.ndarray, prior_var: np.ndarray, estimated: np.ndarray) -> None:  # pragma: no cover - compiled
    """After a numerical failure: the parameters' block to its diagonal, each within 0..prior
    (a held parameter's to zero), so the restarted covariance is positive definite again."""
    for a in range(N_PARAM):
        for b in range(N_PARAM):
            if a != b:
                cov[6 + a, 6 + b] = 0.0
        v = cov[6 + a, 6 + a]
        cov[6 + a, 6 + a] = min(v, prior_var[a]) if estimated[a] and v > 0.0 else (prior_var[a] if estimated[a] else 0.0)


@njit(cache=True)
def run(  # pragma: no cover - compiled
    fl_t: np.ndarray, fl_status: np.ndarray, fl_w: np.ndarray,
    ms_t: np.ndarray, ms_site: np.ndarray, ms_y: np.ndarray,
    p_base: np.ndarray, q_rate: np.ndarray, prior_var: np.ndarray, r_var: np.ndarray, init_sd: np.ndarray,
    ln_prior: np.ndarray, estimated: np.ndarray, exc_threshold: np.ndarray, dt_s: float, tab_a: np.ndarray,
    tab_b: np.ndarray, tab_c: np.ndarray, es: np.ndarray, exc: np.ndarray, z: np.ndarray, cov: np.ndarray,
    w_prev: np.ndarray, mon: np.ndarray, est: np.ndarray, nis_out: np.ndarray,
) -> int:
    """Filter the floor rows ``fl_*`` (the pipeline's answered rows, in order) with the measurements
    ``ms_*`` (aligned stamps, in order). A measurement at or before a floor row's stamp is applied
    at its own time before that row; one before the filter's time is late (counted, dropped).
    Writes one estimate row per floor row into ``est`` and each measurement's NIS (NaN: not
    applied, -1: gated) into ``nis_out``; returns how many measurements were consumed. ``exc``
    holds the running mean squares of the floor heave and roll rate; while neither exceeds its
    ``exc_threshold`` the parameters are held (consider parameters for that interval). ``mon``
    (sites x MON_SIZE) holds the orientation monitor's sums. A covariance that stops being
    positive definite (a failed Cholesky factor) restarts the dynamic states at the current
    parameters' equilibrium, counted in ``es[ES_RESTARTS]``.
    """
    learn = np.zeros(N_PARAM, dtype=np.bool_)
    n_pts = 2 * N_X
    sd_prior = np.sqrt(prior_var)
    pts = np.zeros((n_pts, N_X))
    chol = np.zeros((N_X, N_X))
    ypts = np.zeros((n_pts, N_Y))
    s_cov = np.zeros((N_Y, N_Y))
    s_inv = np.zeros((N_Y, N_Y))
    pxy = np.zeros((N_X, N_Y))
    gain = np.zeros((N_X, N_Y))
    p = p_base.copy()
    xm = np.zeros(6)
    y8 = np.zeros(8)
    y3 = np.zeros(N_Y)
    k = np.zeros((tab_b.shape[0], 6))
    xs = np.zeros(6)
    ws = np.zeros(6)
    w1 = np.zeros(6)
    wm = np.zeros(6)
    y_mean = np.zeros(N_Y)
    j = 0
    m_total = ms_t.shape[0]
    for i in range(fl_t.shape[0]):
        for c in range(4):
            w1[2 + c] = fl_w[i, c]
        nis_sum = 0.0
        dof = 0.0
        restart = es[ES_STARTED] == 0 or fl_status[i] != ACCEPTED
        if restart:
            exc[EX_ZDD] = w1[2] * w1[2]
            exc[EX_THETAD] = w1[5] * w1[5]
        else:
            alpha = 1.0 - math.exp(-(fl_t[i] - es[ES_LAST_NS]) * 1e-9 / EXCITATION_TAU_S)
            exc[EX_ZDD] += alpha * (w1[2] * w1[2] - exc[EX_ZDD])
            exc[EX_THETAD] += alpha * (w1[5] * w1[5] - exc[EX_THETAD])
        excited = exc[EX_ZDD] > exc_threshold[EX_ZDD] or exc[EX_THETAD] > exc_threshold[EX_THETAD]
        for c in range(N_PARAM):
            learn[c] = estimated[c] and excited
        if restart:
            while j < m_total and ms_t[j] <= fl_t[i]:
                nis_out[j] = math.nan
                es[ES_AT_RESTART] += 1
                j += 1
            _restart(z, cov, w1, p_base, init_sd, p, xm)
            es[ES_STARTED] = 1
        else:
            interval = (fl_t[i] - es[ES_LAST_NS]) * 1e-9
            f_done = 0.0
            while j < m_total and ms_t[j] <= fl_t[i]:
                site = ms_site[j]
                base = ES_SITE + ES_SITE_SIZE * site
                if ms_t[j] < es[ES_LAST_NS]:
                    nis_out[j] = math.nan
                    es[ES_LATE] += 1
                    es[base + ES_S_LATE] += 1
                    j += 1
                    continue
                f_m = (ms_t[j] - es[ES_LAST_NS]) * 1e-9 / interval
                ok = _predict(z, cov, w_prev, w1, interval, f_done, f_m, dt_s, p_base, tab_a, tab_b, tab_c, q_rate,
                              prior_var, pts, chol, p, xm, k, xs, ws)
                if not ok:
                    es[ES_RESTARTS] += 1
                    _restart(z, cov, w1, p_base, init_sd, p, xm)
                    _repair(cov, prior_var, estimated)
                f_done = f_m
                for c in range(6):
                    wm[c] = w_prev[c] + f_m * (w1[c] - w_prev[c])
                for c in range(N_Y):
                    y3[c] = ms_y[j, c]
                nis = _update(z, cov, wm, y3, r_var[site], site, p_base, ln_prior, sd_prior, learn, pts, chol,
                              ypts, p, xm, y8, s_cov, s_inv, pxy, gain, y_mean)
                nis_out[j] = nis
                if nis >= 0.0:
                    nis_sum += nis
                    dof += N_Y
                    es[ES_UPDATES] += 1
                    es[base + ES_S_UPDATES] += 1
                elif nis == -1.0:
                    es[ES_GATED] += 1
                    es[base + ES_S_GATED] += 1
                else:  # NaN: the covariance is no longer positive definite
                    es[ES_RESTARTS] += 1
                    _restart(z, cov, wm, p_base, init_sd, p, xm)
                    _repair(cov, prior_var, estimated)
                if nis == nis:  # the predicted measurement exists: the orientation monitor
                    last = es[base + ES_S_LAST_NS]
                    decay = math.exp(-(ms_t[j] - last) * 1e-9 / MONITOR_TAU_S) if last > 0 else 0.0
                    mon[site, MON_YP] = decay * mon[site, MON_YP] + y3[2] * y_mean[2]
                    mon[site, MON_PP] = decay * mon[site, MON_PP] + y_mean[2] * y_mean[2]
                    mon[site, MON_YY] = decay * mon[site, MON_YY] + y3[2] * y3[2]
                    es[base + ES_S_LAST_NS] = ms_t[j]
                j += 1
            ok = _predict(z, cov, w_prev, w1, interval, f_done, 1.0, dt_s, p_base, tab_a, tab_b, tab_c, q_rate,
                          prior_var, pts, chol, p, xm, k, xs, ws)
            if not ok:
                es[ES_RESTARTS] += 1
                _restart(z, cov, w1, p_base, init_sd, p, xm)
                _repair(cov, prior_var, estimated)
        es[ES_LAST_NS] = fl_t[i]
        for c in range(6):
            w_prev[c] = w1[c]
        _params_into(p_base, z, p)
        _to_model(z, p, xm)
        outputs(xm, w1, p, RELATIVE, y8)
        for c in range(6):
            est[i, c] = xm[c]
        for c in range(8):
            est[i, 6 + c] = y8[c]
        for c in range(4):
            est[i, 14 + c] = w1[2 + c]
        for c in range(N_PARAM):
            value = math.exp(z[6 + c])
            # A parameter held at its prior has no variance in the filter; it reports its prior's.
            var_log = max(cov[6 + c, 6 + c], 0.0) if estimated[c] else prior_var[c]
            est[i, N_COLS + c] = value
            est[i, N_COLS + N_PARAM + c] = value * math.sqrt(var_log)
            est[i, N_COLS + 2 * N_PARAM + c] = var_log / prior_var[c]
        est[i, COL_NIS] = nis_sum
        est[i, COL_DOF] = dof
        est[i, COL_EXCITED] = 1.0 if excited else 0.0
    return j


@njit(cache=True)
def condition_measured(  # pragma: no cover - compiled
    stamp_ns: np.ndarray, acc: np.ndarray, gyro: np.ndarray, rot: np.ndarray, cfg: np.ndarray, istate: np.ndarray,
    cs: np.ndarray, status: np.ndarray, out: np.ndarray,
) -> None:
    """A measured IMU's samples -> (lateral, vertical, roll rate) in the horizontal frame, SAE.

    The floor IMU's screening and conditioning (``conditioning.screen``, ``condition_start``,
    ``condition_step``) with this IMU's own mounting and state; ``istate`` = [started, last ns].
    A restart (first sample, gap, backward jump) answers nothing: its bias estimate is a single
    sample, and the next samples are answered.
    """
    f = np.zeros(3)
    om = np.zeros(3)
    w = np.zeros(6)
    timeout_ns = cfg[CF_TIMEOUT] * 1e9
    for i in range(stamp_ns.shape[0]):
        for j in range(3):
            f[j] = rot[j, 0] * acc[i, 0] + rot[j, 1] * acc[i, 1] + rot[j, 2] * acc[i, 2]
            om[j] = rot[j, 0] * gyro[i, 0] + rot[j, 1] * gyro[i, 1] + rot[j, 2] * gyro[i, 2]
        code = screen(f, om, cfg)
        if code != ACCEPTED or stamp_ns[i] < 0:
            status[i] = code if code != ACCEPTED else BAD_STAMP
            continue
        code = stamp_verdict(stamp_ns[i], istate[0], istate[1], timeout_ns)
        if code in (DUPLICATE, OUT_OF_ORDER):
            status[i] = code
            continue
        restart = istate[0] == 0 or code != ACCEPTED
        if restart:
            condition_start(f, om, math.nan, cfg, cs, w)
            istate[0] = 1
        else:
            condition_step(f, om, math.nan, (stamp_ns[i] - istate[1]) * 1e-9, cfg, cs, w)
        istate[1] = stamp_ns[i]
        status[i] = code
        out[i, 0] = w[3]
        out[i, 1] = w[2]
        out[i, 2] = w[5]
