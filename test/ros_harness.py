"""The roll_node harness shared by the ROS test files: the node as a subprocess, this process's
side (one rclpy context and executor), a client of one node namespace, and floor IMU samples of
known content.

A helper module, not a test file: test files import it, never each other.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from npts_roll.core.conditioning import ConditioningConfig
from npts_roll.io import topics
from npts_roll.sim.imu_sim import floor_imu
from npts_roll.sim.roadgen import sines_motion

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
#: Generous: a loaded 2-core machine needs ~5 s to import numba, scipy and rclpy.
START_TIMEOUT_S = 60.0
T0_NS = 1_700_000_000_000_000_000

# Sample rate and Welch settings of the tests: fs / nfft = 1 Hz bins, 12 Hz heave dominant.
FS_HZ = 256.0
PSD_ARGS = ["psd.nperseg:=128", "psd.noverlap:=64", "psd.nfft:=256", "psd.n_segments:=8", "psd_rate_hz:=5.0"]
# Reliable and deep enough for a burst of every sample of a test: the comparison must be lossless.
LOSSLESS_ARGS = ["imu_qos_reliability:=reliable", "imu_qos_depth:=4000", "output_qos_depth:=4000"]


# --- the node as a subprocess --------------------------------------------------------------------


class NodeProcess:
    """A roll_node subprocess with its merged stdout/stderr collected by a reader thread."""

    def __init__(self, cmd: Sequence[str]) -> None:
        # The environment (ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE from conftest) is inherited
        # explicitly, so the node shares this test process's private domain.
        self.proc = subprocess.Popen(list(cmd), env=os.environ.copy(), stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, cwd=REPO)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in iter(self.proc.stdout.readline, ""):
            self.lines.append(line)

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def wait_for(self, text: str, timeout_s: float = START_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(text in line for line in self.lines):
                return
            if self.proc.poll() is not None:
                self._reader.join(timeout=5)
                if any(text in line for line in self.lines):
                    return
                raise AssertionError(f"node exited with {self.proc.returncode} before {text!r}:\n{self.output}")
            time.sleep(0.05)
        raise AssertionError(f"no {text!r} within {timeout_s} s:\n{self.output}")

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            code = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)
            raise AssertionError(f"node ignored signal {sig}:\n{self.output}") from None
        self._reader.join(timeout=5)
        return code


def node_command(namespace: str, *params: str, params_files: Sequence[Path] = ()) -> list[str]:
    cmd = [sys.executable, "-m", "npts_roll.ros.node", "--ros-args", "-r", f"__ns:={namespace}"]
    for path in params_files:
        cmd += ["--params-file", str(path)]
    for p in params:
        cmd += ["-p", p]
    return cmd


# --- this process's side -------------------------------------------------------------------------


class Harness:
    """A test node with one executor; ``spin_until`` drives it from the test thread."""

    def __init__(self, name: str) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        from npts_roll.ros.startup import check_segments

        # A participant that would hang on a never-initialised shared-memory segment fails the
        # test at once, naming it, instead of hanging the run; the suite removes nothing there.
        check_segments(f"test harness {name}", remove=False)
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_until(self, done: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.02)

    def call(self, future: Any, timeout_s: float = 20.0) -> Any:
        self.spin_until(future.done, timeout_s, "a service response")
        return future.result()

    def close(self) -> None:
        import rclpy

        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@dataclass
class Outputs:
    """Everything the node published in one namespace, keyed by stamp where it has one."""

    npts: dict[int, Any] = field(default_factory=dict)
    patient: dict[int, Any] = field(default_factory=dict)
    state: dict[int, Any] = field(default_factory=dict)
    psd: dict[str, Any] = field(default_factory=dict)
    metrics: list[Any] = field(default_factory=list)
    diagnostics: list[Any] = field(default_factory=list)
    duplicates: int = 0

    def clear(self) -> None:
        self.npts.clear()
        self.patient.clear()
        self.state.clear()
        self.psd.clear()
        self.metrics.clear()
        self.diagnostics.clear()


def stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


class Client:
    """Publisher of floor/imu and subscriber of every output of one node namespace."""

    def __init__(self, harness: Harness, namespace: str) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import AccelStamped
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Imu, JointState
        from std_msgs.msg import Float64MultiArray

        self.h = harness
        self.ns = namespace
        self.out = Outputs()
        node = harness.node
        deep = QoSProfile(depth=4000, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.imu_pub = node.create_publisher(Imu, f"{namespace}/{topics.IMU}", deep)
        self.subs = [
            node.create_subscription(AccelStamped, f"{namespace}/{topics.NPTS_ACCEL}", self._keyed(self.out.npts), deep),
            node.create_subscription(AccelStamped, f"{namespace}/{topics.PATIENT_ACCEL}", self._keyed(self.out.patient),
                                     deep),
            node.create_subscription(JointState, f"{namespace}/{topics.NPTS_STATE}", self._keyed(self.out.state), deep),
            node.create_subscription(JointState, f"{namespace}/{topics.VIBRATION_PATIENT}", self.out.metrics.append,
                                     latched),
            node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, self._on_diag, 10),
        ]
        for key, topic in topics.PSD_TOPICS.items():
            self.subs.append(node.create_subscription(Float64MultiArray, f"{namespace}/{topic}",
                                                      lambda m, key=key: self.out.psd.__setitem__(key, m), latched))
        self.diag_name = topics.diagnostic_name(f"{namespace.strip('/')}/{topics.NODE_NAME}")

    def _keyed(self, store: dict[int, Any]) -> Callable[[Any], None]:
        def put(msg: Any) -> None:
            key = stamp_ns(msg)
            if key in store:
                self.out.duplicates += 1
            store[key] = msg

        return put

    def _on_diag(self, msg: Any) -> None:
        self.out.diagnostics += [s for s in msg.status if s.name == self.diag_name]

    def _graph(self) -> dict[str, set[bytes]]:
        """GIDs the graph lists, per topic: the node's IMU subscription and its three outputs."""
        g = self.h.node
        graph = {topics.IMU: {bytes(i.endpoint_gid) for i in g.get_subscriptions_info_by_topic(f"{self.ns}/{topics.IMU}")}}
        for topic in (topics.NPTS_ACCEL, topics.PATIENT_ACCEL, topics.NPTS_STATE):
            graph[topic] = {bytes(i.endpoint_gid) for i in g.get_publishers_info_by_topic(f"{self.ns}/{topic}")}
        return graph

    def endpoints(self) -> frozenset[bytes]:
        """The node's endpoints the graph lists now (after a SIGKILL they linger until their lease ends)."""
        return frozenset().union(*self._graph().values())

    def wait_connected(self, timeout_s: float = START_TIMEOUT_S, stale: frozenset[bytes] = frozenset()) -> None:
        """Discovery both ways, as we see it and as the node's diagnostics say it sees us: the node
        subscribes to our IMU and publishes to us.

        ``stale``: endpoints of a node killed in this namespace. Until their DDS lease expires the
        graph still lists them and the matched counts include them, so a count of one can be the dead
        node's subscription and samples sent then reach nobody. Wait for a fresh endpoint on every topic
        and for as many matches as the graph lists endpoints.
        """
        pubs = [self.subs[i] for i in range(3)]

        def ready() -> bool:
            graph = self._graph()
            counts = [self.imu_pub.get_subscription_count()] + [s.get_publisher_count() for s in pubs]
            listed = [graph[topics.IMU]] + [graph[t] for t in (topics.NPTS_ACCEL, topics.PATIENT_ACCEL, topics.NPTS_STATE)]
            return all(gids - stale and n >= len(gids) for gids, n in zip(listed, counts, strict=True))

        start = time.monotonic()
        seen = len(self.out.diagnostics)
        self.h.spin_until(ready, timeout_s, f"discovery of {self.ns}")
        # Discovery is two one-way matches: our counts say we see the node, not that the node sees
        # us, and until its publishers match our readers it does not publish (and the answers are
        # lost). Its diagnostics say what it has matched; wait for a period that says all four.
        keys = [topics.DIAG_IMU_PUBLISHERS] + [topics.DIAG_SUBSCRIBERS_PREFIX + t
                                               for t in (topics.NPTS_ACCEL, topics.PATIENT_ACCEL, topics.NPTS_STATE)]

        def node_sees_us() -> bool:
            for status in self.out.diagnostics[seen:]:
                values = {kv.key: kv.value for kv in status.values}
                if all(int(values.get(k, "0")) >= 1 for k in keys):
                    return True
            return False

        self.h.spin_until(node_sees_us, max(timeout_s - (time.monotonic() - start), 5.0),
                          f"the node's diagnostics to list {self.ns}'s endpoints")
        # The node looks at its publishers' matched events every imu_path.EVENTS_PERIOD_NS; let it.
        self.h.spin_until(after(0.3), 2.0, "settling")

    def publish(self, stamps: np.ndarray, acc: np.ndarray, gyro: np.ndarray, frame_id: str = "floor_imu") -> None:
        from sensor_msgs.msg import Imu

        msg = Imu()
        msg.header.frame_id = frame_id
        msg.orientation_covariance[0] = -1.0  # REP-145: no orientation
        for i in range(stamps.size):
            s = int(stamps[i])
            msg.header.stamp.sec = s // 1_000_000_000
            msg.header.stamp.nanosec = s % 1_000_000_000
            msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = (float(v) for v in acc[i])
            msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = (float(v) for v in gyro[i])
            self.imu_pub.publish(msg)
            if i % 50 == 49:
                self.h.executor.spin_once(timeout_sec=0.0)

    def close(self) -> None:
        """Drop this client's endpoints from the shared harness node (a client per test)."""
        for sub in self.subs:
            self.h.node.destroy_subscription(sub)
        self.h.node.destroy_publisher(self.imu_pub)

    def latest_diag(self) -> dict[str, str]:
        return {kv.key: kv.value for kv in self.out.diagnostics[-1].values} if self.out.diagnostics else {}


