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
share a name, each of them gets ``-`` and 8 hex digits of a hash of its path (and, for the same
path listed with other settings, of those settings and its topic), so names do not depend on the
order of the inputs, and a label changed in the manifest keeps the directory (the rerun reuses it).
"""

from __future__ import annotations

import csv
import difflib
import hashlib
import json
import math
import re
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..core.errors import InputDataError, NptsRollError, ParameterError
from ..core.params import ROS_PREFIX
from ..io.csvio import is_csv
from ..jobs.settings import Settings, check_values, default_values, load_values, parse_value

#: File suffixes that are recordings when found in a directory (and when named).
BAG_SUFFIXES = (".mcap", ".db3", ".bag")
#: Manifest columns with a meaning of their own; the others are parameters or labels.
SPECIAL_COLUMNS = ("path", "name", "topic", "params")
#: Names campaign.csv uses itself: a label may not take one.
_NAME_OK = re.compile(r"[^\w.+-]+")  # \w: any letter or digit (a name may be "ründe")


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
    short_columns: dict[str, str] = field(default_factory=dict)
    """Parameter -> the column that names it by its last part (``level``), for messages."""

    def hint(self) -> str:
        return _short_hint(self.short_columns)


def _short_hint(short_columns: Mapping[str, str]) -> str:
    """What to do when a column named by a parameter's last part was meant as a label, for the end of a message."""
    taken = ", ".join(f"column {c} is taken for {p}" for p, c in short_columns.items())
    return f" ({taken}; if it is a label, rename it)" if taken else ""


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


#: A manifest column ending so names the ``_rad`` parameter of the same name, in degrees (as the
#: command line takes angles: ``mount_roll_deg`` for ``conditioning.mount_roll_rad``).
DEGREE_SUFFIX = "_deg"


def _degree_parameter(column: str, where: str) -> str | None:
    """The ``_rad`` parameter a ``_deg`` column names, or None."""
    if not column.endswith(DEGREE_SUFFIX):
        return None
    param = _known_parameter(column[: -len(DEGREE_SUFFIX)] + "_rad", where)
    return param if param is not None and param.endswith("_rad") else None


def _known_parameter(column: str, where: str) -> str | None:
    """The node's parameter a manifest column names, or None for a label.

    A column is a parameter by its full name (``conditioning.sensor_frame``), without ``model.``
    (``K_n_per_m``) or by its last part when only one parameter of a top-level group ends so
    (``sensor_frame``, ``mount_roll_rad``; a nested group's, ``estimation.npts_imu.*``, only in
    full). A column that names a parameter only almost (a dotted name the node does not have, a
    last part that several parameters share) is refused: taken for a label, its values would be
    silently ignored.
    """
    names = default_values()
    if column in names:
        return column
    if ROS_PREFIX + column in names:
        return ROS_PREFIX + column
    ends = [n for n in names if n.rsplit(".", 1)[-1] == column]
    if len(ends) > 1:
        # A nested group's copy (estimation.npts_imu.mount_roll_rad, the second IMU's mounting) is
        # named in full; the last part alone names the one parameter of a top-level group.
        ends = [n for n in ends if n.count(".") <= 1] or ends
    if len(ends) == 1:
        return ends[0]
    if len(ends) > 1:
        raise ParameterError(f"{where}: column {column} could be {' or '.join(ends)}; name the parameter in full")
    if "." in column:
        close = difflib.get_close_matches(column, list(names), n=1)
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise ParameterError(f"{where}: column {column} is not a parameter of the node{hint}; a label's name "
                             "may not contain a dot")
    return None


