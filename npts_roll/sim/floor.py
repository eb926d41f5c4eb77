"""Floor motion: what every generator produces and the model consumes (``docs/roadgen.md``).

:class:`FloorMotion` holds the vertical, lateral and roll motion of a floor point, SAE axes, SI
units, each quantity with its exact derivatives; :meth:`FloorMotion.model_inputs` gives the
input array of :mod:`npts_roll.core.model`. :func:`sines_motion` builds analytic sums of sines
with exact derivatives, for tests that need a floor motion with known content;
:func:`npts_roll.sim.roadgen.road_floor_motion` builds one from a road and a vehicle.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..core.errors import ParameterError
from ._checks import as_float, positive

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
        f_hz = as_float(f"{what} f_hz", f_hz)
        positive(f"{what} f_hz", f_hz)
        amp = as_float(f"{what} amplitude", amp)
        phase = as_float(f"{what} phase_rad", phase)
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
