"""The patient's weight in roll_node's trips, over real loopback DDS, a real journal and the real
``npts-roll start-trip`` (rclpy's parameter service): a weight given mid-trip starts a segment,
survives a SIGKILL and a restart, and the journal, the totals and the report agree with an
uninterrupted run given the same weights; ``start-trip`` without ``--same-trip`` starts the next
patient's trip with the weight and no sliver of the last one's.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from itertools import count
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from ros_harness import FS_HZ, LOSSLESS_ARGS, START_TIMEOUT_S, T0_NS, Client, Harness, NodeProcess, node_command, samples

from npts_roll.io import topics
from npts_roll.io.journal import Journal

BIN = Path(sys.executable).parent
_NAMESPACES = count()
SEGMENT = 2048  # 8 s at 256 Hz
GAP_NS = 3_000_000_000  # between segments: a sensor gap, the model restarts anyway
TRIP_ARGS = [*LOSSLESS_ARGS, f"imu_rate_hz:={FS_HZ}", "max_lag_s:=0.0", "trip.sync_period_s:=0.5"]
SEGMENT_KEYS = ("mass_kg", "given", "measured_s", "a_w_rms_m_s2", "vdv_m_s175", "lateral_a_w_rms_m_s2")


def _segments(n: int = 3) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    stamps, acc, gyro = samples(n * SEGMENT, T0_NS, seed=9)
    stamps = stamps + np.repeat(np.arange(n) * GAP_NS, SEGMENT)
    return [(stamps[i * SEGMENT:(i + 1) * SEGMENT], acc[i * SEGMENT:(i + 1) * SEGMENT], gyro[i * SEGMENT:(i + 1) * SEGMENT])
            for i in range(n)]


def _start(ns: str, jdir: Path) -> NodeProcess:
    node = NodeProcess(node_command(ns, *TRIP_ARGS, f"trip.journal_dir:={jdir}"))
    node.wait_for("npts_roll roll_node ready")
    return node


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(BIN / "npts-roll"), *args], capture_output=True, text=True, timeout=120,
                          env=os.environ.copy())


def _start_trip(ns: str, kg: float, *extra: str) -> subprocess.CompletedProcess[str]:
    r = _cli("start-trip", "--patient-kg", f"{kg:g}", "--namespace", ns, "--timeout", str(START_TIMEOUT_S), *extra)
    assert r.returncode == 0, r.stdout + r.stderr
    return r


def _trips(jdir: Path) -> list[Any]:
    with Journal(jdir, readonly=True) as j:
        return j.trips()


def _wait_samples(jdir: Path, n: int, node: NodeProcess, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    last: object = None
    while time.monotonic() < deadline:
        try:
            last = sum(int(t.exposure["doses"]["patient_vertical"]["samples"]) for t in _trips(jdir))
            if last >= n:  # type: ignore[operator]
                return
        except Exception as exc:  # being written: read again
            last = repr(exc)
        time.sleep(0.1)
    raise AssertionError(f"the journal never held {n} samples (last: {last}); the node printed:\n{node.output}")


def _end(harness: Harness, ns: str) -> Any:
    from std_srvs.srv import Trigger

    client = harness.node.create_client(Trigger, f"{ns}/{topics.TRIP_END}")
    try:
        assert client.wait_for_service(timeout_sec=START_TIMEOUT_S)
        return harness.call(client.call_async(Trigger.Request()))
    finally:
        harness.node.destroy_client(client)


def _run(harness: Harness, jdir: Path, *, kill: bool) -> Any:
    """Segment 0 without a weight, then 1.9 kg given mid-trip (``start-trip --same-trip``), segment
    1, [SIGKILL, restart], segment 2, the trip ended."""
    ns = f"/t_weight_{next(_NAMESPACES)}"
    segs = _segments()
    node = _start(ns, jdir)
    client = Client(harness, ns)
    stale: frozenset[bytes] = frozenset()
    try:
        client.wait_connected()
        client.publish(*segs[0])
        _wait_samples(jdir, SEGMENT, node)
        _start_trip(ns, 1.9, "--same-trip")
        client.publish(*segs[1])
        _wait_samples(jdir, 2 * SEGMENT, node)
        if kill:
            stale = client.endpoints()
            node.proc.send_signal(signal.SIGKILL)
            node.proc.wait(timeout=10)
            client.close()
            node = _start(ns, jdir)
            node.wait_for("patient.mass_kg 1.9 kg taken up from the resumed trip", timeout_s=10)
            client = Client(harness, ns)
            client.wait_connected(stale=stale)
        client.publish(*segs[2])
        _wait_samples(jdir, 3 * SEGMENT, node)
        assert _end(harness, ns).success
        time.sleep(0.2)
    finally:
        client.close()
        if node.proc.poll() is None:
            node.stop(signal.SIGINT)
    (trip,) = _trips(jdir)
    return trip


def test_a_weight_given_mid_trip_survives_a_sigkill_as_an_uninterrupted_run(harness: Harness, tmp_path: Path) -> None:
    killed = _run(harness, tmp_path / "killed", kill=True)
    ref = _run(harness, tmp_path / "ref", kill=False)
    assert (killed.sessions, ref.sessions) == (2, 1)
    for trip in (killed, ref):
        segs = trip.summary["patient_segments"]
        # The manikin's (not given) for segment 0, then 1.9 kg for segments 1 and 2 (the restart kept it).
        assert [(s["mass_kg"], s["given"]) for s in segs] == [(2.55, False), (1.9, True)]
        assert [s["measured_s"] for s in segs] == pytest.approx([SEGMENT / FS_HZ, 2 * SEGMENT / FS_HZ])
        assert trip.summary["patient"]["weights_kg"] == [2.55, 1.9] and not trip.summary["patient"]["weight_given"]
        said = [c for c in trip.summary["caveats"] if "patient weight" in c]
        assert said == ["patient weight not given: figures for the 2.55 kg manikin over 8.0 s of the trip",
                        "the totals cover several patient weights: 2.55 kg (not given) for 8.0 s, 1.9 kg for 16.0 s"]
    for a, b in zip(killed.summary["patient_segments"], ref.summary["patient_segments"], strict=True):
        for key in SEGMENT_KEYS:  # same samples, same models, filters at rest at each gap: rounding only
            assert a[key] == pytest.approx(b[key], rel=1e-9), key
    for key in ("a_w_rms_m_s2", "vdv_m_s175", "a8_m_s2", "total_value_m_s2"):
        assert killed.summary["patient"][key] == pytest.approx(ref.summary["patient"][key], rel=1e-9), key
    # The segments add up to the totals (energy over measured time; fourth powers).
    segs = killed.summary["patient_segments"]
    t = sum(s["measured_s"] for s in segs)
    assert killed.summary["patient"]["a_w_rms_m_s2"] == pytest.approx(
        (sum(s["a_w_rms_m_s2"] ** 2 * s["measured_s"] for s in segs) / t) ** 0.5, rel=1e-12)
    assert killed.summary["patient"]["vdv_m_s175"] == pytest.approx(sum(s["vdv_m_s175"] ** 4 for s in segs) ** 0.25,
                                                                     rel=1e-12)
    # The table and the report say the same.
    for jdir in (tmp_path / "killed", tmp_path / "ref"):
        table = _cli("trips", str(jdir))
        assert table.returncode == 0 and "2.55/1.9?" in table.stdout and "patient weight not given" in table.stdout
        out = tmp_path / f"report_{jdir.name}"
        r = _cli("trips", str(jdir), "--report", "latest", "--out", str(out))
        assert r.returncode == 0, r.stderr
        (report,) = out.glob("trip_*.json")
        data = json.loads(report.read_text())
        assert data["patient_kg"] == "2.55/1.9?" and len(data["summary"]["patient_segments"]) == 2
    # A weight changed by hand outside the range is refused by the node's validator, with its reason.
    r = _cli("start-trip", "--patient-kg", "19", "--namespace", "/nowhere", "--timeout", "1")
    assert r.returncode == 2 and "within [0.3, 10] kg" in r.stderr


def test_start_trip_ends_the_trip_and_the_next_one_is_this_patients(harness: Harness, tmp_path: Path) -> None:
    ns = f"/t_weight_{next(_NAMESPACES)}"
    jdir = tmp_path / "journal"
    segs = _segments(2)
    node = _start(ns, jdir)
    client = Client(harness, ns)
    current: list[Any] = []
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    sub = harness.node.create_subscription(JointState, f"{ns}/{topics.TRIP_CURRENT}", current.append, latched)
    try:
        client.wait_connected()
        client.publish(*segs[0])
        _wait_samples(jdir, SEGMENT, node)
        r = _start_trip(ns, 2.2)
        assert "ended" in r.stdout and "patient.mass_kg 2.2 kg for the next trip" in r.stdout
        client.publish(*segs[1])
        _wait_samples(jdir, 2 * SEGMENT, node)
        names = list(topics.TRIP_NAMES)
        harness.spin_until(lambda: bool(current) and current[-1].position[names.index("patient.mass_kg")] == 2.2
                           and current[-1].position[names.index("trip.measured_s")] > 0, 20, "2.2 kg in trip/current")
        values = dict(zip(current[-1].name, current[-1].position, strict=True))
        assert (values["patient.weight_given"], values["patient.weight_segments"]) == (1.0, 1.0)
    finally:
        harness.node.destroy_subscription(sub)
        client.close()
        node.stop(signal.SIGINT)
    first, second = _trips(jdir)
    assert first.state == "ended" and first.end_reason == "ended on request (trip/end)"
    assert [(s["mass_kg"], s["given"]) for s in first.summary["patient_segments"]] == [(2.55, False)]
    assert [(s["mass_kg"], s["given"]) for s in second.summary["patient_segments"]] == [(2.2, True)]
    assert second.summary["patient_segments"][0]["measured_s"] == pytest.approx(SEGMENT / FS_HZ)
    assert not any("patient weight" in c for c in second.summary["caveats"])
    assert second.summary["patient"]["weights_kg"] == [2.2] and second.summary["patient"]["weight_given"]


def test_vibration_patient_carries_the_band_of_the_node_s_own_predictions(harness: Harness) -> None:
    """The live band (vibration/patient band.*) against the band computed apart from the node's
    published npts/accel and patient/accel, and the node's own a_w inside it."""
    from npts_roll.jobs.settings import Settings

    ns = f"/t_weight_{next(_NAMESPACES)}"
    node = NodeProcess(node_command(ns, *TRIP_ARGS, "patient.mass_kg:=2.55", "psd_rate_hz:=5.0"))
    client = Client(harness, ns)
    st, acc, gyro = _segments(1)[0]
    names = list(topics.metrics_names())
    try:
        node.wait_for("npts_roll roll_node ready")
        client.wait_connected()
        client.publish(st, acc, gyro)
        harness.spin_until(lambda: len(client.out.patient) == SEGMENT and len(client.out.npts) == SEGMENT, 30,
                           "every prediction")
        # vibration/patient's exposure of every sample (duration), with its band.
        harness.spin_until(lambda: bool(client.out.metrics) and client.out.metrics[-1].position[
            names.index("vertical.duration_s")] >= SEGMENT / FS_HZ - 1e-9, 30, "the metrics of every sample")
        values = dict(zip(names, client.out.metrics[-1].position, strict=True))
    finally:
        client.close()
        node.stop(signal.SIGINT)
    stamps = sorted(client.out.npts)
    npts = np.array([client.out.npts[s].accel.linear.z for s in stamps])
    patient = np.array([client.out.patient[s].accel.linear.z for s in stamps])
    band = Settings.from_values({"patient.mass_kg": 2.55, "imu_rate_hz": FS_HZ}).make_band(FS_HZ)
    band.push(np.zeros(npts.size, dtype=np.int8), npts, patient)
    offline = band.summary()
    assert offline is not None
    v = offline["patient_vertical"]
    expect = [*v["a_w_rms_m_s2"], *v["vdv_m_s175"]]
    got = [values[n] for n in topics.BAND_METRIC_NAMES[:4]]
    assert got == pytest.approx(expect, rel=1e-9)
    assert values["band.a_w_rms_m_s2_low"] < values["vertical.a_w_rms_m_s2"] < values["band.a_w_rms_m_s2_high"]
    # 8 s: under ISO 2631-1's 227 s, no zone at either end (index of too_short).
    assert values["band.health_zone_low"] == values["band.health_zone_high"] == 3.0
