"""``npts-roll replay BAG``: road tests through the model, live over topics or offline.

Offline (``--offline --out DIR``) runs the same :class:`~npts_roll.pipeline.Pipeline` as the node,
in-process, deterministically and as fast as the machine allows, and writes:

* ``DIR/predictions.mcap``: the node's per-sample output topics (``/npts/accel``,
  ``/patient/accel``, ``/npts/state``), stamped with the input stamps;
* ``DIR/psd.csv``: whole-record Welch PSDs (the paper's settings) of NPTS vertical, NPTS roll,
  patient vertical and floor vertical, plus the measured ones when the bag has body IMUs;
* ``DIR/summary.json``: messages read, accepted, rejected by cause, outputs written, wall time
  and real-time factor, PSD peak frequencies and ISO 2631-1 metrics;
* ``DIR/report.png``: the PSDs like the paper's Fig. 5, measured spectra overlaid.

Live (the default) publishes the bag's messages as ``ros2 bag play`` would: raw CDR, timed by the
recorded receive times, for a running ``roll_node`` to answer (see :mod:`npts_roll.player`).
Nothing is lost: every message read is either answered or counted as rejected, by cause.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from . import topics
from .bags import BagSource, find_imu_topic, open_bag, read_imu, write_bag
from .cdr import ImuBatch, encode_accel_stamped_batch, encode_joint_state_batch
from .conditioning import ACCEPTED, ConditioningConfig
from .errors import BagError, NptsRollError, OutputError
from .identify import body_spectra
from .integrate import IntegratorConfig
from .iso2631 import ExposureMeter
from .monitoring import EXPOSURES, prediction_spectra
from .params import RollParams
from .pipeline import Pipeline, Predictions
from .report import ReportWorker
from .spectra import Spectrum, WelchConfig

NPTS_TOPIC = "/npts/imu"
PATIENT_TOPIC = "/patient/imu"
#: The node's per-sample outputs, as absolute names in predictions.mcap.
OUTPUT_TOPICS = {f"/{name}": topics.TYPES[name] for name in (topics.NPTS_ACCEL, topics.PATIENT_ACCEL, topics.NPTS_STATE)}


def write_predictions(
    path: Path, pred: Predictions, *, npts_frame: str = topics.NPTS_FRAME, patient_frame: str = topics.PATIENT_FRAME
) -> int:
    """The node's per-sample outputs for ``pred`` into an mcap bag; returns messages written."""
    n = len(pred)
    zeros = np.zeros(n)
    npts_lin = np.column_stack([zeros, pred.npts_lateral_m_s2, pred.npts_vertical_m_s2])
    npts_ang = np.column_stack([pred.npts_roll_acc_rad_s2, zeros, zeros])
    pat_lin = np.column_stack([zeros, pred.patient_lateral_m_s2, pred.patient_vertical_m_s2])
    with write_bag(path, storage="mcap", custom_data={"npts_roll.offline_replay": "true"}) as sink:
        for topic, msgtype in OUTPUT_TOPICS.items():
            sink.add_topic(topic, msgtype)
        sink.write_raw_batch("/npts/accel", pred.stamp_ns,
                             encode_accel_stamped_batch(pred.stamp_ns, npts_frame, npts_lin, npts_ang))
        sink.write_raw_batch("/patient/accel", pred.stamp_ns,
                             encode_accel_stamped_batch(pred.stamp_ns, patient_frame, pat_lin, np.zeros((n, 3))))
        sink.write_raw_batch("/npts/state", pred.stamp_ns,
                             encode_joint_state_batch(pred.stamp_ns, npts_frame, list(topics.STATE_JOINTS),
                                                      pred.state[:, :3], pred.state[:, 3:]))
    return 3 * n


def _exposure(pred: Predictions, fs_hz: float) -> dict[str, dict[str, object]]:
    out: dict[str, dict[str, object]] = {}
    for name, (attr, weighting) in EXPOSURES.items():
        meter = ExposureMeter(fs_hz, weighting)
        meter.push(getattr(pred, attr))
        metrics = meter.metrics
        out[name] = asdict(metrics) if metrics is not None else {}
    return out


