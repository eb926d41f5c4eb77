"""roll_node over real loopback DDS: the node runs as a subprocess, this process publishes and listens.

Every number the node publishes must equal the pipeline (and the monitor) run offline on the same
samples: they share one compiled kernel, so the tolerance is 1e-12, rounding only.
"""

from __future__ import annotations

import math
import os
import re
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from itertools import count
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from numpy.testing import assert_allclose
from ros_harness import (
    BIN,
    FS_HZ,
    LOSSLESS_ARGS,
    PSD_ARGS,
    REPO,
    START_TIMEOUT_S,
    T0_NS,
    Client,
    Harness,
    NodeProcess,
    Outputs,
    node_command,
    samples,
    stamp_ns,
)
from ros_harness import after as _after

from npts_roll.analysis.monitoring import Monitor
from npts_roll.core.params import RollParams
from npts_roll.core.pipeline import Pipeline, Predictions
from npts_roll.io import topics
from npts_roll.jobs.settings import load_params, save_params


def assert_outputs_match(out: Outputs, pred: Predictions, frames: tuple[str, str] = ("npts", "patient")) -> None:
    """Field by field against the offline Predictions (1e-12: same kernel, rounding only)."""
    stamps = [int(s) for s in pred.stamp_ns]
    for store in (out.npts, out.patient, out.state):
        assert sorted(store) == stamps
    npts = [out.npts[s] for s in stamps]
    patient = [out.patient[s] for s in stamps]
    state = [out.state[s] for s in stamps]
    tol = {"rtol": 0.0, "atol": 1e-12}
    assert_allclose([m.accel.linear.z for m in npts], pred.npts_vertical_m_s2, **tol)
    assert_allclose([m.accel.linear.y for m in npts], pred.npts_lateral_m_s2, **tol)
    assert_allclose([m.accel.angular.x for m in npts], pred.npts_roll_acc_rad_s2, **tol)
    assert_allclose([m.accel.linear.z for m in patient], pred.patient_vertical_m_s2, **tol)
    assert_allclose([m.accel.linear.y for m in patient], pred.patient_lateral_m_s2, **tol)
    for m in npts + patient:
        assert m.accel.linear.x == 0.0 and m.accel.angular.y == 0.0 and m.accel.angular.z == 0.0
    assert all(m.accel.angular.x == 0.0 for m in patient)
    assert_allclose([list(m.position) for m in state], pred.state[:, :3], **tol)
    assert_allclose([list(m.velocity) for m in state], pred.state[:, 3:], **tol)
    assert {m.header.frame_id for m in npts} == {frames[0]}
    assert {m.header.frame_id for m in patient} == {frames[1]}
    assert {tuple(m.name) for m in state} == {topics.STATE_JOINTS}
    assert out.duplicates == 0


def decode(msg: Any) -> topics.DecodedPsd:
    dims = [(d.label, d.size, d.stride) for d in msg.layout.dim]
    return topics.decode_psd(dims, msg.data, msg.layout.data_offset)


# --- fixtures ------------------------------------------------------------------------------------

#: A namespace per node, so that no test sees another test's node or counts its messages.
_NAMESPACES = count()


@pytest.fixture
def node_ns() -> str:
    return f"/t_node_{next(_NAMESPACES)}"


@pytest.fixture
def roll_node(node_ns: str) -> Iterator[NodeProcess]:
    """A roll_node of this test alone: every count it reports comes from this test's messages,
    whatever ran before (a node start costs a few seconds; a shared node made the counts depend on
    the order the tests ran in)."""
    proc = NodeProcess(node_command(node_ns, *LOSSLESS_ARGS, *PSD_ARGS, "npts_frame_id:=npts_test"))
    yield proc
    if proc.proc.poll() is None:
        proc.stop(signal.SIGINT)


@pytest.fixture
def client(harness: Harness, node_ns: str, roll_node: NodeProcess) -> Iterator[Client]:
    c = Client(harness, node_ns)
    roll_node.wait_for("npts_roll roll_node ready")
    c.wait_connected()
    yield c
    c.close()


def param_client(harness: Harness, node_path: str) -> Any:
    from rclpy.parameter_client import AsyncParameterClient

    pc = AsyncParameterClient(harness.node, node_path)
    assert pc.wait_for_services(timeout_sec=START_TIMEOUT_S), f"no parameter services on {node_path}"
    return pc


# --- tests ---------------------------------------------------------------------------------------

NAN_AT = (100, 101, 400)
N1 = 1024


def test_every_accepted_sample_is_answered_once_with_the_offline_numbers(client: Client) -> None:
    stamps, acc, gyro = samples(N1, T0_NS, nan_at=NAN_AT)
    _status, pred = Pipeline().push_batch(stamps, acc, gyro)
    assert len(pred) == N1 - len(NAN_AT)
    client.publish(stamps, acc, gyro)
    h = client.h
    h.spin_until(lambda: min(len(client.out.npts), len(client.out.patient), len(client.out.state)) >= len(pred), 30.0,
                 f"{len(pred)} answers")
    h.spin_until(_after(0.3), 1.0, "stragglers")  # nothing more may come: the NaN samples stay unanswered
    assert_outputs_match(client.out, pred, frames=("npts_test", "patient"))
    assert not set(client.out.npts) & {int(stamps[i]) for i in NAN_AT}

    # /diagnostics counts the NaN samples as rejected and everything else as answered.
    h.spin_until(lambda: client.latest_diag().get(topics.DIAG_RECEIVED) == str(N1), 10.0, "diagnostics of the batch")
    d = client.latest_diag()
    assert d[topics.DIAG_ANSWERED] == str(N1 - len(NAN_AT))
    assert d[topics.DIAG_REJECTED_PREFIX + "nonfinite"] == str(len(NAN_AT))
    assert d[topics.DIAG_DROPPED_PREFIX + "lag"] == "0"
    assert d["estimate.missing_by_stamp"] == "0"  # rejected is not missing
    assert d[topics.DIAG_DROPPED_PREFIX + "unreported_estimate"] == "0"
    # Timing itself is not asserted on a shared machine, but every period's figures must agree with
    # one another and keeps_up must follow its rule (node.py, _diag_status): nothing dropped for
    # lag, the mean work per sample under half the stamp interval (1/256 s here), and the IMU
    # thread busy under 80 % of the period. load = work / period = mean work x samples / period.
    periods = [({kv.key: kv.value for kv in st.values}, st) for st in client.out.diagnostics]
    assert any(float(kv[topics.DIAG_INPUT_RATE]) > 0.0 for kv, _ in periods)  # the period(s) that took the batch
    for kv, st in periods:
        rate_hz, mean_us, load = float(kv[topics.DIAG_INPUT_RATE]), float(kv["processing_mean_us"]), float(kv["load"])
        assert (mean_us == 0.0) == (rate_hz == 0.0), kv  # work is measured exactly when samples came
        assert load == pytest.approx(mean_us * 1e-6 * rate_hz, rel=1e-3, abs=1e-4), kv  # printed rounding only
        keeps_up = kv[topics.DIAG_DROPPED_PREFIX + "lag"] == "0" and mean_us * 1e-6 < 0.5 / FS_HZ and load < 0.8
        assert kv[topics.DIAG_KEEPS_UP] == ("true" if keeps_up else "false"), kv
        assert ("not keeping up" in st.message) == (not keeps_up), st.message
    assert any(s.level == b"\x01" and "nonfinite" in s.message for s in client.out.diagnostics), \
        [s.message for s in client.out.diagnostics]


