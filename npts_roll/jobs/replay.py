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

Below 200 Hz the ISO 2631-1 metrics are band-limited (0.4 fs) and one warning on stderr says so;
progress goes to stderr on a terminal, or after :data:`PROGRESS_QUIET_S` otherwise.

Live (the default) publishes the bag's messages as ``ros2 bag play`` would: raw CDR, timed by the
recorded receive times, for a running ``roll_node`` to answer (see :mod:`npts_roll.ros.player`).
Nothing is lost: every message read is either answered or counted as rejected, by cause.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING
from warnings import catch_warnings, simplefilter

import numpy as np

from ..analysis.iso2631 import FULL_BAND_FS_HZ, ISO_BAND_HZ, MIN_FS_HZ, band_limit_hz
from ..analysis.monitoring import EXPOSURES, Exposure
from ..analysis.motion import MotionMeter
from ..analysis.spectra import Spectrum, adapt_welch
from ..analysis.time_history import ShockSettings
from ..analysis.trip import TripExposure, trip_exposure_limits
from ..core.conditioning import ConditioningConfig
from ..core.errors import BagError, NptsRollError, OutputError, ParameterError
from ..core.integrate import IntegratorConfig
from ..core.measured import MeasuredChannels, null_unmeasured
from ..core.params import RollParams
from ..core.pipeline import Predictions
from ..io import topics
from ..io.bags import BagSink, write_mcap_file
from ..io.cdr import pack_accel_stamped, pack_joint_state
from ..io.csvio import CsvOptions
from ..io.resample import ResampleInfo
from . import transmission as transmission_job
from .caveats import caveats
from .mounting import choose_mounting
from .replay_stream import (
    CHUNK_SAMPLES,
    PRED_SERIES,
    PredStats,
    SpilledInput,
    analyse,
    body_spectra,
    pred_rate,
    pred_stats,
    record_up,
    resample_spilled,
    run_model,
    scratch_dir,
    spill_input,
)
from .replay_stream import NPTS_TOPIC as NPTS_TOPIC
from .replay_stream import PATIENT_TOPIC as PATIENT_TOPIC
from .replay_stream import gravity_check as gravity_record_check
from .report import ReportWorker
from .settings import Settings, flat_values
from .timeseries import CSV_NAME, DEFAULT_CSV_RATE_HZ, ReplayTimeSeries

if TYPE_CHECKING:
    from . import estimation_offline

#: The node's per-sample outputs, as absolute names in predictions.mcap.
#: A run that is not on a terminal prints progress only after this long, and then at most this often [s].
PROGRESS_QUIET_S = 10.0
OUTPUT_TOPICS = {f"/{name}": topics.TYPES[name] for name in (topics.NPTS_ACCEL, topics.PATIENT_ACCEL, topics.NPTS_STATE)}


def write_predictions_chunk(
    sink: BagSink, pred: Predictions, *, npts_frame: str = topics.NPTS_FRAME, patient_frame: str = topics.PATIENT_FRAME
) -> int:
    """The node's per-sample outputs for one piece of predictions into an open bag; returns messages written."""
    n = len(pred)
    if n == 0:
        return 0
    zeros = np.zeros(n)
    npts_lin = np.column_stack([zeros, pred.npts_lateral_m_s2, pred.npts_vertical_m_s2])
    npts_ang = np.column_stack([pred.npts_roll_acc_rad_s2, zeros, zeros])
    pat_lin = np.column_stack([zeros, pred.patient_lateral_m_s2, pred.patient_vertical_m_s2])
    # Packed encoders: one buffer per topic, no Python object per message.
    sink.write_raw_batch("/npts/accel", pred.stamp_ns,
                         pack_accel_stamped(pred.stamp_ns, npts_frame, npts_lin, npts_ang))
    sink.write_raw_batch("/patient/accel", pred.stamp_ns,
                         pack_accel_stamped(pred.stamp_ns, patient_frame, pat_lin, np.zeros((n, 3))))
    sink.write_raw_batch("/npts/state", pred.stamp_ns,
                         pack_joint_state(pred.stamp_ns, npts_frame, list(topics.STATE_JOINTS),
                                          pred.state[:, :3], pred.state[:, 3:]))
    return 3 * n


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
            summary = _offline(bag, staging, worker, t0, topic=topic, settings=settings, write_mcap=write_mcap,
                               resample_hz=resample_hz, progress=_Progress(t0, enabled=progress), csv=csv,
                               chunk_samples=chunk_samples,
                               series=_SeriesOptions(shocks or ShockSettings(), timeseries_csv, csv_rate_hz))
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
#: Outputs in the order they are moved into place; summary.json last marks a complete run.
_OUTPUTS = ("predictions.mcap", "psd.csv", "report.png", "transmission.csv", "transmission.png", CSV_NAME,
            "summary.json", "estimation.png")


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
        for name in _OUTPUTS:
            if (staging / name).exists():
                os.rename(staging / name, out / name)
        staging.rmdir()
    except OSError as exc:
        for name in _OUTPUTS:  # undo: a half-committed run is no run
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


