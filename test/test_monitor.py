"""npts-roll monitor: decoding of the topic contract, and a live run against a roll_node subprocess."""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ros_harness import FS_HZ, PSD_ARGS, START_TIMEOUT_S, T0_NS, Harness, NodeProcess, node_command, samples

from npts_roll.core.errors import ParameterError
from npts_roll.io import topics
from npts_roll.ros.monitor import MonitorView

BIN = Path(sys.executable).parent

# --- the contract, offline -----------------------------------------------------------------------


def test_psd_layout_round_trips_and_describes_itself() -> None:
    freq = [0.0, 0.5, 1.0, 1.5]
    psd = [1e-3, 2e-3, 5e-2, 1e-4]
    dims = topics.psd_dims("npts_vertical_psd", "(m/s^2)^2/Hz", len(freq))
    assert dims == [("rows: frequency_hz | npts_vertical_psd [(m/s^2)^2/Hz]", 2, 8), ("bins", 4, 4)]
    got = topics.decode_psd(dims, freq + psd)
    assert (got.quantity, got.units, got.freq_hz, got.psd) == ("npts_vertical_psd", "(m/s^2)^2/Hz", tuple(freq),
                                                               tuple(psd))
    assert got.df_hz == 0.5 and got.peak_hz() == 1.0 and math.isnan(got.peak_hz(fmin_hz=10.0))


@pytest.mark.parametrize("dims, data", [
    ([("rows: frequency_hz | x [u]", 2, 8)], [0.0] * 8),  # one dim
    ([("frequency | psd", 2, 8), ("bins", 4, 4)], [0.0] * 8),  # not the rows label
    ([("rows: frequency_hz | x [u]", 2, 8), ("bins", 4, 4)], [0.0] * 7),  # short data
    ([("rows: frequency_hz | x [u]", 3, 12), ("bins", 4, 4)], [0.0] * 12),  # three rows
])
def test_malformed_psd_layouts_are_refused(dims: list[tuple[str, int, int]], data: list[float]) -> None:
    with pytest.raises(ParameterError):
        topics.decode_psd(dims, data)


def test_metric_names_cover_every_exposure_field_and_enums_decode() -> None:
    from dataclasses import fields

    from npts_roll.analysis.iso2631 import ExposureMetrics

    names = topics.metrics_names()
    published = {f for f, _, _ in topics.metric_fields()}
    # Every field but the free-text weighting name (the axis prefix says it) is published.
    assert {f.name for f in fields(ExposureMetrics)} - published == {"weighting"}
    assert "vertical.a_w_rms_m_s2" in names and "lateral.vdv_m_s175" in names
    assert "psd.npts_roll.peak_hz" in names and len(names) == len(set(names))
    assert topics.decode_enum("vertical.health_zone", 1.0) == "caution"
    assert topics.decode_enum("vertical.health_zone", math.nan) is None
    assert topics.metric_value("above", "enum", ("below", "caution", "above")) == 2.0


def test_view_reports_only_its_node_and_knows_when_it_has_seen_everything() -> None:
    view = MonitorView("/ambulance_1")
    assert view.diagnostic_name == "ambulance_1/roll_node: pipeline"
    assert not view.complete()
    view.on_diagnostics("other/roll_node: pipeline", 2, "not me", {})
    assert view.diag_level is None
    view.on_diagnostics("ambulance_1/roll_node: pipeline", 1, "rejected 3 nonfinite",
                        {"input_rate_hz": "999.5", "received": "10", "answered": "7", "rejected.nonfinite": "3",
                         "dropped.lag": "0", "keeps_up": "true"})
    view.on_accel(1)
    for key in topics.PSD_TOPICS:
        view.on_psd(key, topics.psd_dims(f"{key}_psd", "(m/s^2)^2/Hz", 3), [0.0, 1.0, 2.0, 0.0, 5.0, 1.0])
    names = topics.metrics_names()
    values = [0.0] * len(names)
    values[names.index("vertical.a_w_rms_m_s2")] = 0.321
    values[names.index("vertical.vdv_m_s175")] = 1.25
    values[names.index("vertical.health_zone")] = 0.0
    view.on_metrics(names, values)
    assert view.complete()
    report = view.report()
    assert "input 999.5 Hz" in report and "rejected nonfinite 3" in report and "WARN: rejected 3 nonfinite" in report
    assert "a_w 0.321 m/s^2" in report and "VDV 1.25 m/s^1.75" in report and "zone below" in report
    assert "npts_vertical 0.00 Hz" in report  # the metric peak (0.0 here) wins over the PSD's own