def test_spectra_decode_to_their_frequency_axis_units_and_the_offline_values(client: Client) -> None:
    stamps, acc, gyro = samples(N1, T0_NS, nan_at=NAN_AT)
    _, pred = Pipeline().push_batch(stamps, acc, gyro)
    client.publish(stamps, acc, gyro)
    offline = Monitor(welch=_welch())  # fs estimated from the stamps, as the node does
    offline.push(pred)
    spectra = offline.spectra()
    expected_units = {"npts_vertical": "(m/s^2)^2/Hz", "npts_roll": "(rad/s^2)^2/Hz",
                      "patient_vertical": "(m/s^2)^2/Hz", "floor_vertical": "(m/s^2)^2/Hz"}
    h = client.h
    # The timer publishes what the node's monitor holds; wait until it holds the whole batch.
    h.spin_until(lambda: _close_all(client, spectra), 20.0, "spectra of the whole batch")
    for key, msg in client.out.psd.items():
        assert [d.label for d in msg.layout.dim] == [
            f"rows: frequency_hz | {key}_psd [{expected_units[key]}]", "bins"]
        psd = decode(msg)
        n = 256 // 2 + 1
        assert (psd.quantity, psd.units, len(psd.freq_hz)) == (f"{key}_psd", expected_units[key], n)
        assert [(d.size, d.stride) for d in msg.layout.dim] == [(2, 2 * n), (n, n)]
        assert_allclose(np.diff(psd.freq_hz), FS_HZ / 256, rtol=1e-12)  # fs / nfft, fs estimated from stamps
        assert psd.freq_hz[0] == 0.0
        ref = spectra[key]
        assert ref is not None
        assert_allclose(psd.freq_hz, ref.freq_hz, rtol=1e-12)
        assert_allclose(psd.psd, ref.psd, rtol=1e-9, atol=1e-300)
    # The dominant input line is where the spectra peak.
    assert decode(client.out.psd["floor_vertical"]).peak_hz() == 12.0
    assert decode(client.out.psd["npts_vertical"]).peak_hz() == 12.0

    # vibration/patient: one named value per metric, equal to the offline monitor's.
    h.spin_until(lambda: bool(client.out.metrics) and client.out.metrics[-1].position[
        client.out.metrics[-1].name.index("vertical.duration_s")] == pytest.approx((N1 - len(NAN_AT)) / FS_HZ),
        15.0, "metrics of the whole batch")
    m = client.out.metrics[-1]
    values = dict(zip(m.name, m.position, strict=True))
    assert list(m.name) == topics.metrics_names()
    exposure = offline.exposure()
    for key, axis in topics.METRIC_AXES.items():
        ref = exposure[key]
        assert ref is not None
        for name in ("a_w_rms_m_s2", "vdv_m_s175", "mtvv_exp_m_s2", "peak_m_s2", "crest_factor", "duration_s"):
            assert values[f"{axis}.{name}"] == pytest.approx(getattr(ref, name), rel=1e-9), name
        assert topics.decode_enum(f"{axis}.health_zone", values[f"{axis}.health_zone"]) == ref.health_zone
    assert values["psd.floor_vertical.peak_hz"] == 12.0
    # 256 Hz is above 200 Hz: the whole 0.5-80 Hz band.
    assert values["vertical.band_limit_hz"] == 80.0 and values["vertical.full_band"] == 1.0
    assert stamp_ns(m) == int(pred.stamp_ns[-1])


def _welch() -> Any:
    from npts_roll.analysis.spectra import WelchConfig

    return WelchConfig(fs_hz=FS_HZ, nperseg=128, noverlap=64, nfft=256, n_segments=8)


def _close_all(client: Client, spectra: dict[str, Any]) -> bool:
    for key in topics.PSD_TOPICS:
        msg = client.out.psd.get(key)
        if msg is None:
            return False
        got = np.asarray(decode(msg).psd)
        if got.shape != spectra[key].psd.shape or not np.allclose(got, spectra[key].psd, rtol=1e-9, atol=0.0):
            return False
    return True


def test_invalid_parameters_are_refused_with_the_validators_reason(harness: Harness, client: Client) -> None:
    from rclpy.parameter import Parameter

    pc = param_client(harness, f"{client.ns}/{topics.NODE_NAME}")
    cases = [
        ([Parameter("model.K_n_per_m", value=-1.0)], "K_n_per_m must be > 0"),
        ([Parameter("conditioning.sensor_frame", value="ned")], "sensor_frame must be one of flu, frd"),
        ([Parameter("integrator_scheme", value="rk45")], "scheme must be one of"),
        ([Parameter("model.r_m", value=0.7)], "h_m (0.6 m) must be greater than r_m (0.7 m)"),
        ([Parameter("conditioning.sensor_timeout_s", value=0.0)], "sensor_timeout_s must be within (0, 10] s"),
        ([Parameter("conditioning.level", value="yes")], "level must be one of none, auto"),
        ([Parameter("npts_frame_id", value="")], "npts_frame_id must be a non-empty frame id"),
        ([Parameter("psd.nperseg", value=64)], "read-only"),
        ([Parameter("imu_qos_reliability", value="reliable")], "read-only"),
        ([Parameter("dt_s", value=0.5)], ""),  # outside the descriptor's range
        ([Parameter("psd_rate_hz", value="fast")], "type"),  # a string where a double is declared
        ([Parameter("psd_rate_hz", value=True)], "type"),
    ]
    for params, reason in cases:
        result = harness.call(pc.set_parameters(params)).results[0]
        assert not result.successful, params
        assert reason in result.reason, (params, result.reason)
    # An integer for a double is that double, as in a params file (the value is the current one).
    widened = harness.call(pc.set_parameters([Parameter("model.K_n_per_m", value=330000)])).results[0]
    assert widened.successful, widened.reason
    value = harness.call(pc.get_parameters(["model.K_n_per_m"])).values[0]
    assert (value.type, value.double_value) == (3, 330000.0)  # rcl_interfaces PARAMETER_DOUBLE = 3
    # Coupled values are refused or accepted together.
    bad = harness.call(pc.set_parameters_atomically([Parameter("model.r_m", value=0.7),
                                                     Parameter("model.h_m", value=0.65)])).result
    assert not bad.successful and "must be greater than r_m" in bad.reason
    got = harness.call(pc.get_parameters(["model.K_n_per_m", "model.r_m", "dt_s", "psd.nperseg"])).values
    assert [v.double_value for v in got[:3]] == [330000.0, 0.43, 0.001] and got[3].integer_value == 128
    described = harness.call(pc.describe_parameters(["psd.nperseg", "model.K_n_per_m", "conditioning.highpass_hz"]))
    ro, k, hp = described.descriptors
    assert ro.read_only and not k.read_only and "N/m" in k.description
    assert (hp.floating_point_range[0].from_value, hp.floating_point_range[0].to_value) == (0.001, 1.0)


