"""Synthetic ambulance floor motion for road tests of the NPTS (``docs/roadgen.md``).

Three stages, each usable on its own:

1. **Road.** Two parallel wheel tracks (left and right) with the ISO 8608 displacement PSD
   ``Gd(n) = Gd(n0) (n / n0)^-w`` [m^3], ``n0 = 0.1`` cycles/m, and the cross-spectrum of an
   isotropic road surface between tracks ``B`` apart (Kamash and Robson 1978). Spectral
   synthesis: complex Gaussian Fourier coefficients, one inverse FFT per track, so each track is
   a stationary Gaussian process, periodic over the record. Seen from a vehicle at speed ``v``
   the temporal PSD is ``G(f) = Gd(f / v) / v``. The rear axle sees the front tracks delayed by
   ``wheelbase / v`` (an exact fractional delay, applied as a phase shift in the spectrum).
2. **Vehicle.** A linear seven-degree-of-freedom full car: sprung-body heave, roll about a
   longitudinal roll axis below the body centre of mass, and pitch, plus four unsprung corner
   masses on point-contact tyres. Integrated with scipy's exact first-order-hold discretization
   (``scipy.signal.cont2discrete(method="foh")`` then ``dlsim``), started at its exact periodic
   steady state, so the record has no start-up transient.
3. **Floor.** Vertical, lateral and roll motion of a point on the floor. Displacement, velocity
   and acceleration are separate rows of the discrete state-space output (``C``, ``C A``,
   ``C A^2``), so they are exact samples of one continuous motion; nothing is differentiated
   numerically.

Axes are SAE J670 (``frames.py``): x forward, y right, z down, roll positive right side down,
pitch positive nose up. Road elevations are reported as ISO 8608 reports them (up positive) and
enter the vehicle as ``z_road = -elevation``.

:func:`sines_motion` builds analytic sums of sines with exact derivatives, for tests that need a
floor motion with known content.

References
----------
ISO 8608:2016, *Mechanical vibration -- Road surface profiles -- Reporting of measured data*.
C. J. Dodds, J. D. Robson, "The description of road surface roughness", *J. Sound Vib.* 31(2),
1973; K. M. A. Kamash, J. D. Robson, "The application of isotropy in road surface modelling",
*J. Sound Vib.* 57(1), 1978 (isotropic surface, coherence between parallel tracks).
P. Mucka, "Simulated road profiles according to ISO 8608 in vibration analysis", *J. Testing
and Evaluation* 46(1), 2018 (which classes real roads fall in).
G. F. Franklin, J. D. Powell, M. L. Workman, *Digital Control of Dynamic Systems*, 3rd ed.,
1998, pp. 204-206 (first-order-hold discretization).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from scipy import signal, special

from ..core.errors import ParameterError

#: ISO 8608 reference spatial frequency n0 [cycles/m].
N0_CYCLES_PER_M = 0.1
#: ISO 8608 road classes, smoothest first.
ROAD_CLASSES = ("A", "B", "C", "D", "E", "F", "G", "H")
#: ISO 8608 class A geometric-mean degree of roughness Gd(n0) [m^3]; each class is 4x the last.
GD_N0_CLASS_A_M3 = 16e-6

#: Names of the vehicle's generalized coordinates, in state order (``x = [q, qd]``).
COORDINATES = ("heave", "roll", "pitch", "wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr")
#: Order of the four road inputs (front left, front right, rear left, rear right).
CORNERS = ("fl", "fr", "rl", "rr")
#: Rows of the floor output of :func:`floor_state_space`.
FLOOR_OUTPUTS = (
    "z_m", "zd_m_s", "zdd_m_s2",
    "y_m", "yd_m_s", "ydd_m_s2",
    "theta_rad", "thetad_rad_s", "thetadd_rad_s2",
)


# --- validation helpers ---------------------------------------------------------------------


def _as_float(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ParameterError(f"{name} must be a number, got {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise ParameterError(f"{name} must be finite, got {value!r}")
    return out


def _positive(name: str, value: float) -> None:
    if value <= 0.0:
        raise ParameterError(f"{name} must be > 0, got {value!r}")


def _non_negative(name: str, value: float) -> None:
    if value < 0.0:
        raise ParameterError(f"{name} must be >= 0, got {value!r}")


def _coerce_floats(obj: Any, skip: tuple[str, ...] = ()) -> None:
    """Turn every numeric field of a frozen dataclass into a finite float (or raise)."""
    for f in fields(obj):
        if f.name in skip:
            continue
        object.__setattr__(obj, f.name, _as_float(f.name, getattr(obj, f.name)))


# --- road -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class RoadSpec:
    """What road is driven, how fast, for how long, sampled how often.

    ``road_class`` is the ISO 8608 class 'A' (smoothest) to 'H'; lower case is accepted.
    ``track_width_m`` is the lateral spacing of the two wheel tracks: it sets the coherence
    between the left and right profiles and the tyres' lever arm in roll. The spatial band
    ``[n_min, n_max]`` defaults to ISO 8608's 0.011-2.83 cycles/m (wavelengths 0.35-91 m);
    components above the sampling Nyquist frequency ``fs_hz / (2 speed_m_s)`` are left out.
    """

    road_class: str
    speed_m_s: float
    duration_s: float
    fs_hz: float
    track_width_m: float = 1.7
    #: ISO 8608 waviness w (slope of the log-log PSD); 2 is the standard's fitted value.
    waviness: float = 2.0
    n_min_cycles_per_m: float = 0.011
    n_max_cycles_per_m: float = 2.83

    def __post_init__(self) -> None:
        if not isinstance(self.road_class, str) or self.road_class.upper() not in ROAD_CLASSES:
            raise ParameterError(
                f"road_class must be one of {', '.join(ROAD_CLASSES)} (ISO 8608), "
                f"got {self.road_class!r}"
            )
        object.__setattr__(self, "road_class", self.road_class.upper())
        _coerce_floats(self, skip=("road_class",))
        for name in ("speed_m_s", "duration_s", "fs_hz", "track_width_m", "waviness",
                     "n_min_cycles_per_m", "n_max_cycles_per_m"):
            _positive(name, getattr(self, name))
        if self.n_max_cycles_per_m <= self.n_min_cycles_per_m:
            raise ParameterError(
                f"n_max_cycles_per_m ({self.n_max_cycles_per_m}) must exceed "
                f"n_min_cycles_per_m ({self.n_min_cycles_per_m})"
            )
        if self.n_samples < 16:
            raise ParameterError(
                f"duration_s * fs_hz = {self.duration_s * self.fs_hz:g} samples; need at least 16"
            )
        if self.n_min_cycles_per_m >= self.nyquist_cycles_per_m:
            raise ParameterError(
                f"fs_hz={self.fs_hz} at speed_m_s={self.speed_m_s} resolves spatial frequencies "
                f"only up to {self.nyquist_cycles_per_m:.4g} cycles/m, below n_min_cycles_per_m="
                f"{self.n_min_cycles_per_m}; raise fs_hz"
            )
        if not np.any(self.band_mask(self.spatial_frequencies_cycles_per_m())):
            raise ParameterError(
                f"a {self.length_m:.1f} m road has no Fourier component inside "
                f"{self.n_min_cycles_per_m}-{self.n_max_cycles_per_m} cycles/m; "
                "lengthen duration_s or widen the band"
            )

    @property
    def gd_n0_m3(self) -> float:
        """ISO 8608 degree of roughness Gd(n0) of the class, its geometric mean [m^3]."""
        return iso8608_gd_n0_m3(self.road_class)

    @property
    def n_samples(self) -> int:
        return round(self.duration_s * self.fs_hz)

    @property
    def dx_m(self) -> float:
        """Distance travelled per sample [m]."""
        return self.speed_m_s / self.fs_hz

    @property
    def length_m(self) -> float:
        """Length of road in the record (one period of the synthesized profile) [m]."""
        return self.n_samples * self.dx_m

    @property
    def nyquist_cycles_per_m(self) -> float:
        return 0.5 / self.dx_m

    def spatial_frequencies_cycles_per_m(self) -> np.ndarray:
        """The rFFT grid of the record, k / length_m for k = 0 .. n_samples // 2 [cycles/m]."""
        return np.fft.rfftfreq(self.n_samples, d=self.dx_m)

    def band_mask(self, n_cycles_per_m: np.ndarray) -> np.ndarray:
        """Which frequencies carry road content: inside the band and below Nyquist."""
        n = np.asarray(n_cycles_per_m, dtype=float)
        return (
            (n >= self.n_min_cycles_per_m)
            & (n <= self.n_max_cycles_per_m)
            & (n < self.nyquist_cycles_per_m)
        )


