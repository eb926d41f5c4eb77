"""One recording of a campaign: the pure function a Dask worker runs, and the row it returns.

:func:`run_recording` is a function of its arguments only (a :class:`Recording`, the campaign's
:class:`Job` and the output directory): it runs the very offline replay that ``npts-roll replay
--offline`` runs (:func:`npts_roll.jobs.replay.offline`) into ``OUT/<name>/``, so those files
and the row's numbers are the single replay's exactly, then (``--fit``) the fit of ``npts-roll
fit`` where the recording holds measured NPTS or patient IMUs. It returns a small JSON-ready
dict, the recording's row of ``campaign.csv``; an error a user can cause (a corrupt bag, a
malformed CSV, a parameter the model refuses) becomes a row with ``status: error`` and the
error's one line, so the rest of the campaign completes.

Once a recording's outputs are committed, ``OUT/<name>/batch.json`` records its
:attr:`Recording.fingerprint` and its row: a rerun into the same directory takes the row from
there instead of running again (:func:`reusable_row`). It is written last, atomically, so a
directory with a ``batch.json`` holds a complete run.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..analysis.monitoring import SPECTRA
from ..analysis.motion import CHANNELS
from ..analysis.time_history import ShockSettings
from ..analysis.transmission import PAIRS
from ..core.errors import BagError, FitError, InputDataError, NptsRollError, ParameterError
from ..io.csvio import CsvOptions
from ..jobs.caveats import caveats
from ..jobs.replay import NPTS_TOPIC, PATIENT_TOPIC, offline, psd_csv_column, read_psd_csv
from ..jobs.settings import Settings
from ..jobs.timeseries import DEFAULT_CSV_RATE_HZ

#: The file of a recording's directory that marks it complete and holds its row.
BATCH_JSON = "batch.json"
#: What the offline replay and this task write into a recording's directory; a directory holding
#: anything else is not ours to clear.
OWN_FILES = frozenset({"predictions.mcap", "psd.csv", "report.png", "summary.json", "estimation.png", "transmission.csv",
                       "transmission.png", "timeseries.csv", BATCH_JSON})
#: Spectra of summary.json's psd_peak_hz, in the order of the table.
PSD_KEYS = ("npts_vertical", "npts_roll", "patient_vertical", "floor_vertical")
#: psd.csv's units -> a column-name suffix.
_UNIT_NAMES = {"(m/s^2)^2/Hz": "m2_s4_per_hz", "(rad/s^2)^2/Hz": "rad2_s4_per_hz"}
OK, ERROR = "ok", "error"
#: A failed row's key (not a column) saying the failure is its input's: kept on a rerun of the same input.
INPUT_FAILURE = "_input_failure"


#: The fit's free parameters by default: :data:`npts_roll.analysis.identify.DEFAULT_FREE` (a test
#: holds them equal), written out so that a campaign without ``--fit`` never imports the fit
#: (scipy.optimize and scipy.signal: about a second of every process's start, main and workers).
FIT_FREE: tuple[str, ...] = ("K_n_per_m", "C_ns_per_m", "k_n_per_m", "c_ns_per_m")


@dataclass(frozen=True)
class Job:
    """What every recording of the campaign gets done, beside its own settings."""

    write_mcap: bool = True
    plot: bool = True
    resample_hz: float | None = None
    csv: CsvOptions = field(default_factory=CsvOptions)
    fit: bool = False
    fit_band_hz: tuple[float, float] = (1.0, 30.0)
    fit_free: tuple[str, ...] = FIT_FREE
    #: The time history's shock events and timeseries.csv, as ``replay --offline`` takes them.
    shocks: ShockSettings = field(default_factory=ShockSettings)
    timeseries_csv: bool = False
    csv_rate_hz: float | None = DEFAULT_CSV_RATE_HZ

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "csv": asdict(self.csv), "shocks": asdict(self.shocks)}


@dataclass(frozen=True)
class Recording:
    """One recording of the campaign, with everything its run depends on."""

    name: str
    """Its directory under the campaign's output directory."""
    path: str
    labels: Mapping[str, str]
    values: Mapping[str, Any]
    """Every parameter of its run by the node's names (campaign settings, then its own overrides)."""
    topic: str | None = None
    fingerprint: str = ""
    """Input (path, size, mtime of every file), settings, options and version: see :func:`fingerprint`."""
    recording: str = ""
    """In a design study, the recording's own name (``name`` is the pair's directory); else ``name``."""
    design: str = ""
    """In a design study, the design's name (:class:`~npts_roll.batch.sweep.Design`); else empty."""