def after(seconds: float) -> Callable[[], bool]:
    end = time.monotonic() + seconds
    return lambda: time.monotonic() >= end


def samples(n: int, start_ns: int, *, seed: int = 3, nan_at: Sequence[int] = ()) -> tuple[np.ndarray, np.ndarray,
                                                                                          np.ndarray]:
    """Floor IMU samples at FS_HZ: heave 12 Hz dominant, sway 3 Hz, roll 7 Hz (known content)."""
    t = np.arange(n) / FS_HZ
    rng = np.random.default_rng(seed)
    motion = sines_motion(t, heave=[(12.0, 2.0), (30.0, 0.1)], sway=[(3.0, 0.3)], roll=[(7.0, 3.0)], rng=rng)
    acc, gyro = floor_imu(motion.zdd_m_s2, motion.ydd_m_s2, motion.theta_rad, motion.thetad_rad_s,
                          ConditioningConfig())
    acc = acc.copy()
    for i in nan_at:
        acc[i, 1] = np.nan
    stamps = start_ns + np.round(t * 1e9).astype(np.int64)
    return stamps, acc, gyro


#: The line `npts-roll dashboard` prints once both its servers listen.
DASHBOARD_READY = re.compile(r"page http://localhost:(\d+)/ ; Foxglove ws://localhost:(\d+)")


