"""Fixed-step explicit Runge-Kutta integration of the model, streaming and batch, one kernel.

Between two input samples the inputs are interpolated linearly and the interval is split into
``n = max(1, ceil(interval / dt - jitter_tolerance))`` equal sub-steps, so every output lands
exactly on an input stamp, the step never exceeds ``dt (1 + jitter_tolerance)``, and a jittery
sensor at exactly 1/dt does not double the work.

References
----------
J. C. Butcher, *Numerical Methods for Ordinary Differential Equations*, 3rd ed., Wiley, 2016,
Sec. 23 (explicit Runge-Kutta methods and their tableaux); the classical fourth-order tableau
below is Kutta's (1901).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .errors import ParameterError
from .model import ABSOLUTE, N_OUT, RELATIVE, equilibrium_into, outputs, rhs_row
from .params import RollParams

#: Butcher tableaux (A, b, c) of the explicit schemes offered.
TABLEAUX: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {
    "rk4": (
        np.array([[0.0, 0.0, 0.0, 0.0], [0.5, 0.0, 0.0, 0.0], [0.0, 0.5, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]]),
        np.array([1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0]),
        np.array([0.0, 0.5, 0.5, 1.0]),
    ),
    "heun": (
        np.array([[0.0, 0.0], [1.0, 0.0]]),
        np.array([0.5, 0.5]),
        np.array([0.0, 1.0]),
    ),
    "euler": (np.array([[0.0]]), np.array([1.0]), np.array([0.0])),
}
#: Order of accuracy of each scheme (for the convergence tests).
ORDER = {"rk4": 4, "heun": 2, "euler": 1}

#: A sub-step may exceed dt by this fraction before the interval is split once more.
JITTER_TOLERANCE = 0.05


@njit(cache=True)
def rk_step(  # pragma: no cover - compiled
    x: np.ndarray,
    w0: np.ndarray,
    w1: np.ndarray,
    f0: float,
    f1: float,
    h: float,
    p: np.ndarray,
    form: int,
    tab_a: np.ndarray,
    tab_b: np.ndarray,
    tab_c: np.ndarray,
    k: np.ndarray,
    xs: np.ndarray,
    ws: np.ndarray,
) -> None:
    """One explicit RK step of length ``h`` in place on ``x``.

    The inputs at stage time c_i are ``w0 + (f0 + c_i (f1 - f0)) (w1 - w0)``: the step spans the
    fraction [f0, f1] of the interval between samples w0 and w1. ``k``, ``xs``, ``ws`` are
    scratch arrays (stages x 6, 6, 6) so the hot loop allocates nothing.
    """
    n_stages = tab_b.shape[0]
    for i in range(n_stages):
        for j in range(6):
            acc = x[j]
            for m in range(i):
                acc += h * tab_a[i, m] * k[m, j]
            xs[j] = acc
        frac = f0 + tab_c[i] * (f1 - f0)
        for j in range(6):
            ws[j] = w0[j] + frac * (w1[j] - w0[j])
        rhs_row(xs, ws, p, form, k, i)
    for j in range(6):
        acc = 0.0
        for i in range(n_stages):
            acc += tab_b[i] * k[i, j]
        x[j] += h * acc


@njit(cache=True)
def substeps(interval_s: float, dt_s: float) -> int:  # pragma: no cover - compiled
    n = math.ceil(interval_s / dt_s - JITTER_TOLERANCE)
    return n if n > 1 else 1


@njit(cache=True)
def advance(  # pragma: no cover - compiled
    x: np.ndarray,
    w0: np.ndarray,
    w1: np.ndarray,
    interval_s: float,
    dt_s: float,
    p: np.ndarray,
    form: int,
    tab_a: np.ndarray,
    tab_b: np.ndarray,
    tab_c: np.ndarray,
    k: np.ndarray,
    xs: np.ndarray,
    ws: np.ndarray,
) -> int:
    """Integrate ``x`` over one inter-sample interval in equal sub-steps; returns their count."""
    n = substeps(interval_s, dt_s)
    h = interval_s / n
    for i in range(n):
        rk_step(x, w0, w1, i / n, (i + 1) / n, h, p, form, tab_a, tab_b, tab_c, k, xs, ws)
    return n


@njit(cache=True)
def run_batch(  # pragma: no cover - compiled
    x0: np.ndarray,
    t_s: np.ndarray,
    w: np.ndarray,
    dt_s: float,
    p: np.ndarray,
    form: int,
    tab_a: np.ndarray,
    tab_b: np.ndarray,
    tab_c: np.ndarray,
    states: np.ndarray,
    outs: np.ndarray,
) -> int:
    """Integrate over all samples; state and outputs at every sample into ``states``/``outs``."""
    x = x0.copy()
    k = np.zeros((tab_b.shape[0], 6))
    xs = np.zeros(6)
    ws = np.zeros(6)
    total = 0
    states[0] = x
    outputs(x, w[0], p, form, outs[0])
    for i in range(1, t_s.shape[0]):
        total += advance(x, w[i - 1], w[i], t_s[i] - t_s[i - 1], dt_s, p, form, tab_a, tab_b, tab_c, k, xs, ws)
        states[i] = x
        outputs(x, w[i], p, form, outs[i])
    return total


@dataclass(frozen=True)
class IntegratorConfig:
    """Step size and scheme. ``dt_s`` is the largest nominal step [s]."""

    dt_s: float = 1e-3
    scheme: str = "rk4"

    def __post_init__(self) -> None:
        if not (isinstance(self.dt_s, (int, float)) and math.isfinite(self.dt_s) and 1e-6 <= self.dt_s <= 0.02):
            raise ParameterError(
                f"dt_s must be between 1e-6 and 0.02 s (the 9 Hz modes need >= 50 steps a period), "
                f"got {self.dt_s!r}"
            )
        if self.scheme not in TABLEAUX:
            raise ParameterError(f"scheme must be one of {', '.join(TABLEAUX)}, got {self.scheme!r}")


@dataclass(frozen=True)
class BatchResult:
    """Batch integration at the input sample times."""

    t_s: np.ndarray
    #: (N, 6) states in the requested form, named by :func:`npts_roll.core.model.state_names`.
    states: np.ndarray
    #: (N, 8) outputs, see :data:`npts_roll.core.model.OUTPUT_NAMES`.
    outputs: np.ndarray
    #: Total RK steps taken.
    steps: int


class Integrator:
    """Streaming integrator: :meth:`reset` at a first sample, then :meth:`step` per sample.

    Uses the same compiled :func:`advance` as :func:`simulate`, so streaming and batch runs give
    the same numbers bit for bit.
    """

    def __init__(self, params: RollParams, config: IntegratorConfig | None = None, *, form: int = ABSOLUTE) -> None:
        if form not in (ABSOLUTE, RELATIVE):
            raise ParameterError(f"form must be ABSOLUTE (0) or RELATIVE (1), got {form!r}")
        self.config = config or IntegratorConfig()
        self.form = form
        self._p = params.as_array()
        self._tab = TABLEAUX[self.config.scheme]
        self._k = np.zeros((self._tab[1].shape[0], 6))
        self._xs = np.zeros(6)
        self._ws = np.zeros(6)
        self.x = np.zeros(6)
        self.y = np.zeros(N_OUT)
        self._w = np.zeros(6)
        self._t_s = math.nan
        self.steps = 0

    @property
    def started(self) -> bool:
        return not math.isnan(self._t_s)

    def reset(self, t_s: float, w: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        """Start at time ``t_s`` from ``x0`` (default: static equilibrium for inputs ``w``)."""
        self._w[:] = w
        if x0 is None:
            equilibrium_into(self._w, self._p, self.form, self.x)
        else:
            self.x[:] = x0
        self._t_s = float(t_s)
        outputs(self.x, self._w, self._p, self.form, self.y)
        return self.y

    def step(self, t_s: float, w: np.ndarray) -> np.ndarray:
        """Advance to ``t_s`` with inputs ``w`` there; returns the outputs at ``t_s``."""
        interval = float(t_s) - self._t_s
        if not interval > 0.0:
            raise ParameterError(f"time must increase: {t_s!r} after {self._t_s!r}")
        w1 = np.asarray(w, dtype=np.float64)
        a, b, c = self._tab
        self.steps += advance(
            self.x, self._w, w1, interval, self.config.dt_s, self._p, self.form, a, b, c, self._k, self._xs, self._ws
        )
        self._w[:] = w1
        self._t_s = float(t_s)
        outputs(self.x, self._w, self._p, self.form, self.y)
        return self.y


def simulate(
    params: RollParams,
    t_s: np.ndarray,
    w: np.ndarray,
    config: IntegratorConfig | None = None,
    *,
    form: int = ABSOLUTE,
    x0: np.ndarray | None = None,
) -> BatchResult:
    """Integrate over the samples ``t_s`` (N,) with inputs ``w`` (N, 6), from equilibrium."""
    cfg = config or IntegratorConfig()
    t = np.ascontiguousarray(t_s, dtype=np.float64)
    w_arr = np.ascontiguousarray(w, dtype=np.float64)
    if t.ndim != 1 or t.size == 0 or w_arr.shape != (t.size, 6):
        raise ParameterError(f"need t (N,) and w (N, 6); got {t.shape} and {w_arr.shape}")
    if t.size > 1 and not np.all(np.diff(t) > 0.0):
        raise ParameterError("sample times must increase strictly")
    p = params.as_array()
    if x0 is None:
        x_init = np.zeros(6)
        equilibrium_into(w_arr[0], p, form, x_init)
    else:
        x_init = np.asarray(x0, dtype=np.float64).copy()
    states = np.zeros((t.size, 6))
    outs = np.zeros((t.size, N_OUT))
    a, b, c = TABLEAUX[cfg.scheme]
    steps = run_batch(x_init, t, w_arr, cfg.dt_s, p, form, a, b, c, states, outs)
    return BatchResult(t, states, outs, int(steps))
