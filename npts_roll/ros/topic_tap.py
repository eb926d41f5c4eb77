"""Raw subscriptions to every topic of the node's contract, handed on as plain bytes.

The ROS side of ``npts-roll dashboard``: one subscription per topic of
:data:`npts_roll.io.topics.TYPES` under a namespace, each taken as serialized CDR
(``create_subscription(..., raw=True)``), and every message handed to a plain callback as
``(topic, type, cdr bytes, receive time ns)``. Nothing is decoded here and nothing of the
dashboard is imported: whatever serves the messages (a Foxglove server, a web page) fans them out
to its clients, so the node sees one set of subscriptions however many clients there are.

QoS. The low-rate topics (spectra, metrics, ``trip/current``) are read as the node offers them, reliable and
transient local, so a dashboard started after the node gets the current spectra at once;
``/diagnostics`` reliable. The per-sample topics (``npts/accel``, ``patient/accel``,
``npts/state``, 1 kHz) and the floor IMU are read best effort, as the terminal monitor reads them:
a reliable reader makes the node's writer keep and resend samples for it, and a slow dashboard
must not cost the node anything.

On demand. ``floor/imu`` (the sensor's rate) and ``npts/state`` are not drawn by the page; they
are subscribed only while a client wants them (``wanted``, looked at twice a second), so that
with no Foxglove client on them the dashboard takes half the messages and the node publishes
no ``npts/state`` for it (the node publishes a per-sample topic only while it has a subscriber).

Taking the messages. At 1 kHz the four per-sample topics bring 4000 messages a second; rclpy's
executors rebuild a wait set of every entity for each one they take (0.6 ms of a core per message
measured for the node, :mod:`npts_roll.ros.imu_path`). :func:`spin_tap` waits on one wait set of
the subscriptions and takes every queued message of each, through the same private rclpy calls
as the node's IMU thread, checked the same way (:func:`npts_roll.ros.imu_path.private_api_problem`);
on another rclpy it spins an executor over the raw callbacks instead (the same messages, more CPU).
"""

from __future__ import annotations

import importlib
import os
import time
from collections.abc import Callable, Sequence, Set
from dataclasses import dataclass
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from ..core.errors import ParameterError
from ..io import topics
from .imu_path import private_api_problem
from .startup import joining

#: (fully qualified topic, message type, CDR bytes, receive time [ns since the epoch]).
OnMessage = Callable[[str, str, bytes, int], None]
#: How long one wait lasts before the loop looks at its stop condition and ticks [ns].
WAIT_NS = 100_000_000
#: Most queued messages taken from one subscription per wake (the others get their turn).
TAKE_MAX = 256
#: How often the on-demand subscriptions are brought in line with what is wanted [ns].
DEMAND_PERIOD_NS = 500_000_000
#: After a wake that took messages, the loop lets more queue up for this long [s]: 4 kHz of
#: per-sample messages are then taken in about 100 wakes a second instead of 4000 (each wake
#: rebuilds the wait set and looks at every subscription), for at most 10 ms more delay on a
#: display. The per-sample queues (depth 100 at 1 kHz) hold ten times that.
BATCH_S = 0.01