@dataclass
class DashboardPage:
    """A `npts-roll dashboard` subprocess on loopback, seen from its page's HTTP side."""

    proc: NodeProcess
    port: int

    @property
    def origin(self) -> str:
        return f"http://localhost:{self.port}"

    def request(self, path: str, body: bytes = b"", headers: dict[str, str] | None = None) -> tuple[int, str]:
        """POST ``body`` to ``path``: the status and the answer's text, refusals included."""
        request = urllib.request.Request(f"{self.origin}{path}", data=body, method="POST", headers=headers or {})
        try:
            with urllib.request.urlopen(request, timeout=30) as response:
                return response.status, response.read().decode()
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read().decode()

    def config(self) -> dict[str, Any]:
        with urllib.request.urlopen(f"{self.origin}/config.json", timeout=30) as response:
            return json.loads(response.read())


def dashboard_pages(ns: str, *extra: str, page: type[DashboardPage] = DashboardPage) -> Iterator[DashboardPage]:
    """One dashboard of namespace ``ns`` with options ``extra``, stopped with SIGTERM after use."""
    proc = NodeProcess([sys.executable, "-m", "npts_roll.cli.main", "dashboard", "--namespace", ns, "--port", "0",
                        "--foxglove-port", "0", *extra])
    try:
        proc.wait_for("npts-roll dashboard: page")
        match = next(m for line in proc.lines if (m := DASHBOARD_READY.search(line)))
        yield page(proc, int(match[1]))
    finally:
        proc.stop(signal.SIGTERM)
