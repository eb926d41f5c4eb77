"""Integrator throughput: streaming and batch RK4 steps per second, against solve_ivp(RK45).

All three integrate the same 20 s of floor input sampled at 1 kHz, in one run, side by side.
solve_ivp gets the same compiled right-hand side (so the ratio measures the stepping, not the
model code) with rtol 1e-6, and is timed over the same span.

    python bench/bench_integrator.py
"""

from __future__ import annotations

import time

import numpy as np
from scipy.integrate import solve_ivp

from npts_roll.core import model
from npts_roll.core.integrate import Integrator, IntegratorConfig, simulate
from npts_roll.core.params import RollParams
from npts_roll.sim.roadgen import sines_motion


def floor_input(t: np.ndarray) -> np.ndarray:
    freqs = (1.5, 4.0, 8.3, 9.1, 15.0, 27.0)
    rng = np.random.default_rng(0)
    return sines_motion(t, heave=[(f, 0.4) for f in freqs], sway=[(f, 0.2) for f in freqs],
                        roll=[(f, 0.5) for f in freqs], rng=rng).model_inputs()


def main() -> None:
    p = RollParams()
    t = np.arange(0.0, 20.0, 1e-3)
    w = floor_input(t)
    cfg = IntegratorConfig(dt_s=1e-3)
    simulate(p, t[:10], w[:10], cfg)  # compile / load the cache outside the timing

    best_batch = min(_timed(lambda: simulate(p, t, w, cfg)) for _ in range(5))
    steps = simulate(p, t, w, cfg).steps

    def stream() -> None:
        integ = Integrator(p, cfg)
        integ.reset(t[0], w[0])
        for i in range(1, t.size):
            integ.step(t[i], w[i])

    best_stream = min(_timed(stream) for _ in range(3))

    pvec = p.as_array()
    out = np.zeros(6)

    def f(ti: float, x: np.ndarray) -> np.ndarray:
        i = min(int(ti * 1000.0), t.size - 2)
        frac = ti * 1000.0 - i
        model.rhs(x, w[i] + frac * (w[i + 1] - w[i]), pvec, model.ABSOLUTE, out)
        return out.copy()

    x0 = model.equilibrium(p, w[0])
    t_ivp = _timed(lambda: solve_ivp(f, (t[0], t[-1]), x0, method="RK45", t_eval=t, rtol=1e-6, atol=1e-9))
    print(f"{'method':<28}{'wall s':>10}{'steps/s':>14}{'x realtime':>12}{'vs RK45':>10}")
    for name, wall in (("batch RK4 (numba)", best_batch), ("streaming RK4 step()", best_stream),
                       ("solve_ivp RK45 (same rhs)", t_ivp)):
        print(f"{name:<28}{wall:10.4f}{steps / wall:14.3g}{20.0 / wall:12.1f}{t_ivp / wall:10.1f}")
    print(f"per step: batch {best_batch / steps * 1e6:.2f} us, streaming {best_stream / steps * 1e6:.2f} us")


def _timed(fn) -> float:  # type: ignore[no-untyped-def]
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
