"""``roll_node``: floor IMU messages in, pipeline, predictions, spectra and metrics out.

The only module that imports rclpy and message packages. It is a thin layer: every number it
publishes comes from :class:`npts_roll.core.pipeline.Pipeline` (one ``push`` per IMU message, as it
is taken) and :class:`npts_roll.analysis.monitoring.Monitor` (fed in blocks and read from a
timer). Topic names, QoS and layouts are those of :mod:`npts_roll.io.topics` (``docs/topics.md``).

Real time
---------
The IMU path has a thread of its own (:class:`npts_roll.ros.imu_path.ImuThread`): it waits on the
IMU subscription alone, takes every queued message as raw CDR, decodes it
(:func:`npts_roll.io.cdr.decode_imu_message`), pushes it through the pipeline and publishes the
three answers as raw CDR from templates, each sample as it is taken. rclpy's executors rebuild a
wait set of every entity of the node in Python for each message and convert each message to and
from a Python object; on this kind of machine that alone is most of a core at 1 kHz. Everything
else stays with the executor that spins the node: parameters, the spectra/metrics timer
(``psd_rate_hz``, :mod:`npts_roll.ros.spectra_publisher`), the 1 Hz diagnostics timer (whose
numbers come from the pure :mod:`npts_roll.jobs.diagnostics`), the monitor. One lock, held by the
IMU thread per burst of samples and by the executor while it swaps the pipeline or reads the
counters, makes a change land between two samples. A per-sample topic nobody subscribes to is
neither encoded nor published (its publisher's "matched" event, looked at by the IMU thread every
20 ms, says when a subscriber comes or goes). The thread uses rclpy's private C-extension API; on
an rclpy other than the 7.1.x it is written for, the node logs why and the executor takes floor/imu
through rclpy's public API instead (:func:`npts_roll.ros.imu_path.private_api_problem`).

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
Names, types, defaults and descriptions are those of :mod:`npts_roll.jobs.settings` (pure, shared with
the offline replay and the fit). Before rclpy starts, :func:`check_ros_args` reads the
``--params-file`` files and ``-p`` values with the same loader: an unknown or misspelt key, a
wrong type or a file that is not YAML exits 2 with one line naming the file, the key and the
problem (rclpy alone ignores undeclared keys and fails with a traceback on broken YAML). An
integer given for a double is taken as that double, in a file, with ``-p`` and at run time.

Every parameter is declared with a descriptor (units in the description, taken from the core
dataclasses' ``field(metadata={"description": ...})``; ranges where the core validator has a
closed range; ``read_only`` for those that size queues or buffers). The parameter callbacks are
registered before the parameters are declared, so initial values (from ``--params-file`` or
``-p``) take the same path as later changes. The on-set callback only validates: the candidate
set is turned into :class:`RollParams`, :class:`IntegratorConfig`, :class:`ConditioningConfig` and
:class:`WelchConfig`, whose own validators give the refusal reason. The post-set callback
(``add_post_set_parameters_callback``, rclpy's "after the parameters are set" hook) applies the
accepted set, under the lock. (Declaration calls the
callback once per parameter, so the cross-field checks, such as ``h_m > r_m``, run once on the
complete initial set; a refusal there stops the node with the validator's message.)

A change of a ``model.*``, ``conditioning.*``, ``dt_s`` or ``integrator_scheme`` parameter
applies atomically between two samples: the post-set callback builds a new :class:`Pipeline` and the next
sample **restarts the model from static equilibrium** (as after a sensor gap); the counters carry
on, the spectra and exposure restart because they would otherwise mix two models. Change coupled
values (``model.r_m`` with ``model.h_m``) together with ``set_parameters_atomically``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import AccelStamped
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import CallbackGroup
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
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions, install_signal_handlers
from sensor_msgs.msg import Imu, JointState

from ..analysis.spectra import WelchConfig
from ..core.errors import NptsRollError, ParameterError
from ..core.params import ROS_PREFIX
from ..core.pipeline import N_COLS, Counters, Pipeline, Predictions
from ..io import cdr, topics
from ..jobs.diagnostics import DiagnosticsEstimator
from ..jobs.settings import ParamSpec, Settings, check_values, field_docs, load_values, parameter_specs, parse_value
from .estimation import EstimationPath
from .imu_path import ImuThread, ImuThreadGroup, SampleLock, private_api_problem
from .spectra_publisher import SpectraPublisher
from .startup import StartupError, joining
from .trip import TripKeeper

NS_PER_S = 1_000_000_000

# --- parameters ----------------------------------------------------------------------------------

# Names kept for callers of this module; the definitions are pure and live in npts_roll.jobs.settings.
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
_REBUILD_NAMES = ("dt_s", "integrator_scheme")
#: Python's thread switch interval in the roll_node process [s] (the default is 5 ms).
_GIL_SWITCH_S = 0.0005
#: How often the executor hands the queued rows to the monitor [s].
_FLUSH_PERIOD_S = 0.5
#: diagnostic_msgs levels by the number the pure estimator gives (OK, WARN, ERROR).
_LEVELS = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR)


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


class RollNode(Node):
    """The live node; see the module docstring for topics, parameters and real-time behaviour.

    Composed of the pure settings (:mod:`npts_roll.jobs.settings`), the IMU path
    (:mod:`npts_roll.ros.imu_path`), the spectra and metrics publishing
    (:mod:`npts_roll.ros.spectra_publisher`) and the diagnostics estimator
    (:mod:`npts_roll.jobs.diagnostics`). ``imu_thread``: False runs floor/imu on the executor
    (rclpy's public API); None (default) uses the IMU thread where the installed rclpy is the one
    it is written for.
    """

    def __init__(self, *, imu_thread: bool | None = None, joining: AbstractContextManager[Any] | None = None,
                 **kwargs: Any) -> None:
        # ``joining`` wraps the participant's creation (npts_roll.ros.startup.joining, from main()).
        with joining or contextlib.nullcontext():
            super().__init__(topics.NODE_NAME, **kwargs)
        self._sample_lock = SampleLock()
        self._input_stopped = False
        self._specs = {s.name: s for s in parameter_specs()}
        self._values: dict[str, Any] = {name: s.default for name, s in self._specs.items()}
        self._declaring = True
        self._widen_overrides()
        # Registered before declaring, so initial values go through the same callbacks.
        self.add_pre_set_parameters_callback(self._widen)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._on_parameters_set)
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
        self.diag = DiagnosticsEstimator(max_lag_s=s.max_lag_s, now_ns=time.monotonic_ns())
        self._diag_name = topics.diagnostic_name(self.get_fully_qualified_name().lstrip("/"))
        # Output messages as CDR templates: only the stamp and the numbers change per sample.
        self._set_frames(s)

        out_qos = _to_qos(s.output_qos)
        low_qos = _to_qos(topics.low_rate_qos(s.output_qos))
        self.spectra = SpectraPublisher(s, publisher=lambda msg_type, topic: self._publisher(msg_type, topic, low_qos),
                                        locked=self._locked, logger=self.get_logger())
        self._diag_pub = self._publisher(DiagnosticArray, topics.DIAGNOSTICS, _to_qos(topics.DIAGNOSTICS_QOS))

        problem = "" if imu_thread is False else private_api_problem()
        self._use_thread = imu_thread is not False and not problem
        if problem:
            self.get_logger().warning(f"{problem}: floor/imu runs on the executor instead of the IMU thread "
                                      "(rclpy's public API; the same answers at a higher CPU cost)")
        # The three per-sample topics belong to the IMU path, their "matched" events too: a topic
        # nobody subscribes to is neither encoded nor published, and a new subscriber gets the
        # samples from at most imu_path.EVENTS_PERIOD_NS after its match on.
        group: CallbackGroup | None = ImuThreadGroup() if self._use_thread else None
        self._live = [False, False, False]
        per_sample = ((AccelStamped, topics.NPTS_ACCEL), (AccelStamped, topics.PATIENT_ACCEL), (JointState, topics.NPTS_STATE))
        try:
            self._npts_pub, self._patient_pub, self._state_pub = (
                self._publisher(msg_type, topic, out_qos, matched=self._matched_callback(i), callback_group=group)
                for i, (msg_type, topic) in enumerate(per_sample))
            for i, pub in enumerate((self._npts_pub, self._patient_pub, self._state_pub)):
                self._live[i] = pub.get_subscription_count() > 0
        except UnsupportedEventTypeError:  # pragma: no cover - an rmw without matched events: always publish
            self._npts_pub, self._patient_pub, self._state_pub = (
                self._publisher(msg_type, topic, out_qos, callback_group=group) for msg_type, topic in per_sample)
            self._live = [True, True, True]
        # The public publish (raw bytes); the IMU thread swaps in the calls without rclpy's
        # per-call handle guard, as it holds the handles in use while it runs.
        self._publish_raw: tuple[Callable[[bytes], None], ...] = tuple(
            p.publish for p in (self._npts_pub, self._patient_pub, self._state_pub))

        imu_qos = _to_qos(s.imu_qos, qos_profile_sensor_data)
        try:
            events = SubscriptionEventCallbacks(message_lost=self._on_message_lost)
            self._imu_sub = self.create_subscription(Imu, topics.IMU, self._on_imu, imu_qos, raw=True,
                                                     callback_group=group, event_callbacks=events)
        except UnsupportedEventTypeError:  # pragma: no cover - rmw without message-lost events
            self._imu_sub = self.create_subscription(Imu, topics.IMU, self._on_imu, imu_qos, raw=True, callback_group=group)
        # Online estimation (estimation.measure): its own module; None leaves the node as it was.
        self.estimation = None if s.estimation is None else EstimationPath(
            self, s, imu_qos=imu_qos, out_qos=out_qos, low_qos=low_qos, locked=self._locked, out_cols=self._out_cols,
            imu_group=group, stopped=lambda: self._input_stopped, welch=self._rolling_welch)

        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._psd_timer = self.create_timer(1.0 / s.psd_rate_hz, self._on_psd_timer, clock=self._steady)
        self._diag_timer = self.create_timer(topics.DIAGNOSTICS_PERIOD_S, self._on_diag_timer, clock=self._steady)
        # A timer, not a guard condition the IMU thread triggers: every rclpy executor runs timers.
        self._flush_timer = self.create_timer(_FLUSH_PERIOD_S, self.spectra.flush, clock=self._steady)
        # Trips (npts_roll.ros.trip): fed the flushed blocks, in the executor, never on the IMU path.
        self.trip = TripKeeper(self, settings=lambda: self.settings, counters=self._trip_counters, qos=low_qos,
                               clock=self._steady)
        self.spectra.listeners.append(self.trip.push)
        # Logged by main() once the signal handlers are in place: a signal after "ready" is a clean stop.
        self.ready_line = (
            f"npts_roll roll_node ready: {self.resolve_topic_name(topics.IMU)} ({s.imu_qos.reliability}, depth "
            f"{s.imu_qos.depth}) -> {self.resolve_topic_name(topics.NPTS_ACCEL)}, "
            f"{self.resolve_topic_name(topics.PATIENT_ACCEL)}, {self.resolve_topic_name(topics.NPTS_STATE)} "
            f"({s.output_qos.reliability}); {s.integrator.scheme} dt {s.integrator.dt_s * 1e3:g} ms, "
            f"K {s.params.K_n_per_m:g} N/m, C {s.params.C_ns_per_m:g} N s/m"
        )
        self._pump: ImuThread | None = None
        if self._use_thread:
            self._pump = ImuThread(context=self.context, subscription=self._imu_sub,
                                   publishers=(self._npts_pub, self._patient_pub, self._state_pub),
                                   sample_lock=self._sample_lock, on_raw=self._on_raw, on_failure=self._sample_failed,
                                   set_publish=self._set_publish, logger=self.get_logger(),
                                   also=[] if self.estimation is None else self.estimation.taken())
            self._pump.start()

    # Counts kept by the diagnostics estimator and the monitor of the spectra, for callers and tests.
    received = property(lambda self: self.diag.received)
    lag_drops = property(lambda self: self.diag.lag_drops)
    failed = property(lambda self: self.diag.failed)
    last_failure = property(lambda self: self.diag.last_failure)
    missed_by_stamp = property(lambda self: self.diag.missed_by_stamp)
    monitor = property(lambda self: self.spectra.monitor)

    @property
    def uses_imu_thread(self) -> bool:
        """Whether floor/imu is taken by the IMU thread (else by the executor, rclpy's public API)."""
        return self._use_thread

    def stop_input(self) -> None:
        """Stop the IMU thread (idempotent): no sample is taken or answered after this returns."""
        pump = getattr(self, "_pump", None)
        if pump is not None:
            pump.stop()
            self._pump = None
        self._input_stopped = True  # the executor's path: a callback already taken answers nothing
        with self._sample_lock.lock:  # nor is one still running
            pass

    def destroy_node(self) -> None:
        """Stop the IMU thread first: it uses the subscription and the publishers; then write the trip."""
        self.stop_input()
        trip = getattr(self, "trip", None)
        if trip is not None:
            self.spectra.flush()  # the last rows count in the trip
            trip.close()
        super().destroy_node()

    def _publisher(self, msg_type: Any, topic: str, qos: QoSProfile, *,
                   matched: Callable[[QoSPublisherMatchedInfo], None] | None = None,
                   callback_group: CallbackGroup | None = None) -> Any:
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

    def _set_publish(self, publish: tuple[Callable[[bytes], None], ...]) -> None:
        self._publish_raw = publish

    # --- parameters ------------------------------------------------------------------------------

    def _widen(self, params: list[Parameter]) -> list[Parameter]:
        """An integer for a double parameter is taken as that double, as the params-file loader does.

        rclpy's static typing would refuse ``model.K_n_per_m: 330000`` (an integer) outright;
        :func:`npts_roll.jobs.settings.check_value` takes it, so the node does too.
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

    def _candidate(self, params: list[Parameter]) -> dict[str, Any]:
        return {**self._values, **{p.name: p.value for p in params if p.name in self._specs}}

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Validation only: the candidate set through the core validators (rclpy's on-set callback)."""
        if self._declaring:  # values arrive one by one; the complete set is validated once declared
            return SetParametersResult(successful=True)
        try:
            NodeSettings.from_values(self._candidate(params))
        except ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _on_parameters_set(self, params: list[Parameter]) -> None:
        """The accepted values applied (rclpy's post-set callback, once they are set)."""
        candidate = self._candidate(params)
        changed = {name for name, value in candidate.items() if value != self._values[name]}
        self._values = candidate
        if self._declaring or not changed:
            return
        settings = NodeSettings.from_values(candidate)  # validated by the on-set callback: cannot fail
        with self._locked():
            self._apply(settings, changed)

    def _apply(self, settings: NodeSettings, changed: set[str]) -> None:
        """Apply validated settings between two samples (the caller holds the lock)."""
        old = self.settings
        self.settings = settings
        if any(n.startswith(_REBUILD_PREFIXES) or n in _REBUILD_NAMES for n in changed):
            counters: Counters = self.pipeline.counters
            self.pipeline = settings.make_pipeline()
            self.pipeline.counters = counters
            self._use_orientation = settings.conditioning.use_orientation
            self.spectra.restart(settings)  # rows of the old model are not mixed into the new spectra
            if self.estimation is not None:
                self.estimation.restart(settings)
            self.get_logger().info(f"model changed ({', '.join(sorted(changed))}): the next sample restarts "
                                   "the model from equilibrium; spectra and exposure restart")
        if settings.psd_rate_hz != old.psd_rate_hz:
            self._psd_timer.cancel()
            self.destroy_timer(self._psd_timer)
            self._psd_timer = self.create_timer(1.0 / settings.psd_rate_hz, self._on_psd_timer, clock=self._steady)
        self._set_frames(settings)
        self.diag.max_lag_ns = int(settings.max_lag_s * NS_PER_S)

    def _set_frames(self, s: NodeSettings) -> None:
        self._npts_tpl = cdr.accel_stamped_template(s.npts_frame_id)
        self._patient_tpl = cdr.accel_stamped_template(s.patient_frame_id)
        self._state_tpl = cdr.joint_state_template(s.npts_frame_id, topics.STATE_JOINTS)

    def _warm_up(self) -> None:
        """Load the compiled kernels now, so the first real sample is not late by their load time."""
        p = Pipeline()
        p.push(0, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0))
        p.push(1_000_000, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0))

    # --- per sample ------------------------------------------------------------------------------

    def _on_message_lost(self, info: QoSMessageLostInfo) -> None:
        self.diag.message_lost(int(info.total_count_change))

    def _on_imu(self, raw: bytes) -> None:
        """The subscription's callback, where the executor takes floor/imu (no IMU thread)."""
        with self._sample_lock.lock:
            if self._input_stopped:
                return
            try:
                self._on_raw(raw)
            except Exception as exc:  # one sample's failure must not stop the IMU path
                self._sample_failed(exc)

    def _sample_failed(self, exc: Exception) -> None:
        if self.diag.sample_failed(exc):
            self.get_logger().error(f"a floor/imu sample failed, counted as failed: {exc!r}")

    def _trip_counters(self) -> dict[str, int]:
        """The pipeline's rejected and reset counts, for the trip (executor; takes the lock)."""
        with self._locked():
            c = self.pipeline.counters
            return {**{f"rejected.{k}": v for k, v in c.rejected.items()}, **{f"resets.{k}": v for k, v in c.resets.items()}}

    def _locked(self) -> Any:
        """The sample lock, for executor callbacks (:meth:`SampleLock.locked`)."""
        return self._sample_lock.locked()

    def _on_raw(self, raw: bytes) -> None:
        """One raw CDR Imu: decoded here, so rclpy never builds the Python message (see module doc)."""
        t0 = time.perf_counter_ns()
        sample = cdr.decode_imu_message(raw)
        diag = self.diag
        if isinstance(sample, str):
            diag.undecodable(sample, time.monotonic_ns())
            return
        stamp_ns = sample.stamp_ns
        if not diag.arrive(stamp_ns, time.monotonic_ns()):
            return  # dropped for lag (counted)
        if stamp_ns < 0:  # the pipeline counts it as bad_stamp
            self.pipeline.push(stamp_ns, sample.linear_acceleration, sample.angular_velocity, None)
            return
        q = None
        if self._use_orientation and sample.orientation_cov0 != -1.0:
            q = sample.orientation
        code, row = self.pipeline.push(stamp_ns, sample.linear_acceleration, sample.angular_velocity, q)
        answered = None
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
            if not self.spectra.add(stamp_ns, code, row):
                diag.skip_spectra()
            answered = stamp_ns
            if self.estimation is not None:
                self.estimation.floor(stamp_ns, code, row)
        diag.finish(answered, time.perf_counter_ns() - t0, sample.frame_id)

    # --- spectra, metrics and diagnostics --------------------------------------------------------

    def _rolling_welch(self) -> WelchConfig | None:
        """The rolling PSDs' Welch settings, once the monitor knows the floor's rate."""
        monitor = self.spectra.monitor
        return monitor.welch if monitor is not None else None

    def _on_psd_timer(self) -> None:
        self.spectra.publish(self.diag.last_stamp_ns)

    def _on_diag_timer(self) -> None:
        with self._locked():  # the IMU path's counters and run bookkeeping, read and reset together
            status = self._diag_status()
        self.trip.annotate(status)
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status]
        if self.estimation is not None:
            array.status.append(self.estimation.diagnostic(self.get_fully_qualified_name().lstrip("/")))
            self.estimation.publish_parameters()
            self.estimation.publish_transmission()
        self._diag_pub.publish(array)

    def _diag_status(self) -> DiagnosticStatus:
        """The estimator's report of the period as a DiagnosticStatus (the caller holds the lock)."""
        monitor = self.spectra.monitor
        report = self.diag.tick(time.monotonic_ns(), self.pipeline, self.settings,
                                spectra_fs_hz=monitor.fs_hz if monitor else None,
                                thread_error=self._pump.error if self._pump is not None else None,
                                monitor_error=self.spectra.monitor_error)
        for line in report.log_info:
            self.get_logger().info(line)
        for line in report.log_warning:
            self.get_logger().warning(line)
        status = DiagnosticStatus(level=_LEVELS[report.level], name=self._diag_name, message=report.message,
                                  hardware_id=self.diag.hardware_id)
        status.values = [KeyValue(key=k, value=v) for k, v in report.values.items()]
        # Discovery as the node sees it: a subscriber matched here is one the answers reach.
        status.values += [KeyValue(key=topics.DIAG_SUBSCRIBERS_PREFIX + topic, value=str(pub.get_subscription_count()))
                          for topic, pub in ((topics.NPTS_ACCEL, self._npts_pub), (topics.PATIENT_ACCEL, self._patient_pub),
                                             (topics.NPTS_STATE, self._state_pub))]
        status.values.append(KeyValue(key=topics.DIAG_IMU_PUBLISHERS, value=str(self._imu_sub.get_publisher_count())))
        return status

    def final_report(self) -> str:
        """The closing log line; closes the run of stamps still open, so its holes are counted."""
        return self.diag.final_report(self.pipeline)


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


