"""The offline replay's stages: a recording read, conditioned, run through the model, analysed, written.

:func:`npts_roll.jobs.replay.offline` calls :func:`run_stages` inside its staging directory
(all or nothing); ``run_stages`` calls the five stages in order, each a function here that takes
the run's options (:class:`_Job`) and what the stages before it made, and returns a small frozen
dataclass of its own:

=================  ==============================================================  ================
stage              what it does                                                    returns
=================  ==============================================================  ================
``_read``          the bag (or CSV) read once, floor and body IMUs spilled to      ``SpilledInput``
                   scratch files, what could not be decoded counted
``_condition``     the recording's mounting (/tf_static), the pipeline,            ``_Conditioned``
                   ``--resample``, the record's gravity
``_run_model``     the floor samples through the pipeline in pieces, writing       ``_Modelled``
                   predictions.mcap (and the estimation's messages); gravity check
``_analyse``       whole-record spectra, ISO 2631-1, transmission, time history;   ``_Analysed``
                   the warnings and caveats, said on stderr
``_write_outputs`` psd.csv, report.png, transmission.*, estimation.png,            the summary
                   summary.json last (built by ``_summary``)
=================  ==============================================================  ================

A new output is written in :func:`_write_outputs`, its name added to :data:`OUTPUTS` (the order
the outputs are moved into place); a new stage is one more function and dataclass. The passes
over the record that the stages make, in pieces, are :mod:`npts_roll.jobs.replay_stream`'s.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any
from warnings import catch_warnings, simplefilter

import numpy as np

from ..analysis.iso2631 import FULL_BAND_FS_HZ, ISO_BAND_HZ, MIN_FS_HZ, band_limit_hz
from ..analysis.monitoring import EXPOSURES, Exposure
from ..analysis.motion import MotionMeter
from ..analysis.patient_band import PatientBand
from ..analysis.spectra import Spectrum, adapt_welch
from ..analysis.time_history import ShockSettings
from ..analysis.trip import TripExposure, trip_exposure_limits
from ..core import patient
from ..core.errors import BagError, ParameterError
from ..core.measured import MeasuredChannels, null_unmeasured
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
from .timeseries import CSV_NAME, ReplayTimeSeries

if TYPE_CHECKING:
    from ..analysis.spectra import WelchChoice
    from ..analysis.time_history import ShockEvent
    from ..core.gravity import GravityCheck
    from ..core.pipeline import Pipeline
    from ..core.rate import RateEstimate
    from . import estimation_offline
    from .caveats import Caveat
    from .replay_stream import Analysis, ModelRun
    from .transmission import TransmissionResult

#: A run that is not on a terminal prints progress only after this long, and then at most this often [s].
PROGRESS_QUIET_S = 10.0
#: The node's per-sample outputs, as absolute names in predictions.mcap.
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


#: Outputs in the order they are moved into place; summary.json last marks a complete run.
OUTPUTS = ("predictions.mcap", "psd.csv", "report.png", "transmission.csv", "transmission.png", CSV_NAME,
           "summary.json", "estimation.png")


# --- what the stages pass on (the module docstring has the table) ----------------------------------


@dataclass(frozen=True)
class _Job:
    """What a run was asked for, the same for every stage."""

    bag: str | Path
    out: Path  # the staging directory: every output is written here first
    worker: ReportWorker | None  # draws report.png; None with --no-plot
    t0: float  # time.perf_counter() at the start of the run
    write_mcap: bool
    resample_hz: float | None
    progress: Progress
    chunk_samples: int
    series: SeriesOptions


@dataclass(frozen=True)
class _Conditioned:
    """Stage 2: the run's settings with the recording's mounting, its pipeline and the record's gravity."""

    settings: Settings  # as asked, with the mounting of the recording's /tf_static where it applies
    mounting: dict[str, object]  # summary.json's ``mounting``
    channels: MeasuredChannels  # which model inputs the sensor measures
    pipe: Pipeline
    resample_info: ResampleInfo | None  # with --resample
    n_samples: int  # floor samples handed to the pipeline (the resampled grid with --resample)
    up: np.ndarray | None  # the record's gravity direction in the sensor frame (None: not found)


