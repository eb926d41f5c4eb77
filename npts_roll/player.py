"""Live bag playback (``npts-roll replay BAG``), the way ``ros2 bag play`` does it.

Messages go out as raw CDR (rclpy publishes ``bytes`` without deserializing), on their recorded
topics (``--remap`` renames), timed by their recorded receive (log) times scaled by ``--rate``.
Options mirror ``ros2 bag play``: ``--rate``, ``--loop``, ``--start-offset``,
``--playback-duration``, ``--delay``, ``--topics``, ``--remap``, ``--clock`` and
``--start-paused`` (space toggles pause on a terminal). ``--record OUT`` records the node's output
topics into a bag while playing, raw, with their receive times.
"""

from __future__ import annotations

import argparse
import importlib
import select
import sys
import termios
import time
import tty
from collections.abc import Iterator
from typing import Any

from . import topics
from .bags import BagSource, iter_raw, open_bag, write_bag
from .errors import BagError, ParameterError

#: The node's outputs that ``--record`` takes: every topic of the contract but its input.
RECORD_TOPICS = {name: msgtype for name, msgtype in topics.TYPES.items() if name != topics.IMU}


def add_live_arguments(parser: argparse.ArgumentParser) -> None:
    live = parser.add_argument_group("live playback (ros2 bag play options)")
    live.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0)")
    live.add_argument("--loop", action="store_true", help="play again from the start when done")
    live.add_argument("--start-offset", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    live.add_argument("--playback-duration", type=float, default=None, metavar="S", help="play at most S seconds")
    live.add_argument("--delay", type=float, default=0.0, metavar="S", help="wait S seconds before playing")
    live.add_argument("--topics", nargs="+", metavar="TOPIC", help="play only these topics")
    live.add_argument("--remap", nargs="+", default=[], metavar="FROM:=TO", help="rename topics on playback")
    live.add_argument("--clock", nargs="?", const=100.0, type=float, default=None, metavar="HZ",
                      help="publish /clock from the bag time (default 100 Hz when given)")
    live.add_argument("--start-paused", action="store_true", help="start paused; space toggles on a terminal")
    live.add_argument("--qos-reliability", choices=["reliable", "best_effort"], default="reliable",
                      help="publisher reliability (default reliable, as rosbag2 offers for recorded reliable topics)")
    live.add_argument("--record", metavar="OUT", help="record the node's output topics into this bag while playing")
    live.add_argument("--namespace", default="", help="namespace of the node whose outputs --record takes")
    live.add_argument("--wait-subscribers", type=float, default=5.0, metavar="S",
                      help="wait up to S seconds for a subscriber on each topic before playing (default 5)")
    live.add_argument("--no-progress", action="store_true", help="no progress bar")


def _remaps(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        if ":=" not in item:
            raise ParameterError(f"--remap takes FROM:=TO, got {item!r}")
        src, dst = item.split(":=", 1)
        out[src] = dst
    return out


def message_class(msgtype: str) -> Any:
    """The rclpy message class of 'pkg/msg/Name'."""
    pkg, _, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), name)
    except (ImportError, AttributeError):
        raise BagError(f"message type {msgtype} is not installed; it cannot be published") from None


def _schedule(source: BagSource, args: argparse.Namespace) -> Iterator[tuple[str, str, int, bytes | memoryview]]:
    start = source.start_ns + int(args.start_offset * 1e9)
    stop = start + int(args.playback_duration * 1e9) if args.playback_duration is not None else None
    for msg in iter_raw(source, args.topics):
        if msg.log_time_ns < start:
            continue
        if stop is not None and msg.log_time_ns > stop:
            break
        yield msg.topic, msg.msgtype, msg.log_time_ns, msg.rawdata


class _Keys:
    """Space toggles pause when stdin is a terminal; otherwise a no-op."""

    def __init__(self) -> None:
        self.tty = sys.stdin.isatty()
        self._old: list[Any] | None = None

    def __enter__(self) -> _Keys:
        if self.tty:
            self._old = termios.tcgetattr(sys.stdin)
            tty.setcbreak(sys.stdin.fileno())
        return self

    def __exit__(self, *exc: object) -> None:
        if self._old is not None:
            termios.tcsetattr(sys.stdin, termios.TCSADRAIN, self._old)

    def space_pressed(self) -> bool:
        if not self.tty:
            return False
        ready, _, _ = select.select([sys.stdin], [], [], 0)
        return bool(ready) and sys.stdin.read(1) == " "


