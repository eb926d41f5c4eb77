from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.integrate import solve_ivp

from npts_roll.core import model
from npts_roll.core.integrate import ORDER, Integrator, IntegratorConfig, simulate
from npts_roll.core.params import RollParams
from npts_roll.sim.roadgen import sines_motion

P = RollParams()


def sine_inputs(t: np.ndarray, *, scale: float = 1.0, seed: int = 3) -> np.ndarray:
    """Consistent floor inputs (z, zd, zdd exact derivatives) from sums of sines."""
    rng = np.random.default_rng(seed)
    freqs = (1.5, 4.0, 8.3, 9.1, 15.0)
    phases = [rng.uniform(0, 2 * np.pi, 3) for _ in freqs]
    return sines_motion(
        t,
        heave=[(f, scale * 0.4, ph[0]) for f, ph in zip(freqs, phases, strict=True)],
        sway=[(f, scale * 0.3, ph[1]) for f, ph in zip(freqs, phases, strict=True)],
        roll=[(f, scale * 0.5, ph[2]) for f, ph in zip(freqs, phases, strict=True)],
    ).model_inputs()


@pytest.mark.parametrize("form", [model.ABSOLUTE, model.RELATIVE])
def test_static_equilibrium_holds_for_steady_tilt_and_sway(form: int) -> None:
    w = np.array([0.01, 0.0, 0.0, 0.4, 0.05, 0.0])
    x = model.equilibrium(P, w, form=form)
    assert_allclose(model.derivative(P, x, w, form=form), 0.0, atol=1e-12)
    # Deflections under gravity: (M + m) g / 2K and m g / k (rows 1 and 3 of Eq. 25).
    s = x[0] - (w[0] if form == model.ABSOLUTE else 0.0)
    assert s == pytest.approx((P.M_kg + P.m_kg) * P.g_m_s2 / (2 * P.K_n_per_m), rel=1e-12)
    assert x[2] == pytest.approx(P.m_kg * P.g_m_s2 / P.k_n_per_m, rel=1e-12)


def test_still_floor_gives_zero_dynamic_acceleration_from_the_first_step() -> None:
    t = np.arange(0.0, 2.0, 1e-3)
    w = np.tile([0.0, 0.0, 0.0, 0.0, 0.03, 0.0], (t.size, 1))
    result = simulate(P, t, w)
    assert np.abs(result.outputs).max() < 1e-9


def energy(p: RollParams, x: np.ndarray) -> np.ndarray:
    """Kinetic + elastic + gravitational energy of the unforced model (z = 0, ABSOLUTE form)."""
    q1, q2, q3, q1d, q2d, q3d = x.T
    a = q1 - p.r_m
    b = q1 + q3 - p.h_m
    kinetic = 0.5 * p.M_kg * (q1d**2 + a**2 * q2d**2) + 0.5 * p.m_kg * ((q1d + q3d) ** 2 + b**2 * q2d**2)
    kinetic += 0.5 * p.Ix_kg_m2 * q2d**2
    potential = p.K_n_per_m * q1**2 + p.K_n_per_m * p.d_m**2 * q2**2 + 0.5 * p.k_n_per_m * q3**2
    potential -= (p.M_kg + p.m_kg) * p.g_m_s2 * q1 + p.m_kg * p.g_m_s2 * q3
    return kinetic + potential


def test_energy_decays_without_input_and_is_conserved_without_damping() -> None:
    t = np.arange(0.0, 3.0, 1e-3)
    w = np.zeros((t.size, 6))
    x0 = model.equilibrium(P) + np.array([0.004, 0.02, -0.003, 0.05, -0.2, 0.1])
    e = energy(P, simulate(P, t, w, x0=x0).states)
    assert np.all(np.diff(e) <= 1e-9)  # dE/dt = -(2C sd^2 + 2C d^2 q2d^2 + c q3d^2) <= 0
    assert e[-1] - e[0] < -0.9 * (e[0] - energy(P, model.equilibrium(P)[None, :])[0])
    undamped = P.replace(C_ns_per_m=0.0, c_ns_per_m=0.0)
    e0 = energy(undamped, simulate(undamped, t, w, x0=x0).states)
    # RK4 at 1 ms on a 9 Hz mode: relative energy error ~ (w h)^4 / 100, far below 1e-6.
    assert np.ptp(e0) / abs(e0[0] - energy(undamped, model.equilibrium(undamped)[None, :])[0]) < 1e-6


def test_linear_limit_matches_the_linearized_transmissibility() -> None:
    fs = 2000.0
    t = np.arange(0.0, 12.0, 1 / fs)
    for f_hz in (2.0, 6.0, 8.5, 12.0):
        om = 2 * np.pi * f_hz
        amp = 1e-3  # m/s^2: deep in the linear range
        w = np.zeros((t.size, 6))
        w[:, 2] = amp * np.sin(om * t)
        w[:, 1] = -amp / om * np.cos(om * t)
        w[:, 0] = -amp / om**2 * np.sin(om * t)
        y = simulate(P, t, w, form=model.RELATIVE).outputs
        tail = t > 8.0  # transient decays with the slowest zeta*w ~ 1.7 1/s
        basis = np.column_stack([np.sin(om * t[tail]), np.cos(om * t[tail])])
        coef_npts = np.linalg.lstsq(basis, y[tail, 0], rcond=None)[0]
        coef_pat = np.linalg.lstsq(basis, y[tail, 3], rcond=None)[0]
        h = model.transmissibility(P, np.array([f_hz]))
        assert np.hypot(*coef_npts) / amp == pytest.approx(h["npts_vertical"][0], rel=2e-3)
        assert np.hypot(*coef_pat) / amp == pytest.approx(h["patient_vertical"][0], rel=2e-3)