def _offline(
    bag: str | Path,
    out: Path,
    worker: ReportWorker | None,
    t0: float,
    *,
    topic: str | None,
    settings: Settings,
    write_mcap: bool,
    resample_hz: float | None = None,
    progress: _Progress | None = None,
    csv: CsvOptions | None = None,
    chunk_samples: int = CHUNK_SAMPLES,
    series: _SeriesOptions | None = None,
) -> dict[str, object]:
    progress = progress or _Progress(t0, enabled=False)
    with scratch_dir() as scratch_name:
        scratch = Path(scratch_name)
        spilled = spill_input(bag, scratch, topic=topic, csv=csv)
        try:
            return _offline_spilled(bag, out, worker, t0, spilled, scratch,
                                    settings=settings, write_mcap=write_mcap, resample_hz=resample_hz,
                                    progress=progress, chunk_samples=chunk_samples,
                                    series=series or _SeriesOptions(ShockSettings(), False, None))
        finally:
            spilled.remove()


def _offline_spilled(
    bag: str | Path,
    out: Path,
    worker: ReportWorker | None,
    t0: float,
    spilled: SpilledInput,
    scratch: Path,
    *,
    settings: Settings,
    write_mcap: bool,
    resample_hz: float | None,
    progress: _Progress,
    chunk_samples: int,
    series: _SeriesOptions,
) -> dict[str, object]:
    name = spilled.name
    settings, mounting, mounting_note = choose_mounting(settings, spilled.tf_mounting)  # /tf_static, if any
    if mounting_note:
        print(f"npts-roll replay: note: {mounting_note}", file=sys.stderr, flush=True)
    channels = MeasuredChannels.from_sensor(spilled.axes, settings.conditioning.sensor_to_sae())
    t_read = time.perf_counter()
    if spilled.n_accepted == 0:
        raise BagError(f"{bag}: topic {name} has no decodable messages ({spilled.n_rejected} rejected)")
    pipe = settings.make_pipeline()
    resample_info: ResampleInfo | None = None
    if resample_hz is not None:
        # In pieces, bodies on the same grid (measured spectra are taken at the floor's rate).
        resample_info = resample_spilled(spilled, scratch, resample_hz, chunk_samples=chunk_samples)
    n_samples = len(spilled.floor)
    progress.stage(f"read {spilled.n_read} messages; running the model on {n_samples} samples")
    # The record's gravity: for levelling (level: auto) before the model, and for the check after it.
    up = record_up(spilled, pipe.conditioning.accel_saturation_m_s2, chunk_samples=chunk_samples)
    out.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        sink: BagSink | None = None
        if write_mcap:
            progress.stage(f"writing predictions.mcap while running the model on {n_samples} samples")
            # One .mcap file, not a rosbag2 directory: what Foxglove opens and ros2 bag play takes.
            sink = stack.enter_context(write_mcap_file(out / "predictions.mcap",
                                                       custom_data={"npts_roll.offline_replay": "true"}))
            for out_topic, msgtype in OUTPUT_TOPICS.items():
                sink.add_topic(out_topic, msgtype)

        estimator: estimation_offline.OfflineEstimation | None = None
        if settings.estimation is not None:
            # Each piece of predictions pulls the measured IMUs' samples up to its stamps and
            # writes its estimates as they come (estimation_offline: memory bounded like the model's).
            from . import estimation_offline  # only with estimation: its import is not free

            estimator = estimation_offline.OfflineEstimation(settings, sink=sink, npts_frame=settings.npts_frame_id,
                                                             patient_frame=settings.patient_frame_id)
            for site, topic in estimator.settings.topics.items():
                spill = spilled.bodies[estimation_offline.measured_topic(settings, topic, spilled.bodies)]
                estimator.attach_measured(site, ((rec["t"], rec["acc"], rec["gyro"])
                                                 for rec in spill.chunks(chunk_samples)))

        motion = MotionMeter()  # the NPTS's travel, the cost side of a design study

        def writer(pred: Predictions) -> int:
            motion.push(pred.state)
            if estimator is not None:
                estimator.push_predictions(pred)  # its messages are counted in estimator.written
            if sink is None:
                return 0
            return write_predictions_chunk(sink, pred, npts_frame=settings.npts_frame_id,
                                           patient_frame=settings.patient_frame_id)

        model = run_model(spilled, pipe, scratch, up_sensor=up, write=writer, chunk_samples=chunk_samples)
        estimation = None if estimator is None else estimator.finish()
        if estimator is not None:
            model.written += estimator.written
    # Gravity and axis check (docs/model.md): said once on stderr, kept in summary.json.
    gravity_check = gravity_record_check(spilled, up, pipe.conditioning,
                                         vehicle_from_sensor_axes=pipe.vehicle_from_sensor if pipe.level_rpy_rad else None,
                                         chunk_samples=chunk_samples)
    warnings: list[str] = []
    if gravity_check is not None and not gravity_check.ok:
        warnings.append(gravity_check.message)
    t_model = time.perf_counter()
    try:
        stats = pred_stats(model.pred, chunk_samples=chunk_samples)
        if stats.n < 2:
            raise BagError(f"{bag}: only {stats.n} usable samples on {name}; nothing to analyse")
        progress.stage(f"analysing {stats.n} predictions")
        if not stats.increasing:  # checked, not left to the rate estimate's generic error
            raise BagError(f"{bag}: the stamps on {name} never increase; no sampling rate to analyse at")
        rate = pred_rate(model.pred, chunk_samples=chunk_samples)
        # The node's rule: imu_rate_hz when set, else the rate of the stamps.
        fs_hz = settings.imu_rate_hz or rate.rate_hz
        try:
            choice = adapt_welch(settings.welch_at(fs_hz), stats.n)
        except ParameterError as exc:
            raise BagError(f"{bag}: {exc}") from exc
        config = choice.config
        # Resampling up adds no bandwidth: the band the sensor measured is what the metrics cover.
        sensor_fs_hz = resample_info.input_rate_hz if resample_info is not None else fs_hz
        with contextlib.ExitStack() as quiet:
            if not channels.complete:
                # Channels not measured are zeros; numpy's arithmetic warnings on them (0/0, log of 0)
                # would describe numbers that are nulled below. Only those are silenced.
                quiet.enter_context(catch_warnings())
                simplefilter("ignore", RuntimeWarning)
                quiet.enter_context(np.errstate(all="ignore"))
            band_limit = _band_limit(fs_hz, sensor_fs_hz)
            meters = Exposure(fs_hz, exposure_duration_s=settings.exposure_duration_s) if band_limit is not None else None
            trip = TripExposure(fs_hz) if band_limit is not None else None
            history = _time_series(out, stats, fs_hz, band_limit is not None, channels, series)
            try:
                result = analyse(model.pred, stats, config, meters, chunk_samples=chunk_samples, trip=trip,
                                 on_piece=[history])
            finally:
                history.close()
            shock_events, shock_summary = history.finish()
            spectra = result.spectra
            measured = body_spectra(spilled.bodies, config, chunk_samples=chunk_samples) if spilled.bodies else {}
            # Measured H1 and coherence where a body IMU is recorded (jobs/transmission.py).
            transmission = transmission_job.measured_transmission(
                model.pred, spilled.bodies, config, settings.params, floor_mean_m_s2=stats.mean("floor_vertical_m_s2"),
                floor_measured=channels.measures("floor_vertical"), chunk_samples=chunk_samples,
                floor_conditioning=settings.conditioning,
                body_conditioning=None if settings.estimation is None else settings.estimation.conditioning,
                stamp_offset_s=None if settings.estimation is None else settings.estimation.config.stamp_offset_s)
            exposure = _exposure_rows(meters, band_limit)
    finally:
        model.pred.remove()
    null_unmeasured({"iso2631": exposure}, channels)  # before the report sees them
    shown = {k: v for k, v in spectra.items() if channels.measures(k)}  # report and psd.csv
    if band_limit is None:
        warnings.append(f"no ISO 2631-1 metrics: the record is at {fs_hz:.4g} Hz, below the {MIN_FS_HZ:g} Hz minimum")
    elif band_limit < ISO_BAND_HZ[1]:
        warnings.append(
            f"ISO 2631-1 metrics cover {ISO_BAND_HZ[0]:g}-{band_limit:.3g} Hz only, not {ISO_BAND_HZ[0]:g}-"
            f"{ISO_BAND_HZ[1]:g} Hz: the IMU records at {sensor_fs_hz:.4g} Hz (the whole band needs "
            f"{FULL_BAND_FS_HZ:g} Hz); compare them only with metrics over the same band"
        )
    # Every caveat (jobs/caveats.py) is on stderr, on report.png and in summary.json alike.
    found = caveats({"gravity_check": None if gravity_check is None else gravity_check.as_dict(), "iso2631": exposure,
                     "band_limit_hz": band_limit, "fs_hz": fs_hz, "measured_channels": channels.as_dict(),
                     **pipe.counters.as_dict(), "decode_rejected": dict(spilled.rejected)})
    # The others are in summary.json's warnings already; these are said on stderr and kept in caveats.
    said = [str(c) for c in found if c.kind not in ("mounting", "gravity", "low_rate")]
    for text in warnings + said:
        print(f"npts-roll replay: warning: {text}", file=sys.stderr, flush=True)
    t_analysis = time.perf_counter()
    files = ["psd.csv", "summary.json"]
    if worker is not None:  # drawn in parallel with the writing below
        progress.stage("drawing report.png")
        # The estimation's result in one line of the title; its tracks are estimation.png's.
        est_note = "" if estimation is None else f". {estimation_offline.headline(estimation)}"
        worker.submit(out / "report.png", shown, measured, title=_title(bag, name) + _not_measured_note(channels) + est_note,
                      metrics=exposure, band_limit_hz=band_limit, caveats=[str(c) for c in found],
                      history={**history.plot_data(shock_events), "measured": {
                          k: channels.measures(k) for k in ("floor_vertical", "patient_vertical")}})
        files.append("report.png")
    if series.csv:
        files.append(CSV_NAME)
    if write_mcap:
        files.append("predictions.mcap")
    written = model.written
    if estimation is not None:
        estimation_offline.plot_tracks(out / "estimation.png", estimation, title=f"{Path(bag).name}: estimation")
        files.append("estimation.png")
    transmission_drawn = None
    if transmission.measured:
        transmission_job.write_csv(out / "transmission.csv", transmission)
        files.append("transmission.csv")
        if worker is not None:  # as report.png: drawn aside, and only when figures are asked for
            transmission_drawn = transmission_job.plot_aside(out / "transmission.png", transmission,
                                                             title=f"{_title(bag, name)}: transmission",
                                                             in_process=worker.pid is None)
            files.append("transmission.png")
    t_write = time.perf_counter()
    _write_psd_csv(out / "psd.csv", shown, measured)
    counters = pipe.counters.as_dict()
    read_rejections = dict(spilled.rejected)
    assert stats.t_min is not None and stats.t_max is not None
    duration_s = (stats.t_max - stats.t_min) * 1e-9  # answered only: a bad stamp is no time
    summary: dict[str, object] = {
        "bag": str(bag),
        "topic": name,
        "messages_read": spilled.n_read,
        "decode_rejected": read_rejections,
        "samples": n_samples,
        "accepted": model.accepted,
        "answered": counters["answered"],
        "rejected": counters["rejected"],
        "resets": counters["resets"],
        "outputs_written": written,
        "fs_hz": fs_hz,
        "rate": rate.as_dict(),
        "resample": resample_info.as_dict() if resample_info is not None else None,
        "record_duration_s": duration_s,
        "psd_peak_hz": {k: s.peak_hz() for k, s in spectra.items()},
        "measured_psd_peak_hz": {k: s.peak_hz() for k, s in measured.items()},
        "psd_max_frequency_hz": float(next(iter(spectra.values())).freq_hz[-1]),
        "iso2631": exposure,
        # A(8), the EU zone, the total value, the transmission (docs/iso2631.md): as the node's trips.
        "exposure_limits": trip_exposure_limits(trip, channels.measures) if trip is not None else None,
        "band_limit_hz": band_limit,
        "iso_band_hz": [ISO_BAND_HZ[0], band_limit] if band_limit is not None else None,
        # Mean removed: gravity, mounting offsets and a mean patient load are not vibration.
        "floor_vertical_rms_m_s2": result.rms_m_s2["floor_vertical_m_s2"],
        "patient_vertical_rms_m_s2": result.rms_m_s2["patient_vertical_m_s2"],
        "patient_lateral_rms_m_s2": result.rms_m_s2["patient_lateral_m_s2"],
        "welch": choice.as_dict(),
        # Peaks of the patient's vertical acceleration over a threshold (analysis/time_history.py).
        "shock_events": {"patient_vertical": shock_summary},
        "timeseries_csv": None if not series.csv else {
            "rows": history.csv_rows, "every_nth_prediction": history.every, "rate_hz": fs_hz / history.every},
        "warnings": warnings,
        "caveats": [{"kind": c.kind, "text": c.text} for c in found],
        "mounting": mounting,
        "files": files,
        "model": settings.params.to_dict(),
        # Every parameter of the run under the node's names: a params file as it stands.
        "settings": flat_values(settings),
        "gravity_check": None if gravity_check is None else {
            **gravity_check.as_dict(), "level": pipe.conditioning.level, "level_note": pipe.level_note,
            "levelled_rpy_rad": pipe.level_rpy_rad},
    }
    if estimation is not None:
        summary["estimation"] = estimation.summary()
    summary["transmission"] = transmission.summary
    summary["npts_motion"] = motion.summary()
    null_unmeasured(summary, channels)
    # Nothing is lost: every message read was decoded or counted as not decodable, and every sample
    # handed to the pipeline (the decoded ones, or the resampled grid) was answered or rejected.
    pipeline_in = resample_info.samples_out if resample_info is not None else spilled.n_accepted
    accounted = int(counters["answered"]) + sum(pipe.counters.rejected.values())  # type: ignore[call-overload]
    summary["unaccounted"] = (spilled.n_read - spilled.n_accepted - spilled.n_rejected) + (pipeline_in - accounted)
    if summary["unaccounted"] != 0:
        raise RuntimeError(f"{summary['unaccounted']} messages of {bag} are unaccounted for: this is a bug")
    if worker is not None:
        worker.wait()
    if transmission_drawn is not None:
        transmission_drawn()
    t_end = time.perf_counter()
    wall = t_end - t0
    summary["wall_s"] = {"total": wall, "read": t_read - t0, "model": t_model - t_read, "analysis": t_analysis - t_model,
                         "write_predictions": t_write - t_analysis, "report": t_end - t_write}
    summary["real_time_factor"] = duration_s / wall if wall > 0 else None
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    progress.done()
    return summary


