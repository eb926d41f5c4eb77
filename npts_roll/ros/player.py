"""Live bag playback (``npts-roll replay BAG``), the way ``ros2 bag play`` does it.

Messages go out as raw CDR (rclpy publishes ``bytes`` without deserializing), on their recorded
topics (``--remap`` renames), timed by their recorded receive (log) times scaled by ``--rate``.
Options mirror ``ros2 bag play``: ``--rate``, ``--loop``, ``--start-offset``,
``--playback-duration``, ``--delay``, ``--topics``, ``--remap``, ``--clock`` and
``--start-paused`` (space toggles pause on a terminal). ``--record OUT`` records the node's output
topics into a bag while playing, raw, with their receive times.

Nothing is lost without a word (``docs/inputs.md``): a message a subscriber could not read (empty,
truncated, not its type) is counted by topic and reason instead of being sent; before exiting,
the player waits up to ``--ack-timeout`` for reliable subscribers to acknowledge everything
(``Publisher.wait_for_all_acked``) and its last line says what was published, what was not and
why, and on which topics delivery is unconfirmed. ``--topics /topic.field`` plays the
``sensor_msgs/Imu`` nested in a vendor message as a plain Imu. The progress line counts only the
topics played and moves four times a second whatever the message rate.
"""

from __future__ import annotations

import argparse
import importlib
import math
import select
import signal
import sys
import termios
import time
import tty
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from ..core.errors import BagError, ParameterError
from ..io import topics
from ..io.bags import BagSource, ImuExtractor, nested_imu_fields, open_bag, parse_message_path, resolve_imu_path, write_bag
from ..io.cdr import IMU_MSGTYPE, decode_imu_message
from ..io.csvio import is_csv
from ..jobs.caveats import STRICT_EXIT
from .startup import joining

#: The node's outputs that ``--record`` takes: every topic of the contract but its input.
RECORD_TOPICS = {name: msgtype for name, msgtype in topics.TYPES.items() if name != topics.IMU}
#: The node's answers to each floor sample; the other recorded topics are periodic.
PER_SAMPLE_TOPICS = frozenset({topics.NPTS_ACCEL, topics.PATIENT_ACCEL, topics.NPTS_STATE})
#: --record ends once no per-sample answer has arrived for this long after the playback [s] ...
RECORD_IDLE_S = 2.0
#: ... or after this long at the most, and then says that the tail may be missing [s].
RECORD_DRAIN_MAX_S = 60.0