def offline(
    bag: str | Path,
    out_dir: str | Path,
    *,
    topic: str | None = None,
    params: RollParams | None = None,
    integrator: IntegratorConfig | None = None,
    conditioning: ConditioningConfig | None = None,
    write_mcap: bool = True,
    plot: bool = True,
) -> dict[str, object]:
    """Run a bag through the pipeline; write the outputs into ``out_dir``; return the summary.

    All or nothing: the outputs are written into a staging directory inside ``out_dir``
    (``.partial-<pid>``) and moved to their names only once every one of them is complete,
    ``summary.json`` last. A run that fails or is interrupted (KeyboardInterrupt, or the CLI's
    SIGTERM) removes what it wrote, and ``out_dir`` itself if the run created it, then re-raises:
    no half-written bag, no report.png left to block a rerun. (The run is one batch, so an
    interrupted run has no partial result worth keeping.) Only a SIGKILL can leave a staging
    directory behind; the next run into the same directory removes it once its process is gone.

    ``out_dir`` may be missing or an empty directory. An output that cannot be written (the path
    or a parent is a file, the filesystem is read-only or full, permission denied) raises
    :class:`~npts_roll.errors.OutputError`, one line naming the path and the cause.
    """
    t0 = time.perf_counter()
    out = Path(out_dir)
    created = _prepare_out_dir(out)
    staging = out / f"{_STAGING_PREFIX}{os.getpid()}"
    worker: ReportWorker | None = None
    try:
        try:
            staging.mkdir()
        except OSError as exc:
            raise _output_error(exc, out, staging) from None
        worker = ReportWorker().start() if plot else None
        try:
            summary = _offline(bag, staging, worker, t0, topic=topic, params=params, integrator=integrator,
                               conditioning=conditioning, write_mcap=write_mcap)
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
_OUTPUTS = ("predictions.mcap", "psd.csv", "report.png", "summary.json")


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
    params: RollParams | None,
    integrator: IntegratorConfig | None,
    conditioning: ConditioningConfig | None,
    write_mcap: bool,
) -> dict[str, object]:
    with open_bag(bag) as source:
        name = find_imu_topic(source, topic)
        floor = read_imu(source, name)
        bodies = _read_bodies(source, exclude=name)
    t_read = time.perf_counter()
    if floor.n_accepted == 0:
        raise BagError(f"{bag}: topic {name} has no decodable messages ({floor.n_rejected} rejected)")
    pipe = Pipeline(params, integrator=integrator, conditioning=conditioning)
    imu = floor.imu
    status, pred = pipe.push_batch(imu.stamp_ns, imu.linear_acceleration, imu.angular_velocity, imu.orientation)
    t_model = time.perf_counter()
    if len(pred) < 2:
        raise BagError(f"{bag}: only {len(pred)} usable samples on {name}; nothing to analyse")
    steps = np.diff(pred.stamp_ns)
    if not np.any(steps > 0):  # checked, not left to a median of nothing (a RuntimeWarning and a NaN rate)
        raise BagError(f"{bag}: the stamps on {name} never increase; no sampling rate to analyse at")
    fs_hz = 1e9 / float(np.median(steps[steps > 0]))
    config = WelchConfig.matlab(fs_hz)
    if len(pred) < config.nperseg:
        raise BagError(f"{bag}: {len(pred)} samples are fewer than one {config.nperseg}-point Welch segment")
    spectra = prediction_spectra(pred, config)
    measured = body_spectra(bodies.get(NPTS_TOPIC), bodies.get(PATIENT_TOPIC), config) if bodies else {}
    exposure = _exposure(pred, fs_hz)
    t_analysis = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    if worker is not None:  # drawn in parallel with the writing below
        worker.submit(out / "report.png", spectra, measured, title=f"{Path(bag).name}: {name}")
    written = write_predictions(out / "predictions.mcap", pred) if write_mcap else 0
    t_write = time.perf_counter()
    _write_psd_csv(out / "psd.csv", spectra, measured)
    counters = pipe.counters.as_dict()
    read_rejections = floor.rejected_by_reason()
    duration_s = (imu.stamp_ns.max() - imu.stamp_ns.min()) * 1e-9 if len(imu) else 0.0
    summary: dict[str, object] = {
        "bag": str(bag),
        "topic": name,
        "messages_read": floor.n_read,
        "decode_rejected": read_rejections,
        "samples": len(imu),
        "accepted": int(np.count_nonzero(status == ACCEPTED)),
        "answered": counters["answered"],
        "rejected": counters["rejected"],
        "resets": counters["resets"],
        "outputs_written": written,
        "fs_hz": fs_hz,
        "record_duration_s": duration_s,
        "psd_peak_hz": {k: s.peak_hz() for k, s in spectra.items()},
        "measured_psd_peak_hz": {k: s.peak_hz() for k, s in measured.items()},
        "iso2631": exposure,
        "welch": {"nperseg": config.nperseg, "noverlap": config.noverlap, "nfft": config.nfft, "window": "hamming (symmetric)"},
        "model": params.to_dict() if params else RollParams().to_dict(),
    }
    # Nothing is lost: every message read was answered, rejected by the pipeline, or not decodable.
    accounted = int(counters["answered"]) + sum(pipe.counters.rejected.values()) + floor.n_rejected  # type: ignore[call-overload]
    summary["unaccounted"] = floor.n_read - accounted
    if summary["unaccounted"] != 0:
        raise RuntimeError(f"{summary['unaccounted']} messages of {bag} are unaccounted for: this is a bug")
    if worker is not None:
        worker.wait()
    t_end = time.perf_counter()
    wall = t_end - t0
    summary["wall_s"] = {"total": wall, "read": t_read - t0, "model": t_model - t_read, "analysis": t_analysis - t_model,
                         "write_predictions": t_write - t_analysis, "report": t_end - t_write}
    summary["real_time_factor"] = duration_s / wall if wall > 0 else None
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary


