"""End-to-end latency of roll_node against a bare rclpy relay, measured side by side in one run.

Three processes per measurement, as in a vehicle: a paced floor IMU publisher (stamps are the
wall clock at publish), the target, and this process, which subscribes to ``patient/accel`` and
takes ``receive wall clock - stamp`` per message. The targets, all with the same QoS:

* ``relay``: the bare rclpy relay, written as rclpy's examples write a node (typed messages, a
  subscription callback, ``rclpy.spin``): Imu in -> AccelStamped out with no work;
* ``raw_relay``: the same relay the way roll_node's IMU thread works (its own wait set, raw CDR
  in and out), still with no work: the floor of Python on rclpy and Fast DDS on this machine;
* ``node``: ``roll_node`` with its default parameters;
* ``node_public``: ``roll_node`` without its IMU thread (rclpy's public API only, the executor
  takes floor/imu): the path it falls back to on an rclpy other than the 7.1.x it is written for;
* ``node_events``: the same, spun by ``rclpy.experimental.EventsExecutor`` in a ``spin_once`` loop;
* ``node_journal``: ``roll_node`` keeping its trip in a journal (``trip.journal_dir`` in a temporary
  directory, ``trip.sync_period_s`` 1 s, five times the default rate of writes), with the same
  targets as ``node``;
* ``node_estimation``: ``roll_node`` with the online estimator (``estimation.measure: npts/imu``),
  fed by an NPTS IMU at the floor IMU's rate: the publisher then replays a synthetic road test
  (``npts_roll.sim.road_test``, the paper's parameters) and publishes ``npts/imu`` right after
  ``floor/imu`` with the same stamp, so the filter's updates are real ones, not gated outliers.
  Its latency is taken on ``estimate/patient/accel`` (what a user of the estimate waits for: the
  floor row, its NPTS sample, the filter), with the same targets as ``node``;
* ``node_estimation_250``: the same with ``estimation.update_rate_hz`` 250 (one measurement update
  in four, the prediction still at every floor sample).

The publisher and this process take and publish raw CDR from their own wait sets too, so that
the measuring processes' share of the two cores stays small and the same for every target.

Targets: node p50 at most twice the relay's, p99 under 2 ms, no drops at 1 kHz, node CPU under
25 % of one core at 1 kHz (utime + stime from /proc/<pid>/stat over the measurement window).

    .venv/bin/python bench/bench_node_latency.py                 # 1 kHz and 5 kHz, 10 s each
    .venv/bin/python bench/bench_node_latency.py --seconds 3     # quick look

DDS stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) on its own domain
(ROS_DOMAIN_ID, default 64); every subprocess inherits both.

Transports (``--transports shm udpv4``): the same targets with Fast DDS's default transports
(shared memory between processes of one host, UDP otherwise) and with UDPv4 alone, alternated
(``--rounds``) so that both meet the same load. With ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
rmw_fastrtps keeps shared memory whatever ``FASTDDS_BUILTIN_TRANSPORTS`` says (measured: the same
segments appear in /dev/shm), so each run goes into a private network and mount namespace
(``unshare --net --mount``, root): only a loopback interface, a tmpfs of its own on /dev/shm, and
discovery range SUBNET, which there reaches loopback alone. Nothing leaves the namespace.

    sudo .venv/bin/python bench/bench_node_latency.py --transports shm udpv4 --rates 1000 --targets node
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# Inside the private network namespace of --transports (every role inherits it), where SUBNET
# reaches loopback alone; LOCALHOST would keep shared memory whatever FASTDDS_BUILTIN_TRANSPORTS says.
ISOLATED = os.environ.get("NPTS_BENCH_ISOLATED") == "1"
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET" if ISOLATED else "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", "64")

REPO = Path(__file__).resolve().parents[1]
CLK_TCK = os.sysconf("SC_CLK_TCK")
STAMP = struct.Struct("<iI")
#: Fast DDS files in /dev/shm at the end of each measurement (which transport was really in use).
SHM_FILES: list[int] = []


# --- roles run as subprocesses -------------------------------------------------------------------


def _imu_template(frame_id: str) -> tuple[bytearray, int]:
    """A serialized Imu and the offset of its 37 float64 fields (orientation first)."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu

    msg = Imu()
    msg.header.frame_id = frame_id
    msg.orientation_covariance[0] = -1.0
    slen = len(frame_id.encode()) + 1
    return bytearray(serialize_message(msg)), 4 + ((12 + slen + 7) & ~7)  # CDR: aligned after the header


