"""The node's online estimation: measured IMUs in, ``estimate/*`` and a ``/diagnostics`` status out.

Enabled by ``estimation.measure`` (:mod:`npts_roll.jobs.estimation_settings`); without it the node
creates nothing of this module and behaves as it did. Every number comes from
:class:`npts_roll.core.estimator.Estimator`, fed with the pipeline's answered floor rows (in the
IMU path, under the sample lock) and the measured IMUs' raw CDR samples, taken as the floor IMU
is: by the node's IMU thread (:class:`npts_roll.ros.imu_path.ImuThread`, :meth:`EstimationPath.taken`)
or, on the public-API fallback, by the executor, each sample under the same lock. Estimates are published when the filter has
run a floor row, which waits for the measured IMUs to reach its stamp (at most
``estimation.max_delay_s``), and carry the floor row's stamp, with the conventions of the
predictions (``npts/accel``, ``patient/accel``: REP-103, FLU, along the NPTS body).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import AccelStamped
from rclpy.callback_groups import CallbackGroup
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import Imu, JointState

from ..analysis.spectra import WelchConfig
from ..core.estimator import N_EST_COLS, PARAM_NAMES, Estimator
from ..core.pipeline import N_COLS
from ..io import cdr, topics
from ..jobs.diagnostics import WARN
from ..jobs.estimation_status import parameter_values, status
from ..jobs.settings import Settings
from .imu_path import Taken
from .transmission import TransmissionPath


class EstimationPath:
    """Subscriptions, publishers and the estimator of one node (see the module docstring).

    ``out_cols``: kernel column and sign of npts lateral, vertical, roll acceleration, patient
    lateral, vertical (the node's own probe of ``Predictions``, so conventions stay in one place).
    """

    def __init__(self, node: Node, settings: Settings, *, imu_qos: QoSProfile, out_qos: QoSProfile,
                 low_qos: QoSProfile, locked: Callable[[], Any], out_cols: list[tuple[int, float]],
                 imu_group: CallbackGroup | None = None, stopped: Callable[[], bool] = lambda: False,
                 welch: Callable[[], WelchConfig | None] = lambda: None) -> None:
        """``imu_group``: the IMU thread's callback group, which takes the measured IMUs too
        (:meth:`taken`); None, and the executor takes them, under ``locked``, answering nothing
        once ``stopped()`` (the node's input stopped). ``welch``: the rolling PSDs' Welch settings
        at the floor's rate, None until known: the measured transmission uses the same."""
        assert settings.estimation is not None
        self._node = node
        self._locked = locked
        self._out_cols = out_cols
        self.settings = settings
        self.estimator: Estimator = settings.estimation.make_estimator(settings.params, settings.integrator)
        self.undecodable = 0
        self.failed = 0
        self.last_failure = ""
        self._failed_reported = 0  # self.failed at the last diagnostics period
        self._stopped = stopped
        self.received = dict.fromkeys(settings.estimation.topics, 0)
        self._npts_pub = node.create_publisher(AccelStamped, topics.ESTIMATE_NPTS_ACCEL, out_qos)
        self._patient_pub = node.create_publisher(AccelStamped, topics.ESTIMATE_PATIENT_ACCEL, out_qos)
        self._params_pub = node.create_publisher(JointState, topics.ESTIMATE_PARAMETERS, low_qos)
        #: The rolling measured transmission (``transmission/measured``).
        self.transmission = TransmissionPath(node, settings, low_qos, welch)
        self._npts_tpl = cdr.accel_stamped_template(settings.npts_frame_id)
        self._patient_tpl = cdr.accel_stamped_template(settings.patient_frame_id)
        self._names = topics.estimate_parameter_names(PARAM_NAMES)
        self._last_stamp_ns = -1
        self._threaded = imu_group is not None
        self._answer = {site: self._measured_answer(site) for site in settings.estimation.topics}
        self._subs = {
            site: node.create_subscription(Imu, topic, self._answer[site] if self._threaded else self._locked_answer(site),
                                           imu_qos, raw=True, callback_group=imu_group)
            for site, topic in settings.estimation.topics.items()}
        self._warm_up()

    def taken(self) -> list[Taken]:
        """The measured IMUs for the IMU thread (empty when the executor takes them)."""
        if not self._threaded:
            return []
        return [Taken(sub, self._answer[site], self._measured_failed) for site, sub in self._subs.items()]

    def _measured_failed(self, exc: Exception) -> None:
        self.failed += 1
        if self.failed == 1:
            self._node.get_logger().error(f"a measured IMU sample failed, counted as failed: {exc!r}")
        self.last_failure = repr(exc)

    def _warm_up(self) -> None:
        """Compile-load the filter's kernels now, not at the first real sample."""
        est = self.settings.estimation.make_estimator(self.settings.params, self.settings.integrator)  # type: ignore[union-attr]
        site = self.settings.estimation.config.measure[0]  # type: ignore[union-attr]
        est.push_measured(site, 1_000_000, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0))
        rows = np.zeros((2, N_COLS))
        est.push_floor(np.array([0, 1_000_000]), np.zeros(2, dtype=np.int8), rows)
        est.flush()

    def restart(self, settings: Settings) -> None:
        """A new model (the node rebuilt its pipeline): a new filter with the new priors."""
        assert settings.estimation is not None
        self.settings = settings
        self.estimator = settings.estimation.make_estimator(settings.params, settings.integrator)
        self.transmission.restart(settings)

    def _measured_answer(self, site: str) -> Callable[[bytes], None]:
        """One raw CDR sample of ``site``'s IMU, the sample lock held by the caller."""
        no_stamps, no_status, no_rows = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int8), np.zeros((0, N_COLS))
        assert self.settings.estimation is not None
        offset_ns = round(self.settings.estimation.config.stamp_offset_s * 1e9)  # onto the floor's clock

        def on_measured(raw: bytes) -> None:
            sample = cdr.decode_imu_message(raw)
            if isinstance(sample, str):
                self.undecodable += 1
                return
            self.received[site] += 1
            code = self.estimator.push_measured(site, sample.stamp_ns, sample.linear_acceleration,
                                                sample.angular_velocity)
            self._publish(self.estimator.push_floor(no_stamps, no_status, no_rows))
            self.transmission.body(site, sample.stamp_ns + offset_ns, code, float(self.estimator.last_conditioned()[1]))

        return on_measured

    def _locked_answer(self, site: str) -> Callable[[bytes], None]:
        """The executor's callback: the answer under the sample lock, a failure counted."""
        answer = self._answer[site]

        def on_measured(raw: bytes) -> None:
            with self._locked():
                if self._stopped():
                    return
                try:
                    answer(raw)
                except Exception as exc:  # one sample's failure must not stop the executor
                    self._measured_failed(exc)

        return on_measured

    def floor(self, stamp_ns: int, code: int, row: np.ndarray) -> None:
        """One answered floor row of the pipeline (in the IMU path, the lock held)."""
        self._publish(self.estimator.push_floor(np.array([stamp_ns], dtype=np.int64), np.array([code], dtype=np.int8),
                                                row.reshape(1, N_COLS)))
        self.transmission.floor(stamp_ns, code, row)

    def _publish(self, ready: int) -> None:
        if not ready:
            return
        stamps, rows = self.estimator.take()
        (c0, s0), (c1, s1), (c2, s2), (c3, s3), (c4, s4) = self._out_cols
        npts_live = self._npts_pub.get_subscription_count() > 0
        patient_live = self._patient_pub.get_subscription_count() > 0
        for t, r in zip(stamps.tolist(), rows.tolist(), strict=True):
            if npts_live:
                self._npts_pub.publish(self._npts_tpl.encode(t, (0.0, s0 * r[c0], s1 * r[c1], s2 * r[c2], 0.0, 0.0)))
            if patient_live:
                self._patient_pub.publish(self._patient_tpl.encode(t, (0.0, s3 * r[c3], s4 * r[c4], 0.0, 0.0, 0.0)))
        self._last_stamp_ns = int(stamps[-1])
        assert rows.shape[1] == N_EST_COLS

    # --- low rate: parameters and diagnostics (executor, 1 Hz) -----------------------------------

    def publish_parameters(self) -> None:
        with self._locked():
            values = parameter_values(self.estimator)
            stamp = self._last_stamp_ns
        if stamp < 0:
            return
        msg = JointState()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        msg.header.frame_id = self.settings.npts_frame_id
        msg.name = list(self._names)
        msg.position = values
        self._params_pub.publish(msg)

    def publish_transmission(self) -> None:
        """``transmission/measured``: each pair's figures over the last K segments (NaN: not measured)."""
        with self._locked():
            msg = self.transmission.message(self._last_stamp_ns, self.settings.npts_frame_id) \
                if self._last_stamp_ns >= 0 else None
        if msg is not None:
            self.transmission.publish(msg)

    def diagnostic(self, node_name: str) -> DiagnosticStatus:
        """The estimation status (:func:`npts_roll.jobs.estimation_status.status`): WARN, with the
        reason, when the filter is blind or the model no longer explains the measurements."""
        with self._locked():
            received = {s: n for s, n in self.received.items()}
            failed_now = self.failed - self._failed_reported
            self._failed_reported = self.failed
            st = status(self.estimator, received=received, failed_now=failed_now, last_failure=self.last_failure)
            transmission = self.transmission.diagnostic_values()
        values = dict(st.values)
        values.update(transmission)
        values["undecodable"] = str(self.undecodable)
        values["failed"] = f"{failed_now} in this period, {self.failed} in all" + (
            f" (last: {self.last_failure})" if self.failed else "")
        level = DiagnosticStatus.WARN if st.level == WARN else DiagnosticStatus.OK
        out = DiagnosticStatus(level=level, name=f"{node_name}: {topics.ESTIMATION_DIAGNOSTIC_SUFFIX}",
                               message=st.message, hardware_id="")
        out.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        return out
