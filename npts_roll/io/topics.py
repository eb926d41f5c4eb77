"""The topic contract of ``roll_node``: names, types, QoS and message layouts (no rclpy inside).

Everything a subscriber or a bag writer needs to produce or read the node's topics without
knowing the pipeline: the live node (:mod:`npts_roll.ros.node`), the offline replay writing the same
topics into a bag, and the terminal monitor (:mod:`npts_roll.ros.monitor`) all take their names and
layouts from here. ``docs/topics.md`` is the prose version of this module.

Names are relative (so ``__ns:=`` and remapping work) except ``/diagnostics``, which ROS tools
expect at the root. QoS is described by :class:`QosSpec`, plain data the node turns into an
``rclpy`` profile; a bag writer copies it into its offered-QoS metadata.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Final, Literal

from ..core.errors import ParameterError

# --- names and types -----------------------------------------------------------------------------

#: Node name, also the key of its block in a ``--params-file`` (same as params.NODE_NAME).
NODE_NAME: Final = "roll_node"


def join_namespace(namespace: str, name: str) -> str:
    """Fully qualified name of ``name`` in ``namespace``, as rcl resolves a relative name.

    An absolute ``name`` (leading ``/``) is returned as given; a relative one is put under the
    namespace, whose empty tokens are dropped: ``""`` and ``"/"`` are the root, ``"ns"``,
    ``"/ns"`` and ``"/ns/"`` are all ``/ns`` (ROS 2 design, "Topic and Service name mapping to
    DDS": a namespace is a fully qualified name, a relative name is appended to it). The one
    place that joins names, for the monitor, the player's recorder and the params-file matcher.
    """
    if not name.strip("/"):
        raise ParameterError(f"cannot join an empty name to namespace {namespace!r}")
    if name.startswith("/"):
        return name
    return "/" + "/".join([*(t for t in namespace.split("/") if t), name])

IMU: Final = "floor/imu"
NPTS_ACCEL: Final = "npts/accel"
PATIENT_ACCEL: Final = "patient/accel"
NPTS_STATE: Final = "npts/state"
VIBRATION_PATIENT: Final = "vibration/patient"
DIAGNOSTICS: Final = "/diagnostics"
#: The current trip's totals (layout with the trips, below).
TRIP_CURRENT: Final = "trip/current"

#: Spectrum key (as in ``Monitor.spectra()``) -> topic.
PSD_TOPICS: Final[Mapping[str, str]] = {
    "npts_vertical": "psd/npts_vertical",
    "npts_roll": "psd/npts_roll",
    "patient_vertical": "psd/patient_vertical",
    "floor_vertical": "psd/floor_vertical",
}

IMU_TYPE: Final = "sensor_msgs/msg/Imu"
ACCEL_TYPE: Final = "geometry_msgs/msg/AccelStamped"
JOINT_STATE_TYPE: Final = "sensor_msgs/msg/JointState"
PSD_TYPE: Final = "std_msgs/msg/Float64MultiArray"
METRICS_TYPE: Final = "sensor_msgs/msg/JointState"
DIAGNOSTICS_TYPE: Final = "diagnostic_msgs/msg/DiagnosticArray"
TRIP_CURRENT_TYPE: Final = "sensor_msgs/msg/JointState"

#: Topic -> message type, every topic the node reads or writes (services aside: ``trip/end``).
#: ``npts_roll.ros.topic_tap`` has a QoS for each; a topic added here needs one there.
TYPES: Final[Mapping[str, str]] = {
    IMU: IMU_TYPE,
    NPTS_ACCEL: ACCEL_TYPE,
    PATIENT_ACCEL: ACCEL_TYPE,
    NPTS_STATE: JOINT_STATE_TYPE,
    **{topic: PSD_TYPE for topic in PSD_TOPICS.values()},
    VIBRATION_PATIENT: METRICS_TYPE,
    TRIP_CURRENT: TRIP_CURRENT_TYPE,
    DIAGNOSTICS: DIAGNOSTICS_TYPE,
}

#: ``npts/state`` joint names, kept for the layout. Position = (s, q2, q3) of the model's relative form
#: (``model.RELATIVE_STATE_NAMES``, SAE): under "q1" is s = q1 - z, the NPTS deflection from the floor
#: pivot, not the absolute q1; velocity = their rates.
STATE_JOINTS: Final = ("q1", "q2", "q3")

#: Frame ids by default (parameters ``npts_frame_id``, ``patient_frame_id``).
NPTS_FRAME: Final = "npts"
PATIENT_FRAME: Final = "patient"

#: Name of the node's entry in ``/diagnostics`` (``<node name>: <part>``, the diagnostic_updater habit).
DIAGNOSTIC_NAME_SUFFIX: Final = "pipeline"


def diagnostic_name(node_name: str = NODE_NAME) -> str:
    return f"{node_name}: {DIAGNOSTIC_NAME_SUFFIX}"


#: Period of ``/diagnostics`` [s].
DIAGNOSTICS_PERIOD_S: Final = 1.0

# --- QoS -----------------------------------------------------------------------------------------

Reliability = Literal["best_effort", "reliable"]
Durability = Literal["volatile", "transient_local"]
RELIABILITIES: Final = ("best_effort", "reliable")


@dataclass(frozen=True)
class QosSpec:
    """A KEEP_LAST QoS profile as plain data."""

    reliability: Reliability
    depth: int
    durability: Durability = "volatile"

    def __post_init__(self) -> None:
        if self.reliability not in RELIABILITIES:
            raise ParameterError(f"reliability must be one of {', '.join(RELIABILITIES)}, got {self.reliability!r}")
        if self.durability not in ("volatile", "transient_local"):
            raise ParameterError(f"durability must be volatile or transient_local, got {self.durability!r}")
        if isinstance(self.depth, bool) or not isinstance(self.depth, int) or not 1 <= self.depth <= 100_000:
            raise ParameterError(f"QoS depth must be an integer within 1..100000, got {self.depth!r}")


#: Input default: sensor-data QoS (best effort) with a deeper queue than rclpy's 5, so a 50 ms
#: scheduling hiccup at 1 kHz loses nothing; a bag replay sets ``imu_qos_reliability:=reliable``.
IMU_QOS: Final = QosSpec("best_effort", 50)
#: Per-sample outputs (``npts/accel``, ``patient/accel``, ``npts/state``).
OUTPUT_QOS: Final = QosSpec("reliable", 100)
#: Low-rate outputs (spectra, metrics) keep their latest message for late joiners (a UI opened
#: after the node gets the current spectrum at once) when the outputs are reliable.
LATCHED_DEPTH: Final = 1
DIAGNOSTICS_QOS: Final = QosSpec("reliable", 10)


def low_rate_qos(output: QosSpec) -> QosSpec:
    """QoS of the spectra and metrics for the per-sample output QoS ``output``."""
    durability: Durability = "transient_local" if output.reliability == "reliable" else "volatile"
    return QosSpec(output.reliability, LATCHED_DEPTH, durability)


# --- PSD layout (std_msgs/Float64MultiArray) ------------------------------------------------------
#
#   layout.dim[0] = {label: "rows: frequency_hz | <quantity> [<units>]", size: 2, stride: 2 n}
#   layout.dim[1] = {label: "bins", size: n, stride: n}
#   layout.data_offset = 0
#   data = frequency_hz[0..n) followed by psd[0..n)
#
# i.e. a row-major 2 x n matrix whose row 0 is the frequency axis [Hz] and row 1 the one-sided
# PSD in <units>; <quantity> is "<spectrum key>_psd".

PSD_ROWS_PREFIX: Final = "rows: frequency_hz | "
PSD_BINS_LABEL: Final = "bins"
_PSD_ROWS_RE: Final = re.compile(r"^rows: frequency_hz \| (?P<quantity>[^\[\]]+?) \[(?P<units>[^\[\]]+)\]$")

def psd_quantity(key: str) -> str:
    return f"{key}_psd"


def psd_rows_label(quantity: str, units: str) -> str:
    """``"rows: frequency_hz | npts_vertical_psd [(m/s^2)^2/Hz]"``."""
    if not quantity or any(c in quantity for c in "[]|") or not units or any(c in units for c in "[]"):
        raise ParameterError(f"PSD quantity/units must be non-empty without brackets or bars: {quantity!r} {units!r}")
    return f"{PSD_ROWS_PREFIX}{quantity} [{units}]"


def psd_dims(quantity: str, units: str, n_bins: int) -> list[tuple[str, int, int]]:
    """The ``(label, size, stride)`` of each ``layout.dim`` of a PSD message with ``n_bins`` bins."""
    return [(psd_rows_label(quantity, units), 2, 2 * n_bins), (PSD_BINS_LABEL, n_bins, n_bins)]


@dataclass(frozen=True)
class DecodedPsd:
    """A PSD message read back: frequency axis [Hz], PSD in ``units``."""

    quantity: str
    units: str
    freq_hz: tuple[float, ...]
    psd: tuple[float, ...]

    @property
    def df_hz(self) -> float:
        return self.freq_hz[1] - self.freq_hz[0] if len(self.freq_hz) > 1 else math.nan

    def peak_hz(self, fmin_hz: float = 0.5, fmax_hz: float | None = None) -> float:
        """Frequency of the largest bin in ``[fmin_hz, fmax_hz]`` (NaN if there is none)."""
        hi = math.inf if fmax_hz is None else fmax_hz
        best = math.nan
        best_value = -math.inf
        for f, p in zip(self.freq_hz, self.psd, strict=True):
            if fmin_hz <= f <= hi and p > best_value:
                best, best_value = f, p
        return best


def decode_psd(dims: Sequence[tuple[str, int, int]], data: Sequence[float], data_offset: int = 0) -> DecodedPsd:
    """Read a PSD message from its ``layout`` and ``data``; raises ParameterError if malformed."""
    if len(dims) != 2:
        raise ParameterError(f"PSD layout must have 2 dims (rows, bins), got {len(dims)}")
    (rows_label, rows, rows_stride), (bins_label, n, bins_stride) = dims
    match = _PSD_ROWS_RE.match(rows_label)
    if match is None or bins_label != PSD_BINS_LABEL:
        raise ParameterError(f"not a PSD layout: dim labels {rows_label!r}, {bins_label!r}")
    if rows != 2 or rows_stride != 2 * n or bins_stride != n or len(data) != data_offset + 2 * n:
        raise ParameterError(
            f"PSD layout sizes do not add up: rows {rows} (stride {rows_stride}), bins {n} (stride {bins_stride}), "
            f"{len(data)} data values from offset {data_offset}"
        )
    values = [float(v) for v in data[data_offset:]]
    return DecodedPsd(match["quantity"], match["units"], tuple(values[:n]), tuple(values[n:]))


# --- vibration metrics (sensor_msgs/JointState used as a named array) -----------------------------
#
# name[i] is "<axis>.<ExposureMetrics field>" or "psd.<spectrum key>.peak_hz"; position[i] is its
# value; velocity and effort are empty. Float fields are published as they are, bool fields as
# 0/1, Literal (enumerated) string fields as the index of the value in the Literal (see
# enum_codes()); free-text string fields (the weighting name) are not published, the axis says it.

#: Monitor.exposure() key -> metric name prefix, and the ISO 2631-1 weighting each axis uses.
METRIC_AXES: Final[Mapping[str, str]] = {"patient_vertical": "vertical", "patient_lateral": "lateral"}
AXIS_WEIGHTING: Final[Mapping[str, str]] = {"vertical": "Wk", "lateral": "Wd"}
PEAK_SUFFIX: Final = "peak_hz"


def peak_metric_name(key: str) -> str:
    return f"psd.{key}.{PEAK_SUFFIX}"


def metric_name(axis: str, field: str) -> str:
    return f"{axis}.{field}"


@functools.cache
def metric_fields() -> tuple[tuple[str, str, tuple[str, ...] | None], ...]:
    """(field, kind, codes) of every published ExposureMetrics field, in dataclass order.

    Kinds are ``float``, ``bool`` and ``enum`` (a ``Literal`` of strings; codes are its values in
    order). Read from the dataclass, so a field added to ExposureMetrics later is published too.
    """
    from ..analysis.iso2631 import ExposureMetrics  # scipy: only when metrics are wanted

    hints = typing.get_type_hints(ExposureMetrics)
    out: list[tuple[str, str, tuple[str, ...] | None]] = []
    for f in dataclasses.fields(ExposureMetrics):
        hint = hints.get(f.name, object)
        if hint is bool:
            out.append((f.name, "bool", None))
        elif hint in (float, int):
            out.append((f.name, "float", None))
        elif typing.get_origin(hint) is Literal:
            out.append((f.name, "enum", tuple(str(a) for a in typing.get_args(hint))))
    return tuple(out)


def enum_codes() -> dict[str, tuple[str, ...]]:
    """Enumerated metric field -> its values; the published number is the index."""
    return {name: codes for name, kind, codes in metric_fields() if kind == "enum" and codes is not None}


def metric_value(value: object, kind: str, codes: tuple[str, ...] | None) -> float:
    """The float a metric field is published as."""
    if kind == "enum":
        assert codes is not None
        return float(codes.index(str(value))) if value in codes else math.nan
    if kind == "bool":
        return 1.0 if value else 0.0
    return float(value)  # type: ignore[arg-type]


#: The patient band of the vertical axis (npts_roll.analysis.patient_band) at the end of
#: ``vibration/patient``: the ends of a_w and VDV over the prior box, and the lowest and highest
#: health zone over it (indices into the ``health_zone`` codes; equal when the band straddles none).
BAND_METRIC_NAMES: Final = ("band.a_w_rms_m_s2_low", "band.a_w_rms_m_s2_high", "band.vdv_m_s175_low",
                            "band.vdv_m_s175_high", "band.health_zone_low", "band.health_zone_high")


def decode_band(values: Mapping[str, float]) -> dict[str, object]:
    """The band of a ``vibration/patient`` message by name: ``[low, high]`` per figure (None where NaN)
    and its zone, ``"between caution and above"`` when it straddles (None before there is one)."""
    def num(name: str) -> float | None:
        v = values.get(name, math.nan)
        return float(v) if math.isfinite(v) else None

    lo = decode_enum("vertical.health_zone", values.get("band.health_zone_low", math.nan))
    hi = decode_enum("vertical.health_zone", values.get("band.health_zone_high", math.nan))
    return {"a_w_rms_m_s2": [num("band.a_w_rms_m_s2_low"), num("band.a_w_rms_m_s2_high")],
            "vdv_m_s175": [num("band.vdv_m_s175_low"), num("band.vdv_m_s175_high")],
            "health_zone": lo if lo is None or hi is None or lo == hi else f"between {lo} and {hi}"}


def metrics_names(spectrum_keys: Sequence[str] = tuple(PSD_TOPICS)) -> list[str]:
    """Every name of ``vibration/patient``, in published order (fixed for the node's lifetime)."""
    names = [metric_name(axis, field) for axis in METRIC_AXES.values() for field, _, _ in metric_fields()]
    names += [peak_metric_name(key) for key in spectrum_keys]
    return names + list(BAND_METRIC_NAMES)


def decode_enum(name: str, value: float) -> str | None:
    """The string an enumerated metric stands for (``vertical.health_zone`` 1.0 -> "caution")."""
    field = name.split(".", 1)[-1]
    codes = enum_codes().get(field)
    if codes is None or not math.isfinite(value) or not 0 <= int(value) < len(codes):
        return None
    return codes[int(value)]


# --- trips (sensor_msgs/JointState used as a named array, like vibration/patient) ----------------
#
# trip/current: name[i] is one figure of the current (or last ended) trip, units in the name;
# position[i] its value, NaN while unknown; header.stamp the last answered sample's stamp and
# header.frame_id the trip's id (its UTC start, as in the journal and `npts-roll trips`).
# *.eu_zone and *.health_zone are indices into TRIP_EU_ZONES and TRIP_HEALTH_ZONES, trip.state
# into TRIP_STATES. trip/end (std_srvs/srv/Trigger) ends the trip now.

TRIP_END: Final = "trip/end"
TRIP_END_TYPE: Final = "std_srvs/srv/Trigger"
TRIP_STATES: Final = ("none", "open", "ended")
TRIP_HEALTH_ZONES: Final = ("none", "below", "caution", "above", "too_short")
TRIP_EU_ZONES: Final = ("below_action", "above_action", "above_limit", "too_short")
#: Every name of trip/current, in published order (fixed for the node's lifetime).
TRIP_NAMES: Final = (
    "trip.state", "trip.start_unix_s", "trip.measured_s", "trip.span_s", "trip.wall_s", "trip.gap_s",
    "trip.sessions", "trip.restarts", "trip.rejected", "trip.resets",
    "patient.a_w_rms_m_s2", "patient.vdv_m_s175", "patient.total_value_m_s2", "patient.total_vdv_m_s175",
    "patient.a8_m_s2", "patient.time_above_action_s", "patient.time_to_action_s", "patient.eu_zone",
    "patient.health_zone",
    "vertical.mtvv_linear_m_s2", "vertical.peak_m_s2", "vertical.crest_factor",
    "lateral.a_w_rms_m_s2", "lateral.vdv_m_s175",
    "transmission.npts_to_patient_vertical_rms_ratio", "transmission.floor_to_patient_vertical_rms_ratio",
    "journal.ok", "journal.writes", "journal.failures",
    # The patient weight in force (kg), whether it was given (1) or is model.m_kg's (0), and the
    # number of weight segments of the trip (npts_roll.analysis.trip_patient).
    "patient.mass_kg", "patient.weight_given", "patient.weight_segments",
)

# --- diagnostics keys ----------------------------------------------------------------------------

#: Keys of the node's DiagnosticStatus values that a monitor reads (values are strings).
DIAG_INPUT_RATE: Final = "input_rate_hz"
DIAG_RECEIVED: Final = "received"
DIAG_ANSWERED: Final = "answered"
DIAG_KEEPS_UP: Final = "keeps_up"
DIAG_REJECTED_PREFIX: Final = "rejected."
DIAG_DROPPED_PREFIX: Final = "dropped."
DIAG_RESETS_PREFIX: Final = "resets."
#: ``subscribers.<topic>``: readers the node's publisher of a per-sample topic has matched (0: the
#: topic is neither encoded nor published); ``publishers.floor/imu``: writers its IMU subscription
#: has matched. The node's own view of discovery, which a subscriber's counts cannot show.
DIAG_SUBSCRIBERS_PREFIX: Final = "subscribers."
DIAG_IMU_PUBLISHERS: Final = f"publishers.{IMU}"

# --- estimation (``estimation.measure``; docs/topics.md, "Estimation") ---------------------------

NPTS_IMU: Final = "npts/imu"
PATIENT_IMU: Final = "patient/imu"
#: Measured IMU topic -> the estimator's site (:data:`npts_roll.core.estimator.SITES`).
MEASURED_IMUS: Final[Mapping[str, str]] = {NPTS_IMU: "npts", PATIENT_IMU: "patient"}
ESTIMATE_NPTS_ACCEL: Final = "estimate/npts/accel"
ESTIMATE_PATIENT_ACCEL: Final = "estimate/patient/accel"
ESTIMATE_PARAMETERS: Final = "estimate/parameters"
#: The measured transmission from the body IMUs, rolling (docs/topics.md, "Estimation").
TRANSMISSION_MEASURED: Final = "transmission/measured"
#: Topics the node adds when it estimates, with their types.
ESTIMATION_TYPES: Final[Mapping[str, str]] = {
    NPTS_IMU: IMU_TYPE,
    PATIENT_IMU: IMU_TYPE,
    ESTIMATE_NPTS_ACCEL: ACCEL_TYPE,
    ESTIMATE_PATIENT_ACCEL: ACCEL_TYPE,
    ESTIMATE_PARAMETERS: METRICS_TYPE,
    TRANSMISSION_MEASURED: METRICS_TYPE,
}
#: ``transmission/measured`` pairs and, per pair, its figures (``<pair>.<key>``, NaN where the
#: pair is not measured or has no reliable bin), as summary.json ``transmission`` words them.
TRANSMISSION_PAIRS: Final = ("floor_to_npts_vertical", "floor_to_patient_vertical", "npts_to_patient_vertical")
TRANSMISSION_KEYS: Final = ("peak_hz", "peak_gain", "peak_phase_deg", "coherence_at_peak", "rms_ratio",
                            "model_peak_hz", "model_gain_at_peak", "reliable_fraction", "segments_averaged",
                            "band_max_hz")
TRANSMISSION_NAMES: Final = tuple(f"{pair}.{key}" for pair in TRANSMISSION_PAIRS for key in TRANSMISSION_KEYS)
#: Name of the estimator's entry in ``/diagnostics`` after ``<node name>: ``.
ESTIMATION_DIAGNOSTIC_SUFFIX: Final = "estimation"


def estimate_parameter_names(param_names: Sequence[str]) -> list[str]:
    """``estimate/parameters`` names, in order: per parameter (units in its name) the value, its
    standard deviation, ``.resolved`` (1/0) and ``.variance_ratio`` (posterior / prior, of its
    log); then the fit diagnostic: NIS per degree of freedom over the window, its upper and
    lower chi-square bounds, the degrees of freedom, and ``fit.ok`` (1/0); ``patient.from_filter``
    (1: ``estimate/patient/accel`` is the filter's, 0: the open loop's until the mattress is
    resolved) and ``numerical_restarts`` (since the start)."""
    names: list[str] = []
    for p in param_names:
        names += [p, f"{p}.sd", f"{p}.resolved", f"{p}.variance_ratio"]
    return [*names, "fit.nis_per_dof", "fit.upper_per_dof", "fit.lower_per_dof", "fit.dof", "fit.ok",
            "patient.from_filter", "numerical_restarts"]