@dataclass(frozen=True)
class _Modelled:
    """Stage 3: the predictions (in a scratch file), the estimation and the gravity check."""

    model: ModelRun
    estimation: estimation_offline.EstimationResult | None  # with estimation.* settings
    gravity_check: GravityCheck | None
    motion: dict[str, float | None]  # the NPTS's travel (analysis/motion.py), the cost side of a design study


@dataclass(frozen=True)
class _Analysed:
    """Stage 4: the whole-record numbers, the caveats and the warnings (already said on stderr)."""

    stats: PredStats
    rate: RateEstimate
    fs_hz: float  # the rate the analysis runs at: imu_rate_hz, else the stamps' rate
    welch: WelchChoice
    band_limit_hz: float | None  # the ISO 2631-1 band's top (None: no metrics at this rate)
    trip: TripExposure | None
    history: ReplayTimeSeries
    shock_events: list[ShockEvent]
    shock_summary: dict[str, Any]
    result: Analysis
    spectra: dict[str, Spectrum]  # the model's spectra, every one
    shown: dict[str, Spectrum]  # those of measured channels: report.png and psd.csv
    measured: dict[str, Spectrum]  # the body IMUs' spectra
    transmission: TransmissionResult
    exposure: dict[str, dict[str, object] | None]  # summary.json's ``iso2631``, unmeasured nulled
    warnings: list[str]
    caveats: list[Caveat]
    band: PatientBand | None = None  # what the unknown mattress leaves (analysis.patient_band)

    @property
    def record_duration_s(self) -> float:
        """The span of the answered stamps: a bad stamp is no time."""
        assert self.stats.t_min is not None and self.stats.t_max is not None
        return (self.stats.t_max - self.stats.t_min) * 1e-9


@dataclass(frozen=True)
class _Clock:
    """When the stages ended (time.perf_counter()), for summary.json's ``wall_s``."""

    t0: float
    read: float
    model: float
    analysis: float


# --- the stages, in order -------------------------------------------------------------------------


def run_stages(
    bag: str | Path,
    out: Path,
    worker: ReportWorker | None,
    t0: float,
    *,
    topic: str | None,
    settings: Settings,
    write_mcap: bool,
    resample_hz: float | None = None,
    progress: Progress | None = None,
    csv: CsvOptions | None = None,
    chunk_samples: int = CHUNK_SAMPLES,
    series: SeriesOptions | None = None,
) -> dict[str, object]:
    """The stages of a run, in order, into the staging directory ``out``; returns the summary."""
    job = _Job(bag, out, worker, t0, write_mcap=write_mcap, resample_hz=resample_hz,
               progress=progress or Progress(t0, enabled=False), chunk_samples=chunk_samples,
               series=series or SeriesOptions(ShockSettings(), False, None))
    with scratch_dir() as scratch_name:
        scratch = Path(scratch_name)
        spilled = _read(job, scratch, topic=topic, csv=csv)
        try:
            t_read = time.perf_counter()
            conditioned = _condition(job, settings, spilled, scratch)
            modelled = _run_model(job, conditioned, spilled, scratch)
            t_model = time.perf_counter()
            analysed = _analyse(job, conditioned, modelled, spilled)
            clock = _Clock(t0, t_read, t_model, time.perf_counter())
            return _write_outputs(job, spilled, conditioned, modelled, analysed, clock)
        finally:
            spilled.remove()


def _read(job: _Job, scratch: Path, *, topic: str | None, csv: CsvOptions | None) -> SpilledInput:
    """Stage 1: the floor IMU and the body IMUs read in one pass and spilled into ``scratch``."""
    return spill_input(job.bag, scratch, topic=topic, csv=csv)


