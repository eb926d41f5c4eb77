"""Which floor channels a recording really measured, and which outputs that leaves standing.

A recording may lack inputs: a CSV export without gyro columns, a single-axis accelerometer, an
Imu whose ``angular_velocity_covariance[0]`` is -1 ("no estimate for this data element", per the
``sensor_msgs/Imu`` message definition). The pipeline still runs on zeros in their place, so the
measured channels keep their predictions, but every output that depends on a missing channel is
reported as *not measured* (null in summary.json), never as a number computed from zeros.

The rule (``docs/inputs.md``):

1. Sensor axes: each of the 3 accelerometer and 3 gyro axes is measured or not.
2. Vehicle channels, after the mounting rotation ``R = sensor_to_sae``: a vehicle axis is
   measured only if every sensor axis feeding it (``|R[i, j]| > 1e-9``) is. Heave is the SAE z
   specific force, sway the SAE y specific force, roll the SAE x rate.
3. Outputs: vertical outputs depend on heave; roll and lateral outputs on sway and roll
   (:data:`OUTPUT_INPUTS`). In the roll-plane model the floor's sway and roll drive the roll
   mode, and heave drives the vertical modes; the vertical response to sway and roll vanishes to
   first order about the level equilibrium (``docs/inputs.md`` gives the figures).
"""

from __future__ import annotations

from collections.abc import Mapping, MutableMapping
from dataclasses import dataclass, field
from typing import Final

import numpy as np

#: The vehicle channels, in the order of :class:`MeasuredChannels`.
CHANNELS: Final = ("heave", "sway", "roll")
#: Output name (spectra, exposure metrics) -> the channels it needs.
OUTPUT_INPUTS: Final[Mapping[str, tuple[str, ...]]] = {
    "floor_vertical": ("heave",),
    "npts_vertical": ("heave",),
    "patient_vertical": ("heave",),
    "npts_roll": ("sway", "roll"),
    "npts_lateral": ("sway", "roll"),
    "patient_lateral": ("sway", "roll"),
    "floor_roll": ("roll",),
    "floor_lateral": ("sway",),
}
AXES: Final = ("x", "y", "z")
#: Below this a mounting-matrix entry is taken for an exact zero (rounding of cos(pi/2)).
_COUPLING_EPS: Final = 1e-9
#: Bag custom_data key (JSON: topic -> comma list such as ``gyro_x,gyro_y,gyro_z``) naming the
#: sensor axes a recording lacked; written by ``make-bag --from-csv``, read by the offline replay.
UNMEASURED_KEY: Final = "npts_roll.unmeasured_axes"
#: summary.json sections whose keys are body-IMU measurements, not predictions from the floor.
_MEASURED_SECTIONS: Final = ("measured_psd_peak_hz",)


@dataclass(frozen=True)
class SensorAxes:
    """Which sensor axes carry data (sensor frame, before mounting), and why the others do not."""

    accel: tuple[bool, bool, bool] = (True, True, True)
    gyro: tuple[bool, bool, bool] = (True, True, True)
    reasons: tuple[str, ...] = ()

    @staticmethod
    def from_imu_covariances(linear_acceleration_cov: np.ndarray, angular_velocity_cov: np.ndarray) -> SensorAxes:
        """Per the sensor_msgs/Imu definition, covariance element 0 = -1 means "not provided".

        A channel that any accepted message declares not provided is taken as not measured: the
        values in those messages are placeholders, and mixing them with data would be a number
        computed from zeros.
        """
        reasons = []
        acc_ok = not bool(np.any(np.asarray(linear_acceleration_cov)[:, 0] == -1.0)) if len(linear_acceleration_cov) else True
        gyro_ok = not bool(np.any(np.asarray(angular_velocity_cov)[:, 0] == -1.0)) if len(angular_velocity_cov) else True
        if not acc_ok:
            reasons.append("linear_acceleration_covariance[0] == -1 (accelerometer not provided)")
        if not gyro_ok:
            reasons.append("angular_velocity_covariance[0] == -1 (gyro not provided)")
        return SensorAxes((acc_ok,) * 3, (gyro_ok,) * 3, tuple(reasons))

    @staticmethod
    def from_names(missing: str, reason: str) -> SensorAxes:
        """From a comma list like ``accel_x,gyro_x,gyro_y,gyro_z`` (a bag's custom_data)."""
        names = {m.strip() for m in missing.split(",") if m.strip()}
        accel = tuple(f"accel_{a}" not in names for a in AXES)
        gyro = tuple(f"gyro_{a}" not in names for a in AXES)
        return SensorAxes(accel, gyro, (reason,) if names else ())  # type: ignore[arg-type]

    def missing_names(self) -> list[str]:
        """``accel_x``-style names of the axes not measured."""
        return [f"accel_{a}" for a, ok in zip(AXES, self.accel, strict=True) if not ok] + [
            f"gyro_{a}" for a, ok in zip(AXES, self.gyro, strict=True) if not ok
        ]

    def __and__(self, other: SensorAxes) -> SensorAxes:
        """Measured in both (two sources of evidence about the same sensor)."""
        accel = tuple(a and b for a, b in zip(self.accel, other.accel, strict=True))
        gyro = tuple(a and b for a, b in zip(self.gyro, other.gyro, strict=True))
        return SensorAxes(accel, gyro, self.reasons + other.reasons)  # type: ignore[arg-type]


