"""roll_node with ``estimation.measure`` over real loopback DDS: the estimates it publishes are the
offline Estimator's on the same samples (one compiled kernel; rounding only), with the topics,
names and diagnostics of docs/topics.md; a node without it publishes no estimate topic."""

from __future__ import annotations

import signal
from collections.abc import Iterator
from itertools import count
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose
from ros_harness import LOSSLESS_ARGS, START_TIMEOUT_S, Harness, NodeProcess, after, node_command, stamp_ns

from npts_roll.core.estimator import PARAM_NAMES, Estimator, EstimatorConfig
from npts_roll.core.params import RollParams
from npts_roll.core.pipeline import Pipeline, Predictions
from npts_roll.io import topics
from npts_roll.sim.road_test import Imu, road_test

_NS = count()
TRUTH = RollParams(K_n_per_m=396000.0, C_ns_per_m=1360.0)


@pytest.fixture(scope="module")
def harness() -> Iterator[Harness]:
    h = Harness("estimation_test_client")
    yield h
    h.close()


class EstimateClient:
    def __init__(self, h: Harness, ns: str) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import AccelStamped
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Imu as ImuMsg
        from sensor_msgs.msg import JointState

        self.h = h
        deep = QoSProfile(depth=8000, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        node = h.node
        self.floor_pub = node.create_publisher(ImuMsg, f"{ns}/{topics.IMU}", deep)
        self.npts_imu_pub = node.create_publisher(ImuMsg, f"{ns}/{topics.NPTS_IMU}", deep)
        self.npts: dict[int, Any] = {}
        self.patient: dict[int, Any] = {}
        self.params: list[Any] = []
        self.diag: list[Any] = []
        self.subs = [
            node.create_subscription(AccelStamped, f"{ns}/{topics.ESTIMATE_NPTS_ACCEL}",
                                     lambda m: self.npts.__setitem__(stamp_ns(m), m), deep),
            node.create_subscription(AccelStamped, f"{ns}/{topics.ESTIMATE_PATIENT_ACCEL}",
                                     lambda m: self.patient.__setitem__(stamp_ns(m), m), deep),
            node.create_subscription(JointState, f"{ns}/{topics.ESTIMATE_PARAMETERS}", self.params.append, latched),
            node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, self._on_diag, 10),
        ]
        self.diag_name = f"{ns.strip('/')}/{topics.NODE_NAME}: {topics.ESTIMATION_DIAGNOSTIC_SUFFIX}"

    def _on_diag(self, msg: Any) -> None:
        self.diag += [s for s in msg.status if s.name == self.diag_name]

    def publish(self, pub: Any, imu: Imu, lo: int, hi: int) -> None:
        from sensor_msgs.msg import Imu as ImuMsg

        msg = ImuMsg()
        msg.orientation_covariance[0] = -1.0
        for i in range(lo, hi):
            s = int(imu.stamp_ns[i])
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(s, 1_000_000_000)
            msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = (float(v) for v in imu.acc[i])
            msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = (float(v) for v in imu.gyro[i])
            pub.publish(msg)

    def close(self) -> None:
        for s in self.subs:
            self.h.node.destroy_subscription(s)
        self.h.node.destroy_publisher(self.floor_pub)
        self.h.node.destroy_publisher(self.npts_imu_pub)


def offline_estimates(rt: Any) -> tuple[np.ndarray, Predictions]:
    """The offline Estimator's estimates of the road test (floor and NPTS IMUs, max_delay_s 5)."""
    t, pred, _ = offline_estimator(rt)
    return t, pred


def offline_estimator(rt: Any) -> tuple[np.ndarray, Predictions, Estimator]:
    _, pred = Pipeline().push_batch(rt.floor.stamp_ns, rt.floor.acc, rt.floor.gyro)
    est = Estimator(config=EstimatorConfig(measure=("npts",), max_delay_s=5.0))
    est.push_measured_batch("npts", rt.npts.stamp_ns, rt.npts.acc, rt.npts.gyro)
    est.push_floor(pred.stamp_ns, pred.status, pred.raw)
    t, rows = est.take()
    return t, Predictions.from_rows(t, np.zeros(t.size, dtype=np.int8), rows[:, :18]), est


