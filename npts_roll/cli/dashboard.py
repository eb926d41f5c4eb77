"""``npts-roll dashboard``: the node's topics on a Foxglove WebSocket server and a live web page.

Wires the ROS side (:mod:`npts_roll.ros.topic_tap`, raw subscriptions) to the servers
(:mod:`npts_roll.dashboard.server`). The process runs at a lower priority (``--nice``, 10 by
default): on a machine it shares with the node, a display must not take the node's CPU. Both
servers bind 127.0.0.1 unless ``--host`` says otherwise; another address prints a warning, since
neither server asks who is connecting.
SIGINT and SIGTERM stop the servers and the subscriptions and exit 130 / 143 (the command line's
own handling, ``npts_roll.cli.main``).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
from pathlib import Path

from ..core.errors import ParameterError
from ..dashboard.server import Dashboard, is_loopback
from ..dashboard.views import Thresholds


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 0..65535 (0: any free one), got {value}")
    return value


def _lower_priority(n: int) -> None:
    """Nice every thread of this process by ``n``, before the servers and the middleware start.

    Linux keeps a nice value per thread: ``os.nice`` changes the calling thread's, new threads
    inherit their creator's, and threads started at import (a BLAS pool) keep their own, so each
    is set by its id (sched(7), "The nice value"; setpriority(2) with PRIO_PROCESS and a thread id).
    """
    tasks = Path("/proc/self/task")
    if not tasks.is_dir():
        os.nice(n)
        return
    for task in tasks.iterdir():
        tid = int(task.name)
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + n))


def add_dashboard_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--namespace", default="", help="namespace the node runs in (its -r __ns:=...)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address both servers bind (default 127.0.0.1, this machine only; 0.0.0.0 for a "
                        "tablet on the vehicle's network, with a warning: there is no authentication)")
    parser.add_argument("--port", type=_port, default=8080, help="web page port (default 8080; 0: any free port)")
    parser.add_argument("--foxglove-port", type=_port, default=8765,
                        help="Foxglove WebSocket port (default 8765; 0: any free port)")
    parser.add_argument("--alert-a-w", type=float, default=None, metavar="M_S2",
                        help="alert when the patient's frequency-weighted r.m.s. a_w (either axis) exceeds M_S2 [m/s^2]")
    parser.add_argument("--alert-vdv", type=float, default=None, metavar="M_S175",
                        help="alert when the patient's vibration dose value (either axis) exceeds M_S175 [m/s^1.75]")
    parser.add_argument("--nice", type=int, default=10, metavar="N",
                        help="lower this process's scheduling priority by N (default 10; 0 keeps it), so that on "
                        "the node's machine the node gets the CPU first")
    parser.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                        help="everything after it goes to rclpy")


def run_dashboard(args: argparse.Namespace) -> int:
    for name in ("alert_a_w", "alert_vdv"):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ParameterError(f"--{name.replace('_', '-')} must be a positive number, got {value}")
    thresholds = Thresholds(a_w_m_s2=args.alert_a_w, vdv_m_s175=args.alert_vdv)
    if not 0 <= args.nice <= 19:
        raise ParameterError(f"--nice must be within 0..19, got {args.nice}")
    if args.nice:
        _lower_priority(args.nice)
    if not is_loopback(args.host):
        print(f"npts-roll dashboard: warning: serving on {args.host}, not only this machine: anyone who can reach "
              f"it sees the patient's data (there is no authentication)", file=sys.stderr, flush=True)
    from ..ros.topic_tap import spin_tap, tapped_topics  # rclpy only when it runs

    dashboard = Dashboard(namespace=args.namespace, host=args.host, port=args.port, foxglove_port=args.foxglove_port,
                          thresholds=thresholds)
    with dashboard:
        shown = "localhost" if is_loopback(args.host) else args.host

        def ready() -> None:
            print(f"npts-roll dashboard: page http://{shown}:{dashboard.port}/ ; Foxglove ws://{shown}:"
                  f"{dashboard.foxglove_port} ; the {len(dashboard.raw_topics())} topics of "
                  f"{args.namespace or '/'}", flush=True)

        spin_tap(tapped_topics(args.namespace), dashboard.on_message, on_tick=dashboard.on_tick, on_ready=ready,
                 wanted=dashboard.wanted_topics, ros_args=args.ros_args)
    return 0
