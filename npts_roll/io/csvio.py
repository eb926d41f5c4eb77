"""Floor IMU recordings as CSV files (data-logger exports), read into an :class:`ImuBatch`.

Columns are recognised by their header, case-insensitive, ignoring spaces and a trailing unit in
brackets (``az [m/s^2]``, ``gyro_x (deg/s)``):

* time: ``t``, ``time``, ``timestamp``, ``time_s`` [s]; without one, ``sample_rate_hz`` is required;
* accelerometer ``ax ay az``, ``acc_x ...``, ``accel_x ...``, ``acceleration_x ...`` [m/s^2, specific
  force, +9.81 up at rest as sensor_msgs/Imu; or g with ``accel_unit="g"``];
* gyro ``gx gy gz``, ``gyro_x ...``, ``wx ...`` [rad/s; or deg/s with ``gyro_unit="deg/s"``].

Other columns are ignored (and listed). Absent axes are not measured (:mod:`npts_roll.core.measured`):
they are zeros in the batch, their covariance element 0 is -1 when a whole sensor is missing (the
message definition's "not provided"), and :attr:`CsvImu.axes` says which. The separator is a
comma, semicolon or tab; lines starting with ``#`` are comments. Anything malformed is an
:class:`~npts_roll.core.errors.InputDataError` naming the file, the line and the problem.
"""

from __future__ import annotations

import argparse
import csv
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from ..core.errors import InputDataError
from ..core.measured import AXES, SensorAxes
from .cdr import ImuBatch

#: Standard gravity (ISO 80000-3, CGPM 1901), for accelerometers that report in g.
G0_M_S2: Final = 9.80665
ACCEL_UNITS: Final = {"m/s^2": 1.0, "g": G0_M_S2}
GYRO_UNITS: Final = {"rad/s": 1.0, "deg/s": math.pi / 180.0}

_TIME_NAMES: Final = ("t", "time", "timestamp", "time_s", "t_s")
_ACCEL_PREFIXES: Final = ("a", "acc_", "accel_", "acceleration_", "acc", "accel")
_GYRO_PREFIXES: Final = ("g", "gyro_", "gyr_", "w", "gyro", "gyr")
_UNIT_SUFFIX: Final = re.compile(r"\s*[\[(][^\])]*[\])]\s*$")


@dataclass(frozen=True, eq=False)
class CsvImu:
    """A CSV recording as Imu samples, with what it measured and what it ignored."""

    path: Path
    imu: ImuBatch
    axes: SensorAxes
    columns: dict[str, str]
    """Role (``time``, ``accel_x``, ...) -> the header it was read from."""
    ignored: tuple[str, ...]
    n_rows: int


def _role(header: str) -> str | None:
    name = _UNIT_SUFFIX.sub("", header).strip().lower().replace(" ", "_").replace("-", "_")
    if name in _TIME_NAMES:
        return "time"
    for axis in AXES:
        if name in {p + axis for p in _ACCEL_PREFIXES}:
            return f"accel_{axis}"
        if name in {p + axis for p in _GYRO_PREFIXES}:
            return f"gyro_{axis}"
    return None


def _fail(path: Path, line: int | None, problem: str) -> InputDataError:
    where = f"{path}, line {line}" if line is not None else str(path)
    return InputDataError(f"{where}: {problem}")


