"""The terminal monitor's subscriber: the node's topics in, plain values out to a MonitorView.

Kept apart from :mod:`npts_roll.ros.monitor` (the view, ROS-free) and from the node, so the
monitor and the node do not import each other.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions, install_signal_handlers
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ..io import topics
from ..io.topics import join_namespace
from .monitor import MonitorView
from .node import NS_PER_S
from .startup import joining


class MonitorNode(Node):
    """Subscribes to the node's topics as a UI would, from the names in :mod:`npts_roll.io.topics`."""

    def __init__(self, view: MonitorView, namespace: str = "", **kwargs: Any) -> None:
        super().__init__(f"npts_roll_monitor_{os.getpid()}", **kwargs)
        self.view = view
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        # Per-sample outputs are read best effort: a slow terminal must not slow the node down.
        self.create_subscription(AccelStamped, join_namespace(namespace, topics.PATIENT_ACCEL), self._on_accel,
                                 qos_profile_sensor_data)
        for key, topic in topics.PSD_TOPICS.items():
            self.create_subscription(Float64MultiArray, join_namespace(namespace, topic), self._psd_callback(key), latched)
        self.create_subscription(JointState, join_namespace(namespace, topics.VIBRATION_PATIENT), self._on_metrics, latched)
        self.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, self._on_diagnostics, reliable)

    def _on_accel(self, msg: AccelStamped) -> None:
        self.view.on_accel(msg.header.stamp.sec * NS_PER_S + msg.header.stamp.nanosec)

    def _psd_callback(self, key: str) -> Callable[[Float64MultiArray], None]:
        return lambda msg: self._on_psd(key, msg)

    def _on_psd(self, key: str, msg: Float64MultiArray) -> None:
        dims = [(d.label, int(d.size), int(d.stride)) for d in msg.layout.dim]
        self.view.on_psd(key, dims, msg.data, int(msg.layout.data_offset))

    def _on_metrics(self, msg: JointState) -> None:
        self.view.on_metrics(list(msg.name), list(msg.position))

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            level = status.level[0] if isinstance(status.level, bytes) else int(status.level)
            self.view.on_diagnostics(status.name, level, status.message, {kv.key: kv.value for kv in status.values})


def spin_monitor(
    view: MonitorView,
    *,
    namespace: str,
    period_s: float,
    timeout_s: float | None,
    once: bool,
    emit: Callable[[str], None],
    ros_args: Sequence[str] = (),
) -> bool:
    """Spin until ``view`` is complete (``once``) or the timeout; emit a report every period.

    Returns whether the view saw every topic at least once.
    """
    context = rclpy.Context()
    # rclpy's handlers once the participant is made; while DDS joins a signal ends the process at once.
    rclpy.init(args=["npts-roll monitor", "--ros-args", *ros_args] if ros_args else None, context=context,
               signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        with joining("npts-roll monitor"):
            node = MonitorNode(view, namespace, context=context)
        install_signal_handlers(SignalHandlerOptions.ALL)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        start = time.monotonic()
        next_report = start + period_s
        while context.ok():
            executor.spin_once(timeout_sec=0.05)
            now = time.monotonic()
            if once and view.complete():
                emit(view.report())
                return True
            if not once and now >= next_report:
                emit(view.report())
                next_report += period_s
            if timeout_s is not None and now - start >= timeout_s:
                if not once:
                    emit(view.report())
                return view.complete()
        return view.complete()
    except (KeyboardInterrupt, ExternalShutdownException):
        return view.complete()
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)