@dataclass(frozen=True)
class _SeriesOptions:
    """The time history's and timeseries.csv's options of a run."""

    shocks: ShockSettings
    csv: bool
    csv_rate_hz: float | None


def _time_series(out: Path, stats: PredStats, fs_hz: float, metered: bool, channels: MeasuredChannels,
                 options: _SeriesOptions) -> ReplayTimeSeries:
    """The analysis pass's time-history hook (and timeseries.csv's writer, when asked for)."""
    assert stats.t_min is not None
    return ReplayTimeSeries(origin_ns=stats.t_min, fs_hz=fs_hz, metered=metered,
                            means={n: stats.mean(n) for n in PRED_SERIES}, channels=channels, shocks=options.shocks,
                            csv_path=out / CSV_NAME if options.csv else None, csv_rate_hz=options.csv_rate_hz)


def _band_limit(fs_hz: float, sensor_fs_hz: float) -> float | None:
    """The band the ISO 2631-1 metrics cover: the narrower of the model rate's and the sensor's (None below MIN_FS_HZ)."""
    try:
        return min(band_limit_hz(fs_hz), band_limit_hz(sensor_fs_hz))
    except ParameterError:
        return None


def _exposure_rows(exposure: Exposure | None, band_hz: float | None) -> dict[str, dict[str, object] | None]:
    """ISO 2631-1 metrics per axis, on the node's own path (:class:`~npts_roll.analysis.monitoring.Exposure`)."""
    if exposure is None or band_hz is None:
        return dict.fromkeys(EXPOSURES)
    out: dict[str, dict[str, object] | None] = {}
    for name, metrics in exposure.metrics().items():
        if metrics is None:
            out[name] = None
            continue
        row = asdict(metrics)
        row["band_limit_hz"] = band_hz
        row["full_band"] = band_hz >= ISO_BAND_HZ[1]
        out[name] = row
    return out