#: A sweep's parameter names are a manifest column's.
known_parameter = _known_parameter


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
    columns = [h for h in header if h.lower() not in SPECIAL_COLUMNS]
    in_degrees = {h: p for h in columns if (p := _degree_parameter(h, f"manifest {path}")) is not None}
    params = {h: in_degrees.get(h) or _known_parameter(h, f"manifest {path}") for h in columns}
    targets = [p for p in params.values() if p is not None]
    twice = sorted({p for p in targets if targets.count(p) > 1})
    if twice:
        raise ParameterError(f"manifest {path}: two columns set {twice[0]}; keep one")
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
            param = params[column]
            if param is None:
                labels[column] = text
            elif text and column in in_degrees:
                try:
                    degrees = float(text)
                except ValueError:
                    raise ParameterError(f"{where}: column {column} is an angle in degrees, got {text!r}") from None
                if not (math.isfinite(degrees) and abs(degrees) <= 360.0):
                    raise ParameterError(f"{where}: column {column} must be within +-360 deg, got {text}")
                overrides[param] = math.radians(degrees)
            elif text:
                overrides[param] = parse_value(text)
        short = {p: c for c, p in params.items() if p is not None and c != p and ROS_PREFIX + c != p
                 and p in overrides}
        if overrides:
            try:
                overrides = check_values(overrides, source=where)
            except ParameterError as exc:
                raise ParameterError(f"{exc}{_short_hint(short)}") from None
        params_cell = cells.get(lower.get("params", ""), "") if "params" in lower else ""
        params_file = None
        if params_cell:
            params_file = Path(params_cell) if Path(params_cell).is_absolute() else base / params_cell
        entries.append(Entry(rec_path, labels, overrides, params_file,
                             topic=(cells.get(lower["topic"]) or None) if "topic" in lower else None,
                             name=(cells.get(lower["name"]) or None) if "name" in lower else None, source=where,
                             short_columns=short))
    if not entries:
        raise InputDataError(f"manifest {path}: a header but no recordings")
    return entries


def collect(inputs: Sequence[str], *, skip: Path | None = None, notes: list[str] | None = None) -> list[Entry]:
    """Every recording the inputs name, in their order (directories sorted inside).

    A recording given twice alike is kept once; ``notes`` gets a line for each such repeat.
    """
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
    # The same recording named twice (a file and its directory, a row repeated) runs once, and says so:
    # a row that silently went missing would be a row short in every count of the campaign.
    unique: dict[str, Entry] = {}
    for entry in out:
        key = json.dumps([str(entry.path.resolve()), entry.labels, entry.overrides, str(entry.params_file),
                          entry.topic, entry.name], sort_keys=True, default=str)
        first = unique.setdefault(key, entry)
        if first is not entry and notes is not None:
            notes.append(f"{entry.source}: the same recording, labels and settings as {first.source}; "
                         "it is one row of the table")
    out = list(unique.values())
    for entry in out:
        if not entry.path.exists():
            raise InputDataError(f"{entry.source}: {entry.path}: no such file or directory")
    return out


def resolve_values(entry: Entry, base_values: Mapping[str, Any]) -> dict[str, Any]:
    """Every parameter of the entry's run: the campaign's, then its params file, then its columns; validated."""
    values = dict(base_values)
    try:
        if entry.params_file is not None:
            values.update(load_values(entry.params_file))
        values.update(entry.overrides)
        settings = Settings.from_values(values)
    except NptsRollError as exc:  # a params file that is missing or wrong: which row names it
        raise type(exc)(f"{entry.source}: {exc}{entry.hint()}") from None
    return {name: settings.values[name] for name in default_values()}


def _base_name(path: Path) -> str:
    stem = path.name if path.is_dir() else path.stem
    return _safe_name(stem)


def _safe_name(text: str) -> str:
    """A directory name of its own under DIR: no separator, and no leading dot (``..`` is DIR's parent)."""
    return _NAME_OK.sub("_", text).lstrip(".") or "recording"


def _hash(doc: object) -> str:
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:8]


def unique_names(entries: Sequence[Entry], values: Sequence[Mapping[str, Any]]) -> list[str]:
    """A directory name per entry, unique, derived from the path (see the module's docstring).

    The hash is of what the run depends on, never of the labels: a label changed in the manifest
    keeps the recording's directory, so a rerun reuses it and only updates the table.
    """
    bases = [(_safe_name(e.name) if e.name else _base_name(e.path)) for e in entries]
    reserved = {"campaign.csv", "campaign.png"}
    paths = [str(e.path.resolve()) for e in entries]
    # Two recordings of one name: the hash of each path. The same path listed with other settings
    # (or another topic): the hash of the path, the settings and the topic.
    per_base = Counter(bases)
    per_path = Counter(zip(bases, paths, strict=True))
    names = []
    for i, (entry, base, path) in enumerate(zip(entries, bases, paths, strict=True)):
        if (not entry.name and per_base[base] > 1) or base in reserved:
            same_path = per_path[base, path] > 1
            key: list[Any] = [path, dict(sorted(values[i].items())), entry.topic] if same_path else [path]
            base = f"{base}-{_hash(key)}"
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