def _condition(job: _Job, settings: Settings, spilled: SpilledInput, scratch: Path) -> _Conditioned:
    """Stage 2: the mounting (/tf_static, if any), the pipeline, ``--resample`` and the record's gravity."""
    settings, mounting, mounting_note = choose_mounting(settings, spilled.tf_mounting)
    if mounting_note:
        print(f"npts-roll replay: note: {mounting_note}", file=sys.stderr, flush=True)
    channels = MeasuredChannels.from_sensor(spilled.axes, settings.conditioning.sensor_to_sae())
    if spilled.n_accepted == 0:
        raise BagError(f"{job.bag}: topic {spilled.name} has no decodable messages ({spilled.n_rejected} rejected)")
    pipe = settings.make_pipeline()
    resample_info: ResampleInfo | None = None
    if job.resample_hz is not None:
        # In pieces, bodies on the same grid (measured spectra are taken at the floor's rate).
        resample_info = resample_spilled(spilled, scratch, job.resample_hz, chunk_samples=job.chunk_samples)
    n_samples = len(spilled.floor)
    job.progress.stage(f"read {spilled.n_read} messages; running the model on {n_samples} samples")
    # The record's gravity: for levelling (level: auto) before the model, and for the check after it.
    up = record_up(spilled, pipe.conditioning.accel_saturation_m_s2, chunk_samples=job.chunk_samples)
    return _Conditioned(settings, mounting, channels, pipe, resample_info, n_samples, up)


