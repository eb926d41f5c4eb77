"""Eq. (25) of the seed paper, corrected: the roll-plane NPTS model, its equilibrium and modes.

State, written once (SAE axes: x forward, y right, z down; SI units)::

    x = [q1, q2, q3, q1d, q2d, q3d]

q1 is the vertical displacement of the NPTS centre of mass (positive down), q2 the absolute roll
angle of the NPTS (positive right side down), q3 the patient's displacement on the mattress
relative to the NPTS (positive down). Floor inputs, one vector per instant::

    w = [z, zd, zdd, ydd, theta, thetad]

floor heave (positive down) and its rate and acceleration, floor sway acceleration (positive
right), floor roll angle and rate. Two equivalent forms share one right-hand side:

* ``ABSOLUTE`` (the paper's form): ``x[0] = q1``, ``x[3] = q1d``; needs z and zd, not zdd.
  Entries named by :data:`STATE_NAMES`.
* ``RELATIVE``: ``x[0] = s = q1 - z``, ``x[3] = sd = q1d - zd``; needs zdd, not z or zd. This is
  what a floor accelerometer can drive without integrating it twice (``docs/model.md``). Entries
  named by :data:`RELATIVE_STATE_NAMES`: s is the NPTS *deflection* from the floor pivot, a
  different quantity from the absolute q1, and it is what the pipeline carries and publishes.

Every correction to the printed equations is listed, with the step that justifies it, in
``docs/model.md``. In short: the lever arms and relative velocities are measured from the floor
pivot (r + z - q1, as Eq. (15) already does), the roll inertia Ix + M (q1 - r)^2 + m (q1 + q3 - h)^2
is on the left-hand side, the ``o`` entries are zeros and the floor-roll terms are those of Eq. (25).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .errors import ParameterError
from .params import RollParams

ABSOLUTE = 0
RELATIVE = 1

#: Names of the state vector entries of the ABSOLUTE form, in order: q1 is the absolute vertical
#: position of the NPTS centre of mass (SAE, down positive) [m].
STATE_NAMES = ("q1", "q2", "q3", "q1d", "q2d", "q3d")
#: Names of the state vector entries of the RELATIVE form, in order: s = q1 - z is the NPTS
#: deflection from the floor pivot (down positive) [m], sd = q1d - zd its rate [m/s].
RELATIVE_STATE_NAMES = ("s", "q2", "q3", "sd", "q2d", "q3d")


def state_names(form: int) -> tuple[str, ...]:
    """The state entry names of ``form`` (:data:`ABSOLUTE` or :data:`RELATIVE`)."""
    if form == ABSOLUTE:
        return STATE_NAMES
    if form == RELATIVE:
        return RELATIVE_STATE_NAMES
    raise ParameterError(f"form must be ABSOLUTE ({ABSOLUTE}) or RELATIVE ({RELATIVE}), got {form!r}")
#: Names of the input vector entries, in order.
INPUT_NAMES = ("z", "zd", "zdd", "ydd", "theta", "thetad")
#: Names of :func:`outputs` entries, in order.
OUTPUT_NAMES = (
    "q1dd",  # NPTS vertical acceleration, absolute, SAE (positive down) [m/s^2]
    "q2dd",  # NPTS roll angular acceleration [rad/s^2]
    "q3dd",  # patient acceleration relative to the NPTS [m/s^2]
    "patient_acc",  # q1dd + q3dd: patient absolute vertical acceleration, SAE [m/s^2]
    "npts_body_y",  # Eq. (8), j component (along the NPTS base, SAE y) [m/s^2]
    "npts_body_z",  # Eq. (8), k component (along the NPTS centreline, SAE z) [m/s^2]
    "patient_body_y",  # Eq. (9), j component [m/s^2]
    "patient_body_z",  # Eq. (9), k component [m/s^2]
)
N_OUT = len(OUTPUT_NAMES)

# Indices into RollParams.as_array().
_M, _m, _r, _h, _d, _IX, _K, _k, _C, _c, _G = range(11)


@njit(cache=True)
def accelerations(  # pragma: no cover - compiled
    p: np.ndarray,
    s: float,
    sd: float,
    q2: float,
    q2d: float,
    q3: float,
    q3d: float,
    ydd: float,
    theta: float,
    thetad: float,
) -> tuple[float, float, float]:
    """Absolute (q1dd, q2dd, q3dd) from corrected Eq. (25).

    ``s = q1 - z`` and ``sd = q1d - zd`` are the NPTS displacement and velocity relative to the
    floor pivot. Rows 1 and 3 of Eq. (25) share the mass matrix [[M + m, m], [m, m]], whose
    inverse is applied in closed form; row 2 is decoupled once the q2dd terms are collected on
    the left (roll inertia J below).
    """
    big_m = p[_M]
    small_m = p[_m]
    g = p[_G]
    a = s - p[_r]  # CM position below the pivot (negative: above), Eq. (1) lever arm
    b = s + q3 - p[_h]  # patient position below the pivot, Eq. (2) lever arm
    kd2 = 2.0 * p[_K] * p[_d] * p[_d]
    cd2 = 2.0 * p[_C] * p[_d] * p[_d]
    w2 = q2d * q2d
    # Row 1 (Eq. 19) and row 3 (Eq. 18) right-hand sides.
    f1 = big_m * w2 * a + small_m * w2 * b - 2.0 * p[_C] * sd - 2.0 * p[_K] * s + (big_m + small_m) * g
    f3 = small_m * w2 * b - p[_c] * q3d - p[_k] * q3 + small_m * g
    q1dd = (f1 - f3) / big_m
    q3dd = f3 / small_m - q1dd
    # Row 2 (Eq. 24 with the q2dd terms on the left).
    inertia = p[_IX] + big_m * a * a + small_m * b * b
    f2 = (
        -2.0 * big_m * sd * q2d * a
        - 2.0 * small_m * (sd + q3d) * q2d * b
        - cd2 * q2d
        - kd2 * q2
        + cd2 * thetad * math.cos(theta)
        + kd2 * math.sin(theta)
        - p[_IX] * ydd / (p[_r] - s)
    )
    q2dd = f2 / inertia
    return q1dd, q2dd, q3dd


@njit(cache=True)
def relative(x: np.ndarray, w: np.ndarray, form: int) -> tuple[float, float]:  # pragma: no cover - compiled
    """(s, sd): the NPTS displacement and velocity relative to the floor pivot, in either form."""
    if form == ABSOLUTE:
        return x[0] - w[0], x[3] - w[1]
    return x[0], x[3]


@njit(cache=True)
def rhs(x: np.ndarray, w: np.ndarray, p: np.ndarray, form: int, out: np.ndarray) -> None:  # pragma: no cover
    """dx/dt into ``out`` for state ``x`` in the given form, inputs ``w`` and parameters ``p``."""
    rhs_row(x, w, p, form, out.reshape((1, 6)), 0)


@njit(cache=True)
def rhs_row(x: np.ndarray, w: np.ndarray, p: np.ndarray, form: int, out: np.ndarray, row: int) -> None:  # pragma: no cover
    """dx/dt into ``out[row]`` (the integrator's stage matrix, without slicing a view)."""
    s, sd = relative(x, w, form)
    q1dd, q2dd, q3dd = accelerations(p, s, sd, x[1], x[4], x[2], x[5], w[3], w[4], w[5])
    out[row, 0] = x[3]
    out[row, 1] = x[4]
    out[row, 2] = x[5]
    out[row, 3] = q1dd if form == ABSOLUTE else q1dd - w[2]
    out[row, 4] = q2dd
    out[row, 5] = q3dd


@njit(cache=True)
def outputs(x: np.ndarray, w: np.ndarray, p: np.ndarray, form: int, out: np.ndarray) -> None:  # pragma: no cover
    """The quantities of :data:`OUTPUT_NAMES` into ``out`` (SAE axes, absolute accelerations)."""
    s, sd = relative(x, w, form)
    q2d = x[4]
    q3 = x[2]
    q3d = x[5]
    q1dd, q2dd, q3dd = accelerations(p, s, sd, x[1], q2d, q3, q3d, w[3], w[4], w[5])
    a = s - p[_r]
    b = s + q3 - p[_h]
    out[0] = q1dd
    out[1] = q2dd
    out[2] = q3dd
    out[3] = q1dd + q3dd
    # Eqs. (8)-(9): body-fixed components, velocities relative to the floor pivot.
    out[4] = -2.0 * sd * q2d - a * q2dd
    out[5] = q1dd - a * q2d * q2d
    out[6] = -2.0 * (sd + q3d) * q2d - b * q2dd
    out[7] = q1dd + q3dd - b * q2d * q2d


@njit(cache=True)
def equilibrium_into(w: np.ndarray, p: np.ndarray, form: int, x: np.ndarray) -> None:  # pragma: no cover
    """Static equilibrium for steady inputs ``w`` (floor accelerating uniformly at zdd, tilted).

    Rows 1 and 3 with sdd = q3dd = 0 give the suspension and mattress deflections under
    g - zdd; row 2 with q2d = q2dd = 0 gives the roll angle that balances the tilt and the sway
    moment. A still floor therefore yields zero dynamic acceleration from the first step.
    """
    big_m = p[_M]
    small_m = p[_m]
    g_eff = p[_G] - w[2]
    s = (big_m + small_m) * g_eff / (2.0 * p[_K])
    q3 = small_m * g_eff / p[_k]
    kd2 = 2.0 * p[_K] * p[_d] * p[_d]
    q2 = (kd2 * math.sin(w[4]) - p[_IX] * w[3] / (p[_r] - s)) / kd2
    if form == ABSOLUTE:
        x[0] = s + w[0]
        x[3] = w[1]
    else:
        x[0] = s
        x[3] = 0.0
    x[1] = q2
    x[2] = q3
    x[4] = 0.0
    x[5] = 0.0


# --- Python-level helpers ---------------------------------------------------------------------


def equilibrium(params: RollParams, w: np.ndarray | None = None, *, form: int = ABSOLUTE) -> np.ndarray:
    """Equilibrium state for the steady input vector ``w`` (default: floor at rest)."""
    w_arr = np.zeros(6) if w is None else np.asarray(w, dtype=np.float64)
    x = np.zeros(6)
    equilibrium_into(w_arr, params.as_array(), form, x)
    return x


def derivative(params: RollParams, x: np.ndarray, w: np.ndarray, *, form: int = ABSOLUTE) -> np.ndarray:
    out = np.zeros(6)
    rhs(np.asarray(x, dtype=np.float64), np.asarray(w, dtype=np.float64), params.as_array(), form, out)
    return out


@dataclass(frozen=True)
class Modes:
    """Modal properties of the model linearized about static equilibrium, ascending order."""

    undamped_hz: tuple[float, float, float]
    damped_hz: tuple[float, float, float]
    damping_ratio: tuple[float, float, float]
    #: Undamped mode shapes, columns over (q1 [m], q2 [rad], q3 [m]), unit max-norm.
    shapes: np.ndarray


def linearize(
    params: RollParams, *, form: int = RELATIVE, w0: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """A = df/dx and B = df/dw about equilibrium, by central differences of the compiled rhs.

    Differentiating the very rhs the integrator steps keeps the modal analysis and the simulation
    from disagreeing by construction; the steps are small enough that the truncation error is
    below 1e-9 relative for this smooth right-hand side.
    """
    w = np.zeros(6) if w0 is None else np.asarray(w0, dtype=np.float64)
    x0 = equilibrium(params, w, form=form)
    p = params.as_array()
    a_mat = np.zeros((6, 6))
    b_mat = np.zeros((6, 6))
    plus = np.zeros(6)
    minus = np.zeros(6)
    steps_x = np.array([1e-7, 1e-7, 1e-7, 1e-6, 1e-6, 1e-6])
    for j in range(6):
        dx = np.zeros(6)
        dx[j] = steps_x[j]
        rhs(x0 + dx, w, p, form, plus)
        rhs(x0 - dx, w, p, form, minus)
        a_mat[:, j] = (plus - minus) / (2.0 * steps_x[j])
    for j in range(6):
        dw = np.zeros(6)
        dw[j] = 1e-6
        rhs(x0, w + dw, p, form, plus)
        rhs(x0, w - dw, p, form, minus)
        b_mat[:, j] = (plus - minus) / 2e-6
    return a_mat, b_mat


def modes(params: RollParams) -> Modes:
    """Natural and damped frequencies, damping ratios and mode shapes about equilibrium.

    Undamped frequencies are those of the same model with C = c = 0 (the definition, not |lambda|
    of the damped system); damped frequencies and damping ratios come from the eigenvalues
    lambda of the damped state matrix, f_d = |Im lambda| / 2 pi, zeta = -Re lambda / |lambda|.
    """
    a_damped, _ = linearize(params)
    a_undamped, _ = linearize(params.replace(C_ns_per_m=0.0, c_ns_per_m=0.0))
    lam = np.linalg.eigvals(a_damped)
    lam = lam[lam.imag > 0]
    if lam.size != 3:
        raise ParameterError("the linearized model is not underdamped in all three modes: reduce C or c")
    lam = lam[np.argsort(np.abs(lam))]
    stiffness = -a_undamped[3:, :3]  # M^-1 K
    w2, vecs = np.linalg.eig(stiffness)
    order = np.argsort(w2.real)
    w2 = w2.real[order]
    vecs = vecs.real[:, order]
    vecs = vecs / np.abs(vecs).max(axis=0)
    undamped = tuple(float(v) for v in np.sqrt(w2) / (2.0 * np.pi))
    damped = tuple(float(v) for v in np.abs(lam.imag) / (2.0 * np.pi))
    zeta = tuple(float(v) for v in -lam.real / np.abs(lam))
    return Modes(undamped, damped, zeta, vecs)  # type: ignore[arg-type]


def max_natural_hz(params: RollParams) -> float:
    """The highest undamped natural frequency, for step-size checks (works when overdamped)."""
    a_mat, _ = linearize(params.replace(C_ns_per_m=0.0, c_ns_per_m=0.0))
    return float(np.abs(np.linalg.eigvals(a_mat)).max() / (2.0 * np.pi))


def transmissibility(params: RollParams, f_hz: np.ndarray) -> dict[str, np.ndarray]:
    """Linear floor-to-body transmissibility magnitudes at the frequencies ``f_hz``.

    Keys: ``npts_vertical`` (q1dd / zdd), ``patient_vertical`` ((q1dd + q3dd) / zdd) and
    ``npts_roll`` (q2 / theta). Computed from the relative-form linearization, where zdd is an
    input and the absolute accelerations are output = sdd + zdd.
    """
    a_mat, b_mat = linearize(params, form=RELATIVE)
    f = np.asarray(f_hz, dtype=np.float64)
    out = {k: np.zeros(f.shape) for k in ("npts_vertical", "patient_vertical", "npts_roll")}
    eye = np.eye(6)
    for i, fi in enumerate(f.ravel()):
        jw = 2j * np.pi * fi
        x_z = np.linalg.solve(jw * eye - a_mat, b_mat[:, 2])  # response to zdd
        q1dd = jw * x_z[3] + 1.0  # sdd + zdd
        q3dd = jw * x_z[5]
        out["npts_vertical"].flat[i] = abs(q1dd)
        out["patient_vertical"].flat[i] = abs(q1dd + q3dd)
        x_t = np.linalg.solve(jw * eye - a_mat, b_mat[:, 4] + jw * b_mat[:, 5])  # theta, thetad
        out["npts_roll"].flat[i] = abs(x_t[1])
    return out
