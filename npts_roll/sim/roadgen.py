"""Synthetic ambulance floor motion for road tests of the NPTS (``docs/roadgen.md``).

The chain, one module per thing modelled:

1. **Road** (:mod:`npts_roll.sim.road`): two coherent ISO 8608 wheel tracks, the rear axle
   delayed by ``wheelbase / v``.
2. **Vehicle** (:mod:`npts_roll.sim.vehicle`): a linear seven-degree-of-freedom full car and the
   floor point it carries.
3. **Floor** (:mod:`npts_roll.sim.floor`): the :class:`~npts_roll.sim.floor.FloorMotion` the
   model consumes.

This module joins them: :func:`road_floor_motion` integrates the full car with scipy's exact
first-order-hold discretization (``scipy.signal.cont2discrete(method="foh")`` then ``dlsim``),
started at its exact periodic steady state, so the record has no start-up transient; and it
holds the seed paper's scenario (:func:`arterial_floor_motion`).

Road elevations are up positive (ISO 8608) and enter the vehicle as ``z_road = -elevation``.

References
----------
G. F. Franklin, J. D. Powell, M. L. Workman, *Digital Control of Dynamic Systems*, 3rd ed.,
1998, pp. 204-206 (first-order-hold discretization).
"""

from __future__ import annotations

import numpy as np
from scipy import signal

from ..core.errors import ParameterError
from .floor import FloorMotion, sines_motion
from .road import RoadSpec, road_input
from .vehicle import FLOOR_OUTPUTS, MountPoint, VehicleParams, floor_state_space

# sines_motion is the other floor-motion source; it stays importable from here for callers that
# build their test inputs next to a road's.
__all__ = [
    "ARTERIAL_DURATION_S", "ARTERIAL_ROAD_CLASS", "ARTERIAL_SPEED_M_S", "FloorMotion", "MountPoint",
    "RoadSpec", "VehicleParams", "arterial_floor_motion", "arterial_road_spec", "road_floor_motion",
    "sines_motion",
]


def _periodic_dlsim(
    system: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float], u: np.ndarray
) -> np.ndarray:
    """Outputs of a stable discrete system driven by one period of a periodic input, started
    at the periodic steady state, so the record is stationary from its first sample.

    With ``x[k+1] = Ad x[k] + Bd u[k]`` and u of period N, the periodic state satisfies
    ``x0 = Ad^N x0 + s`` where s is the state after one period from rest.
    """
    ad, bd, cd, dd, dt = system
    _, _, x_rest = signal.dlsim((ad, bd, cd, dd, dt), u)
    s = ad @ x_rest[-1] + bd @ u[-1]
    x0 = np.linalg.solve(np.eye(ad.shape[0]) - np.linalg.matrix_power(ad, u.shape[0]), s)
    _, y, _ = signal.dlsim((ad, bd, cd, dd, dt), u, x0=x0)
    return np.asarray(y)


def road_floor_motion(
    spec: RoadSpec,
    vehicle: VehicleParams,
    mount: MountPoint,
    rng: np.random.Generator,
) -> FloorMotion:
    """Floor motion at ``mount`` of ``vehicle`` driving the ISO 8608 road ``spec``.

    The road is drawn from ``rng`` (:func:`npts_roll.sim.road.road_input`), the full car is discretized exactly
    for road inputs that are linear between samples (first-order hold) at ``spec.fs_hz``, and
    started at its periodic steady state. Lateral motion comes from roll about the roll axis
    only (no steering or cross-slope excitation).
    """
    road = road_input(spec, rng, wheelbase_m=vehicle.wheelbase_m)
    a, b, c, d = floor_state_space(vehicle, mount, track_width_m=spec.track_width_m)
    if np.max(np.linalg.eigvals(a).real) >= 0.0:
        raise ParameterError(
            "the vehicle is not stable (roll stiffness below m g h?); check VehicleParams"
        )
    ad, bd, cd, dd, _ = signal.cont2discrete((a, b, c, d), 1.0 / spec.fs_hz, method="foh")
    y = _periodic_dlsim((ad, bd, cd, dd, 1.0 / spec.fs_hz), road.as_sae_inputs())
    col = {name: y[:, i] for i, name in enumerate(FLOOR_OUTPUTS)}
    return FloorMotion(
        t_s=road.t_s,
        z_m=col["z_m"], zd_m_s=col["zd_m_s"], zdd_m_s2=col["zdd_m_s2"],
        ydd_m_s2=col["ydd_m_s2"],
        theta_rad=col["theta_rad"], thetad_rad_s=col["thetad_rad_s"],
        thetadd_rad_s2=col["thetadd_rad_s2"],
        y_m=col["y_m"], yd_m_s=col["yd_m_s"],
    )


# --- the paper's scenario -------------------------------------------------------------------

#: Speed of the "high-speed arterial road" scenario: 70 km/h.
ARTERIAL_SPEED_M_S = 70.0 / 3.6
#: Road class of the scenario (ISO 8608): see docs/roadgen.md for why.
ARTERIAL_ROAD_CLASS = "C"
#: Length of the seed paper's road-test record [s].
ARTERIAL_DURATION_S = 278.0


def arterial_road_spec(
    *, duration_s: float = ARTERIAL_DURATION_S, fs_hz: float = 500.0
) -> RoadSpec:
    """The seed paper's "high-speed arterial road": ISO 8608 class C at 70 km/h."""
    return RoadSpec(
        road_class=ARTERIAL_ROAD_CLASS,
        speed_m_s=ARTERIAL_SPEED_M_S,
        duration_s=duration_s,
        fs_hz=fs_hz,
    )


def arterial_floor_motion(
    rng: np.random.Generator, *, duration_s: float = ARTERIAL_DURATION_S, fs_hz: float = 500.0
) -> FloorMotion:
    """Floor motion of the default ambulance at the default NPTS mount on the arterial road."""
    return road_floor_motion(
        arterial_road_spec(duration_s=duration_s, fs_hz=fs_hz), VehicleParams(), MountPoint(), rng
    )
