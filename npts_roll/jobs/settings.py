"""The node's parameters as plain data: names, types, defaults, validation and one file loader.

Pure (no rclpy): the node (:mod:`npts_roll.ros.node`) declares :func:`parameter_specs` as its ROS
parameters and turns a complete set of values into :class:`Settings`; the offline replay and the
fit read the very same file with :func:`load_settings` and run the same :class:`Settings`, so a
mounting, a sensor frame or a Welch preset means the same thing live and offline.

Parameter files
---------------
:func:`load_settings` takes the node's own ``--params-file`` format (ROS 2, "Passing ROS
arguments to nodes via the command-line", YAML parameter files)::

    /**/roll_node:            # or roll_node:, /roll_node:, /<ns>/roll_node:, /**:, /*/roll_node:
      ros__parameters:
        model.K_n_per_m: 300000.0
        conditioning:         # nested keys are joined with dots, as rcl_yaml_param_parser does
          sensor_frame: frd

or a flat mapping of the same names (``model.K_n_per_m: 300000.0``; bare model names such as
``K_n_per_m`` are accepted there too, as in a file written by older ``fit --out``), or the
``settings`` mapping of an offline ``summary.json``. Blocks of other nodes are left alone.
Every key must be a parameter the node declares and every value of its type, under ROS 2's
typing rules with one widening: an integer is taken for a double (``330000`` for
``model.K_n_per_m``; the node widens it the same way). A bool, a string or a list for a number,
or a fraction for an integer, is refused. An unknown key is refused with the closest valid one
named (:mod:`difflib`), so a misspelling never silently leaves a default in effect.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from ..analysis.monitoring import Monitor
from ..analysis.patient_band import PatientBand
from ..analysis.spectra import WelchConfig
from ..core import patient
from ..core.conditioning import ConditioningConfig
from ..core.errors import ParameterError
from ..core.integrate import TABLEAUX, IntegratorConfig
from ..core.params import NODE_NAME, ROS_PREFIX, RollParams
from ..core.pipeline import Pipeline
from ..io import topics
from . import estimation_settings
from .estimation_settings import EstimationSettings

#: Parameters rclpy declares on every node; a params file may set them, the settings ignore them.
ROS_OWN_PARAMETERS: dict[str, Any] = {"use_sim_time": False, "start_type_description_service": True}


@dataclass(frozen=True)
class ParamSpec:
    """One declared parameter: name, default (its type is the parameter's), descriptor fields."""

    name: str
    default: Any
    description: str
    read_only: bool = False
    float_range: tuple[float, float] | None = None
    int_range: tuple[int, int] | None = None

    @property
    def type_name(self) -> str:
        """The ROS 2 parameter type the default gives: bool, integer, double or string."""
        return _type_name(self.default)


def _type_name(value: Any) -> str:
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "double"
    if isinstance(value, str):
        return "string"
    if isinstance(value, (list, tuple)):
        return "list"
    if value is None:
        return "nothing"
    return type(value).__name__


def field_docs(cls: type) -> dict[str, str]:
    """Field descriptions of a dataclass: each field's ``field(metadata={"description": ...})``.

    Read from the class itself (:func:`dataclasses.fields`), so a field added to the core later
    is described where it is defined, without touching this module; a field without one is left
    out (and :func:`parameter_specs` refuses it).
    """
    return {f.name: str(f.metadata["description"]) for f in dataclasses.fields(cls) if f.metadata.get("description")}


def _description(docs: dict[str, str], cls: type, name: str) -> str:
    try:
        return docs[name]
    except KeyError:  # a programming error: every parameter is described where it is defined
        raise RuntimeError(f'{cls.__name__}.{name} has no field(metadata={{"description": ...}})') from None


_NODE_DOCS = {
    "dt_s": "Largest integrator step [s]; each sample interval is split into equal sub-steps no longer than this.",
    "integrator_scheme": f"Explicit Runge-Kutta scheme: {', '.join(TABLEAUX)}.",
    "imu_rate_hz": "Nominal IMU rate [Hz] for spectra and metrics; 0 estimates it from the first stamps.",
    "psd_rate_hz": "Rate of the psd/* and vibration/patient messages [Hz].",
    "iso.exposure_duration_s": "Daily exposure the record stands for in the ISO 2631-1 Annex B comparison [s]; "
    "0 uses the measured duration.",
    "max_lag_s": "Drop (and count) a sample arriving this much later than the recent best arrival-minus-stamp "
    "offset [s]; 0 never drops.",
    "npts_frame_id": "frame_id of npts/accel and npts/state (the NPTS centre of mass, FLU).",
    "patient_frame_id": "frame_id of patient/accel (the patient, FLU).",
    "imu_qos_reliability": "floor/imu reliability: best_effort (sensor data) or reliable (lossless bag replay).",
    "imu_qos_depth": "floor/imu KEEP_LAST queue depth [messages]; older samples are dropped by the middleware.",
    "output_qos_reliability": "Reliability of every output (reliable or best_effort).",
    "output_qos_depth": "KEEP_LAST depth of npts/accel, patient/accel, npts/state [messages].",
    "trip.journal_dir": "Directory of the trip journal (SQLite, journal.sqlite3); empty keeps trips in memory only.",
    "trip.end_after_s": "A trip ends after this long without an answered sample [s] (or on the trip/end service).",
    "trip.sync_period_s": "How often the trip is written to the journal [s]; a power cut loses at most this much.",
    "trip.resume_within_s": "A node restarted within this long of the journal's last write continues the open trip [s]; "
    "0 always starts a new one.",
}

#: WelchConfig fields that are not parameters (fs comes from imu_rate_hz or the stamps).
_WELCH_SKIP = ("fs_hz",)
#: Placeholder rate to validate the Welch settings while the rate is still to be estimated.
_FS_PLACEHOLDER_HZ = 1000.0
_WELCH_TEMPLATE = WelchConfig(fs_hz=_FS_PLACEHOLDER_HZ)


def _ros_value(value: Any) -> Any:
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    return value


def parameter_specs() -> list[ParamSpec]:
    """Every parameter of the node, in declaration order, with its default."""
    specs: list[ParamSpec] = []
    docs = field_docs(RollParams)
    for f in dataclasses.fields(RollParams):
        specs.append(ParamSpec(ROS_PREFIX + f.name, float(f.default), f"Model: {_description(docs, RollParams, f.name)}"))  # type: ignore[arg-type]
    specs.append(ParamSpec(patient.PARAM, 0.0, patient.DESCRIPTION, float_range=(0.0, patient.MAX_KG)))
    specs += [ParamSpec(name, value, patient.BAND_DOCS[name]) for name, value in patient.BAND_DEFAULTS.items()]
    defaults = IntegratorConfig()
    specs.append(ParamSpec("dt_s", defaults.dt_s, _NODE_DOCS["dt_s"], float_range=(1e-6, 0.02)))
    specs.append(ParamSpec("integrator_scheme", defaults.scheme, _NODE_DOCS["integrator_scheme"]))
    docs = field_docs(ConditioningConfig)
    cond = ConditioningConfig()
    for f in dataclasses.fields(ConditioningConfig):
        value = getattr(cond, f.name)
        rng = None
        if f.name.startswith("mount_") and f.name.endswith("_rad"):
            rng = (-2.0 * math.pi, 2.0 * math.pi)
        elif f.name == "highpass_hz":
            rng = (0.001, 1.0)
        specs.append(ParamSpec(f"conditioning.{f.name}", value, f"Conditioning: {_description(docs, ConditioningConfig, f.name)}",
                               float_range=rng))
    docs = field_docs(WelchConfig)
    for f in dataclasses.fields(WelchConfig):
        if not f.init or f.name in _WELCH_SKIP:
            continue
        value = _ros_value(getattr(_WELCH_TEMPLATE, f.name))
        text = _description(docs, WelchConfig, f.name)
        if f.name == "window":
            text += " Written as a name (hamming) or name,arg (kaiser,8)."
        specs.append(ParamSpec(f"psd.{f.name}", value, f"Spectra (Welch): {text}", read_only=True,
                               int_range=(0 if f.name == "noverlap" else 1, 1 << 20)
                               if isinstance(value, int) and not isinstance(value, bool) else None))
    specs += [
        ParamSpec("psd_rate_hz", 1.0, _NODE_DOCS["psd_rate_hz"], float_range=(0.01, 50.0)),
        ParamSpec("imu_rate_hz", 0.0, _NODE_DOCS["imu_rate_hz"], read_only=True, float_range=(0.0, 100000.0)),
        ParamSpec("iso.exposure_duration_s", 0.0, _NODE_DOCS["iso.exposure_duration_s"], read_only=True,
                  float_range=(0.0, 86400.0 * 7)),
        ParamSpec("max_lag_s", 0.5, _NODE_DOCS["max_lag_s"], float_range=(0.0, 60.0)),
        ParamSpec("npts_frame_id", topics.NPTS_FRAME, _NODE_DOCS["npts_frame_id"]),
        ParamSpec("patient_frame_id", topics.PATIENT_FRAME, _NODE_DOCS["patient_frame_id"]),
        ParamSpec("imu_qos_reliability", topics.IMU_QOS.reliability, _NODE_DOCS["imu_qos_reliability"], read_only=True),
        ParamSpec("imu_qos_depth", topics.IMU_QOS.depth, _NODE_DOCS["imu_qos_depth"], read_only=True,
                  int_range=(1, 100_000)),
        ParamSpec("output_qos_reliability", topics.OUTPUT_QOS.reliability, _NODE_DOCS["output_qos_reliability"],
                  read_only=True),
        ParamSpec("output_qos_depth", topics.OUTPUT_QOS.depth, _NODE_DOCS["output_qos_depth"], read_only=True,
                  int_range=(1, 100_000)),
    ]
    specs += [ParamSpec(name, value, text, read_only=True) for name, value, text in estimation_settings.specs()]
    trip = TripConfig()
    specs += [
        ParamSpec("trip.journal_dir", trip.journal_dir, _NODE_DOCS["trip.journal_dir"], read_only=True),
        ParamSpec("trip.end_after_s", trip.end_after_s, _NODE_DOCS["trip.end_after_s"], float_range=(1.0, 86400.0)),
        ParamSpec("trip.sync_period_s", trip.sync_period_s, _NODE_DOCS["trip.sync_period_s"], float_range=(0.1, 3600.0)),
        ParamSpec("trip.resume_within_s", trip.resume_within_s, _NODE_DOCS["trip.resume_within_s"], read_only=True,
                  float_range=(0.0, 86400.0 * 7)),
    ]
    return specs


def default_values() -> dict[str, Any]:
    """Every parameter name with its default value."""
    return {s.name: s.default for s in parameter_specs()}


def _window_spec(text: str) -> str | tuple[str | float, ...]:
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) == 1:
        return parts[0]
    args: list[str | float] = [parts[0]]
    for p in parts[1:]:
        try:
            args.append(float(p))
        except ValueError:
            args.append(p)
    return tuple(args)