def test_diagnostics_say_which_subscribers_and_imu_writers_the_node_has_matched(harness: Harness,
                                                                                client: Client) -> None:
    # The client fixture waited for these; each topic has exactly one reader here, the client's.
    out_keys = [topics.DIAG_SUBSCRIBERS_PREFIX + t for t in (topics.NPTS_ACCEL, topics.PATIENT_ACCEL, topics.NPTS_STATE)]
    d = client.latest_diag()
    assert [d[k] for k in [*out_keys, topics.DIAG_IMU_PUBLISHERS]] == ["1", "1", "1", "1"], d
    # A reader that goes is no longer counted: npts/state then has nobody, the others keep theirs.
    harness.node.destroy_subscription(client.subs.pop(2))
    client.out.diagnostics.clear()
    harness.spin_until(lambda: client.latest_diag().get(out_keys[2]) == "0", 10.0, "npts/state's reader gone")
    assert [client.latest_diag()[k] for k in out_keys[:2]] == ["1", "1"]


def test_valid_changes_apply_between_samples_from_equilibrium(harness: Harness, client: Client) -> None:
    from rclpy.parameter import Parameter

    # A run on the default model first, so that the change has a state to restart from.
    stamps, acc, gyro = samples(300, T0_NS, seed=4)
    _, before = Pipeline().push_batch(stamps, acc, gyro)
    client.publish(stamps, acc, gyro)
    client.h.spin_until(lambda: len(client.out.state) >= len(before), 30.0, "answers with the default model")
    assert_outputs_match(client.out, before, frames=("npts_test", "patient"))

    pc = param_client(harness, f"{client.ns}/{topics.NODE_NAME}")
    result = harness.call(pc.set_parameters_atomically([
        Parameter("model.K_n_per_m", value=250000.0), Parameter("model.C_ns_per_m", value=1500.0),
        Parameter("model.r_m", value=0.5), Parameter("model.h_m", value=0.7),
        Parameter("patient_frame_id", value="baby"),
    ])).result
    assert result.successful, result.reason
    got = harness.call(pc.get_parameters(["model.K_n_per_m", "model.h_m", "patient_frame_id"])).values
    assert (got[0].double_value, got[1].double_value, got[2].string_value) == (250000.0, 0.7, "baby")

    # The new model answers from the next sample on, restarted from equilibrium.
    client.out.clear()
    # Stamps that go on from the first run's (300 / 256 s later) with no gap: only the change restarts.
    stamps, acc, gyro = samples(300, T0_NS + 1_171_875_000, seed=5)
    params = RollParams(K_n_per_m=250000.0, C_ns_per_m=1500.0, r_m=0.5, h_m=0.7)
    _, pred = Pipeline(params).push_batch(stamps, acc, gyro)
    _, old = Pipeline().push_batch(stamps, acc, gyro)
    client.publish(stamps, acc, gyro)
    client.h.spin_until(lambda: min(len(client.out.npts), len(client.out.patient), len(client.out.state)) >= len(pred),
                        30.0, "answers with the new model")
    assert_outputs_match(client.out, pred, frames=("npts_test", "baby"))
    assert not np.allclose(old.npts_vertical_m_s2, pred.npts_vertical_m_s2, atol=1e-6)


def test_changes_while_samples_stream_land_between_samples(harness: Harness, client: Client, roll_node: NodeProcess) -> None:
    """The IMU thread answers while the executor applies parameter changes: nothing lost, doubled or torn."""
    from rclpy.parameter import Parameter

    pc = param_client(harness, f"{client.ns}/{topics.NODE_NAME}")
    client.out.clear()
    stamps, acc, gyro = samples(1200, T0_NS + 200 * 1_000_000_000, seed=11)
    futures = []
    for k, chunk in enumerate(np.array_split(np.arange(stamps.size), 12)):
        client.publish(stamps[chunk], acc[chunk], gyro[chunk])
        futures.append(pc.set_parameters([Parameter("model.K_n_per_m", value=300000.0 + 10000.0 * (k % 2))]))
    for future in futures:
        assert harness.call(future).results[0].successful
    harness.spin_until(lambda: min(len(client.out.patient), len(client.out.state)) >= stamps.size, 30.0,
                       "answers through the changes")
    assert sorted(client.out.patient) == sorted(client.out.state) == [int(s) for s in stamps]
    assert client.out.duplicates == 0
    assert all(np.isfinite(m.accel.linear.z) for m in client.out.patient.values())
    assert "IMU thread stopped" not in roll_node.output


