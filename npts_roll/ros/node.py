"""``roll_node``: floor IMU messages in, pipeline, predictions, spectra and metrics out.

The only module that imports rclpy and message packages. It is a thin layer: every number it
publishes comes from :class:`npts_roll.core.pipeline.Pipeline` (one ``push`` per IMU message, as it
is taken) and :class:`npts_roll.analysis.monitoring.Monitor` (fed in blocks and read from a
timer). Topic names, QoS and layouts are those of :mod:`npts_roll.io.topics` (``docs/topics.md``).

Real time
---------
The IMU path has a thread of its own (:class:`_ImuThread`): it waits on the IMU subscription
alone, takes every queued message as raw CDR, decodes it (:func:`npts_roll.io.cdr.decode_imu_message`),
pushes it through the pipeline and publishes the three answers as raw CDR from templates, each
sample as it is taken. rclpy's executors rebuild a wait set of every entity of the node in
Python for each message and convert each message to and from a Python object; on this kind of
machine that alone is most of a core at 1 kHz. Everything else stays with the executor that
spins the node: parameters, the spectra/metrics timer (``psd_rate_hz``), the 1 Hz diagnostics
timer, the monitor. One lock, held by the IMU thread per burst of samples and by the executor
while it swaps the pipeline or reads the counters, makes a change land between two samples.
A per-sample topic nobody subscribes to is neither encoded nor published (its publisher's
"matched" event, looked at by the IMU thread every 20 ms, says when a subscriber comes or goes).

Both timers run on the steady clock, so they tick with ``use_sim_time`` and no ``/clock`` as
well. Nothing blocks and no backlog can grow without bound: the input queue is KEEP_LAST
``imu_qos_depth``, so the middleware drops the oldest samples when the node falls behind, and a
sample whose arrival lags its stamp by more than ``max_lag_s`` beyond the recent best is dropped
before any work (counted as ``dropped.lag``). Lag is measured against the smallest
arrival-minus-stamp offset of the last seconds, so a sensor or bag clock that is not the host's
clock does not count as lag; an idle input (a paused replay) or a stamp jump re-arms it. A
message that is not a decodable Imu is counted as ``rejected.undecodable`` with its reason.
A stamp before the epoch goes straight to the pipeline, which counts it as ``bad_stamp``; it
takes no part in the lag or the loss bookkeeping.

Losses before the node are counted once each (``docs/topics.md``): ``dropped.middleware`` is
what the middleware reports, ``dropped.unreported_estimate`` what the stamps say is missing
beyond it (an estimate, labelled so). The live gravity check of the pipeline is a WARN in
``/diagnostics`` and one log line when it starts to hold.

Parameters
----------
Names, types, defaults and descriptions are those of :mod:`npts_roll.tools.settings` (pure, shared with
the offline replay and the fit). Before rclpy starts, :func:`check_ros_args` reads the
``--params-file`` files and ``-p`` values with the same loader: an unknown or misspelt key, a
wrong type or a file that is not YAML exits 2 with one line naming the file, the key and the
problem (rclpy alone ignores undeclared keys and fails with a traceback on broken YAML). An
integer given for a double is taken as that double, in a file, with ``-p`` and at run time.

Every parameter is declared with a descriptor (units in the description; ranges where the core
validator has a closed range; ``read_only`` for those that size queues or buffers). The
parameter callback is registered before the parameters are declared, so initial values (from
``--params-file`` or ``-p``) take the same path as later changes: the candidate set is turned
into :class:`RollParams`, :class:`IntegratorConfig`, :class:`ConditioningConfig` and
:class:`WelchConfig`, whose own validators give the refusal reason. (Declaration calls the
callback once per parameter, so the cross-field checks, such as ``h_m > r_m``, run once on the
complete initial set; a refusal there stops the node with the validator's message.)

A change of a ``model.*``, ``conditioning.*``, ``dt_s`` or ``integrator_scheme`` parameter
applies atomically between two samples: the callback builds a new :class:`Pipeline` and the next
sample **restarts the model from static equilibrium** (as after a sensor gap); the counters carry
on, the spectra and exposure restart because they would otherwise mix two models. Change coupled
values (``model.r_m`` with ``model.h_m``) together with ``set_parameters_atomically``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import AccelStamped
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import (
    PublisherEventCallbacks,
    QoSMessageLostInfo,
    QoSPublisherMatchedInfo,
    SubscriptionEventCallbacks,
    UnsupportedEventTypeError,
)
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from ..analysis.iso2631 import FULL_BAND_FS_HZ, ISO_BAND_HZ
from ..analysis.monitoring import Monitor
from ..analysis.spectra import Spectrum
from ..core.errors import NptsRollError, ParameterError
from ..core.params import ROS_PREFIX
from ..core.pipeline import N_COLS, Counters, Pipeline, Predictions
from ..io import cdr, topics
from ..tools.settings import ParamSpec, Settings, check_values, field_docs, load_values, parameter_specs, parse_value

NS_PER_S = 1_000_000_000

# --- parameters ----------------------------------------------------------------------------------

# Names kept for callers of this module; the definitions are pure and live in npts_roll.tools.settings.
NodeSettings = Settings
_field_docs = field_docs


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """The rcl_interfaces descriptor of one parameter (description, ranges, read-only)."""
    d = ParameterDescriptor(name=spec.name, description=spec.description, read_only=spec.read_only)
    if spec.float_range is not None:
        d.floating_point_range = [FloatingPointRange(from_value=spec.float_range[0], to_value=spec.float_range[1])]
    if spec.int_range is not None:
        d.integer_range = [IntegerRange(from_value=spec.int_range[0], to_value=spec.int_range[1], step=1)]
    return d


_REBUILD_PREFIXES = (ROS_PREFIX, "conditioning.")
#: An input idle this long, or stamps jumping back this far, re-arm the lag baseline [ns].
_REARM_NS = 200_000_000
#: Most queued samples the IMU thread takes under one hold of the lock.
_BURST_MAX = 64
#: How long the IMU thread waits before looking at its stop flag again [ns].
_PUMP_WAIT_NS = 100_000_000
#: How long a full burst of the IMU thread steps aside for a waiting executor callback [s].
_YIELD_S = 0.0002
#: How often the IMU thread looks at the IMU group's events while samples stream [ns].
_EVENTS_PERIOD_NS = 20_000_000
#: Python's thread switch interval in the roll_node process [s] (the default is 5 ms).
_GIL_SWITCH_S = 0.0005
#: Rows kept for the spectra; the executor takes them every _FLUSH_PERIOD_S (13 s of 5 kHz fit).
_ROWS_CAP = 65536
_FLUSH_PERIOD_S = 0.5
#: Stamp intervals kept per diagnostics period to estimate the nominal one.
_N_INTERVALS = 256
_REBUILD_NAMES = ("dt_s", "integrator_scheme")


def _to_qos(spec: topics.QosSpec, base: QoSProfile | None = None) -> QoSProfile:
    base = base or QoSProfile(depth=spec.depth)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=spec.depth,
        reliability=ReliabilityPolicy.RELIABLE if spec.reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if spec.durability == "transient_local" else base.durability,
    )


def _column_map() -> tuple[dict[str, tuple[int, float]], list[int]]:
    """Kernel-row column and sign of each Predictions quantity the messages carry.

    Probed through :meth:`Predictions.from_rows` itself, so the sign conventions stay written
    once, in pipeline.py, and the hot path indexes a Python list instead of building arrays.
    """
    probe = np.arange(1.0, N_COLS + 1.0).reshape(1, N_COLS)
    pred = Predictions.from_rows(np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int8), probe)
    out: dict[str, tuple[int, float]] = {}
    for name in ("npts_vertical_m_s2", "npts_lateral_m_s2", "npts_roll_acc_rad_s2", "patient_vertical_m_s2",
                 "patient_lateral_m_s2"):
        v = float(getattr(pred, name)[0])
        col = round(abs(v)) - 1
        if not (0 <= col < N_COLS and abs(v) == col + 1):
            raise RuntimeError(f"Predictions.{name} is not a signed copy of one kernel column")  # pragma: no cover
        out[name] = (col, math.copysign(1.0, v))
    state_cols = [round(float(v)) - 1 for v in pred.state[0]]
    return out, state_cols


# --- the node ------------------------------------------------------------------------------------


class _ImuThreadGroup(ReentrantCallbackGroup):
    """Keeps the IMU subscription, the per-sample publishers and their events out of every executor.

    :class:`_ImuThread` waits on them itself. (With rmw_fastrtps, an executor waiting on the
    subscription's message-lost event alone is woken by every message: measured, a core's worth
    of empty wakes at 1 kHz.)
    """

    def can_execute(self, entity: Any) -> bool:
        return False


class _ImuThread:
    """The IMU path: a thread that waits on the IMU subscription and answers each sample.

    rclpy's executors rebuild a wait set of every entity of the node (parameter services,
    timers, guard conditions, events) in Python for each message they take; measured here, that
    and the message conversions cost about 0.6 ms of a core per message, most of a core at
    1 kHz. This thread waits on a wait set of the subscription, a guard condition to stop it and
    the events of the IMU group, filled once per wake as rclpy's own ``wait_for_message`` does,
    and takes every queued sample. The executor keeps everything else: parameters, timers, the
    spectra and diagnostics.
    """

    def __init__(self, node: RollNode) -> None:
        self._node = node
        self._stopping = False
        self._wake = GuardCondition(None, None, context=node.context)
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="npts_roll_imu", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stopping = True
        # The context may already be shut down (a signal); the wait then times out on its own.
        with contextlib.suppress(Exception):
            self._wake.trigger()
        self._thread.join(timeout=5.0)
        self._wake.destroy()

    def _run(self) -> None:
        node = self._node
        context = node.context
        sub = node._imu_sub
        # Its own QoS events and the matched events of the three per-sample publishers.
        events: list[Any] = [handler for entity in (sub, node._npts_pub, node._patient_pub, node._state_pub)
                             for handler in entity.event_handlers]  # type: ignore[union-attr]  # a list, annotated as one
        handle = context.handle
        if handle is None:  # pragma: no cover - a node always has an initialized context
            return
        try:
            with contextlib.ExitStack() as held:  # in use: not destroyed under the thread
                pubs = (node._npts_pub.handle, node._patient_pub.handle, node._state_pub.handle)
                for entity in (handle, sub.handle, self._wake.handle, *pubs, *events):
                    held.enter_context(entity)
                node._publish_raw = tuple(p.publish_raw for p in pubs)
                wait_set = _rclpy.WaitSet(1, 1, 0, 0, 0, len(events), handle)
                next_events_ns = 0
                while not self._stopping and context.ok():
                    wait_set.clear_entities()
                    wait_set.add_subscription(sub.handle)
                    wait_set.add_guard_condition(self._wake.handle)
                    # The events (a subscriber matched or gone, a message lost) are latched by the
                    # middleware and nothing waits for them: looked at every _EVENTS_PERIOD_NS, not
                    # at every sample, they cost a few Python calls 50 times a second, not 1000.
                    now_ns = time.monotonic_ns()
                    with_events = now_ns >= next_events_ns
                    if with_events:
                        next_events_ns = now_ns + _EVENTS_PERIOD_NS
                        for event in events:
                            event.add_to_wait_set(wait_set)
                    wait_set.wait(_PUMP_WAIT_NS)
                    if with_events:
                        for event in events:
                            if event.is_ready(wait_set) and (info := event.take_data()):
                                event.callback(info)
                    while not self._stopping and node._take_burst():
                        pass
        except Exception as exc:
            if not self._stopping and context.ok():  # not just the context going away at shutdown
                self.error = exc
                node.get_logger().error(f"IMU thread stopped: {exc!r}")


@dataclass
class _Period:
    """What happened since the last diagnostics tick."""

    callbacks: int = 0
    proc_ns: int = 0
    proc_max_ns: int = 0
    lag_max_ns: int = 0
    lag_drops: int = 0
    answered: int = 0
    undecodable: int = 0
    failed: int = 0
    spectra_skipped: int = 0
    first_stamp_ns: int = 0
    last_stamp_ns: int = 0


class RollNode(Node):
    """The live node; see the module docstring for topics, parameters and real-time behaviour."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(topics.NODE_NAME, **kwargs)
        # Held by the IMU thread for each burst of samples and by the executor's callbacks while
        # they read or replace what the samples use, so a change lands between two samples.
        self._lock = threading.Lock()
        self._lock_wanted = 0
        self._specs = {s.name: s for s in parameter_specs()}
        self._values: dict[str, Any] = {name: s.default for name, s in self._specs.items()}
        self._declaring = True
        self._widen_overrides()
        # Registered before declaring, so initial values go through the same callback.
        self.add_pre_set_parameters_callback(self._widen)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.declare_parameters("", [(s.name, s.default, descriptor(s)) for s in self._specs.values()])
        self._declaring = False
        self.settings = NodeSettings.from_values(self._values)  # the cross-field checks of the initial set
        s = self.settings

        cols, self._state_cols = _column_map()
        # In message order: npts linear y, z and angular x; patient linear y, z.
        self._out_cols = [cols[n] for n in ("npts_lateral_m_s2", "npts_vertical_m_s2", "npts_roll_acc_rad_s2",
                                            "patient_lateral_m_s2", "patient_vertical_m_s2")]
        self._warm_up()
        self.pipeline = s.make_pipeline()
        self._use_orientation = s.conditioning.use_orientation
        self.monitor: Monitor | None = None
        self.monitor_error = ""
        # The band limit last warned about: the log says once that the metrics cover less than 0.5-80 Hz.
        self._band_warned_hz: float | None = None
        self._new_monitor()

        # Block of answered rows waiting for the monitor (taken by the spectra timer, or by the
        # executor's flush timer; rows past the cap are counted, not kept).
        self._cap = _ROWS_CAP
        self.spectra_skipped = 0
        self._buf_stamp = np.zeros(self._cap, dtype=np.int64)
        self._buf_status = np.zeros(self._cap, dtype=np.int8)
        self._buf_rows = np.zeros((self._cap, N_COLS))
        self._n_buf = 0

        # Output messages as CDR templates: only the stamp and the numbers change per sample.
        self._set_frames(s)

        # Counters beyond the pipeline's.
        self.received = 0
        self.undecodable = 0
        self.last_undecodable = ""
        self.failed = 0  # samples whose processing raised (a bug): counted, logged, the thread goes on
        self.last_failure = ""
        self.lag_drops = 0
        self.middleware_lost = 0
        self.missed_by_stamp = 0
        self._prev_lost = (0, 0)  # middleware, unreported estimate: at the last diagnostics tick
        self._gravity_warned = False
        self._level_logged = ""
        self._period = _Period()
        self._prev_counts = dict(self.pipeline.counters.by_status)
        self._last_stamp_ns = 0  # last answered sample
        self._last_rx_stamp_ns = 0  # last received sample
        self._last_cb_mono_ns = 0
        self._max_lag_ns = int(s.max_lag_s * NS_PER_S)
        self._lag_base_cur = math.inf
        self._lag_base_prev = math.inf
        self._nominal_ns = 0.0
        self._interval_ring = np.zeros(_N_INTERVALS, dtype=np.int64)
        self._run_first_ns = 0
        self._run_n = 0
        self._n_intervals = 0
        self._hardware_id = ""
        self._diag_name = topics.diagnostic_name(self.get_fully_qualified_name().lstrip("/"))
        self._last_diag_mono_ns = time.monotonic_ns()

        out_qos = _to_qos(s.output_qos)
        low_qos = _to_qos(topics.low_rate_qos(s.output_qos))
        # The three per-sample topics belong to the IMU thread, their "matched" events too: a topic
        # nobody subscribes to is neither encoded nor published, and a new subscriber gets the
        # samples from at most _EVENTS_PERIOD_NS after its match on.
        self._imu_group = _ImuThreadGroup()
        self._live = [False, False, False]
        per_sample = ((AccelStamped, topics.NPTS_ACCEL), (AccelStamped, topics.PATIENT_ACCEL), (JointState, topics.NPTS_STATE))
        try:
            self._npts_pub, self._patient_pub, self._state_pub = (
                self._publisher(msg_type, topic, out_qos, matched=self._matched_callback(i), callback_group=self._imu_group)
                for i, (msg_type, topic) in enumerate(per_sample))
            for i, pub in enumerate((self._npts_pub, self._patient_pub, self._state_pub)):
                self._live[i] = pub.get_subscription_count() > 0
        except UnsupportedEventTypeError:  # pragma: no cover - an rmw without matched events: always publish
            self._npts_pub, self._patient_pub, self._state_pub = (
                self._publisher(msg_type, topic, out_qos, callback_group=self._imu_group) for msg_type, topic in per_sample)
            self._live = [True, True, True]
        # Publishing without rclpy's per-call handle guard: the IMU thread holds the handles in
        # use while it runs (this is the public publish, for samples answered outside it).
        self._publish_raw: tuple[Callable[[bytes], None], ...] = tuple(
            p.publish for p in (self._npts_pub, self._patient_pub, self._state_pub))
        self._psd_pubs = {key: self._publisher(Float64MultiArray, topic, low_qos) for key, topic in topics.PSD_TOPICS.items()}
        self._metrics_pub = self._publisher(JointState, topics.VIBRATION_PATIENT, low_qos)
        self._diag_pub = self._publisher(DiagnosticArray, topics.DIAGNOSTICS, _to_qos(topics.DIAGNOSTICS_QOS))
        self._metrics_msg = JointState()
        self._metrics_msg.name = topics.metrics_names()
        self._psd_msgs: dict[str, Float64MultiArray] = {}

        imu_qos = _to_qos(s.imu_qos, qos_profile_sensor_data)
        group = self._imu_group
        try:
            events = SubscriptionEventCallbacks(message_lost=self._on_message_lost)
            self._imu_sub = self.create_subscription(Imu, topics.IMU, self._on_imu, imu_qos, raw=True,
                                                     callback_group=group, event_callbacks=events)
        except UnsupportedEventTypeError:  # pragma: no cover - rmw without message-lost events
            self._imu_sub = self.create_subscription(Imu, topics.IMU, self._on_imu, imu_qos, raw=True, callback_group=group)

        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._psd_timer = self.create_timer(1.0 / s.psd_rate_hz, self._on_psd_timer, clock=self._steady)
        self._diag_timer = self.create_timer(topics.DIAGNOSTICS_PERIOD_S, self._on_diag_timer, clock=self._steady)
        # A timer, not a guard condition the IMU thread triggers: every rclpy executor runs timers.
        self._flush_timer = self.create_timer(_FLUSH_PERIOD_S, self._flush, clock=self._steady)
        self.get_logger().info(
            f"npts_roll roll_node ready: {self.resolve_topic_name(topics.IMU)} ({s.imu_qos.reliability}, depth "
            f"{s.imu_qos.depth}) -> {self.resolve_topic_name(topics.NPTS_ACCEL)}, "
            f"{self.resolve_topic_name(topics.PATIENT_ACCEL)}, {self.resolve_topic_name(topics.NPTS_STATE)} "
            f"({s.output_qos.reliability}); {s.integrator.scheme} dt {s.integrator.dt_s * 1e3:g} ms, "
            f"K {s.params.K_n_per_m:g} N/m, C {s.params.C_ns_per_m:g} N s/m"
        )
        self._pump = _ImuThread(self)
        self._pump.start()

    def stop_input(self) -> None:
        """Stop the IMU thread (idempotent): no sample is taken or answered after this returns."""
        pump = getattr(self, "_pump", None)
        if pump is not None:
            pump.stop()

    def destroy_node(self) -> None:
        """Stop the IMU thread first: it uses the subscription and the publishers."""
        self.stop_input()
        super().destroy_node()

    def _publisher(self, msg_type: Any, topic: str, qos: QoSProfile, *,
                   matched: Callable[[QoSPublisherMatchedInfo], None] | None = None,
                   callback_group: ReentrantCallbackGroup | None = None) -> Any:
        """A publisher without rclpy's default QoS-event handlers (``matched`` only, if given).

        Each handler is one more entity in the wait set an executor rebuilds for every callback
        it takes. A subscriber with an incompatible QoS is still told so, on its own side; the IMU
        subscription keeps its handlers, so a floor IMU publisher offering an incompatible QoS is
        logged here.
        """
        return self.create_publisher(msg_type, topic, qos, callback_group=callback_group,
                                     event_callbacks=PublisherEventCallbacks(matched=matched, use_default_callbacks=False))

    def _matched_callback(self, index: int) -> Callable[[QoSPublisherMatchedInfo], None]:
        def matched(info: QoSPublisherMatchedInfo) -> None:  # in the IMU thread, between bursts
            self._live[index] = info.current_count > 0

        return matched

    # --- parameters ------------------------------------------------------------------------------

    def _widen(self, params: list[Parameter]) -> list[Parameter]:
        """An integer for a double parameter is taken as that double, as the params-file loader does.

        rclpy's static typing would refuse ``model.K_n_per_m: 330000`` (an integer) outright;
        :func:`npts_roll.tools.settings.check_value` takes it, so the node does too.
        """
        out = []
        for p in params:
            spec = self._specs.get(p.name)
            if spec is not None and spec.type_name == "double" and p.type_ == Parameter.Type.INTEGER:
                p = Parameter(p.name, Parameter.Type.DOUBLE, float(p.value))
            out.append(p)
        return out

    def _widen_overrides(self) -> None:
        """:meth:`_widen` for the initial values (``--params-file``, ``-p``), which rclpy keeps in
        ``_parameter_overrides``: declaration takes them without calling pre-set callbacks."""
        overrides = getattr(self, "_parameter_overrides", None)
        if isinstance(overrides, dict):
            overrides.update({p.name: p for p in self._widen(list(overrides.values()))})

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        candidate = dict(self._values)
        for p in params:
            if p.name in self._specs:
                candidate[p.name] = p.value
        if self._declaring:
            # Values arrive one by one; the complete set is validated once declared.
            self._values = candidate
            return SetParametersResult(successful=True)
        try:
            settings = NodeSettings.from_values(candidate)
        except ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        changed = {p.name for p in params if p.name in self._specs and candidate[p.name] != self._values[p.name]}
        self._values = candidate
        with self._locked():
            self._apply(settings, changed)
        return SetParametersResult(successful=True)

    def _apply(self, settings: NodeSettings, changed: set[str]) -> None:
        """Apply validated settings between two samples (the caller holds the lock)."""
        old = self.settings
        self.settings = settings
        if any(n.startswith(_REBUILD_PREFIXES) or n in _REBUILD_NAMES for n in changed):
            counters: Counters = self.pipeline.counters
            self.pipeline = settings.make_pipeline()
            self.pipeline.counters = counters
            self._use_orientation = settings.conditioning.use_orientation
            self._n_buf = 0  # rows of the old model: not mixed into the new spectra
            self._new_monitor()
            self.get_logger().info(f"model changed ({', '.join(sorted(changed))}): the next sample restarts "
                                   "the model from equilibrium; spectra and exposure restart")
        if settings.psd_rate_hz != old.psd_rate_hz:
            self._psd_timer.cancel()
            self.destroy_timer(self._psd_timer)
            self._psd_timer = self.create_timer(1.0 / settings.psd_rate_hz, self._on_psd_timer, clock=self._steady)
        self._set_frames(settings)
        self._max_lag_ns = int(settings.max_lag_s * NS_PER_S)

    def _set_frames(self, s: NodeSettings) -> None:
        self._npts_tpl = cdr.accel_stamped_template(s.npts_frame_id)
        self._patient_tpl = cdr.accel_stamped_template(s.patient_frame_id)
        self._state_tpl = cdr.joint_state_template(s.npts_frame_id, topics.STATE_JOINTS)

    def _new_monitor(self) -> None:
        try:
            self.monitor = self.settings.make_monitor()
            self.monitor_error = ""
        except NptsRollError as exc:
            self._monitor_failed(exc)

    def _monitor_failed(self, exc: Exception) -> None:
        self.monitor = None
        self.monitor_error = f"spectra and metrics off: {exc}"
        self.get_logger().warning(self.monitor_error)

    def _warm_up(self) -> None:
        """Load the compiled kernels now, so the first real sample is not late by their load time."""
        p = Pipeline()
        p.push(0, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0))
        p.push(1_000_000, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0))

    # --- per sample ------------------------------------------------------------------------------

    def _on_message_lost(self, info: QoSMessageLostInfo) -> None:
        self.middleware_lost += int(info.total_count_change)

    def _on_imu(self, raw: bytes) -> None:
        """The subscription's callback, should an executor ever run it: what the IMU thread does."""
        with self._lock:
            self._on_raw(raw)

    def _take_burst(self) -> bool:
        """Answer up to ``_BURST_MAX`` queued samples under one hold of the lock; False once empty."""
        take = self._imu_sub.handle.take_message
        with self._lock:
            for _ in range(_BURST_MAX):
                taken = take(Imu, True)
                if taken is None:
                    return False
                try:
                    self._on_raw(taken[0])
                except Exception as exc:  # one sample's failure must not stop the IMU path
                    self._sample_failed(exc)
        if self._lock_wanted:
            time.sleep(_YIELD_S)  # a full burst: let a waiting executor callback have the lock
        return True

    def _sample_failed(self, exc: Exception) -> None:
        self.failed += 1
        self._period.failed += 1
        self.last_failure = repr(exc)
        if self._period.failed == 1:
            self.get_logger().error(f"a floor/imu sample failed, counted as failed: {exc!r}")

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        """The lock, for executor callbacks: a streaming IMU thread steps aside at its next burst."""
        self._lock_wanted += 1
        try:
            with self._lock:
                yield
        finally:
            self._lock_wanted -= 1

    def _on_raw(self, raw: bytes) -> None:
        """One raw CDR Imu: decoded here, so rclpy never builds the Python message (see module doc)."""
        t0 = time.perf_counter_ns()
        sample = cdr.decode_imu_message(raw)
        if isinstance(sample, str):
            self.received += 1
            self.undecodable += 1
            self.last_undecodable = sample
            self._last_cb_mono_ns = time.monotonic_ns()  # input is arriving, if unusable
            self._period.callbacks += 1
            self._period.undecodable += 1
            return
        self._on_sample(sample, t0)

    def _on_sample(self, sample: cdr.ImuSample, t0: int) -> None:
        """One decoded sample; ``t0`` is when its raw message was taken (perf_counter ns)."""
        period = self._period
        period.callbacks += 1
        self.received += 1
        stamp_ns = sample.stamp_ns
        mono = time.monotonic_ns()
        if stamp_ns < 0:
            # A corrupt stamp (before the epoch): the pipeline counts it as bad_stamp; it must not
            # re-arm the lag baseline or break the run of stamps the loss estimate follows.
            self._last_cb_mono_ns = mono
            self.pipeline.push(stamp_ns, sample.linear_acceleration, sample.angular_velocity, None)
            return
        # Lag: arrival minus stamp, above the best offset of the last seconds (see module doc).
        offset = mono - stamp_ns
        gap = stamp_ns - self._last_rx_stamp_ns
        if mono - self._last_cb_mono_ns > _REARM_NS or gap < -_REARM_NS:
            # After an idle input (a paused replay, a restarted sensor) or a jump back in time
            # (a looped bag), the old best offset says nothing about lag.
            self._lag_base_cur = self._lag_base_prev = offset
        elif offset < self._lag_base_cur:
            self._lag_base_cur = offset
        self._last_cb_mono_ns = mono
        # Runs of stamps going forward, for the count of samples that never arrived.
        if self._run_n and 0 < gap < NS_PER_S:
            self._run_n += 1
            if self._n_intervals < _N_INTERVALS:
                self._interval_ring[self._n_intervals] = gap
                self._n_intervals += 1
        else:
            self._close_run()
            self._run_first_ns = stamp_ns
            self._run_n = 1
        self._last_rx_stamp_ns = stamp_ns
        lag = offset - min(self._lag_base_cur, self._lag_base_prev)
        if lag > period.lag_max_ns:
            period.lag_max_ns = int(lag)
        if self._max_lag_ns and lag > self._max_lag_ns:
            self.lag_drops += 1
            period.lag_drops += 1
            return
        q = None
        if self._use_orientation and sample.orientation_cov0 != -1.0:
            q = sample.orientation
        code, row = self.pipeline.push(stamp_ns, sample.linear_acceleration, sample.angular_velocity, q)
        if row is not None:
            r = row.tolist()
            (c0, s0), (c1, s1), (c2, s2), (c3, s3), (c4, s4) = self._out_cols
            sc = self._state_cols
            npts_live, patient_live, state_live = self._live
            npts_out, patient_out, state_out = self._publish_raw
            if npts_live:
                npts_out(self._npts_tpl.encode(stamp_ns, (0.0, s0 * r[c0], s1 * r[c1], s2 * r[c2], 0.0, 0.0)))
            if patient_live:
                patient_out(self._patient_tpl.encode(stamp_ns, (0.0, s3 * r[c3], s4 * r[c4], 0.0, 0.0, 0.0)))
            if state_live:
                state_out(self._state_tpl.encode(stamp_ns, (r[sc[0]], r[sc[1]], r[sc[2]]), (r[sc[3]], r[sc[4]], r[sc[5]])))
            # Queue the row for the spectra and metrics.
            n = self._n_buf
            if n < self._cap:
                self._buf_stamp[n] = stamp_ns
                self._buf_status[n] = code
                self._buf_rows[n] = row
                self._n_buf = n + 1
            else:  # the executor has not taken the rows for a long while
                self.spectra_skipped += 1
                period.spectra_skipped += 1
            if not period.answered:
                period.first_stamp_ns = stamp_ns
            period.answered += 1
            period.last_stamp_ns = stamp_ns
            self._last_stamp_ns = stamp_ns
        dt = time.perf_counter_ns() - t0
        period.proc_ns += dt
        if dt > period.proc_max_ns:
            period.proc_max_ns = dt
        if not self._hardware_id:
            self._hardware_id = sample.frame_id

    # --- spectra and metrics ---------------------------------------------------------------------

    def _flush(self) -> None:
        """Hand the waiting rows to the monitor (executor thread; only the copy holds the lock)."""
        with self._locked():
            n = self._n_buf
            self._n_buf = 0
            if n == 0 or self.monitor is None:
                return
            pred = Predictions.from_rows(self._buf_stamp[:n].copy(), self._buf_status[:n].copy(), self._buf_rows[:n].copy())
        try:
            self.monitor.push(pred)
        except NptsRollError as exc:
            self._monitor_failed(exc)

    def _on_psd_timer(self) -> None:
        self._flush()
        if self.monitor is None:
            return
        spectra = self.monitor.spectra()
        exposure = self.monitor.exposure()
        peaks: dict[str, float] = {}
        for key, spectrum in spectra.items():
            if spectrum is None or key not in self._psd_pubs:
                continue
            self._psd_pubs[key].publish(self._psd_message(key, spectrum))
            try:
                peaks[key] = spectrum.peak_hz()
            except NptsRollError:
                peaks[key] = math.nan
        if not any(m is not None for m in exposure.values()):
            return
        self._warn_band_limit()
        values: list[float] = []
        for key in topics.METRIC_AXES:
            metrics = exposure.get(key)
            for field, kind, codes in topics.metric_fields():
                values.append(math.nan if metrics is None else topics.metric_value(getattr(metrics, field), kind, codes))
        values += [peaks.get(key, math.nan) for key in topics.PSD_TOPICS]
        msg = self._metrics_msg
        msg.header.stamp = _time_msg(self._last_stamp_ns)
        msg.position = values
        self._metrics_pub.publish(msg)

    def _warn_band_limit(self) -> None:
        """Log once (per band limit) that the ISO 2631-1 metrics cover less than 0.5-80 Hz."""
        band = self.monitor.band_limit_hz if self.monitor is not None else None
        if band is None or band >= ISO_BAND_HZ[1] or band == self._band_warned_hz:
            return
        self._band_warned_hz = band
        fs = self.monitor.fs_hz if self.monitor is not None else None
        self.get_logger().warning(
            f"ISO 2631-1 metrics cover {ISO_BAND_HZ[0]:g}-{band:.3g} Hz only, not {ISO_BAND_HZ[0]:g}-{ISO_BAND_HZ[1]:g} Hz: "
            f"floor/imu runs at {fs:.4g} Hz (the whole band needs {FULL_BAND_FS_HZ:g} Hz); vibration/patient carries "
            f"the band limit as <axis>.band_limit_hz"
        )

    def _psd_message(self, key: str, spectrum: Spectrum) -> Float64MultiArray:
        n = int(spectrum.freq_hz.shape[0])
        msg = self._psd_msgs.get(key)
        dims = topics.psd_dims(topics.psd_quantity(key), spectrum.units, n)
        if msg is None or msg.layout.dim[1].size != n or msg.layout.dim[0].label != dims[0][0]:
            msg = Float64MultiArray()
            msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=stride) for label, size, stride in dims]
            msg.layout.data_offset = 0
            self._psd_msgs[key] = msg
        msg.data = np.concatenate((spectrum.freq_hz, spectrum.psd)).tolist()
        return msg

    # --- diagnostics -----------------------------------------------------------------------------

    def _close_run(self) -> None:
        """Count the samples missing from the run of stamps that ends at the last one received.

        Span over nominal interval, plus one, is what the sensor sent; what came is the run's
        length. Over a run, stamp jitter cancels (a late sample's long interval is followed by a
        short one), unlike a count of single long intervals. An estimate: it cannot see samples
        lost before the first or after the last of a run, nor within a gap of a second or more.
        """
        if self._run_n >= 2 and self._nominal_ns:
            expected = round((self._last_rx_stamp_ns - self._run_first_ns) / self._nominal_ns) + 1
            self.missed_by_stamp += max(0, expected - self._run_n)
        self._run_n = 0

    def _on_diag_timer(self) -> None:
        with self._locked():  # the IMU thread's counters and run bookkeeping, read and reset together
            status = self._diag_status()
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status]
        self._diag_pub.publish(array)

    def _diag_status(self) -> DiagnosticStatus:
        now = time.monotonic_ns()
        elapsed_s = max((now - self._last_diag_mono_ns) * 1e-9, 1e-3)
        self._last_diag_mono_ns = now
        p, self._period = self._period, _Period()
        # Lag baseline: a rolling minimum over the last two periods.
        self._lag_base_prev, self._lag_base_cur = self._lag_base_cur, math.inf
        if self.settings.imu_rate_hz:
            self._nominal_ns = NS_PER_S / self.settings.imu_rate_hz
        elif self._n_intervals >= 16:
            ring = self._interval_ring[: self._n_intervals]
            self._nominal_ns = float(np.median(ring[ring > 0])) if np.any(ring > 0) else 0.0
        self._n_intervals = 0
        if self._nominal_ns:  # else the run goes on whole until the interval is known
            running = self._run_n > 0
            self._close_run()
            if running:  # the run goes on from its last sample: a hole across the tick is counted
                self._run_first_ns, self._run_n = self._last_rx_stamp_ns, 1
        # Losses outside the node: what the middleware reported (exact, where it can see them)
        # and what the stamps say is missing beyond it (an estimate); see docs/topics.md.
        unreported = max(0, self.missed_by_stamp - self.middleware_lost)
        lost_mw = self.middleware_lost - self._prev_lost[0]
        lost_est = unreported - self._prev_lost[1]
        self._prev_lost = (self.middleware_lost, unreported)
        gravity_check = self.pipeline.gravity_check()
        if self.pipeline.level_note and self.pipeline.level_note != self._level_logged:
            self._level_logged = self.pipeline.level_note
            self.get_logger().info(f"conditioning.level {self.settings.conditioning.level}: {self._level_logged}")
        gravity_warning = gravity_check.message if gravity_check is not None and not gravity_check.ok else ""
        if gravity_warning and not self._gravity_warned:  # logged once per episode, WARN every tick
            self.get_logger().warning(gravity_warning)
        self._gravity_warned = bool(gravity_warning)

        counters = self.pipeline.counters
        counts = dict(counters.by_status)
        new = {k: counts[k] - self._prev_counts.get(k, 0) for k in counts}
        self._prev_counts = counts
        rejected_now = {k: v for k, v in new.items() if k in counters.rejected and v}
        rate_hz = p.callbacks / elapsed_s
        # The sample interval the sensor promises (its stamps), else the arrival interval.
        interval_s = self._nominal_ns * 1e-9 if self._nominal_ns else (1.0 / rate_hz if rate_hz > 0 else math.inf)
        mean_us = p.proc_ns / p.callbacks / 1e3 if p.callbacks else 0.0
        load = p.proc_ns * 1e-9 / elapsed_s
        # Keeping up: the work per sample is well inside a sample interval, the samples leave the
        # IMU thread idle most of the time, and nothing had to be dropped for lag.
        keeps_up = p.lag_drops == 0 and mean_us * 1e-6 < 0.5 * interval_s and load < 0.8
        idle_s = (now - self._last_cb_mono_ns) * 1e-9 if self._last_cb_mono_ns else math.inf
        timeout_s = self.settings.conditioning.sensor_timeout_s

        level = DiagnosticStatus.OK
        notes: list[str] = []
        if not keeps_up:
            level = DiagnosticStatus.ERROR
            notes.append(f"not keeping up: load {100 * load:.0f} %, {p.lag_drops} samples dropped for lag")
        if idle_s > timeout_s:
            level = max(level, DiagnosticStatus.WARN)
            notes.append("no input on floor/imu yet" if math.isinf(idle_s) else f"no input for {idle_s:.1f} s")
        if lost_mw > 0 or lost_est > 0:
            level = max(level, DiagnosticStatus.WARN)
            notes.append(f"lost {max(0, lost_mw)} messages reported by the middleware and about {max(0, lost_est)} "
                         "more estimated from the stamps")
        if gravity_warning:
            level = max(level, DiagnosticStatus.WARN)
            notes.append(gravity_warning)
        if rejected_now:
            level = max(level, DiagnosticStatus.WARN)
            notes.append("rejected " + ", ".join(f"{v} {k}" for k, v in rejected_now.items()))
        if p.undecodable:
            level = max(level, DiagnosticStatus.WARN)
            notes.append(f"{p.undecodable} floor/imu messages not decodable: {self.last_undecodable}")
        if p.spectra_skipped:
            level = max(level, DiagnosticStatus.WARN)
            notes.append(f"{p.spectra_skipped} samples left out of the spectra (the executor fell behind)")
        if self._pump.error is not None:
            level = DiagnosticStatus.ERROR
            notes.insert(0, f"IMU thread stopped, no samples are answered: {self._pump.error!r}")
        if p.failed:
            level = DiagnosticStatus.ERROR
            notes.append(f"{p.failed} samples failed: {self.last_failure}")
        if self.monitor_error:
            level = max(level, DiagnosticStatus.WARN)
            notes.append(self.monitor_error)
        if not notes:
            notes.append(f"running at {rate_hz:.0f} Hz")

        kv: dict[str, str] = {
            topics.DIAG_INPUT_RATE: f"{rate_hz:.6g}",
            "stamp_rate_hz": f"{(p.answered - 1) * NS_PER_S / (p.last_stamp_ns - p.first_stamp_ns):.6g}"
            if p.answered > 1 and p.last_stamp_ns > p.first_stamp_ns else "0",
            topics.DIAG_RECEIVED: str(self.received),
            topics.DIAG_ANSWERED: str(counters.answered),
        }
        for k, v in counters.rejected.items():
            kv[topics.DIAG_REJECTED_PREFIX + k] = str(v)
        kv[topics.DIAG_REJECTED_PREFIX + "undecodable"] = str(self.undecodable)
        kv["failed"] = str(self.failed)
        kv[topics.DIAG_DROPPED_PREFIX + "lag"] = str(self.lag_drops)
        kv[topics.DIAG_DROPPED_PREFIX + "middleware"] = str(self.middleware_lost)
        kv[topics.DIAG_DROPPED_PREFIX + "unreported_estimate"] = str(unreported)
        kv["estimate.missing_by_stamp"] = str(self.missed_by_stamp)
        if gravity_check is None:
            kv["gravity.angle_from_up_deg"] = "estimating"
        else:
            kv["gravity.angle_from_up_deg"] = f"{gravity_check.angle_from_up_deg:.2f}"
            kv["gravity.sensor_axis"] = gravity_check.sensor_axis
            kv["gravity.ok"] = "true" if gravity_check.ok else "false"
        kv["gravity.level"] = self.pipeline.level_note or self.settings.conditioning.level
        for k, v in counters.resets.items():
            kv[topics.DIAG_RESETS_PREFIX + k] = str(v)
        kv.update({
            "processing_mean_us": f"{mean_us:.3f}",
            "processing_max_us": f"{p.proc_max_ns / 1e3:.3f}",
            "lag_max_ms": f"{p.lag_max_ns / 1e6:.3f}",
            "load": f"{load:.4f}",
            topics.DIAG_KEEPS_UP: "true" if keeps_up else "false",
            "integrator_steps": str(self.pipeline.steps),
            "spectra_fs_hz": f"{self.monitor.fs_hz:g}" if self.monitor and self.monitor.fs_hz else "estimating",
            "spectra_skipped": str(self.spectra_skipped),
        })
        kv.update(self.settings.summary())

        status = DiagnosticStatus(level=level, name=self._diag_name, message="; ".join(notes),
                                  hardware_id=self._hardware_id)
        status.values = [KeyValue(key=k, value=v) for k, v in kv.items()]
        return status

    def final_report(self) -> str:
        """The closing log line; closes the run of stamps still open, so its holes are counted."""
        if self._nominal_ns:
            self._close_run()
        c = self.pipeline.counters
        counts = {**c.rejected, "undecodable": self.undecodable}
        rejected = ", ".join(f"{k} {v}" for k, v in counts.items() if v) or "none"
        unreported = max(0, self.missed_by_stamp - self.middleware_lost)
        return (f"npts_roll roll_node stopped: received {self.received}, answered {c.answered}, rejected {rejected}, "
                f"dropped for lag {self.lag_drops}, lost in the middleware {self.middleware_lost}, "
                f"about {unreported} more lost unreported (estimated from the stamps)")


