"""Replay one bag live through the running node (reliable QoS) and offline: the recorded outputs
are the same numbers."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from npts_roll.io.bags import open_bag, read_imu, write_bag
from npts_roll.io.cdr import ImuBatch, decode_message, encode_imu_batch
from npts_roll.jobs.replay import offline

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def short_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The first 6 s of the bundled bag's floor IMU (3000 messages at 500 Hz)."""
    out = tmp_path_factory.mktemp("live") / "short"
    with open_bag(REPO / "bags" / "arterial_small") as src:
        imu = read_imu(src, "/floor/imu").imu
    keep = imu.stamp_ns < imu.stamp_ns[0] + 6_000_000_000
    part = imu.select(keep)
    with write_bag(out, storage="sqlite3") as sink:
        sink.add_topic("/floor/imu", "sensor_msgs/msg/Imu")
        sink.write_raw_batch("/floor/imu", part.stamp_ns, encode_imu_batch(part))
    return out


def read_accels(bag: Path, topic: str) -> dict[int, np.ndarray]:
    from npts_roll.io.bags import iter_raw

    out = {}
    with open_bag(bag) as src:
        for msg in iter_raw(src, [topic]):
            m = decode_message(msg.rawdata, "geometry_msgs/msg/AccelStamped")
            stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec  # type: ignore[attr-defined]
            a = m.accel  # type: ignore[attr-defined]
            out[stamp] = np.array([a.linear.x, a.linear.y, a.linear.z, a.angular.x, a.angular.y, a.angular.z])
    return out


def test_live_replay_through_the_node_records_what_offline_computes(short_bag: Path, tmp_path: Path) -> None:
    ns = f"/live_{os.getpid()}"
    node = subprocess.Popen(
        [sys.executable, "-m", "npts_roll.cli.main", "node", "--ros-args", "-r", f"__ns:={ns}",
         "-p", "imu_qos_reliability:=reliable", "-p", "imu_qos_depth:=5000", "-p", "output_qos_depth:=5000"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(node.stdout.readline, "")), daemon=True).start()  # type: ignore[union-attr]
    try:
        deadline = time.monotonic() + 60
        while not any("ready" in line for line in lines) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert any("ready" in line for line in lines), "".join(lines)
        recorded = tmp_path / "recorded"
        play = subprocess.run(
            [sys.executable, "-m", "npts_roll.cli.main", "replay", str(short_bag), "--rate", "1.0", "--no-progress",
             "--remap", f"/floor/imu:={ns}/floor/imu", "--record", str(recorded), "--namespace", ns,
             "--wait-subscribers", "20"],
            capture_output=True, text=True, timeout=180)
        assert play.returncode == 0, play.stdout + play.stderr
    finally:
        node.terminate()
        node.wait(timeout=30)
    expected = offline(short_bag, tmp_path / "offline", plot=False)
    ref_npts = read_accels(tmp_path / "offline" / "predictions.mcap", "/npts/accel")
    ref_patient = read_accels(tmp_path / "offline" / "predictions.mcap", "/patient/accel")
    live_npts = read_accels(recorded, f"{ns}/npts/accel")
    live_patient = read_accels(recorded, f"{ns}/patient/accel")
    assert len(ref_npts) == expected["answered"] == 3000
    assert set(live_npts) == set(ref_npts)  # every message answered, once, with its stamp
    for stamp, value in ref_npts.items():
        np.testing.assert_allclose(live_npts[stamp], value, rtol=0, atol=1e-12)
        np.testing.assert_allclose(live_patient[stamp], ref_patient[stamp], rtol=0, atol=1e-12)


# --- nothing lost live: counted skips, acknowledged tail, nested Imus -----------------------------

SUBSCRIBER = REPO / "test" / "count_subscriber.py"
VENDOR_MSG = "std_msgs/Header header\nfloat64 temperature\nsensor_msgs/Imu imu\n"