class _Progress:
    """Stage lines on stderr: as they come on a terminal, else only once a run has gone on for a while.

    A test or a pipe gets nothing for a run shorter than :data:`PROGRESS_QUIET_S`, and then at most
    one line per :data:`PROGRESS_QUIET_S`; a terminal gets every stage.
    """

    def __init__(self, t0: float, *, enabled: bool = True) -> None:
        self._t0 = t0
        self._tty = enabled and sys.stderr.isatty()
        self._enabled = enabled
        self._last = t0
        self._shown = False

    def stage(self, text: str) -> None:
        if not self._enabled:
            return
        now = time.perf_counter()
        if self._tty or (now - self._t0 >= PROGRESS_QUIET_S and now - self._last >= PROGRESS_QUIET_S):
            print(f"npts-roll replay: [{now - self._t0:6.1f} s] {text}", file=sys.stderr, flush=True)
            self._last = now
            self._shown = True

    def done(self) -> None:
        if self._shown:
            print(f"npts-roll replay: [{time.perf_counter() - self._t0:6.1f} s] done", file=sys.stderr, flush=True)


def _title(bag: str | Path, name: str) -> str:
    """``drive.mcap: /imu``; a CSV recording's name only once (its "topic" is its name)."""
    return name if name == Path(bag).name else f"{Path(bag).name}: {name}"