class _Waiter:
    """Waits on a few subscriptions with one wait set, as rclpy's own ``wait_for_message`` does.

    The measuring processes use it instead of an executor, so that their own share of the two
    cores stays small and the same for every target.
    """

    def __init__(self, context: Any, subs: list[Any]) -> None:
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

        self.subs = subs
        self.wait_set = _rclpy.WaitSet(len(subs), 0, 0, 0, 0, 0, context.handle)

    def wait(self, timeout_s: float) -> None:
        ws = self.wait_set
        ws.clear_entities()
        for sub in self.subs:
            ws.add_subscription(sub.handle)
        ws.wait(int(timeout_s * 1e9))


def _road_samples(rate_hz: float, seconds: float) -> tuple[Any, Any]:
    """Floor and NPTS IMU samples (acc, gyro; FLU) of a synthetic road test with the paper's parameters."""
    from npts_roll.core.params import RollParams
    from npts_roll.sim.road_test import road_test

    rt = road_test(RollParams(), duration_s=min(seconds, 30.0) + 1.0, rate_hz=rate_hz, seed=31)
    return (rt.floor.acc, rt.floor.gyro), (rt.npts.acc, rt.npts.gyro)


def run_publisher(namespace: str, rate_hz: float, seconds: float, wait_s: float, *, npts: bool = False) -> None:
    """Publish Imu on <namespace>/floor/imu at rate_hz, stamped with the wall clock at publish.

    Serialized once; per sample only the stamp and three values are written into the bytes.
    With ``npts``, a road test's floor and NPTS samples (all six values), and ``npts/imu`` right
    after ``floor/imu`` with the same stamp.
    """
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Imu

    rclpy.init()
    node = rclpy.create_node("bench_imu_publisher")
    pub = node.create_publisher(Imu, f"{namespace}/floor/imu", qos_profile_sensor_data)
    npts_pub = node.create_publisher(Imu, f"{namespace}/npts/imu", qos_profile_sensor_data) if npts else None
    road = _road_samples(rate_hz, seconds) if npts else None
    deadline = time.monotonic() + wait_s
    while (pub.get_subscription_count() < 1 or (npts_pub is not None and npts_pub.get_subscription_count() < 1)) \
            and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # let the match settle on both sides
    raw, f64_at = _imu_template("floor_imu")
    raw_npts, _ = _imu_template("npts_imu")
    gyro_x_at, accel_y_at = f64_at + 13 * 8, f64_at + 26 * 8
    one, two, three = struct.Struct("<d"), struct.Struct("<2d"), struct.Struct("<3d")
    period = 1.0 / rate_hz
    n_total = round(rate_hz * seconds)
    start = time.perf_counter()
    sent = 0
    for i in range(n_total):
        target = start + i * period
        delay = target - time.perf_counter()
        if delay > 0:
            time.sleep(delay)  # behind schedule: publish at once, the average rate is kept
        if road is None:
            phase = 2.0 * math.pi * 9.0 * i * period
            one.pack_into(raw, gyro_x_at, 0.05 * math.sin(0.5 * phase))
            two.pack_into(raw, accel_y_at, 0.2 * math.cos(phase), 9.81 + 0.5 * math.sin(phase))
        else:
            k = i % road[0][0].shape[0]
            for buf, (acc, gyro) in ((raw, road[0]), (raw_npts, road[1])):
                three.pack_into(buf, gyro_x_at, *gyro[k])
                three.pack_into(buf, accel_y_at - 8, *acc[k])
        now = time.time_ns()
        STAMP.pack_into(raw, 4, now // 1_000_000_000, now % 1_000_000_000)
        pub.publish(bytes(raw))
        if npts_pub is not None:
            STAMP.pack_into(raw_npts, 4, now // 1_000_000_000, now % 1_000_000_000)
            npts_pub.publish(bytes(raw_npts))
        sent += 1
    elapsed = time.perf_counter() - start
    print(f"SENT {sent} {elapsed:.6f}", flush=True)
    time.sleep(0.5)
    node.destroy_node()
    rclpy.try_shutdown()


def _relay_qos() -> tuple[Any, Any]:
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

    out = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    sub = QoSProfile(depth=50, reliability=qos_profile_sensor_data.reliability,
                     durability=qos_profile_sensor_data.durability, history=qos_profile_sensor_data.history)
    return sub, out


def run_relay(namespace: str) -> None:
    """The bare rclpy relay: Imu in (sensor-data QoS, depth 50) -> AccelStamped out (reliable, 100).

    Written as rclpy's examples write a node: typed messages, a callback, ``rclpy.spin``.
    """
    import rclpy
    from geometry_msgs.msg import AccelStamped
    from rclpy.executors import ExternalShutdownException
    from sensor_msgs.msg import Imu

    rclpy.init()
    node = rclpy.create_node("bench_relay", namespace=namespace)
    out = AccelStamped()
    out.header.frame_id = "patient"
    sub_qos, out_qos = _relay_qos()
    pub = node.create_publisher(AccelStamped, "patient/accel", out_qos)

    def relay(msg: Imu) -> None:
        out.header.stamp = msg.header.stamp
        out.accel.linear = msg.linear_acceleration
        pub.publish(out)

    node.create_subscription(Imu, "floor/imu", relay, sub_qos)
    node.get_logger().info("bench relay ready")
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def run_raw_relay(namespace: str) -> None:
    """The floor of Python on rclpy: raw CDR in, the stamp copied into a raw AccelStamped, out.

    Waits on its one subscription with a wait set of its own, as roll_node's IMU thread does,
    and does no other work: what roll_node costs above this is the model and its messages.
    """
    import rclpy
    from geometry_msgs.msg import AccelStamped
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu

    rclpy.init()
    node = rclpy.create_node("bench_raw_relay", namespace=namespace)
    template = AccelStamped()
    template.header.frame_id = "patient"
    out = bytearray(serialize_message(template))
    sub_qos, out_qos = _relay_qos()
    pub = node.create_publisher(AccelStamped, "patient/accel", out_qos)
    sub = node.create_subscription(Imu, "floor/imu", lambda _raw: None, sub_qos, raw=True)
    waiter = _Waiter(node.context, [sub])
    take = sub.handle.take_message
    node.get_logger().info("bench raw relay ready")
    try:
        while rclpy.ok():
            waiter.wait(0.1)
            while (taken := take(Imu, True)) is not None:
                out[4:12] = taken[0][4:12]  # the stamp: int32 sec, uint32 nanosec after the header
                pub.publish(bytes(out))
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def _run_node_without_thread(namespace: str, *, events: bool) -> None:
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.experimental import EventsExecutor

    from npts_roll.ros.node import RollNode

    sys.setswitchinterval(0.0005)  # as the roll_node executable sets it
    name = "node_events" if events else "node_public"
    rclpy.init(args=[f"bench_{name}", "--ros-args", "-r", f"__ns:={namespace}"])
    node = RollNode(imu_thread=False)
    # EventsExecutor once delivered nothing under spin() and ignored SIGTERM: a spin_once loop.
    executor = EventsExecutor() if events else SingleThreadedExecutor()
    executor.add_node(node)
    node.get_logger().info(f"bench {name.replace('_', ' ')} ready")
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def run_node_public(namespace: str) -> None:
    """roll_node on rclpy's public API alone: the executor takes floor/imu, no IMU thread.

    What the node falls back to on an rclpy whose private API the IMU thread does not know
    (npts_roll.ros.imu_path); measured to show what the thread saves.
    """
    _run_node_without_thread(namespace, events=False)


def run_node_events(namespace: str) -> None:
    """roll_node without its IMU thread, spun by ``rclpy.experimental.EventsExecutor`` (public API)."""
    _run_node_without_thread(namespace, events=True)


RELAYS = {"relay": run_relay, "raw_relay": run_raw_relay, "node_public": run_node_public,
          "node_events": run_node_events}

# --- orchestration -------------------------------------------------------------------------------


class Proc:
    def __init__(self, cmd: list[str]) -> None:
        self.proc = subprocess.Popen(cmd, env=os.environ.copy(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, cwd=REPO)
        self.lines: list[str] = []
        self.reader = threading.Thread(target=lambda: self.lines.extend(iter(self.proc.stdout.readline, "")),  # type: ignore[union-attr]
                                       daemon=True)
        self.reader.start()

    def wait_for(self, text: str, timeout_s: float = 60.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in self.lines:
                if text in line:
                    return line
            if self.proc.poll() is not None and not any(text in line for line in self.lines):
                raise RuntimeError(f"{self.proc.args} exited {self.proc.returncode}:\n{''.join(self.lines)}")
            time.sleep(0.02)
        raise RuntimeError(f"no {text!r} from {self.proc.args}:\n{''.join(self.lines)}")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime (fields 14, 15 of stat(5))


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return math.nan


@dataclass
class Result:
    target: str
    rate_hz: float
    sent: int
    received: int
    p50_us: float
    p99_us: float
    max_us: float
    cpu_pct: float
    diag: dict[str, str]
    diag_active: dict[str, str]


class Listener:
    """This process: patient/accel latencies and the node's latest diagnostics.

    One wait set on the two subscriptions, taken in a loop (raw CDR for patient/accel, not
    deserialized), to keep the measuring process's own share of the machine small.
    """

    def __init__(self) -> None:
        import rclpy

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("bench_listener", context=self.context)
        self.latencies: list[int] = []
        self.diag: dict[str, str] = {}
        self.diag_active: dict[str, str] = {}
        self._subs: list[Any] = []
        self._waiter: _Waiter | None = None
        self._diag_name = ""

    def watch(self, namespace: str, accel_topic: str = "patient/accel") -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import AccelStamped
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        for sub in self._subs:
            self.node.destroy_subscription(sub)
        self.latencies = []
        self.diag = {}
        self.diag_active = {}
        self._diag_name = f"{namespace.strip('/')}/roll_node: pipeline"
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self._subs = [self.node.create_subscription(AccelStamped, f"{namespace}/{accel_topic}", lambda _m: None, qos, raw=True),
                      self.node.create_subscription(DiagnosticArray, "/diagnostics", lambda _m: None, 10)]
        self._waiter = _Waiter(self.context, self._subs)

    def spin_once(self, timeout_s: float) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import AccelStamped

        assert self._waiter is not None
        self._waiter.wait(timeout_s)
        accel, diag = self._subs
        while (taken := accel.handle.take_message(AccelStamped, True)) is not None:
            now = time.time_ns()
            # The stamp is the first field after the 4-byte encapsulation header.
            sec, nanosec = STAMP.unpack_from(taken[0], 4)
            self.latencies.append(now - (sec * 1_000_000_000 + nanosec))
        while (taken := diag.handle.take_message(DiagnosticArray, False)) is not None:
            for status in taken[0].status:
                if status.name == self._diag_name:
                    self.diag = {kv.key: kv.value for kv in status.values}
                    if float(self.diag.get("input_rate_hz", "0")) > 0.0:
                        self.diag_active = self.diag

    def spin_while(self, proc: Proc) -> None:
        while proc.proc.poll() is None:
            self.spin_once(0.01)

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.spin_once(0.01)

    def wait_publisher(self, timeout_s: float = 60.0) -> None:
        sub = self._subs[0]
        end = time.monotonic() + timeout_s
        while sub.get_publisher_count() < 1 and time.monotonic() < end:
            time.sleep(0.05)

    def close(self) -> None:
        import rclpy

        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def percentile(values: list[int], q: float) -> float:
    if not values:
        return math.nan
    s = sorted(values)
    return s[min(len(s) - 1, round(q / 100.0 * (len(s) - 1)))] / 1e3


def start_publisher(listener: Listener, namespace: str, rate_hz: float, seconds: float, *extra: str) -> Proc:
    """The paced floor IMU publisher on ``namespace`` (``extra``: more of its options), once ``listener``
    has matched the target's output and the first answer has come (or the publisher ended first):
    what comes after is the publishing window, over which CPU is measured."""
    listener.wait_publisher()
    pub = Proc([sys.executable, __file__, "--role", "publisher", "--namespace", namespace,
                "--rate", str(rate_hz), "--seconds", str(seconds), *extra])
    while not listener.latencies and pub.proc.poll() is None:
        listener.spin_once(0.001)
    return pub


def measure(listener: Listener, target: str, rate_hz: float, seconds: float, node_args: list[str]) -> Result:
    namespace = f"/bench_{target}"
    if target in RELAYS:
        cmd = [sys.executable, __file__, "--role", target, "--namespace", namespace]
        ready = f"bench {target.replace('_', ' ')} ready"
    else:
        if target == "node_journal":
            journal_dir = tempfile.mkdtemp(prefix="bench_journal_")
            node_args = [*node_args, "-p", f"trip.journal_dir:={journal_dir}", "-p", "trip.sync_period_s:=1.0"]
        if target.startswith("node_estimation"):
            node_args = [*node_args, "-p", "estimation.measure:=npts/imu"]
        if target == "node_estimation_250":
            node_args = [*node_args, "-p", "estimation.update_rate_hz:=250.0"]
        cmd = [sys.executable, "-m", "npts_roll.ros.node", "--ros-args", "-r", f"__ns:={namespace}", *node_args]
        ready = "npts_roll roll_node ready"
    estimating = target.startswith("node_estimation")
    listener.watch(namespace, "estimate/patient/accel" if estimating else "patient/accel")
    target_proc = Proc(cmd)
    try:
        target_proc.wait_for(ready)
        # CPU over the publishing window only: from the first sample to the last.
        pub = start_publisher(listener, namespace, rate_hz, seconds, *(["--npts"] if estimating else []))
        cpu0, t0 = cpu_seconds(target_proc.proc.pid), time.monotonic()
        listener.spin_while(pub)
        cpu1, t1 = cpu_seconds(target_proc.proc.pid), time.monotonic()
        SHM_FILES.append(sum(f.startswith("fastrtps_") for f in os.listdir("/dev/shm")) if Path("/dev/shm").is_dir() else 0)
        listener.spin_for(1.5)  # stragglers and one more diagnostics message
        sent_line = pub.wait_for("SENT")
        sent = int(sent_line.split()[1])
    finally:
        target_proc.stop()
    lat = listener.latencies
    return Result(target, rate_hz, sent, len(lat), percentile(lat, 50), percentile(lat, 99),
                  max(lat) / 1e3 if lat else math.nan, 100.0 * (cpu1 - cpu0) / (t1 - t0), dict(listener.diag),
                  dict(listener.diag_active))


_TRANSPORT_ENV = {"shm": "DEFAULT", "udpv4": "UDPv4"}
_ISOLATE = ("ip link set lo up && mount -t tmpfs tmpfs /dev/shm && exec \"$0\" \"$@\"")


def run_transports(args: argparse.Namespace) -> int:
    """The targets once per transport and round, each in a private network and mount namespace."""
    if os.geteuid() != 0:
        print("--transports needs root (unshare --net --mount)", file=sys.stderr)
        return 2
    rows: list[tuple[str, int, str]] = []
    load_before = os.getloadavg()[0]
    for round_ in range(args.rounds):
        for transport in args.transports:
            env = {**os.environ, "FASTDDS_BUILTIN_TRANSPORTS": _TRANSPORT_ENV[transport], "NPTS_BENCH_ISOLATED": "1"}
            cmd = ["unshare", "--net", "--mount", "--propagation", "private", "sh", "-c", _ISOLATE, sys.executable,
                   __file__, "--seconds", str(args.seconds), "--rates", *map(str, args.rates),
                   "--targets", *args.targets]
            print(f"... round {round_ + 1}: {transport} (FASTDDS_BUILTIN_TRANSPORTS={env['FASTDDS_BUILTIN_TRANSPORTS']})",
                  flush=True)
            done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
            table = [line for line in done.stdout.splitlines()
                     if line.split() and line.split()[0] in (*args.targets, "target", "shm_files")]
            rows += [(transport, round_, line) for line in table]
            if done.returncode not in (0, 1):
                print(done.stdout[-2000:] + done.stderr[-2000:], file=sys.stderr)
                return 2
    load = max(load_before, os.getloadavg()[0])
    print(f"\nload average {load:.2f} (1 min, the larger of start and end)")
    header = next((line for _, _, line in rows if line.split()[0] == "target"), "")
    print(f"{'transport':<10} {'round':>5} {header}")
    for transport, round_, line in rows:
        if line.split()[0] != "target":
            print(f"{transport:<10} {round_ + 1:>5} {line}")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--role", choices=["bench", "publisher", *RELAYS], default="bench")
    parser.add_argument("--namespace", default="/bench")
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--rates", type=float, nargs="+", default=[1000.0, 5000.0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--wait", type=float, default=30.0)
    parser.add_argument("--npts", action="store_true", help="publisher: a road test's floor and NPTS IMUs")
    parser.add_argument("--targets", nargs="+", choices=[*RELAYS, "node", "node_journal", "node_estimation",
                                                          "node_estimation_250"],
                        default=["relay", "raw_relay", "node"],
                        help="what to measure (the checks need relay and node)")
    parser.add_argument("--transports", nargs="+", choices=sorted(_TRANSPORT_ENV), default=None,
                        help="compare Fast DDS's default transports (shared memory) with UDPv4 alone (root)")
    parser.add_argument("--rounds", type=int, default=2, help="with --transports: alternations of the transports")
    args = parser.parse_args()
    if args.transports:
        return run_transports(args)
    if args.role == "publisher":
        run_publisher(args.namespace, args.rate, args.seconds, args.wait, npts=args.npts)
        return 0
    if args.role in RELAYS:
        RELAYS[args.role](args.namespace)
        return 0

    listener = Listener()
    results: list[Result] = []
    load_before = os.getloadavg()[0]
    try:
        for rate in args.rates:
            for target in args.targets:
                print(f"... {target} at {rate:g} Hz for {args.seconds:g} s", flush=True)
                results.append(measure(listener, target, rate, args.seconds, []))
    finally:
        listener.close()

    load = max(load_before, os.getloadavg()[0])
    print()
    if ISOLATED:
        print(f"shm_files {max(SHM_FILES, default=0)} Fast DDS files in this namespace's /dev/shm while measuring")
    note = ": UNDER LOAD, the figures are not a quiet machine's" if load > 2 else ""
    print(f"load average {load:.2f} (1 min, the larger of start and end){note}")
    print(f"{'target':<19} {'rate_hz':>8} {'sent':>7} {'recv':>7} {'drops':>6} {'p50_us':>8} {'p99_us':>8} "
          f"{'max_us':>9} {'cpu_%':>6} {'lag_drop':>8} {'proc_mean_us':>12} {'proc_max_us':>11}")
    for r in results:
        d, a = r.diag, r.diag_active
        print(f"{r.target:<19} {r.rate_hz:>8.0f} {r.sent:>7} {r.received:>7} {r.sent - r.received:>6} {r.p50_us:>8.0f} "
              f"{r.p99_us:>8.0f} {r.max_us:>9.0f} {r.cpu_pct:>6.1f} {d.get('dropped.lag', '-'):>8} "
              f"{a.get('processing_mean_us', '-'):>12} {a.get('processing_max_us', '-'):>11}")
    print()
    by = {(r.target, r.rate_hz): r for r in results}
    ok = True
    for rate in args.rates:
        if ("relay", rate) not in by or ("node", rate) not in by:
            continue
        relay, node = by[("relay", rate)], by[("node", rate)]
        ratio = node.p50_us / relay.p50_us
        if ("raw_relay", rate) in by:
            raw = by[("raw_relay", rate)]
            print(f"  {rate:>6.0f} Hz  info  p50 node/raw_relay {node.p50_us / raw.p50_us:.2f}, "
                  f"cpu node/raw_relay {node.cpu_pct / max(raw.cpu_pct, 1e-9):.2f}")
        checks = [(f"p50 node/relay {ratio:.2f} <= 2", ratio <= 2.0), (f"p99 {node.p99_us:.0f} us < 2000", node.p99_us < 2000)]
        if rate == 1000.0:
            checks += [(f"drops {node.sent - node.received} == 0", node.sent == node.received),
                       (f"cpu {node.cpu_pct:.1f} % < 25", node.cpu_pct < 25.0)]
        for text, passed in checks:
            ok &= passed
            print(f"  {rate:>6.0f} Hz  {'PASS' if passed else 'MISS'}  {text}")
        for est_target in ("node_estimation", "node_estimation_250"):
            if (est_target, rate) not in by:
                continue
            ne = by[(est_target, rate)]
            print(f"  {rate:>6.0f} Hz  info  {est_target} (latency on estimate/patient/accel): p50 "
                  f"{ne.p50_us / node.p50_us:.2f}, p99 {ne.p99_us / node.p99_us:.2f}, cpu "
                  f"{ne.cpu_pct / max(node.cpu_pct, 1e-9):.2f} of the node without")
            checks_e = [(f"{est_target} p99 {ne.p99_us:.0f} us < 2000", ne.p99_us < 2000),
                        (f"{est_target} drops {ne.sent - ne.received} == 0", ne.sent == ne.received)]
            if rate == 1000.0:
                checks_e.append((f"{est_target} cpu {ne.cpu_pct:.1f} % < 25", ne.cpu_pct < 25.0))
            for text, passed in checks_e:
                ok &= passed
                print(f"  {rate:>6.0f} Hz  {'PASS' if passed else 'MISS'}  {text}")
        if ("node_journal", rate) in by:
            nj = by[("node_journal", rate)]
            print(f"  {rate:>6.0f} Hz  info  with a journal: p50 {nj.p50_us / node.p50_us:.2f}, p99 "
                  f"{nj.p99_us / node.p99_us:.2f}, cpu {nj.cpu_pct / max(node.cpu_pct, 1e-9):.2f} of the node without")
            for text, passed in ((f"node_journal p99 {nj.p99_us:.0f} us < 2000", nj.p99_us < 2000),
                                 (f"node_journal drops {nj.sent - nj.received} == 0", nj.sent == nj.received)):
                ok &= passed
                print(f"  {rate:>6.0f} Hz  {'PASS' if passed else 'MISS'}  {text}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
