"""Design studies: every recording of a campaign under every design of a sweep.

``--sweep model.k_n_per_m=4000,8000,16000 --sweep model.c_ns_per_m=30,60,120`` is a grid: one
design per combination (9 here), the first sweep varying slowest. ``--designs FILE`` is a list:
a CSV file whose header names parameters and whose rows are the designs. A parameter is named as
a manifest column names it (:func:`~npts_roll.batch.inputs.known_parameter`): in full
(``conditioning.highpass_hz``), without ``model.`` (``k_n_per_m``), or by its last part where only
one parameter ends so. A design's values are the strongest settings of its runs: over the
campaign's ``--params``, its shortcuts and a manifest row's own.

Each (recording, design) pair is one task with a directory of its own,
``<recording>~<name>=<value>~...``, its own fingerprint, so a rerun reuses each pair on its own.
"""

from __future__ import annotations

import csv
import itertools
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..core.errors import InputDataError, ParameterError
from ..jobs.settings import check_values, parse_value
from .inputs import known_parameter

#: Separates a recording's name from its design's, and one parameter from the next, in a directory name.
SEPARATOR = "~"
_UNSAFE = re.compile(r"[^\w.+=-]+")
#: More designs than this is a typing slip more often than a study.
MAX_DESIGNS = 10_000


@dataclass(frozen=True)
class Design:
    """One design: parameter values by the node's names, and its short name (``k_n_per_m=4000,c_ns_per_m=30``)."""

    name: str
    values: Mapping[str, Any]

    def directory(self, recording: str) -> str:
        """The directory of ``recording`` under this design: ``drive1~k_n_per_m=4000~c_ns_per_m=30``."""
        return SEPARATOR.join([recording, *(_UNSAFE.sub("_", part) for part in self.name.split(","))])


def _text(value: Any) -> str:
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return str(value)


def _short_names(params: Sequence[str]) -> dict[str, str]:
    """Each parameter by its last part, or in full where two share it."""
    last = [p.rsplit(".", 1)[-1] for p in params]
    return {p: (s if last.count(s) == 1 else p) for p, s in zip(params, last, strict=True)}


def _designs(params: Sequence[str], table: Sequence[Sequence[Any]], source: str) -> list[Design]:
    if len(set(params)) != len(params):
        twice = next(p for p in params if params.count(p) > 1)
        raise ParameterError(f"{source}: {twice} is swept twice; give its values in one list")
    short = _short_names(params)
    out = []
    for values in table:
        typed = check_values(dict(zip(params, values, strict=True)), source=source)
        name = ",".join(f"{short[p]}={_text(typed[p])}" for p in params)
        out.append(Design(name, typed))
    names = [d.name for d in out]
    if len(set(names)) != len(names):
        twice = next(n for n in names if names.count(n) > 1)
        raise ParameterError(f"{source}: design {twice} is given twice")
    return out


def parse_sweep(text: str) -> tuple[str, list[Any]]:
    """``NAME=V1,V2,...`` -> (the node's parameter name, its values typed as a parameters file's)."""
    name, sep, values = text.partition("=")
    name = name.strip()
    where = f"--sweep {text}"
    if not sep or not name or not values.strip():
        raise ParameterError(f"{where}: write it NAME=V1,V2,... (model.k_n_per_m=4000,8000,16000)")
    param = known_parameter(name, where)
    if param is None:
        raise ParameterError(f"{where}: {name} is not a parameter of the node (model.k_n_per_m, c_ns_per_m, ...)")
    cells = [v.strip() for v in values.split(",")]
    if any(not c for c in cells):
        raise ParameterError(f"{where}: an empty value in the list")
    return param, [parse_value(c) for c in cells]


def grid(sweeps: Sequence[str]) -> list[Design]:
    """The designs of ``--sweep`` options: every combination of their values, the first varying slowest."""
    parsed = [parse_sweep(s) for s in sweeps]
    params = [p for p, _ in parsed]
    count = 1
    for _, values in parsed:
        count *= len(values)
    if count > MAX_DESIGNS:
        raise ParameterError(f"--sweep: {count} designs; at most {MAX_DESIGNS} (is a list too long?)")
    return _designs(params, list(itertools.product(*(v for _, v in parsed))), "--sweep")


def read_designs(path: Path) -> list[Design]:
    """The designs of a ``--designs`` CSV file: a header of parameter names, one design per row."""
    source = f"--designs {path}"
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            lines = [line for line in fh if line.strip() and not line.lstrip().startswith("#")]
    except FileNotFoundError:
        raise InputDataError(f"{source}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputDataError(f"{source}: cannot read it ({exc})") from None
    if len(lines) < 2:
        raise InputDataError(f"{source}: needs a header of parameter names and at least one design")
    sep = max((",", ";", "\t"), key=lines[0].count)
    table = list(csv.reader(lines, delimiter=sep))
    header = [h.strip() for h in table[0]]
    params = []
    for column in header:
        param = known_parameter(column, source)
        if param is None:
            raise ParameterError(f"{source}: column {column} is not a parameter of the node")
        params.append(param)
    rows = []
    for row_no, cells in enumerate(table[1:], start=1):
        if len(cells) != len(header) or any(not c.strip() for c in cells):
            raise InputDataError(f"{source} row {row_no}: one value per column, none empty")
        rows.append([parse_value(c.strip()) for c in cells])
    return _designs(params, rows, source)


def swept_parameters(designs: Sequence[Design]) -> list[str]:
    """The parameters the designs set, in their order."""
    return list(dict.fromkeys(k for d in designs for k in d.values))