def _start_subscriber(topic: str, msgtype: str, expected: int, idle_s: float = 5.0) -> subprocess.Popen[str]:
    sub = subprocess.Popen([sys.executable, str(SUBSCRIBER), topic, msgtype, str(expected), str(idle_s)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert sub.stdout is not None
    assert sub.stdout.readline().strip() == "ready"
    return sub


def _finish(sub: subprocess.Popen[str]) -> dict[str, object]:
    import json

    try:
        out, err = sub.communicate(timeout=120)
        assert sub.returncode == 0, err
    except subprocess.TimeoutExpired:
        # Seen once on a loaded machine: the subscriber had its count out and hung in rclpy's
        # teardown. The count is what these tests check; a subscriber that never gave one fails.
        sub.kill()
        out, err = sub.communicate(timeout=30)
        assert out.strip().splitlines()[-1].startswith("{"), f"the subscriber gave no count: {out!r} {err!r}"
    return json.loads(out.strip().splitlines()[-1])  # type: ignore[no-any-return]


def _play(*args: str, timeout: float = 180, wait_s: float = 20) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "npts_roll.cli.main", "replay", *args, "--no-progress",
                           "--wait-subscribers", str(wait_s)], capture_output=True, text=True, timeout=timeout)


def test_live_replay_sends_every_good_message_counts_empty_ones_and_waits_for_acks(tmp_path: Path) -> None:
    n = 2000
    topic = f"/tail_{os.getpid()}/imu"
    imu = _hand_imu(n)
    raws = encode_imu_batch(imu)
    empty = set(range(7, n, 40))  # 1 in 40 recorded with no payload at all
    raws = [b"" if i in empty else r for i, r in enumerate(raws)]
    bag = tmp_path / "holes"
    with write_bag(bag, storage="mcap") as sink:
        sink.add_topic(topic, "sensor_msgs/msg/Imu")
        sink.write_raw_batch(topic, imu.stamp_ns, raws)
    sub = _start_subscriber(topic, "sensor_msgs/msg/Imu", n - len(empty))
    try:
        play = _play(str(bag), "--rate", "1.0")
    finally:
        got = _finish(sub)
    assert play.returncode == 0, play.stderr
    good = [int(s) for i, s in enumerate(imu.stamp_ns) if i not in empty]
    assert got["stamps"] == good  # every good message, the last ones too, in order
    line = play.stdout.strip().splitlines()[-1]
    assert f"published {n - len(empty)} messages" in line
    assert f"{len(empty)} not publishable ({topic}: empty (0 bytes, no CDR header): {len(empty)})" in line
    assert "every reliable subscriber acknowledged all" in line
    assert play.stderr == ""


