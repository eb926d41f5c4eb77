"""``npts-roll replay``: the command line of :mod:`npts_roll.jobs.replay`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..core.errors import ParameterError
from ..io.csvio import add_csv_arguments, csv_options
from ..jobs.caveats import STRICT_EXIT
from ..jobs.replay import offline
from ..jobs.settings import add_settings_shortcuts, settings_from, settings_overrides
from ..jobs.timeseries import CSV_NAME
from .series_args import SERIES_DESTS, add_series_arguments, series_options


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
    add_series_arguments(parser, prefix="offline: ")
    parser.add_argument("--strict", action="store_true",
                        help=f"exit {STRICT_EXIT} when the numbers carry any caveat (offline: mounting, gravity, short "
                        "record, low rate, missing channels, clipping, gaps, patient weight not given; live: nobody "
                        "listened); the outputs "
                        "are written all the same")
    add_csv_arguments(parser)
    parser.add_argument("--resample", type=float, metavar="HZ",
                        help="offline: resample the floor IMU onto a uniform HZ grid first (scipy resample_poly; "
                        "gaps stay gaps)")
    from ..ros.player import add_live_arguments

    add_live_arguments(parser)
    parser.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                        help="live: everything after it goes to rclpy (-r /imu:=/floor/imu remaps a topic)")


def _given(args: argparse.Namespace, dests: tuple[str, ...]) -> list[str]:
    """The options among ``dests`` that the command line gave (None or False: not given)."""
    return ["--" + d.replace("_", "-") for d in dests if getattr(args, d) not in (None, False)]


def run_replay(args: argparse.Namespace) -> int:
    overrides = settings_overrides(args)
    if not args.offline:
        given = _given(args, ("params", "dt", "sensor_frame", "mount_rpy_deg", "patient_kg"))
        if given:
            raise ParameterError(f"{given[0]} applies with --offline; live, the running roll_node takes its "
                                 "settings from its own --params-file")
        # Options that only the offline run reads: silently playing without them would be a run
        # other than the one asked for.
        offline_only = _given(args, ("out", "resample", "no_predictions", "no_plot", "sample_rate", "accel_unit",
                                     "gyro_unit", *SERIES_DESTS))
        if offline_only:
            raise ParameterError(f"{offline_only[0]} applies with --offline only; add --offline, or leave it out "
                                 "to play the bag live")
        from ..ros.player import run_live

        return run_live(args)
    if args.ros_args:
        raise ParameterError("--ros-args applies to live playback; offline, use --params and the shortcuts")
    series = series_options(args)
    out = Path(args.out) if args.out else Path("out") / Path(args.bag).name
    settings = settings_from(args.params, overrides)
    summary = offline(args.bag, out, topic=args.topic, settings=settings,
                      write_mcap=not args.no_predictions, plot=not args.no_plot, resample_hz=args.resample,
                      csv=csv_options(args), shocks=series.shocks, timeseries_csv=series.timeseries_csv,
                      csv_rate_hz=series.csv_rate_hz)
    short = {k: summary[k] for k in ("topic", "messages_read", "answered", "rejected", "resets", "outputs_written",
                                     "psd_peak_hz", "real_time_factor")}
    vert = summary["iso2631"]["patient_vertical"] or {}  # type: ignore[index]
    short["patient_vertical_a_w_rms_m_s2"] = vert.get("a_w_rms_m_s2")
    short["patient_vertical_vdv_m_s175"] = vert.get("vdv_m_s175")
    short["band_limit_hz"] = summary["band_limit_hz"]
    short["not_measured"] = summary["measured_channels"]["outputs_not_measured"]  # type: ignore[index]
    print(json.dumps(short, indent=2, default=float))
    labels = {"report.png": "report", "summary.json": "summary", "predictions.mcap": "predictions", "psd.csv": "psd",
              "transmission.csv": "transmission", CSV_NAME: "time series"}
    written = [f for f in labels if f in summary["files"]]  # type: ignore[operator]
    print("  ".join(f"{labels[f]}: {out / f}" for f in written))
    found = summary["caveats"]
    if args.strict and found:
        print(f"npts-roll replay: --strict: {len(found)} caveat(s) on these numbers (summary.json: caveats), "  # type: ignore[arg-type]
              f"exit {STRICT_EXIT}", file=sys.stderr)
        return STRICT_EXIT
    return 0
