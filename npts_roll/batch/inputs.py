"""The recordings of a campaign, from the command line's inputs.

An input is

* a bag: a rosbag2 directory (sqlite3 or mcap; one recording, not searched into), a ``.mcap`` or
  ``.db3`` file, a ROS 1 ``.bag``;
* a CSV recording (:mod:`npts_roll.io.csvio`);
* a directory, searched recursively (sorted) for the above; hidden entries, the campaign's own
  output directory and any other outputs (a directory holding a ``campaign.csv`` or a replay's
  ``summary.json``) are skipped;
* a manifest: a CSV file whose header has a ``path`` column. Each row is one recording; a
  relative path is taken from the manifest's folder. Optional columns: ``name`` (its output
  directory), ``topic``, ``params`` (a parameters file, relative to the manifest too), and any
  parameter of the node by its name (``model.K_n_per_m``, ``K_n_per_m``, ``conditioning.sensor_frame``,
  ``dt_s``, ...; an empty cell leaves it alone); every other column is a label (road, speed_kmh, ...)
  carried into ``campaign.csv`` and the plot.

A CSV file is told to be a manifest or a recording by its header alone (a recording has no
``path`` column). Settings, from weakest to strongest: the node's defaults, the campaign's
``--params``, its shortcuts (``--sensor-frame``, ``--mount-rpy-deg``, ``--dt``), the row's
``params`` file, the row's parameter columns. Anything wrong (a missing file, a manifest
without rows, an unknown parameter) is an :class:`~npts_roll.core.errors.InputDataError` or
:class:`~npts_roll.core.errors.ParameterError`, one line, before any recording runs.

Names: each recording's directory is the last part of its path without the suffix
(``drive1.mcap`` -> ``drive1``, the rosbag2 directory's own name). Where two recordings would
share a name, each of them gets ``-`` and 8 hex digits of a hash of its path and its row, so
names do not depend on the order of the inputs.
"""

from __future__ import annotations

import csv
import hashlib
import json
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..core.errors import InputDataError, ParameterError
from ..core.params import ROS_PREFIX
from ..io.csvio import is_csv
from ..tools.settings import Settings, check_values, default_values, load_values, parse_value

#: File suffixes that are recordings when found in a directory (and when named).
BAG_SUFFIXES = (".mcap", ".db3", ".bag")
#: Manifest columns with a meaning of their own; the others are parameters or labels.
SPECIAL_COLUMNS = ("path", "name", "topic", "params")
#: Names campaign.csv uses itself: a label may not take one.
_NAME_OK = re.compile(r"[^A-Za-z0-9._+-]+")


@dataclass(frozen=True)
class Entry:
    """A recording as the inputs give it, before settings are resolved."""

    path: Path
    labels: dict[str, str] = field(default_factory=dict)
    overrides: dict[str, Any] = field(default_factory=dict)
    params_file: Path | None = None
    topic: str | None = None
    name: str | None = None
    source: str = ""
    """Where it came from, for messages (``manifest.csv row 3``)."""


def is_rosbag2_dir(path: Path) -> bool:
    return path.is_dir() and (path / "metadata.yaml").is_file()


def _csv_header(path: Path) -> list[str]:
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            for line in fh:
                if line.strip() and not line.lstrip().startswith("#"):
                    sep = max((",", ";", "\t"), key=line.count)
                    return [h.strip() for h in next(csv.reader([line], delimiter=sep))]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputDataError(f"{path}: cannot read it: {getattr(exc, 'strerror', None) or exc}") from None
    return []


def is_manifest(path: Path) -> bool:
    """A CSV file whose header names a ``path`` column (a CSV recording has none)."""
    return is_csv(path) and path.is_file() and "path" in (h.lower() for h in _csv_header(path))


def _is_recording_file(path: Path) -> bool:
    return path.suffix.lower() in BAG_SUFFIXES or (is_csv(path) and not is_manifest(path))


def _walk(directory: Path, skip: Path | None) -> Iterable[Path]:
    """Recordings below ``directory``, sorted; a rosbag2 directory is one and is not entered."""
    for entry in sorted(directory.iterdir()):
        if entry.name.startswith("."):
            continue
        if skip is not None and entry.resolve() == skip:
            continue
        if is_rosbag2_dir(entry):
            yield entry
        elif entry.is_dir() and any((entry / f).is_file() for f in ("campaign.csv", "summary.json")):
            continue  # a campaign's or a replay's outputs (their predictions.mcap are bags too)
        elif entry.is_dir():
            yield from _walk(entry, skip)
        elif entry.is_file() and _is_recording_file(entry):
            yield entry


def _known_parameter(column: str) -> str | None:
    names = default_values()
    if column in names:
        return column
    if ROS_PREFIX + column in names:
        return ROS_PREFIX + column
    return None


def read_manifest(path: Path) -> list[Entry]:
    """The rows of a manifest, with their labels, parameter overrides and files resolved."""
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            lines = [line for line in fh if line.strip() and not line.lstrip().startswith("#")]
    except UnicodeDecodeError as exc:
        raise InputDataError(f"manifest {path}: not UTF-8 text (byte {exc.start})") from None
    if not lines:
        raise InputDataError(f"manifest {path}: it is empty")
    sep = max((",", ";", "\t"), key=lines[0].count)
    reader = csv.DictReader(lines, delimiter=sep)
    header = [h.strip() for h in reader.fieldnames or []]
    reader.fieldnames = header
    if len(set(header)) != len(header):
        raise InputDataError(f"manifest {path}: a column name is given twice in its header")
    try:
        return _manifest_rows(path, reader, header)
    except csv.Error as exc:
        raise InputDataError(f"manifest {path}: {exc}") from None