@dataclass(frozen=True)
class TappedTopic:
    """One topic of the contract as the tap subscribes to it."""

    name: str  # fully qualified
    msgtype: str  # "pkg/msg/Name"
    qos: topics.QosSpec
    on_demand: bool = False  # subscribed only while wanted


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
        topics.TRIP_CURRENT: low,  # published as the spectra are: reliable, transient local, depth 1
        topics.DIAGNOSTICS: topics.DIAGNOSTICS_QOS,
        **{topic: low for topic in topics.PSD_TOPICS.values()},
    }
    on_demand = {topics.IMU, topics.NPTS_STATE}
    missing = set(topics.TYPES) - set(qos)
    if missing:  # a topic added to the contract without the QoS to read it with
        raise ParameterError(f"no tap QoS for {', '.join(sorted(missing))}")
    return [TappedTopic(topics.join_namespace(namespace, topic), msgtype, qos[topic], topic in on_demand)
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
    """A node with one raw subscription per tapped topic; ``on_message`` gets every message.

    Every subscription is created and destroyed by the thread that takes its messages, so none
    is destroyed under a wait.
    """

    def __init__(self, tapped: Sequence[TappedTopic], on_message: OnMessage, **kwargs: Any) -> None:
        super().__init__(f"npts_roll_dashboard_{os.getpid()}", **kwargs)
        self.tapped = list(tapped)
        self.on_message = on_message
        self.active: dict[str, tuple[TappedTopic, Any, Any]] = {}
        self.set_wanted(set())

    def set_wanted(self, wanted: Set[str]) -> bool:
        """Subscribe to every topic that is not on demand and to the wanted ones; True if that changed."""
        changed = False
        for t in self.tapped:
            want = not t.on_demand or t.name in wanted
            if want and t.name not in self.active:
                cls = _message_class(t.msgtype)
                self.active[t.name] = (t, cls, self.create_subscription(cls, t.name, self._callback(t), _qos(t.qos),
                                                                        raw=True))
                changed = True
            elif not want and t.name in self.active:
                self.destroy_subscription(self.active.pop(t.name)[2])
                changed = True
        return changed

    def _callback(self, t: TappedTopic) -> Callable[[bytes], None]:
        def deliver(raw: bytes) -> None:
            self.on_message(t.name, t.msgtype, raw, time.time_ns())

        return deliver


def _spin_wait_set(node: TopicTap, context: Any, keep_going: Callable[[], bool], on_tick: Callable[[int], None],
                   wanted: Callable[[], Set[str]]) -> None:
    """Wait on every subscription at once and take what is queued, raw (see the module docstring)."""
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    wait_set: Any = None
    takes: list[tuple[TappedTopic, Any, Any]] = []
    next_demand_ns = 0
    while context.ok() and keep_going():
        now_ns = time.monotonic_ns()
        if now_ns >= next_demand_ns:
            next_demand_ns = now_ns + DEMAND_PERIOD_NS
            if node.set_wanted(wanted()) or wait_set is None:
                subs = [sub for _, _, sub in node.active.values()]
                wait_set = _rclpy.WaitSet(len(subs), 0, 0, 0, 0, 0, context.handle)
                takes = [(t, cls, sub) for t, cls, sub in node.active.values()]
        wait_set.clear_entities()
        for _, _, sub in takes:
            wait_set.add_subscription(sub.handle)
        wait_set.wait(WAIT_NS)
        n_taken = 0
        for t, cls, sub in takes:
            take = sub.handle.take_message
            for _ in range(TAKE_MAX):
                taken = take(cls, True)
                if taken is None:
                    break
                n_taken += 1
                node.on_message(t.name, t.msgtype, taken[0], time.time_ns())
        on_tick(time.time_ns())
        if n_taken:
            time.sleep(BATCH_S)


def spin_tap(
    tapped: Sequence[TappedTopic],
    on_message: OnMessage,
    *,
    on_tick: Callable[[int], None] = lambda now_ns: None,
    on_ready: Callable[[], None] = lambda: None,
    keep_going: Callable[[], bool] = lambda: True,
    wanted: Callable[[], Set[str]] = frozenset,
    ros_args: Sequence[str] = (),
) -> str:
    """Subscribe to ``tapped`` and deliver messages until ``keep_going`` says no or an interrupt.

    ``on_tick`` is called at least every 0.1 s with the wall clock [ns], from the same thread as
    ``on_message``; ``wanted`` names the on-demand topics some client wants now. rclpy's signal
    handlers are not installed: SIGINT and SIGTERM reach the caller as its own exceptions (the
    command line's), and the node is destroyed on the way out.
    Returns how messages were taken ("wait set" or the reason for the executor fallback).
    """
    context = rclpy.Context()
    rclpy.init(args=["npts-roll dashboard", "--ros-args", *ros_args] if ros_args else None, context=context,
               signal_handler_options=SignalHandlerOptions.NO)
    node: TopicTap | None = None
    problem = private_api_problem()
    try:
        with joining("npts-roll dashboard"):  # a signal while DDS joins ends the process at once
            node = TopicTap(tapped, on_message, context=context)
        on_ready()
        if not problem:
            _spin_wait_set(node, context, keep_going, on_tick, wanted)
            return "wait set"
        node.get_logger().warning(f"taking messages through an executor: {problem}")
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        next_demand_ns = 0
        while context.ok() and keep_going():
            executor.spin_once(timeout_sec=WAIT_NS / 1e9)
            on_tick(time.time_ns())
            if (now_ns := time.monotonic_ns()) >= next_demand_ns:
                next_demand_ns = now_ns + DEMAND_PERIOD_NS
                node.set_wanted(wanted())
        return problem
    except ExternalShutdownException:
        return problem or "wait set"
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