def _read_bodies(source: BagSource, *, exclude: str) -> dict[str, ImuBatch]:
    topics = source.topics()
    found: dict[str, ImuBatch] = {}
    for topic in (NPTS_TOPIC, PATIENT_TOPIC):
        if topic != exclude and topics.get(topic) == "sensor_msgs/msg/Imu":
            found[topic] = read_imu(source, topic).imu
    return found


def _write_psd_csv(path: Path, spectra: dict[str, Spectrum], measured: dict[str, Spectrum]) -> None:
    first = next(iter(spectra.values()))
    columns = {"frequency_hz": first.freq_hz}
    for k, s in spectra.items():
        columns[f"{k}_{s.units}"] = s.psd
    for k, s in measured.items():
        columns[f"measured_{k}_{s.units}"] = s.psd
    header = ",".join(columns)
    np.savetxt(path, np.column_stack(list(columns.values())), delimiter=",", header=header, comments="", fmt="%.8g")


# --- command line --------------------------------------------------------------------------------


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="rosbag2 directory or file (sqlite3 .db3, .mcap) or ROS 1 .bag")
    parser.add_argument("--topic", help="floor IMU topic (default: the only Imu topic, or /floor/imu)")
    parser.add_argument("--offline", action="store_true", help="run in-process as fast as possible, no ROS")
    parser.add_argument("--out", metavar="DIR", help="offline: output directory (default out/<bag name>)")
    parser.add_argument("--params", metavar="FILE", help="offline: model parameters YAML (default: the paper's)")
    parser.add_argument("--dt", type=float, default=1e-3, metavar="S", help="offline: integrator step (default 0.001)")
    parser.add_argument("--no-predictions", action="store_true", help="offline: skip writing predictions.mcap")
    parser.add_argument("--no-plot", action="store_true", help="offline: skip report.png")
    from .player import add_live_arguments

    add_live_arguments(parser)


def run_replay(args: argparse.Namespace) -> int:
    if not args.offline:
        from .player import run_live

        return run_live(args)
    out = Path(args.out) if args.out else Path("out") / Path(args.bag).name
    params = RollParams.load_yaml(args.params) if args.params else RollParams()
    summary = offline(args.bag, out, topic=args.topic, params=params, integrator=IntegratorConfig(dt_s=args.dt),
                      write_mcap=not args.no_predictions, plot=not args.no_plot)
    short = {k: summary[k] for k in ("topic", "messages_read", "answered", "rejected", "resets", "outputs_written",
                                     "psd_peak_hz", "real_time_factor")}
    vert = summary["iso2631"]["patient_vertical"]  # type: ignore[index]
    short["patient_vertical_a_w_rms_m_s2"] = vert.get("a_w_rms_m_s2")
    short["patient_vertical_vdv_m_s175"] = vert.get("vdv_m_s175")
    print(json.dumps(short, indent=2, default=float))
    print(f"report: {out / 'report.png'}  summary: {out / 'summary.json'}  predictions: {out / 'predictions.mcap'}")
    return 0