def input_stat(path: str | Path) -> list[tuple[str, int, int]]:
    """(relative name, size, mtime_ns) of the recording's files: the file, or every file of a rosbag2 directory."""
    p = Path(path)
    if not p.is_dir():
        st = p.stat()
        return [(p.name, st.st_size, st.st_mtime_ns)]
    out = []
    for f in sorted(p.rglob("*")):
        if f.is_file():
            st = f.stat()
            out.append((str(f.relative_to(p)), st.st_size, st.st_mtime_ns))
    return out


def fingerprint(path: str | Path, values: Mapping[str, Any], topic: str | None, job: Job) -> str:
    """A hash of what a recording's outputs depend on: the input as it stands, the settings, the options."""
    doc = {"path": str(Path(path).resolve()), "files": input_stat(path), "values": dict(sorted(values.items())),
           "topic": topic, "job": job.as_dict(), "version": __version__}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def one_line(text: str) -> str:
    return " ".join(str(text).split())


def run_recording(rec: Recording, job: Job, out_dir: str) -> dict[str, Any]:
    """Run one recording into ``out_dir/<name>/`` and return its row (never raises for a user error)."""
    t0 = time.perf_counter()
    target = Path(out_dir) / rec.name
    row: dict[str, Any] = {"name": rec.name, "path": rec.path, "labels": dict(rec.labels)}
    try:
        clear_recording_dir(target)
        settings = Settings.from_values(rec.values)
        # The replay's warnings (band-limited metrics, gravity) are in the row; on the worker's
        # stderr they would interleave across recordings. One task per worker process at a time.
        with contextlib.redirect_stderr(io.StringIO()):
            offline(rec.path, target, topic=rec.topic, settings=settings, write_mcap=job.write_mcap,
                    plot=job.plot, resample_hz=job.resample_hz, progress=False, csv=job.csv,
                    shocks=job.shocks, timeseries_csv=job.timeseries_csv, csv_rate_hz=job.csv_rate_hz,
                    # A worker draws its reports itself: matplotlib is imported and warmed once per
                    # worker, not once per recording in a drawing process that took the other
                    # worker's core (docs/campaigns.md).
                    report_in_process=True)
        # The row is read from what the replay wrote, so it holds summary.json's numbers exactly.
        summary = json.loads((target / "summary.json").read_text())
        row.update(status=OK, error="")
        row.update(summary_columns(summary, target / "psd.csv"))
        if job.fit:
            row.update(fit_columns(rec, job, settings, summary))
        row["wall_s"] = time.perf_counter() - t0
        write_json_atomic(target / BATCH_JSON, {"fingerprint": rec.fingerprint, "row": row})
    except NptsRollError as exc:
        row.update(status=ERROR, error=one_line(str(exc)), wall_s=time.perf_counter() - t0)
        # The input's own fault (a corrupt bag, a parameter refused): the same input fails the same
        # way, so a rerun keeps the failure (campaign.run_campaign). An output that could not be
        # written may work next time: tried again.
        row[INPUT_FAILURE] = isinstance(exc, (InputDataError, BagError, ParameterError, FitError))
    except Exception as exc:  # a bug should not cost the other recordings of the campaign their rows
        row.update(status=ERROR, error=one_line(f"unexpected {type(exc).__name__}: {exc} (a bug in npts_roll; "
                                                "please report it)"), wall_s=time.perf_counter() - t0)
    return row