def _not_measured_note(channels: MeasuredChannels) -> str:
    missing = channels.not_measured()
    return f" (not measured: {', '.join(missing)})" if missing else ""


def psd_csv_column(key: str, units: str, *, measured: bool = False) -> str:
    """The psd.csv column of spectrum ``key`` in ``units``, e.g. ``patient_vertical_(m/s^2)^2/Hz``."""
    return f"{'measured_' if measured else ''}{key}_{units}"


def read_psd_csv(path: Path) -> dict[str, np.ndarray]:
    """psd.csv as its columns (``frequency_hz`` and :func:`psd_csv_column` names) -> values."""
    with path.open() as fh:
        header = fh.readline().strip().split(",")
        data = np.loadtxt(fh, delimiter=",", ndmin=2)
    return {name: data[:, i] for i, name in enumerate(header)}


def _write_psd_csv(path: Path, spectra: dict[str, Spectrum], measured: dict[str, Spectrum]) -> None:
    first = next(iter(spectra.values()))
    columns = {"frequency_hz": first.freq_hz}
    for k, s in spectra.items():
        columns[psd_csv_column(k, s.units)] = s.psd
    for k, s in measured.items():
        columns[psd_csv_column(k, s.units, measured=True)] = s.psd
    header = ",".join(columns)
    np.savetxt(path, np.column_stack(list(columns.values())), delimiter=",", header=header, comments="", fmt="%.8g")


# --- command line --------------------------------------------------------------------------------