def read_csv_imu(
    path: str | Path,
    *,
    accel_unit: str = "m/s^2",
    gyro_unit: str = "rad/s",
    sample_rate_hz: float | None = None,
    frame_id: str = "imu",
) -> CsvImu:
    """Read a CSV floor IMU recording (see the module docstring); stamps start where ``t`` does."""
    src = Path(path)
    if accel_unit not in ACCEL_UNITS:
        raise InputDataError(f"accelerometer unit must be one of {', '.join(ACCEL_UNITS)}, got {accel_unit!r}")
    if gyro_unit not in GYRO_UNITS:
        raise InputDataError(f"gyro unit must be one of {', '.join(GYRO_UNITS)}, got {gyro_unit!r}")
    if sample_rate_hz is not None and not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise InputDataError(f"--sample-rate must be a positive number of Hz, got {sample_rate_hz}")
    try:
        text = src.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise _fail(src, None, "no such file") from None
    except IsADirectoryError:
        raise _fail(src, None, "is a directory, not a CSV file") from None
    except UnicodeDecodeError as err:
        raise _fail(src, None, f"not a text file ({err.reason} at byte {err.start})") from None
    except OSError as err:
        raise _fail(src, None, f"cannot be read ({err.strerror or err})") from None

    lines = text.splitlines()
    numbered = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]
    if not numbered:
        raise _fail(src, None, "is empty; expected a header line such as t,ax,ay,az,gx,gy,gz")
    head_no, head = numbered[0]
    delimiter = max((",", ";", "\t"), key=head.count)
    header = next(csv.reader([head], delimiter=delimiter))
    roles: dict[str, int] = {}
    ignored: list[str] = []
    for k, name in enumerate(header):
        role = _role(name)
        if role is None:
            ignored.append(name.strip())
        elif role in roles:
            raise _fail(src, head_no, f"columns {header[roles[role]].strip()!r} and {name.strip()!r} both give {role}")
        else:
            roles[role] = k
    accel_cols = [f"accel_{a}" for a in AXES if f"accel_{a}" in roles]
    if not accel_cols:
        raise _fail(
            src, head_no,
            f"no accelerometer column in the header ({', '.join(h.strip() for h in header)}); name them ax,ay,az or acc_x,...",
        )
    if "time" in roles and sample_rate_hz is not None:
        raise _fail(src, head_no, f"has a time column ({header[roles['time']].strip()!r}); drop --sample-rate")
    if "time" not in roles and sample_rate_hz is None:
        raise _fail(src, head_no, "has no time column (t, time or timestamp); give --sample-rate HZ")

    body = numbered[1:]
    if not body:
        raise _fail(src, None, "has a header but no data rows")
    rows = list(csv.reader((ln for _, ln in body), delimiter=delimiter))
    width = len(header)
    for (line_no, _), row in zip(body, rows, strict=True):
        if len(row) != width:
            raise _fail(src, line_no, f"has {len(row)} fields, the header has {width}")
    used = sorted(roles.values())
    try:
        values = np.array([[row[k] for k in used] for row in rows], dtype=np.float64)
    except ValueError:
        values = _locate_bad_value(src, body, rows, header, used)
    col = {role: values[:, used.index(k)] for role, k in roles.items()}

    n = len(rows)
    if "time" in col:
        t_s = col["time"]
        if not np.all(np.isfinite(t_s)):
            bad = int(np.flatnonzero(~np.isfinite(t_s))[0])
            raise _fail(src, body[bad][0], f"time {t_s[bad]} is not a finite number of seconds")
        if t_s.min() < 0:
            bad = int(np.argmin(t_s))
            raise _fail(src, body[bad][0], f"time {t_s[bad]} s is negative; times are seconds from any epoch >= 0")
        stamp_ns = np.round(t_s * 1e9).astype(np.int64)
    else:
        assert sample_rate_hz is not None
        stamp_ns = np.round(np.arange(n) * (1e9 / sample_rate_hz)).astype(np.int64)

    acc = np.zeros((n, 3))
    gyro = np.zeros((n, 3))
    for j, a in enumerate(AXES):
        if f"accel_{a}" in col:
            acc[:, j] = col[f"accel_{a}"] * ACCEL_UNITS[accel_unit]
        if f"gyro_{a}" in col:
            gyro[:, j] = col[f"gyro_{a}"] * GYRO_UNITS[gyro_unit]
    accel_ok = tuple(f"accel_{a}" in col for a in AXES)
    gyro_ok = tuple(f"gyro_{a}" in col for a in AXES)
    missing = [f"accel_{a}" for a, ok in zip(AXES, accel_ok, strict=True) if not ok]
    missing += [f"gyro_{a}" for a, ok in zip(AXES, gyro_ok, strict=True) if not ok]
    reasons = (f"no {', '.join(missing)} column in {src.name}",) if missing else ()
    axes = SensorAxes(accel_ok, gyro_ok, reasons)  # type: ignore[arg-type]
    return CsvImu(
        path=src,
        imu=imu_batch(stamp_ns, acc, gyro, axes, frame_id=frame_id),
        axes=axes,
        columns={role: header[k].strip() for role, k in roles.items()},
        ignored=tuple(ignored),
        n_rows=n,
    )