def test_undecodable_messages_are_counted_and_the_node_goes_on(client: Client) -> None:
    """Raw bytes that are no Imu (truncated, wrong encapsulation) are counted by reason, never answered."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu

    h = client.h
    stamps, acc, gyro = samples(40, T0_NS + 50 * 1_000_000_000, seed=8)
    client.publish(stamps[:20], acc[:20], gyro[:20])
    good = bytes(serialize_message(Imu()))
    client.imu_pub.publish(good[:40])  # truncated
    client.imu_pub.publish(b"\x00\x07" + good[2:])  # not CDR_LE
    # A stamp no answer could carry (nanosec carries past the int32 seconds).
    client.imu_pub.publish(good[:4] + struct.pack("<iI", 2**31 - 1, 10**9) + good[12:])
    client.publish(stamps[20:], acc[20:], gyro[20:])
    h.spin_until(lambda: len(client.out.patient) >= 40, 30.0, "answers around the bad messages")
    assert sorted(client.out.patient) == [int(s) for s in stamps]
    h.spin_until(lambda: client.latest_diag().get(topics.DIAG_REJECTED_PREFIX + "undecodable") == "3", 10.0,
                 "the bad messages counted")
    # The WARN names the last reason.
    assert any("floor/imu messages not decodable" in s.message and "carries past the int32 seconds" in s.message
               for s in client.out.diagnostics)


def test_a_topic_subscribed_again_is_published_again(client: Client) -> None:
    """Per-sample topics without subscribers are skipped; a new subscriber gets the samples after its match."""
    from sensor_msgs.msg import JointState

    h, node = client.h, client.h.node
    node.destroy_subscription(client.subs[2])
    h.spin_until(_after(0.5), 1.0, "the node seeing the subscriber go")
    client.out.clear()
    stamps, acc, gyro = samples(60, T0_NS + 60 * 1_000_000_000, seed=9)
    client.publish(stamps[:30], acc[:30], gyro[:30])
    h.spin_until(lambda: len(client.out.npts) >= 30, 30.0, "answers while npts/state has no subscriber")
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    client.subs[2] = node.create_subscription(JointState, f"{client.ns}/{topics.NPTS_STATE}", client._keyed(client.out.state),
                                              QoSProfile(depth=4000, reliability=ReliabilityPolicy.RELIABLE))
    client.wait_connected()
    client.publish(stamps[30:], acc[30:], gyro[30:])
    h.spin_until(lambda: len(client.out.state) >= 30, 30.0, "npts/state for the new subscriber")
    assert sorted(client.out.state) == [int(s) for s in stamps[30:]]
    assert sorted(client.out.npts) == [int(s) for s in stamps]


@pytest.fixture(scope="module")
def params_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("params") / "custom.yaml"
    save_params(
        RollParams(K_n_per_m=280000.0, c_ns_per_m=55.0), path,
        extra={"psd.nperseg": 500, "psd.noverlap": 250, "npts_frame_id": "npts_from_file",
               "conditioning.highpass_hz": 0.1})
    return path


def test_params_file_through_the_cli_then_sigterm_exits_cleanly(harness: Harness, params_file: Path) -> None:
    # The shipped config first, the custom file over it: later files win, as with ros2 run.
    node = NodeProcess([str(BIN / "npts-roll"), "node", "--params-file", str(REPO / "config" / "npts_roll.yaml"),
                        "--params-file", str(params_file), "--ros-args", "-p", "psd_rate_hz:=2.0",
                        "-p", "use_sim_time:=true"])
    try:
        node.wait_for("npts_roll roll_node ready")
        pc = param_client(harness, f"/{topics.NODE_NAME}")
        names = ["model.K_n_per_m", "model.c_ns_per_m", "model.M_kg", "psd.nperseg", "npts_frame_id",
                 "conditioning.highpass_hz", "psd_rate_hz", "use_sim_time"]
        v = harness.call(pc.get_parameters(names)).values
        assert (v[0].double_value, v[1].double_value, v[2].double_value) == (280000.0, 55.0, 227.5)
        assert (v[3].integer_value, v[4].string_value, v[5].double_value, v[6].double_value) == (
            500, "npts_from_file", 0.1, 2.0)
        assert v[7].bool_value is True
        # Simulated time with no /clock: the diagnostics still tick (steady-clock timers).
        from diagnostic_msgs.msg import DiagnosticArray

        seen: list[Any] = []
        sub = harness.node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, lambda m: seen.extend(
            st for st in m.status if st.name == topics.diagnostic_name()), 10)
        harness.spin_until(lambda: bool(seen), 10.0, "diagnostics under use_sim_time")
        harness.node.destroy_subscription(sub)
        assert "no input on floor/imu yet" in seen[-1].message and seen[-1].level == b"\x01"
    finally:
        code = node.stop(signal.SIGTERM)
    assert code == 143, node.output  # 128 + SIGTERM, as docs/cli.md's exit-status table says
    assert "npts_roll roll_node stopped: received 0" in node.output
    assert "Traceback" not in node.output


def test_invalid_params_file_stops_the_node_with_the_reason(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({topics.NODE_NAME: {"ros__parameters": {"model.h_m": 0.3}}}))
    node = NodeProcess(node_command("/", params_files=[path]))
    code = node.proc.wait(timeout=START_TIMEOUT_S)
    node._reader.join(timeout=5)
    assert code == 2, node.output
    assert "h_m (0.3 m) must be greater than r_m (0.43 m)" in node.output
    assert "Traceback" not in node.output


BAD_FILES = {
    "misspelt": ("/**/roll_node:\n  ros__parameters:\n    model.M_kgg: 3.0\n",
                 "model.M_kgg is not a parameter of roll_node; did you mean model.M_kg?"),
    "wrong type": ("roll_node:\n  ros__parameters:\n    conditioning:\n      mount_roll_rad: [1.5]\n",
                   "conditioning.mount_roll_rad must be a double, got the list [1.5]"),
    "broken yaml": ("roll_node:\n  ros__parameters:\n    dt_s: [0.001\n", "not valid YAML at line"),
    "binary": (b"\x7fELF\x02\x01\x01\x00\x00", "not a text file (binary data)"),
    "list": ("- roll_node\n- dt_s\n", "expected a mapping at the top level"),
    "empty": ("", "the file is empty"),
    "flat": ("dt_s: 0.001\n", "not a ROS 2 parameters file"),
    "other node": ("monitor:\n  ros__parameters:\n    dt_s: 0.001\n", "no parameters for /roll_node"),
}
#: How the node is started: python -m, the console script ros2 run executes, and the CLI verb.
ENTRY_POINTS = {
    "module": lambda f: [sys.executable, "-m", "npts_roll.ros.node", "--ros-args", "--params-file", str(f)],
    "ros2 run": lambda f: [str(BIN / "roll_node"), "--ros-args", "--params-file", str(f)],
    "npts-roll node": lambda f: [str(BIN / "npts-roll"), "node", "--params-file", str(f)],
    "npts-roll node --ros-args": lambda f: [str(BIN / "npts-roll"), "node", "--ros-args", "--params-file", str(f)],
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_a_bad_params_file_exits_2_with_one_line_naming_file_key_and_problem(tmp_path: Path, case: str) -> None:
    text, fragment = BAD_FILES[case]
    path = tmp_path / "params.yaml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    # Every entry point on the first cases, one each on the rest (each start imports rclpy).
    entries = list(ENTRY_POINTS) if case in ("misspelt", "broken yaml") else [
        list(ENTRY_POINTS)[list(BAD_FILES).index(case) % len(ENTRY_POINTS)]]
    for entry in entries:
        out = subprocess.run(ENTRY_POINTS[entry](path), capture_output=True, text=True, timeout=START_TIMEOUT_S,
                             env=os.environ.copy(), cwd=REPO)
        assert out.returncode == 2, (entry, out.stdout, out.stderr)
        lines = out.stderr.splitlines()
        assert len(lines) == 1, (entry, out.stderr)
        assert str(path) in lines[0] and fragment in lines[0], (entry, lines[0])
        assert lines[0].startswith("npts-roll node: error: " if entry.startswith("npts-roll") else "roll_node: error: ")
        assert out.stdout == "", entry  # the node did not start


def test_a_misspelt_dash_p_and_a_file_for_another_namespace_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "root.yaml"
    path.write_text("roll_node:\n  ros__parameters:\n    dt_s: 0.0005\n")
    cases = [
        (node_command("/", "model.K_n_per_mm:=300000.0"),
         "-p model.K_n_per_mm:=300000.0: model.K_n_per_mm is not a parameter of roll_node; did you mean model.K_n_per_m?"),
        # roll_node: is the root namespace's node (rcl's rule), so the namespaced node would ignore it.
        (node_command("/ambulance", params_files=[path]), f"{path}: no parameters for /ambulance/roll_node"),
    ]
    for cmd, fragment in cases:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=START_TIMEOUT_S, env=os.environ.copy())
        assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
        assert fragment in out.stderr


def test_a_good_params_file_is_in_effect_with_integers_and_nested_keys(harness: Harness, tmp_path: Path) -> None:
    path = tmp_path / "good.yaml"
    path.write_text(
        "/**/roll_node:\n  ros__parameters:\n"
        "    model.K_n_per_m: 300000\n"  # an integer for a double
        "    conditioning:\n      sensor_frame: frd\n      mount_roll_rad: 1.5707963267948966\n"
        "    dt_s: 5e-4\n"  # a YAML 1.2 float, as rcl reads it
        "    psd: {nperseg: 500, noverlap: 250}\n")
    ns = "/t_settings"
    # The executable `ros2 run npts_roll roll_node` starts.
    node = NodeProcess([str(BIN / "roll_node"), "--ros-args", "-r", f"__ns:={ns}", "--params-file", str(path)])
    try:
        node.wait_for("npts_roll roll_node ready")
        pc = param_client(harness, f"{ns}/{topics.NODE_NAME}")
        v = harness.call(pc.get_parameters(["model.K_n_per_m", "conditioning.sensor_frame",
                                            "conditioning.mount_roll_rad", "dt_s", "psd.nperseg"])).values
        assert (v[0].double_value, v[1].string_value, v[2].double_value, v[3].double_value, v[4].integer_value) == (
            300000.0, "frd", 1.5707963267948966, 0.0005, 500)
        # In effect, not only declared: the settings the node runs on, from its diagnostics.
        from diagnostic_msgs.msg import DiagnosticArray

        name = topics.diagnostic_name(f"{ns.strip('/')}/{topics.NODE_NAME}")
        seen: list[Any] = []
        sub = harness.node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, lambda m: seen.extend(
            st for st in m.status if st.name == name), 10)
        harness.spin_until(lambda: bool(seen), 20.0, "diagnostics of the node")
        harness.node.destroy_subscription(sub)
        kv = {item.key: item.value for item in seen[-1].values}
        assert "sensor_frame=frd" in kv["params.conditioning"] and "mount_roll_rad=1.5707963267948966" in kv[
            "params.conditioning"]
        assert "K_n_per_m=300000" in kv["params.model"] and kv["params.integrator"] == "rk4 dt_s=0.0005"
        assert kv["params.psd"].startswith("nperseg=500 noverlap=250 ")
    finally:
        code = node.stop(signal.SIGINT)
    assert code == 130, node.output  # 128 + SIGINT


def test_shipped_config_lists_every_parameter_with_its_default() -> None:
    from npts_roll.ros.node import parameter_specs

    doc = yaml.safe_load((REPO / "config" / "npts_roll.yaml").read_text())
    values = doc[topics.NODE_NAME]["ros__parameters"]
    specs = {s.name: s.default for s in parameter_specs()}
    assert values == specs
    assert load_params(REPO / "config" / "npts_roll.yaml") == RollParams()


def test_late_samples_are_dropped_and_counted_but_a_pause_is_not_lag(harness: Harness) -> None:
    """In this process, callbacks called directly: arrivals falling ever further behind their
    stamps (1 ms stamps, 4 ms apart) are dropped past max_lag_s; after an idle second they are not."""
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu

    from npts_roll.ros.node import RollNode

    node = RollNode(context=harness.context, namespace="/t_lag",
                    parameter_overrides=[Parameter("max_lag_s", value=0.02)])
    try:
        msg = Imu()
        msg.linear_acceleration.z = 9.81

        def feed(first: int, count: int, spacing_s: float) -> None:
            for i in range(first, first + count):
                s = T0_NS + i * 1_000_000
                msg.header.stamp.sec, msg.header.stamp.nanosec = s // 1_000_000_000, s % 1_000_000_000
                node._on_raw(serialize_message(msg))
                time.sleep(spacing_s)

        feed(0, 20, 0.004)  # lag grows >= 3 ms a sample: past 20 ms after at most 7 samples
        assert 5 <= node.lag_drops <= 19 and node.pipeline.counters.received == 20 - node.lag_drops
        dropped = node.lag_drops
        time.sleep(0.5)  # a paused replay: stamps go on where they stopped
        feed(20, 5, 0.0)
        assert node.lag_drops == dropped and node.pipeline.counters.received == 25 - dropped
    finally:
        node.destroy_node()


def test_a_failing_sample_is_counted_and_the_imu_thread_goes_on(harness: Harness) -> None:
    """In this process, over DDS: one sample whose processing raises is counted as failed (ERROR in
    the diagnostics), and the IMU thread answers the samples after it."""
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu

    from npts_roll.ros.node import RollNode

    node = RollNode(context=harness.context, namespace="/t_fail",
                    parameter_overrides=[Parameter("imu_qos_reliability", value="reliable")])
    real_push = node.pipeline.push
    calls = {"n": 0}

    def push(*args: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 5:
            raise RuntimeError("injected failure")
        return real_push(*args)

    node.pipeline.push = push  # type: ignore[method-assign]
    pub = harness.node.create_publisher(Imu, "/t_fail/floor/imu", QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    try:
        harness.spin_until(lambda: pub.get_subscription_count() >= 1, START_TIMEOUT_S, "the in-process node's subscription")
        harness.spin_until(_after(0.3), 1.0, "settling")
        msg = Imu()
        msg.linear_acceleration.z = 9.81
        for i in range(10):
            s = T0_NS + i * 1_000_000
            msg.header.stamp.sec, msg.header.stamp.nanosec = s // 1_000_000_000, s % 1_000_000_000
            pub.publish(msg)
        harness.spin_until(lambda: node.received >= 10, 10.0, "the samples taken by the IMU thread")
        assert node.failed == 1 and "injected failure" in node.last_failure
        assert node.pipeline.counters.answered == 9  # the other nine, before and after the failure
        with node._locked():
            status = node._diag_status()
        assert status.level == b"\x02" and "1 samples failed" in status.message
        assert {kv.key: kv.value for kv in status.values}["failed"] == "1"
    finally:
        node.destroy_node()
        harness.node.destroy_publisher(pub)


def test_samples_missing_between_stamps_are_counted_through_stamp_jitter(harness: Harness) -> None:
    """Host-stamped IMUs jitter: one long interval then a short one is no loss, a hole is."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu

    from npts_roll.ros.node import RollNode

    node = RollNode(context=harness.context, namespace="/t_missed")
    try:
        msg = Imu()
        msg.linear_acceleration.z = 9.81
        rng = np.random.default_rng(7)
        index = [*range(0, 100), *range(110, 300)]  # samples 100..109 never arrive
        for i in index:
            s = T0_NS + i * 1_000_000 + int(rng.uniform(-400_000, 400_000))  # +-0.4 ms on 1 ms
            msg.header.stamp.sec, msg.header.stamp.nanosec = s // 1_000_000_000, s % 1_000_000_000
            node._on_raw(serialize_message(msg))
            if i == 50:
                node._on_diag_timer()  # learns the nominal interval; the run carries over
        node._on_diag_timer()
        assert node.missed_by_stamp == 10
        assert node.pipeline.counters.received == len(index) and node.lag_drops == 0
    finally:
        node.destroy_node()


