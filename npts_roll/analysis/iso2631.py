"""ISO 2631-1 frequency weighting and whole-body vibration exposure metrics.

.. important::
   ISO 2631-1 was written for seated, standing and recumbent **adults**. Its weightings come
   from adult data and its Annex B health guidance caution zone mainly from seated adults;
   nothing in the standard is calibrated for a recumbent neonate on a transport-incubator
   mattress. For this project the numbers below are *indicators* for comparing road profiles,
   suspensions and mattresses, never a verdict on a patient's safety (``docs/iso2631.md``).

Frequency weightings (ISO 2631-1:1997 Annex A, parameters exact as tabulated in ISO 8041)
-----------------------------------------------------------------------------------------
``W(s) = K * Hh(s) * Hl(s) * Ht(s) * Hs(s)`` with ``w_i = 2 pi f_i`` and

* band-limiting high pass ``Hh = s^2 / (s^2 + w1 s / Q1 + w1^2)``, f1 = 0.4 Hz, Q1 = 1/sqrt(2);
* band-limiting low pass ``Hl = w2^2 / (s^2 + w2 s / Q2 + w2^2)``, f2 = 100 Hz, Q2 = 1/sqrt(2);
* acceleration-velocity transition
  ``Ht = (1 + s / w3) / (1 + s / (Q4 w4) + s^2 / w4^2)``;
* upward step ``Hs = (s^2 + w5 s / Q5 + w5^2) / (s^2 + w6 s / Q6 + w6^2)`` (gain ``(f5/f6)^2``
  at DC and 1 at high frequency: the form that reproduces ISO 8041's tabulated values).

======  =====  =====  ====  =====  ====  =====  ====  ===
name    f3 Hz  f4 Hz  Q4    f5 Hz  Q5    f6 Hz  Q6    K
======  =====  =====  ====  =====  ====  =====  ====  ===
Wk      12.5   12.5   0.63  2.37   0.91  3.35   0.91  1
Wd      2.0    2.0    0.63  inf    -     inf    -     1
Wj      inf    inf    -     3.75   0.91  5.32   0.91  1
======  =====  =====  ====  =====  ====  =====  ====  ===

Source used for the table: ISO 8041 parameter table as reproduced in the Larson Davis HVM200
Reference Manual, Table 3.1 "Parameters and transfer functions of the frequency weightings
(source: ISO 8041)", and GOST R 59701.1-2022 Fig. C.1 (Wk program); see ``docs/iso2631.md``.
Wk applies to vertical (z) vibration, Wd to horizontal (x, y), Wj to vertical vibration under
the head of a recumbent person.

Digital realisation
-------------------
The weighting is a cascade of biquads (``scipy.signal.sosfilt``'s recursion, compiled here; four for Wk,
three for Wd, Wj). The two low-corner
sections (high pass at f1, upward step at f5/f6, all below 6 Hz) use the bilinear transform
with pre-warping, exact to ``O((pi f/fs)^2)`` there. The two sections whose effect reaches
80 Hz (low pass at f2, a-v transition) use *magnitude-matched* biquads: poles by the matched-z
mapping ``z = exp(s_p / fs)`` and the numerator by least squares on ``|H|^2`` over
``[0, min(f2, 0.45 fs)]`` (the approach of M. Vicanek, "Matched Second Order Digital Filters",
2016, extended from three match points to a least-squares fit). The bilinear transform
squeezes everything up to infinity into Nyquist: even pre-warped section by section it is
1.4 % off at 80 Hz at fs = 1 kHz, 9 % at 400 Hz, and cannot place the 100 Hz corner at all at
200 Hz. The matched design keeps ``|W|`` within 4.5e-5 of the analog weighting over 0.5-80 Hz
at 1 kHz, 1.5e-3 at 400 Hz and 2.7e-2 at 200 Hz (worst near 65 Hz; below 16 Hz 0.9 %), see the
table in ``docs/iso2631.md``. Its phase is the analog phase plus a constant time advance of
about one sample (residual 0.1 deg at 1 kHz, 11 deg at 80 Hz for 200 Hz): a pure time shift
changes no r.m.s., VDV, MTVV or peak value.

Band-limited below 200 Hz
-------------------------
From ``fs = 2 f2 = 200 Hz`` up (:data:`FULL_BAND_FS_HZ`, with a relative tolerance of
:data:`RATE_TOLERANCE` for rates estimated from stamps) the whole ISO 2631-1 health band
0.5-80 Hz is weighted. Below it the weighting is evaluated up to a *band limit*
:func:`band_limit_hz` ``= 0.4 fs`` (80 Hz at 200 Hz, so the two rules meet): the matched
sections are fitted over ``[0, 0.45 fs]``, and the upward step, whose bilinear image is up to
9 % off at 20 Hz, is magnitude-matched too; the digital ``|W|`` then stays within 2.7 % of the
analog weighting over ``0.5 Hz .. band limit`` for every rate from :data:`MIN_FS_HZ` = 20 Hz
to 200 Hz, the bound already accepted at 200 Hz (``docs/iso2631.md``). Above 0.4 fs a real IMU's own anti-alias filter is already
rolling off, so what the sensor reports there is not the vibration either. The metrics carry
the band limit (``ExposureMetrics.band_limit_hz``, ``full_band``): a metric over 0.5-20 Hz is
not the standard's 0.5-80 Hz number, and callers say so once. Below 20 Hz (a band under 8 Hz)
:class:`~npts_roll.core.errors.ParameterError` is raised.

Exposure metrics (ISO 2631-1:1997 Clause 6 and Annex B)
-------------------------------------------------------
:class:`ExposureMeter` streams the weighted r.m.s. a_w (Eq. 1), the running r.m.s. with
linear integration over tau (Eq. 2) and with exponential averaging (Eq. 3, ISO 8041), their
maxima (MTVV, Eq. 4), the vibration dose value VDV (Eq. 5), peak, crest factor, and compares
them with the Annex B health guidance caution zone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.errors import ParameterError
from .filters import bilinear_biquad as _bilinear_biquad
from .filters import first_order as _first_order
from .filters import sosfilt as _sosfilt
from .spectra import as_finite_samples

FloatArray = NDArray[np.float64]
#: "too_short": the record is shorter than :data:`MIN_DURATION_S`, so no verdict (appended last:
#: the published codes of the other three stay 0, 1, 2).
HealthZone = Literal["below", "caution", "above", "too_short"]

#: Sampling rate from which the whole 0.5-80 Hz band is weighted [Hz]: twice the 100 Hz band limit f2.
FULL_BAND_FS_HZ: Final[float] = 200.0
#: Lowest sampling rate the weighting filters accept [Hz]; below FULL_BAND_FS_HZ the metrics are band-limited.
MIN_FS_HZ: Final[float] = 20.0
#: Relative tolerance on those two rates: a 200 Hz sensor whose stamps say 199.9998 Hz is a 200 Hz sensor.
RATE_TOLERANCE: Final[float] = 1e-3
#: Below FULL_BAND_FS_HZ the weighting is trusted up to this fraction of the sampling rate.
BAND_LIMIT_FRACTION: Final[float] = 0.4
#: The ISO 2631-1 health band [Hz] (Sec. 6.4 and Annex B).
ISO_BAND_HZ: Final[tuple[float, float]] = (0.5, 80.0)
#: ISO 2631-1 Sec. 6.2: the basic (r.m.s.) method is normally sufficient up to this crest factor.
CREST_FACTOR_LIMIT: Final[float] = 9.0
#: Annex B health guidance caution zone, Eq. (B.1) boundaries at 8 h [m/s^2] (Fig. B.1).
HGCZ_LOWER_8H_M_S2: Final[float] = 0.45
HGCZ_UPPER_8H_M_S2: Final[float] = 0.9
#: Annex B caution zone in vibration dose value [m/s^1.75] (B.3.1).
HGCZ_VDV_LOWER_M_S175: Final[float] = 8.5
HGCZ_VDV_UPPER_M_S175: Final[float] = 17.0
#: Fig. B.1 spans daily exposures of 10 min to 24 h; durations outside are clamped to it [s], and
#: the metrics say so (``ExposureMetrics.hgcz_clamped``).
HGCZ_MIN_DURATION_S: Final[float] = 600.0
HGCZ_MAX_DURATION_S: Final[float] = 86400.0
_EIGHT_HOURS_S: Final[float] = 8.0 * 3600.0
#: Shortest record whose metrics are a verdict [s]. ISO 2631-1:1997 clause 5.5 (duration of
#: measurement) asks for a duration "sufficient to ensure reasonable statistical precision"; its
#: note gives, for stationary random vibration and an error under 3 dB at 90 % confidence, 108 s
#: for a lower limiting frequency of 1 Hz and 227 s for 0.5 Hz, the lower end of the health band
#: (ISO_BAND_HZ). Below it the values are provisional and the verdict is "too_short".
MIN_DURATION_S: Final[float] = 227.0

_Q_BUTTERWORTH: Final[float] = 1.0 / math.sqrt(2.0)


@dataclass(frozen=True)
class WeightingParams:
    """Parameters of one ISO 8041 / ISO 2631-1 Annex A frequency weighting.

    ``inf`` for f3/f4 (f5/f6) means the weighting has no a-v transition (upward step).
    """

    name: str
    f3_hz: float
    f4_hz: float
    q4: float
    f5_hz: float
    q5: float
    f6_hz: float
    q6: float
    gain: float = 1.0
    f1_hz: float = 0.4
    q1: float = _Q_BUTTERWORTH
    f2_hz: float = 100.0
    q2: float = _Q_BUTTERWORTH

    def __post_init__(self) -> None:
        for name in ("f1_hz", "f2_hz", "f3_hz", "f4_hz", "f5_hz", "f6_hz", "q1", "q2", "q4", "q5", "q6", "gain"):
            value = getattr(self, name)
            if math.isnan(value) or value <= 0.0:
                raise ParameterError(f"WeightingParams {self.name}: {name} must be > 0, got {value!r}")
        if math.isinf(self.f3_hz) != math.isinf(self.f4_hz) or math.isinf(self.f5_hz) != math.isinf(self.f6_hz):
            raise ParameterError(
                f"WeightingParams {self.name}: f3/f4 and f5/f6 must be finite or infinite in pairs"
            )
        if not self.f1_hz < self.f2_hz:
            raise ParameterError(f"WeightingParams {self.name}: need f1_hz < f2_hz")

    @property
    def has_transition(self) -> bool:
        return math.isfinite(self.f3_hz)

    @property
    def has_step(self) -> bool:
        return math.isfinite(self.f5_hz)


_INF = math.inf
#: The weightings this module provides, from the ISO 8041 parameter table (see module docstring).
WEIGHTINGS: Final[dict[str, WeightingParams]] = {
    "Wk": WeightingParams("Wk", f3_hz=12.5, f4_hz=12.5, q4=0.63, f5_hz=2.37, q5=0.91, f6_hz=3.35, q6=0.91),
    "Wd": WeightingParams("Wd", f3_hz=2.0, f4_hz=2.0, q4=0.63, f5_hz=_INF, q5=1.0, f6_hz=_INF, q6=1.0),
    "Wj": WeightingParams("Wj", f3_hz=_INF, f4_hz=_INF, q4=1.0, f5_hz=3.75, q5=0.91, f6_hz=5.32, q6=0.91),
}


def weighting_params(name: str) -> WeightingParams:
    """Parameters of weighting ``name`` (``"Wk"``, ``"Wd"`` or ``"Wj"``, any letter case)."""
    if isinstance(name, str):
        for key, params in WEIGHTINGS.items():
            if key.lower() == name.strip().lower():
                return params
    raise ParameterError(
        f"unknown frequency weighting {name!r}; choose one of {sorted(WEIGHTINGS)} "
        "(Wk vertical, Wd horizontal, Wj vertical under the head of a recumbent person)"
    )


def is_full_band(fs_hz: float) -> bool:
    """Whether weighting at ``fs_hz`` covers the whole 0.5-80 Hz band (within RATE_TOLERANCE)."""
    return float(fs_hz) >= FULL_BAND_FS_HZ * (1.0 - RATE_TOLERANCE)


def band_limit_hz(fs_hz: float) -> float:
    """Top of the band the weighting at ``fs_hz`` covers [Hz]: 80 Hz from 200 Hz up, else 0.4 fs."""
    fs = _check_fs(fs_hz)
    return ISO_BAND_HZ[1] if is_full_band(fs) else BAND_LIMIT_FRACTION * fs


# An analog section: (numerator, denominator) polynomial coefficients in s, highest power first.
_Section = tuple[FloatArray, FloatArray]


def _poly(*coefficients: float) -> FloatArray:
    return np.array(coefficients, dtype=np.float64)


def _highpass(w1: float, q1: float) -> _Section:
    return _poly(1.0, 0.0, 0.0), _poly(1.0, w1 / q1, w1 * w1)


def _lowpass(w2: float, q2: float) -> _Section:
    return _poly(0.0, 0.0, w2 * w2), _poly(1.0, w2 / q2, w2 * w2)


def _transition(w3: float, w4: float, q4: float) -> _Section:
    # (1 + s/w3) / (1 + s/(Q4 w4) + s^2/w4^2), scaled by w4^2 so the denominator is monic.
    return _poly(0.0, w4 * w4 / w3, w4 * w4), _poly(1.0, w4 / q4, w4 * w4)


def _step(w5: float, q5: float, w6: float, q6: float) -> _Section:
    return _poly(1.0, w5 / q5, w5 * w5), _poly(1.0, w6 / q6, w6 * w6)


def _analog_sections(p: WeightingParams) -> list[_Section]:
    two_pi = 2.0 * math.pi
    sections = [_highpass(two_pi * p.f1_hz, p.q1), _lowpass(two_pi * p.f2_hz, p.q2)]
    if p.has_transition:
        sections.append(_transition(two_pi * p.f3_hz, two_pi * p.f4_hz, p.q4))
    if p.has_step:
        sections.append(_step(two_pi * p.f5_hz, p.q5, two_pi * p.f6_hz, p.q6))
    return sections


def analog_weighting(name: str) -> tuple[FloatArray, FloatArray]:
    """Analog weighting ``W(s) = b(s) / a(s)``: coefficients in s, highest power first.

    ``W(j 2 pi f)`` is the ISO 2631-1 Annex A transfer function including the gain K.
    """
    p = weighting_params(name)
    b = _poly(p.gain)
    a = _poly(1.0)
    for num, den in _analog_sections(p):
        b = np.asarray(np.polymul(b, num), dtype=np.float64)
        a = np.asarray(np.polymul(a, den), dtype=np.float64)
    return np.trim_zeros(b, "f"), a


def magnitude(name: str, f_hz: ArrayLike) -> FloatArray:
    """Exact analog ``|W(f)|`` of weighting ``name`` at frequencies ``f_hz`` [Hz] (same shape)."""
    p = weighting_params(name)
    s = 2j * math.pi * np.asarray(f_hz, dtype=np.float64)
    h = np.full(s.shape, p.gain, dtype=np.complex128)
    # Section by section, not as one degree-8 polynomial, for accuracy far from the band.
    for num, den in _analog_sections(p):
        h *= np.polyval(num, s) / np.polyval(den, s)
    return np.asarray(np.abs(h), dtype=np.float64)


def _prewarp(f_hz: float, fs_hz: float) -> float:
    """Analog angular frequency the bilinear transform maps onto ``f_hz`` exactly [rad/s]."""
    return 2.0 * fs_hz * math.tan(math.pi * f_hz / fs_hz)


def _matched_biquad(section: _Section, fs_hz: float, f_fit_hz: float) -> FloatArray:
    """Biquad with matched-z poles and a least-squares ``|H|^2``-matched minimum-phase numerator.

    With ``phi = sin^2(w/2)``, any real numerator ``B(z) = b0 + b1/z + b2/z^2`` has
    ``|B|^2 = B0 (1 - phi) + B1 phi + 4 B2 phi (1 - phi)`` where ``B0 = (b0+b1+b2)^2``,
    ``B1 = (b0-b1+b2)^2`` and ``B2 = -4 b0 b2`` (Vicanek 2016, Sec. 2). That is linear in
    (B0, B1, B2), so matching ``|H_analog|^2 |A(z)|^2`` over a frequency grid is a linear
    least-squares problem; the b's then follow in closed form.
    """
    num, den = section
    poles_z = np.exp(np.roots(den) / fs_hz)
    a = np.real(np.poly(poles_z))
    f = np.concatenate(([0.0], np.geomspace(0.05, f_fit_hz, 300)))
    w = 2.0 * math.pi * f / fs_hz
    s = 2j * math.pi * f
    target = np.abs(np.polyval(num, s) / np.polyval(den, s)) ** 2
    a_mag2 = np.abs(a[0] + a[1] * np.exp(-1j * w) + a[2] * np.exp(-2j * w)) ** 2
    y = target * a_mag2
    phi = np.sin(w / 2.0) ** 2
    basis = np.stack((1.0 - phi, phi, 4.0 * phi * (1.0 - phi)), axis=1)
    # Relative error is what the ISO tolerances bound, so weight each equation by 1/y.
    keep = y > 0.0
    weight = 1.0 / y[keep]
    coef, *_ = np.linalg.lstsq(basis[keep] * weight[:, None], y[keep] * weight, rcond=None)
    big_b0, big_b1, big_b2 = (float(c) for c in coef)
    # |B(1)|^2 and |B(-1)|^2 cannot be negative; round-off at an exact zero can make them so.
    r0 = math.sqrt(max(big_b0, 0.0))
    r1 = math.sqrt(max(big_b1, 0.0))
    for total, b1 in (((r0 + r1) / 2.0, (r0 - r1) / 2.0), ((r0 - r1) / 2.0, (r0 + r1) / 2.0)):
        disc = total * total + big_b2
        if disc >= 0.0:
            root = math.sqrt(disc)
            # The larger root as b0 puts the zeros inside the unit circle (minimum phase).
            b0 = (total + root) / 2.0 if total >= 0.0 else (total - root) / 2.0
            return np.array([b0, b1, total - b0, a[0], a[1], a[2]], dtype=np.float64)
    raise RuntimeError(  # pragma: no cover - a fit that is not a squared magnitude is a bug here
        f"matched biquad at fs={fs_hz} Hz has no real spectral factor (B={coef}); please report"
    )


def design_sos(name: str, fs_hz: float) -> FloatArray:
    """Second-order sections of digital weighting ``name`` at ``fs_hz`` (see module docstring)."""
    p = weighting_params(name)
    fs = _check_fs(fs_hz)
    two_pi = 2.0 * math.pi
    f_fit_hz = min(p.f2_hz, 0.45 * fs)
    rows = [
        _bilinear_biquad(_highpass(_prewarp(p.f1_hz, fs), p.q1), fs),
        _matched_biquad(_lowpass(two_pi * p.f2_hz, p.q2), fs, f_fit_hz),
    ]
    if p.has_transition:
        rows.append(_matched_biquad(_transition(two_pi * p.f3_hz, two_pi * p.f4_hz, p.q4), fs, f_fit_hz))
    if p.has_step and not is_full_band(fs):
        # Below 200 Hz the step's corners (2.4-5.3 Hz) are no longer far below Nyquist and its
        # bilinear image is bent (9 % off at 20 Hz); the matched design keeps it within 0.3 %.
        rows.append(_matched_biquad(_step(two_pi * p.f5_hz, p.q5, two_pi * p.f6_hz, p.q6), fs, f_fit_hz))
    elif p.has_step:
        # One warping factor for both corners, taken at their geometric mean, keeps the step's
        # DC gain (f5/f6)^2 exact; warping each corner separately would shift it slightly.
        fc_hz = math.sqrt(p.f5_hz * p.f6_hz)
        c = _prewarp(fc_hz, fs) / (two_pi * fc_hz)
        rows.append(_bilinear_biquad(_step(c * two_pi * p.f5_hz, p.q5, c * two_pi * p.f6_hz, p.q6), fs))
    sos = np.vstack(rows)
    sos[0, :3] *= p.gain
    return sos


def _check_fs(fs_hz: float) -> float:
    if isinstance(fs_hz, bool) or not isinstance(fs_hz, (int, float, np.number)):
        raise ParameterError(f"fs_hz must be a number, got {fs_hz!r}")
    fs = float(fs_hz)
    if not math.isfinite(fs) or fs < MIN_FS_HZ * (1.0 - RATE_TOLERANCE):
        raise ParameterError(
            f"fs_hz={fs_hz!r} is below the {MIN_FS_HZ:g} Hz minimum for ISO 2631-1 weighting: the usable "
            f"band would end below {BAND_LIMIT_FRACTION * MIN_FS_HZ:g} Hz, under the 4-9 Hz body modes; "
            f"record at {MIN_FS_HZ:g} Hz or more ({FULL_BAND_FS_HZ:g} Hz for the whole 0.5-80 Hz band)"
        )
    return fs


class WeightingFilter:
    """Streaming digital ISO 2631-1 frequency weighting (see module docstring for the design).

    ``push`` filters a chunk and keeps the filter state, so pushing a record in any chunks
    gives the same output as :meth:`apply` on the whole record.
    """

    def __init__(self, name: str, fs_hz: float) -> None:
        self._params = weighting_params(name)
        self._fs_hz = _check_fs(fs_hz)
        self._sos = design_sos(self._params.name, self._fs_hz)
        # scipy's sosfilt wants a writable buffer, so callers get a read-only view instead.
        self._sos_view = self._sos.view()
        self._sos_view.setflags(write=False)
        self._zi = np.zeros((self._sos.shape[0], 2))

    @property
    def name(self) -> str:
        return self._params.name

    @property
    def fs_hz(self) -> float:
        return self._fs_hz

    @property
    def params(self) -> WeightingParams:
        return self._params

    @property
    def band_limit_hz(self) -> float:
        """Top of the band this filter weights correctly [Hz] (:func:`band_limit_hz`)."""
        return band_limit_hz(self._fs_hz)

    @property
    def sos(self) -> FloatArray:
        """Second-order sections (``scipy.signal.sosfilt`` layout, read-only)."""
        return self._sos_view

    def reset(self) -> None:
        """Return the filter to rest (zero state)."""
        self._zi[:] = 0.0

    def push(self, x: ArrayLike) -> FloatArray:
        """Weighted samples of chunk ``x`` (same unit as ``x``), continuing from the last chunk."""
        data = as_finite_samples(x, f"WeightingFilter({self.name}).push", consequence="a filter state once NaN stays NaN")
        return _sosfilt(self._sos, np.ascontiguousarray(data), self._zi)

    def apply(self, x: ArrayLike) -> FloatArray:
        """Weighted samples of a whole record from rest; the streaming state is not touched."""
        data = as_finite_samples(x, f"WeightingFilter({self.name}).apply", consequence="a filter state once NaN stays NaN")
        return _sosfilt(self._sos, np.ascontiguousarray(data), np.zeros_like(self._zi))

    def frequency_response(self, f_hz: ArrayLike) -> NDArray[np.complex128]:
        """Complex response of the digital filter at ``f_hz`` [Hz]."""
        from scipy import signal  # the design tools only, not a replay's path

        f = np.asarray(f_hz, dtype=np.float64)
        _, h = signal.sosfreqz(self._sos, worN=np.atleast_1d(f), fs=self._fs_hz)
        return np.asarray(h, dtype=np.complex128).reshape(f.shape)


def hgcz_bounds_m_s2(duration_s: float) -> tuple[float, float]:
    """Annex B Eq. (B.1) caution-zone boundaries for a daily exposure ``duration_s`` [m/s^2].

    ``a_w T^(1/2)`` is constant along each boundary, through 0.45 and 0.9 m/s^2 at 8 h; the
    duration is clamped to Fig. B.1's 10 min .. 24 h. (The alternative Eq. (B.2), with
    ``a_w T^(1/4)`` constant, is not implemented.)
    """
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ParameterError(f"exposure duration must be finite and > 0 s, got {duration_s!r}")
    t_s = min(max(duration_s, HGCZ_MIN_DURATION_S), HGCZ_MAX_DURATION_S)
    scale = math.sqrt(_EIGHT_HOURS_S / t_s)
    return HGCZ_LOWER_8H_M_S2 * scale, HGCZ_UPPER_8H_M_S2 * scale


def _zone(value: float, lower: float, upper: float) -> HealthZone:
    if value < lower:
        return "below"
    if value <= upper:
        return "caution"
    return "above"


@dataclass(frozen=True)
class ExposureMetrics:
    """ISO 2631-1 exposure metrics of a weighted acceleration record (SI units in the names).

    Every acceleration value is ``k_factor`` times the frequency-weighted acceleration (Sec.
    7.2.3 multiplying factor). ``health_zone`` uses the r.m.s. comparison while the crest
    factor is at most 9 and the VDV comparison above it (Sec. 6.2 and Annex B.3.1).
    Indicators only for a recumbent neonate: see the module docstring.
    """

    weighting: str
    a_w_rms_m_s2: float
    running_rms_linear_m_s2: float
    running_rms_exp_m_s2: float
    mtvv_linear_m_s2: float
    mtvv_exp_m_s2: float
    vdv_m_s175: float
    peak_m_s2: float
    crest_factor: float
    duration_s: float
    k_factor: float
    tau_s: float
    exposure_duration_s: float
    vdv_exposure_m_s175: float
    hgcz_lower_m_s2: float
    hgcz_upper_m_s2: float
    health_zone_rms: HealthZone
    health_zone_vdv: HealthZone
    basic_method_valid: bool
    health_method: Literal["rms", "vdv"]
    health_zone: HealthZone
    #: The metrics cover ``0.5 Hz .. band_limit_hz`` (weighted: :func:`band_limit_hz`; unweighted:
    #: Nyquist) [Hz].
    band_limit_hz: float
    #: Whether that is the whole ISO 2631-1 band 0.5-80 Hz (always False unweighted below 160 Hz).
    full_band: bool
    #: The record is shorter than :data:`MIN_DURATION_S` (ISO 2631-1 clause 5.5): every value is a
    #: running one, and ``health_zone``, ``health_zone_rms`` and ``health_zone_vdv`` are all
    #: "too_short": no field carries a verdict the record cannot support.
    provisional: bool = False
    #: The exposure duration was outside Fig. B.1's 10 min .. 24 h, so the caution-zone bounds are
    #: those of its nearer end, not of Eq. (B.1) at that duration.
    hgcz_clamped: bool = False


class ExposureMeter:
    """Streaming ISO 2631-1 exposure metrics of one acceleration axis.

    Parameters
    ----------
    fs_hz:
        Sampling rate [Hz]; with a weighting at least :data:`MIN_FS_HZ`, and below
        :data:`FULL_BAND_FS_HZ` the metrics are band-limited (``band_limit_hz``).
    weighting:
        ``"Wk"``, ``"Wd"``, ``"Wj"``, or ``None`` / ``"none"`` for an input that is already
        weighted (or a deliberately unweighted evaluation).
    k_factor:
        ISO 2631-1 Sec. 7.2.3 multiplying factor (health, seated: 1.4 for x and y, 1.0 for z).
    tau_s:
        Integration time of the running r.m.s. [s]; the standard recommends 1 s.
    exposure_duration_s:
        Daily exposure the record stands for, for the health guidance comparison; ``None`` uses
        the measured duration. The VDV is extrapolated to it as ``VDV (T_exp/T)^(1/4)``, the
        stationary-vibration scaling of ISO 2631-1 Sec. 6.3.2.

    Equations (ISO 2631-1:1997, x = k a_w(t), dt = 1/fs, samples held over dt):

    * overall r.m.s. ``sqrt(mean(x^2))`` (Eq. 1);
    * linear running r.m.s. ``sqrt(sum(x^2 over the last N = round(tau fs) samples) / N)``
      (Eq. 2), with zero before the first sample;
    * exponential running r.m.s. ``ms_n = alpha ms_(n-1) + (1 - alpha) x_n^2`` with
      ``alpha = exp(-dt/tau)``, the exact solution of Eq. 3 (ISO 8041 "slow", tau = 1 s) for a
      sample-and-hold input, from ``ms = 0``;
    * MTVV: maximum of each running r.m.s. (Eq. 4);
    * ``VDV = (sum(x^4) dt)^(1/4)`` [m/s^1.75] (Eq. 5);
    * crest factor ``max|x| / a_w`` (Sec. 6.2).

    Memory is constant: the linear running r.m.s. keeps a ring of N squared samples, every
    other quantity is a scalar accumulator.
    """

    def __init__(
        self,
        fs_hz: float,
        weighting: str | None = "Wk",
        *,
        k_factor: float = 1.0,
        tau_s: float = 1.0,
        exposure_duration_s: float | None = None,
    ) -> None:
        if isinstance(fs_hz, bool) or not isinstance(fs_hz, (int, float, np.number)):
            raise ParameterError(f"ExposureMeter.fs_hz must be a number, got {fs_hz!r}")
        if not (math.isfinite(fs_hz) and fs_hz > 0.0):
            raise ParameterError(f"ExposureMeter.fs_hz must be finite and > 0, got {fs_hz!r}")
        if not (math.isfinite(k_factor) and k_factor > 0.0):
            raise ParameterError(f"ExposureMeter.k_factor must be finite and > 0, got {k_factor!r}")
        if not (math.isfinite(tau_s) and tau_s > 0.0):
            raise ParameterError(f"ExposureMeter.tau_s must be finite and > 0 s, got {tau_s!r}")
        if exposure_duration_s is not None and not (math.isfinite(exposure_duration_s) and exposure_duration_s > 0.0):
            raise ParameterError(
                f"ExposureMeter.exposure_duration_s must be None or finite and > 0 s, got {exposure_duration_s!r}"
            )
        self._fs_hz = float(fs_hz)
        self._filter: WeightingFilter | None
        if weighting is None or (isinstance(weighting, str) and weighting.strip().lower() == "none"):
            self._filter = None
        else:
            self._filter = WeightingFilter(weighting, self._fs_hz)
        self._k = float(k_factor)
        self._tau_s = float(tau_s)
        self._exposure_duration_s = exposure_duration_s
        self._n_window = round(self._tau_s * self._fs_hz)
        if self._n_window < 1:
            raise ParameterError(
                f"ExposureMeter: tau_s={tau_s} s is shorter than one sample at {fs_hz} Hz"
            )
        alpha = math.exp(-1.0 / (self._tau_s * self._fs_hz))
        self._exp_b = np.array([1.0 - alpha])
        self._exp_a = np.array([1.0, -alpha])
        self._ring = np.zeros(self._n_window)
        self._exp_zi = np.zeros(1)
        self.reset()

    @property
    def fs_hz(self) -> float:
        return self._fs_hz

    @property
    def band_limit_hz(self) -> float:
        """Top of the band the metrics cover [Hz]: the weighting's band limit, or Nyquist unweighted."""
        return 0.5 * self._fs_hz if self._filter is None else self._filter.band_limit_hz

    @property
    def full_band(self) -> bool:
        """Whether the metrics cover the whole 0.5-80 Hz ISO 2631-1 band."""
        return self.band_limit_hz >= ISO_BAND_HZ[1]

    @property
    def weighting(self) -> str:
        """Name of the weighting applied, ``"none"`` for an unweighted meter."""
        return "none" if self._filter is None else self._filter.name

    def reset(self) -> None:
        """Forget every sample and return the weighting filter to rest."""
        if self._filter is not None:
            self._filter.reset()
        self._n = 0
        self._sum_sq = 0.0
        self._sum_q4 = 0.0
        self._peak = 0.0
        self._ring[:] = 0.0
        self._head = 0
        self._win_sum = 0.0
        self._since_resum = 0
        self._ms_lin = 0.0
        self._ms_lin_max = 0.0
        self._exp_zi[:] = 0.0
        self._ms_exp = 0.0
        self._ms_exp_max = 0.0

    def push(self, acc_m_s2: ArrayLike) -> FloatArray:
        """Add acceleration samples [m/s^2]; return the weighted samples times ``k_factor``."""
        return self._push(acc_m_s2, None)[0]

    def _push(self, acc_m_s2: ArrayLike, lin: list[FloatArray] | None) -> tuple[FloatArray, FloatArray]:
        """The weighted samples and the exponential mean squares; ``lin`` collects the linear window sums.

        (:class:`~npts_roll.analysis.time_history.RunningMeter` returns them as a time history.)
        """
        x = as_finite_samples(acc_m_s2, "ExposureMeter.push", consequence="a filter state once NaN stays NaN")
        if x.size == 0:
            return x, x
        y = x.copy() if self._filter is None else self._filter.push(x)
        if self._k != 1.0:
            y *= self._k
        sq = y * y
        self._n += y.size
        self._sum_sq += float(np.sum(sq))
        self._sum_q4 += float(np.sum(sq * sq))
        self._peak = max(self._peak, float(np.max(np.abs(y))))
        ms_exp = _first_order(float(self._exp_b[0]), float(self._exp_a[1]), sq, self._exp_zi)
        self._ms_exp = float(ms_exp[-1])
        self._ms_exp_max = max(self._ms_exp_max, float(np.max(ms_exp)))
        # Blocks of at most one window keep each cumulative sum short, bounding the rounding
        # carried between exact re-sums of the ring.
        for start in range(0, sq.size, self._n_window):
            sums = self._push_linear(sq[start : start + self._n_window])
            if lin is not None:
                lin.append(sums)
        return y, ms_exp

    def _push_linear(self, sq: FloatArray) -> FloatArray:
        n_win = self._n_window
        idx = (self._head + np.arange(sq.size)) % n_win
        leaving = self._ring[idx]
        sums = self._win_sum + np.cumsum(sq - leaving)
        self._ring[idx] = sq
        self._head = (self._head + sq.size) % n_win
        self._since_resum += sq.size
        self._ms_lin_max = max(self._ms_lin_max, float(np.max(sums)) / n_win)
        if self._since_resum >= n_win:
            self._win_sum = float(np.sum(self._ring))
            self._since_resum = 0
        else:
            self._win_sum = float(sums[-1])
        # Subtracting the leaving square can leave -1e-19 after a loud transient; a mean
        # square is never negative.
        self._ms_lin = max(self._win_sum, 0.0) / n_win
        return sums

    @property
    def duration_s(self) -> float:
        return self._n / self._fs_hz

    @property
    def metrics(self) -> ExposureMetrics | None:
        """Metrics of everything pushed since construction or :meth:`reset`; ``None`` before."""
        if self._n == 0:
            return None
        duration_s = self.duration_s
        a_w = math.sqrt(self._sum_sq / self._n)
        vdv = (self._sum_q4 / self._fs_hz) ** 0.25
        crest = self._peak / a_w if a_w > 0.0 else 0.0
        exposure_s = duration_s if self._exposure_duration_s is None else self._exposure_duration_s
        vdv_exposure = vdv * (exposure_s / duration_s) ** 0.25
        lower, upper = hgcz_bounds_m_s2(exposure_s)
        zone_rms = _zone(a_w, lower, upper)
        zone_vdv = _zone(vdv_exposure, HGCZ_VDV_LOWER_M_S175, HGCZ_VDV_UPPER_M_S175)
        basic_ok = crest <= CREST_FACTOR_LIMIT
        provisional = duration_s < MIN_DURATION_S
        zone: HealthZone = "too_short" if provisional else (zone_rms if basic_ok else zone_vdv)
        if provisional:  # no verdict in any field: a reader of health_zone_rms alone sees none either
            zone_rms = zone_vdv = "too_short"
        return ExposureMetrics(
            weighting=self.weighting,
            a_w_rms_m_s2=a_w,
            running_rms_linear_m_s2=math.sqrt(self._ms_lin),
            running_rms_exp_m_s2=math.sqrt(max(self._ms_exp, 0.0)),
            mtvv_linear_m_s2=math.sqrt(max(self._ms_lin_max, 0.0)),
            mtvv_exp_m_s2=math.sqrt(max(self._ms_exp_max, 0.0)),
            vdv_m_s175=vdv,
            peak_m_s2=self._peak,
            crest_factor=crest,
            duration_s=duration_s,
            k_factor=self._k,
            tau_s=self._tau_s,
            exposure_duration_s=exposure_s,
            vdv_exposure_m_s175=vdv_exposure,
            hgcz_lower_m_s2=lower,
            hgcz_upper_m_s2=upper,
            health_zone_rms=zone_rms,
            health_zone_vdv=zone_vdv,
            basic_method_valid=basic_ok,
            health_method="rms" if basic_ok else "vdv",
            health_zone=zone,
            band_limit_hz=self.band_limit_hz,
            full_band=self.full_band,
            provisional=provisional,
            hgcz_clamped=not HGCZ_MIN_DURATION_S <= exposure_s <= HGCZ_MAX_DURATION_S,
        )
