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
import contextlib
import json
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from . import topics
from .bags import BagSource, ImuRead, find_imu_topic, open_bag, read_imu, write_bag
from .cdr import ImuBatch, encode_accel_stamped_batch, encode_joint_state_batch
from .conditioning import ACCEPTED, ConditioningConfig
from .csvio import CsvOptions, add_csv_arguments, csv_options, is_csv
from .errors import BagError, InputDataError, ParameterError
from .identify import body_spectra
from .integrate import IntegratorConfig
from .iso2631 import ExposureMeter
from .measured import UNMEASURED_KEY, MeasuredChannels, SensorAxes, null_unmeasured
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
    csv: CsvOptions | None = None,
) -> dict[str, object]:
    """Run a bag (or a CSV recording) through the pipeline; write the outputs into ``out_dir``; return the summary.

    ``topic`` may be a message path to an Imu nested in another message (``/imu.imu``); ``csv``
    says how to read a ``.csv`` recording (units, rate).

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
        return _offline(bag, out, worker, t0, topic=topic, settings=settings, write_mcap=write_mcap, csv=csv)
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
    csv: CsvOptions | None = None,
) -> dict[str, object]:
    source_in = open_floor_input(bag, topic=topic, csv=csv)
    name, floor, bodies = source_in.name, source_in.read, source_in.bodies
    channels = MeasuredChannels.from_sensor(source_in.axes, settings.conditioning.sensor_to_sae())
    t_read = time.perf_counter()
    if floor.n_accepted == 0:
        raise BagError(f"{bag}: topic {name} has no decodable messages ({floor.n_rejected} rejected)")
    pipe = settings.make_pipeline()
    imu = floor.imu
    status, pred = pipe.push_batch(imu.stamp_ns, imu.linear_acceleration, imu.angular_velocity, imu.orientation)
    t_model = time.perf_counter()
    if len(pred) < 2:
        raise BagError(f"{bag}: only {len(pred)} usable samples on {name}; nothing to analyse")
    steps = np.diff(pred.stamp_ns)
    # The node's rule: imu_rate_hz when set, else the rate of the stamps.
    fs_hz = settings.imu_rate_hz or 1e9 / float(np.median(steps[steps > 0]))
    config = settings.welch_at(fs_hz)
    if len(pred) < config.nperseg:
        raise BagError(f"{bag}: {len(pred)} samples are fewer than one {config.nperseg}-point Welch segment")
    with contextlib.ExitStack() as quiet:
        if not channels.complete:
            # Channels not measured are zeros; numpy's arithmetic warnings on them (0/0, log of 0)
            # would describe numbers that are nulled below. Only those are silenced.
            quiet.enter_context(warnings.catch_warnings())
            warnings.simplefilter("ignore", RuntimeWarning)
            quiet.enter_context(np.errstate(all="ignore"))
        spectra = prediction_spectra(pred, config)
        measured = body_spectra(bodies.get(NPTS_TOPIC), bodies.get(PATIENT_TOPIC), config) if bodies else {}
        exposure = _exposure(pred, fs_hz, settings.exposure_duration_s)
    shown = {k: v for k, v in spectra.items() if channels.measures(k)}  # report and psd.csv
    t_analysis = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    if worker is not None:  # drawn in parallel with the writing below
        worker.submit(out / "report.png", shown, measured, title=f"{Path(bag).name}: {name}" + _not_measured_note(channels))
    written = write_predictions(out / "predictions.mcap", pred, npts_frame=settings.npts_frame_id,
                                patient_frame=settings.patient_frame_id) if write_mcap else 0
    t_write = time.perf_counter()
    _write_psd_csv(out / "psd.csv", shown, measured)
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
        "welch": {"nperseg": config.nperseg, "noverlap": config.noverlap, "nfft": config.nfft,
                  "window": _ros_window(config.window) + (" (symmetric)" if config.symmetric_window else " (periodic)"),
                  "detrend": config.detrend},
        "model": settings.params.to_dict(),
        # Every parameter of the run under the node's names: a params file as it stands.
        "settings": flat_values(settings),
    }
    null_unmeasured(summary, channels)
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


@dataclass(frozen=True, eq=False)
class FloorInput:
    """The floor IMU of a recording, its body IMUs, and which sensor axes it really measured."""

    name: str
    """Message path of the floor Imu in a bag, or the CSV file's name."""
    read: ImuRead
    bodies: dict[str, ImuBatch]
    axes: SensorAxes


def open_floor_input(path: str | Path, *, topic: str | None = None, csv: CsvOptions | None = None) -> FloorInput:
    """Read the floor IMU from a bag (plain or nested Imu) or a CSV recording."""
    if is_csv(path):
        if topic is not None:
            raise InputDataError(f"{path} is a CSV recording: it has no topics, drop --topic {topic}")
        rec = (csv or CsvOptions()).read(path)
        read = ImuRead(topic=Path(path).name, imu=rec.imu, log_time_ns=rec.imu.stamp_ns, n_read=rec.n_rows, rejected=())
        return FloorInput(Path(path).name, read, {}, rec.axes)
    with open_bag(path) as source:
        name = find_imu_topic(source, topic)
        floor = read_imu(source, name)
        bodies = _read_bodies(source, exclude=name)
        recorded = source.custom_data.get(UNMEASURED_KEY)
    imu = floor.imu
    axes = SensorAxes.from_imu_covariances(imu.linear_acceleration_cov, imu.angular_velocity_cov)
    if recorded:
        try:
            missing = str(json.loads(recorded).get(name, ""))
        except (ValueError, AttributeError):
            raise BagError(f"bag {path}: custom_data {UNMEASURED_KEY} is not a JSON object; rewrite it with make-bag") from None
        axes = axes & SensorAxes.from_names(missing, f"the bag's {UNMEASURED_KEY} lists {missing}")
    return FloorInput(name, floor, bodies, axes)


def _not_measured_note(channels: MeasuredChannels) -> str:
    missing = channels.not_measured()
    return f" (not measured: {', '.join(missing)})" if missing else ""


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
    parser.add_argument("bag", help="rosbag2 directory or file (sqlite3 .db3, .mcap), ROS 1 .bag, or (offline) a .csv recording")
    parser.add_argument("--topic", help="floor IMU topic, or a message path to an Imu inside another message "
                        "(/imu.imu); default: the only Imu topic, /floor/imu, or the only nested Imu")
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
    add_csv_arguments(parser)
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
                      write_mcap=not args.no_predictions, plot=not args.no_plot, csv=csv_options(args))
    short = {k: summary[k] for k in ("topic", "messages_read", "answered", "rejected", "resets", "outputs_written",
                                     "psd_peak_hz", "real_time_factor")}
    vert = summary["iso2631"]["patient_vertical"] or {}  # type: ignore[index]
    short["patient_vertical_a_w_rms_m_s2"] = vert.get("a_w_rms_m_s2")
    short["patient_vertical_vdv_m_s175"] = vert.get("vdv_m_s175")
    short["not_measured"] = summary["measured_channels"]["outputs_not_measured"]  # type: ignore[index]
    print(json.dumps(short, indent=2, default=float))
    print(f"report: {out / 'report.png'}  summary: {out / 'summary.json'}  predictions: {out / 'predictions.mcap'}")
    return 0