def test_sigint_exits_cleanly_with_a_final_report(roll_node: NodeProcess, client: Client) -> None:
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu

    nan_at = (10, 20, 30)
    stamps, acc, gyro = samples(300, T0_NS, seed=12, nan_at=nan_at)
    client.publish(stamps, acc, gyro)
    good = bytes(serialize_message(Imu()))
    client.imu_pub.publish(good[:40])  # truncated twice: undecodable
    client.imu_pub.publish(good[:30])
    # This node's messages alone: 300 samples and 2 broken messages received; of the samples, the
    # 3 NaN ones rejected and the other 297 answered.
    client.h.spin_until(lambda: client.latest_diag().get(topics.DIAG_RECEIVED) == "302", 20.0, "every message taken")
    code = roll_node.stop(signal.SIGINT)
    assert code == 130, roll_node.output  # 128 + SIGINT, as docs/cli.md says (it exited 0 before)
    assert "npts_roll roll_node stopped: received 302, answered 297, rejected nonfinite 3, undecodable 2," \
        in roll_node.output, roll_node.output
    assert "Traceback" not in roll_node.output


def test_at_50_hz_the_metrics_carry_their_band_limit_and_the_log_says_so_once(
    harness: Harness, capfd: pytest.CaptureFixture[str]
) -> None:
    """In this process, callbacks called directly: a 50 Hz floor IMU gives metrics over 0.5-20 Hz."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu

    from npts_roll.ros.node import RollNode

    n = 1500  # 30 s at 50 Hz, heave 4 Hz
    stamps = T0_NS + np.arange(n, dtype=np.int64) * 20_000_000
    acc = np.zeros((n, 3))
    acc[:, 2] = 9.81 + 0.5 * np.sin(2 * np.pi * 4.0 * np.arange(n) / 50.0)
    node = RollNode(context=harness.context, namespace="/t_slow")
    try:
        msg = Imu()
        for i in range(n):
            s = int(stamps[i])
            msg.header.stamp.sec, msg.header.stamp.nanosec = s // 1_000_000_000, s % 1_000_000_000
            msg.linear_acceleration.z = float(acc[i, 2])
            node._on_raw(serialize_message(msg))
        harness.spin_until(lambda: node.pipeline.counters.answered == n, 20.0, "the 50 Hz samples answered")
        node._on_psd_timer()
        node._on_psd_timer()
        values = dict(zip(node.spectra.metrics_msg.name, node.spectra.metrics_msg.position, strict=True))
        for axis in topics.METRIC_AXES.values():
            assert values[f"{axis}.band_limit_hz"] == pytest.approx(20.0, rel=1e-9)  # 0.4 fs
            assert values[f"{axis}.full_band"] == 0.0
        # The same numbers as the offline monitor on the same samples (rounding only).
        offline = Monitor()
        offline.push(Pipeline().push_batch(stamps, acc, np.zeros((n, 3)))[1])
        ref = offline.exposure()["patient_vertical"]
        # A settled 4 Hz sine: a_w is the unweighted r.m.s. times Wk near 4 Hz, 0.9648 (ISO 8041
        # table, 3.981 Hz); 2 % for the start-up transient of a 30 s record.
        _, pred = Pipeline().push_batch(stamps, acc, np.zeros((n, 3)))
        assert ref is not None
        assert ref.a_w_rms_m_s2 == pytest.approx(0.9648 * float(np.std(pred.patient_vertical_m_s2)), rel=0.02)
        assert values["vertical.a_w_rms_m_s2"] == pytest.approx(ref.a_w_rms_m_s2, rel=1e-9)
        assert node.monitor is not None and node.monitor.fs_hz == pytest.approx(50.0, rel=1e-12)
        psd = node.spectra.psd_msgs["floor_vertical"]
        assert psd.data[psd.layout.dim[1].size - 1] == pytest.approx(25.0, rel=1e-12)  # up to Nyquist
        err = capfd.readouterr().err
        assert err.count("ISO 2631-1 metrics cover 0.5-20 Hz only") == 1, err
    finally:
        node.destroy_node()


# --- stamps, signs, gravity and counts under overload ----------------------------------------------


def _imu_raws(stamps: np.ndarray, acc: np.ndarray) -> list[bytes]:
    """Serialized Imu messages (rclpy's own serializer) with these stamps and specific forces."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu

    msg = Imu()
    msg.orientation_covariance[0] = -1.0
    raws = []
    for i in range(stamps.size):
        s = int(stamps[i])
        msg.header.stamp.sec, msg.header.stamp.nanosec = s // 1_000_000_000, s % 1_000_000_000
        msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = (float(v) for v in acc[i])
        raws.append(serialize_message(msg))
    return raws


def test_a_negative_stamp_over_dds_is_counted_and_a_heave_sine_keeps_its_sign(harness: Harness) -> None:
    """Over DDS into a RollNode in this process: a level FLU IMU heaving at 1 Hz, 1 m/s^2 (up
    positive), 2000 samples of which one has the sign bit of its stamp seconds flipped. That one
    is counted as bad_stamp and not answered; npts/accel.linear.z follows the floor's upward
    acceleration in phase (the 1 Hz heave lies far below the 4-9 Hz modes)."""
    from geometry_msgs.msg import AccelStamped
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu

    from npts_roll.ros.node import RollNode

    node = RollNode(context=harness.context, namespace="/t_sign",
                    parameter_overrides=[Parameter("imu_qos_reliability", value="reliable"),
                                         Parameter("imu_qos_depth", value=4000)])
    qos = QoSProfile(depth=4000, reliability=ReliabilityPolicy.RELIABLE)
    pub = harness.node.create_publisher(Imu, "/t_sign/floor/imu", qos)
    got: dict[int, float] = {}
    sub = harness.node.create_subscription(AccelStamped, "/t_sign/npts/accel",
                                           lambda m: got.__setitem__(stamp_ns(m), m.accel.linear.z), qos)
    try:
        harness.spin_until(lambda: pub.get_subscription_count() >= 1 and sub.get_publisher_count() >= 1,
                           START_TIMEOUT_S, "discovery of the in-process node")
        harness.spin_until(_after(0.5), 1.0, "settling")  # the node sees our subscriber (matched event)
        n, fs_hz = 2000, 200.0
        t = np.arange(n) / fs_hz
        up = np.sin(2 * np.pi * 1.0 * t)
        stamps = T0_NS + np.round(t * 1e9).astype(np.int64)
        sent = stamps.copy()
        sent[1000] -= 2**31 * 1_000_000_000  # the int32 sign bit of sec
        acc = np.column_stack([np.zeros(n), np.zeros(n), 9.81 + up])
        for i, raw in enumerate(_imu_raws(sent, acc)):
            pub.publish(raw)
            if i % 100 == 99:
                harness.executor.spin_once(timeout_sec=0.0)
        harness.spin_until(lambda: len(got) >= n - 1, 30.0, "the answers")
        harness.spin_until(_after(0.3), 1.0, "stragglers")
        assert sorted(got) == [int(s) for i, s in enumerate(stamps) if i != 1000]  # all but the bad one
        with node._locked():
            status = node._diag_status()
        kv = {k.key: k.value for k in status.values}
        assert kv["rejected.bad_stamp"] == "1" and kv[topics.DIAG_ANSWERED] == str(n - 1)
        assert "rejected 1 bad_stamp" in status.message
        keep = (t > 5.0) & (np.arange(n) != 1000)
        z = np.array([got[int(s)] for s in stamps[keep]])
        assert np.corrcoef(z, up[keep])[0, 1] > 0.99
        assert 0.95 < float(z @ up[keep] / (up[keep] @ up[keep])) < 1.15
    finally:
        node.destroy_node()
        harness.node.destroy_publisher(pub)
        harness.node.destroy_subscription(sub)


def _diag_client(harness: Harness, namespace: str) -> tuple[Any, list[Any]]:
    from diagnostic_msgs.msg import DiagnosticArray

    name = topics.diagnostic_name(f"{namespace.strip('/')}/{topics.NODE_NAME}")
    seen: list[Any] = []
    sub = harness.node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS,
                                           lambda m: seen.extend(s for s in m.status if s.name == name), 10)
    return sub, seen


