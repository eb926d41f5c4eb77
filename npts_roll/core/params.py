"""Physical parameters of the roll-plane NPTS model.

Defaults are Table 1 (masses, geometry, inertia) and Sec. 5 (stiffness and damping) of
Gibb et al., "Dynamic Modelling of the Standard Neonatal Patient Transport System using a
Newton-Euler Based Formulation in the Roll Plane" (the seed paper, ``docs/model.md``).

The same YAML layout is read here and by the node (``--ros-args --params-file``)::

    /**/roll_node:
      ros__parameters:
        model.M_kg: 227.5
        ...

A flat mapping ``{M_kg: 227.5, ...}`` (as written by ``npts-roll fit --out``) is accepted too.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from .errors import ParameterError

#: Prefix of the model parameters among the node's ROS parameters.
ROS_PREFIX = "model."
#: Node name under which the parameters live in a ``--params-file`` YAML.
NODE_NAME = "roll_node"


def _described(default: float, description: str) -> Any:
    """A field whose description the node's parameter descriptors and docs/topics.md read."""
    return dataclasses.field(default=default, metadata={"description": description})


@dataclass(frozen=True)
class RollParams:
    """Masses, geometry and suspension of the roll model (SI units, names carry them).

    Attributes mirror the paper's symbols: ``M_kg`` (M), ``m_kg`` (m), ``r_m`` (r), ``h_m`` (h),
    ``d_m`` (d), ``Ix_kg_m2`` (I_x), ``K_n_per_m`` (K), ``k_n_per_m`` (k), ``C_ns_per_m`` (C),
    ``c_ns_per_m`` (c), ``g_m_s2`` (g).
    """

    #: Mass of NPTS and stretcher, M [kg] (Table 1).
    M_kg: float = _described(227.50, "Mass of NPTS and stretcher, M [kg] (Table 1).")
    #: Mass of the patient, m [kg] (Table 1).
    m_kg: float = _described(2.55, "Mass of the patient, m [kg] (Table 1).")
    #: Initial height of the NPTS centre of mass above the floor pivot, r [m] (Table 1).
    r_m: float = _described(0.43, "Initial height of the NPTS centre of mass above the floor pivot, r [m] (Table 1).")
    #: Initial height of the patient above the floor pivot, h [m] (Table 1).
    h_m: float = _described(0.6, "Initial height of the patient above the floor pivot, h [m] (Table 1).")
    #: Lateral distance from the centre of mass to each floor attachment, d [m] (Table 1).
    d_m: float = _described(0.23, "Lateral distance from the centre of mass to each floor attachment, d [m] (Table 1).")
    #: Roll moment of inertia about the NPTS centre of mass, I_x [kg m^2] (Table 1).
    Ix_kg_m2: float = _described(9.40, "Roll moment of inertia about the NPTS centre of mass, I_x [kg m^2] (Table 1).")
    #: Stiffness of each of the two floor attachments, K [N/m] (Sec. 5).
    K_n_per_m: float = _described(330000.0, "Stiffness of each of the two floor attachments, K [N/m] (Sec. 5).")
    #: Stiffness of the mattress, k [N/m] (Sec. 5).
    k_n_per_m: float = _described(8000.0, "Stiffness of the mattress, k [N/m] (Sec. 5).")
    #: Damping of each of the two floor attachments, C [N s/m] (Sec. 5).
    C_ns_per_m: float = _described(1700.0, "Damping of each of the two floor attachments, C [N s/m] (Sec. 5).")
    #: Damping of the mattress, c [N s/m] (Sec. 5).
    c_ns_per_m: float = _described(60.0, "Damping of the mattress, c [N s/m] (Sec. 5).")
    #: Gravitational acceleration g [m/s^2].
    g_m_s2: float = _described(9.81, "Gravitational acceleration g [m/s^2].")

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParameterError(f"{f.name} must be a number, got {value!r}")
            if not math.isfinite(float(value)):
                raise ParameterError(f"{f.name} must be finite, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        for name in ("M_kg", "m_kg", "r_m", "h_m", "d_m", "Ix_kg_m2", "K_n_per_m", "k_n_per_m"):
            if getattr(self, name) <= 0.0:
                raise ParameterError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("C_ns_per_m", "c_ns_per_m", "g_m_s2"):
            if getattr(self, name) < 0.0:
                raise ParameterError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.h_m <= self.r_m:
            raise ParameterError(
                f"h_m ({self.h_m} m) must be greater than r_m ({self.r_m} m): the patient lies "
                "above the NPTS centre of mass"
            )
        # The static deflections must leave the bodies above the floor pivot, or the lever arms
        # (r - q1 + z) of Eqs. (15) and (24) change sign and the model is meaningless.
        deflection_m = (self.M_kg + self.m_kg) * self.g_m_s2 / (2.0 * self.K_n_per_m)
        if deflection_m >= 0.5 * self.r_m:
            raise ParameterError(
                f"K_n_per_m={self.K_n_per_m} is too soft: the static deflection "
                f"{deflection_m:.3f} m exceeds half of r_m={self.r_m} m"
            )

    # --- conversions -------------------------------------------------------------------------

    def as_array(self) -> np.ndarray:
        """The parameters as the float64 vector the compiled kernels take (order of ``fields``)."""
        return np.array([getattr(self, f.name) for f in fields(self)], dtype=np.float64)

    def to_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    def replace(self, **changes: float) -> RollParams:
        """A validated copy with some values changed."""
        unknown = set(changes) - set(names())
        if unknown:
            raise ParameterError(f"unknown model parameter(s): {', '.join(sorted(unknown))}")
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> RollParams:
        """Build from a flat mapping; keys may carry the node's ``model.`` prefix."""
        clean: dict[str, Any] = {}
        for key, value in values.items():
            name = key[len(ROS_PREFIX):] if key.startswith(ROS_PREFIX) else key
            clean[name] = value
        unknown = set(clean) - set(names())
        if unknown:
            raise ParameterError(
                f"unknown model parameter(s): {', '.join(sorted(unknown))}; "
                f"known: {', '.join(names())}"
            )
        return cls(**clean)


def names() -> tuple[str, ...]:
    """Field names of :class:`RollParams`, in kernel order."""
    return tuple(f.name for f in fields(RollParams))
