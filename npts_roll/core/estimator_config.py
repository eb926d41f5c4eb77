"""The online estimator's configuration and what it reports: :class:`EstimatorConfig`,
:class:`ParameterEstimate`, :class:`FitStatus` (the design is in :mod:`npts_roll.core.estimator`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import ParameterError
from .estimator_kernel import PARAM_NAMES, SITES


@dataclass(frozen=True)
class EstimatorConfig:
    """What is measured and how much the filter trusts the model, the priors and the sensors."""

    #: Measured sites: any of "npts" (an IMU on the NPTS at its centre of mass, axes along its
    #: body) and "patient" (an IMU at the patient, road tests with a manikin).
    measure: tuple[str, ...] = ("npts",)
    #: Parameters the measurements correct (PARAM_NAMES); the others are held exactly at their
    #: prior (the estimate is the model's at that value; their prior standard deviation is what
    #: they report). Empty: all four; ``("none",)``: none (every parameter held, the filter a
    #: state estimator for a vehicle whose parameters are known). From an NPTS IMU alone the mattress acts through the
    #: patient's 1 % of the mass, but that mass is nearly tuned to the NPTS vertical mode (an
    #: absorber), and tens of seconds of road resolve k and c. Until both are resolved the
    #: patient estimate is the open loop's (the pipeline's at the priors), and the status says
    #: so: the filter's patient at a mattress it has not resolved averages responses at
    #: resonances far apart (the cubature points of a wide k) and was up to 1.9 times the open
    #: loop's error in the first 30 s of a record (bench/bench_estimator.py); resolved, it is
    #: the truth's to the sensor noise.
    estimate: tuple[str, ...] = ()
    #: Prior standard deviation of ln K, ln C, ln k, ln c (relative, 0.3 = 30 %).
    prior_rel_sd: float = 0.3
    #: Random walk of the log parameters [1/sqrt(s)]: how fast the filter lets them change.
    walk_rel_per_sqrt_s: float = 0.01
    #: Measured IMUs' accelerometer and gyro noise, standard deviation per sample.
    accel_noise_m_s2: float = 0.02
    gyro_noise_rad_s: float = 0.002
    #: Floor IMU noise per sample, entering the model as input noise (process noise).
    floor_accel_noise_m_s2: float = 0.02
    floor_gyro_noise_rad_s: float = 0.002
    #: Unmodelled acceleration, white, as a spectral density's square root [m/s^2/sqrt(Hz)].
    model_accel_m_s2_per_sqrt_hz: float = 0.002
    #: The parameters learn only while the floor's heave or roll rate is this many times its
    #: IMU's noise (RMS over about a second): noise alone is no excitation, and a parked vehicle's
    #: floor noise would otherwise be read as motion that the NPTS failed to follow.
    min_excitation: float = 3.0
    #: A parameter is resolved when its posterior variance is below this fraction of its prior's
    #: (0.025 of a 30 % prior: a standard deviation below 4.7 %). At a quarter (15 %) the mattress
    #: of a 30 s record read "resolved" with c 190 % off: its early posterior is narrower than its
    #: error, and the patient estimate waits for k and c resolved.
    resolved_variance_ratio: float = 0.025
    #: Window of the fit diagnostic [s].
    fit_window_s: float = 2.0
    #: Tail probability of each chi-square bound of the fit diagnostic.
    fit_tail: float = 1e-3
    #: Measured stamp + offset = floor IMU time [s] (a constant clock offset between the IMUs).
    stamp_offset_s: float = 0.0
    #: Floor samples wait at most this long for a measurement before the filter goes on without
    #: it [s]; a measurement stamped before the filter's time is then late and dropped (counted).
    max_delay_s: float = 0.05
    #: Measurement updates per second and measured IMU, at most; 0: every sample. Every sample is
    #: still conditioned and still tells the floor rows how far that IMU has come (so they wait no
    #: longer), but only the first sample of each 1/rate interval updates the filter; the
    #: prediction still runs at every floor sample. At 250 Hz from a 1 kHz NPTS IMU the filter
    #: costs about 0.7 of its cost with every sample updating, with the same accuracy
    #: (bench/bench_estimator.py): the prediction's 20 propagations per floor sample remain.
    update_rate_hz: float = 0.0

    def __post_init__(self) -> None:
        measure = tuple(self.measure)
        object.__setattr__(self, "measure", measure)
        if not measure or any(m not in SITES for m in measure) or len(set(measure)) != len(measure):
            raise ParameterError(f"measure must name one or both of {', '.join(SITES)} once each, got {measure!r}")
        estimate = tuple(self.estimate)
        if not estimate:
            estimate = PARAM_NAMES
        elif estimate == ("none",):  # every parameter held: a state estimator for a known vehicle
            estimate = ()
        if any(e not in PARAM_NAMES for e in estimate) or len(set(estimate)) != len(estimate):
            raise ParameterError(f"estimate must name some of {', '.join(PARAM_NAMES)} once each, got {estimate!r}")
        object.__setattr__(self, "estimate", tuple(n for n in PARAM_NAMES if n in estimate))
        checks = {
            "prior_rel_sd": (1e-3, 2.0), "walk_rel_per_sqrt_s": (0.0, 1.0), "accel_noise_m_s2": (1e-5, 10.0),
            "gyro_noise_rad_s": (1e-6, 1.0), "floor_accel_noise_m_s2": (0.0, 10.0),
            "floor_gyro_noise_rad_s": (0.0, 1.0), "model_accel_m_s2_per_sqrt_hz": (0.0, 10.0),
            "resolved_variance_ratio": (1e-6, 1.0), "fit_window_s": (0.1, 600.0), "fit_tail": (1e-9, 0.1),
            "stamp_offset_s": (-1e6, 1e6), "max_delay_s": (0.0, 10.0), "min_excitation": (0.0, 1e3),
            "update_rate_hz": (0.0, 1e5),
        }
        for name, (lo, hi) in checks.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or not lo <= value <= hi:
                raise ParameterError(f"estimation {name} must be a number within {lo:g}..{hi:g}, got {value!r}")
            object.__setattr__(self, name, float(value))




@dataclass(frozen=True)
class ParameterEstimate:
    """One estimated parameter: value and standard deviation in its SI unit (the name's)."""

    name: str
    value: float
    sd: float
    prior: float
    prior_sd: float
    #: Posterior / prior variance of its logarithm (1: nothing learnt).
    variance_ratio: float
    resolved: bool
    #: False for a parameter held at its prior by configuration (not by the data).
    estimated: bool = True

    def as_dict(self) -> dict[str, object]:
        return {"name": self.name, "value": self.value, "sd": self.sd, "prior": self.prior,
                "prior_sd": self.prior_sd, "variance_ratio": self.variance_ratio, "resolved": self.resolved,
                "estimated": self.estimated}


@dataclass(frozen=True)
class FitStatus:
    """The fit diagnostic over the last window: NIS against its chi-square bounds."""

    nis: float
    dof: int
    lower: float
    upper: float
    window_s: float

    @property
    def nis_per_dof(self) -> float:
        return self.nis / self.dof if self.dof else math.nan

    @property
    def ok(self) -> bool:
        """False when the model no longer explains the measurements (NIS above the upper bound)."""
        return self.dof == 0 or self.nis <= self.upper

    @property
    def message(self) -> str:
        if self.dof == 0:
            return "no measurement in the window"
        verdict = "model fits the measurements" if self.ok else "model no longer explains the measurements"
        return (f"{verdict}: NIS {self.nis_per_dof:.2f} per degree of freedom over {self.window_s:g} s "
                f"({self.dof} dof; chi-square bounds {self.lower / self.dof:.2f}..{self.upper / self.dof:.2f})")


def chi2_bounds(dof: int, tail: float) -> tuple[float, float]:
    """Two-sided chi-square bounds with ``tail`` probability each side (scipy.stats.chi2)."""
    from scipy.stats import chi2

    if dof <= 0:
        return 0.0, math.inf
    return float(chi2.ppf(tail, dof)), float(chi2.isf(tail, dof))