def test_a_sideways_imu_is_a_diagnostics_warning_naming_the_fix(harness: Harness) -> None:
    """Live, through a roll_node process: an IMU on its side (+y reads +g) with the default
    mounting. After the running estimate has a few seconds, /diagnostics is WARN and names the
    axis and the node's own parameters that fix it, and the node logs it once; a node restarted
    with exactly those parameters finds gravity on vehicle up."""
    status, proc = _sideways_run(harness, "/t_side", [])
    assert "it looks mounted on its side; restart the node with --ros-args -p conditioning.mount_roll_rad:=" \
        in status.message  # the exact angles, as the node takes them
    kv = {k.key: k.value for k in status.values}
    assert kv["gravity.ok"] == "false" and kv["gravity.sensor_axis"] == "+y"
    assert float(kv["gravity.angle_from_up_deg"]) > 85.0
    assert sum("WARN" in line and "gravity is on +y" in line for line in proc.lines) == 1, proc.output
    advice = re.findall(r"-p (conditioning\.mount_\w+_rad:=[-0-9.]+)", status.message)
    assert len(advice) == 3, status.message
    fixed, _ = _sideways_run(harness, "/t_side_fixed", advice)
    kv = {k.key: k.value for k in fixed.values}
    assert kv["gravity.ok"] == "true" and float(kv["gravity.angle_from_up_deg"]) < 0.1, fixed.message
    assert "gravity is on" not in fixed.message


