"""``npts-roll replay BAG``: road tests through the model, live over topics or offline.

Offline (``--offline --out DIR``) runs the same :class:`~npts_roll.core.pipeline.Pipeline` as the node,
in-process, deterministically and as fast as the machine allows, with the node's settings
(``--params FILE``, the node's own parameters file, and the ``--sensor-frame`` and
``--mount-rpy-deg`` shortcuts over it), and writes:

* ``DIR/predictions.mcap``: the node's per-sample output topics (``/npts/accel``,
  ``/patient/accel``, ``/npts/state``), stamped with the input stamps, one MCAP file
  (:func:`~npts_roll.io.bag_write.write_mcap_file`: Foxglove and ``ros2 bag play`` open it as it is);
* ``DIR/timeseries.csv`` with ``--csv``: the predictions and the ISO 2631-1 running values over time
  (:mod:`npts_roll.jobs.timeseries`);
* ``DIR/psd.csv``: whole-record Welch PSDs of NPTS vertical, NPTS roll, patient vertical and
  floor vertical, plus the measured ones when the bag has body IMUs, up to Nyquist: the paper's
  settings where the record allows, shorter segments otherwise (:func:`~npts_roll.analysis.spectra.adapt_welch`);
* ``DIR/summary.json``: messages read, accepted, rejected by cause, outputs written, wall time
  and real-time factor, the rate estimate (``rate``), the Welch settings and why (``welch``),
  PSD peak frequencies, ISO 2631-1 metrics with the band they cover (``band_limit_hz``), the floor
  vertical and unweighted patient r.m.s., ``shock_events`` (the patient's, with ``--shock-*``), ``timeseries_csv``
  (its rows and rate, with ``--csv``), ``resample`` and ``warnings``, and the ``files`` written, and under ``settings``
  every parameter of the run by the node's names (a params file: ``--params DIR/summary.json``);
* ``DIR/report.png``: the PSDs like the paper's Fig. 5, measured spectra overlaid, the floor
  (input) PSD, the ISO 2631-1 box and the band above the band limit shaded, and floor and patient
  vertical over time with their running r.m.s. and the patient's shock events
  (:mod:`npts_roll.analysis.time_history`, also in ``summary.json``'s ``shock_events``);
* ``DIR/transmission.csv`` and ``DIR/transmission.png``, where the bag has body IMUs: the measured
  H1 and coherence beside the model's transmissibility (:mod:`npts_roll.jobs.transmission`; its
  figures are in summary.json ``transmission``, which says "not measured" without body IMUs).

The run itself is its stages (read and spill, condition, run the model, analyse, write the
outputs), one function each in :mod:`npts_roll.jobs.replay_stages`; :func:`offline` runs them
into a staging directory and moves the outputs into place all or nothing.

Below 200 Hz the ISO 2631-1 metrics are band-limited (0.4 fs) and one warning on stderr says so;
progress goes to stderr on a terminal, or after :data:`PROGRESS_QUIET_S` otherwise.

Live (the default) publishes the bag's messages as ``ros2 bag play`` would: raw CDR, timed by the
recorded receive times, for a running ``roll_node`` to answer (see :mod:`npts_roll.ros.player`).
Nothing is lost: every message read is either answered or counted as rejected, by cause.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import time
from pathlib import Path

from ..analysis.time_history import ShockSettings
from ..core.conditioning import ConditioningConfig
from ..core.errors import BagError, NptsRollError, OutputError
from ..core.integrate import IntegratorConfig
from ..core.params import RollParams
from ..io.csvio import CsvOptions
from .replay_stages import OUTPUT_TOPICS as OUTPUT_TOPICS  # this and the other "as" names: re-exported
from .replay_stages import OUTPUTS, Progress, SeriesOptions, run_stages
from .replay_stages import PROGRESS_QUIET_S as PROGRESS_QUIET_S
from .replay_stages import psd_csv_column as psd_csv_column
from .replay_stages import read_psd_csv as read_psd_csv
from .replay_stages import write_predictions_chunk as write_predictions_chunk
from .replay_stream import CHUNK_SAMPLES
from .replay_stream import NPTS_TOPIC as NPTS_TOPIC
from .replay_stream import PATIENT_TOPIC as PATIENT_TOPIC
from .report import ReportWorker
from .settings import Settings
from .timeseries import DEFAULT_CSV_RATE_HZ


def offline(
    bag: str | Path,
    out_dir: str | Path,
    *,
    topic: str | None = None,
    params: RollParams | None = None,
    integrator: IntegratorConfig | None = None,
    conditioning: ConditioningConfig | None = None,
    settings: Settings | None = None,
    write_mcap: bool = True,
    plot: bool = True,
    resample_hz: float | None = None,
    progress: bool = True,
    csv: CsvOptions | None = None,
    chunk_samples: int = CHUNK_SAMPLES,
    report_in_process: bool = False,
    shocks: ShockSettings | None = None,
    timeseries_csv: bool = False,
    csv_rate_hz: float | None = DEFAULT_CSV_RATE_HZ,
) -> dict[str, object]:
    """Run a bag (or a CSV recording) through the pipeline; write the outputs into ``out_dir``; return the summary.

    ``topic`` may be a message path to an Imu nested in another message (``/imu.imu``); ``csv``
    says how to read a ``.csv`` recording (units, rate).

    ``settings`` are the node's (:func:`npts_roll.jobs.settings.load_settings` of its params file),
    applied as the node applies them: model, integrator, conditioning, Welch (``psd.*`` at
    ``imu_rate_hz`` or the estimated rate), ISO exposure duration and frame ids. ``params``,
    ``integrator`` and ``conditioning``, when given, replace those parts of them.

    ``resample_hz`` puts the floor IMU on a uniform grid at that rate first
    (:func:`~npts_roll.io.resample.resample_imu`); ``progress`` allows stage lines on stderr
    (on a terminal, or after :data:`PROGRESS_QUIET_S`).

    The record is read, run and analysed ``chunk_samples`` floor samples at a time
    (:mod:`npts_roll.jobs.replay_stream`): memory does not grow with its length, and the numbers
    are the whole-record ones. ``report_in_process`` draws report.png in this process rather than
    in a forked one beside the analysis (a campaign worker, which draws many).

    ``shocks`` says what a shock event is (threshold, minimum separation, how many to list;
    :class:`~npts_roll.analysis.time_history.ShockSettings`); ``timeseries_csv`` writes
    ``timeseries.csv``, one row per prediction or at about ``csv_rate_hz`` (None: every one), see
    :mod:`npts_roll.jobs.timeseries`.

    All or nothing: the outputs are written into a staging directory inside ``out_dir``
    (``.partial-<pid>``) and moved to their names only once every one of them is complete,
    ``summary.json`` last. A run that fails or is interrupted (KeyboardInterrupt, or the CLI's
    SIGTERM) removes what it wrote, and ``out_dir`` itself if the run created it, then re-raises:
    no half-written bag, no report.png left to block a rerun. (Outputs are complete only
    at the end of the record, so an interrupted run has no partial result worth keeping.) Scratch
    files go to a private temporary directory, removed the same way. Only a SIGKILL can leave a staging
    directory behind; the next run into the same directory removes it once its process is gone.

    ``out_dir`` may be missing or an empty directory. An output that cannot be written (the path
    or a parent is a file, the filesystem is read-only or full, permission denied) raises
    :class:`~npts_roll.core.errors.OutputError`, one line naming the path and the cause.
    """
    t0 = time.perf_counter()
    settings = (settings or Settings.defaults()).with_parts(params=params, integrator=integrator,
                                                           conditioning=conditioning)
    out = Path(out_dir)
    created = _prepare_out_dir(out)
    staging = out / f"{_STAGING_PREFIX}{os.getpid()}"
    worker: ReportWorker | None = None
    try:
        try:
            staging.mkdir()
        except OSError as exc:
            raise _output_error(exc, out, staging) from None
        worker = ReportWorker(in_process=report_in_process).start() if plot else None
        try:
            summary = run_stages(bag, staging, worker, t0, topic=topic, settings=settings, write_mcap=write_mcap,
                               resample_hz=resample_hz, progress=Progress(t0, enabled=progress), csv=csv,
                               chunk_samples=chunk_samples,
                               series=SeriesOptions(shocks or ShockSettings(), timeseries_csv, csv_rate_hz))
        except OSError as exc:
            raise _output_error(exc, out, staging) from None
        except BagError as exc:
            if str(staging) not in str(exc):
                raise
            # The bag writer's own refusal (it could not create predictions.mcap): the user's path.
            raise OutputError(str(exc).replace(str(staging), str(out))) from None
        _commit(staging, out)
        return summary
    except BaseException as exc:
        if worker is not None:
            worker.cancel()  # first, so it writes nothing more into the staging directory
        if (out / "summary.json").exists() and not staging.exists():  # came after a complete commit
            exc.add_note(f"the outputs in {out} are complete")
        else:
            _discard(staging, created)
            if not isinstance(exc, NptsRollError):
                exc.add_note(f"nothing was written to {out}")
        raise
    finally:
        if worker is not None:
            worker.close()


#: Name of the staging directory inside the output directory, followed by the writer's pid.
_STAGING_PREFIX = ".partial-"


def _prepare_out_dir(out: Path) -> list[Path]:
    """Check (and create) the output directory; return the directories created, outermost first."""
    if out.exists() and not out.is_dir():
        raise OutputError(f"output directory {out} is a file; choose a directory path")
    if out.is_dir():
        _remove_stale_staging(out)
        if any(out.iterdir()):
            raise OutputError(f"output directory {out} is not empty; choose a new one or delete it")
        return []
    missing = [d for d in (out, *out.parents) if not d.exists()]
    first_existing = next((d for d in out.parents if d.exists()), None)
    if first_existing is not None and not first_existing.is_dir():
        raise OutputError(f"cannot create output directory {out}: {first_existing} is a file, not a directory")
    try:
        out.mkdir(parents=True)
    except OSError as exc:
        raise OutputError(f"cannot create output directory {out}: {exc.strerror or exc}") from None
    return missing[::-1]


def _remove_stale_staging(out: Path) -> None:
    """Remove staging directories left by a run that was killed (SIGKILL) and is gone."""
    for entry in out.glob(f"{_STAGING_PREFIX}*"):
        pid = entry.name[len(_STAGING_PREFIX):]
        if pid.isdigit() and int(pid) != os.getpid() and not _running(int(pid)) and entry.is_dir():
            shutil.rmtree(entry, ignore_errors=True)


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists (kill(2))
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


def _commit(staging: Path, out: Path) -> None:
    """Move the finished outputs into place (same filesystem: each rename is atomic).

    SIGINT and SIGTERM wait until every output is in place, so that the outputs of a run are
    all there or none are; one that came meanwhile is handled right after, on a complete run.
    """
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        for name in OUTPUTS:
            if (staging / name).exists():
                os.rename(staging / name, out / name)
        staging.rmdir()
    except OSError as exc:
        for name in OUTPUTS:  # undo: a half-committed run is no run
            with contextlib.suppress(OSError):
                _remove(out / name)
        raise _output_error(exc, out, staging) from None
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink()


def _discard(staging: Path, created: list[Path]) -> None:
    """Remove what a failed run wrote: the staging directory, then the directories it created.

    A second Ctrl-C waits until this is done, rather than leave half of it.
    """
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        shutil.rmtree(staging, ignore_errors=True)
        for directory in reversed(created):  # innermost first; only if still empty
            with contextlib.suppress(OSError):
                directory.rmdir()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)


def _output_error(exc: OSError, out: Path, staging: Path) -> OutputError:
    """One line naming the path (as the user named it, not the staging name) and the cause."""
    cause = exc.strerror or str(exc)
    if exc.filename:
        name = Path(str(exc.filename))
        with contextlib.suppress(ValueError):
            name = out / name.relative_to(staging)
        return OutputError(f"cannot write {name}: {cause}")
    return OutputError(f"cannot write the outputs into {out}: {cause}")
