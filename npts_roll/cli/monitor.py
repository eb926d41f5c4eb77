"""``npts-roll monitor``: the command line of :mod:`npts_roll.ros.monitor`."""

from __future__ import annotations

import argparse
import sys

from ..core.errors import ParameterError
from ..ros.monitor import MonitorTimeout, MonitorView


def add_monitor_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--namespace", default="", help="namespace the node runs in (its -r __ns:=...)")
    parser.add_argument("--once", action="store_true",
                        help="print one report once every topic has been seen, then exit 0 (1 on --timeout)")
    parser.add_argument("--timeout", type=float, default=None, metavar="S",
                        help="give up (with --once) or stop after S seconds")
    parser.add_argument("--period", type=float, default=1.0, metavar="S", help="seconds between reports")
    parser.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                        help="everything after it goes to rclpy")


def run_monitor(args: argparse.Namespace) -> int:
    if args.timeout is not None and not args.timeout > 0:
        raise ParameterError(f"--timeout must be > 0 s, got {args.timeout}")
    if not args.period > 0:
        raise ParameterError(f"--period must be > 0 s, got {args.period}")
    from ..ros.monitor_node import spin_monitor  # rclpy only when it runs

    view = MonitorView(args.namespace)
    timeout = args.timeout if args.timeout is not None else (30.0 if args.once else None)

    def emit(text: str) -> None:
        print(text, flush=True)

    complete = spin_monitor(view, namespace=args.namespace, period_s=args.period, timeout_s=timeout, once=args.once,
                            emit=emit, ros_args=args.ros_args)
    if args.once and not complete:
        print(view.report(), file=sys.stderr)
        raise MonitorTimeout(f"saw nothing on {', '.join(view.missing())} within {timeout:g} s; is roll_node "
                             f"running{' in ' + args.namespace if args.namespace else ''} and fed on floor/imu?")
    return 0