def test_node_estimates_equal_the_offline_estimator(harness: Harness) -> None:
    ns = f"/t_est_{next(_NS)}"
    rt = road_test(TRUTH, duration_s=4.0, rate_hz=400.0, seed=8)
    proc = NodeProcess(node_command(ns, *LOSSLESS_ARGS, "estimation.measure:=npts/imu", "estimation.max_delay_s:=5.0"))
    client = EstimateClient(harness, ns)
    try:
        proc.wait_for("npts_roll roll_node ready")
        harness.spin_until(lambda: client.floor_pub.get_subscription_count() >= 1
                           and client.npts_imu_pub.get_subscription_count() >= 1
                           and client.subs[0].get_publisher_count() >= 1, START_TIMEOUT_S, "discovery")
        harness.spin_until(after(0.5), 2.0, "settling")
        n = rt.floor.stamp_ns.size
        for lo in range(0, n, 100):  # the NPTS IMU a little ahead, as a second sensor may be
            client.publish(client.npts_imu_pub, rt.npts, lo, min(n, lo + 100))
            client.publish(client.floor_pub, rt.floor, lo, min(n, lo + 100))
            harness.executor.spin_once(timeout_sec=0.0)
        # The last floor rows wait for a later NPTS sample (or max_delay_s past the last floor one).
        harness.spin_until(lambda: len(client.npts) >= n - 2, 120.0, "the estimates")
        harness.spin_until(lambda: bool(client.diag) and bool(client.params), 10.0, "diagnostics and parameters")
        harness.spin_until(after(1.2), 3.0, "one more diagnostics period")
    finally:
        code = proc.stop(signal.SIGINT)
        client.close()
    assert code == 130, proc.output  # SIGINT: 130, as docs/cli.md says

    t, offline, offline_est = offline_estimator(rt)
    stamps = sorted(client.npts)
    idx = np.searchsorted(t, stamps)
    assert np.array_equal(t[idx], stamps)
    tol = {"rtol": 0.0, "atol": 1e-9}
    assert_allclose([client.npts[s].accel.linear.z for s in stamps], offline.npts_vertical_m_s2[idx], **tol)
    assert_allclose([client.npts[s].accel.linear.y for s in stamps], offline.npts_lateral_m_s2[idx], **tol)
    assert_allclose([client.npts[s].accel.angular.x for s in stamps], offline.npts_roll_acc_rad_s2[idx], **tol)
    assert sorted(client.patient) == stamps
    assert_allclose([client.patient[s].accel.linear.z for s in stamps], offline.patient_vertical_m_s2[idx], **tol)
    assert {client.npts[s].header.frame_id for s in stamps} == {topics.NPTS_FRAME}

    msg = client.params[-1]
    assert list(msg.name) == topics.estimate_parameter_names(PARAM_NAMES)
    values = dict(zip(msg.name, msg.position, strict=True))
    assert values["K_n_per_m"] == pytest.approx(TRUTH.K_n_per_m, rel=0.05)
    assert values["K_n_per_m.resolved"] == 1.0
    # The mattress (at its prior here) and where the patient estimate comes from, as offline.
    final = {p.name: p for p in offline_est.parameters()}
    assert values["k_n_per_m.resolved"] == float(final["k_n_per_m"].resolved)
    assert values["patient.from_filter"] == float(offline_est.patient_from_filter)
    assert values["numerical_restarts"] == 0.0
    last = client.diag[-1]
    kv = {v.key: v.value for v in last.values}
    assert "fit.nis_per_dof" in kv and "parameter.K_n_per_m" in kv
    assert (kv["patient.source"] == "filter") is offline_est.patient_from_filter
    assert float(kv["measurements.updates"]) > 0


