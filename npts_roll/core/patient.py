"""The patient's weight: the one parameter that says which patient the numbers are for.

The model's patient mass is ``model.m_kg``, Table 1's 2.55 kg manikin of the paper's road test.
A transport team gives the weight of *this* patient as ``patient.mass_kg`` (a node parameter, a
``replay --patient-kg``, a ``batch`` manifest column, ``npts-roll start-trip --patient-kg``); when
given (> 0) it takes the place of ``model.m_kg`` in the model. When it is not given (0, the
default) the numbers are the manikin's, and every output says so in a caveat of kind
``patient_weight`` (counted by ``--strict``): a figure for a 2.55 kg manikin read as a 0.8 kg
neonate's is a silent wrong number (on the bundled bag the patient's vertical a_w is 2.01 m/s^2
at 0.8 kg and 3.31 at 2.55 kg).

Pure: no rclpy, no clock.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final

from .errors import ParameterError
from .params import ROS_PREFIX, RollParams

#: The parameter's name (node, params files, manifests).
PARAM: Final = "patient.mass_kg"
#: Table 1's patient: the paper's manikin [kg].
MANIKIN_KG: Final[float] = RollParams().m_kg
#: Range a given weight must lie in [kg]: neonates in transport weigh about 0.5 to 5 kg; the
#: bounds leave room on both sides without taking a typo (19 for 1.9, grams for kg) as a weight.
MIN_KG: Final = 0.3
MAX_KG: Final = 10.0
DESCRIPTION: Final = (f"The patient's weight [kg], {MIN_KG:g}-{MAX_KG:g}; when > 0 it takes the place of "
                      f"model.m_kg (applied as a model restart). 0: not given, the numbers are for model.m_kg "
                      f"(Table 1's {MANIKIN_KG:g} kg manikin) and say so.")


def check(value: Any) -> float | None:
    """The weight a ``patient.mass_kg`` value gives [kg], None for 0 (not given); ParameterError else."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(f"{PARAM} must be a number of kg, got {value!r}")
    v = float(value)
    if v == 0.0:
        return None
    if not (math.isfinite(v) and MIN_KG <= v <= MAX_KG):
        raise ParameterError(f"{PARAM} must be 0 (not given) or within [{MIN_KG:g}, {MAX_KG:g}] kg, got {value!r}")
    return v


def info(values: Mapping[str, Any]) -> dict[str, Any]:
    """Which patient a run's numbers are for, from its parameter values (``summary.json`` ``patient``).

    ``mass_kg``: the mass in the model; ``given``: whether ``patient.mass_kg`` gave it.
    """
    given = check(values.get(PARAM, 0.0))
    model_kg = float(values.get(ROS_PREFIX + "m_kg", MANIKIN_KG))
    return {"mass_kg": given if given is not None else model_kg, "given": given is not None,
            "source": PARAM if given is not None else ROS_PREFIX + "m_kg"}


def not_given_text(mass_kg: float) -> str:
    """The caveat of numbers computed without the patient's weight, naming the weight they are for."""
    if math.isclose(mass_kg, MANIKIN_KG, rel_tol=1e-9):
        return f"patient weight not given: figures for the {MANIKIN_KG:g} kg manikin"
    return f"patient weight not given ({PARAM}): figures for model.m_kg = {mass_kg:g} kg"


def caveat_text(values: Mapping[str, Any] | None) -> str | None:
    """:func:`not_given_text` for a run's parameter values, None when the weight was given (or unknown)."""
    if not isinstance(values, Mapping):
        return None
    try:
        i = info(values)
    except ParameterError:
        return None
    return None if i["given"] else not_given_text(float(i["mass_kg"]))


#: The band's prior (``band.*`` parameters): an assumption, stated as one. The paper tuned k and c
#: to its manikin by matching PSDs (Sec. 5), gives no uncertainty for them and none for a neonate;
#: a factor of 2 each way on both, and 0.5-5 kg for a weight not given (neonates in transport),
#: are the defaults until a measurement narrows them.
BAND_DEFAULTS: Final = {"band.k_rel": 2.0, "band.c_rel": 2.0, "band.mass_min_kg": 0.5, "band.mass_max_kg": 5.0}
BAND_DOCS: Final = {
    "band.k_rel": "The band's prior on the mattress stiffness: model.k_n_per_m divided and multiplied by this (>= 1).",
    "band.c_rel": "The band's prior on the mattress damping: model.c_ns_per_m divided and multiplied by this (>= 1).",
    "band.mass_min_kg": "The band's lightest patient when no weight is given [kg].",
    "band.mass_max_kg": "The band's heaviest patient when no weight is given [kg].",
}


@dataclass(frozen=True)
class BandPrior:
    """The box of mattress stiffness, damping and (when not given) weight the patient band spans."""

    k_rel: float = 2.0
    c_rel: float = 2.0
    mass_min_kg: float = 0.5
    mass_max_kg: float = 5.0

    def __post_init__(self) -> None:
        for name in ("k_rel", "c_rel"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and 1.0 <= v <= 100.0):
                raise ParameterError(f"band.{name} must be within [1, 100] (1: no band), got {v!r}")
        lo, hi = self.mass_min_kg, self.mass_max_kg
        for v in (lo, hi):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and MIN_KG <= v <= MAX_KG):
                raise ParameterError(f"band.mass_min_kg and band.mass_max_kg must be within [{MIN_KG:g}, {MAX_KG:g}] kg, "
                                     f"got {v!r}")
        if lo > hi:
            raise ParameterError(f"band.mass_min_kg ({lo:g}) must not exceed band.mass_max_kg ({hi:g})")

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> BandPrior:
        return cls(**{k.split(".", 1)[1]: values.get(k, d) for k, d in BAND_DEFAULTS.items()})

    def as_dict(self, *, mass_given: bool) -> dict[str, Any]:
        return {"k_rel": self.k_rel, "c_rel": self.c_rel,
                "mass_kg": "given" if mass_given else [self.mass_min_kg, self.mass_max_kg],
                "source": "assumption (band.* parameters): a factor of 2 each way on the paper's k and c, tuned to "
                          "its manikin (Sec. 5); 0.5-5 kg for a neonate whose weight is not given"}
