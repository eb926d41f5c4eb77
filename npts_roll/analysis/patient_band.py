"""The band the unknown mattress leaves on the patient's figures: the patient as a base-excited mass.

For a real neonate the mattress's stiffness k and damping c are not known (the paper's 8000 N/m
and 60 N s/m were tuned to its 2.55 kg manikin, Sec. 5), nor always the weight. A single a_w with
three digits reads as if it were measured. :class:`PatientBand` propagates a prior box on
(k, c, m) (:class:`~npts_roll.core.patient.BandPrior`) through the model:

* the NPTS motion is the one the full model predicts (``npts_vertical_m_s2``): the patient is at
  most 5 kg on a 227.5 kg NPTS (Table 1), so its reaction on the NPTS changes that motion by about
  the mass ratio, and the NPTS motion is taken as the patient's base acceleration ``b(t)`` (the
  patient sits on the NPTS's vertical axis; the roll term ``(h - r) q2d^2`` between the two
  points is some 1e-4 m/s^2);
* the patient is the mass m on the spring k and damper c of Eq. (18): ``m z'' + c z' + k z =
  -m b``, so its absolute acceleration is ``a = H(s) b`` with the transmissibility
  ``H(s) = (c s + k) / (m s^2 + c s + k)`` (the textbook base-excited single degree of freedom,
  e.g. Rao, *Mechanical Vibrations*, Sec. 3.6), with the patient's reaction on the NPTS kept
  (:func:`corner_filter`); discretised with the bilinear transform, pre-warped at the mattress's
  natural frequency, run on the model's integration grid (the base interpolated linearly, as
  ``core/integrate.py`` does) and from rest (``a = b``) at every model restart, as the full model
  restarts from static equilibrium; what the base-excited mass does not explain at the nominal
  point is the full model's residual, added unchanged at every point;
* each point of a 3 x 3 (x 3) grid of the box, the corners included, gets the ISO 2631-1 meter the
  replay uses for the patient's vertical axis (Wk, k = 1); the band is the smallest and the
  largest figure over the grid and the nominal point.

The band's corners match full replays with the corner parameters within 0.1 % (a_w, VDV) on the
bundled bag; on the real recording ``test/data/real/test2.bag`` one corner is 2.8 % off
(``test/test_patient_band.py``; ``bench/bench_patient_band.py``).
The lateral axis has no band from the mattress: in the roll-plane model the mattress acts along
the NPTS's vertical axis only (Eq. 18), and the lateral acceleration comes from the roll.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable
from typing import Any, Final

import numpy as np

from ..core.conditioning import ACCEPTED
from ..core.patient import BandPrior
from .filters import sosfilt
from .iso2631 import ExposureMeter, ExposureMetrics

#: Order of the health zones, for a band that straddles some ("between caution and above").
ZONE_ORDER: Final = ("below", "caution", "above")
#: Figures of the patient's vertical axis that get a band.
BAND_FIGURES: Final = ("a_w_rms_m_s2", "vdv_m_s175", "mtvv_exp_m_s2", "vdv_exposure_m_s175")


def transmissibility(k_n_per_m: float, c_ns_per_m: float, m_kg: float, f_hz: np.ndarray) -> np.ndarray:
    """``|H(j 2 pi f)|`` of the base-excited mass: ``sqrt((k^2 + (c w)^2) / ((k - m w^2)^2 + (c w)^2))``."""
    w = 2.0 * np.pi * np.asarray(f_hz, dtype=np.float64)
    return np.sqrt((k_n_per_m**2 + (c_ns_per_m * w) ** 2) / ((k_n_per_m - m_kg * w**2) ** 2 + (c_ns_per_m * w) ** 2))


def _prewarp(wn_rad_s: float, fs_hz: float) -> float:
    """``g`` such that H(g s), bilinear-transformed, has H's response at ``wn`` exactly at the digital ``wn``."""
    return wn_rad_s / (2.0 * fs_hz * math.tan(wn_rad_s / (2.0 * fs_hz)))


def _quadratics(roots: np.ndarray, n: int) -> list[np.ndarray]:
    """``n`` monic quadratics in z^-1 whose roots are ``roots`` (conjugates together; padded with 1)."""
    out: list[np.ndarray] = []
    complex_roots = sorted((r for r in roots if r.imag > 1e-12 * max(1.0, abs(r))), key=lambda r: abs(r))
    real = sorted(float(r.real) for r in roots if abs(r.imag) <= 1e-12 * max(1.0, abs(r)))
    for r in complex_roots:
        out.append(np.array([1.0, -2.0 * r.real, abs(r) ** 2]))
    while len(real) >= 2:
        a, b = real.pop(), real.pop()
        out.append(np.array([1.0, -(a + b), a * b]))
    if real:
        out.append(np.array([1.0, -real.pop(), 0.0]))
    while len(out) < n:
        out.append(np.array([1.0, 0.0, 0.0]))
    return out


