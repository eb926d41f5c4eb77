"""Road and floor motion chunk by chunk, for records of any length (``docs/roadgen.md``).

:func:`npts_roll.sim.roadgen.road_floor_motion` holds a whole record in memory: one inverse FFT
per wheel track over the record and every sample of the full car. :class:`FloorStream` gives the
same floor motion in chunks, with the vehicle's state carried from one chunk to the next, so
memory does not grow with the record's length:

* **Up to** :data:`SINGLE_TILE_MAX_S` the road is the one periodic spectral synthesis of
  :func:`~npts_roll.sim.road.road_input`, drawn from the same ``rng`` in the same order, and the
  full car runs through scipy's ``dlsim`` loop from the same periodic steady state: the chunks
  are the one-shot arrays, bit for bit, whatever the chunk size.
* **Longer records** are a sequence of independent periodic tiles of about :data:`TILE_S`
  (each one such synthesis, drawn from ``rng`` one after the other), cross-faded over
  :data:`FADE_S` with weights ``cos`` and ``sin`` of a quarter period. The weights' squares
  add to one, so the elevation's variance and the two tracks' cross-spectrum (same weights on
  both tracks) are kept through a fade; the autocovariance at lag tau is scaled by
  ``cos(pi tau / (2 FADE_S))`` at worst inside a fade, under 0.2 % at the longest ISO 8608
  wavelength (91 m, 4.7 s at 70 km/h). The rear tyres see the front tracks ``wheelbase / v``
  later, weights included, so front and rear still drive over one road. The vehicle starts in
  the periodic steady state of the first tile, as if the record were that tile repeated.

Only two tiles and one chunk are held at a time.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
from numba import njit
from scipy import signal

from ..core.errors import ParameterError
from .floor import FloorMotion
from .road import RoadInput, RoadSpec, road_input
from .vehicle import FLOOR_OUTPUTS, MountPoint, VehicleParams, floor_state_space

#: Longest record made as one periodic road, as :func:`~npts_roll.sim.road.road_input` makes it.
#: The one inverse FFT holds the whole record: at 600 s and 2 kHz make-bag peaks at about 0.31 GB,
#: and a longer one-tile record would grow with its length (0.61 GB at 2400 s).
SINGLE_TILE_MAX_S = 600.0
#: Nominal length of a tile of a longer record [s]: two tiles and the making of a third stay
#: under a 600 s single tile's memory at 2 kHz (make-bag 0.35 GB peak at 2400 s and at 4800 s,
#: ``bench/bench_long.py --only make-bag``), long beside the longest ISO 8608 wavelength (91 m,
#: 4.7 s at 70 km/h) and above two fades.
TILE_S = 300.0
#: Length of the cross-fade between two tiles [s].
FADE_S = 60.0
#: Normals drawn at a time when the generator is moved past draws it does not keep.
_SKIP_BLOCK = 1 << 20


@njit(cache=True, nogil=True)
def _dlsim_into(  # pragma: no cover - compiled
    a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, u: np.ndarray, x0: np.ndarray, y: np.ndarray
) -> np.ndarray:
    """scipy.signal.dlsim's loop, compiled: ``y[i] = C x + D u[i]``, then ``x = A x + B u[i]``.

    Returns the state after the last sample, where the next chunk starts. The same ``np.dot``
    calls in the same order as scipy's Python loop (BLAS gemv), so the numbers are dlsim's bit
    for bit (``test/test_makebag_chunked.py``) at a tenth of its time.
    """
    x = x0.copy()
    for i in range(u.shape[0]):
        ui = u[i]
        y[i] = np.dot(c, x) + np.dot(d, ui)
        x = np.dot(a, x) + np.dot(b, ui)
    return x


def skip_normals(rng: np.random.Generator, count: int) -> None:
    """Move ``rng`` past ``count`` standard normals, as ``rng.standard_normal(count)`` would.

    numpy's normals take a varying number of raw draws each (ziggurat), so the generator cannot
    be advanced arithmetically; they are drawn in blocks and dropped (a block of normals is the
    same stream as one call for all of them).
    """
    left = int(count)
    while left > 0:
        take = min(left, _SKIP_BLOCK)
        rng.standard_normal(take)
        left -= take


def fork(rng: np.random.Generator) -> np.random.Generator:
    """An independent generator in the same state as ``rng`` (a copy of its bit generator)."""
    bits = type(rng.bit_generator)()
    bits.state = rng.bit_generator.state
    return np.random.Generator(bits)


@lru_cache(maxsize=8)
def _ramp(fade: int, frac: float) -> tuple[np.ndarray, np.ndarray]:
    """(fade in, fade out) weights at positions m - frac, m = 0 .. fade + 1, of a fade starting at 0."""
    u = np.clip((np.arange(fade + 2) - frac) / fade, 0.0, 1.0)
    # cos(a) as sin(pi/2 - a): exactly 0 at the fade's end, as a tile left out there counts.
    return np.sin(0.5 * np.pi * u), np.sin(0.5 * np.pi * (1.0 - u))


@dataclass(frozen=True)
class Tiling:
    """When a road is cut into tiles and how: records up to ``single_tile_max_s`` are one tile;
    longer ones tiles of about ``tile_s`` cross-faded over ``fade_s`` [s]."""

    single_tile_max_s: float = SINGLE_TILE_MAX_S
    tile_s: float = TILE_S
    fade_s: float = FADE_S

    def __post_init__(self) -> None:
        if not (self.fade_s > 0.0 and 2.0 * self.fade_s < self.tile_s):
            raise ParameterError(f"a tile ({self.tile_s} s) must be longer than two fades ({self.fade_s} s)")


@dataclass(frozen=True)
class TilePlan:
    """Where each road tile lies in the record, in samples: tile j covers
    ``[j * step, j * step + length)``; consecutive tiles overlap by ``fade`` samples."""

    n_samples: int
    length: int
    step: int
    fade: int
    count: int

    @classmethod
    def for_spec(cls, spec: RoadSpec, tiling: Tiling | None = None) -> TilePlan:
        tiling = tiling or Tiling()
        n = spec.n_samples
        if spec.duration_s <= tiling.single_tile_max_s:
            return cls(n_samples=n, length=n, step=n, fade=0, count=1)
        fade = round(tiling.fade_s * spec.fs_hz)
        nominal = round(tiling.tile_s * spec.fs_hz)
        count = math.ceil((n - fade) / (nominal - fade))
        length = math.ceil((n + (count - 1) * fade) / count)
        return cls(n_samples=n, length=length, step=length - fade, fade=fade, count=count)

    def start(self, j: int) -> int:
        return j * self.step

    def weight(self, j: int, index: np.ndarray, lag: float = 0.0) -> np.ndarray:
        """Weight of tile j at road positions ``index - lag`` (samples along the front track).

        The fades are looked up in tables computed once (:func:`_ramp`), not evaluated per call,
        so a sample's weight is the same number whichever chunk it falls in.
        """
        w = np.ones(index.shape, dtype=np.float64)
        if self.count == 1:
            return w
        whole = math.floor(lag)
        ramp = _ramp(self.fade, lag - whole)
        s = self.start(j)
        if j > 0:
            w *= ramp[0][np.clip(index - whole - s, 0, self.fade + 1)]
        if j < self.count - 1:
            w *= ramp[1][np.clip(index - whole - (s + self.length - self.fade), 0, self.fade + 1)]
        return w


class _Tiles:
    """The road under the four tyres, chunk by chunk, from the tiles of a :class:`TilePlan`."""

    def __init__(self, spec: RoadSpec, rng: np.random.Generator, wheelbase_m: float, tiling: Tiling | None) -> None:
        self.spec = spec
        self.plan = TilePlan.for_spec(spec, tiling)
        self.wheelbase_m = wheelbase_m
        self.tile_spec = spec if self.plan.count == 1 else replace(spec, duration_s=self.plan.length / spec.fs_hz)
        n_bins = self.tile_spec.n_samples // 2 + 1
        # Each tile draws 4 normals a bin (road._track_spectra); remember where each starts.
        self._states: list[np.random.Generator] = []
        for _ in range(self.plan.count):
            self._states.append(fork(rng))
            skip_normals(rng, 4 * n_bins)
        self._cache: dict[int, np.ndarray] = {}
        self.delay_samples = wheelbase_m / spec.speed_m_s * spec.fs_hz

    def tile(self, j: int) -> np.ndarray:
        """(length, 4) SAE road inputs of tile j, :meth:`RoadInput.as_sae_inputs` (the last two held)."""
        if j not in self._cache:
            for old in [k for k in self._cache if k < j - 1]:
                del self._cache[old]
            road: RoadInput = road_input(self.tile_spec, fork(self._states[j]), wheelbase_m=self.wheelbase_m)
            self._cache[j] = road.as_sae_inputs()
        return self._cache[j]

    def sae_inputs(self, a: int, b: int) -> np.ndarray:
        """(b - a, 4) SAE road displacements (down positive) of samples a..b-1."""
        plan = self.plan
        if plan.count == 1:
            return self.tile(0)[a:b]
        out = np.zeros((b - a, 4))
        idx = np.arange(a, b)
        lag = self.delay_samples
        for j in range(plan.count):
            s = plan.start(j)
            if s >= b or s + plan.length + lag + 1 <= a:
                continue
            tile = self.tile(j)
            local = (idx - s) % plan.length
            w_front = plan.weight(j, idx)
            w_rear = plan.weight(j, idx, lag)
            out[:, :2] += w_front[:, None] * tile[local, :2]
            out[:, 2:] += w_rear[:, None] * tile[local, 2:]
        return out


class FloorStream:
    """Floor motion of :func:`~npts_roll.sim.roadgen.road_floor_motion`, chunk by chunk.

    ``rng`` is used as ``road_floor_motion`` uses it, and left where that leaves it, when the
    stream is built. :meth:`chunks` yields consecutive :class:`FloorMotion` pieces of
    ``chunk_samples`` samples (the last may be shorter), with the record's own times.
    """

    def __init__(
        self,
        spec: RoadSpec,
        vehicle: VehicleParams,
        mount: MountPoint,
        rng: np.random.Generator,
        *,
        tiling: Tiling | None = None,
    ) -> None:
        self.spec = spec
        if vehicle.wheelbase_m >= spec.length_m:
            raise ParameterError(
                f"the record covers {spec.length_m:.2f} m of road, not more than the wheelbase "
                f"{vehicle.wheelbase_m} m; lengthen duration_s"
            )
        self._road = _Tiles(spec, rng, vehicle.wheelbase_m, tiling)
        a, b, c, d = floor_state_space(vehicle, mount, track_width_m=spec.track_width_m)
        if np.max(np.linalg.eigvals(a).real) >= 0.0:
            raise ParameterError("the vehicle is not stable (roll stiffness below m g h?); check VehicleParams")
        ad, bd, cd, dd, _ = signal.cont2discrete((a, b, c, d), 1.0 / spec.fs_hz, method="foh")
        self._system = tuple(np.ascontiguousarray(m, dtype=np.float64) for m in (ad, bd, cd, dd))
        self._x0: np.ndarray | None = None

    @property
    def tiles(self) -> TilePlan:
        return self._road.plan

    def road_chunk(self, a: int, b: int) -> np.ndarray:
        """(b - a, 4) SAE road displacements under the tyres, samples a..b-1 (for tests and plots)."""
        return self._road.sae_inputs(a, b)

    def _steady_state(self, chunk_samples: int) -> np.ndarray:
        """Periodic steady state of the first tile (see ``roadgen._periodic_dlsim``)."""
        if self._x0 is None:
            ad, bd, cd, dd = self._system
            n = self._road.tile_spec.n_samples
            tile = self._road.tile(0)
            x = np.zeros(ad.shape[0])
            y = np.empty((min(chunk_samples, n), cd.shape[0]))
            for a in range(0, n, chunk_samples):
                u = np.ascontiguousarray(tile[a:a + chunk_samples])
                x = _dlsim_into(ad, bd, cd, dd, u, x, y[: u.shape[0]])
            # x is now ad @ x_rest[-1] + bd @ u[-1] of the one-shot run.
            self._x0 = np.linalg.solve(np.eye(ad.shape[0]) - np.linalg.matrix_power(ad, n), x)
        return self._x0

    def chunks(self, chunk_samples: int) -> Iterator[FloorMotion]:
        if chunk_samples < 2:
            raise ParameterError(f"chunk_samples must be >= 2, got {chunk_samples}")
        ad, bd, cd, dd = self._system
        x = self._steady_state(chunk_samples)
        n = self.spec.n_samples
        for a in range(0, n, chunk_samples):
            b = min(a + chunk_samples, n)
            u = np.ascontiguousarray(self._road.sae_inputs(a, b))
            y = np.empty((b - a, len(FLOOR_OUTPUTS)))
            x = _dlsim_into(ad, bd, cd, dd, u, x, y)
            col = {name: y[:, i] for i, name in enumerate(FLOOR_OUTPUTS)}
            yield FloorMotion(
                t_s=np.arange(a, b) / self.spec.fs_hz,
                z_m=col["z_m"], zd_m_s=col["zd_m_s"], zdd_m_s2=col["zdd_m_s2"], ydd_m_s2=col["ydd_m_s2"],
                theta_rad=col["theta_rad"], thetad_rad_s=col["thetad_rad_s"],
                thetadd_rad_s2=col["thetadd_rad_s2"], y_m=col["y_m"], yd_m_s=col["yd_m_s"],
            )