def _run_model(job: _Job, conditioned: _Conditioned, spilled: SpilledInput, scratch: Path) -> _Modelled:
    """Stage 3: the floor samples through the pipeline in pieces, each piece's predictions written as it comes
    (predictions.mcap, the estimation's messages), then the gravity and axis check."""
    settings, pipe, chunk_samples = conditioned.settings, conditioned.pipe, job.chunk_samples
    job.out.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        sink: BagSink | None = None
        if job.write_mcap:
            job.progress.stage(f"writing predictions.mcap while running the model on {conditioned.n_samples} samples")
            # One .mcap file, not a rosbag2 directory: what Foxglove opens and ros2 bag play takes.
            sink = stack.enter_context(write_mcap_file(job.out / "predictions.mcap",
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

        motion = MotionMeter()

        def writer(pred: Predictions) -> int:
            motion.push(pred.state)
            if estimator is not None:
                estimator.push_predictions(pred)  # its messages are counted in estimator.written
            if sink is None:
                return 0
            return write_predictions_chunk(sink, pred, npts_frame=settings.npts_frame_id,
                                           patient_frame=settings.patient_frame_id)

        model = run_model(spilled, pipe, scratch, up_sensor=conditioned.up, write=writer, chunk_samples=chunk_samples)
        estimation = None if estimator is None else estimator.finish()
        if estimator is not None:
            model.written += estimator.written
    # Gravity and axis check (docs/model.md): said once on stderr, kept in summary.json.
    gravity_check = gravity_record_check(spilled, conditioned.up, pipe.conditioning,
                                         vehicle_from_sensor_axes=pipe.vehicle_from_sensor if pipe.level_rpy_rad else None,
                                         chunk_samples=chunk_samples)
    return _Modelled(model, estimation, gravity_check, motion.summary())


def _analyse(job: _Job, conditioned: _Conditioned, modelled: _Modelled, spilled: SpilledInput) -> _Analysed:
    """Stage 4: the whole-record spectra, ISO 2631-1 metrics, transmission and time history, in pieces;
    then the warnings and caveats, said on stderr. The predictions' scratch file is removed after."""
    bag, name, chunk_samples = job.bag, spilled.name, job.chunk_samples
    settings, channels, resample_info = conditioned.settings, conditioned.channels, conditioned.resample_info
    model, gravity_check = modelled.model, modelled.gravity_check
    warnings: list[str] = []
    if gravity_check is not None and not gravity_check.ok:
        warnings.append(gravity_check.message)
    try:
        stats = pred_stats(model.pred, chunk_samples=chunk_samples)
        if stats.n < 2:
            raise BagError(f"{bag}: only {stats.n} usable samples on {name}; nothing to analyse")
        job.progress.stage(f"analysing {stats.n} predictions")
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
            trip, band = (TripExposure(fs_hz), settings.make_band(fs_hz)) if band_limit is not None else (None, None)
            history = _time_series(job.out, stats, fs_hz, band_limit is not None, channels, job.series)
            try:
                result = analyse(model.pred, stats, config, meters, chunk_samples=chunk_samples, trip=trip,
                                 on_piece=[history] if band is None else [history, band])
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
    pipe = conditioned.pipe
    # Every caveat (jobs/caveats.py) is on stderr, on report.png and in summary.json alike.
    found = caveats({"gravity_check": None if gravity_check is None else gravity_check.as_dict(), "iso2631": exposure,
                     "band_limit_hz": band_limit, "fs_hz": fs_hz, "measured_channels": channels.as_dict(),
                     **pipe.counters.as_dict(), "decode_rejected": dict(spilled.rejected), "settings": settings.values})
    # The others are in summary.json's warnings already; these are said on stderr and kept in caveats.
    said = [str(c) for c in found if c.kind not in ("mounting", "gravity", "low_rate")]
    for text in warnings + said:
        print(f"npts-roll replay: warning: {text}", file=sys.stderr, flush=True)
    return _Analysed(stats, rate, fs_hz, choice, band_limit, trip, history, shock_events, shock_summary, result,
                     spectra, shown, measured, transmission, exposure, warnings, found, band)


def _write_outputs(job: _Job, spilled: SpilledInput, conditioned: _Conditioned, modelled: _Modelled,
                   analysed: _Analysed, clock: _Clock) -> dict[str, object]:
    """Stage 5: every output but predictions.mcap (written while the model ran) into ``job.out``,
    the figures drawn aside while the rest is written, summary.json last; returns the summary."""
    bag, name, out, worker = job.bag, spilled.name, job.out, job.worker
    channels, estimation, transmission = conditioned.channels, modelled.estimation, analysed.transmission
    if estimation is not None:
        from . import estimation_offline  # as in _run_model: only with estimation
    files = ["psd.csv", "summary.json"]
    if worker is not None:  # drawn in parallel with the writing below
        job.progress.stage("drawing report.png")
        # The estimation's result in one line of the title; its tracks are estimation.png's.
        est_note = "" if estimation is None else f". {estimation_offline.headline(estimation)}"
        worker.submit(out / "report.png", analysed.shown, analysed.measured,
                      title=_title(bag, name) + _not_measured_note(channels) + est_note,
                      metrics=analysed.exposure, band_limit_hz=analysed.band_limit_hz,
                      band=(analysed.band.summary() or {}) if analysed.band is not None else None,
                      caveats=[str(c) for c in analysed.caveats],
                      history={**analysed.history.plot_data(analysed.shock_events), "measured": {
                          k: channels.measures(k) for k in ("floor_vertical", "patient_vertical")}})
        files.append("report.png")
    if job.series.csv:
        files.append(CSV_NAME)
    if job.write_mcap:
        files.append("predictions.mcap")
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
    _write_psd_csv(out / "psd.csv", analysed.shown, analysed.measured)
    summary = _summary(job, spilled, conditioned, modelled, analysed, files)
    if worker is not None:
        worker.wait()
    if transmission_drawn is not None:
        transmission_drawn()
    t_end = time.perf_counter()
    wall = t_end - clock.t0
    summary["wall_s"] = {"total": wall, "read": clock.read - clock.t0, "model": clock.model - clock.read,
                         "analysis": clock.analysis - clock.model, "write_predictions": t_write - clock.analysis,
                         "report": t_end - t_write}
    summary["real_time_factor"] = analysed.record_duration_s / wall if wall > 0 else None
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    job.progress.done()
    return summary


def _summary(job: _Job, spilled: SpilledInput, conditioned: _Conditioned, modelled: _Modelled,
             analysed: _Analysed, files: list[str]) -> dict[str, object]:
    """summary.json but its timings: what every stage made of the run, checked that no message is lost."""
    settings, channels, pipe, resample_info = (conditioned.settings, conditioned.channels, conditioned.pipe,
                                               conditioned.resample_info)
    trip, history, result, band_limit = analysed.trip, analysed.history, analysed.result, analysed.band_limit_hz
    gravity_check, estimation = modelled.gravity_check, modelled.estimation
    counters = pipe.counters.as_dict()
    summary: dict[str, object] = {
        "bag": str(job.bag),
        "topic": spilled.name,
        "messages_read": spilled.n_read,
        "decode_rejected": dict(spilled.rejected),
        "samples": conditioned.n_samples,
        "accepted": modelled.model.accepted,
        "answered": counters["answered"],
        "rejected": counters["rejected"],
        "resets": counters["resets"],
        "outputs_written": modelled.model.written,
        "fs_hz": analysed.fs_hz,
        "rate": analysed.rate.as_dict(),
        "resample": resample_info.as_dict() if resample_info is not None else None,
        "record_duration_s": analysed.record_duration_s,
        "psd_peak_hz": {k: s.peak_hz() for k, s in analysed.spectra.items()},
        "measured_psd_peak_hz": {k: s.peak_hz() for k, s in analysed.measured.items()},
        "psd_max_frequency_hz": float(next(iter(analysed.spectra.values())).freq_hz[-1]),
        "iso2631": analysed.exposure,
        # A(8), the EU zone, the total value, the transmission (docs/iso2631.md): as the node's trips.
        "exposure_limits": trip_exposure_limits(trip, channels.measures) if trip is not None else None,
        "band_limit_hz": band_limit,
        "iso_band_hz": [ISO_BAND_HZ[0], band_limit] if band_limit is not None else None,
        # Mean removed: gravity, mounting offsets and a mean patient load are not vibration.
        "floor_vertical_rms_m_s2": result.rms_m_s2["floor_vertical_m_s2"],
        "patient_vertical_rms_m_s2": result.rms_m_s2["patient_vertical_m_s2"],
        "patient_lateral_rms_m_s2": result.rms_m_s2["patient_lateral_m_s2"],
        "welch": analysed.welch.as_dict(),
        # Peaks of the patient's vertical acceleration over a threshold (analysis/time_history.py).
        "shock_events": {"patient_vertical": analysed.shock_summary},
        "timeseries_csv": None if not job.series.csv else {
            "rows": history.csv_rows, "every_nth_prediction": history.every, "rate_hz": analysed.fs_hz / history.every},
        "warnings": analysed.warnings,
        "caveats": [{"kind": c.kind, "text": c.text} for c in analysed.caveats],
        "mounting": conditioned.mounting,
        "files": files,
        "model": settings.params.to_dict(), "patient": patient.info(settings.values),  # whose numbers these are
        "patient_band": analysed.band.summary() if analysed.band is not None else None,
        # Every parameter of the run under the node's names: a params file as it stands.
        "settings": flat_values(settings),
        "gravity_check": None if gravity_check is None else {
            **gravity_check.as_dict(), "level": pipe.conditioning.level, "level_note": pipe.level_note,
            "levelled_rpy_rad": pipe.level_rpy_rad},
    }
    if estimation is not None:
        summary["estimation"] = estimation.summary()
    summary["transmission"] = analysed.transmission.summary
    summary["npts_motion"] = modelled.motion
    null_unmeasured(summary, channels)
    # Nothing is lost: every message read was decoded or counted as not decodable, and every sample
    # handed to the pipeline (the decoded ones, or the resampled grid) was answered or rejected.
    pipeline_in = resample_info.samples_out if resample_info is not None else spilled.n_accepted
    accounted = int(counters["answered"]) + sum(pipe.counters.rejected.values())  # type: ignore[call-overload]
    summary["unaccounted"] = (spilled.n_read - spilled.n_accepted - spilled.n_rejected) + (pipeline_in - accounted)
    if summary["unaccounted"] != 0:
        raise RuntimeError(f"{summary['unaccounted']} messages of {job.bag} are unaccounted for: this is a bug")
    return summary


@dataclass(frozen=True)
class SeriesOptions:
    """The time history's and timeseries.csv's options of a run."""

    shocks: ShockSettings
    csv: bool
    csv_rate_hz: float | None


def _time_series(out: Path, stats: PredStats, fs_hz: float, metered: bool, channels: MeasuredChannels,
                 options: SeriesOptions) -> ReplayTimeSeries:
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


class Progress:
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