def _record_signals() -> list[int]:
    """Remember SIGINT and SIGTERM as they come, under rclpy's own handlers.

    rclpy's handlers (installed once the node is made) shut the context down and then call the handler
    that was there before them (rclpy ``signal_handler.cpp``): this one, which only records the
    signal, so that :func:`main` can exit 128 + its number as a shell expects (130, 143).
    """
    got: list[int] = []

    def remember(signum: int, frame: object) -> None:
        got.append(signum)

    signal.signal(signal.SIGINT, remember)
    signal.signal(signal.SIGTERM, remember)
    return got


def main(args: list[str] | None = None) -> int:
    """``ros2 run npts_roll roll_node [--ros-args ...]``; 130 after SIGINT, 143 after SIGTERM, 0 otherwise.

    Either signal is a clean shutdown: every sample taken is answered and counted in the closing
    line. Invalid parameters (an unknown or misspelt key, a wrong type, a file that is not YAML)
    exit 2 with one line on stderr naming the file, the key and the problem, before rclpy starts.
    """
    try:
        check_ros_args(sys.argv if args is None else args)
    except ParameterError as exc:
        print(f"{topics.NODE_NAME}: error: {exc}", file=sys.stderr)
        return 2
    # The IMU thread and the executor's timers share the GIL; by default a thread waiting for it
    # waits up to 5 ms for the other to reach a switch point, longer than a 1 kHz sample interval.
    sys.setswitchinterval(_GIL_SWITCH_S)
    signals = _record_signals()
    # rclpy's handlers come after the participant is made: until then a signal takes its default
    # action (npts_roll.ros.startup.joining), as no Python handler runs while DDS joins.
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node: RollNode | None = None
    code = 0
    try:
        node = RollNode(joining=joining(topics.NODE_NAME))
        install_signal_handlers(SignalHandlerOptions.ALL)
        node.get_logger().info(node.ready_line)
        rclpy.spin(node)
    except KeyboardInterrupt:
        signals.append(int(signal.SIGINT))  # raised where rclpy's handler was not in place yet
    except ExternalShutdownException:
        pass
    except StartupError as exc:
        print(f"{topics.NODE_NAME}: error: {exc}", file=sys.stderr, flush=True)
        code = exc.exit_code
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
    if code == 0 and signals:
        code = 128 + signals[0]  # the shell's convention, as docs/cli.md's exit-status table says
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