def test_without_estimation_the_node_publishes_no_estimate(harness: Harness) -> None:
    ns = f"/t_est_{next(_NS)}"
    proc = NodeProcess(node_command(ns))
    client = EstimateClient(harness, ns)
    try:
        proc.wait_for("npts_roll roll_node ready")
        harness.spin_until(lambda: client.floor_pub.get_subscription_count() >= 1, START_TIMEOUT_S, "discovery")
        harness.spin_until(after(1.5), 3.0, "a diagnostics period")
        assert client.npts_imu_pub.get_subscription_count() == 0
        assert all(s.get_publisher_count() == 0 for s in client.subs[:3])
        assert not client.diag
    finally:
        proc.stop(signal.SIGINT)
        client.close()


def test_an_unknown_measured_topic_stops_the_node_with_the_reason() -> None:
    proc = NodeProcess(node_command("/t_est_bad", "estimation.measure:=floor/imu"))
    code = proc.proc.wait(timeout=START_TIMEOUT_S)
    proc._reader.join(timeout=5)
    assert code != 0
    assert "not a measured IMU topic" in proc.output


@pytest.mark.parametrize("imu_thread", [True, False], ids=["imu-thread", "executor"])
def test_the_measured_imu_is_taken_by_the_floor_imus_path_and_gives_the_offline_estimates(
        harness: Harness, imu_thread: bool) -> None:
    """In this process: with the IMU thread the measured IMU is taken by that thread (not by the
    executor, whose per-message cost at 1 kHz was the node's bottleneck), without it by the
    executor; both give the offline estimator's numbers."""
    from rclpy.parameter import Parameter

    from npts_roll.ros.imu_path import ImuThreadGroup
    from npts_roll.ros.node import RollNode

    ns = f"/t_est_inproc_{next(_NS)}"
    rt = road_test(TRUTH, duration_s=2.0, rate_hz=400.0, seed=9)
    node = RollNode(context=harness.context, namespace=ns, imu_thread=imu_thread,
                    parameter_overrides=[Parameter("imu_qos_reliability", value="reliable"),
                                         Parameter("imu_qos_depth", value=2000),
                                         Parameter("output_qos_depth", value=2000),
                                         Parameter("max_lag_s", value=0.0),
                                         Parameter("estimation.measure", value="npts/imu"),
                                         Parameter("estimation.max_delay_s", value=5.0)])
    assert node.uses_imu_thread is imu_thread and node.estimation is not None
    measured_sub = node.estimation._subs["npts"]
    assert isinstance(measured_sub.callback_group, ImuThreadGroup) is imu_thread
    assert len(node.estimation.taken()) == (1 if imu_thread else 0)
    harness.executor.add_node(node)
    client = EstimateClient(harness, ns)
    try:
        harness.spin_until(lambda: client.floor_pub.get_subscription_count() >= 1
                           and client.npts_imu_pub.get_subscription_count() >= 1
                           and client.subs[1].get_publisher_count() >= 1, START_TIMEOUT_S, "discovery")
        n = rt.floor.stamp_ns.size
        for lo in range(0, n, 100):
            client.publish(client.npts_imu_pub, rt.npts, lo, min(n, lo + 100))
            client.publish(client.floor_pub, rt.floor, lo, min(n, lo + 100))
            harness.executor.spin_once(timeout_sec=0.0)
        harness.spin_until(lambda: len(client.patient) >= n - 2 and node.estimation.received["npts"] == n,  # type: ignore[union-attr]
                           60.0, "the estimates and every NPTS sample")
        assert node.estimation.failed == 0 and node.estimation.undecodable == 0
    finally:
        client.close()
        harness.executor.remove_node(node)
        node.destroy_node()

    t, offline = offline_estimates(rt)
    stamps = sorted(client.patient)
    idx = np.searchsorted(t, stamps)
    assert np.array_equal(t[idx], stamps)
    assert_allclose([client.patient[s].accel.linear.z for s in stamps], offline.patient_vertical_m_s2[idx],
                    rtol=0.0, atol=1e-9)