def _sideways_run(harness: Harness, ns: str, params: list[str]) -> tuple[Any, NodeProcess]:
    """A node fed 8 s of an IMU on its side; its first gravity-checked /diagnostics status."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu

    proc = NodeProcess(node_command(ns, "imu_qos_reliability:=reliable", "imu_qos_depth:=2000", *params))
    sub, seen = _diag_client(harness, ns)
    pub = harness.node.create_publisher(Imu, f"{ns}/{topics.IMU}", QoSProfile(depth=2000,
                                                                              reliability=ReliabilityPolicy.RELIABLE))
    try:
        proc.wait_for("npts_roll roll_node ready")
        harness.spin_until(lambda: pub.get_subscription_count() >= 1, START_TIMEOUT_S, "the node's subscription")
        harness.spin_until(_after(0.3), 1.0, "settling")
        n = 800  # 8 s at 100 Hz: past the 5 s the live check waits for
        stamps = T0_NS + np.arange(n, dtype=np.int64) * 10_000_000
        acc = np.tile([0.1, 9.81, -0.2], (n, 1))
        for i, raw in enumerate(_imu_raws(stamps, acc)):
            pub.publish(raw)
            if i % 100 == 99:
                harness.executor.spin_once(timeout_sec=0.0)

        def checked() -> bool:
            return any("gravity.ok" in {k.key for k in s.values} for s in seen)

        harness.spin_until(checked, 15.0, "the gravity check in /diagnostics")
        status = next(s for s in seen if "gravity.ok" in {k.key for k in s.values})
        if not params:
            proc.wait_for("gravity is on +y of the sensor", 10.0)
    finally:
        assert proc.stop() == 130, proc.output
        harness.node.destroy_publisher(pub)
        harness.node.destroy_subscription(sub)
    return status, proc


@pytest.mark.parametrize("reliability", ["best_effort", "reliable"])
def test_counts_under_a_flood_add_up_to_what_was_sent(harness: Harness, reliability: str) -> None:
    """A flood far beyond what the node can take (20 000 messages, stamped 20 us apart at a
    declared 50 kHz, sent as fast as rclpy publishes), between a slow lead-in and a slow tail
    that arrive whole. Every
    message sent is either received or in exactly one loss counter: the middleware's own
    report, or the stamps' estimate of the rest; the estimates are labelled as such."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu

    ns = f"/t_flood_{reliability}"
    # The sensor's rate, as a user facing overload gives it: a period that loses most of a flood
    # receives intervals that are multiples of 20 us, and their median would over-state the
    # nominal interval (docs/topics.md, "what each counter can see").
    proc = NodeProcess(node_command(ns, f"imu_qos_reliability:={reliability}", "imu_rate_hz:=50000.0"))
    sub, seen = _diag_client(harness, ns)
    policy = ReliabilityPolicy.RELIABLE if reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
    pub = harness.node.create_publisher(Imu, f"{ns}/{topics.IMU}", QoSProfile(depth=1000, reliability=policy))
    lead, flood, tail = 50, 20_000, 50
    total = lead + flood + tail
    stamps = T0_NS + np.arange(total, dtype=np.int64) * 20_000
    raws = _imu_raws(stamps, np.tile([0.0, 0.0, 9.81], (total, 1)))
    try:
        proc.wait_for("npts_roll roll_node ready")
        harness.spin_until(lambda: pub.get_subscription_count() >= 1, START_TIMEOUT_S, "the node's subscription")
        harness.spin_until(_after(0.5), 1.0, "settling")
        for raw in raws[:lead]:
            pub.publish(raw)
            time.sleep(0.002)
        for raw in raws[lead:lead + flood]:
            pub.publish(raw)
        harness.spin_until(_after(1.0), 2.0, "the node to drain its queue")
        for raw in raws[lead + flood:]:
            pub.publish(raw)
            time.sleep(0.002)
        start = len(seen)

        def settled() -> bool:  # two ticks after the tail with nothing new
            later = [{k.key: k.value for k in s.values} for s in seen[start:]]
            return len(later) >= 3 and later[-1]["received"] == later[-2]["received"]

        harness.spin_until(settled, 15.0, "the counters to settle")
        status = seen[-1]
        d = {k.key: k.value for k in status.values}
    finally:
        assert proc.stop() == 130, proc.output
        harness.node.destroy_publisher(pub)
        harness.node.destroy_subscription(sub)
    received = int(d[topics.DIAG_RECEIVED])
    middleware = int(d[topics.DIAG_DROPPED_PREFIX + "middleware"])
    unreported = int(d[topics.DIAG_DROPPED_PREFIX + "unreported_estimate"])
    missing = int(d["estimate.missing_by_stamp"])
    assert received < total  # the flood did overload the node: there is something to count
    assert received + middleware + unreported == total, d
    assert missing == total - received and middleware <= missing
    assert int(d[topics.DIAG_ANSWERED]) + int(d[topics.DIAG_DROPPED_PREFIX + "lag"]) == received
    # The period that lost them said so, and called the stamps' part an estimate.
    assert any(s.level >= b"\x01" and "estimated from the stamps" in s.message for s in seen), [s.message for s in seen]
    if middleware:
        assert f"lost in the middleware {middleware} (reported by it" in proc.output
    if unreported:
        assert f"about {unreported} more missing from the stamps with no report" in proc.output


