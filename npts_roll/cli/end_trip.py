"""``npts-roll end-trip``: end the running node's trip, so the next sample starts the next patient's.

The ``ros2 service call NS/trip/end std_srvs/srv/Trigger`` of an install without the ``ros2``
command (:mod:`npts_roll.ros.trip_client`). Prints the node's answer. Exit 0 when a trip was
ended, 1 when the node had none in progress or no node answered within ``--timeout``.
"""

from __future__ import annotations

import argparse
import math
import sys

from ..core.errors import ParameterError


def add_end_trip_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--namespace", default="", help="namespace the node runs in (its -r __ns:=...)")
    parser.add_argument("--timeout", type=float, default=10.0, metavar="S",
                        help="seconds to wait for the node's service and for its answer (default 10)")
    parser.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                        help="everything after it goes to rclpy")


def run_end_trip(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise ParameterError(f"--timeout must be > 0 s, got {args.timeout}")
    from ..ros.trip_client import TripEnder  # rclpy only when it runs

    with TripEnder(args.namespace, ros_args=args.ros_args) as ender:
        answer = ender.end(args.timeout)
    if answer.success:
        print(f"npts-roll end-trip: {answer.message}", flush=True)
        return 0
    print(f"npts-roll end-trip: {answer.service}: {answer.message}", file=sys.stderr, flush=True)
    return 1