def test_the_measured_transmission_finds_the_vehicles_resonance_not_the_models(harness: Harness) -> None:
    """In this process, over DDS: a road test whose NPTS is stiffer than the node's model (TRUTH):
    transmission/measured puts the floor-to-NPTS peak where TRUTH's transmissibility has it, with
    the model's own peak beside it, and the pairs with the unmeasured patient IMU are NaN."""
    from rclpy.parameter import Parameter
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from npts_roll.core.model import transmissibility
    from npts_roll.ros.node import RollNode

    ns = f"/t_est_tx_{next(_NS)}"
    rt = road_test(TRUTH, duration_s=40.0, rate_hz=200.0, seed=11)  # about 38 segments of 2 s: 20 kept
    node = RollNode(context=harness.context, namespace=ns,
                    parameter_overrides=[Parameter("imu_qos_reliability", value="reliable"),
                                         Parameter("imu_qos_depth", value=5000),
                                         Parameter("max_lag_s", value=0.0),
                                         Parameter("psd.nperseg", value=400), Parameter("psd.noverlap", value=200),
                                         Parameter("psd.nfft", value=400), Parameter("psd.n_segments", value=20),
                                         Parameter("estimation.measure", value="npts/imu"),
                                         Parameter("estimation.max_delay_s", value=5.0)])
    harness.executor.add_node(node)
    client = EstimateClient(harness, ns)
    seen: list[Any] = []
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    sub = harness.node.create_subscription(JointState, f"{ns}/{topics.TRANSMISSION_MEASURED}", seen.append, latched)
    n = rt.floor.stamp_ns.size

    def settled() -> bool:
        if not seen:
            return False
        v = dict(zip(seen[-1].name, seen[-1].position, strict=True))
        return v["floor_to_npts_vertical.segments_averaged"] >= 20
    try:
        harness.spin_until(lambda: client.floor_pub.get_subscription_count() >= 1
                           and client.npts_imu_pub.get_subscription_count() >= 1, START_TIMEOUT_S, "discovery")
        for lo in range(0, n, 100):
            client.publish(client.npts_imu_pub, rt.npts, lo, min(n, lo + 100))
            client.publish(client.floor_pub, rt.floor, lo, min(n, lo + 100))
            harness.executor.spin_once(timeout_sec=0.0)
        harness.spin_until(settled, 120.0, "transmission/measured over 20 segments")
        tx = node.estimation.transmission.live  # type: ignore[union-attr]
        assert tx is not None
        diag = node.estimation.transmission.diagnostic_values()  # type: ignore[union-attr]
    finally:
        harness.node.destroy_subscription(sub)
        client.close()
        harness.executor.remove_node(node)
        node.destroy_node()
    msg = seen[-1]
    assert list(msg.name) == list(topics.TRANSMISSION_NAMES) and msg.header.frame_id == topics.NPTS_FRAME
    v = dict(zip(msg.name, msg.position, strict=True))
    freq = tx.config.freq_hz()
    band = (freq >= 0.5) & (freq <= 0.4 * 200.0)
    true_peak = float(freq[band][np.argmax(transmissibility(TRUTH, freq)["npts_vertical"][band])])
    model_peak = float(freq[band][np.argmax(transmissibility(RollParams(), freq)["npts_vertical"][band])])
    resolution = 200.0 / 400
    assert true_peak - model_peak >= 2 * resolution  # the stiffer vehicle is told apart from the model
    assert abs(v["floor_to_npts_vertical.peak_hz"] - true_peak) <= resolution, v
    assert v["floor_to_npts_vertical.model_peak_hz"] == pytest.approx(model_peak)
    assert v["floor_to_npts_vertical.coherence_at_peak"] >= 0.8
    assert 0.5 < v["floor_to_npts_vertical.rms_ratio"] < 3.0
    assert v["floor_to_npts_vertical.band_max_hz"] == pytest.approx(80.0)  # on the floor's stamps: no interpolation
    for pair in ("floor_to_patient_vertical", "npts_to_patient_vertical"):
        assert all(np.isnan(v[f"{pair}.{k}"]) for k in topics.TRANSMISSION_KEYS)
    assert diag["transmission"] == "measured over the last 20 segments"
    assert int(diag["transmission.floor_rows"]) > 0 and diag["transmission.npts_dropped"] == "0"