def test_conditioning_level_auto_levels_the_live_input_after_its_window(harness: Harness) -> None:
    """In this process, callbacks called directly: conditioning.level is a node parameter; with
    auto and a 2 s window, a floor IMU tilted 3 deg in roll is levelled once the window is full,
    and /diagnostics says what was removed."""
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Imu

    from npts_roll.ros.node import RollNode

    node = RollNode(context=harness.context, namespace="/t_level",
                    parameter_overrides=[Parameter("conditioning.level", value="auto"),
                                         Parameter("conditioning.level_window_s", value=2.0),
                                         Parameter("max_lag_s", value=0.0)])
    try:
        assert node.settings.conditioning.level == "auto"
        tilt = math.radians(3.0)
        msg = Imu()
        # Mounted v_vehicle = Rx(3 deg) v_sensor: at rest it reads Rx(-3 deg) (0, 0, g).
        msg.linear_acceleration.y, msg.linear_acceleration.z = 9.81 * math.sin(tilt), 9.81 * math.cos(tilt)
        for i in range(300):  # 3 s at 100 Hz
            s = T0_NS + i * 10_000_000
            msg.header.stamp.sec, msg.header.stamp.nanosec = s // 1_000_000_000, s % 1_000_000_000
            node._on_raw(serialize_message(msg))
        assert node.pipeline.level_rpy_rad is not None
        assert node.pipeline.level_rpy_rad[0] == pytest.approx(tilt, abs=1e-9)
        with node._locked():
            kv = {k.key: k.value for k in node._diag_status().values}
        assert kv["gravity.level"] == "levelled: removed a tilt of 3.00 deg (roll +3.00 deg, pitch +0.00 deg)"
    finally:
        node.destroy_node()


def test_without_the_imu_thread_the_executor_answers_every_sample(harness: Harness) -> None:
    """In this process, over DDS: the public path (what the node falls back to on an rclpy whose
    private API the IMU thread does not know) gives the offline numbers, sample for sample."""
    from rclpy.parameter import Parameter

    from npts_roll.ros.node import RollNode

    ns = "/t_public"
    node = RollNode(context=harness.context, namespace=ns, imu_thread=False,
                    parameter_overrides=[Parameter("imu_qos_reliability", value="reliable"),
                                         # The burst is published before the executor takes any.
                                         Parameter("imu_qos_depth", value=1000),
                                         Parameter("max_lag_s", value=0.0)])
    assert not node.uses_imu_thread
    harness.executor.add_node(node)
    client = Client(harness, ns)
    try:
        client.wait_connected()
        n = 300
        stamps, acc, gyro = samples(n, T0_NS, nan_at=(50,))
        _status, pred = Pipeline().push_batch(stamps, acc, gyro)
        client.publish(stamps, acc, gyro)
        harness.spin_until(lambda: min(len(client.out.npts), len(client.out.patient), len(client.out.state)) >= n - 1,
                           30.0, "the samples answered by the executor")
        assert_outputs_match(client.out, pred)
        assert (node.received, node.pipeline.counters.answered) == (n, n - 1)
    finally:
        for sub in client.subs:
            harness.node.destroy_subscription(sub)
        harness.node.destroy_publisher(client.imu_pub)
        harness.executor.remove_node(node)
        node.destroy_node()


def test_the_validating_callback_only_validates_and_the_post_set_one_applies(harness: Harness) -> None:
    """In this process: the on-set callback leaves the settings and the pipeline alone; only a
    set that rclpy accepted (the post-set callback) changes them."""
    from rclpy.parameter import Parameter

    from npts_roll.ros.node import RollNode

    node = RollNode(context=harness.context, namespace="/t_post_set")
    try:
        assert node.uses_imu_thread  # the default on the rclpy the IMU thread is written for
        pipeline, settings = node.pipeline, node.settings
        change = [Parameter("model.K_n_per_m", value=250000.0)]
        assert node._on_set_parameters(change).successful
        assert node.settings is settings and node.pipeline is pipeline  # validated, not applied
        refused = node.set_parameters([Parameter("model.K_n_per_m", value=-1.0)])[0]
        assert not refused.successful and node.settings is settings and node.pipeline is pipeline
        assert node.set_parameters(change)[0].successful
        assert node.settings.params.K_n_per_m == 250000.0 and node.pipeline is not pipeline
        assert node.get_parameter("model.K_n_per_m").value == 250000.0
        # A run-time change of the lag limit reaches the IMU path's estimator too.
        assert node.set_parameters([Parameter("max_lag_s", value=0.25)])[0].successful
        assert node.diag.max_lag_ns == 250_000_000
    finally:
        node.destroy_node()
