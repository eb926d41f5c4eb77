"""The ``estimation.*`` parameters of the node and the replay: names, defaults, validation (pure).

``estimation.measure`` names the measured IMU topics (``npts/imu``, ``patient/imu``, comma
separated); empty (the default) turns estimation off and the node is what it was without it.
``estimation.<field>`` are the fields of :class:`npts_roll.core.estimator.EstimatorConfig`;
``estimation.npts_imu.<field>`` and ``estimation.patient_imu.<field>`` are the conditioning
options (:class:`npts_roll.core.conditioning.ConditioningConfig`: mounting, sensor frame, ...) of
each measured IMU, as ``conditioning.<field>`` are the floor IMU's. All are read-only in the
node: they size and shape the filter, which starts with the node.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ..core.conditioning import ConditioningConfig
from ..core.errors import ParameterError
from ..core.estimator import Estimator, EstimatorConfig
from ..core.integrate import IntegratorConfig
from ..core.params import RollParams
from ..io import topics

PREFIX = "estimation."
#: Per-site prefix of a measured IMU's conditioning options.
SITE_PREFIX = {"npts": "estimation.npts_imu.", "patient": "estimation.patient_imu."}
_SKIP = ("measure",)


def _docs(cls: type) -> dict[str, str]:
    return {f.name: str(f.metadata.get("description", "")) for f in dataclasses.fields(cls)}


_ESTIMATOR_DOCS = {
    "estimate": "Parameters the measurements correct, comma separated (K_n_per_m, C_ns_per_m, k_n_per_m, "
                "c_ns_per_m); empty: all four; none: none. The others are held exactly at their priors.",
    "prior_rel_sd": "Prior standard deviation of the log of K, C, k, c (0.3: 30 %).",
    "walk_rel_per_sqrt_s": "Random walk of the log parameters [1/sqrt(s)]: how fast they may change.",
    "accel_noise_m_s2": "Measured IMUs' accelerometer noise, standard deviation per sample [m/s^2].",
    "gyro_noise_rad_s": "Measured IMUs' gyro noise, standard deviation per sample [rad/s].",
    "floor_accel_noise_m_s2": "Floor IMU accelerometer noise per sample, as process noise [m/s^2].",
    "floor_gyro_noise_rad_s": "Floor IMU gyro noise per sample, as process noise [rad/s].",
    "model_accel_m_s2_per_sqrt_hz": "Unmodelled acceleration, white [m/s^2/sqrt(Hz)].",
    "min_excitation": "Parameters learn only while the floor heave or roll rate RMS is this many times its "
                      "IMU noise.",
    "resolved_variance_ratio": "A parameter is resolved when its posterior variance is below this fraction of "
                               "its prior variance.",
    "fit_window_s": "Window of the fit diagnostic (normalized innovation squared) [s].",
    "fit_tail": "Tail probability of each chi-square bound of the fit diagnostic.",
    "stamp_offset_s": "Measured IMU stamp + this = floor IMU time [s] (a constant clock offset).",
    "max_delay_s": "Floor samples wait at most this long for the measured IMUs [s]; later measurements are "
                   "dropped as late (counted).",
    "update_rate_hz": "Measurement updates per second and measured IMU, at most; 0: every sample (each "
                      "sample is still conditioned, the prediction still runs at every floor sample).",
}


@dataclass(frozen=True)
class EstimationSettings:
    """Validated estimation settings: the filter's configuration and each measured IMU's conditioning."""

    config: EstimatorConfig
    conditioning: Mapping[str, ConditioningConfig]
    #: Measured topic of each site (relative names, as the node subscribes to them).
    topics: Mapping[str, str]

    def make_estimator(self, params: RollParams, integrator: IntegratorConfig) -> Estimator:
        return Estimator(params, self.config, integrator=integrator, conditioning=dict(self.conditioning))


def _ros(value: Any) -> Any:
    return ",".join(str(v) for v in value) if isinstance(value, tuple) else value


def specs() -> list[tuple[str, Any, str]]:
    """(name, default, description) of every ``estimation.*`` parameter, in declaration order."""
    out: list[tuple[str, Any, str]] = [(
        PREFIX + "measure", "",
        "Estimation: measured IMU topics, comma separated (npts/imu, patient/imu); empty: no estimation, the "
        "node predicts open loop as without it.")]
    default = EstimatorConfig()
    for f in dataclasses.fields(EstimatorConfig):
        if f.name in _SKIP:
            continue
        value = "" if f.name == "estimate" else _ros(getattr(default, f.name))
        out.append((PREFIX + f.name, value, f"Estimation: {_ESTIMATOR_DOCS.get(f.name, f.name)}"))
    cond = ConditioningConfig()
    docs = _docs(ConditioningConfig)
    for site, prefix in SITE_PREFIX.items():
        for f in dataclasses.fields(ConditioningConfig):
            out.append((prefix + f.name, getattr(cond, f.name),
                        f"Estimation, {site} IMU conditioning: {docs.get(f.name, f.name)}"))
    return out


def _split(text: Any, name: str) -> tuple[str, ...]:
    if not isinstance(text, str):
        raise ParameterError(f"{name} must be a comma-separated string, got {text!r}")
    return tuple(p.strip() for p in text.split(",") if p.strip())


def from_values(full: Mapping[str, Any]) -> EstimationSettings | None:
    """Estimation settings from a complete value set; None when ``estimation.measure`` is empty."""
    measured = _split(full.get(PREFIX + "measure", ""), PREFIX + "measure")
    if not measured:
        return None
    sites: list[str] = []
    site_topics: dict[str, str] = {}
    for topic in measured:
        site = topics.MEASURED_IMUS.get(topic.lstrip("/"))
        if site is None:
            raise ParameterError(f"estimation.measure: {topic!r} is not a measured IMU topic; use "
                                 f"{', '.join(topics.MEASURED_IMUS)} (remap to subscribe elsewhere)")
        if site in sites:
            raise ParameterError(f"estimation.measure names {topic!r} twice")
        sites.append(site)
        site_topics[site] = topics.NPTS_IMU if site == "npts" else topics.PATIENT_IMU
    kwargs: dict[str, Any] = {"measure": tuple(sites)}
    for f in dataclasses.fields(EstimatorConfig):
        if f.name in _SKIP:
            continue
        key = PREFIX + f.name
        if key in full:
            value = full[key]
            kwargs[f.name] = _split(value, key) if f.name == "estimate" else value
    config = EstimatorConfig(**kwargs)
    cond: dict[str, ConditioningConfig] = {}
    for site in sites:
        prefix = SITE_PREFIX[site]
        values = {f.name: full[prefix + f.name] for f in dataclasses.fields(ConditioningConfig) if prefix + f.name in full}
        try:
            cond[site] = ConditioningConfig(**values)
        except ParameterError as exc:
            raise ParameterError(f"{prefix}: {exc}") from None
        # The measured IMUs' conditioning has no levelling and no orientation input: refused,
        # rather than silently ignored.
        if cond[site].level != "none" or cond[site].use_orientation:
            raise ParameterError(f"{prefix}level must be none and {prefix}use_orientation false: a measured IMU "
                                 "is conditioned from its rates and configured mounting only")
    return EstimationSettings(config, cond, site_topics)
