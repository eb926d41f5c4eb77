"""Soak roll_node at 1 kHz: drops, lag and resident memory over time.

A paced publisher subprocess feeds ``floor/imu`` (best effort, the node's default) for
``--minutes``; this process counts ``patient/accel`` answers and reads the node's ``/diagnostics``;
every ``--every`` seconds a row gives the node's RSS (/proc/<pid>/status VmRSS), its CPU share
over the interval, and the counters. At the end: RSS growth after warm-up and the drop total.

    .venv/bin/python bench/soak_node.py --minutes 10     # the real soak
    .venv/bin/python bench/soak_node.py --minutes 1      # quick look

DDS stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST), domain ROS_DOMAIN_ID
(default 65); every subprocess inherits both.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", "65")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_node_latency import Listener, Proc, cpu_seconds, rss_mb

BENCH = Path(__file__).resolve().parent / "bench_node_latency.py"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=2.0, help="soak duration (10 for the real soak)")
    parser.add_argument("--rate", type=float, default=1000.0, help="IMU rate [Hz]")
    parser.add_argument("--every", type=float, default=10.0, help="seconds between rows")
    args = parser.parse_args()
    seconds = args.minutes * 60.0
    namespace = "/soak"

    listener = Listener()
    listener.watch(namespace)
    node = Proc([sys.executable, "-m", "npts_roll.ros.node", "--ros-args", "-r", f"__ns:={namespace}"])
    rows: list[tuple[float, float, float, int, int, dict[str, str]]] = []
    try:
        node.wait_for("npts_roll roll_node ready")
        listener.wait_publisher()
        pid = node.proc.pid
        pub = Proc([sys.executable, str(BENCH), "--role", "publisher", "--namespace", namespace,
                    "--rate", str(args.rate), "--seconds", str(seconds)])
        while not listener.latencies and pub.proc.poll() is None:
            listener.spin_once(0.01)
        start = time.monotonic()
        cpu_prev, t_prev = cpu_seconds(pid), start
        print(f"{'t_s':>7} {'rss_mb':>7} {'cpu_%':>6} {'answers':>9} {'expected':>9} {'received':>9} "
              f"{'lag_drop':>8} {'mw_lost':>7} {'est_unr':>7} {'p99_lag_ms':>10} {'proc_us':>8} {'keeps_up':>8}", flush=True)
        next_row = start + args.every
        while pub.proc.poll() is None:
            listener.spin_once(0.01)
            now = time.monotonic()
            if now >= next_row:
                next_row += args.every
                cpu = cpu_seconds(pid)
                lat = listener.latencies
                recent = sorted(lat[-int(args.rate * args.every):]) or [0]
                p99 = recent[int(0.99 * (len(recent) - 1))] / 1e6
                d = dict(listener.diag)
                row = (now - start, rss_mb(pid), 100.0 * (cpu - cpu_prev) / (now - t_prev), len(lat),
                       int((now - start) * args.rate), d)
                rows.append(row)
                cpu_prev, t_prev = cpu, now
                print(f"{row[0]:>7.0f} {row[1]:>7.1f} {row[2]:>6.1f} {row[3]:>9} {row[4]:>9} {d.get('received', '-'):>9} "
                      f"{d.get('dropped.lag', '-'):>8} {d.get('dropped.middleware', '-'):>7} "
                      f"{d.get('dropped.unreported_estimate', '-'):>7} {p99:>10.2f} {d.get('processing_mean_us', '-'):>8} "
                      f"{d.get('keeps_up', '-'):>8}", flush=True)
        listener.spin_for(1.5)
        sent = int(pub.wait_for("SENT").split()[1])
        rss_end = rss_mb(pid)
    finally:
        code = node.stop()
        listener.close()
    answers = len(listener.latencies)
    d = listener.diag
    print()
    print(f"sent {sent}, answered {answers}, lost end to end {sent - answers} ({100.0 * (sent - answers) / max(sent, 1):.3f} %)")
    print(f"node counters: received {d.get('received')}, dropped lag {d.get('dropped.lag')}, middleware "
          f"{d.get('dropped.middleware')}, about {d.get('dropped.unreported_estimate')} more unreported (estimate)")
    if len(rows) >= 2:
        warm = rows[min(1, len(rows) - 1)]
        print(f"RSS {rows[0][1]:.1f} MB at {rows[0][0]:.0f} s, {warm[1]:.1f} MB at {warm[0]:.0f} s, {rss_end:.1f} MB at "
              f"the end: growth after warm-up {rss_end - warm[1]:+.1f} MB")
    print(f"node exit status {code}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