@dataclass(frozen=True)
class TripConfig:
    """How the node keeps trips (``trip.*`` parameters; ``docs/topics.md``, "Trips")."""

    #: Journal directory; "" keeps trips in memory only.
    journal_dir: str = ""
    #: Silence that ends a trip [s].
    end_after_s: float = 300.0
    #: Journal write period [s]: the most a power cut loses.
    sync_period_s: float = 5.0
    #: Longest downtime after which a restarted node continues the open trip [s].
    resume_within_s: float = 600.0

    def __post_init__(self) -> None:
        if not isinstance(self.journal_dir, str) or self.journal_dir != self.journal_dir.strip():
            raise ParameterError(f"trip.journal_dir must be a path without surrounding blanks (or empty), "
                                 f"got {self.journal_dir!r}")
        for name, lo, hi in (("end_after_s", 1.0, 86400.0), ("sync_period_s", 0.1, 3600.0),
                             ("resume_within_s", 0.0, 86400.0 * 7)):
            value = _number(getattr(self, name), f"trip.{name}")
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ParameterError(f"trip.{name} must be within [{lo:g}, {hi:g}] s, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)


@dataclass(frozen=True)
class Settings:
    """Validated configuration of a run, live or offline, built from a complete set of values."""

    params: RollParams
    integrator: IntegratorConfig
    conditioning: ConditioningConfig
    #: Welch settings; fs_hz is imu_rate_hz, or a placeholder replaced by the estimated rate.
    welch: WelchConfig
    imu_rate_hz: float
    psd_rate_hz: float
    exposure_duration_s: float | None
    max_lag_s: float
    npts_frame_id: str
    patient_frame_id: str
    imu_qos: topics.QosSpec
    output_qos: topics.QosSpec
    trip: TripConfig
    #: Every parameter name with the value in effect, as a params file would write it.
    values: Mapping[str, Any] = dataclasses.field(default_factory=dict, compare=False, repr=False)
    #: Online estimation (``estimation.*``); None when ``estimation.measure`` is empty.
    estimation: EstimationSettings | None = None
    #: The patient's weight as given (``patient.mass_kg``) [kg], in ``params.m_kg``; None: not given.
    patient_mass_kg: float | None = None
    #: The prior box of the patient band (``band.*``).
    band: patient.BandPrior = dataclasses.field(default_factory=patient.BandPrior)

    @classmethod
    def defaults(cls) -> Settings:
        return cls.from_values({})

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> Settings:
        """Settings from parameter values (missing names take their defaults).

        Raises :class:`ParameterError` with the core validator's message; the names are not
        checked here (see :func:`check_values`), so the node may pass its full value set.
        """
        full = {**default_values(), **{k: v for k, v in values.items() if k not in ROS_OWN_PARAMETERS}}
        model = {k[len(ROS_PREFIX):]: v for k, v in full.items() if k.startswith(ROS_PREFIX)}
        mass_kg = patient.check(full[patient.PARAM])
        params = RollParams.from_mapping(model if mass_kg is None else {**model, "m_kg": mass_kg})
        integrator = IntegratorConfig(dt_s=full["dt_s"], scheme=full["integrator_scheme"])
        cond_names = [f.name for f in dataclasses.fields(ConditioningConfig)]
        conditioning = ConditioningConfig(**{n: full[f"conditioning.{n}"] for n in cond_names})
        # The pipeline has checks of its own across the three (a step its scheme cannot take).
        Pipeline(params, integrator=integrator, conditioning=conditioning)
        welch_kw: dict[str, Any] = {}
        for f in dataclasses.fields(WelchConfig):
            if f.init and f.name not in _WELCH_SKIP:
                value = full[f"psd.{f.name}"]
                welch_kw[f.name] = _window_spec(value) if f.name == "window" else value
        imu_rate = _number(full["imu_rate_hz"], "imu_rate_hz")
        if not (math.isfinite(imu_rate) and imu_rate >= 0.0):
            raise ParameterError(f"imu_rate_hz must be >= 0 (0: estimate from the stamps), got {imu_rate!r}")
        welch = WelchConfig(fs_hz=imu_rate or _FS_PLACEHOLDER_HZ, **welch_kw)
        psd_rate = _number(full["psd_rate_hz"], "psd_rate_hz")
        if not (math.isfinite(psd_rate) and 0.0 < psd_rate <= 50.0):
            raise ParameterError(f"psd_rate_hz must be within (0, 50] Hz, got {psd_rate!r}")
        exposure = _number(full["iso.exposure_duration_s"], "iso.exposure_duration_s")
        if not (math.isfinite(exposure) and exposure >= 0.0):
            raise ParameterError(f"iso.exposure_duration_s must be >= 0 s (0: measured), got {exposure!r}")
        max_lag = _number(full["max_lag_s"], "max_lag_s")
        if not (math.isfinite(max_lag) and max_lag >= 0.0):
            raise ParameterError(f"max_lag_s must be >= 0 s (0: never drop), got {max_lag!r}")
        frames = {}
        for key in ("npts_frame_id", "patient_frame_id"):
            frame = str(full[key])
            if not frame or frame != frame.strip():
                raise ParameterError(f"{key} must be a non-empty frame id without surrounding blanks, got {frame!r}")
            frames[key] = frame
        imu_qos = topics.QosSpec(full["imu_qos_reliability"], full["imu_qos_depth"])
        output_qos = topics.QosSpec(full["output_qos_reliability"], full["output_qos_depth"])
        trip = TripConfig(**{n: full[f"trip.{n}"] for n in ("journal_dir", "end_after_s", "sync_period_s",
                                                              "resume_within_s")})
        return cls(params, integrator, conditioning, welch, imu_rate, psd_rate, exposure or None, max_lag,
                   frames["npts_frame_id"], frames["patient_frame_id"], imu_qos, output_qos, trip, full,
                   estimation_settings.from_values(full), mass_kg, patient.BandPrior.from_values(full))

    def replace(self, values: Mapping[str, Any]) -> Settings:
        """A validated copy with some parameters changed (names and types checked)."""
        return Settings.from_values({**self.values, **check_values(values, source="settings")})

    def with_parts(
        self,
        *,
        params: RollParams | None = None,
        integrator: IntegratorConfig | None = None,
        conditioning: ConditioningConfig | None = None,
    ) -> Settings:
        """A copy with whole parts replaced (the core dataclasses, already validated)."""
        values = dict(self.values)
        if params is not None:
            values.update({ROS_PREFIX + k: v for k, v in params.to_dict().items()})
            if self.patient_mass_kg is not None and params.m_kg != self.patient_mass_kg:
                values[patient.PARAM] = params.m_kg  # the patient's weight is the model's patient mass
        if integrator is not None:
            values.update({"dt_s": float(integrator.dt_s), "integrator_scheme": integrator.scheme})
        if conditioning is not None:
            values.update({f"conditioning.{k}": v for k, v in dataclasses.asdict(conditioning).items()})
        return Settings.from_values(values)

    def welch_at(self, fs_hz: float) -> WelchConfig:
        """The Welch settings at the rate in use (``imu_rate_hz`` when set, else the estimated one)."""
        return dataclasses.replace(self.welch, fs_hz=self.imu_rate_hz or fs_hz)

    def make_monitor(self) -> Monitor:
        return Monitor(fs_hz=self.imu_rate_hz or None, welch=self.welch, exposure_duration_s=self.exposure_duration_s)

    def make_band(self, fs_hz: float) -> PatientBand:
        """The patient band over ``band.*`` around this model (analysis.patient_band)."""
        p = self.params
        return PatientBand(self.band, nominal=(p.k_n_per_m, p.c_ns_per_m, p.m_kg), mass_kg=self.patient_mass_kg,
                           fs_hz=fs_hz, npts=(p.M_kg, p.K_n_per_m, p.C_ns_per_m), dt_s=self.integrator.dt_s,
                           exposure_duration_s=self.exposure_duration_s)

    def make_pipeline(self) -> Pipeline:
        return Pipeline(self.params, integrator=self.integrator, conditioning=self.conditioning)

    def summary(self) -> dict[str, str]:
        """One line per part, for the log and /diagnostics."""
        w = self.welch
        return {
            "params.model": " ".join(f"{k}={v:g}" for k, v in self.params.to_dict().items()),
            "params.integrator": f"{self.integrator.scheme} dt_s={self.integrator.dt_s:g}",
            "params.conditioning": " ".join(f"{k}={v}" for k, v in dataclasses.asdict(self.conditioning).items()),
            "params.psd": f"nperseg={w.nperseg} noverlap={w.noverlap} nfft={w.nfft} n_segments={w.n_segments} "
            f"window={w.window} rate_hz={self.psd_rate_hz:g} imu_rate_hz={self.imu_rate_hz or 'estimate'}",
            "params.qos": f"imu={self.imu_qos.reliability}/{self.imu_qos.depth} "
            f"outputs={self.output_qos.reliability}/{self.output_qos.depth} max_lag_s={self.max_lag_s:g}",
            "params.trip": f"journal_dir={self.trip.journal_dir or '(none)'} end_after_s={self.trip.end_after_s:g} "
            f"sync_period_s={self.trip.sync_period_s:g} resume_within_s={self.trip.resume_within_s:g}",
        }


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(f"{name} must be a number, got {value!r}")
    return float(value)


# --- names and types -----------------------------------------------------------------------------


def suggest(name: str, known: Iterable[str]) -> str | None:
    """The closest known parameter name to ``name`` (difflib's ratio), or None if none is close."""
    known = list(known)
    # A model name written without its prefix, in a node file: the prefix is the whole fix.
    for candidate in known:
        if candidate.endswith("." + name):
            return candidate
    close = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
    if close:
        return close[0]
    # Compare the last parts alone (``psd.npersegs`` to ``nperseg``), then give the full name.
    tails = {k.rsplit(".", 1)[-1]: k for k in known}
    close = difflib.get_close_matches(name.rsplit(".", 1)[-1], list(tails), n=1, cutoff=0.75)
    return tails[close[0]] if close else None


def _describe(value: Any) -> str:
    kind = _type_name(value)
    return f"the {kind} {value!r}" if kind != "nothing" else "no value"


def _article(kind: str) -> str:
    return f"an {kind}" if kind[0] in "aeiou" else f"a {kind}"


def check_value(spec_default: Any, name: str, value: Any) -> Any:
    """``value`` typed as the parameter ``name`` (default ``spec_default``) takes it, or ParameterError.

    ROS 2's static typing (rclpy ``Parameter.Type``), widened as the node widens it: an integer
    is taken for a double.
    """
    want = _type_name(spec_default)
    got = _type_name(value)
    if want == "double" and got == "integer":
        return float(value)
    if want != got:
        hint = ""
        if want in ("double", "integer") and got == "string":
            hint = "; write a number without quotes"
        elif want == "integer" and got == "double":
            hint = "; write a whole number"
        elif want == "bool" and got == "string":
            hint = "; write true or false without quotes"
        raise ParameterError(f"{name} must be {_article(want)}, got {_describe(value)}{hint}")
    return value


def check_values(values: Mapping[str, Any], *, source: str, bare_model_names: bool = False) -> dict[str, Any]:
    """Names and types of ``values`` checked against the node's parameters; typed copy returned.

    ``source`` (a file name) starts every message. With ``bare_model_names``, ``K_n_per_m``
    stands for ``model.K_n_per_m`` (flat files written by ``fit --out``).
    """
    specs = {s.name: s.default for s in parameter_specs()}
    known = {**specs, **ROS_OWN_PARAMETERS}
    model_names = {name for name in specs if name.startswith(ROS_PREFIX)}
    out: dict[str, Any] = {}
    for key, value in values.items():
        name = str(key)
        if name not in known and bare_model_names and ROS_PREFIX + name in model_names:
            name = ROS_PREFIX + name
        if name not in known:
            guess = suggest(name, specs)
            hint = f"; did you mean {guess}?" if guess else "; config/npts_roll.yaml lists every parameter"
            raise ParameterError(f"{source}: {name} is not a parameter of {NODE_NAME}{hint}")
        if name in out:
            raise ParameterError(f"{source}: {name} is given twice")
        try:
            out[name] = check_value(known[name], name, value)
        except ParameterError as exc:
            raise ParameterError(f"{source}: {exc}") from None
    return out


# --- files ---------------------------------------------------------------------------------------


def _matches_node(key: str, node_name: str = NODE_NAME, namespace: str | None = None) -> bool:
    """Whether a params-file node key addresses the node ``namespace``/``node_name``.

    rcl's rules (as rclcpp's ``resolve_parameter_overrides`` applies them): the key is a fully
    qualified node name, a missing leading slash meaning the root, whose tokens may be ``*``
    (one token) or ``**`` (any number of tokens). With no namespace (offline), a key that
    addresses the node in some namespace matches.
    """
    text = key.strip()
    parts = [p for p in (text if text.startswith("/") else "/" + text).split("/")[1:]]
    if not parts or any(not p for p in parts):
        return False
    if namespace is None:
        return parts[-1] in (node_name, "*", "**")
    regex = ""
    for p in parts:
        regex += "(/[^/]+)*" if p == "**" else "/[^/]+" if p == "*" else "/" + re.escape(p)
    fqn = topics.join_namespace(namespace, node_name)
    return re.fullmatch(regex, fqn) is not None


def _flatten(tree: Mapping[str, Any], source: str, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        if not isinstance(key, str):
            raise ParameterError(f"{source}: key {key!r} is not a name")
        full = f"{prefix}{key}"
        if isinstance(value, Mapping):
            if not value:
                raise ParameterError(f"{source}: {full} has no value")
            out.update(_flatten(value, source, full + "."))
        elif full in out:
            raise ParameterError(f"{source}: {full} is given twice")
        else:
            out[full] = value
    return out


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2 floats: ``1e-3`` is a number, as rcl's parser reads it.

    PyYAML follows YAML 1.1, where a float needs a dot (``1.0e-3``); rcl_yaml_param_parser
    takes any unquoted scalar ``strtod`` reads whole, so without this a file the node accepts
    would be refused here. A quoted ``'1e-3'`` stays a string, as in rcl.
    """


_Loader.yaml_implicit_resolvers = {k: list(v) for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)?(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def parse_value(text: str) -> Any:
    """A ``-p name:=value`` value as rcl reads it: a YAML scalar, else the text as a string."""
    try:
        return yaml.load(text, Loader=_Loader) if text else ""  # a SafeLoader subclass: safe
    except yaml.YAMLError:
        return text


def _read_document(path: Path) -> Any:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ParameterError(f"{path}: no such parameters file") from None
    except IsADirectoryError:
        raise ParameterError(f"{path}: is a directory, not a parameters file") from None
    except OSError as exc:
        raise ParameterError(f"{path}: cannot read parameters file: {exc.strerror or exc}") from None
    if b"\x00" in raw:
        raise ParameterError(f"{path}: not a text file (binary data); a parameters file is YAML")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ParameterError(f"{path}: not UTF-8 text (byte {exc.start}); a parameters file is YAML") from None
    try:
        return yaml.load(text, Loader=_Loader)  # a SafeLoader subclass: safe
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ParameterError(f"{path}: not valid YAML{where}: {problem}") from None


def load_values(path: str | Path, *, node_name: str = NODE_NAME, namespace: str | None = None) -> dict[str, Any]:
    """The parameter values a file sets (only those), names and types checked.

    ``namespace``: the node's, when known (the node itself); blocks are then matched exactly.

    Raises :class:`ParameterError` naming the file, and the key where one is at fault.
    """
    path = Path(path)
    doc = _read_document(path)
    if doc is None:
        raise ParameterError(f"{path}: the file is empty; a parameters file is a mapping of parameter names")
    if not isinstance(doc, Mapping):
        raise ParameterError(f"{path}: expected a mapping at the top level (a node name, or parameter names), "
                             f"got a {_type_name(doc)}")
    if not doc:
        raise ParameterError(f"{path}: the mapping is empty; nothing to set")
    source = str(path)
    blocks = {k: v for k, v in doc.items() if isinstance(v, Mapping) and "ros__parameters" in v}
    if "ros__parameters" in doc and namespace is None:  # a node block without its node key
        blocks = {node_name: doc}
    if not blocks and namespace is not None:
        raise ParameterError(f"{path}: not a ROS 2 parameters file: the node needs "
                             f"{node_name}: (or /**:) then ros__parameters: above the parameter names")
    if not blocks:
        if isinstance(doc.get("settings"), Mapping) and "bag" in doc:  # an offline summary.json
            doc = doc["settings"]
        return check_values(_flatten(doc, source), source=source, bare_model_names=True)
    values: dict[str, Any] = {}
    matched = False
    for key, block in blocks.items():
        if not _matches_node(str(key), node_name, namespace):
            continue
        matched = True
        params = block["ros__parameters"]
        if not isinstance(params, Mapping):
            raise ParameterError(f"{path}: {key}: ros__parameters must be a mapping of parameter names")
        extra = [k for k in block if k != "ros__parameters"]
        if extra:
            raise ParameterError(f"{path}: {key}: only ros__parameters belongs under a node name, got {extra[0]}")
        values.update(check_values(_flatten(params, source), source=source))
    if not matched:
        names = [str(k) for k in blocks]
        guess = difflib.get_close_matches(node_name, [n.rsplit("/", 1)[-1] for n in names], n=1)
        hint = ""
        if guess and guess[0] != node_name:
            hint = f"; did you mean {node_name} instead of {guess[0]}?"
        elif guess:
            hint = f"; /**/{node_name}: addresses it in any namespace"
        target = node_name if namespace is None else topics.join_namespace(namespace, node_name)
        raise ParameterError(f"{path}: no parameters for {target} (the file addresses {', '.join(names)}){hint}")
    return values


def load_settings(path: str | Path, *, overrides: Mapping[str, Any] | None = None) -> Settings:
    """Settings from a params file (the node's or a flat mapping), then ``overrides`` on top.

    Raises :class:`ParameterError` naming the file, the key and the problem.
    """
    values = load_values(path)
    if overrides:
        values.update(check_values(overrides, source="command line"))
    try:
        return Settings.from_values(values)
    except ParameterError as exc:
        raise ParameterError(f"{path}: {exc}") from None


def settings_from(path: str | Path | None, overrides: Mapping[str, Any] | None = None) -> Settings:
    """:func:`load_settings` when a file is given, else the defaults with ``overrides``."""
    if path is not None:
        return load_settings(path, overrides=overrides)
    return Settings.from_values(check_values(overrides or {}, source="command line"))


def flat_values(settings: Settings) -> dict[str, Any]:
    """Every parameter and its value, JSON- and YAML-ready (the ``settings`` of summary.json)."""
    return {name: settings.values[name] for name in default_values()}


# --- command-line shortcuts ----------------------------------------------------------------------


def add_settings_shortcuts(parser: argparse.ArgumentParser, *, prefix: str = "") -> None:
    """``--sensor-frame`` and ``--mount-rpy-deg``: the commonest settings, over a params file."""
    parser.add_argument("--sensor-frame", choices=["flu", "frd"], default=None,
                        help=f"{prefix}axes the IMU reports in, overrides conditioning.sensor_frame "
                        "(flu: REP-103, z up; frd: z down)")
    parser.add_argument("--mount-rpy-deg", nargs=3, type=float, default=None, metavar=("R", "P", "Y"),
                        help=f"{prefix}IMU mounting in the vehicle in degrees, v = Rz(Y) Ry(P) Rx(R) v_imu; "
                        "overrides conditioning.mount_{roll,pitch,yaw}_rad")
    parser.add_argument("--patient-kg", type=float, default=None, metavar="KG",
                        help=f"{prefix}the patient's weight [kg], {patient.MIN_KG:g}-{patient.MAX_KG:g}, in place of "
                        f"model.m_kg (sets {patient.PARAM}); without it the numbers are for the "
                        f"{patient.MANIKIN_KG:g} kg manikin and carry that caveat")


def settings_overrides(args: argparse.Namespace) -> dict[str, object]:
    """The parameter values the shortcuts set (radians in the settings, degrees on the command line)."""
    out: dict[str, object] = {}
    if getattr(args, "dt", None) is not None:
        out["dt_s"] = args.dt
    if getattr(args, "sensor_frame", None) is not None:
        out["conditioning.sensor_frame"] = args.sensor_frame
    if getattr(args, "mount_rpy_deg", None) is not None:
        for axis, deg in zip(("roll", "pitch", "yaw"), args.mount_rpy_deg, strict=True):
            out[f"conditioning.mount_{axis}_rad"] = math.radians(deg)
    if getattr(args, "patient_kg", None) is not None:
        patient.check(args.patient_kg)  # 0 or a weight in range, said as the option's own error
        out[patient.PARAM] = float(args.patient_kg)
    check_values(out, source="command line")
    return out


def load_params(path: str | Path) -> RollParams:
    """The model parameters of a params file (the node's, or a flat mapping).

    The whole file is checked as the node checks it (:func:`load_settings`): an unknown key or a
    wrong type is refused, not ignored.
    """
    return load_settings(path).params


def save_params(params: RollParams, path: str | Path, *, extra: Mapping[str, Any] | None = None) -> None:
    """Write a file the node accepts with ``--ros-args --params-file`` (and :func:`load_params`)."""
    values: dict[str, Any] = {ROS_PREFIX + k: v for k, v in params.to_dict().items()}
    if extra:
        values.update(extra)
    # "/**/roll_node" matches the node in any namespace (an ambulance's own, say).
    doc = {f"/**/{NODE_NAME}": {"ros__parameters": values}}
    Path(path).write_text(yaml.safe_dump(doc, sort_keys=False))