def iso8608_gd_n0_m3(road_class: str) -> float:
    """ISO 8608 geometric-mean degree of roughness Gd(n0) [m^3] of class 'A'..'H'.

    A 16e-6, B 64e-6, C 256e-6, D 1024e-6, ... : ``16e-6 * 4**i`` for class index i. The class
    limits are these values divided and multiplied by 2.
    """
    key = road_class.upper() if isinstance(road_class, str) else road_class
    if key not in ROAD_CLASSES:
        raise ParameterError(f"road_class must be one of {', '.join(ROAD_CLASSES)}, got {road_class!r}")
    return GD_N0_CLASS_A_M3 * 4.0 ** ROAD_CLASSES.index(key)


def iso8608_psd_m3(
    n_cycles_per_m: np.ndarray | float, road_class: str, *, waviness: float = 2.0
) -> np.ndarray:
    """One-sided displacement PSD Gd(n) = Gd(n0) (n / n0)^-w of an ISO 8608 class [m^3].

    ``n`` in cycles/m, must be > 0. The temporal PSD at speed v is ``Gd(f / v) / v`` [m^2/Hz].
    """
    n = np.asarray(n_cycles_per_m, dtype=float)
    if np.any(n <= 0.0):
        raise ParameterError("spatial frequencies must be > 0 cycles/m")
    return iso8608_gd_n0_m3(road_class) * (n / N0_CYCLES_PER_M) ** (-float(waviness))