def run_live(args: argparse.Namespace) -> int:
    if not args.rate > 0:
        raise ParameterError(f"--rate must be > 0, got {args.rate}")
    remap = _remaps(args.remap)
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    source = open_bag(args.bag)
    bag_topics = source.topics()
    for t in args.topics or []:
        if t not in bag_topics:
            raise BagError(f"topic {t} is not in {args.bag}; it has {', '.join(sorted(bag_topics))}")
    rclpy.init(args=["npts-roll replay", "--ros-args", *args.ros_args] if getattr(args, "ros_args", None) else None)
    node = rclpy.create_node("npts_roll_player")
    reliability = ReliabilityPolicy.RELIABLE if args.qos_reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
    qos = QoSProfile(depth=1000, reliability=reliability)
    pubs = {t: node.create_publisher(message_class(ty), remap.get(t, t), qos)
            for t, ty in bag_topics.items() if not args.topics or t in args.topics}
    clock_pub = None
    if args.clock is not None:
        from rosgraph_msgs.msg import Clock

        clock_pub = node.create_publisher(Clock, "/clock", 10)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    sink = None
    recorded = 0
    if args.record:
        sink = write_bag(args.record, storage="mcap", custom_data={"npts_roll.recorded_from": str(args.bag)})
        ns = args.namespace.rstrip("/")
        for rel, ty in RECORD_TOPICS.items():
            name = rel if rel.startswith("/") else f"{ns}/{rel}" if ns else f"/{rel}"
            sink.add_topic(name, ty)

            def on_raw(raw: bytes, name: str = name) -> None:
                nonlocal recorded
                sink.write_raw(name, time.time_ns(), raw)
                recorded += 1

            node.create_subscription(message_class(ty), name, on_raw, QoSProfile(depth=10000,
                                     reliability=ReliabilityPolicy.RELIABLE), raw=True)
    deadline = time.monotonic() + args.wait_subscribers
    while time.monotonic() < deadline and any(p.get_subscription_count() == 0 for p in pubs.values()):
        executor.spin_once(timeout_sec=0.05)
    if args.delay > 0:
        time.sleep(args.delay)
    total = source.message_count
    played = 0
    progress = sys.stderr.isatty() and not args.no_progress
    paused = args.start_paused
    pause_started = time.monotonic()
    try:
        with _Keys() as keys:
            while True:
                wall0 = time.monotonic()
                bag0: int | None = None
                last_clock = 0.0
                for topic, _ty, log_ns, raw in _schedule(source, args):
                    if bag0 is None:
                        bag0 = log_ns
                    while True:  # pause: the bag clock stands still, the wall clock goes on
                        if keys.space_pressed():
                            paused = not paused
                        if not paused:
                            break
                        pause_started = time.monotonic()
                        executor.spin_once(timeout_sec=0.05)
                        wall0 += time.monotonic() - pause_started
                    due = wall0 + (log_ns - bag0) * 1e-9 / args.rate
                    while (wait := due - time.monotonic()) > 0:
                        executor.spin_once(timeout_sec=min(wait, 0.01))
                    pubs[topic].publish(bytes(raw))
                    played += 1
                    if clock_pub is not None and time.monotonic() - last_clock >= 1.0 / args.clock:
                        from rosgraph_msgs.msg import Clock

                        msg = Clock()
                        msg.clock.sec, msg.clock.nanosec = divmod(log_ns, 1_000_000_000)
                        clock_pub.publish(msg)
                        last_clock = time.monotonic()
                    if played % 256 == 0:
                        executor.spin_once(timeout_sec=0)
                        if progress:
                            print(f"\r[{'paused' if paused else 'playing'}] {played}/{total} messages "
                                  f"t={(log_ns - source.start_ns) * 1e-9:8.2f} s", end="", file=sys.stderr)
                if not args.loop:
                    break
            # Let the node answer the last messages before the recorder closes.
            settle = time.monotonic() + (2.0 if sink else 0.3)
            while time.monotonic() < settle:
                executor.spin_once(timeout_sec=0.05)
    except KeyboardInterrupt:
        pass
    finally:
        if progress:
            print(file=sys.stderr)
        if sink is not None:
            sink.close()
        node.destroy_node()
        rclpy.try_shutdown()
        source.close()
    print(f"played {played} messages from {args.bag}" + (f"; recorded {recorded} into {args.record}" if sink else ""))
    return 0