def imu_batch(stamp_ns: np.ndarray, acc_m_s2: np.ndarray, gyro_rad_s: np.ndarray, axes: SensorAxes,
              *, frame_id: str = "imu") -> ImuBatch:
    """Imu samples with no orientation and covariances that say which sensors were not provided.

    sensor_msgs/Imu can only say "not provided" for a whole sensor (element 0 of its covariance
    = -1), so a partly measured accelerometer keeps 0 there; the per-axis truth is in ``axes``.
    """
    n = stamp_ns.shape[0]
    quat = np.zeros((n, 4))
    quat[:, 3] = 1.0
    ocov = np.zeros((n, 9))
    ocov[:, 0] = -1.0
    acov = np.zeros((n, 9))
    gcov = np.zeros((n, 9))
    if not any(axes.accel):
        acov[:, 0] = -1.0
    if not any(axes.gyro):
        gcov[:, 0] = -1.0
    return ImuBatch(stamp_ns=stamp_ns, orientation=quat, orientation_cov=ocov, angular_velocity=gyro_rad_s,
                    angular_velocity_cov=gcov, linear_acceleration=acc_m_s2, linear_acceleration_cov=acov,
                    frame_id=frame_id)


def _locate_bad_value(src: Path, body: list[tuple[int, str]], rows: list[list[str]], header: list[str],
                      used: list[int]) -> np.ndarray:
    for (line_no, _), row in zip(body, rows, strict=True):
        for k in used:
            try:
                float(row[k])
            except ValueError:
                shown = row[k].strip()
                what = "is empty" if not shown else f"{shown!r} is not a number"
                raise _fail(src, line_no, f"column {header[k].strip()!r}: {what}") from None
    raise AssertionError("unreachable: numpy refused a value float() accepts")  # pragma: no cover


def is_csv(path: str | Path) -> bool:
    """Whether ``path`` names a CSV recording rather than a bag."""
    return Path(path).suffix.lower() in (".csv", ".tsv")


@dataclass(frozen=True)
class CsvOptions:
    """How to read a CSV recording: units, and the rate when it has no time column."""

    accel_unit: str = "m/s^2"
    gyro_unit: str = "rad/s"
    sample_rate_hz: float | None = None
    frame_id: str = "imu"

    def read(self, path: str | Path) -> CsvImu:
        return read_csv_imu(path, accel_unit=self.accel_unit, gyro_unit=self.gyro_unit,
                            sample_rate_hz=self.sample_rate_hz, frame_id=self.frame_id)


def add_csv_arguments(parser: argparse.ArgumentParser) -> None:
    """The CSV reading options, shared by ``replay`` and ``make-bag --from-csv``."""
    group = parser.add_argument_group("CSV recordings (columns t, ax, ay, az, gx, gy, gz or acc_x, gyro_x, ...)")
    # No argparse defaults: None means "not given" (the live player refuses what it cannot use),
    # and CsvOptions holds the one default of each.
    group.add_argument("--accel-unit", choices=list(ACCEL_UNITS),
                       help="accelerometer columns in m/s^2 (default) or g (9.80665 m/s^2)")
    group.add_argument("--gyro-unit", choices=list(GYRO_UNITS), help="gyro columns in rad/s (default) or deg/s")
    group.add_argument("--sample-rate", type=float, default=None, metavar="HZ",
                       help="sample rate of a CSV without a time column")


def csv_options(args: argparse.Namespace) -> CsvOptions:
    given = {"accel_unit": args.accel_unit, "gyro_unit": args.gyro_unit, "sample_rate_hz": args.sample_rate}
    return CsvOptions(**{k: v for k, v in given.items() if v is not None})
