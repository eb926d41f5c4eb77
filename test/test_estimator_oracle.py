"""The cubature filter against an exact linear Kalman filter someone else wrote (filterpy's).

With every parameter held (``estimate: none``) and a floor that only heaves, the estimator's
joint filter is a state estimator of a linear system: the roll stays at zero, where Eq. (25) is
linear, and the third-degree cubature rule is exact for a linear map. filterpy's
``KalmanFilter`` then gives the exact posterior for the same discrete model: the model's
linearization (``model.linearize``, central differences of the right-hand side), discretized
exactly for inputs linear between samples (first-order hold, ``scipy.linalg.expm``), the
estimator's process and measurement noise, and the same conditioned inputs and measurements.
The estimator steps the nonlinear model with RK4 instead: per 1 ms step (omega dt <= 0.1) its
error is about (omega dt)^5 / 120 < 1e-7, far below the tolerances below.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from npts_roll.core.estimator import COL_PARAM_RATIO, Estimator, EstimatorConfig
from npts_roll.core.model import RELATIVE, equilibrium, linearize
from npts_roll.core.params import RollParams
from npts_roll.core.pipeline import COL_W, Pipeline

filterpy_kalman = pytest.importorskip("filterpy.kalman")

FS_HZ = 1000.0
N = 3000


def _heave_only(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A floor that only heaves (band-limited random vertical acceleration) and the NPTS IMU's
    readings of the linear model driven by it, with white noise: stamps, floor acc, NPTS acc, gyro."""
    from scipy.signal import butter, sosfilt

    rng = np.random.default_rng(seed)
    t = 1_700_000_000_000_000_000 + np.arange(N, dtype=np.int64) * 1_000_000
    zdd = sosfilt(butter(4, 12.0, fs=FS_HZ, output="sos"), rng.standard_normal(N)) * 3.0
    a, b = linearize(RollParams(), form=RELATIVE)
    phi, g0, g1 = _foh(a, b[:, 2:3], 1.0 / FS_HZ)
    x = np.zeros(6)
    npts_z = np.zeros(N)
    u = -zdd  # SAE: z down; the IMUs read FLU, up
    for i in range(N):
        if i:
            x = phi @ x + (g0 * u[i - 1] + g1 * u[i]).ravel()
        npts_z[i] = -((a[3] @ x + b[3, 2] * u[i]) + u[i])  # -(sdd + zdd): the NPTS's absolute heave, up
    floor = np.column_stack([np.zeros(N), np.zeros(N), 9.81 + zdd]) + 0.02 * rng.standard_normal((N, 3))
    npts = np.column_stack([np.zeros(N), np.zeros(N), 9.81 + npts_z]) + 0.02 * rng.standard_normal((N, 3))
    gyro = 0.002 * rng.standard_normal((N, 3))
    return t, floor, npts, gyro


def _foh(a: np.ndarray, b: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x+ = phi x + g0 u0 + g1 u1 for u linear from u0 to u1 over h (exact, by one expm)."""
    n, m = a.shape[0], b.shape[1]
    big = np.zeros((n + 2 * m, n + 2 * m))
    big[:n, :n] = a * h
    big[:n, n:n + m] = b * h
    big[n:n + m, n + m:] = np.eye(m)
    e = expm(big)
    phi, gam1, gam2 = e[:n, :n], e[:n, n:n + m], e[:n, n + m:]
    return phi, gam1 - gam2, gam2


def test_the_cubature_filter_is_the_exact_kalman_filter_on_a_linear_case() -> None:
    t, floor, npts, gyro = _heave_only(seed=2)
    _, pred = Pipeline().push_batch(t, floor, gyro * 0.0)
    est = Estimator(config=EstimatorConfig(measure=("npts",), estimate=("none",)))
    y = np.zeros((N, 3))
    for i in range(N):  # the measurements as the filter takes them: conditioned, horizontal frame
        assert est.push_measured("npts", int(t[i]), npts[i], gyro[i]) == 0 or i == 0
        y[i] = est.last_conditioned()
    est.push_floor(pred.stamp_ns, pred.status, pred.raw)
    est.flush()
    _, rows = est.take()
    assert est.counts["updates"] == N - 1 and est.counts["gated"] == 0
    assert np.all(rows[:, COL_PARAM_RATIO] == 1.0)  # held: nothing learnt

    # The oracle: filterpy's KalmanFilter on the linearized model, same noise, same inputs.
    w = pred.raw[:, COL_W]  # conditioned [zdd, ydd, theta, thetad]
    a, b = linearize(RollParams(), form=RELATIVE)
    bw = b[:, 2:]  # the inputs zdd, ydd, theta, thetad (w[2:])
    phi, g0, g1 = _foh(a, bw, 1.0 / FS_HZ)
    kf = filterpy_kalman.KalmanFilter(dim_x=6, dim_z=3, dim_u=8)
    kf.F = phi
    kf.B = np.hstack([g0, g1])
    kf.Q = np.diag(est._q_rate[:6] / FS_HZ)  # the estimator's process noise per second, over 1 ms
    kf.R = np.diag(est._r_var[0])  # its measurement noise, lateral including the floor's sway sample
    kf.x = np.zeros(6)  # the restart: equilibrium (no tilt, no sway), its initial spread
    kf.P = np.diag(est._init_sd ** 2)
    # Measurement (Eqs. 8-9 linearized at q2 = 0): lateral = the floor's sway plus the body's,
    # vertical = sdd + zdd, the roll rate.
    h = np.zeros((3, 6))
    d = np.zeros((3, 4))
    h[1] = a[3]
    d[1] = bw[3] + np.array([1.0, 0.0, 0.0, 0.0])
    arm = equilibrium(RollParams(), np.zeros(6), form=RELATIVE)[0] - RollParams().r_m  # Eq. (8): s - r
    h[0] = -arm * a[4]  # the NPTS body's lateral, -(s - r) q2dd, plus the floor's sway
    d[0] = np.array([0.0, 1.0, 0.0, 0.0]) - arm * bw[4]
    h[2, 4] = 1.0
    kf.H = h
    mean_vertical = np.zeros(N)
    for i in range(1, N):
        kf.predict(u=np.concatenate([w[i - 1], w[i]]))
        kf.update(y[i] - d @ w[i])
        mean_vertical[i] = (h[1] @ kf.x + d[1] @ w[i])
    # The estimator's NPTS vertical (out[5] = q1dd, SAE as the oracle's): the oracle's within 1e-3
    # of the signal's RMS after the first 0.2 s.
    est_vertical = rows[:, 6 + 5]
    late = slice(200, None)
    scale = float(np.sqrt(np.mean(mean_vertical[late] ** 2)))
    err = np.abs(est_vertical[late] - mean_vertical[late])
    assert err.max() < 1e-3 * scale, (err.max(), scale)
    # The final state and its covariance (the filter's deviations from equilibrium).
    np.testing.assert_allclose(est._z[:6], kf.x, rtol=0.0, atol=1e-3 * np.abs(kf.x).max())
    # To 2e-3 (the roll angle's variance, 1.5e-10 rad^2, differs by 1.4e-3: RK4 against the exact
    # discretization, and the Eq. (8) products dropped from the linear measurement).
    np.testing.assert_allclose(np.diag(est._cov)[:6], np.diag(kf.P), rtol=2e-3)
    # Not a filter that ignores the measurements: the posterior is far inside the prior spread.
    assert np.diag(kf.P)[3] < 0.5 * est._init_sd[3] ** 2
