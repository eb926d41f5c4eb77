"""Daily exposure A(8), the EU Directive 2002/44/EC action and limit values, the total value of the
axes, and exposure accumulators that combine across interruptions.

.. important::
   The Directive's values protect **adult workers**; ISO 2631-1's health guidance does not cover
   recumbent persons (Clause 7.1). Against a neonate they are *reference lines* used by the
   transport literature (Blaxter et al. 2017), not a verdict (``docs/iso2631.md``).

Formulas
--------
* ``A(8) = a_w sqrt(T / T0)``, ``T0 = 8 h`` (Directive 2002/44/EC Annex, Part B, point 1; ISO
  2631-1:1997 Annex B.3.1, energy equivalence): the 8-hour energy-equivalent acceleration of an
  exposure of duration ``T`` at weighted r.m.s. ``a_w``. ``T`` is the time the vibration was
  measured (a gap is not a zero, and is not counted either).
* The Directive's A(8) is the highest of the per-axis values ``(k_x a_wx, k_y a_wy, k_z a_wz)``
  (Annex, Part B: 1.4 a_wx, 1.4 a_wy, a_wz for seated or standing workers), not their vector sum.
* Total value of the axes, ISO 2631-1:1997 Clause 6.5 Eq. (10):
  ``a_v = sqrt(k_x^2 a_wx^2 + k_y^2 a_wy^2 + k_z^2 a_wz^2)``; for the VDV the same clause gives
  the fourth-root sum ``VDV_v = (sum_i (k_i VDV_i)^4)^(1/4)``.
* Combining records of one axis (ISO 2631-1 Annex B.3.1, Directive Annex Part B): a_w as energy
  over measured time, ``a_w = sqrt(sum_j a_wj^2 T_j / sum_j T_j)``; VDV as a fourth-power sum,
  ``VDV = (sum_j VDV_j^4)^(1/4)``.
* Time above the action value: the measured time during which the 1 s linear running r.m.s.
  (ISO 2631-1 Eq. 2) exceeds ``EU_ACTION_A8_M_S2``; and the exposure time at which A(8) would
  reach the action value at the trip's a_w, ``T_action = T0 (0.5 / a_w)^2``.

k factors for a recumbent body (an assumption, stated in every result): ISO 2631-1:1997 Clause
8.2.2 and 8.2.3 (comfort) give, for a recumbent person measured under the pelvis, ``Wk`` for the
vertical and ``Wd`` for the horizontal axes, all with ``k = 1``; the health guidance (Clause 7)
gives no factors for recumbent persons. :data:`RECUMBENT_K` is therefore 1, 1, 1.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Final, Literal

from ..core.errors import ParameterError

#: Reference duration of the Directive's daily exposure A(8) [s].
A8_REFERENCE_S: Final[float] = 8.0 * 3600.0
#: Directive 2002/44/EC Art. 3(2)(b): whole-body daily exposure action value [m/s^2 A(8)] ...
EU_ACTION_A8_M_S2: Final[float] = 0.5
#: ... or, at the Member State's choice, a vibration dose value [m/s^1.75].
EU_ACTION_VDV_M_S175: Final[float] = 9.1
#: Directive 2002/44/EC Art. 3(2)(a): whole-body daily exposure limit value [m/s^2 A(8)] ...
EU_LIMIT_A8_M_S2: Final[float] = 1.15
#: ... or a vibration dose value [m/s^1.75].
EU_LIMIT_VDV_M_S175: Final[float] = 21.0
#: ISO 2631-1 Clause 8.2.3, recumbent (under the pelvis): k for x, y and z (see module doc).
RECUMBENT_K: Final[tuple[float, float, float]] = (1.0, 1.0, 1.0)
RECUMBENT_K_NOTE: Final[str] = ("k = 1 on every axis: ISO 2631-1:1997 Clause 8.2.3 (comfort, recumbent under the "
                                "pelvis); Clause 7 (health) gives no factors for recumbent persons")

EuZone = Literal["below_action", "above_action", "above_limit", "too_short"]


def _finite_nonneg(value: float, name: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and v >= 0.0):
        raise ParameterError(f"{name} must be finite and >= 0, got {value!r}")
    return v


def a8_m_s2(a_w_m_s2: float, duration_s: float) -> float:
    """Daily exposure A(8) [m/s^2] of ``duration_s`` at weighted r.m.s. ``a_w_m_s2`` (Directive Annex B.1)."""
    a = _finite_nonneg(a_w_m_s2, "a_w_m_s2")
    t = _finite_nonneg(duration_s, "duration_s")
    return a * math.sqrt(t / A8_REFERENCE_S)


def time_to_a8_s(a_w_m_s2: float, a8_target_m_s2: float = EU_ACTION_A8_M_S2) -> float:
    """Exposure time [s] at which A(8) reaches ``a8_target_m_s2`` at constant ``a_w_m_s2`` (inf for 0)."""
    a = _finite_nonneg(a_w_m_s2, "a_w_m_s2")
    if a == 0.0:
        return math.inf
    return A8_REFERENCE_S * (a8_target_m_s2 / a) ** 2


def eu_zone(a8: float, vdv_m_s175: float | None = None) -> EuZone:
    """Where A(8) (and the VDV, when given) sits against the Directive's action and limit values.

    The worse of the two comparisons: the Directive lets a Member State choose either.
    """
    if a8 > EU_LIMIT_A8_M_S2 or (vdv_m_s175 is not None and vdv_m_s175 > EU_LIMIT_VDV_M_S175):
        return "above_limit"
    if a8 > EU_ACTION_A8_M_S2 or (vdv_m_s175 is not None and vdv_m_s175 > EU_ACTION_VDV_M_S175):
        return "above_action"
    return "below_action"


def total_value_m_s2(a_w_m_s2: Iterable[float], k: Iterable[float] | None = None) -> float:
    """ISO 2631-1 Eq. (10): ``sqrt(sum (k_i a_wi)^2)`` over the axes given (k = 1 by default)."""
    a = [float(v) for v in a_w_m_s2]
    ks = [1.0] * len(a) if k is None else [float(v) for v in k]
    if len(ks) != len(a):
        raise ParameterError(f"total value: {len(a)} axes but {len(ks)} k factors")
    return math.sqrt(sum((ki * ai) ** 2 for ki, ai in zip(ks, a, strict=True)))


def total_vdv_m_s175(vdv_m_s175: Iterable[float], k: Iterable[float] | None = None) -> float:
    """ISO 2631-1 Clause 6.5 for the VDV: ``(sum (k_i VDV_i)^4)^(1/4)``."""
    v = [float(x) for x in vdv_m_s175]
    ks = [1.0] * len(v) if k is None else [float(x) for x in k]
    if len(ks) != len(v):
        raise ParameterError(f"total VDV: {len(v)} axes but {len(ks)} k factors")
    return sum((ki * vi) ** 4 for ki, vi in zip(ks, v, strict=True)) ** 0.25


def combine_a_w_m_s2(parts: Iterable[tuple[float, float]]) -> float:
    """a_w of records ``(a_w_m_s2, duration_s)`` taken together: energy over measured time."""
    energy = 0.0
    total_s = 0.0
    for a_w, t in parts:
        energy += float(a_w) ** 2 * float(t)
        total_s += float(t)
    return math.sqrt(energy / total_s) if total_s > 0.0 else 0.0


def combine_vdv_m_s175(parts: Iterable[float]) -> float:
    """VDV of records taken together: the fourth root of the sum of fourth powers."""
    return sum(float(v) ** 4 for v in parts) ** 0.25


class AxisDose:
    """Mergeable exposure of one weighted axis: the sums a_w, VDV, peak and MTVV are made of.

    Pure data (no filter): the caller pushes samples already weighted and multiplied by k
    (:meth:`npts_roll.analysis.iso2631.ExposureMeter.push` returns them). Every field is a sum or
    a maximum over measured samples, so two doses of the same axis add (:meth:`merge`), and the
    whole state is a small dict (:meth:`to_dict`) a journal stores.
    """

    __slots__ = ("above_action_s", "energy_m2_s3", "measured_s", "mtvv_m_s2", "peak_m_s2", "quartic_m4_s7", "samples")

    def __init__(self) -> None:
        #: sum x^2 dt [m^2/s^3]: a_w = sqrt(energy / measured).
        self.energy_m2_s3 = 0.0
        #: sum x^4 dt [m^4/s^7]: VDV = quartic^(1/4) (ISO 2631-1 Eq. 5).
        self.quartic_m4_s7 = 0.0
        self.measured_s = 0.0
        self.peak_m_s2 = 0.0
        #: Largest 1 s linear running r.m.s. (ISO 2631-1 Eq. 4, MTVV).
        self.mtvv_m_s2 = 0.0
        #: Measured time with the 1 s running r.m.s. above EU_ACTION_A8_M_S2 [s].
        self.above_action_s = 0.0
        self.samples = 0

    def add(self, *, sum_sq: float, sum_q4: float, n: int, dt_s: float, peak: float, mtvv: float,
            above_action_n: int) -> None:
        self.energy_m2_s3 += sum_sq * dt_s
        self.quartic_m4_s7 += sum_q4 * dt_s
        self.measured_s += n * dt_s
        self.samples += n
        self.peak_m_s2 = max(self.peak_m_s2, peak)
        self.mtvv_m_s2 = max(self.mtvv_m_s2, mtvv)
        self.above_action_s += above_action_n * dt_s

    def merge(self, other: AxisDose) -> None:
        self.energy_m2_s3 += other.energy_m2_s3
        self.quartic_m4_s7 += other.quartic_m4_s7
        self.measured_s += other.measured_s
        self.samples += other.samples
        self.peak_m_s2 = max(self.peak_m_s2, other.peak_m_s2)
        self.mtvv_m_s2 = max(self.mtvv_m_s2, other.mtvv_m_s2)
        self.above_action_s += other.above_action_s

    @property
    def a_w_m_s2(self) -> float:
        return math.sqrt(self.energy_m2_s3 / self.measured_s) if self.measured_s > 0.0 else 0.0

    @property
    def vdv_m_s175(self) -> float:
        return self.quartic_m4_s7 ** 0.25

    @property
    def crest_factor(self) -> float:
        a = self.a_w_m_s2
        return self.peak_m_s2 / a if a > 0.0 else 0.0

    @property
    def a8_m_s2(self) -> float:
        return a8_m_s2(self.a_w_m_s2, self.measured_s)

    def to_dict(self) -> dict[str, float]:
        return {name: float(getattr(self, name)) for name in self.__slots__}

    @classmethod
    def from_dict(cls, data: Mapping[str, float]) -> AxisDose:
        dose = cls()
        for name in cls.__slots__:
            value = data.get(name, 0.0)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or value < 0:
                raise ParameterError(f"AxisDose.{name} must be a finite number >= 0, got {value!r}")
            setattr(dose, name, int(value) if name == "samples" else float(value))
        return dose

    def summary(self) -> dict[str, float]:
        """The reported figures of this axis (units in the names)."""
        return {
            "a_w_rms_m_s2": self.a_w_m_s2,
            "vdv_m_s175": self.vdv_m_s175,
            "mtvv_linear_m_s2": self.mtvv_m_s2,
            "peak_m_s2": self.peak_m_s2,
            "crest_factor": self.crest_factor,
            "a8_m_s2": self.a8_m_s2,
            "time_above_action_s": self.above_action_s,
            "measured_s": self.measured_s,
        }
