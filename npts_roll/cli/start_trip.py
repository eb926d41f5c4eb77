"""``npts-roll start-trip --patient-kg KG``: the next patient's trip, with the patient's weight.

Ends the running node's trip (its ``trip/end`` service, as ``end-trip``) and sets its
``patient.mass_kg`` (rclpy's parameter service; :mod:`npts_roll.ros.trip_client` says why that
one), so the next answered sample starts a trip whose numbers are this patient's. With
``--same-trip`` the trip in progress goes on and the weight starts a new segment of it (a weight
given late, or corrected). The node applies the weight as a model restart (from equilibrium at
the next sample, a transient of the mattress mode's settling, well under a second). Exit 0 when the
weight was set, 1 when no node answered or it refused the value, 2 for a weight out of range.
"""

from __future__ import annotations

import argparse
import math
import sys

from ..core import patient
from ..core.errors import ParameterError


def add_start_trip_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--patient-kg", type=float, required=True, metavar="KG",
                        help=f"the patient's weight [kg], {patient.MIN_KG:g}-{patient.MAX_KG:g}")
    parser.add_argument("--same-trip", action="store_true",
                        help="give the weight to the trip in progress (a new segment) instead of ending it")
    parser.add_argument("--namespace", default="", help="namespace the node runs in (its -r __ns:=...)")
    parser.add_argument("--timeout", type=float, default=10.0, metavar="S",
                        help="seconds to wait for each of the node's services and answers (default 10)")
    parser.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                        help="everything after it goes to rclpy")


def run_start_trip(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise ParameterError(f"--timeout must be > 0 s, got {args.timeout}")
    if patient.check(args.patient_kg) is None:
        raise ParameterError(f"--patient-kg must be within [{patient.MIN_KG:g}, {patient.MAX_KG:g}] kg, got 0")
    from ..ros.trip_client import TripEnder  # rclpy only when it runs

    with TripEnder(args.namespace, ros_args=args.ros_args) as client:
        if not args.same_trip:
            ended = client.end(args.timeout)
            print(f"npts-roll start-trip: {ended.message}", flush=True)  # "no trip in progress" is fine too
        answer = client.give_weight(args.patient_kg, args.timeout)
    if not answer.success:
        print(f"npts-roll start-trip: {answer.service}: refused: {answer.message}", file=sys.stderr, flush=True)
        return 1
    where = "the trip in progress, from now on" if args.same_trip else "the next trip (from its first sample)"
    print(f"npts-roll start-trip: {answer.message} for {where}", flush=True)
    return 0