def test_live_replay_says_what_a_stopped_subscriber_may_not_have_acknowledged(tmp_path: Path) -> None:
    """A subscriber frozen by SIGSTOP acknowledges nothing more: the player waits its bounded time, then says so."""
    import signal

    n = 3000
    topic = f"/stopped_{os.getpid()}/imu"
    imu = _hand_imu(n)
    bag = tmp_path / "plain"
    with write_bag(bag, storage="mcap") as sink:
        sink.add_topic(topic, "sensor_msgs/msg/Imu")
        sink.write_raw_batch(topic, imu.stamp_ns, encode_imu_batch(imu))
    sub = _start_subscriber(topic, "sensor_msgs/msg/Imu", n)
    try:
        play = subprocess.Popen([sys.executable, "-m", "npts_roll.cli.main", "replay", str(bag), "--rate", "1.0",
                                 "--no-progress", "--wait-subscribers", "20", "--ack-timeout", "1.5"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert sub.stdout is not None
        assert sub.stdout.readline().strip() == "receiving"  # playing now: freeze it mid-stream
        sub.send_signal(signal.SIGSTOP)
        started = time.monotonic()
        out, err = play.communicate(timeout=120)
        waited = time.monotonic() - started
    finally:
        sub.send_signal(signal.SIGCONT)
        sub.kill()
        sub.communicate(timeout=30)
    assert play.returncode == 0, err
    line = out.strip().splitlines()[-1]
    assert f"published {n} messages" in line
    assert f"not acknowledged within 1.5 s on {topic}" in line
    assert "every reliable subscriber acknowledged all" not in line
    assert waited < 3.0 + 1.5 + 10.0  # the rest of the bag, then the bounded wait (slack for a loaded machine)


def _hand_imu(n: int, period_ns: int = 1_000_000) -> ImuBatch:
    """n Imu samples (1 kHz by default) whose z specific force is 9.81 + i / 1000 (a ramp a test can check)."""
    i = np.arange(n)
    quat = np.zeros((n, 4))
    quat[:, 3] = 1.0
    acc = np.zeros((n, 3))
    acc[:, 2] = 9.81 + i / 1000.0
    return ImuBatch(stamp_ns=1_700_000_000_000_000_000 + i * period_ns, orientation=quat, orientation_cov=np.zeros((n, 9)),
                    angular_velocity=np.zeros((n, 3)), angular_velocity_cov=np.zeros((n, 9)),
                    linear_acceleration=acc, linear_acceleration_cov=np.zeros((n, 9)), frame_id="floor_imu")


def test_live_replay_publishes_an_imu_nested_in_a_vendor_message_as_sensor_msgs_imu(tmp_path: Path) -> None:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg(VENDOR_MSG, "vendor_msgs/msg/ImuStamped"))
    t = store.types
    n = 500
    bag = tmp_path / "vendor"
    src_topic = f"/vendor_{os.getpid()}/imu"
    dst_topic = f"/floor_{os.getpid()}/imu"
    with write_bag(bag, storage="mcap") as sink:
        sink.add_topic(src_topic, "vendor_msgs/msg/ImuStamped", typestore=store)
        for i in range(n):
            stamp = t["builtin_interfaces/msg/Time"](1_700_000_000, i * 2_000_000)
            inner = t["sensor_msgs/msg/Imu"](
                t["std_msgs/msg/Header"](stamp, "floor_imu"), t["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0),
                np.zeros(9), t["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0), np.zeros(9),
                t["geometry_msgs/msg/Vector3"](0.0, 0.0, 9.81 + i / 100.0), np.zeros(9))
            outer = t["vendor_msgs/msg/ImuStamped"](t["std_msgs/msg/Header"](stamp, "vendor"), 21.5, inner)
            sink.write_raw(src_topic, 1_700_000_000_000_000_000 + i * 2_000_000,
                           bytes(store.serialize_cdr(outer, "vendor_msgs/msg/ImuStamped")))
    sub = _start_subscriber(dst_topic, "sensor_msgs/msg/Imu", n)
    try:
        play = _play(str(bag), "--rate", "2.0", "--topics", f"{src_topic}.imu", "--remap", f"{src_topic}:={dst_topic}")
    finally:
        got = _finish(sub)
    assert play.returncode == 0, play.stderr
    assert got["count"] == n
    np.testing.assert_allclose(got["z"], 9.81 + np.arange(n) / 100.0, rtol=0, atol=1e-12)
    assert got["stamps"] == [1_700_000_000_000_000_000 + i * 2_000_000 for i in range(n)]


def test_progress_line_counts_percent_bag_time_and_time_left_by_hand() -> None:
    from npts_roll.ros.player import Progress

    bar = Progress(100, 0, 10_000_000_000, 2.0)
    assert bar.due(0.0)
    # 25 of 100 messages, bag clock at 2.5 s of 10 s, played at 2x: (10 - 2.5) / 2 = 3.75 s left.
    assert bar.line(0.0, 25, 2_500_000_000) == "[playing] 25/100 messages  25.0 % t=    2.50 s, 0:04 left"
    assert not bar.due(0.2) and bar.due(0.25)  # at least four lines a second, whatever the rate
    slow = Progress(11865, 0, 395_000_000_000, 1.0, estimated=True)
    assert slow.line(1.0, 0, 0, paused=True) == "[paused] 0/~11865 messages   0.0 % t=    0.00 s, 6:35 left"


def test_the_last_line_says_when_the_recording_may_have_lost_its_tail() -> None:
    import argparse
    from collections import Counter

    from npts_roll.ros.player import RECORD_DRAIN_MAX_S, final_report

    args = argparse.Namespace(bag="b", record="out", qos_reliability="reliable", ack_timeout=5.0)
    whole = final_report(args, 10, Counter(), [], interrupted=False, recorded=30)
    cut = final_report(args, 10, Counter(), [], interrupted=False, recorded=30, record_cut=True)
    assert "tail may be missing" not in whole and whole.endswith("recorded 30 into out")
    assert cut.startswith(whole) and f"still arriving {RECORD_DRAIN_MAX_S:g} s after" in cut
    assert "tail may be missing" in cut


def test_live_progress_counts_only_the_played_topic_and_moves_twice_a_second(tmp_path: Path) -> None:
    """Like the Husky bag: a 30 Hz IMU among a busier topic; the bar must count the IMU alone."""
    import pty
    import re

    bag = tmp_path / "two"
    imu = _hand_imu(120, period_ns=33_333_333)  # 30 Hz for 4 s
    fast = _hand_imu(1200, period_ns=3_333_333)  # 300 Hz over the same 4 s
    with write_bag(bag, storage="mcap") as sink:
        sink.add_topic("/imu/data", "sensor_msgs/msg/Imu")
        sink.add_topic("/busy", "sensor_msgs/msg/Imu")
        sink.write_raw_batch("/imu/data", imu.stamp_ns, encode_imu_batch(imu))
        sink.write_raw_batch("/busy", fast.stamp_ns, encode_imu_batch(fast))
    master, slave = pty.openpty()
    play = subprocess.Popen([sys.executable, "-m", "npts_roll.cli.main", "replay", str(bag), "--topics", "/imu/data",
                             "--wait-subscribers", "0", "--remap", f"/imu/data:=/progress_{os.getpid()}/imu"],
                            stdout=subprocess.PIPE, stderr=slave, text=True)
    os.close(slave)
    chunks: list[bytes] = []
    while True:
        try:
            data = os.read(master, 4096)
        except OSError:  # the pty closes when the player exits
            break
        if not data:
            break
        chunks.append(data)
    out, _ = play.communicate(timeout=60)
    os.close(master)
    assert play.returncode == 0
    lines = [ln for ln in b"".join(chunks).decode().replace("\n", "\r").split("\r") if "messages" in ln]
    assert lines, b"".join(chunks)
    totals = {re.search(r"/(\S+) messages", ln).group(1) for ln in lines}  # type: ignore[union-attr]
    assert totals == {"120"}  # the played topic only, not 120 + 1200
    # 4 s of bag at 1x: at two lines a second at least 8 (less a little start-up slack).
    assert len(lines) >= 7, lines
    assert "100.0 %" in lines[-1] and "0:00 left" in lines[-1] and "120/120" in lines[-1]
    assert "0:04 left" in lines[0] or "0:03 left" in lines[0]
    assert re.search(r" \d+\.\d % ", lines[len(lines) // 2])
    assert "published 120 messages" in out


REAL = REPO / "test" / "data" / "real"


def test_live_replay_of_the_real_jackal_bag_publishes_every_message_of_its_window(tmp_path: Path) -> None:
    """ROS 1 messages (Imu and nav_msgs/Odometry) converted and checked; none refused, none lost."""
    from npts_roll.io.bags import iter_raw

    with open_bag(REAL / "test2.bag") as src:
        start = src.start_ns
        expected = sum(1 for m in iter_raw(src) if m.log_time_ns <= start + 2_000_000_000)
    assert 190 <= expected <= 210  # PROVENANCE: 50 Hz Imu and 50 Hz odometry, 2 s
    ns = f"/jackal_{os.getpid()}"
    play = _play(str(REAL / "test2.bag"), "--playback-duration", "2", "--rate", "2", "--ack-timeout", "2",
                 "--remap", f"/imu/data:={ns}/imu", f"/jackal_velocity_controller/odom:={ns}/odom", wait_s=0)
    assert play.returncode == 0, play.stderr
    line = play.stdout.strip().splitlines()[-1]
    assert line.startswith(f"published {expected} messages from ")
    assert "not publishable" not in line


def test_live_replay_of_a_csv_says_how_to_make_it_a_bag(tmp_path: Path) -> None:
    path = tmp_path / "rec.csv"
    path.write_text("t,ax,ay,az\n0,0,0,9.81\n")
    run = subprocess.run([sys.executable, "-m", "npts_roll.cli.main", "replay", str(path)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and run.stderr.count("\n") == 1
    assert f"make-bag --from-csv {path} OUT" in run.stderr


def test_live_replay_of_a_vendor_topic_names_the_nested_imu_to_play(tmp_path: Path) -> None:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg(VENDOR_MSG, "vendor_msgs/msg/ImuStamped"))
    bag = tmp_path / "vendor"
    with write_bag(bag, storage="sqlite3") as sink:
        sink.add_topic("/vendor/imu", "vendor_msgs/msg/ImuStamped", typestore=store)
        sink.write_raw("/vendor/imu", 1_700_000_000_000_000_000, b"\x00\x01\x00\x00" + bytes(400))  # refused before reading
    run = subprocess.run([sys.executable, "-m", "npts_roll.cli.main", "replay", str(bag), "--wait-subscribers", "0"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and run.stderr.count("\n") == 1, run.stderr
    assert "vendor_msgs/msg/ImuStamped is not installed" in run.stderr
    assert "give --topics /vendor/imu.imu" in run.stderr


@pytest.mark.parametrize(("signum", "status"), [(2, 130), (15, 143)], ids=["SIGINT", "SIGTERM"])
def test_an_interrupted_live_replay_closes_its_recording_and_says_what_it_published(
    tmp_path: Path, signum: int, status: int
) -> None:
    import signal

    n = 20000  # 20 s at 1 kHz: interrupted well before the end
    topic = f"/interrupt_{os.getpid()}_{signum}/imu"
    imu = _hand_imu(n)
    bag = tmp_path / "long"
    with write_bag(bag, storage="mcap") as sink:
        sink.add_topic(topic, "sensor_msgs/msg/Imu")
        sink.write_raw_batch(topic, imu.stamp_ns, encode_imu_batch(imu))
    sub = _start_subscriber(topic, "sensor_msgs/msg/Imu", n, idle_s=3.0)
    recorded = tmp_path / "recorded"
    play = subprocess.Popen([sys.executable, "-m", "npts_roll.cli.main", "replay", str(bag), "--no-progress",
                             "--wait-subscribers", "20", "--record", str(recorded), "--namespace", f"/nobody_{os.getpid()}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert sub.stdout is not None
        assert sub.stdout.readline().strip() == "receiving"
        time.sleep(0.5)
        play.send_signal(signal.Signals(signum))
        out, err = play.communicate(timeout=60)
    finally:
        got = _finish(sub)
    assert play.returncode == status
    assert err == f"npts-roll replay: interrupted by {signal.Signals(signum).name}\n"
    line = out.strip().splitlines()[-1]
    published = int(line.split()[1])
    assert 0 < published < n and "interrupted before the end" in line
    assert got["count"] <= published  # nothing arrives that was not counted as published
    with open_bag(recorded, allow_empty=True) as src:  # the recording was closed, not cut off
        assert src.message_count == 0  # no node ran: nothing to record, but a readable bag


def test_a_live_replay_nobody_listened_to_says_so_and_fails_under_strict(tmp_path: Path) -> None:
    """No subscriber: rclpy's wait_for_all_acked() is true at once, which read "acknowledged all"."""
    topic = f"/nobody_{os.getpid()}/imu"
    imu = _hand_imu(200)
    bag = tmp_path / "alone"
    with write_bag(bag, storage="mcap") as sink:
        sink.add_topic(topic, "sensor_msgs/msg/Imu")
        sink.write_raw_batch(topic, imu.stamp_ns, encode_imu_batch(imu))
    play = _play(str(bag), "--rate", "4", "--ack-timeout", "1", wait_s=0.5)
    line = play.stdout.strip().splitlines()[-1]
    assert play.returncode == 0, play.stderr  # without --strict: said, not failed
    assert f"nobody listened on {topic}" in line and "acknowledged all" not in line, line
    assert f"warning: nobody listened on {topic}" in play.stderr
    strict = _play(str(bag), "--rate", "4", "--ack-timeout", "1", "--strict", wait_s=0.5)
    assert strict.returncode == 3, strict.stderr  # STRICT_EXIT, docs/cli.md's exit-status table
    assert f"nobody listened on {topic}" in strict.stdout