def _manifest_rows(path: Path, reader: csv.DictReader[str], header: list[str]) -> list[Entry]:
    base = path.parent
    lower = {h.lower(): h for h in header}
    entries = []
    for row_no, row in enumerate(reader, start=1):  # rows of recordings (comments and blank lines not counted)
        where = f"manifest {path} row {row_no}"
        if None in row:
            raise InputDataError(f"{where}: more cells than columns in the header")
        cells = {k: (v or "").strip() for k, v in row.items()}
        raw = cells.get(lower["path"], "")
        if not raw:
            raise InputDataError(f"{where}: the path cell is empty")
        rec_path = Path(raw) if Path(raw).is_absolute() else base / raw
        labels: dict[str, str] = {}
        overrides: dict[str, Any] = {}
        for column, text in cells.items():
            if column.lower() in SPECIAL_COLUMNS:
                continue
            param = _known_parameter(column)
            if param is None:
                labels[column] = text
            elif text:
                overrides[param] = parse_value(text)
        if overrides:
            overrides = check_values(overrides, source=where)
        params_cell = cells.get(lower.get("params", ""), "") if "params" in lower else ""
        params_file = None
        if params_cell:
            params_file = Path(params_cell) if Path(params_cell).is_absolute() else base / params_cell
        entries.append(Entry(rec_path, labels, overrides, params_file,
                             topic=(cells.get(lower["topic"]) or None) if "topic" in lower else None,
                             name=(cells.get(lower["name"]) or None) if "name" in lower else None, source=where))
    if not entries:
        raise InputDataError(f"manifest {path}: a header but no recordings")
    return entries


def collect(inputs: Sequence[str], *, skip: Path | None = None) -> list[Entry]:
    """Every recording the inputs name, in their order (directories sorted inside)."""
    skip = skip.resolve() if skip is not None else None
    out: list[Entry] = []
    for text in inputs:
        path = Path(text)
        if not path.exists():
            raise InputDataError(f"{path}: no such file or directory")
        if is_rosbag2_dir(path):
            out.append(Entry(path, source=str(path)))
        elif path.is_dir():
            found = [Entry(p, source=str(p)) for p in _walk(path, skip)]
            if not found:
                raise InputDataError(f"{path}: no recordings in it (bags {', '.join(BAG_SUFFIXES)}, rosbag2 "
                                     "directories, CSV recordings)")
            out.extend(found)
        elif is_manifest(path):
            out.extend(read_manifest(path))
        elif _is_recording_file(path):
            out.append(Entry(path, source=str(path)))
        else:
            raise InputDataError(f"{path}: not a recording or a manifest (a bag, a rosbag2 directory, a .csv)")
    if not out:
        raise InputDataError("no recordings given")
    # The same recording named twice (a file and its directory, say) runs once.
    unique: dict[str, Entry] = {}
    for entry in out:
        key = json.dumps([str(entry.path.resolve()), entry.labels, entry.overrides, str(entry.params_file),
                          entry.topic, entry.name], sort_keys=True, default=str)
        unique.setdefault(key, entry)
    out = list(unique.values())
    for entry in out:
        if not entry.path.exists():
            raise InputDataError(f"{entry.source}: {entry.path}: no such file or directory")
    return out


def resolve_values(entry: Entry, base_values: Mapping[str, Any]) -> dict[str, Any]:
    """Every parameter of the entry's run: the campaign's, then its params file, then its columns; validated."""
    values = dict(base_values)
    if entry.params_file is not None:
        values.update(load_values(entry.params_file))
    values.update(entry.overrides)
    try:
        settings = Settings.from_values(values)
    except ParameterError as exc:
        raise ParameterError(f"{entry.source}: {exc}") from None
    return {name: settings.values[name] for name in default_values()}


def _base_name(path: Path) -> str:
    stem = path.name if path.is_dir() else path.stem
    return _NAME_OK.sub("_", stem).lstrip(".") or "recording"


def _key(entry: Entry, values: Mapping[str, Any]) -> str:
    doc = {"path": str(entry.path.resolve()), "labels": entry.labels, "values": dict(sorted(values.items())),
           "topic": entry.topic}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def unique_names(entries: Sequence[Entry], values: Sequence[Mapping[str, Any]]) -> list[str]:
    """A directory name per entry, unique, derived from the path (see the module's docstring)."""
    bases = [(_NAME_OK.sub("_", e.name) if e.name else _base_name(e.path)) for e in entries]
    reserved = {"campaign.csv", "campaign.png"}
    keys = [_key(e, v) for e, v in zip(entries, values, strict=True)]
    count: dict[str, int] = {}
    for b in bases:
        count[b] = count.get(b, 0) + 1
    names = []
    for entry, base, key in zip(entries, bases, keys, strict=True):
        if (count[base] > 1 and not entry.name) or base in reserved:
            base = f"{base}-{key[:8]}"
        names.append(base)
    seen: dict[str, int] = {}
    out = []
    for entry, name in zip(entries, names, strict=True):
        if name in seen:
            if entry.name:
                raise InputDataError(f"{entry.source}: name {name} is given twice")
            seen[name] += 1
            name = f"{name}-{seen[name]}"  # the same recording with the same settings, listed again
        else:
            seen[name] = 1
        out.append(name)
    return out
