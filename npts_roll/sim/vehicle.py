"""The ambulance: a linear seven-degree-of-freedom full car and the floor point it carries (``docs/roadgen.md``).

Sprung-body heave, roll about a longitudinal roll axis below the body centre of mass, and
pitch, plus four unsprung corner masses on point-contact tyres, driven by the four SAE road
displacements of :mod:`npts_roll.sim.road` in :data:`~npts_roll.sim.road.CORNERS` order.
:func:`floor_state_space` adds the outputs: vertical, lateral and roll motion of a point on the
floor, with displacement, velocity and acceleration as separate rows (``C``, ``C A``,
``C A^2``), so they are exact samples of one continuous motion.

Axes are SAE J670 (``frames.py``): x forward, y right, z down, roll positive right side down,
pitch positive nose up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.errors import ParameterError
from ._checks import as_float, coerce_floats, non_negative, positive

#: Names of the vehicle's generalized coordinates, in state order (``x = [q, qd]``).
COORDINATES = ("heave", "roll", "pitch", "wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr")
#: Rows of the floor output of :func:`floor_state_space`.
FLOOR_OUTPUTS = (
    "z_m", "zd_m_s", "zdd_m_s2",
    "y_m", "yd_m_s", "ydd_m_s2",
    "theta_rad", "thetad_rad_s", "thetadd_rad_s2",
)


@dataclass(frozen=True)
class VehicleParams:
    """Linear full-car model of a Type III ambulance (Ford E-450 cutaway, ~5000 kg in service).

    Per-corner values are at the wheel (wheel rates). The body rolls about a horizontal
    longitudinal roll axis ``cg_height_above_roll_axis_m`` below its centre of mass and pitches
    about the centre of mass. Sources and reasoning for every default: ``docs/roadgen.md``.
    """

    #: Sprung (body) mass [kg]; 5000 kg total less four unsprung corners.
    sprung_mass_kg: float = 4410.0
    #: Roll moment of inertia of the sprung mass about its own centre of mass [kg m^2].
    roll_inertia_kg_m2: float = 2500.0
    #: Pitch moment of inertia of the sprung mass about its centre of mass [kg m^2].
    pitch_inertia_kg_m2: float = 14000.0
    #: Wheelbase [m] (E-450 cutaway, 158 in).
    wheelbase_m: float = 4.01
    #: Distance from the front axle back to the sprung centre of mass, a [m].
    cg_to_front_axle_m: float = 2.61
    #: Height of the sprung centre of mass above the roll axis [m].
    cg_height_above_roll_axis_m: float = 0.5
    #: Unsprung mass per front corner [kg].
    unsprung_mass_front_kg: float = 85.0
    #: Unsprung mass per rear corner [kg] (half a beam axle with dual wheels).
    unsprung_mass_rear_kg: float = 210.0
    #: Suspension wheel rate per front corner [N/m].
    spring_front_n_per_m: float = 60_000.0
    #: Suspension wheel rate per rear corner [N/m].
    spring_rear_n_per_m: float = 150_000.0
    #: Damping per front corner, at the wheel [N s/m].
    damper_front_ns_per_m: float = 4_000.0
    #: Damping per rear corner, at the wheel [N s/m].
    damper_rear_ns_per_m: float = 8_500.0
    #: Vertical tyre stiffness per front corner (one tyre) [N/m].
    tyre_front_n_per_m: float = 320_000.0
    #: Vertical tyre stiffness per rear corner (a dual pair) [N/m].
    tyre_rear_n_per_m: float = 640_000.0
    #: Front anti-roll bar, body roll against front-axle roll [N m/rad].
    anti_roll_front_nm_per_rad: float = 30_000.0
    #: Rear anti-roll bar [N m/rad].
    anti_roll_rear_nm_per_rad: float = 0.0
    #: Gravitational acceleration [m/s^2]; it makes roll about a low roll axis softer.
    g_m_s2: float = 9.81

    def __post_init__(self) -> None:
        coerce_floats(self)
        for name in ("sprung_mass_kg", "roll_inertia_kg_m2", "pitch_inertia_kg_m2",
                     "wheelbase_m", "unsprung_mass_front_kg", "unsprung_mass_rear_kg",
                     "spring_front_n_per_m", "spring_rear_n_per_m",
                     "tyre_front_n_per_m", "tyre_rear_n_per_m"):
            positive(name, getattr(self, name))
        for name in ("damper_front_ns_per_m", "damper_rear_ns_per_m",
                     "anti_roll_front_nm_per_rad", "anti_roll_rear_nm_per_rad", "g_m_s2"):
            non_negative(name, getattr(self, name))
        if not 0.0 < self.cg_to_front_axle_m < self.wheelbase_m:
            raise ParameterError(
                f"cg_to_front_axle_m={self.cg_to_front_axle_m} must lie between the axles "
                f"(0 < a < wheelbase_m={self.wheelbase_m})"
            )

    @property
    def cg_to_rear_axle_m(self) -> float:
        return self.wheelbase_m - self.cg_to_front_axle_m

    @property
    def total_mass_kg(self) -> float:
        return self.sprung_mass_kg + 2.0 * (self.unsprung_mass_front_kg + self.unsprung_mass_rear_kg)


@dataclass(frozen=True)
class MountPoint:
    """Where on the floor the NPTS (stretcher mount) sits, relative to the body.

    ``x_mount_m``: forward of the sprung centre of mass (negative is behind it).
    ``y_mount_m``: SAE y, to the right of the centreline (the NPTS is slightly left: negative).
    ``floor_height_above_roll_axis_m``: how far the floor is above the roll axis (positive up).
    """

    x_mount_m: float = -0.7
    y_mount_m: float = -0.2
    floor_height_above_roll_axis_m: float = 0.25

    def __post_init__(self) -> None:
        coerce_floats(self)


def vehicle_matrices(
    vehicle: VehicleParams, *, track_width_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mass, damping, stiffness and road-input matrices ``(M, C, K, F)`` of the full car.

    ``M qdd + C qd + K q = F z_road`` with q in :data:`COORDINATES` order (SAE: heave down,
    roll right side down, pitch nose up, wheel displacements down) and ``z_road`` the four SAE
    road displacements (down) in :data:`npts_roll.sim.road.CORNERS` order. Body vertical displacement at a corner
    (x_i, y_i) is ``heave + y_i roll - x_i pitch``. Every spring and damper is written as a
    deflection row ``G`` (deflection = G q) and summed as ``k G^T G``, which keeps K and C
    symmetric by construction.
    """
    track_width_m = as_float("track_width_m", track_width_m)
    positive("track_width_m", track_width_m)
    v = vehicle
    a, b, half = v.cg_to_front_axle_m, v.cg_to_rear_axle_m, 0.5 * track_width_m
    corner_x = (a, a, -b, -b)
    corner_y = (-half, half, -half, half)
    spring = (v.spring_front_n_per_m,) * 2 + (v.spring_rear_n_per_m,) * 2
    damper = (v.damper_front_ns_per_m,) * 2 + (v.damper_rear_ns_per_m,) * 2
    tyre = (v.tyre_front_n_per_m,) * 2 + (v.tyre_rear_n_per_m,) * 2
    unsprung = (v.unsprung_mass_front_kg,) * 2 + (v.unsprung_mass_rear_kg,) * 2

    # Rolling about an axis below the centre of mass moves the centre of mass sideways:
    # parallel-axis term in the inertia, and gravity tips it further (negative stiffness).
    roll_inertia_axis = v.roll_inertia_kg_m2 + v.sprung_mass_kg * v.cg_height_above_roll_axis_m**2
    mass = np.diag([v.sprung_mass_kg, roll_inertia_axis, v.pitch_inertia_kg_m2, *unsprung])

    stiffness = np.zeros((7, 7))
    damping = np.zeros((7, 7))
    forcing = np.zeros((7, 4))
    for i in range(4):
        g = np.zeros(7)
        g[0], g[1], g[2], g[3 + i] = 1.0, corner_y[i], -corner_x[i], -1.0
        stiffness += spring[i] * np.outer(g, g)
        damping += damper[i] * np.outer(g, g)
        stiffness[3 + i, 3 + i] += tyre[i]
        forcing[3 + i, i] = tyre[i]
    for (left, right), bar in (((3, 4), v.anti_roll_front_nm_per_rad),
                               ((5, 6), v.anti_roll_rear_nm_per_rad)):
        # Twist of the bar: body roll minus axle roll, axle roll = (z_right - z_left) / B.
        g = np.zeros(7)
        g[1], g[right], g[left] = 1.0, -1.0 / track_width_m, 1.0 / track_width_m
        stiffness += bar * np.outer(g, g)
    stiffness[1, 1] -= v.sprung_mass_kg * v.g_m_s2 * v.cg_height_above_roll_axis_m
    return mass, damping, stiffness, forcing