def test_rk4_converges_at_fourth_order() -> None:
    t = np.arange(0.0, 1.0, 0.01)  # inputs at 100 Hz, piecewise linear between samples
    w = sine_inputs(t)
    ref = simulate(P, t, w, IntegratorConfig(dt_s=0.01 / 64)).states
    errors = []
    for n in (2, 4, 8):
        got = simulate(P, t, w, IntegratorConfig(dt_s=0.01 / n)).states
        errors.append(np.abs(got - ref)[:, 3].max())
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    order = np.log2(ratios)
    assert ORDER["rk4"] == 4
    assert np.all(order > 3.7), order  # 4th order: halving h divides the error by 16


def test_accelerations_match_dop853_to_1e_5_at_1_ms() -> None:
    t = np.arange(0.0, 2.0, 1e-3)
    w = sine_inputs(t, seed=5)
    ours = simulate(P, t, w, IntegratorConfig(dt_s=1e-3)).outputs
    pvec = P.as_array()

    def f(ti: float, x: np.ndarray) -> np.ndarray:
        wi = np.array([np.interp(ti, t, w[:, j]) for j in range(6)])
        out = np.zeros(6)
        model.rhs(x, wi, pvec, model.ABSOLUTE, out)
        return out

    sol = solve_ivp(f, (t[0], t[-1]), model.equilibrium(P, w[0]), method="DOP853", t_eval=t,
                    rtol=1e-11, atol=1e-13, max_step=1e-3)
    assert sol.success
    ref = np.zeros_like(ours)
    for i in range(t.size):
        model.outputs(sol.y[:, i], w[i], pvec, model.ABSOLUTE, ref[i])
    for col in range(4):  # q1dd, q2dd, q3dd, patient
        rel = np.sqrt(np.mean((ours[:, col] - ref[:, col]) ** 2)) / np.sqrt(np.mean(ref[:, col] ** 2))
        assert rel < 1e-5, (model.OUTPUT_NAMES[col], rel)


@pytest.mark.parametrize("form", [model.ABSOLUTE, model.RELATIVE])
def test_streaming_equals_batch(form: int) -> None:
    rng = np.random.default_rng(11)
    t = np.cumsum(rng.uniform(0.8e-3, 5.3e-3, 600))  # jittery, mixed intervals
    w = sine_inputs(t, seed=2)
    batch = simulate(P, t, w, form=form)
    integ = Integrator(P, form=form)
    rows = [integ.reset(t[0], w[0]).copy()]
    rows += [integ.step(t[i], w[i]).copy() for i in range(1, t.size)]
    assert_allclose(np.array(rows), batch.outputs, rtol=0, atol=1e-12)
    assert integ.steps == batch.steps


def test_absolute_and_relative_forms_are_the_same_model() -> None:
    t = np.arange(0.0, 3.0, 2.5e-4)
    w = sine_inputs(t, seed=8)
    a = simulate(P, t, w, IntegratorConfig(dt_s=2.5e-4), form=model.ABSOLUTE).outputs
    r = simulate(P, t, w, IntegratorConfig(dt_s=2.5e-4), form=model.RELATIVE).outputs
    # Only the linear interpolation of (z, zd) vs zdd between samples differs: O((w h)^2).
    assert np.sqrt(np.mean((a - r) ** 2, axis=0)).max() < 1e-4 * np.sqrt(np.mean(a**2, axis=0)).max()


def test_modes_reproduce_the_paper_within_1_5_percent() -> None:
    m = model.modes(P)
    # Sec. 5 of the seed paper: natural 4.11, 8.33, 9.26 Hz; damped 4.10, 8.24, 9.07 Hz.
    assert_allclose(m.undamped_hz, [4.11, 8.33, 9.26], rtol=0.015)
    assert_allclose(m.damped_hz, [4.10, 8.24, 9.07], rtol=0.015)
    assert list(m.undamped_hz) == sorted(m.undamped_hz)
    assert all(0.0 < z < 1.0 for z in m.damping_ratio)
    # Roll is decoupled: the first mode is pure q2, the others have no q2.
    assert abs(m.shapes[1, 0]) == pytest.approx(1.0)
    assert np.abs(m.shapes[1, 1:]).max() < 1e-6


def test_transmissibility_tends_to_one_at_low_frequency() -> None:
    h = model.transmissibility(P, np.array([0.05]))
    for key in ("npts_vertical", "patient_vertical", "npts_roll"):
        assert h[key][0] == pytest.approx(1.0, abs=2e-3)
