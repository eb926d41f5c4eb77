"""The estimation's status, as the node's ``/diagnostics`` entry and the offline replay's (pure).

One function, :func:`status`, turns an :class:`~npts_roll.core.estimator.Estimator` into the level,
message and key/value pairs of a ``diagnostic_msgs/DiagnosticStatus``, so the live node
(:mod:`npts_roll.ros.estimation`) and ``replay --offline`` (:mod:`npts_roll.jobs.estimation_offline`)
say the same thing about the same filter. WARN when the filter is blind (a measured IMU silent,
gated out, read reversed, late or too slow while the floor moves; numerical restarts:
:meth:`Estimator.blind <npts_roll.core.estimator.Estimator.blind>`) or when the model no longer
explains the measurements (the NIS over its window above its chi-square bound); the message then
says why. :func:`parameter_values` is ``estimate/parameters``' positions, in
:func:`npts_roll.io.topics.estimate_parameter_names` order.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from ..core.estimator import BlindReason, Estimator
from .diagnostics import OK, WARN


@dataclass(frozen=True)
class EstimationStatus:
    """One status: level (``jobs.diagnostics`` OK/WARN), message, values, and the reasons it warns."""

    level: int
    message: str
    values: dict[str, str]
    #: (code, site, message) of each reason the filter is blind, and ("fit", "", message) when the
    #: model no longer fits.
    warnings: tuple[tuple[str, str, str], ...] = ()


def patient_source(estimator: Estimator) -> str:
    """Where ``estimate/patient/accel`` comes from now, in words."""
    if estimator.patient_from_filter:
        return "filter"
    missing = [p.name for p in estimator.parameters() if p.name in estimator.patient_gate and not p.resolved]
    return (f"open loop: {', '.join(missing)} not resolved yet (the filter's patient at an unresolved mattress "
            "can be worse than the model's)")


def status(estimator: Estimator, *, received: Mapping[str, int] | None = None, failed_now: int = 0,
           last_failure: str = "") -> EstimationStatus:
    """The status of ``estimator`` now. ``received``: samples the node took per site (a site with
    none is silent whatever the floor does); ``failed_now``: measured samples whose handling
    failed in this period (the node's count)."""
    fit = estimator.fit()
    params = estimator.parameters()
    counts = estimator.counts
    blind: list[BlindReason] = estimator.blind()
    warnings = [(b.code, b.site, b.message) for b in blind]
    if received is not None:
        for site, n in received.items():
            if n == 0 and not any(b.site == site and b.code == "silent" for b in blind):
                warnings.insert(0, ("silent", site, f"no sample from the {site} IMU yet: the estimates are the "
                                                    "model's without it"))
    if not fit.ok:
        warnings.append(("fit", "", fit.message))
    if failed_now:
        warnings.append(("failed", "", f"{failed_now} measured IMU samples failed in this period (not used): "
                                       f"{last_failure}"))
    level = WARN if warnings else OK
    source = patient_source(estimator)
    message = "; ".join(w[2] for w in warnings) if warnings else fit.message
    values = {"fit.nis_per_dof": f"{fit.nis_per_dof:.3f}", "fit.dof": str(fit.dof),
              "fit.bounds_per_dof": (f"{fit.lower / fit.dof:.3f}..{fit.upper / fit.dof:.3f}" if fit.dof else ""),
              "fit.window_s": f"{fit.window_s:g}", "fit.message": fit.message,
              **{f"measurements.{k}": str(v) for k, v in counts.items()},
              "patient.source": source,
              "blind": " | ".join(f"{w[0]}{'(' + w[1] + ')' if w[1] else ''}" for w in warnings if w[0] != "fit")}
    for p in params:
        state = "resolved" if p.resolved else ("held at its prior" if not p.estimated else "unresolved")
        values[f"parameter.{p.name}"] = (f"{p.value:.6g} +- {p.sd:.3g} ({state}; prior {p.prior:.6g} +- "
                                         f"{p.prior_sd:.3g}, variance ratio {p.variance_ratio:.3g})")
    for site, c in estimator.measured_counters.items():
        if received is not None:
            values[f"{site}_imu.received"] = str(received.get(site, 0))
        values[f"{site}_imu.rejected"] = " ".join(f"{k} {v}" for k, v in c.by_status.items() if v and k != "accepted")
        rho = estimator.roll_rate_correlation(site)
        values[f"{site}_imu.roll_rate_correlation"] = "" if math.isnan(rho) else f"{rho:+.3f}"
    return EstimationStatus(level, message, values, tuple(warnings))


def parameter_values(estimator: Estimator) -> list[float]:
    """``estimate/parameters`` positions (:func:`npts_roll.io.topics.estimate_parameter_names`)."""
    fit = estimator.fit()
    values: list[float] = []
    for p in estimator.parameters():
        values += [p.value, p.sd, 1.0 if p.resolved else 0.0, p.variance_ratio]
    dof = float(fit.dof)
    values += [fit.nis_per_dof if fit.dof else math.nan, fit.upper / dof if dof else math.nan,
               fit.lower / dof if dof else math.nan, dof, 1.0 if fit.ok else 0.0,
               1.0 if estimator.patient_from_filter else 0.0, float(estimator.counts["numerical_restarts"])]
    return values