@dataclass(frozen=True)
class MeasuredChannels:
    """Which vehicle channels are measured; what replay hands to the analysis."""

    heave: bool = True
    sway: bool = True
    roll: bool = True
    reasons: Mapping[str, str] = field(default_factory=dict)
    """Channel -> why it is not measured."""

    @staticmethod
    def from_sensor(axes: SensorAxes, sensor_to_sae: np.ndarray) -> MeasuredChannels:
        """Rule 2 of the module docstring: a vehicle axis needs every sensor axis feeding it."""
        rot = np.asarray(sensor_to_sae, dtype=np.float64)
        acc = np.asarray(axes.accel, dtype=bool)
        gyro = np.asarray(axes.gyro, dtype=bool)
        feeds = np.abs(rot) > _COUPLING_EPS

        def measured(row: int, have: np.ndarray) -> bool:
            return bool(np.all(have[feeds[row]]))

        def missing(row: int, have: np.ndarray, kind: str) -> str:
            names = ", ".join(f"{kind}_{AXES[j]}" for j in np.flatnonzero(feeds[row] & ~have))
            why = "; ".join(axes.reasons)
            return f"needs sensor {names}, not measured" + (f" ({why})" if why else "")

        # SAE: x forward (roll rate p), y right (sway), z down (heave).
        flags = {"heave": measured(2, acc), "sway": measured(1, acc), "roll": measured(0, gyro)}
        reasons = {}
        if not flags["heave"]:
            reasons["heave"] = missing(2, acc, "accel")
        if not flags["sway"]:
            reasons["sway"] = missing(1, acc, "accel")
        if not flags["roll"]:
            reasons["roll"] = missing(0, gyro, "gyro")
        return MeasuredChannels(flags["heave"], flags["sway"], flags["roll"], reasons)

    @property
    def complete(self) -> bool:
        return self.heave and self.sway and self.roll

    def channel(self, name: str) -> bool:
        return bool(getattr(self, name))

    def measures(self, output: str) -> bool:
        """Whether ``output`` (a key of :data:`OUTPUT_INPUTS`) stands on measured channels only.

        Names outside the table are not predictions from the floor and count as measured.
        """
        return all(self.channel(c) for c in OUTPUT_INPUTS.get(output, ()))

    def not_measured(self) -> list[str]:
        """The channels not measured, in :data:`CHANNELS` order."""
        return [c for c in CHANNELS if not self.channel(c)]

    def as_dict(self) -> dict[str, object]:
        """For summary.json: the flags, the reasons, and the outputs left out."""
        return {
            **{c: self.channel(c) for c in CHANNELS},
            "reasons": dict(self.reasons),
            "outputs_not_measured": sorted(k for k in OUTPUT_INPUTS if not self.measures(k)),
        }


def _output_of(key: str) -> str:
    """The output a summary key is about (``patient_lateral_rms_m_s2`` -> ``patient_lateral``), or ``""``."""
    for name in OUTPUT_INPUTS:
        if key == name or key.startswith(name + "_"):
            return name
    return ""


def null_unmeasured(summary: MutableMapping[str, object], channels: MeasuredChannels) -> list[str]:
    """Set to None every summary entry that depends on a channel not measured; returns their paths.

    Applies to each section (a dict) of ``summary`` keyed by output names (``psd_peak_hz``,
    ``iso2631`` and any added later), except sections of body-IMU measurements, and to top-level
    entries named after one output (``floor_vertical_rms_m_s2``). Adds
    ``summary["measured_channels"]``.
    """
    nulled: list[str] = []
    if not channels.complete:
        for section, value in summary.items():
            if section in _MEASURED_SECTIONS:
                continue
            if isinstance(value, dict):
                for key in value:
                    if key in OUTPUT_INPUTS and not channels.measures(key) and value[key] is not None:
                        value[key] = None
                        nulled.append(f"{section}.{key}")
            elif value is not None and not channels.measures(_output_of(section)):
                summary[section] = None  # a top-level number of one output, like patient_lateral_rms_m_s2
                nulled.append(section)
    summary["measured_channels"] = channels.as_dict()
    return nulled