def clear_recording_dir(target: Path) -> None:
    """Empty a recording's directory left by an earlier run (incomplete, or of other inputs).

    Only what a run writes is removed; a directory holding anything else is refused
    (:class:`~npts_roll.core.errors.OutputError` from the replay's own check).
    """
    if not target.is_dir():
        return
    entries = list(target.iterdir())
    if any(e.name not in OWN_FILES and not e.name.startswith(".partial-") for e in entries):
        return  # offline() refuses it with its one line ("not empty")
    for entry in entries:
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                entry.unlink()


def write_json_atomic(path: Path, doc: object) -> None:
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    tmp.write_text(json.dumps(doc, indent=2, default=float))
    os.replace(tmp, path)  # rename(2): a reader sees no file or the complete one


def reusable_row(rec: Recording, out_dir: str | Path) -> dict[str, Any] | None:
    """The stored row of a complete earlier run of the same inputs, else None (run it again)."""
    target = Path(out_dir) / rec.name
    try:
        doc = json.loads((target / BATCH_JSON).read_text())
        summary = json.loads((target / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("fingerprint") != rec.fingerprint or not isinstance(doc.get("row"), dict):
        return None
    if not all((target / str(f)).exists() for f in summary.get("files", ())):
        return None
    row: dict[str, Any] = doc["row"]
    # Labels are the manifest's, not part of the run: today's win.
    return {**row, "path": rec.path, "labels": dict(rec.labels)}


def unit_name(units: str) -> str:
    return _UNIT_NAMES.get(units) or "".join(c if c.isalnum() else "_" for c in units).strip("_").lower()


def psd_peaks(psd: Mapping[str, np.ndarray], peaks_hz: Mapping[str, Any], *, measured: bool = False) -> dict[str, Any]:
    """Frequency and value of each spectrum's peak: the frequency summary.json gives, the value
    psd.csv (``psd``, :func:`~npts_roll.jobs.replay.read_psd_csv`) holds there.

    A spectrum left out of psd.csv (its input channel not measured) has neither.
    """
    prefix = "measured_" if measured else ""
    out: dict[str, Any] = {}
    for key in PSD_KEYS:
        if key not in peaks_hz:
            continue
        units = SPECTRA[key][1]
        column = psd.get(psd_csv_column(key, units, measured=measured))
        f_hz = peaks_hz[key]
        value = None
        if f_hz is not None and column is not None:
            value = float(column[int(np.argmin(np.abs(psd["frequency_hz"] - float(f_hz))))])
        out[f"{prefix}psd_{key}_peak_hz"] = f_hz
        out[f"{prefix}psd_{key}_peak_{unit_name(units)}"] = value
    return out


#: summary.json ``patient_band`` (analysis.patient_band) as campaign.csv columns.
BAND_COLUMNS = ("patient_vertical_a_w_rms_m_s2_low", "patient_vertical_a_w_rms_m_s2_high",
                "patient_vertical_vdv_m_s175_low", "patient_vertical_vdv_m_s175_high",
                "patient_vertical_health_zone_band")


def band_columns(band: Any) -> dict[str, Any]:
    """The patient band's ends and zone (empty cells without a band)."""
    v = (band or {}).get("patient_vertical") or {} if isinstance(band, Mapping) else {}
    out: dict[str, Any] = {}
    for key in ("a_w_rms_m_s2", "vdv_m_s175"):
        ends = v.get(key) or [None, None]
        out[f"patient_vertical_{key}_low"], out[f"patient_vertical_{key}_high"] = ends
    out["patient_vertical_health_zone_band"] = v.get("health_zone")
    return out


#: summary.json ``exposure_limits`` keys that campaign.csv carries, as ``patient_<key>``.
EXPOSURE_LIMIT_KEYS = ("a8_m_s2", "eu_zone", "total_value_m_s2", "total_vdv_m_s175", "time_above_action_s",
                       "time_to_action_s", "npts_to_patient_vertical_rms_ratio", "floor_to_patient_vertical_rms_ratio")


#: summary.json ``npts_motion`` keys (:mod:`npts_roll.analysis.motion`), campaign.csv columns as they are.
MOTION_KEYS = tuple(f"{k}_{stat}_{unit}" for k, (_, unit) in CHANNELS.items() for stat in ("rms", "range"))


#: summary.json ``transmission`` pairs (measured H1) and the keys of each that campaign.csv carries,
#: as ``transmission_<pair>_<key>``; ``transmission`` itself says "measured" or "not measured".
TRANSMISSION_PAIRS = tuple(PAIRS)
TRANSMISSION_KEYS = ("peak_hz", "peak_gain", "coherence_at_peak", "model_peak_hz", "rms_ratio")


def transmission_columns(transmission: Any) -> dict[str, Any]:
    """The measured H1 peaks of summary.json ``transmission`` as flat columns (empty: not measured)."""
    t = transmission if isinstance(transmission, Mapping) else {}
    pairs = t.get("pairs") or {}
    out: dict[str, Any] = {"transmission": t.get("status")}
    for pair in TRANSMISSION_PAIRS:
        row = pairs.get(pair) or {}
        out.update({f"transmission_{pair}_{k}": row.get(k) for k in TRANSMISSION_KEYS})
    return out


def _total(counts: Any) -> int | None:
    return int(sum(counts.values())) if isinstance(counts, Mapping) else None


def summary_columns(summary: Mapping[str, Any], psd_csv: Path) -> dict[str, Any]:
    """The table's columns of one offline replay, every number as summary.json (or psd.csv) has it."""
    iso = summary.get("iso2631") or {}
    vert = iso.get("patient_vertical") or {}
    lat = iso.get("patient_lateral") or {}
    limits = summary.get("exposure_limits") or {}
    cols: dict[str, Any] = {
        "topic": summary.get("topic"),
        "duration_s": summary.get("record_duration_s"),
        "rate_hz": summary.get("fs_hz"),
        "messages_read": summary.get("messages_read"),
        "answered": summary.get("answered"),
        "rejected": _total(summary.get("rejected")),
        "decode_rejected": _total(summary.get("decode_rejected")),
        "resets": _total(summary.get("resets")),
        "rejected_reasons": _reasons(summary.get("rejected"), summary.get("decode_rejected")),
        "reset_reasons": _reasons(summary.get("resets")),
        # Whose numbers these are: the manifest's patient.mass_kg column, or the manikin (a caveat).
        "patient_mass_kg": (summary.get("patient") or {}).get("mass_kg"),
        "patient_weight_given": (summary.get("patient") or {}).get("given"),
        "band_limit_hz": summary.get("band_limit_hz"),
        "gravity_check": _gravity(summary.get("gravity_check")),
        "floor_vertical_rms_m_s2": summary.get("floor_vertical_rms_m_s2"),
        "patient_vertical_rms_m_s2": summary.get("patient_vertical_rms_m_s2"),
        "patient_vertical_a_w_rms_m_s2": vert.get("a_w_rms_m_s2"),
        "patient_vertical_vdv_m_s175": vert.get("vdv_m_s175"),
        "patient_vertical_mtvv_exp_m_s2": vert.get("mtvv_exp_m_s2"),
        "patient_vertical_crest_factor": vert.get("crest_factor"),
        "patient_vertical_health_zone": vert.get("health_zone"),
        "patient_vertical_hgcz_lower_m_s2": vert.get("hgcz_lower_m_s2"),
        "patient_vertical_hgcz_upper_m_s2": vert.get("hgcz_upper_m_s2"),
        "patient_lateral_a_w_rms_m_s2": lat.get("a_w_rms_m_s2"),
        "patient_lateral_health_zone": lat.get("health_zone"),
        **{f"patient_{k}": limits.get(k) for k in EXPOSURE_LIMIT_KEYS},
        **band_columns(summary.get("patient_band")),
        **{k: (summary.get("npts_motion") or {}).get(k) for k in MOTION_KEYS},
    }
    psd = read_psd_csv(psd_csv)  # once, for the predicted and the measured peaks
    cols.update(psd_peaks(psd, summary.get("psd_peak_hz") or {}))
    cols.update(psd_peaks(psd, summary.get("measured_psd_peak_hz") or {}, measured=True))
    cols.update(estimation_columns(summary.get("estimation")))
    cols.update(transmission_columns(summary.get("transmission")))
    cols["warnings"] = "; ".join(one_line(w) for w in summary.get("warnings") or ())
    found = caveats(summary)  # the same caveats as the recording's report.png
    cols["caveat_kinds"] = " ".join(dict.fromkeys(c.kind for c in found))
    cols["caveats"] = "; ".join(one_line(str(c)) for c in found)
    return cols


def _reasons(*counts: Any) -> str:
    """``nonfinite 300, duplicate 10``: the causes of a count, so a total is not read without them."""
    out: dict[str, int] = {}
    for c in counts:
        if isinstance(c, Mapping):
            for k, v in c.items():
                if v:
                    out[str(k)] = out.get(str(k), 0) + int(v)
    return ", ".join(f"{k} {v}" for k, v in out.items())


def _gravity(check: Any) -> str:
    """``ok``, ``warn`` (the mounting looks wrong: the numbers are suspect) or ``not checked``."""
    if not isinstance(check, Mapping):
        return "not checked"
    return "ok" if check.get("ok") else "warn"


def fit_columns(rec: Recording, job: Job, settings: Settings, summary: Mapping[str, Any]) -> dict[str, Any]:
    """``npts-roll fit``'s result where the recording holds measured IMUs; ``not measured`` otherwise."""
    if not summary.get("measured_psd_peak_hz"):
        return {"fit_status": "not measured"}
    from ..analysis.identify import FitConfig
    from ..jobs.fit import fit_bag

    try:
        result = fit_bag(rec.path, floor_topic=rec.topic, npts_topic=NPTS_TOPIC, patient_topic=PATIENT_TOPIC,
                         initial=settings.params, config=FitConfig(band_hz=job.fit_band_hz, free=job.fit_free),
                         conditioning=settings.conditioning)
    except NptsRollError as exc:  # refused (no coherence with the floor, ...): said, not a failed recording
        return {"fit_status": "refused", "fit_problems": one_line(str(exc))}
    cols: dict[str, Any] = {"fit_status": "ok" if result.identifiable else "not identifiable",
                            "fit_problems": "; ".join(one_line(p) for p in result.problems)}
    for name in job.fit_free:
        cols[f"fit_{name}"] = float(getattr(result.fitted, name))
    cols["fit_residual"] = float(result.residual)
    cols["fit_residual_before"] = float(result.residual_before)
    for i, f_hz in enumerate(result.modes_after_hz, start=1):
        cols[f"fit_mode{i}_hz"] = float(f_hz)
    return cols


def estimation_columns(estimation: Any) -> dict[str, Any]:
    """A replay's final estimated parameters (summary.json ``estimation``) as columns: value, sd,
    resolved per parameter, and whether the model fitted at the end; none without estimation."""
    if not isinstance(estimation, Mapping):
        return {}
    cols: dict[str, Any] = {}
    for name, p in (estimation.get("parameters") or {}).items():
        cols[f"estimate.{name}"] = p.get("value")
        cols[f"estimate.{name}.sd"] = p.get("sd")
        cols[f"estimate.{name}.resolved"] = p.get("resolved")
    cols["estimate.fit_ok"] = (estimation.get("fit") or {}).get("ok")
    return cols
