"""A plain subscriber in its own process, for the live replay tests: counts what really arrived.

``python count_subscriber.py TOPIC TYPE EXPECTED TIMEOUT_S`` prints ``ready`` once subscribed,
``receiving`` on the first message, then, when EXPECTED messages arrived or TIMEOUT_S passed
without a new one, a JSON line with the
count and the header stamps (ns) it got (and, for Imu, the z specific force of each), before it
tears its node down.
"""

from __future__ import annotations

import importlib
import json
import sys
import time


def main() -> int:
    topic, msgtype, expected, idle_s = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    pkg, _, name = msgtype.split("/")
    cls = getattr(importlib.import_module(f"{pkg}.msg"), name)
    from npts_roll.ros.startup import joining

    rclpy.init()
    # Bounded: a join that would hang (a stale shared-memory segment) ends this helper with one
    # line instead of outliving the test; /dev/shm itself is left alone.
    with joining("count_subscriber", remove=False):
        node = rclpy.create_node("count_subscriber")
    stamps: list[int] = []
    values: list[float] = []
    last = [time.monotonic()]

    def on_msg(msg: object) -> None:
        if not stamps:
            print("receiving", flush=True)
        header = msg.header  # type: ignore[attr-defined]
        stamps.append(header.stamp.sec * 1_000_000_000 + header.stamp.nanosec)
        acc = getattr(msg, "linear_acceleration", None)
        values.append(float(acc.z) if acc is not None else 0.0)
        last[0] = time.monotonic()

    qos = QoSProfile(depth=100000, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(cls, topic, on_msg, qos)
    print("ready", flush=True)
    started = False
    try:
        while len(stamps) < expected:
            rclpy.spin_once(node, timeout_sec=0.05)
            started = started or bool(stamps)
            if started and time.monotonic() - last[0] > idle_s:
                break
            if not started and time.monotonic() - last[0] > 120:
                break
        # The count first: what arrived is the answer, whatever the middleware's teardown does
        # (the test ends a teardown that hangs; its answer is already out).
        print(json.dumps({"count": len(stamps), "stamps": stamps, "z": values}), flush=True)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