def vehicle_state_space(
    vehicle: VehicleParams, *, track_width_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous state matrix A (14x14) and input matrix B (14x4) for ``x = [q, qd]``."""
    mass, damping, stiffness, forcing = vehicle_matrices(vehicle, track_width_m=track_width_m)
    minv = np.linalg.inv(mass)
    a = np.block([[np.zeros((7, 7)), np.eye(7)], [-minv @ stiffness, -minv @ damping]])
    b = np.vstack([np.zeros((7, 4)), minv @ forcing])
    return a, b


def floor_state_space(
    vehicle: VehicleParams, mount: MountPoint, *, track_width_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(A, B, C, D)`` whose outputs are the floor motion in :data:`FLOOR_OUTPUTS` order.

    Position-level rows P act on q only (floor vertical ``z = heave + y roll - x pitch``,
    lateral ``y = h roll`` for a floor h above the roll axis, roll). Velocity rows are ``P A``
    and acceleration rows ``P A^2``: the body is not touched by the road directly, so ``P B``
    and ``P A B`` vanish and D = 0. Each triple is therefore one signal and its exact
    derivatives.
    """
    a, b = vehicle_state_space(vehicle, track_width_m=track_width_m)
    positions = np.zeros((3, 14))
    positions[0, 0:3] = (1.0, mount.y_mount_m, -mount.x_mount_m)
    positions[1, 1] = mount.floor_height_above_roll_axis_m
    positions[2, 1] = 1.0
    rows = []
    for p in positions:
        rows.extend([p, p @ a, p @ a @ a])
    c = np.array(rows)
    # Guard the D = 0 claim above: any road feed-through would break derivative consistency.
    feed = np.vstack([positions @ b, positions @ a @ b])
    assert np.allclose(feed, 0.0), "floor outputs must not feed through from the road"
    return a, b, c, np.zeros((9, 4))


@dataclass(frozen=True)
class Mode:
    """One vibration mode of the vehicle: undamped natural frequency and damping ratio."""

    name: str
    natural_frequency_hz: float
    damping_ratio: float


def vehicle_modes(vehicle: VehicleParams, *, track_width_m: float = 1.7) -> list[Mode]:
    """The seven modes from the eigenvalues of A, lowest first, named by dominant coordinate.

    For a pole s = -zeta w_n +/- j w_n sqrt(1 - zeta^2): w_n = |s|, zeta = -Re(s) / |s|. The
    name is the coordinate holding most of the mode's kinetic energy (body heave, roll, pitch
    or an axle's wheels: ``front_hop``, ``front_tramp``, ``rear_hop``, ``rear_tramp``).
    """
    a, _ = vehicle_state_space(vehicle, track_width_m=track_width_m)
    mass, *_ = vehicle_matrices(vehicle, track_width_m=track_width_m)
    values, vectors = np.linalg.eig(a)
    keep = values.imag >= 0.0
    modes = []
    for s, vec in zip(values[keep], vectors[:, keep].T, strict=True):
        velocities = vec[7:]
        energy = np.real(np.conj(velocities) * (np.diag(mass) * velocities))
        dominant = int(np.argmax(energy))
        name = COORDINATES[dominant]
        if dominant >= 3:
            # Wheels of an axle move together (hop) or against each other (tramp).
            left = 3 if dominant < 5 else 5
            same = np.real(velocities[left] * np.conj(velocities[left + 1])) > 0.0
            name = ("front" if left == 3 else "rear") + ("_hop" if same else "_tramp")
        w = abs(s)
        modes.append(Mode(name, w / (2.0 * np.pi), float(-s.real / w) if w > 0 else 1.0))
    modes.sort(key=lambda m: m.natural_frequency_hz)
    return modes