def _sos(num_s: np.ndarray, den_s: np.ndarray, fs_hz: float) -> np.ndarray:
    """Second-order sections (scipy's layout) of the bilinear transform of ``num_s / den_s``, DC gain 1.

    Written out (roots mapped by ``z = (2 fs + s) / (2 fs - s)``, the zeros at infinity to z = -1)
    so that a replay never loads scipy.signal (docs/benchmarks.md, start-up).
    """
    c = 2.0 * fs_hz
    zeros = np.roots(num_s) if len(num_s) > 1 else np.array([], dtype=np.complex128)
    poles = np.roots(den_s)
    zd = np.concatenate([(c + zeros) / (c - zeros), -np.ones(len(poles) - len(zeros))])
    pd = (c + poles) / (c - poles)
    n = (len(pd) + 1) // 2
    sections = [np.concatenate([b, a]) for b, a in zip(_quadratics(zd, n), _quadratics(pd, n), strict=True)]
    sos = np.array(sections, dtype=np.float64)
    dc = np.prod(sos[:, :3].sum(axis=1) / sos[:, 3:].sum(axis=1))
    sos[0, :3] /= dc
    return sos


def sdof_filter(k_n_per_m: float, c_ns_per_m: float, m_kg: float, fs_hz: float) -> np.ndarray:
    """The digital ``H(s) = (c s + k) / (m s^2 + c s + k)`` as second-order sections: bilinear,
    pre-warped at ``sqrt(k/m)``."""
    g = _prewarp(math.sqrt(k_n_per_m / m_kg), fs_hz)
    return _sos(np.array([c_ns_per_m * g, k_n_per_m]), np.array([m_kg * g**2, c_ns_per_m * g, k_n_per_m]), fs_hz)