def test_view_shows_the_band_the_metrics_cover() -> None:
    view = MonitorView()
    names = topics.metrics_names()
    values = [0.0] * len(names)
    values[names.index("vertical.band_limit_hz")] = 20.0  # a 50 Hz IMU
    values[names.index("lateral.band_limit_hz")] = 80.0
    view.on_metrics(names, values)
    lines = view.report().splitlines()
    vertical = next(line for line in lines if "patient vertical" in line)
    lateral = next(line for line in lines if "patient lateral" in line)
    assert vertical.endswith("band 0.5-20 Hz (band-limited)")
    assert lateral.endswith("band 0.5-80 Hz")
    view.on_metrics(["vertical.a_w_rms_m_s2"], [0.1])  # an older node: no band published
    assert next(line for line in view.report().splitlines() if "patient vertical" in line).endswith("band -")


# --- live ----------------------------------------------------------------------------------------

NS = "/t_mon"


def test_monitor_once_sees_every_topic_of_a_running_node(harness: Harness) -> None:
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu

    node = NodeProcess(node_command(NS, *PSD_ARGS, "imu_qos_reliability:=reliable", "imu_qos_depth:=1000"))
    monitor = subprocess.Popen([str(BIN / "npts-roll"), "monitor", "--namespace", NS, "--once", "--timeout", "60"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        pub = harness.node.create_publisher(Imu, f"{NS}/{topics.IMU}", QoSProfile(depth=1000,
                                                                                  reliability=ReliabilityPolicy.RELIABLE))
        node.wait_for("npts_roll roll_node ready")
        harness.spin_until(lambda: pub.get_subscription_count() >= 1, START_TIMEOUT_S, "the node's subscription")
        stamps, acc, gyro = samples(int(FS_HZ * 60), T0_NS)
        msg = Imu()
        msg.orientation_covariance[0] = -1.0
        block = int(FS_HZ / 4)
        deadline = time.monotonic() + 60.0
        i = 0
        # Feed in quarter-second blocks at about real time until the monitor has seen everything.
        while monitor.poll() is None and time.monotonic() < deadline and i + block <= stamps.size:
            for j in range(i, i + block):
                s = int(stamps[j])
                msg.header.stamp.sec, msg.header.stamp.nanosec = s // 1_000_000_000, s % 1_000_000_000
                msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = map(float, acc[j])
                msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = map(float, gyro[j])
                pub.publish(msg)
            i += block
            time.sleep(0.25)
        out, err = monitor.communicate(timeout=30)
    finally:
        if monitor.poll() is None:
            monitor.kill()
        node.stop(signal.SIGINT)
    assert monitor.returncode == 0, out + err + node.output
    assert "t_mon/roll_node: pipeline" in out and "input" in out
    assert "patient vertical" in out and "a_w " in out and "VDV " in out
    assert "floor_vertical 12.00 Hz" in out  # the dominant heave line, 1 Hz bins
    assert "Traceback" not in err


def test_monitor_once_without_a_node_times_out_with_one_line(harness: Harness) -> None:
    del harness
    out = subprocess.run([str(BIN / "npts-roll"), "monitor", "--namespace", "/nobody_here", "--once", "--timeout", "2"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith("npts-roll monitor: error: saw nothing on /diagnostics") and "Traceback" not in out.stderr
