"""``npts-roll replay BAG``: road tests through the model, live over topics or offline.

Offline (``--offline --out DIR``) runs the same :class:`~npts_roll.pipeline.Pipeline` as the node,
in-process, deterministically and as fast as the machine allows, with the node's settings
(``--params FILE``, the node's own parameters file, and the ``--sensor-frame`` and
``--mount-rpy-deg`` shortcuts over it), and writes:

* ``DIR/predictions.mcap``: the node's per-sample output topics (``/npts/accel``,
  ``/patient/accel``, ``/npts/state``), stamped with the input stamps;
* ``DIR/psd.csv``: whole-record Welch PSDs (the paper's settings) of NPTS vertical, NPTS roll,
  patient vertical and floor vertical, plus the measured ones when the bag has body IMUs;
* ``DIR/summary.json``: messages read, accepted, rejected by cause, outputs written, wall time
  and real-time factor, PSD peak frequencies and ISO 2631-1 metrics, and under ``settings``
  every parameter of the run by the node's names (a params file: ``--params DIR/summary.json``);
* ``DIR/report.png``: the PSDs like the paper's Fig. 5, measured spectra overlaid.

Live (the default) publishes the bag's messages as ``ros2 bag play`` would: raw CDR, timed by the
recorded receive times, for a running ``roll_node`` to answer (see :mod:`npts_roll.player`).
Nothing is lost: every message read is either answered or counted as rejected, by cause.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from . import topics
from .bags import BagSource, find_imu_topic, open_bag, read_imu, write_bag
from .cdr import ImuBatch, encode_accel_stamped_batch, encode_joint_state_batch
from .conditioning import ACCEPTED, ConditioningConfig
from .errors import BagError, ParameterError
from .gravity import check_record
from .identify import body_spectra
from .integrate import IntegratorConfig
from .iso2631 import ExposureMeter
from .monitoring import EXPOSURES, prediction_spectra
from .params import RollParams
from .pipeline import Predictions
from .report import ReportWorker
from .settings import Settings, add_settings_shortcuts, flat_values, settings_from, settings_overrides
from .spectra import Spectrum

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


def _exposure(pred: Predictions, fs_hz: float, exposure_duration_s: float | None = None) -> dict[str, dict[str, object]]:
    out: dict[str, dict[str, object]] = {}
    for name, (attr, weighting) in EXPOSURES.items():
        meter = ExposureMeter(fs_hz, weighting, exposure_duration_s=exposure_duration_s)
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
    settings: Settings | None = None,
    write_mcap: bool = True,
    plot: bool = True,
) -> dict[str, object]:
    """Run a bag through the pipeline; write the outputs into ``out_dir``; return the summary.

    ``settings`` are the node's (:func:`npts_roll.settings.load_settings` of its params file),
    applied as the node applies them: model, integrator, conditioning, Welch (``psd.*`` at
    ``imu_rate_hz`` or the estimated rate), ISO exposure duration and frame ids. ``params``,
    ``integrator`` and ``conditioning``, when given, replace those parts of them.
    """
    t0 = time.perf_counter()
    settings = (settings or Settings.defaults()).with_parts(params=params, integrator=integrator,
                                                           conditioning=conditioning)
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise BagError(f"output directory {out} is not empty; choose a new one or delete it")
    worker = ReportWorker().start() if plot else None
    try:
        return _offline(bag, out, worker, t0, topic=topic, settings=settings, write_mcap=write_mcap)
    finally:
        if worker is not None:
            worker.cancel()


def _offline(
    bag: str | Path,
    out: Path,
    worker: ReportWorker | None,
    t0: float,
    *,
    topic: str | None,
    settings: Settings,
    write_mcap: bool,
) -> dict[str, object]:
    with open_bag(bag) as source:
        name = find_imu_topic(source, topic)
        floor = read_imu(source, name)
        bodies = _read_bodies(source, exclude=name)
    t_read = time.perf_counter()
    if floor.n_accepted == 0:
        raise BagError(f"{bag}: topic {name} has no decodable messages ({floor.n_rejected} rejected)")
    pipe = settings.make_pipeline()
    imu = floor.imu
    status, pred = pipe.push_batch(imu.stamp_ns, imu.linear_acceleration, imu.angular_velocity, imu.orientation)
    # Gravity and axis check (docs/model.md): said once on stderr, kept in summary.json.
    gravity_check = check_record(imu.stamp_ns, imu.linear_acceleration, imu.angular_velocity, pipe.conditioning)
    if gravity_check is not None and not gravity_check.ok:
        print(f"npts-roll replay: warning: {gravity_check.message}", file=sys.stderr)
    t_model = time.perf_counter()
    if len(pred) < 2:
        raise BagError(f"{bag}: only {len(pred)} usable samples on {name}; nothing to analyse")
    steps = np.diff(pred.stamp_ns)
    # The node's rule: imu_rate_hz when set, else the rate of the stamps.
    fs_hz = settings.imu_rate_hz or 1e9 / float(np.median(steps[steps > 0]))
    config = settings.welch_at(fs_hz)
    if len(pred) < config.nperseg:
        raise BagError(f"{bag}: {len(pred)} samples are fewer than one {config.nperseg}-point Welch segment")
    spectra = prediction_spectra(pred, config)
    measured = body_spectra(bodies.get(NPTS_TOPIC), bodies.get(PATIENT_TOPIC), config) if bodies else {}
    exposure = _exposure(pred, fs_hz, settings.exposure_duration_s)
    t_analysis = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    if worker is not None:  # drawn in parallel with the writing below
        worker.submit(out / "report.png", spectra, measured, title=f"{Path(bag).name}: {name}")
    written = write_predictions(out / "predictions.mcap", pred, npts_frame=settings.npts_frame_id,
                                patient_frame=settings.patient_frame_id) if write_mcap else 0
    t_write = time.perf_counter()
    _write_psd_csv(out / "psd.csv", spectra, measured)
    counters = pipe.counters.as_dict()
    read_rejections = floor.rejected_by_reason()
    duration_s = (pred.stamp_ns.max() - pred.stamp_ns.min()) * 1e-9  # answered only: a bad stamp is no time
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
        "welch": {"nperseg": config.nperseg, "noverlap": config.noverlap, "nfft": config.nfft,
                  "window": _ros_window(config.window) + (" (symmetric)" if config.symmetric_window else " (periodic)"),
                  "detrend": config.detrend},
        "model": settings.params.to_dict(),
        # Every parameter of the run under the node's names: a params file as it stands.
        "settings": flat_values(settings),
        "gravity_check": None if gravity_check is None else {
            **gravity_check.as_dict(), "level": pipe.conditioning.level, "level_note": pipe.level_note,
            "levelled_rpy_rad": pipe.level_rpy_rad},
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


def _ros_window(window: object) -> str:
    return ",".join(str(v) for v in window) if isinstance(window, tuple) else str(window)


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
    parser.add_argument("--params", metavar="FILE",
                        help="offline: the node's parameters file (roll_node: ros__parameters: ...) or a flat "
                        "mapping of the same names, applied as the node applies it (default: its defaults)")
    add_settings_shortcuts(parser, prefix="offline: ")
    parser.add_argument("--dt", type=float, default=None, metavar="S",
                        help="offline: largest integrator step, overrides dt_s of --params (default 0.001)")
    parser.add_argument("--no-predictions", action="store_true", help="offline: skip writing predictions.mcap")
    parser.add_argument("--no-plot", action="store_true", help="offline: skip report.png")
    from .player import add_live_arguments

    add_live_arguments(parser)
    parser.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                        help="live: everything after it goes to rclpy (-r /imu:=/floor/imu remaps a topic)")


def run_replay(args: argparse.Namespace) -> int:
    overrides = settings_overrides(args)
    if not args.offline:
        given = [opt for opt, value in (("--params", args.params), ("--dt", args.dt),
                                        ("--sensor-frame", args.sensor_frame),
                                        ("--mount-rpy-deg", args.mount_rpy_deg)) if value is not None]
        if given:
            raise ParameterError(f"{given[0]} applies with --offline; live, the running roll_node takes its "
                                 "settings from its own --params-file")
        from .player import run_live

        return run_live(args)
    if args.ros_args:
        raise ParameterError("--ros-args applies to live playback; offline, use --params and the shortcuts")
    out = Path(args.out) if args.out else Path("out") / Path(args.bag).name
    settings = settings_from(args.params, overrides)
    summary = offline(args.bag, out, topic=args.topic, settings=settings,
                      write_mcap=not args.no_predictions, plot=not args.no_plot)
    short = {k: summary[k] for k in ("topic", "messages_read", "answered", "rejected", "resets", "outputs_written",
                                     "psd_peak_hz", "real_time_factor")}
    vert = summary["iso2631"]["patient_vertical"]  # type: ignore[index]
    short["patient_vertical_a_w_rms_m_s2"] = vert.get("a_w_rms_m_s2")
    short["patient_vertical_vdv_m_s175"] = vert.get("vdv_m_s175")
    print(json.dumps(short, indent=2, default=float))
    print(f"report: {out / 'report.png'}  summary: {out / 'summary.json'}  predictions: {out / 'predictions.mcap'}")
    return 0