def isotropic_coherence(
    n_cycles_per_m: np.ndarray | float, track_width_m: float, *, waviness: float = 2.0
) -> np.ndarray:
    """Normalized cross-spectrum rho(n) between two tracks of an isotropic road surface.

    For an isotropic surface whose single-track PSD falls as n^-w, the cross-spectrum of two
    parallel tracks a distance B apart is real and equals rho(n) Gd(n) with

        rho = 2^(1 - nu) / Gamma(nu) * x^nu K_nu(x),   x = 2 pi n B,   nu = w / 2,

    (K_nu the modified Bessel function of the second kind); for w = 2 this is ``x K_1(x)``.
    rho -> 1 for wavelengths much longer than B and -> 0 for short ones. The magnitude-squared
    coherence that ``scipy.signal.coherence`` estimates is ``rho**2``. Derived from the
    isotropy hypothesis of Dodds and Robson (1973), Kamash and Robson (1978).
    """
    n = np.asarray(n_cycles_per_m, dtype=float)
    nu = 0.5 * float(waviness)
    x = 2.0 * np.pi * np.abs(n) * float(track_width_m)
    with np.errstate(invalid="ignore", over="ignore"):
        rho = 2.0 ** (1.0 - nu) / special.gamma(nu) * x**nu * special.kv(nu, x)
    # The limit at x = 0 is 1 (perfectly coherent); kv overflows there and underflows to 0
    # for very short wavelengths, which is the right limit too.
    rho = np.where(x == 0.0, 1.0, rho)
    return np.nan_to_num(rho, nan=0.0, posinf=1.0)