def _time_msg(stamp_ns: int) -> TimeMsg:
    return TimeMsg(sec=stamp_ns // NS_PER_S, nanosec=stamp_ns % NS_PER_S)


# --- executables ---------------------------------------------------------------------------------


def _ros_sections(argv: Sequence[str]) -> Iterator[list[str]]:
    """The argument lists of each ``--ros-args ... [--]`` section (rcl's command-line syntax)."""
    section: list[str] | None = None
    for arg in argv:
        if arg == "--ros-args":
            if section is not None:
                yield section
            section = []
        elif section is not None and arg == "--":
            yield section
            section = None
        elif section is not None:
            section.append(arg)
    if section is not None:
        yield section


def check_ros_args(argv: Sequence[str]) -> Settings:
    """The settings the node will start on, from its ``--params-file`` and ``-p`` arguments.

    Checked before rclpy sees them: rclpy itself ignores a key the node does not declare and
    fails with a traceback on a file that is not YAML. Files and ``-p`` apply in order, later
    ones winning, as rcl applies them. Raises :class:`ParameterError` naming the file (or
    ``-p``), the key and the problem.
    """
    namespace, node_name = "/", topics.NODE_NAME
    items: list[tuple[str, str]] = []
    for section in _ros_sections(argv):
        it = iter(section)
        for arg in it:
            if arg in ("-r", "--remap", "-p", "--param", "--params-file"):
                value = next(it, "")
                if arg == "--params-file":
                    items.append(("file", value))
                elif arg in ("-p", "--param"):
                    items.append(("param", value))
                else:
                    rule = value.split(":", 1)[1] if value.startswith(f"{topics.NODE_NAME}:__") else value
                    if rule.startswith("__ns:="):
                        namespace = rule[len("__ns:="):]
                    elif rule.startswith(("__node:=", "__name:=")):
                        node_name = rule.split(":=", 1)[1]
    values: dict[str, Any] = {}
    sources: list[str] = []
    for kind, text in items:
        if kind == "file":
            values.update(load_values(text, node_name=node_name, namespace=namespace))
            sources.append(text)
            continue
        target, sep, raw = text.partition(":=")
        if not sep:
            raise ParameterError(f"-p {text}: expected name:=value")
        if target.startswith(f"{node_name}:"):
            target = target[len(node_name) + 1:]
        elif ":" in target:  # addressed to another node
            continue
        values.update(check_values({target: parse_value(raw)}, source=f"-p {text}"))
        sources.append("-p")
    try:
        return Settings.from_values(values)
    except ParameterError as exc:
        where = ", ".join(dict.fromkeys(sources)) or "defaults"
        raise ParameterError(f"{where}: {exc}") from None


def main(args: list[str] | None = None) -> int:
    """``ros2 run npts_roll roll_node [--ros-args ...]``; 0 on a clean shutdown (SIGINT, SIGTERM).

    Invalid parameters (an unknown or misspelt key, a wrong type, a file that is not YAML) exit
    2 with one line on stderr naming the file, the key and the problem, before rclpy starts.
    """
    try:
        check_ros_args(sys.argv if args is None else args)
    except ParameterError as exc:
        print(f"{topics.NODE_NAME}: error: {exc}", file=sys.stderr)
        return 2
    # The IMU thread and the executor's timers share the GIL; by default a thread waiting for it
    # waits up to 5 ms for the other to reach a switch point, longer than a 1 kHz sample interval.
    sys.setswitchinterval(_GIL_SWITCH_S)
    rclpy.init(args=args)
    node: RollNode | None = None
    code = 0
    try:
        node = RollNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (NptsRollError, ParameterException) as exc:
        rclpy.logging.get_logger(topics.NODE_NAME).error(f"invalid parameters: {exc}")
        code = 2
    except Exception:
        # A signal shuts the context down from another thread; the executor can then fail to
        # build its wait set ("context is not valid") before it notices. That is a shutdown.
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.stop_input()  # the counts are final before they are reported
            # A logger of its own: after a signal the context (and the node's /rosout) is gone.
            rclpy.logging.get_logger(f"{topics.NODE_NAME}.shutdown").info(node.final_report())
            node.destroy_node()
        rclpy.try_shutdown()
    return code


def add_node_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params-file", type=Path, action="append", default=[], metavar="FILE",
                        help="ROS 2 parameters YAML (roll_node: ros__parameters: ...), e.g. config/npts_roll.yaml")
    parser.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[],
                        help="everything after it goes to rclpy, as with `ros2 run` (-p name:=value, -r __ns:=/x)")


def run_node(args: argparse.Namespace) -> int:
    rcl_args = ["npts-roll node", "--ros-args"]
    for path in args.params_file:
        if not path.is_file():
            raise ParameterError(f"{path}: no such parameters file")
        rcl_args += ["--params-file", str(path)]
    rcl_args += list(args.ros_args)
    check_ros_args(rcl_args)  # a bad file is the CLI's one-line error, before rclpy starts
    return main(rcl_args)


if __name__ == "__main__":
    sys.exit(main())