def corner_filter(point: tuple[float, float, float], nominal: tuple[float, float, float], *, M_kg: float,
                  K_n_per_m: float, C_ns_per_m: float, fs_hz: float) -> np.ndarray:
    """The patient's acceleration at ``point`` = (k, c, m) from the NPTS's at ``nominal``, as sections.

    The patient's reaction on the NPTS is kept (the vertical two-mass system): with ``P = m s^2 + c s
    + k``, ``N = c s + k`` and ``Q = (M s^2 + 2 C s + 2 K) P + m s^2 N``, the NPTS's acceleration at
    the point is the nominal one times ``Q0 P / (P0 Q)`` (the floor force the nominal motion
    implies, on the point's system), and the patient's ``N / P`` times that: ``N Q0 / (P0 Q)``. At
    the nominal point it is the transmissibility ``N0 / P0``; its DC gain is 1. Bilinear, pre-warped
    at the point's mattress frequency.
    """
    def polys(k: float, c: float, m: float, g: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = np.array([m * g**2, c * g, k])
        n = np.array([c * g, k])
        base = np.array([M_kg * g**2, 2.0 * C_ns_per_m * g, 2.0 * K_n_per_m])
        q = np.polyadd(np.polymul(base, p), np.polymul(np.array([m * g**2, 0.0, 0.0]), n))
        return p, n, q

    k, c, m = point
    g = _prewarp(math.sqrt(k / m), fs_hz)
    _, n, q = polys(k, c, m, g)
    p0, _, q0 = polys(*nominal, g)
    return _sos(np.polymul(n, q0), np.polymul(p0, q), fs_hz)


def _rest_state(sos: np.ndarray, x0: float) -> np.ndarray:
    """The sections' state at rest under a constant input ``x0`` (direct form II transposed)."""
    zi = np.zeros((sos.shape[0], 2))
    u = x0
    for i, (b0, b1, b2, _, a1, a2) in enumerate(sos):
        y = u * (b0 + b1 + b2) / (1.0 + a1 + a2)
        zi[i, 1] = b2 * u - a2 * y
        zi[i, 0] = b1 * u - a1 * y + zi[i, 1]
        u = y
    return zi


class _Point:
    """One (k, c, m) of the grid: its filter state and its ISO 2631-1 meter."""

    def __init__(self, sos: np.ndarray, k: float, c: float, m: float, fs_hz: float,
                 exposure_duration_s: float | None) -> None:
        self.k, self.c, self.m = k, c, m
        self.sos = sos
        self.zi: np.ndarray | None = None
        self.meter = ExposureMeter(fs_hz, "Wk", k_factor=1.0, exposure_duration_s=exposure_duration_s)

    def filter(self, fine: list[np.ndarray], starts: list[bool], every: int) -> np.ndarray:
        """The point's patient acceleration at the samples, from the base on the fine grid."""
        out = []
        for x, restart in zip(fine, starts, strict=True):
            if self.zi is None or restart:
                self.zi = _rest_state(self.sos, float(x[0]))  # at rest on the base: a = b
            out.append(sosfilt(self.sos, x, self.zi)[every - 1::every])
        return np.concatenate(out)


class PatientBand:
    """The band of the patient's vertical figures over a :class:`BandPrior` box, fed predictions in order.

    ``mass_kg``: the patient's weight when given (the box then has k and c only), None to span the
    prior's weights. Called with each piece of the replay (a record array with ``status`` and
    ``npts_vertical_m_s2``), or :meth:`push` with the columns.
    """

    def __init__(self, prior: BandPrior, *, nominal: tuple[float, float, float], mass_kg: float | None, fs_hz: float,
                 npts: tuple[float, float, float], dt_s: float = 0.001,
                 exposure_duration_s: float | None = None) -> None:
        self.prior = prior
        self.nominal = nominal
        self.mass_given = mass_kg is not None
        k0, c0, _ = nominal
        ks = (k0 / prior.k_rel, k0, k0 * prior.k_rel)
        cs = (c0 / prior.c_rel, c0, c0 * prior.c_rel)
        ms: tuple[float, ...] = (mass_kg,) if mass_kg is not None else (
            prior.mass_min_kg, math.sqrt(prior.mass_min_kg * prior.mass_max_kg), prior.mass_max_kg)
        grid = list(itertools.product(ks, cs, ms))
        M, K, C = npts
        # The model integrates in sub-steps of at most dt_s with the inputs interpolated linearly
        # (core/integrate.py): the filters run on the same grid, the base interpolated the same way.
        self.every = max(1, math.ceil(1.0 / (fs_hz * dt_s) - 1e-9))
        fine_hz = fs_hz * self.every
        self.points = [_Point(corner_filter((k, c, m), nominal, M_kg=M, K_n_per_m=K, C_ns_per_m=C, fs_hz=fine_hz),
                              k, c, m, fs_hz, exposure_duration_s) for k, c, m in [*grid, nominal]]
        self._last: float | None = None
        self._corner = [k in (ks[0], ks[2]) and c in (cs[0], cs[2]) and (len(ms) == 1 or m in (ms[0], ms[2]))
                        for k, c, m in grid] + [False]

    def __call__(self, rec: np.ndarray) -> None:
        self.push(rec["status"], rec["npts_vertical_m_s2"], rec["patient_vertical_m_s2"])

    def push(self, status: np.ndarray, npts_vertical_m_s2: np.ndarray, patient_vertical_m_s2: np.ndarray) -> None:
        base = np.asarray(npts_vertical_m_s2, dtype=np.float64)
        if base.size == 0:
            return
        restart_at = np.flatnonzero(np.asarray(status) != ACCEPTED).tolist()
        fine: list[np.ndarray] = []
        starts: list[bool] = []
        for lo, hi in itertools.pairwise([0, *restart_at, base.size]):
            if hi <= lo:
                continue
            restart = lo in restart_at or self._last is None
            # Each sample interval from the previous sample (none after a restart: held at the first).
            prev = np.concatenate([[base[lo] if restart else self._last], base[lo:hi - 1]])
            frac = np.arange(1, self.every + 1) / self.every
            fine.append((prev[:, None] + (base[lo:hi] - prev)[:, None] * frac[None, :]).ravel())
            starts.append(restart)
            self._last = float(base[hi - 1])
        # What the base-excited mass does not explain at the nominal point (gravity along the tilted
        # mattress axis, the roll terms) is the full model's, kept as it is at every point.
        nominal = self.points[-1].filter(fine, starts, self.every)
        residual = np.asarray(patient_vertical_m_s2, dtype=np.float64) - nominal
        for p in self.points[:-1]:
            p.meter.push(p.filter(fine, starts, self.every) + residual)
        self.points[-1].meter.push(nominal + residual)

    def summary(self) -> dict[str, Any] | None:
        """``summary.json`` ``patient_band``: the prior, the band of each figure, the zone(s), the corners."""
        metrics = [p.meter.metrics for p in self.points]
        if any(m is None for m in metrics):
            return None
        ms: list[ExposureMetrics] = [m for m in metrics if m is not None]
        band = {f: [min(float(getattr(m, f)) for m in ms), max(float(getattr(m, f)) for m in ms)] for f in BAND_FIGURES}
        zones = {m.health_zone for m in ms}
        return {
            "prior": self.prior.as_dict(mass_given=self.mass_given),
            "method": "base-excited mass on the predicted NPTS motion, over a 3-level grid of the prior box",
            "points": len(ms),
            "patient_vertical": {**band, "health_zone": band_zone(zones),
                                 "health_zones": [z for z in (*ZONE_ORDER, "too_short") if z in zones]},
            "sdof_nominal": {f: float(getattr(ms[-1], f)) for f in BAND_FIGURES},
            "corners": [{"k_n_per_m": p.k, "c_ns_per_m": p.c, "m_kg": p.m,
                         **{f: float(getattr(m, f)) for f in ("a_w_rms_m_s2", "vdv_m_s175")}, "health_zone": m.health_zone}
                        for p, m, corner in zip(self.points, ms, self._corner, strict=True) if corner],
        }


def band_zone(zones: Iterable[str]) -> str:
    """The zone a band says: one zone, ``"too_short"``, or ``"between caution and above"`` when it straddles."""
    found = set(zones)
    if "too_short" in found or not found:
        return "too_short"
    ordered = [z for z in ZONE_ORDER if z in found]
    return ordered[0] if len(ordered) == 1 else f"between {ordered[0]} and {ordered[-1]}"