def _track_spectra(spec: RoadSpec, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rFFT grid and complex Fourier coefficients of the left and right tracks.

    ``irfft`` of the coefficients gives the elevations; each in-band bin k carries a complex
    Gaussian amplitude with E|c_k|^2 = 2 Gd(n_k) dn, so E[elevation^2] = sum Gd dn.
    """
    n = spec.spatial_frequencies_cycles_per_m()
    band = spec.band_mask(n)
    dn = 1.0 / spec.length_m
    gd = np.zeros_like(n)
    gd[band] = iso8608_psd_m3(n[band], spec.road_class, waviness=spec.waviness)
    rho = np.where(band, isotropic_coherence(n, spec.track_width_m, waviness=spec.waviness), 0.0)
    # All draws are made for every bin, in band or not, so a seed gives the same road for the
    # same record length whatever band is chosen.
    g = rng.standard_normal((4, n.size))
    common = g[0] + 1j * g[1]
    own = g[2] + 1j * g[3]
    # irfft normalises by 1/N; a cosine of amplitude a needs coefficient N a / 2.
    scale = 0.5 * spec.n_samples * np.sqrt(gd * dn)
    left = scale * common
    right = scale * (rho * common + np.sqrt(np.clip(1.0 - rho**2, 0.0, 1.0)) * own)
    return n, left, right


@dataclass(frozen=True, eq=False)  # arrays: no elementwise ==, identity hash
class TrackProfiles:
    """Elevation of the left and right wheel tracks along the road [m, up positive]."""

    x_m: np.ndarray
    left_m: np.ndarray
    right_m: np.ndarray


def track_profiles(spec: RoadSpec, rng: np.random.Generator) -> TrackProfiles:
    """Left and right ISO 8608 track profiles over the road of ``spec`` (``length_m`` long,
    sampled every ``dx_m``). The same ``rng`` state gives the same road as :func:`road_input`."""
    _, left, right = _track_spectra(spec, rng)
    n = spec.n_samples
    return TrackProfiles(
        x_m=np.arange(n) * spec.dx_m,
        left_m=np.fft.irfft(left, n=n),
        right_m=np.fft.irfft(right, n=n),
    )


@dataclass(frozen=True, eq=False)  # arrays: no elementwise ==, identity hash
class RoadInput:
    """Road elevation under the four tyres against time [m, up positive].

    ``distance_m`` is how far the front axle has travelled; the rear tyres see the same tracks
    ``wheelbase_m`` later.
    """

    t_s: np.ndarray
    distance_m: np.ndarray
    front_left_m: np.ndarray
    front_right_m: np.ndarray
    rear_left_m: np.ndarray
    rear_right_m: np.ndarray

    def as_sae_inputs(self) -> np.ndarray:
        """(N, 4) road displacements in SAE z (down positive), columns in :data:`CORNERS` order."""
        return -np.column_stack(
            [self.front_left_m, self.front_right_m, self.rear_left_m, self.rear_right_m]
        )


def road_input(spec: RoadSpec, rng: np.random.Generator, *, wheelbase_m: float) -> RoadInput:
    """Road under each tyre of a vehicle with ``wheelbase_m`` driving ``spec``."""
    wheelbase_m = _as_float("wheelbase_m", wheelbase_m)
    _positive("wheelbase_m", wheelbase_m)
    if wheelbase_m >= spec.length_m:
        raise ParameterError(
            f"the record covers {spec.length_m:.2f} m of road, not more than the wheelbase "
            f"{wheelbase_m} m; lengthen duration_s"
        )
    n, left, right = _track_spectra(spec, rng)
    # The rear tyre at front-axle distance s is at s - wheelbase: a pure delay, exact for the
    # periodic record whatever the fraction of a sample.
    delay = np.exp(-2j * np.pi * n * wheelbase_m)
    count = spec.n_samples
    t_s = np.arange(count) / spec.fs_hz
    return RoadInput(
        t_s=t_s,
        distance_m=spec.speed_m_s * t_s,
        front_left_m=np.fft.irfft(left, n=count),
        front_right_m=np.fft.irfft(right, n=count),
        rear_left_m=np.fft.irfft(left * delay, n=count),
        rear_right_m=np.fft.irfft(right * delay, n=count),
    )


# --- vehicle --------------------------------------------------------------------------------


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
        _coerce_floats(self)
        for name in ("sprung_mass_kg", "roll_inertia_kg_m2", "pitch_inertia_kg_m2",
                     "wheelbase_m", "unsprung_mass_front_kg", "unsprung_mass_rear_kg",
                     "spring_front_n_per_m", "spring_rear_n_per_m",
                     "tyre_front_n_per_m", "tyre_rear_n_per_m"):
            _positive(name, getattr(self, name))
        for name in ("damper_front_ns_per_m", "damper_rear_ns_per_m",
                     "anti_roll_front_nm_per_rad", "anti_roll_rear_nm_per_rad", "g_m_s2"):
            _non_negative(name, getattr(self, name))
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
        _coerce_floats(self)


def vehicle_matrices(
    vehicle: VehicleParams, *, track_width_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mass, damping, stiffness and road-input matrices ``(M, C, K, F)`` of the full car.

    ``M qdd + C qd + K q = F z_road`` with q in :data:`COORDINATES` order (SAE: heave down,
    roll right side down, pitch nose up, wheel displacements down) and ``z_road`` the four SAE
    road displacements (down) in :data:`CORNERS` order. Body vertical displacement at a corner
    (x_i, y_i) is ``heave + y_i roll - x_i pitch``. Every spring and damper is written as a
    deflection row ``G`` (deflection = G q) and summed as ``k G^T G``, which keeps K and C
    symmetric by construction.
    """
    track_width_m = _as_float("track_width_m", track_width_m)
    _positive("track_width_m", track_width_m)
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


# --- floor motion ---------------------------------------------------------------------------


_MOTION_ARRAYS = (
    "t_s", "z_m", "zd_m_s", "zdd_m_s2", "ydd_m_s2", "theta_rad", "thetad_rad_s", "thetadd_rad_s2",
)


@dataclass(frozen=True, eq=False)  # arrays: no elementwise ==, identity hash
class FloorMotion:
    """Motion of a floor point, SAE axes (x forward, y right, z down), SI units.

    ``z_m, zd_m_s, zdd_m_s2``: vertical displacement, velocity, acceleration (down positive).
    ``ydd_m_s2``: lateral acceleration in the horizontal (world) frame, right positive; purely
    kinematic, gravity is not included. ``theta_rad, thetad_rad_s, thetadd_rad_s2``: floor roll,
    right side down positive. Optional ``y_m, yd_m_s``: lateral displacement and velocity, when
    the source knows them (both generators here fill them). Arrays are 1-D, equal length,
    finite, read-only copies; ``t_s`` strictly increasing.
    """

    t_s: np.ndarray
    z_m: np.ndarray
    zd_m_s: np.ndarray
    zdd_m_s2: np.ndarray
    ydd_m_s2: np.ndarray
    theta_rad: np.ndarray
    thetad_rad_s: np.ndarray
    thetadd_rad_s2: np.ndarray
    y_m: np.ndarray | None = None
    yd_m_s: np.ndarray | None = None

    def __post_init__(self) -> None:
        names = _MOTION_ARRAYS + tuple(
            name for name in ("y_m", "yd_m_s") if getattr(self, name) is not None
        )
        length = None
        for name in names:
            try:
                arr = np.array(getattr(self, name), dtype=np.float64)
            except (TypeError, ValueError):
                raise ParameterError(f"FloorMotion.{name} must be an array of numbers") from None
            if arr.ndim != 1:
                raise ParameterError(f"FloorMotion.{name} must be 1-D, got shape {arr.shape}")
            if length is None:
                length = arr.size
            elif arr.size != length:
                raise ParameterError(
                    f"FloorMotion.{name} has {arr.size} samples, t_s has {length}"
                )
            if not np.all(np.isfinite(arr)):
                raise ParameterError(f"FloorMotion.{name} contains NaN or infinite values")
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        if length is None or length < 2:
            raise ParameterError("FloorMotion needs at least two samples")
        if np.any(np.diff(self.t_s) <= 0.0):
            raise ParameterError("FloorMotion.t_s must be strictly increasing")

    def __len__(self) -> int:
        return int(self.t_s.size)

    @property
    def fs_hz(self) -> float:
        """Mean sample rate [Hz]."""
        return (self.t_s.size - 1) / float(self.t_s[-1] - self.t_s[0])

    def model_inputs(self) -> np.ndarray:
        """The (N, 6) input array of :mod:`npts_roll.core.model`: [z, zd, zdd, ydd, theta, thetad]."""
        return np.column_stack([self.z_m, self.zd_m_s, self.zdd_m_s2, self.ydd_m_s2, self.theta_rad,
                                self.thetad_rad_s])

    def rms(self) -> dict[str, float]:
        """Root-mean-square of every channel about its mean (``t_s`` excluded)."""
        out = {}
        for name in (*_MOTION_ARRAYS[1:], "y_m", "yd_m_s"):
            arr = getattr(self, name)
            if arr is not None:
                out[name] = float(np.sqrt(np.mean((arr - arr.mean()) ** 2)))
        return out

    @classmethod
    def from_sines(
        cls,
        t_s: np.ndarray,
        *,
        heave: Sequence[Sequence[float]] = (),
        sway: Sequence[Sequence[float]] = (),
        roll: Sequence[Sequence[float]] = (),
        rng: np.random.Generator | None = None,
    ) -> FloorMotion:
        """Same as :func:`sines_motion`."""
        return sines_motion(t_s, heave=heave, sway=sway, roll=roll, rng=rng)


def _sine_sum(
    t_s: np.ndarray, terms: Sequence[Sequence[float]], rng: np.random.Generator | None, what: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Displacement, velocity and acceleration of ``sum amp sin(2 pi f t + phase)`` accelerations."""
    x = np.zeros_like(t_s)
    xd = np.zeros_like(t_s)
    xdd = np.zeros_like(t_s)
    for term in terms:
        if len(term) == 3:
            f_hz, amp, phase = (float(v) for v in term)
        elif len(term) == 2:
            if rng is None:
                raise ParameterError(
                    f"{what} term {tuple(term)!r} has no phase; give (f_hz, amp, phase_rad) or rng"
                )
            f_hz, amp = (float(v) for v in term)
            phase = float(rng.uniform(0.0, 2.0 * np.pi))
        else:
            raise ParameterError(f"{what} terms are (f_hz, amp[, phase_rad]), got {term!r}")
        f_hz = _as_float(f"{what} f_hz", f_hz)
        _positive(f"{what} f_hz", f_hz)
        amp = _as_float(f"{what} amplitude", amp)
        phase = _as_float(f"{what} phase_rad", phase)
        w = 2.0 * np.pi * f_hz
        arg = w * t_s + phase
        s, c = np.sin(arg), np.cos(arg)
        xdd += amp * s
        xd -= (amp / w) * c
        x -= (amp / w**2) * s
    return x, xd, xdd


def sines_motion(
    t_s: np.ndarray,
    *,
    heave: Sequence[Sequence[float]] = (),
    sway: Sequence[Sequence[float]] = (),
    roll: Sequence[Sequence[float]] = (),
    rng: np.random.Generator | None = None,
) -> FloorMotion:
    """Analytic floor motion: sums of sines given by their acceleration amplitudes.

    Each term is ``(f_hz, amp, phase_rad)`` and contributes ``amp sin(2 pi f t + phase)`` to the
    acceleration: heave to ``zdd_m_s2`` (amp in m/s^2, down positive), sway to ``ydd_m_s2``
    (m/s^2, right positive), roll to ``thetadd_rad_s2`` (rad/s^2). Velocity and displacement are
    the zero-mean integrals ``-amp/w cos(.)`` and ``-amp/w^2 sin(.)``, exact. A term given as
    ``(f_hz, amp)`` gets a phase drawn uniformly from ``rng``.
    """
    t = np.asarray(t_s, dtype=np.float64)
    if t.ndim != 1:
        raise ParameterError(f"t_s must be 1-D, got shape {t.shape}")
    z, zd, zdd = _sine_sum(t, heave, rng, "heave")
    y, yd, ydd = _sine_sum(t, sway, rng, "sway")
    th, thd, thdd = _sine_sum(t, roll, rng, "roll")
    return FloorMotion(
        t_s=t, z_m=z, zd_m_s=zd, zdd_m_s2=zdd, ydd_m_s2=ydd,
        theta_rad=th, thetad_rad_s=thd, thetadd_rad_s2=thdd, y_m=y, yd_m_s=yd,
    )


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

    The road is drawn from ``rng`` (:func:`road_input`), the full car is discretized exactly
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
