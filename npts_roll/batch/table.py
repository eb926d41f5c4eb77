"""``campaign.csv``: one row per recording, in the inputs' order, every number with its unit in its name.

Numbers are written as Python's ``repr`` of the float (the shortest text that reads back to the
same double), so a value read from the table equals the one in the recording's ``summary.json``
exactly. An empty cell is "none": not measured, not evaluated (below 20 Hz), or a failed row.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ..analysis.monitoring import SPECTRA
from ..core.errors import InputDataError, OutputError
from .task import BAND_COLUMNS, EXPOSURE_LIMIT_KEYS, MOTION_KEYS, PSD_KEYS, transmission_columns, unit_name

#: Columns before the labels, and after them the run's status.
HEAD = ("name", "path")
#: A design study's columns after HEAD: the recording's own name and the design's (batch/sweep.py).
DESIGN = ("recording", "design")
STATUS = ("status", "error")
RESULTS = (
    "topic", "duration_s", "rate_hz", "messages_read", "answered", "rejected", "decode_rejected", "resets",
    "rejected_reasons", "reset_reasons",
    "patient_mass_kg", "patient_weight_given",
    "band_limit_hz", "gravity_check", "floor_vertical_rms_m_s2", "patient_vertical_rms_m_s2",
    "patient_vertical_a_w_rms_m_s2", "patient_vertical_vdv_m_s175", "patient_vertical_mtvv_exp_m_s2",
    "patient_vertical_crest_factor", "patient_vertical_health_zone",
    "patient_vertical_hgcz_lower_m_s2", "patient_vertical_hgcz_upper_m_s2",
    "patient_lateral_a_w_rms_m_s2", "patient_lateral_health_zone",
    *BAND_COLUMNS,
    *(f"patient_{k}" for k in EXPOSURE_LIMIT_KEYS),
    *MOTION_KEYS,
    *transmission_columns(None),
    "caveat_kinds", "caveats",
)
#: The spectra a bag's measured IMUs give (no measured floor: the floor is the input).
MEASURED_KEYS = PSD_KEYS[:3]


def psd_columns() -> list[str]:
    cols = []
    for prefix, keys in (("", PSD_KEYS), ("measured_", MEASURED_KEYS)):
        for key in keys:
            cols += [f"{prefix}psd_{key}_peak_hz", f"{prefix}psd_{key}_peak_{unit_name(SPECTRA[key][1])}"]
    return cols


def fit_columns(free: Iterable[str]) -> list[str]:
    return ["fit_status", "fit_problems", *(f"fit_{n}" for n in free), "fit_residual", "fit_residual_before",
            "fit_mode1_hz", "fit_mode2_hz", "fit_mode3_hz"]


def columns(labels: Sequence[str], *, fit_free: Sequence[str] | None = None,
            settings: Sequence[str] = (), estimates: Sequence[str] = (), design: bool = False) -> list[str]:
    """Every column of the table, labels after the path, then the settings that differ between rows
    (a design study's swept parameters first); ``estimates`` (``estimate.*``, the online estimator's
    final parameters) when any row has them; ``design``: the recording and design columns."""
    fit = fit_columns(fit_free) if fit_free is not None else []
    return [*HEAD, *(DESIGN if design else ()), *labels, *settings, *STATUS, *RESULTS, *psd_columns(), *fit,
            *estimates, "warnings", "wall_s"]


def varying_settings(values: Sequence[Mapping[str, Any]]) -> list[str]:
    """The parameters (the node's names, in its order) whose value is not the same for every recording.

    A manifest's parameter columns and ``params`` files make rows differ by more than their labels;
    the table names how, so two rows of one road and speed are not read as repeats.
    """
    if not values:
        return []
    return [name for name in values[0] if any(v.get(name) != values[0][name] for v in values[1:])]


def own_columns(*, fit_free: Sequence[str] | None = None) -> set[str]:
    return set(columns([], fit_free=fit_free, design=True))


def label_names(rows: Iterable[Mapping[str, Any]]) -> list[str]:
    """Label columns in the order they first appear."""
    out: dict[str, None] = {}
    for row in rows:
        for k in row.get("labels", {}):
            out.setdefault(k)
    return list(out)


def check_labels(labels: Iterable[str], *, fit_free: Sequence[str] | None = None) -> None:
    taken = sorted(set(labels) & own_columns(fit_free=fit_free))
    if taken:
        raise InputDataError(f"manifest column {taken[0]} is a column of campaign.csv itself; rename the label")


def csv_cell(value: Any) -> Any:
    """A value as campaign.csv and design.csv write it: empty for None, true/false, floats in full."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return value


def write_campaign_csv(path: Path, rows: Sequence[Mapping[str, Any]], *, fit_free: Sequence[str] | None = None) -> Path:
    """Write the table atomically (a temporary name, then rename(2))."""
    labels = label_names(rows)
    settings = list(dict.fromkeys(k for row in rows for k in row.get("settings", {})))
    estimates = list(dict.fromkeys(k for row in rows for k in row if k.startswith("estimate.")))
    names = columns(labels, fit_free=fit_free, settings=settings, estimates=estimates,
                    design=any("design" in row for row in rows))
    # Columns only rows kept from an earlier table have (a fit of another run): kept, at the end.
    names += list(dict.fromkeys(k for row in rows for k in row if k not in names and k not in ("labels", "settings")))
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    # UTF-8 whatever the locale (as the manifest is read): labels and paths may be "ründe", and a
    # table written in the locale's encoding reads back garbled, or not at all, elsewhere.
    with tmp.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=names, restval="", extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            flat = {**{k: csv_cell(v) for k, v in row.items() if k not in ("labels", "settings")},
                    **{k: csv_cell(v) for k, v in row.get("settings", {}).items()}, **row.get("labels", {})}
            writer.writerow(flat)
    os.replace(tmp, path)
    return path


def read_previous(path: Path) -> list[dict[str, str]]:
    """The rows of an earlier ``campaign.csv`` at ``path`` (none when there is none), as text.

    A partial rerun into a campaign directory must not replace the rows it did not run
    (:func:`merge_rows`); a file there that is not a campaign table is refused, before any work,
    rather than overwritten.
    """
    if not path.exists():
        return []
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            fields = reader.fieldnames or []
            rows = [dict(r) for r in reader]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise OutputError(f"{path} cannot be read ({exc}), so a rerun cannot keep its rows; move it away or choose "
                          "another --out") from None
    if not {"name", "path", "status"} <= set(fields):
        raise OutputError(f"{path} is not a campaign table (no name, path and status columns); move it away or "
                          "choose another --out, so that it is not overwritten")
    return rows


def merge_rows(previous: Sequence[Mapping[str, str]], rows: Sequence[Mapping[str, Any]],
               *, fit_free: Sequence[str] | None = None) -> tuple[list[dict[str, Any]], int]:
    """This run's rows merged into an earlier table's: (rows, how many earlier rows were kept).

    Earlier rows keep their place and their text exactly; a recording run again replaces its own
    row (by ``name``, its directory), and new recordings follow in the inputs' order. A kept row's
    columns that are not the table's own go back to labels, or to settings for the node's dotted
    parameter names (``model.K_n_per_m``).
    """
    own = own_columns(fit_free=fit_free) | own_columns(fit_free=())
    fresh = {str(r["name"]): r for r in rows}
    out: list[dict[str, Any]] = []
    kept = 0
    for old in previous:
        name = old.get("name", "")
        if name in fresh:
            out.append(dict(fresh.pop(name)))
            continue
        row: dict[str, Any] = {"labels": {}, "settings": {}}
        for key, value in old.items():
            if key is None:
                continue
            if key in own or key.startswith("fit_"):
                row[key] = value
            elif "." in key:
                row["settings"][key] = value
            else:
                row["labels"][key] = value
        out.append(row)
        kept += 1
    out += [dict(r) for r in fresh.values()]
    return out, kept
