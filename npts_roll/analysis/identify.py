"""Identify stiffness and damping by matching predicted to measured acceleration PSDs.

The seed paper tuned K, C, k and c by hand until the simulated Welch PSDs of the NPTS and patient
vertical accelerations resembled the measured ones (Sec. 5). Here the same comparison is a
least-squares problem: the residual is the log-ratio of predicted to measured PSD over a band
(default 1-30 Hz), for every measured channel, and ``scipy.optimize.least_squares`` (trust region
reflective, bounds) minimizes it over the logarithms of the parameters, so that relative changes
are what the solver sees and positivity holds by construction.

Predicted spectra come from the very pipeline the node runs (conditioning + integrator), fed
with the floor IMU after anti-alias decimation to ``fs_fit_hz``: the band of interest ends at
30 Hz, and 500 Hz keeps the attenuation of the linear input interpolation there under 1.2 % in
power while halving the work of a 1 kHz bag.

The measured spectra carry the sensors' noise, which dominates where the body barely moves (the
patient above 20 Hz, say) and would otherwise pull the fit. Each channel's noise floor is
estimated from the measured spectrum between 0.3 and 0.45 of the fit rate, far above the modes,
and added to the prediction: white for accelerations, rising as (2 pi f)^2 for the roll
acceleration derived from a white gyro.

Confidence intervals come from the Jacobian at the optimum: cov = s^2 (J^T J)^-1 with s^2 the
residual variance, corrected for the correlation between overlapping Welch bins by the ratio of
frequency bins to independent segments' resolution (a Hamming window spans ~1.8 bins). They are
local, linearized intervals, and say so in the report. An interval is reported only where it
means something: a parameter that ended on a bound of :data:`FITTABLE` is reported as at that
bound, and one the data do not resolve (it lies along a near-singular direction of the Jacobian,
or its 95 % interval spans more than a factor of 10 either way) as unresolved; either makes the
result ``identifiable: false``, with the reasons in ``problems``.

Before any of it, the fit checks that the measured IMUs respond to the floor at all: the
magnitude-squared coherence between the floor's six channels and each measured channel
(``scipy.signal.coherence``, the fit's Welch settings). Pure noise on every IMU has no response to
identify, however well a spectrum can be matched to it: that fit is refused (:class:`FitError`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy import optimize, signal

from ..core.conditioning import ConditioningConfig, sensor_to_sae
from ..core.errors import FitError, ParameterError
from ..core.integrate import IntegratorConfig
from ..core.model import modes
from ..core.params import RollParams
from ..core.pipeline import Pipeline
from ..core.rate import estimate_rate_hz
from .monitoring import prediction_spectra
from .spectra import Spectrum, WelchConfig, welch

#: Parameters the fit can estimate, and their admissible ranges (SI), wide but physical.
FITTABLE: dict[str, tuple[float, float]] = {
    "K_n_per_m": (1e3, 1e8),
    "C_ns_per_m": (1.0, 1e6),
    "k_n_per_m": (10.0, 1e7),
    "c_ns_per_m": (0.01, 1e5),
    "Ix_kg_m2": (0.1, 1e3),
    "d_m": (0.01, 2.0),
    "r_m": (0.01, 3.0),
    "h_m": (0.02, 3.5),
}
DEFAULT_FREE = ("K_n_per_m", "C_ns_per_m", "k_n_per_m", "c_ns_per_m")
#: Short names accepted on the command line.
ALIASES = {"K": "K_n_per_m", "C": "C_ns_per_m", "k": "k_n_per_m", "c": "c_ns_per_m", "Ix": "Ix_kg_m2",
           "d": "d_m", "r": "r_m", "h": "h_m"}
CHANNELS = ("npts_vertical", "npts_roll", "patient_vertical")
#: Per-bin false-alarm probability of the coherence test (for each floor channel).
COHERENCE_ALPHA = 0.01
#: Share of the band's bins a measured channel must have above the coherence threshold to count
#: as responding to the floor. Under the null (no response) the share is about 6 % (six floor
#: channels at 1 % each); the bundled synthetic bag gives 53-100 %, pure noise 0-2 %.
MIN_COHERENT_FRACTION = 0.2
#: A singular value of the Jacobian below this fraction of the largest is a direction the data
#: do not resolve (the finite-difference Jacobian itself carries errors of ~1e-3 relative).
RCOND = 1e-4
#: A 95 % interval wider than this factor either way (in the parameter) is reported as unresolved.
MAX_CI_FACTOR = 10.0
#: Status of a fitted parameter's interval.
OK, AT_LOWER_BOUND, AT_UPPER_BOUND, UNRESOLVED = "ok", "at_lower_bound", "at_upper_bound", "unresolved"


class ImuSeries(Protocol):
    """What the fit reads of an IMU stream (``npts_roll.io.cdr.ImuBatch`` satisfies it)."""

    @property
    def stamp_ns(self) -> np.ndarray: ...
    @property
    def linear_acceleration(self) -> np.ndarray: ...
    @property
    def angular_velocity(self) -> np.ndarray: ...


@dataclass(frozen=True)
class FitConfig:
    band_hz: tuple[float, float] = (1.0, 30.0)
    fs_fit_hz: float = 500.0
    free: tuple[str, ...] = DEFAULT_FREE
    #: Welch segment length in seconds at the fit rate (the paper's 1000 points at 1 kHz = 1 s).
    segment_s: float = 4.0
    max_evaluations: int = 60
    #: A free parameter whose normalized sensitivity is below this cannot be identified.
    min_sensitivity: float = 0.01

    def __post_init__(self) -> None:
        lo, hi = self.band_hz
        if not (0.0 < lo < hi <= 0.45 * self.fs_fit_hz):
            raise FitError(f"band {lo}-{hi} Hz must satisfy 0 < low < high <= 0.45 fs_fit ({0.45 * self.fs_fit_hz} Hz)")
        unknown = [n for n in self.free if n not in FITTABLE]
        if unknown:
            raise FitError(f"cannot fit {', '.join(unknown)}; choose among {', '.join(ALIASES)}")
        if not self.free:
            raise FitError("nothing to fit: the list of free parameters is empty")


@dataclass(frozen=True)
class FitResult:
    initial: RollParams
    fitted: RollParams
    free: tuple[str, ...]
    #: 95 % interval per free parameter; None where ``status`` is not ``ok``.
    ci95: dict[str, tuple[float, float] | None]
    modes_before_hz: tuple[float, float, float]
    modes_after_hz: tuple[float, float, float]
    residual_before: float
    residual: float
    evaluations: int
    wall_s: float
    channels: tuple[str, ...]
    band_hz: tuple[float, float]
    measured: dict[str, Spectrum] = field(repr=False)
    predicted_before: dict[str, Spectrum] = field(repr=False)
    predicted_after: dict[str, Spectrum] = field(repr=False)
    #: Per free parameter: ``ok``, ``at_lower_bound``, ``at_upper_bound`` or ``unresolved``.
    status: dict[str, str] = field(default_factory=dict)
    #: Why the result cannot be trusted, one sentence each; empty when it can.
    problems: tuple[str, ...] = ()
    #: Per measured channel, the share of the band's bins coherent with the floor.
    coherence: dict[str, float] = field(default_factory=dict)

    @property
    def identifiable(self) -> bool:
        """True when every free parameter ended inside its bounds with a resolved interval."""
        return not self.problems

    def as_json(self) -> dict[str, object]:
        short = {v: k for k, v in ALIASES.items()}
        out: dict[str, object] = {short[n]: getattr(self.fitted, n) for n in self.free}
        out["identifiable"] = self.identifiable
        out["problems"] = list(self.problems)
        out["status"] = {short[n]: self.status.get(n, OK) for n in self.free}
        ci = {n: self.ci95.get(n) for n in self.free}
        out["ci95"] = {short[n]: (None if v is None else list(v)) for n, v in ci.items()}
        out["coherence"] = dict(self.coherence)
        out["modes_hz"] = list(self.modes_after_hz)
        out["modes_before_hz"] = list(self.modes_before_hz)
        out["residual"] = self.residual
        out["residual_before"] = self.residual_before
        out["channels"] = list(self.channels)
        out["band_hz"] = list(self.band_hz)
        out["evaluations"] = self.evaluations
        out["wall_s"] = self.wall_s
        return out


def _resample(stamp_ns: np.ndarray, values: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    t = (stamp_ns - stamp_ns[0]) * 1e-9
    return np.column_stack([np.interp(t_s, t, values[:, j]) for j in range(values.shape[1])])


def _clean(series: ImuSeries, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    stamps = np.asarray(series.stamp_ns, dtype=np.int64)
    acc = np.asarray(series.linear_acceleration, dtype=np.float64)
    gyro = np.asarray(series.angular_velocity, dtype=np.float64)
    good = np.isfinite(acc).all(axis=1) & np.isfinite(gyro).all(axis=1)
    stamps, acc, gyro = stamps[good], acc[good], gyro[good]
    order = np.argsort(stamps, kind="stable")
    stamps, acc, gyro = stamps[order], acc[order], gyro[order]
    keep = np.concatenate([[True], np.diff(stamps) > 0])
    stamps, acc, gyro = stamps[keep], acc[keep], gyro[keep]
    if stamps.size < 100:
        raise FitError(f"{name}: only {stamps.size} usable samples; the fit needs a recording of tens of seconds")
    return stamps, acc, gyro


@dataclass(frozen=True)
class _Series:
    stamp_ns: np.ndarray
    linear_acceleration: np.ndarray
    angular_velocity: np.ndarray


def body_spectra(
    npts: ImuSeries | None,
    patient: ImuSeries | None,
    config: WelchConfig,
    *,
    body_conditioning: ConditioningConfig | None = None,
) -> dict[str, Spectrum]:
    """Measured Welch PSDs from IMUs on the NPTS and at the patient (axes along the NPTS body).

    Vertical: the body-z specific force, whose constant g the mean removal takes out (its
    variation with roll, g (1 - cos q2), is of second order). Roll: the roll-acceleration PSD
    from the roll-rate PSD, |j 2 pi f|^2 S_p(f), avoiding a numerical derivative. The samples are
    taken as uniformly spaced at ``config.fs_hz``.
    """
    rot = sensor_to_sae(body_conditioning or ConditioningConfig())
    out: dict[str, Spectrum] = {}
    for name, series in (("npts", npts), ("patient", patient)):
        if series is None:
            continue
        acc = np.asarray(series.linear_acceleration, dtype=np.float64) @ rot.T
        gyro = np.asarray(series.angular_velocity, dtype=np.float64) @ rot.T
        good = np.isfinite(acc).all(axis=1) & np.isfinite(gyro).all(axis=1)
        acc, gyro = acc[good], gyro[good]
        if acc.shape[0] < config.nperseg:
            continue
        vertical = -acc[:, 2]
        out[f"{name}_vertical"] = welch(vertical - vertical.mean(), config, units="(m/s^2)^2/Hz",
                                        label=f"{name} vertical (measured)")
        if name == "npts":
            rate = welch(gyro[:, 0] - gyro[:, 0].mean(), config)
            out["npts_roll"] = Spectrum(rate.freq_hz, rate.psd * (2 * np.pi * rate.freq_hz) ** 2, "(rad/s^2)^2/Hz",
                                        rate.n_segments, rate.fs_hz, "npts roll (measured)")
    return out


class SpectralFit:
    """Prepared data and the residual function; :meth:`run` does the optimization."""

    def __init__(
        self,
        floor: ImuSeries,
        *,
        npts: ImuSeries | None,
        patient: ImuSeries | None,
        initial: RollParams,
        config: FitConfig | None = None,
        floor_conditioning: ConditioningConfig | None = None,
        body_conditioning: ConditioningConfig | None = None,
    ) -> None:
        self.config = config or FitConfig()
        self.initial = initial
        self.floor_conditioning = floor_conditioning or ConditioningConfig()
        if npts is None and patient is None:
            raise FitError("the fit needs a measured NPTS IMU and/or a patient IMU besides the floor IMU")
        fs = self.config.fs_fit_hz
        f_stamps, f_acc, f_gyro = _clean(floor, "floor IMU")
        # The rate of the samples, not of the typical interval: a skewed jitter moves the median
        # (core/rate.py), and the grid and the decimation factor below need the true rate.
        fs_in = estimate_rate_hz(f_stamps).rate_hz
        if fs_in < 2.2 * self.config.band_hz[1]:
            raise FitError(f"floor IMU at {fs_in:.0f} Hz cannot resolve the band up to {self.config.band_hz[1]} Hz")
        # Common uniform grid at the input rate over the span all streams cover.
        spans = [(f_stamps[0], f_stamps[-1])]
        bodies: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        for name, series in (("npts", npts), ("patient", patient)):
            if series is not None:
                bodies[name] = _clean(series, f"{name} IMU")
                spans.append((bodies[name][0][0], bodies[name][0][-1]))
        start_ns = max(s for s, _ in spans)
        stop_ns = min(e for _, e in spans)
        duration = (stop_ns - start_ns) * 1e-9
        if duration < 8 * self.config.segment_s:
            raise FitError(f"the IMU streams overlap for {duration:.1f} s; the fit needs at least "
                           f"{8 * self.config.segment_s:.0f} s to average 8 Welch segments")
        factor = max(1, round(fs_in / fs))
        fs_grid = fs * factor
        t_grid = np.arange(0.0, duration, 1.0 / fs_grid)

        def on_grid(stamps: np.ndarray, values: np.ndarray) -> np.ndarray:
            return _resample(stamps, values, t_grid + (start_ns - stamps[0]) * 1e-9)

        def decimate(x: np.ndarray) -> np.ndarray:
            if factor == 1:
                return x
            # Zero-phase FIR anti-alias filter: the spectra must not see aliasing nor phase shift.
            return signal.decimate(x, factor, ftype="fir", axis=0, zero_phase=True)

        self._acc = np.ascontiguousarray(decimate(on_grid(f_stamps, f_acc)))
        self._gyro = np.ascontiguousarray(decimate(on_grid(f_stamps, f_gyro)))
        self._stamps = (np.arange(self._acc.shape[0]) * (1e9 / fs)).astype(np.int64) + int(start_ns)
        nper = round(self.config.segment_s * fs)
        self.welch = WelchConfig.matlab(fs, nperseg=nper, noverlap=nper // 2, nfft=int(2 ** math.ceil(math.log2(nper))))
        decimated = {
            name: _Series(self._stamps, decimate(on_grid(stamps, acc)), decimate(on_grid(stamps, gyro)))
            for name, (stamps, acc, gyro) in bodies.items()
        }
        self.measured = body_spectra(decimated.get("npts"), decimated.get("patient"), self.welch,
                                     body_conditioning=body_conditioning)
        self.coherence = self._coherence(decimated, body_conditioning, duration)
        freq = self.welch.freq_hz()
        quiet = (freq >= 0.3 * fs) & (freq <= 0.45 * fs)
        # Noise floors: white for the accelerations; for roll, white on the rate, times (2 pi f)^2.
        self.noise_floor = {c: np.full(freq.size, np.median(self.measured[c].psd[quiet])) for c in self.measured}
        if "npts_roll" in self.measured:
            rate_floor = np.median(self.measured["npts_roll"].psd[quiet] / (2 * np.pi * freq[quiet]) ** 2)
            self.noise_floor["npts_roll"] = rate_floor * (2 * np.pi * freq) ** 2
        self.channels = tuple(c for c in CHANNELS if c in self.measured)
        self._band = (freq >= self.config.band_hz[0]) & (freq <= self.config.band_hz[1])
        self._log_meas = {c: np.log(np.maximum(self.measured[c].psd[self._band], 1e-30)) for c in self.channels}
        self._free = self.config.free
        self.evaluations = 0

    def _coherence(self, bodies: dict[str, _Series], body_conditioning: ConditioningConfig | None,
                   duration_s: float) -> dict[str, float]:
        """Share of the band's bins where a measured channel is coherent with the floor.

        Per bin, the largest magnitude-squared coherence between the channel and any of the
        floor's six channels (which of them drives it depends on the mounting) is compared with
        the level that zero coherence exceeds with probability ``COHERENCE_ALPHA``: for K
        independent segments P(C > c) = (1 - c)^(K - 1) (G. C. Carter, C. H. Knapp and A. H.
        Nuttall, "Estimation of the magnitude-squared coherence function via overlapped fast
        Fourier transform processing", IEEE Trans. Audio Electroacoust. 21(4), 1973). K is taken
        as the number of non-overlapping segments, which errs on the side of a higher threshold.
        """
        rot = sensor_to_sae(body_conditioning or ConditioningConfig())
        w = self.welch
        k_segments = max(2, int(duration_s // self.config.segment_s))
        threshold = 1.0 - COHERENCE_ALPHA ** (1.0 / (k_segments - 1))
        floor = [x for x in np.column_stack([self._acc, self._gyro]).T if np.ptp(x) > 0.0]  # constant: no input
        out: dict[str, float] = {}
        for name, series in bodies.items():
            acc = np.asarray(series.linear_acceleration) @ rot.T
            gyro = np.asarray(series.angular_velocity) @ rot.T
            channels = {f"{name}_vertical": -acc[:, 2]}
            if name == "npts":
                channels["npts_roll"] = gyro[:, 0]
            for channel, y in channels.items():
                best = np.zeros(0)
                if np.ptp(y) > 0.0 and np.isfinite(y).all():  # a constant channel responds to nothing
                    for x in floor:
                        freq, coh = signal.coherence(x, y, fs=w.fs_hz, window=("hamming"), nperseg=w.nperseg,
                                                     noverlap=w.noverlap, nfft=w.nfft)
                        band = (freq >= self.config.band_hz[0]) & (freq <= self.config.band_hz[1])
                        best = coh[band] if best.size == 0 else np.maximum(best, coh[band])
                out[channel] = float(np.mean(best > threshold)) if best.size else 0.0
        return {c: out[c] for c in CHANNELS if c in out}

    # --- model side ----------------------------------------------------------------------------

    def params_from(self, log_values: np.ndarray) -> RollParams:
        return self.initial.replace(**{n: float(np.exp(v)) for n, v in zip(self._free, log_values, strict=True)})

    def predict(self, params: RollParams) -> dict[str, Spectrum]:
        pipe = Pipeline(params, integrator=IntegratorConfig(dt_s=1.0 / self.config.fs_fit_hz),
                        conditioning=self.floor_conditioning)
        _, pred = pipe.push_batch(self._stamps, self._acc, self._gyro)
        return prediction_spectra(pred, self.welch, self.channels, label_suffix=" (model)")

    def residuals(self, log_values: np.ndarray) -> np.ndarray:
        self.evaluations += 1
        try:
            params = self.params_from(log_values)
            spectra = self.predict(params)
        except ParameterError:  # an excursion outside validity (or stability): a large, flat penalty
            return np.full(sum(int(self._band.sum()) for _ in self.channels), 10.0)
        parts = [np.log(np.maximum((spectra[c].psd + self.noise_floor[c])[self._band], 1e-30)) - self._log_meas[c]
                 for c in self.channels]
        return np.concatenate(parts)

    # --- the fit -------------------------------------------------------------------------------

    def run(self, start: RollParams | None = None) -> FitResult:
        t0 = time.perf_counter()
        start = start or self.initial
        x0 = np.log([getattr(start, n) for n in self._free])
        lo = np.log([FITTABLE[n][0] for n in self._free])
        hi = np.log([FITTABLE[n][1] for n in self._free])
        r0 = self.residuals(x0)
        # Identifiability: a parameter whose log-change barely moves the log-spectra cannot be
        # estimated from these channels (e.g. the mattress from the NPTS IMU alone).
        jac0 = self._jacobian(x0, r0)
        sens = np.sqrt(np.mean(jac0**2, axis=0))
        weak = [n for n, s in zip(self._free, sens, strict=True) if s < self.config.min_sensitivity]
        if weak:
            raise FitError(
                f"cannot identify {', '.join(weak)} from {', '.join(self.channels)} over "
                f"{self.config.band_hz[0]}-{self.config.band_hz[1]} Hz (sensitivity below "
                f"{self.config.min_sensitivity}); fix them (--free) or add the IMU that sees them"
            )
        # Then the data: a model that could see the parameters is no use if the measured IMUs
        # do not respond to the floor at all (pure noise matches some spectrum all the same).
        if not any(share >= MIN_COHERENT_FRACTION for share in self.coherence.values()):
            shares = ", ".join(f"{c} {100 * v:.0f} %" for c, v in self.coherence.items())
            raise FitError(
                f"cannot identify {', '.join(self._free)}: the measured IMUs do not respond to the floor over "
                f"{self.config.band_hz[0]:g}-"
                f"{self.config.band_hz[1]:g} Hz: coherence with the floor is above the noise level in only {shares} "
                f"of the band (need {100 * MIN_COHERENT_FRACTION:.0f} %)"
            )
        sol = optimize.least_squares(self.residuals, x0, bounds=(lo, hi), method="trf", x_scale=1.0,
                                     diff_step=1e-3, max_nfev=self.config.max_evaluations, xtol=1e-6, ftol=1e-8)
        fitted = self.params_from(sol.x)
        s2 = float(sol.fun @ sol.fun) / max(1, sol.fun.size - len(self._free))
        # Adjacent Welch bins of a Hamming window are correlated over ~1.8 bins, so the
        # effective number of independent residuals is smaller than n_res.
        s2 *= 1.8
        ci, status, problems = self._intervals(sol, lo, hi, s2)
        for c, share in self.coherence.items():
            if share < MIN_COHERENT_FRACTION:
                problems.append(f"{c} is barely coherent with the floor ({100 * share:.0f} % of the band)")
        try:
            modes_before, modes_after = modes(start).undamped_hz, modes(fitted).undamped_hz
        except ParameterError as exc:
            raise FitError(f"the fit ended at parameters without three vibration modes ({exc}); the data over "
                           f"{self.config.band_hz[0]}-{self.config.band_hz[1]} Hz do not identify "
                           f"{', '.join(self._free)}") from None
        before = self.predict(start)
        after = self.predict(fitted)
        return FitResult(
            initial=start,
            fitted=fitted,
            free=self._free,
            ci95=ci,
            modes_before_hz=modes_before,
            modes_after_hz=modes_after,
            residual_before=float(np.sqrt(np.mean(r0**2))),
            residual=float(np.sqrt(np.mean(sol.fun**2))),
            evaluations=self.evaluations,
            wall_s=time.perf_counter() - t0,
            channels=self.channels,
            band_hz=self.config.band_hz,
            measured=self.measured,
            predicted_before=before,
            predicted_after=after,
            status=status,
            problems=tuple(problems),
            coherence=dict(self.coherence),
        )

    def _intervals(self, sol: optimize.OptimizeResult, lo: np.ndarray, hi: np.ndarray,
                   s2: float) -> tuple[dict[str, tuple[float, float] | None], dict[str, str], list[str]]:
        """Linearized 95 % intervals, or why a parameter has none (bound, unresolved direction).

        cov = s^2 (J^T J)^-1, computed from the SVD of J so that a near-singular direction is
        seen rather than inverted into a meaningless (zero or astronomic) width.
        """
        _, sv, vt = np.linalg.svd(sol.jac, full_matrices=False)
        kept = sv > RCOND * sv[0] if sv.size and sv[0] > 0 else np.zeros(sv.size, dtype=bool)
        # A parameter loading on a dropped direction is not resolved by the data.
        null_load = np.sum(vt[~kept] ** 2, axis=0) if (~kept).any() else np.zeros(len(self._free))
        inv_sv2 = np.where(kept, 1.0 / np.where(kept, sv, 1.0) ** 2, 0.0)
        var = s2 * np.sum(vt**2 * inv_sv2[:, None], axis=0)
        ci: dict[str, tuple[float, float] | None] = {}
        status: dict[str, str] = {}
        problems: list[str] = []
        edge = 1e-3  # in log units: 0.1 % from a bound is on it
        for j, name in enumerate(self._free):
            x = float(sol.x[j])
            half = 1.96 * math.sqrt(max(float(var[j]), 0.0))
            if sol.active_mask[j] < 0 or x - lo[j] < edge:
                status[name], why = AT_LOWER_BOUND, f"at its lower bound {FITTABLE[name][0]:g}"
            elif sol.active_mask[j] > 0 or hi[j] - x < edge:
                status[name], why = AT_UPPER_BOUND, f"at its upper bound {FITTABLE[name][1]:g}"
            elif null_load[j] > 0.01:
                status[name], why = UNRESOLVED, "unresolved: it trades off against the others (near-singular Jacobian)"
            elif half > math.log(MAX_CI_FACTOR):
                status[name] = UNRESOLVED
                why = f"unresolved: its 95 % interval spans more than a factor {MAX_CI_FACTOR:g} either way"
            else:
                status[name], why = OK, ""
            if status[name] == OK:
                ci[name] = (math.exp(x - half), math.exp(x + half))
            else:
                ci[name] = None
                problems.append(f"{name} {why}")
        return ci, status, problems

    def _jacobian(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        jac = np.zeros((r.size, x.size))
        for j in range(x.size):
            dx = np.zeros_like(x)
            dx[j] = 1e-2
            jac[:, j] = (self.residuals(x + dx) - r) / 1e-2
        return jac