def test_a_body_imu_high_passed_unlike_the_floor_is_not_measured_and_says_why() -> None:
    from npts_roll.jobs.settings import Settings
    from npts_roll.ros.transmission import TransmissionPath

    same = Settings.from_values({"estimation.measure": "npts/imu"})
    assert TransmissionPath._settings_note(same) == ""
    other = Settings.from_values({"estimation.measure": "npts/imu", "estimation.npts_imu.highpass_hz": 0.5})
    note = TransmissionPath._settings_note(other)
    assert note.startswith("not measured: estimation.npts_imu.highpass_hz 0.5 Hz is not the floor's "
                           "conditioning.highpass_hz 0.05 Hz")


def test_a_measured_imu_that_stops_is_warned_within_5_s_with_the_reason(harness: Harness) -> None:
    """Over DDS, in real time: floor and NPTS IMUs for 4 s, then the NPTS IMU stops while the
    floor goes on; the node's estimation status WARNs within 5 s that it has no NPTS sample, and
    said nothing of the kind before."""
    import time

    ns = f"/t_est_blind_{next(_NS)}"
    rate = 200.0
    rt = road_test(TRUTH, duration_s=10.0, rate_hz=rate, seed=14)
    proc = NodeProcess(node_command(ns, *LOSSLESS_ARGS, "estimation.measure:=npts/imu"))
    client = EstimateClient(harness, ns)
    stop_at = int(4.0 * rate)
    stopped_wall = None
    try:
        proc.wait_for("npts_roll roll_node ready")
        harness.spin_until(lambda: client.floor_pub.get_subscription_count() >= 1
                           and client.npts_imu_pub.get_subscription_count() >= 1
                           and client.subs[0].get_publisher_count() >= 1, START_TIMEOUT_S, "discovery")
        n = rt.floor.stamp_ns.size
        chunk = int(rate / 10)
        start = time.monotonic()
        for lo in range(0, n, chunk):  # 0.1 s of samples every 0.1 s of wall time
            hi = min(n, lo + chunk)
            if lo < stop_at:
                client.publish(client.npts_imu_pub, rt.npts, lo, min(hi, stop_at))
            elif stopped_wall is None:
                stopped_wall = time.monotonic()
                seen_before = len(client.diag)
            client.publish(client.floor_pub, rt.floor, lo, hi)
            harness.spin_until(after(max(0.0, start + (lo + chunk) / rate - time.monotonic())), 2.0, "pacing")
        harness.spin_until(after(1.2), 3.0, "one more diagnostics period")
    finally:
        proc.stop(signal.SIGINT)
        client.close()
    assert stopped_wall is not None
    before = client.diag[:seen_before]
    after_stop = client.diag[seen_before:]
    assert not any("no usable sample" in d.message for d in before), [d.message for d in before]
    from diagnostic_msgs.msg import DiagnosticStatus

    warned = [d for d in after_stop if d.level == DiagnosticStatus.WARN and "no usable sample from the npts IMU" in d.message]
    assert warned, [d.message for d in after_stop]
    # Within 5 s of floor time after the NPTS IMU's last sample (the status's own clock).
    kv = {v.key: v.value for v in warned[0].values}
    assert "silent(npts)" in kv["blind"]
    first_index = after_stop.index(warned[0])
    assert first_index <= 5, [d.message for d in after_stop]  # 1 Hz statuses: within 5 s of wall time