def add_live_arguments(parser: argparse.ArgumentParser) -> None:
    live = parser.add_argument_group("live playback (ros2 bag play options)")
    live.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0)")
    live.add_argument("--loop", action="store_true", help="play again from the start when done")
    live.add_argument("--start-offset", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    live.add_argument("--playback-duration", type=float, default=None, metavar="S", help="play at most S seconds")
    live.add_argument("--delay", type=float, default=0.0, metavar="S", help="wait S seconds before playing")
    live.add_argument("--topics", nargs="+", metavar="TOPIC",
                      help="play only these topics; TOPIC.field... publishes the sensor_msgs/Imu nested there")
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
    live.add_argument("--ack-timeout", type=float, default=5.0, metavar="S",
                      help="at the end, wait up to S seconds for reliable subscribers to acknowledge (default 5)")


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


@dataclass(frozen=True)
class PlayTopic:
    """One played stream: the bag topic, the type published, and for a nested Imu how to get it."""

    topic: str
    published_type: str
    extractor: ImuExtractor | None = None


def plan_topics(source: BagSource, selected: list[str] | None) -> dict[str, PlayTopic]:
    """Bag topic -> what to publish. ``selected`` may name nested Imus by message path (/imu.imu)."""
    present = source.topics()
    plan: dict[str, PlayTopic] = {}
    for item in selected or sorted(present):
        name, fields = parse_message_path(item)
        if name not in present:
            raise BagError(f"topic {name} is not in {source.path}; it has {', '.join(sorted(present))}")
        if name in plan:
            raise ParameterError(f"--topics names {name} twice; play it once, plain or as one nested Imu")
        if fields:
            path = resolve_imu_path(source, item)
            plan[name] = PlayTopic(name, IMU_MSGTYPE, ImuExtractor(source, path))
        else:
            plan[name] = PlayTopic(name, present[name])
    return plan


def _publishable_class(source: BagSource, topic: str, entry: PlayTopic) -> Any:
    """The rclpy class to publish ``entry`` with; a vendor type is refused with its nested Imu named."""
    try:
        return message_class(entry.published_type)
    except BagError as err:
        paths = [f"{topic}.{'.'.join(f)}" for f in nested_imu_fields(source.typestore().fielddefs, entry.published_type)]
        if not paths:
            raise
        raise BagError(f"{err}; to play the sensor_msgs/Imu inside it, give --topics {' '.join(paths)}") from None


class Checker:
    """Whether a raw CDR message can be published so that a subscriber can read it, and if not why.

    Imu messages go through the fast decoder (the node's own check); other types are deserialized
    with the bag's own definitions. An empty or truncated message would be sent and silently
    dropped by every subscriber: it is counted here instead.
    """

    def __init__(self, source: BagSource) -> None:
        self._source = source

    def problem(self, raw: bytes | memoryview, msgtype: str) -> str | None:
        if len(raw) == 0:
            return "empty (0 bytes, no CDR header)"
        if len(raw) < 4:
            return f"shorter than the 4-byte CDR header ({len(raw)} bytes)"
        if msgtype == IMU_MSGTYPE:
            got = decode_imu_message(raw)
            return got if isinstance(got, str) else None
        try:
            self._source.typestore().deserialize_cdr(raw, msgtype)
        except Exception as err:  # any malformed message: counted, never sent
            return f"not a well-formed {msgtype} ({type(err).__name__})"
        return None


def _schedule(
    source: BagSource, args: argparse.Namespace, plan: dict[str, PlayTopic], checker: Checker, skipped: Counter[str]
) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log time, publishable CDR) in log-time order; the rest counted in ``skipped`` by reason."""
    start = source.start_ns + int(args.start_offset * 1e9)
    stop = start + int(args.playback_duration * 1e9) if args.playback_duration is not None else None
    for topic, _msgtype, log_ns, raw, error in source._messages(set(plan)):
        if log_ns < start:
            continue
        if stop is not None and log_ns > stop:
            break
        if error is not None:
            skipped[f"{topic}: {error}"] += 1
            continue
        entry = plan[topic]
        data: bytes | memoryview | str = raw
        if entry.extractor is not None:
            data = entry.extractor.extract(raw) if len(raw) else "empty (0 bytes, no CDR header)"
        problem = data if isinstance(data, str) else checker.problem(data, entry.published_type)
        if problem is not None:
            skipped[f"{topic}: {problem}"] += 1
            continue
        assert not isinstance(data, str)
        yield topic, log_ns, bytes(data)


class Progress:
    """The live progress line: messages of the played topics, percent, bag time, time left.

    Pure: it is told the wall time, so it is tested without a clock. ``due`` says when a line is
    wanted: every ``interval_s`` of wall time (the player also asks while it waits between two
    sparse messages), so the line moves at any rate.
    """

    def __init__(self, total: int, start_ns: int, end_ns: int, rate: float, *, estimated: bool = False,
                 interval_s: float = 0.25) -> None:
        self.total = total
        self.start_ns = start_ns
        self.end_ns = end_ns
        self.rate = rate
        self.estimated = estimated
        self.interval_s = interval_s
        self._last = -math.inf

    def due(self, now_s: float) -> bool:
        return now_s - self._last >= self.interval_s

    def line(self, now_s: float, done: int, bag_ns: int, *, paused: bool = False) -> str:
        """``done`` messages handled (published or counted as not publishable), bag clock at ``bag_ns``."""
        self._last = now_s
        span = max(self.end_ns - self.start_ns, 1)
        bag_ns = min(max(bag_ns, self.start_ns), self.end_ns)
        percent = 100.0 * min(done / self.total, 1.0) if self.total else 100.0 * (bag_ns - self.start_ns) / span
        left_s = (self.end_ns - bag_ns) * 1e-9 / self.rate
        total = f"~{self.total}" if self.estimated else str(self.total)
        state = "paused" if paused else "playing"
        return (f"[{state}] {done}/{total} messages {percent:5.1f} % "
                f"t={(bag_ns - self.start_ns) * 1e-9:8.2f} s, {_clock(left_s)} left")


def _clock(seconds: float) -> str:
    whole = max(0, math.ceil(seconds))
    h, rem = divmod(whole, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


def _window(source: BagSource, args: argparse.Namespace, plan: dict[str, PlayTopic]) -> tuple[int, int, int, bool]:
    """(messages expected, first and last bag time played, whether the count is an estimate)."""
    counts = source.topic_message_counts()
    total = sum(counts.get(t, 0) for t in plan)
    start = source.start_ns + int(args.start_offset * 1e9)
    end = source.end_ns
    if args.playback_duration is not None:
        end = min(end, start + int(args.playback_duration * 1e9))
    span = max(source.end_ns - source.start_ns, 1)
    windowed = start > source.start_ns or end < source.end_ns
    if windowed:  # without reading the bag twice, assume messages spread evenly in time
        total = round(total * max(end - start, 0) / span)
    return total, start, max(end, start), windowed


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
    if not args.ack_timeout >= 0:
        raise ParameterError(f"--ack-timeout must be >= 0 s, got {args.ack_timeout}")
    if is_csv(args.bag):
        raise ParameterError(f"{args.bag} is a CSV recording: replay it with --offline, or make a bag for live "
                             f"replay with `npts-roll make-bag --from-csv {args.bag} OUT`")
    remap = _remaps(args.remap)
    import rclpy
    from rclpy.duration import Duration
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    source = open_bag(args.bag)
    try:
        plan = plan_topics(source, args.topics)
        classes = {t: _publishable_class(source, t, entry) for t, entry in plan.items()}
    except BaseException:
        source.close()
        raise
    checker = Checker(source)
    # Our own argv only: rcl would read the process's (--remap A:=B among them) as its deprecated
    # remapping syntax and warn about it on stderr.
    rclpy.init(args=["npts-roll replay", "--ros-args", *args.ros_args] if getattr(args, "ros_args", None)
               else ["npts-roll replay"])
    # SIGINT and SIGTERM stop playback between two messages (rclpy's handlers would shut the
    # context down under the executor, a raised KeyboardInterrupt could fall between a publish and
    # its count): the bag is closed, the true count printed, the exit status 130 or 143.
    stop: list[str] = []

    def on_signal(signum: int, frame: object) -> None:
        stop.append(signal.Signals(signum).name)

    def check() -> None:
        if stop:
            raise _Stopped

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    with joining("npts-roll replay"):  # a signal while DDS joins ends the process at once
        node = rclpy.create_node("npts_roll_player")
    reliability = ReliabilityPolicy.RELIABLE if args.qos_reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
    qos = QoSProfile(depth=1000, reliability=reliability)
    # --remap takes the bag topic (/imu:=/floor/imu) or, for a nested Imu, its message path.
    pubs = {}
    for t, entry in plan.items():
        nested = str(entry.extractor.path) if entry.extractor is not None else t
        pubs[t] = node.create_publisher(classes[t], remap.get(nested, remap.get(t, t)), qos)
    clock_pub = None
    if args.clock is not None:
        from rosgraph_msgs.msg import Clock

        clock_pub = node.create_publisher(Clock, "/clock", 10)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    sink = None
    recorded = 0
    answers_recorded = 0  # of PER_SAMPLE_TOPICS: the drain after the playback watches these
    recorded_names: list[str] = []
    if args.record:
        sink = write_bag(args.record, storage="mcap", custom_data={"npts_roll.recorded_from": str(args.bag)})
        for rel, ty in RECORD_TOPICS.items():
            name = topics.join_namespace(args.namespace, rel)
            sink.add_topic(name, ty)
            recorded_names.append(name)

            def on_raw(raw: bytes, name: str = name, per_sample: bool = rel in PER_SAMPLE_TOPICS) -> None:
                nonlocal recorded, answers_recorded
                sink.write_raw(name, time.time_ns(), raw)
                recorded += 1
                answers_recorded += per_sample

            node.create_subscription(message_class(ty), name, on_raw, QoSProfile(depth=10000,
                                     reliability=ReliabilityPolicy.RELIABLE), raw=True)
    def waiting() -> bool:
        # Our subscribers, and, with --record, the node's publishers of what is recorded: a node
        # that publishes an output only while it has a subscriber must see the recorder first.
        return any(p.get_subscription_count() == 0 for p in pubs.values()) or any(
            node.count_publishers(name) == 0 for name in recorded_names)

    deadline = time.monotonic() + args.wait_subscribers
    while time.monotonic() < deadline and waiting() and not stop:
        executor.spin_once(timeout_sec=0.05)
    if recorded_names:
        # Seeing the node's publishers does not mean it has seen our subscriptions yet (discovery
        # runs both ways at its own pace): give it a moment, or its first answers go unrecorded.
        settle = time.monotonic() + 0.5
        while time.monotonic() < settle and not stop:
            executor.spin_once(timeout_sec=0.05)
    delay_end = time.monotonic() + args.delay
    while time.monotonic() < delay_end and not stop:
        time.sleep(min(0.05, max(delay_end - time.monotonic(), 0.0)))
    total, first_ns, last_ns, estimated = _window(source, args, plan)
    meter = Progress(total, first_ns, last_ns, args.rate, estimated=estimated)
    played = 0
    skipped: Counter[str] = Counter()
    passes = 0
    progress = sys.stderr.isatty() and not args.no_progress
    paused = args.start_paused
    pause_started = time.monotonic()
    unacked: list[str] = []
    record_cut = False
    interrupted: str | None = None
    # Topics with a subscriber at some point of the playback: a topic without one has nobody to
    # acknowledge, and wait_for_all_acked() is true at once (rclpy), which must not read as delivered.
    heard: set[str] = set()

    def listen() -> None:
        heard.update(t for t, pub in pubs.items() if pub.get_subscription_count() > 0)

    def show(bag_ns: int) -> None:
        if progress and meter.due(time.monotonic()):
            done = played + sum(skipped.values()) - passes * total
            print("\r" + meter.line(time.monotonic(), done, bag_ns, paused=paused), end="", file=sys.stderr, flush=True)

    try:
        listen()
        check()
        with _Keys() as keys:
            while True:
                wall0 = time.monotonic()
                bag0: int | None = None
                last_clock = 0.0
                for topic, log_ns, raw in _schedule(source, args, plan, checker, skipped):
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
                        show(log_ns)
                        check()
                    due = wall0 + (log_ns - bag0) * 1e-9 / args.rate
                    while (wait := due - time.monotonic()) > 0:
                        executor.spin_once(timeout_sec=min(wait, 0.01))
                        show(bag0 + int((time.monotonic() - wall0) * args.rate * 1e9))
                        check()
                    pubs[topic].publish(raw)
                    played += 1  # a signal is only acted on in check(): the count is true
                    check()
                    if clock_pub is not None and time.monotonic() - last_clock >= 1.0 / args.clock:
                        from rosgraph_msgs.msg import Clock

                        msg = Clock()
                        msg.clock.sec, msg.clock.nanosec = divmod(log_ns, 1_000_000_000)
                        clock_pub.publish(msg)
                        last_clock = time.monotonic()
                    if played % 256 == 0:
                        executor.spin_once(timeout_sec=0)
                        listen()
                    show(log_ns)
                if not args.loop:
                    break
                passes += 1
            if progress:
                meter._last = -math.inf
                show(last_ns)
            # Reliable subscribers acknowledge what they received: wait for that, bounded, so
            # the tail of the bag is not lost when the process exits (DDS drops unsent samples).
            listen()
            ack_deadline = time.monotonic() + args.ack_timeout
            for t, pub in pubs.items():
                left = max(ack_deadline - time.monotonic(), 0.0)
                if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
                    unacked.append(t)
            # Let the node answer the last messages before the recorder closes, and let the recorder
            # catch up: its subscriptions share this executor with the paced playback, and one that
            # fell behind drains its topics one after the other (rclpy takes the first ready one), so
            # a fixed wait cut the tail of the later topics. Wait until no per-sample answer
            # arrives for RECORD_IDLE_S (the periodic topics never stop), bounded by RECORD_DRAIN_MAX_S
            # (said if reached).
            if sink is not None:
                seen, last_change = answers_recorded, time.monotonic()
                drain_end = last_change + RECORD_DRAIN_MAX_S
                while time.monotonic() - last_change < RECORD_IDLE_S:
                    if time.monotonic() >= drain_end:
                        record_cut = True
                        break
                    executor.spin_once(timeout_sec=0.05)
                    check()
                    if answers_recorded != seen:
                        seen, last_change = answers_recorded, time.monotonic()
    except _Stopped:
        interrupted = stop[0]
    except KeyboardInterrupt:
        interrupted = "SIGINT"
    finally:
        if progress:
            print(file=sys.stderr)
        if sink is not None:
            sink.close()
        node.destroy_node()
        rclpy.try_shutdown()
        source.close()
    unheard = [t for t in pubs if t not in heard]
    print(final_report(args, played, skipped, unacked, interrupted=interrupted is not None,
                       recorded=recorded if sink else None, unheard=unheard, record_cut=record_cut), flush=True)
    if interrupted is not None:
        print(f"npts-roll replay: interrupted by {interrupted}", file=sys.stderr)
        return 128 + int(signal.Signals[interrupted])
    if unheard and played:
        print(f"npts-roll replay: warning: nobody listened on {', '.join(unheard)}: no subscriber in the "
              f"{args.wait_subscribers:g} s wait or during playback (is roll_node running, on this "
              "ROS_DOMAIN_ID, with the topic remapped?)", file=sys.stderr)
        if getattr(args, "strict", False):
            return STRICT_EXIT
    return 0


class _Stopped(Exception):
    """A SIGINT or SIGTERM was received: playback stops at this safe point."""


def final_report(args: argparse.Namespace, played: int, skipped: Counter[str], unacked: list[str], *,
                 interrupted: bool, recorded: int | None, unheard: list[str] | None = None,
                 record_cut: bool = False) -> str:
    """The last line: what was published, what could not be and why, and what may not have arrived."""
    n_skipped = sum(skipped.values())
    parts = [f"published {played} messages from {args.bag}"]
    if n_skipped:
        reasons = "; ".join(f"{why}: {n}" for why, n in sorted(skipped.items()))
        parts.append(f"{n_skipped} not publishable ({reasons})")
    if interrupted:
        parts.append("interrupted before the end")
    if unheard:
        # No subscriber acknowledges nothing: "acknowledged all" would be true and misleading.
        parts.append(f"nobody listened on {', '.join(unheard)}: those messages reached no subscriber")
    if args.qos_reliability != "reliable":
        parts.append("best effort: delivery is not confirmed")
    elif unacked:
        parts.append(f"not acknowledged within {args.ack_timeout:g} s on {', '.join(unacked)}: up to the "
                     "last 1000 messages of each may not have arrived")
    elif not interrupted and not unheard:
        parts.append("every reliable subscriber acknowledged all")
    if recorded is not None:
        parts.append(f"recorded {recorded} into {args.record}")
        if record_cut:
            parts.append(f"the node's answers were still arriving {RECORD_DRAIN_MAX_S:g} s after the playback: "
                         "the recording's tail may be missing")
    return "; ".join(parts)
