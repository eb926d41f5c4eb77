"""Raw subscriptions to every topic of the node's contract, handed on as plain bytes.

The ROS side of ``npts-roll dashboard``: one subscription per topic of
:data:`npts_roll.io.topics.TYPES` under a namespace, each taken as serialized CDR
(``create_subscription(..., raw=True)``), and every message handed to a plain callback as
``(topic, type, cdr bytes, receive time ns)``. Nothing is decoded here and nothing of the
dashboard is imported: whatever serves the messages (a Foxglove server, a web page) fans them out
to its clients, so the node sees one set of subscriptions however many clients there are.

QoS. The low-rate topics (spectra, metrics) are read as the node offers them, reliable and
transient local, so a dashboard started after the node gets the current spectra at once;
``/diagnostics`` reliable. The per-sample topics (``npts/accel``, ``patient/accel``,
``npts/state``, 1 kHz) and the floor IMU are read best effort, as the terminal monitor reads them:
a reliable reader makes the node's writer keep and resend samples for it, and a slow dashboard
must not cost the node anything.

Taking the messages. At 1 kHz the four per-sample topics bring 4000 messages a second; rclpy's
executors rebuild a wait set of every entity for each one they take (0.6 ms of a core per message
measured for the node, :mod:`npts_roll.ros.imu_path`). :func:`spin_tap` waits on one wait set of
the subscriptions and takes every queued message of each, through the same private rclpy calls
as the node's IMU thread, checked the same way (:func:`npts_roll.ros.imu_path.private_api_problem`);
on another rclpy it spins an executor over the raw callbacks instead (the same messages, more CPU).
"""

from __future__ import annotations

import contextlib
import importlib
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from ..io import topics
from .imu_path import private_api_problem

#: (fully qualified topic, message type, CDR bytes, receive time [ns since the epoch]).
OnMessage = Callable[[str, str, bytes, int], None]
#: How long one wait lasts before the loop looks at its stop condition and ticks [ns].
WAIT_NS = 100_000_000
#: Most queued messages taken from one subscription per wake (the others get their turn).
TAKE_MAX = 256


@dataclass(frozen=True)
class TappedTopic:
    """One topic of the contract as the tap subscribes to it."""

    name: str  # fully qualified
    msgtype: str  # "pkg/msg/Name"
    qos: topics.QosSpec


def tapped_topics(namespace: str, *, output_qos: topics.QosSpec = topics.OUTPUT_QOS) -> list[TappedTopic]:
    """Every topic of the node's contract under ``namespace``, with the QoS the tap reads it with."""
    low = topics.low_rate_qos(output_qos)
    per_sample = topics.QosSpec("best_effort", output_qos.depth)
    qos: dict[str, topics.QosSpec] = {
        topics.IMU: topics.QosSpec("best_effort", topics.IMU_QOS.depth),
        topics.NPTS_ACCEL: per_sample,
        topics.PATIENT_ACCEL: per_sample,
        topics.NPTS_STATE: per_sample,
        topics.VIBRATION_PATIENT: low,
        topics.DIAGNOSTICS: topics.DIAGNOSTICS_QOS,
        **{topic: low for topic in topics.PSD_TOPICS.values()},
    }
    return [TappedTopic(topics.join_namespace(namespace, topic), msgtype, qos[topic])
            for topic, msgtype in topics.TYPES.items()]


def _message_class(msgtype: str) -> Any:
    package, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def _qos(spec: topics.QosSpec) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=spec.depth,
        reliability=ReliabilityPolicy.RELIABLE if spec.reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if spec.durability == "transient_local"
        else DurabilityPolicy.VOLATILE,
    )


class TopicTap(Node):
    """A node with one raw subscription per tapped topic; ``on_message`` gets every message."""

    def __init__(self, tapped: Sequence[TappedTopic], on_message: OnMessage, **kwargs: Any) -> None:
        super().__init__(f"npts_roll_dashboard_{os.getpid()}", **kwargs)
        self.tapped = list(tapped)
        self.on_message = on_message
        self.subscriptions_by_topic: list[tuple[TappedTopic, Any, Any]] = []
        for t in self.tapped:
            cls = _message_class(t.msgtype)
            sub = self.create_subscription(cls, t.name, self._callback(t), _qos(t.qos), raw=True)
            self.subscriptions_by_topic.append((t, cls, sub))

    def _callback(self, t: TappedTopic) -> Callable[[bytes], None]:
        def deliver(raw: bytes) -> None:
            self.on_message(t.name, t.msgtype, raw, time.time_ns())

        return deliver


def _spin_wait_set(node: TopicTap, context: Any, keep_going: Callable[[], bool], on_tick: Callable[[int], None]) -> None:
    """Wait on every subscription at once and take what is queued, raw (see the module docstring)."""
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    subs = node.subscriptions_by_topic
    with contextlib.ExitStack() as held:  # in use: not destroyed under the loop
        held.enter_context(context.handle)
        for _, _, sub in subs:
            held.enter_context(sub.handle)
        wait_set = _rclpy.WaitSet(len(subs), 0, 0, 0, 0, 0, context.handle)
        takes = [(t, cls, sub.handle.take_message) for t, cls, sub in subs]
        while context.ok() and keep_going():
            wait_set.clear_entities()
            for _, _, sub in subs:
                wait_set.add_subscription(sub.handle)
            wait_set.wait(WAIT_NS)
            for t, cls, take in takes:
                for _ in range(TAKE_MAX):
                    taken = take(cls, True)
                    if taken is None:
                        break
                    node.on_message(t.name, t.msgtype, taken[0], time.time_ns())
            on_tick(time.time_ns())


def spin_tap(
    tapped: Sequence[TappedTopic],
    on_message: OnMessage,
    *,
    on_tick: Callable[[int], None] = lambda now_ns: None,
    on_ready: Callable[[], None] = lambda: None,
    keep_going: Callable[[], bool] = lambda: True,
    ros_args: Sequence[str] = (),
) -> str:
    """Subscribe to ``tapped`` and deliver messages until ``keep_going`` says no or an interrupt.

    ``on_tick`` is called at least every 0.1 s with the wall clock [ns], from the same thread as
    ``on_message``. rclpy's signal handlers are not installed: SIGINT and SIGTERM reach the caller
    as its own exceptions (the command line's), and the node is destroyed on the way out.
    Returns how messages were taken ("wait set" or the reason for the executor fallback).
    """
    context = rclpy.Context()
    rclpy.init(args=["npts-roll dashboard", "--ros-args", *ros_args] if ros_args else None, context=context,
               signal_handler_options=SignalHandlerOptions.NO)
    node: TopicTap | None = None
    problem = private_api_problem()
    try:
        node = TopicTap(tapped, on_message, context=context)
        on_ready()
        if not problem:
            _spin_wait_set(node, context, keep_going, on_tick)
            return "wait set"
        node.get_logger().warning(f"taking messages through an executor: {problem}")
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        while context.ok() and keep_going():
            executor.spin_once(timeout_sec=WAIT_NS / 1e9)
            on_tick(time.time_ns())
        return problem
    except ExternalShutdownException:
        return problem or "wait set"
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
