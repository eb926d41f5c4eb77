"""A trip's patient weights: the segments of a trip over which one weight was in the model.

The patient's weight (:mod:`npts_roll.core.patient`) is given when a trip starts or at any time
during it. Each weight in force starts a :class:`PatientSegment`, which keeps the patient's own
:class:`~npts_roll.analysis.exposure_limits.AxisDose` per patient axis over that segment, so a
trip's report can say which weights its totals cover and what each segment contributed. The
trip's totals are the sums over all segments (the node's model restarts at a change, and so does
the trip's weighting: the filters start at rest, as after a gap).

Pure data, JSON-ready (:meth:`PatientSegment.to_dict`), stored with the trip's state.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, Final

from ..core import patient
from ..core.errors import ParameterError
from .exposure_limits import AxisDose

#: The axes a segment keeps its own dose of (the patient's; attribute names of TRIP_AXES).
SEGMENT_AXES: Final = ("patient_vertical", "patient_lateral")


class PatientSegment:
    """The part of a trip with one patient weight in the model."""

    __slots__ = ("doses", "from_stamp_ns", "given", "mass_kg", "set_wall_ns")

    def __init__(self, mass_kg: float, given: bool, *, set_wall_ns: int | None = None) -> None:
        if not (isinstance(mass_kg, (int, float)) and math.isfinite(mass_kg) and mass_kg > 0):
            raise ParameterError(f"a trip segment's patient mass must be > 0 kg, got {mass_kg!r}")
        self.mass_kg = float(mass_kg)
        self.given = bool(given)
        #: Host wall time the weight was applied [ns since the epoch]; None when not known.
        self.set_wall_ns = set_wall_ns
        #: Stamp of the segment's first sample [ns]; None until one arrives.
        self.from_stamp_ns: int | None = None
        self.doses = {axis: AxisDose() for axis in SEGMENT_AXES}

    def same_patient(self, mass_kg: float, given: bool) -> bool:
        return self.given == bool(given) and math.isclose(self.mass_kg, mass_kg, rel_tol=1e-12)

    @property
    def measured_s(self) -> float:
        return self.doses["patient_vertical"].measured_s

    def to_dict(self) -> dict[str, Any]:
        return {"mass_kg": self.mass_kg, "given": self.given, "set_wall_ns": self.set_wall_ns,
                "from_stamp_ns": self.from_stamp_ns, "doses": {a: d.to_dict() for a, d in self.doses.items()}}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PatientSegment:
        seg = cls(data.get("mass_kg"), bool(data.get("given")), set_wall_ns=data.get("set_wall_ns"))  # type: ignore[arg-type]
        seg.from_stamp_ns = data.get("from_stamp_ns")
        for axis in SEGMENT_AXES:
            if axis in (data.get("doses") or {}):
                seg.doses[axis] = AxisDose.from_dict(data["doses"][axis])
        return seg

    def summary(self) -> dict[str, Any]:
        v = self.doses["patient_vertical"]
        return {"mass_kg": self.mass_kg, "given": self.given, "set_wall_ns": self.set_wall_ns,
                "from_stamp_ns": self.from_stamp_ns, "measured_s": v.measured_s, "a_w_rms_m_s2": v.a_w_m_s2,
                "vdv_m_s175": v.vdv_m_s175, "lateral_a_w_rms_m_s2": self.doses["patient_lateral"].a_w_m_s2}


def covered(segments: Sequence[PatientSegment]) -> list[PatientSegment]:
    """The segments a trip's figures stand on: those with measured time, and the one in force."""
    return [s for i, s in enumerate(segments) if s.measured_s > 0 or i == len(segments) - 1]


def weights_caveats(segments: Sequence[PatientSegment]) -> list[str]:
    """What a trip's figures must say about the weights they stand on (none when one weight was given)."""
    measured = [s for s in segments if s.measured_s > 0] or list(segments[-1:])
    out: list[str] = []
    missing = [s for s in measured if not s.given]
    if missing:
        text = patient.not_given_text(missing[0].mass_kg)
        if len(missing) < len(measured):
            text += f" over {sum(s.measured_s for s in missing):.1f} s of the trip"
        out.append(text)
    weights = list(dict.fromkeys(round(s.mass_kg, 6) for s in measured))
    if len(weights) > 1:
        out.append("the totals cover several patient weights: " + ", ".join(
            f"{s.mass_kg:g} kg{'' if s.given else ' (not given)'} for {s.measured_s:.1f} s" for s in measured))
    return out
