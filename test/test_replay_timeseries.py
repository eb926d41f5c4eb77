"""The offline replay over time: report.png's time panels, summary.json's shock events, timeseries.csv, predictions.mcap.

The recording is written here by hand: a quiet floor with half-sine bumps at known times, so the
shock events' times are known without the code under test (the patient answers a floor bump
within a few tenths of a second: the mattress mode is near 9 Hz, docs/model.md).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from npts_roll.analysis.time_history import ShockSettings
from npts_roll.io.bags import BagSource, iter_raw, open_bag, write_bag
from npts_roll.io.cdr import ImuBatch, encode_imu_batch
from npts_roll.jobs.replay import offline
from npts_roll.jobs.report import HISTORY_PANELS, read_caveats, read_history

T0_NS = 1_700_000_000_000_000_000
#: (time s, floor bump amplitude m/s^2): 25.0 and 25.4 are one event (1 s separation); 50 s is too small.
BUMPS = ((10.0, 20.0), (25.0, 25.0), (25.4, 15.0), (40.0, 30.0), (50.0, 3.0))
FS_HZ = 500.0


def _bumpy_bag(path: Path, *, seconds: float = 60.0, fs_hz: float = FS_HZ) -> Path:
    rng = np.random.default_rng(5)
    n = round(seconds * fs_hz)
    t = np.arange(n) / fs_hz
    stamps = T0_NS + np.round(t * 1e9).astype(np.int64)
    z = 9.81 + 0.1 * rng.standard_normal(n)
    for t0, amp in BUMPS:
        k = (t >= t0) & (t < t0 + 0.04)  # a 40 ms half-sine, up
        z[k] += amp * np.sin(np.pi * (t[k] - t0) / 0.04)
    acc = np.column_stack([0.05 * rng.standard_normal(n), 0.05 * rng.standard_normal(n), z])
    with write_bag(path, storage="mcap") as sink:
        sink.add_topic("/floor/imu", "sensor_msgs/msg/Imu")
        batch = ImuBatch(stamp_ns=stamps, orientation=np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)),
                         orientation_cov=np.zeros((n, 9)), angular_velocity=0.01 * rng.standard_normal((n, 3)),
                         angular_velocity_cov=np.zeros((n, 9)), linear_acceleration=acc,
                         linear_acceleration_cov=np.zeros((n, 9)), frame_id="imu")
        sink.write_raw_batch("/floor/imu", stamps, encode_imu_batch(batch))
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, object]]:
    tmp = tmp_path_factory.mktemp("bumps")
    bag = _bumpy_bag(tmp / "bag")
    out = tmp / "out"
    # Pieces of 3001 samples: the CSV's picked rows, the envelope and the events cross their seams.
    offline(bag, out, progress=False, chunk_samples=3001, timeseries_csv=True, csv_rate_hz=100.0)
    return out, json.loads((out / "summary.json").read_text())


def test_shock_events_are_at_the_bumps_merged_when_close_and_the_small_one_is_none(
    run: tuple[Path, dict[str, object]],
) -> None:
    _, summary = run
    shocks = summary["shock_events"]["patient_vertical"]  # type: ignore[index]
    assert shocks["threshold_m_s2"] == 5.0 and shocks["min_separation_s"] == 1.0
    events = shocks["events"]
    assert shocks["count"] == len(events) == 3 and shocks["not_listed"] == 0
    for event, bump_s in zip(events, (10.0, 25.0, 40.0), strict=True):
        assert bump_s <= event["time_from_start_s"] < bump_s + 0.4 + 0.3, events  # 25.4 belongs to 25.0's event
        assert event["stamp_ns"] == T0_NS + round(event["time_from_start_s"] * 1e9)
        assert abs(event["peak_m_s2"]) >= 5.0
    # The largest floor bump makes the largest patient peak.
    assert max(events, key=lambda e: abs(e["peak_m_s2"]))["time_from_start_s"] == events[2]["time_from_start_s"]


def test_the_report_has_the_time_panels_and_carries_the_same_events(run: tuple[Path, dict[str, object]]) -> None:
    out, summary = run
    history = read_history(out / "report.png")
    assert history is not None
    assert history["panels"] == [label for _, label in HISTORY_PANELS]
    assert history["shock_events"] == summary["shock_events"]["patient_vertical"]["events"]  # type: ignore[index]
    assert history["threshold_m_s2"] == 5.0 and history["shock_count"] == 3
    assert 0.0 < history["bin_s"] <= 60.0 / 512  # fewer than 1024 bins over the minute, at least half in use
    assert read_caveats(out / "report.png") is not None  # still beside them


def test_the_csv_has_a_row_every_fifth_prediction_with_units_and_the_predictions_values(
    run: tuple[Path, dict[str, object]],
) -> None:
    out, summary = run
    path = out / "timeseries.csv"
    lines = path.read_text().splitlines()
    comments = [line for line in lines if line.startswith("#")]
    assert any("a row for one in 5 (100 Hz)" in c and "not averaged or filtered" in c for c in comments), comments
    header = lines[len(comments)].split(",")
    assert header == ["time_from_start_s", "stamp_ns", "model_restart", "npts_vertical_m_s2", "npts_lateral_m_s2",
                      "npts_roll_acc_rad_s2", "patient_vertical_m_s2", "patient_lateral_m_s2", "floor_vertical_m_s2",
                      "floor_vertical_wk_running_rms_1s_m_s2", "floor_vertical_wk_vdv_m_s175",
                      "patient_vertical_wk_running_rms_1s_m_s2", "patient_vertical_wk_vdv_m_s175",
                      "patient_lateral_wd_running_rms_1s_m_s2", "patient_lateral_wd_vdv_m_s175"]
    rows = [line.split(",") for line in lines[len(comments) + 1:]]
    stamps = np.array([int(r[1]) for r in rows])
    data = np.array([[float(v) for v in r] for r in rows])
    answered = int(summary["answered"])  # type: ignore[call-overload]
    assert len(rows) == (answered + 4) // 5 == summary["timeseries_csv"]["rows"]  # type: ignore[index]
    # The predictions as predictions.mcap has them, every fifth from the first.
    with open_bag(out / "predictions.mcap") as src:
        patient = read_imu_free_accels(src, "/patient/accel")
        npts = read_imu_free_accels(src, "/npts/accel")
    np.testing.assert_array_equal(stamps, patient[0][::5])
    np.testing.assert_allclose(data[:, 6], patient[1][::5, 2], rtol=1e-8, atol=1e-12)  # patient vertical (%.9g)
    np.testing.assert_allclose(data[:, 7], patient[1][::5, 1], rtol=1e-8, atol=1e-12)  # patient lateral
    np.testing.assert_allclose(data[:, 3], npts[1][::5, 2], rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(data[:, 5], npts[2][::5, 0], rtol=1e-8, atol=1e-12)  # roll acceleration
    np.testing.assert_allclose(data[:, 0], (stamps - stamps[0]) / 1e9, atol=1e-9)
    # The running values end where the record's ISO 2631-1 metrics end; the MTVV is at a picked row or between.
    iso = summary["iso2631"]["patient_vertical"]  # type: ignore[index]
    assert data[-1, 12] == pytest.approx(iso["vdv_m_s175"], rel=1e-6)
    assert data[:, 11].max() <= iso["mtvv_exp_m_s2"] * (1 + 1e-8)
    assert data[:, 11].max() >= 0.5 * iso["mtvv_exp_m_s2"]


def test_every_row_of_a_full_rate_csv_ends_on_the_records_iso_metrics(tmp_path: Path) -> None:
    """With every row kept, the running r.m.s. column's maximum is the MTVV and the VDV column's last
    value the VDV, of each patient channel: the CSV's running values are the analysis's own."""
    bag = _bumpy_bag(tmp_path / "bag", seconds=20.0)
    out = tmp_path / "out"
    offline(bag, out, progress=False, plot=False, write_mcap=False, chunk_samples=2999, timeseries_csv=True,
            csv_rate_hz=None)
    summary = json.loads((out / "summary.json").read_text())
    lines = [line for line in (out / "timeseries.csv").read_text().splitlines() if not line.startswith("#")]
    header = lines[0].split(",")
    data = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    assert len(data) == summary["answered"]
    for channel, weighting in (("patient_vertical", "wk"), ("patient_lateral", "wd")):  # summary.json's channels
        iso = summary["iso2631"][channel]
        rms = data[:, header.index(f"{channel}_{weighting}_running_rms_1s_m_s2")]
        vdv = data[:, header.index(f"{channel}_{weighting}_vdv_m_s175")]
        assert rms.max() == pytest.approx(iso["mtvv_exp_m_s2"], rel=1e-8), channel
        assert vdv[-1] == pytest.approx(iso["vdv_m_s175"], rel=1e-8), channel
        assert np.all(np.diff(vdv) >= 0.0)  # a fourth-power sum from the start never falls


def read_imu_free_accels(src: BagSource, topic: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stamps, linear and angular accelerations of an AccelStamped topic, decoded by rosbags (not our encoder)."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    stamps, lin, ang = [], [], []
    for m in iter_raw(src, topics=[topic]):
        msg = store.deserialize_cdr(bytes(m.rawdata), "geometry_msgs/msg/AccelStamped")
        stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
        lin.append([msg.accel.linear.x, msg.accel.linear.y, msg.accel.linear.z])
        ang.append([msg.accel.angular.x, msg.accel.angular.y, msg.accel.angular.z])
    return np.array(stamps), np.array(lin), np.array(ang)


def test_predictions_mcap_is_one_file_the_mcap_library_reads(run: tuple[Path, dict[str, object]]) -> None:
    from mcap.reader import make_reader  # the format's own reader (Foxglove's), not rosbags

    out, summary = run
    path = out / "predictions.mcap"
    assert path.is_file() and not list(out.glob("*.writing"))
    with path.open("rb") as fh:
        reader = make_reader(fh)
        info = reader.get_summary()
        assert info is not None and info.statistics is not None
        channels = {c.topic: (c.message_encoding, info.schemas[c.schema_id].name, info.schemas[c.schema_id].encoding)
                    for c in info.channels.values()}
        assert channels == {"/npts/accel": ("cdr", "geometry_msgs/msg/AccelStamped", "ros2msg"),
                            "/patient/accel": ("cdr", "geometry_msgs/msg/AccelStamped", "ros2msg"),
                            "/npts/state": ("cdr", "sensor_msgs/msg/JointState", "ros2msg")}
        assert info.statistics.message_count == summary["outputs_written"]
        # rosbag2's own metadata record, which ros2 bag info/play read from a bare .mcap file.
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert "npts_roll.offline_replay" in meta["rosbag2"]["serialized_metadata"]
    with open_bag(path) as src:  # and the project's own readers take it
        assert src.topic_message_counts()["/patient/accel"] == summary["answered"]


def test_an_interrupted_csv_run_leaves_no_csv_and_exits_130(tmp_path: Path) -> None:
    bag = _bumpy_bag(tmp_path / "bag", seconds=240.0, fs_hz=1000.0)
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "npts_roll.cli.main", "replay", str(bag), "--offline", "--out", str(out),
                             "--no-plot", "--no-predictions", "--csv", "--csv-rate-hz", "full"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    deadline = time.monotonic() + 240
    staged = lambda: [p for p in out.glob(".partial-*/timeseries.csv") if p.stat().st_size > 100_000]  # noqa: E731
    while not staged() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert proc.poll() is None, proc.communicate(timeout=60)  # caught while the CSV is being written
    assert staged(), "timeseries.csv never held 100 kB in its staging in 240 s"  # the stage, not assumed
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert not out.exists()  # the run created it: neither the CSV nor anything else is left


def test_shock_settings_come_from_the_command_line(tmp_path: Path) -> None:
    bag = _bumpy_bag(tmp_path / "bag", seconds=60.0)
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "npts_roll.cli.main", "replay", str(bag), "--offline", "--out", str(out),
                           "--no-plot", "--no-predictions", "--shock-max-events", "2", "--shock-threshold", "4"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    shocks = json.loads((out / "summary.json").read_text())["shock_events"]["patient_vertical"]
    assert shocks["threshold_m_s2"] == 4.0 and shocks["max_events"] == 2
    assert len(shocks["events"]) == 2 and shocks["not_listed"] == shocks["count"] - 2 >= 1
    assert [e["time_from_start_s"] for e in shocks["events"]] == sorted(e["time_from_start_s"] for e in shocks["events"])
    assert not (out / "timeseries.csv").exists()  # only with --csv
    bad = subprocess.run([sys.executable, "-m", "npts_roll.cli.main", "replay", str(bag), "--offline", "--out",
                          str(tmp_path / "o2"), "--csv-rate-hz", "0"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--csv-rate-hz" in bad.stderr
    assert ShockSettings().threshold_m_s2 == 5.0


def test_a_disk_that_fills_while_the_csv_is_written_is_exit_2_one_line_and_nothing_left(tmp_path: Path) -> None:
    import shutil

    bag = _bumpy_bag(tmp_path / "bag", seconds=120.0, fs_hz=1000.0)  # every row: about 25 MB of CSV
    mnt = tmp_path / "full"
    mnt.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command on this machine")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip() or done.returncode})")
    try:
        proc = subprocess.run([sys.executable, "-m", "npts_roll.cli.main", "replay", str(bag), "--offline", "--out",
                               str(mnt / "o"), "--no-plot", "--no-predictions", "--csv", "--csv-rate-hz", "full"],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "No space left on device" in lines[0] and str(mnt / "o") in lines[0], proc.stderr
        assert ".partial-" not in lines[0]
        assert list(mnt.iterdir()) == []
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


def test_a_campaign_task_takes_the_replays_shock_and_csv_options(tmp_path: Path) -> None:
    """batch --csv / --shock-*: each recording's task runs the replay with them, and a change of
    them changes the recording's fingerprint (a resumed campaign runs it again)."""
    from npts_roll.batch.task import Job, Recording, fingerprint, run_recording
    from npts_roll.jobs.settings import Settings, flat_values

    bag = _bumpy_bag(tmp_path / "bag", seconds=60.0)
    values = flat_values(Settings.defaults())
    rec = Recording("bumpy", str(bag), {}, values)
    job = Job(write_mcap=False, plot=False, shocks=ShockSettings(threshold_m_s2=4.0, max_events=2),
              timeseries_csv=True, csv_rate_hz=50.0)
    row = run_recording(rec, job, str(tmp_path / "out"))
    assert row["status"] == "ok", row.get("error")
    done = tmp_path / "out" / "bumpy"
    shocks = json.loads((done / "summary.json").read_text())["shock_events"]["patient_vertical"]
    assert shocks["threshold_m_s2"] == 4.0 and shocks["max_events"] == 2 and len(shocks["events"]) == 2
    rows = [line for line in (done / "timeseries.csv").read_text().splitlines() if not line.startswith("#")]
    assert len(rows) - 1 == pytest.approx(60.0 * 50.0, rel=0.01)  # about 50 rows a second, header apart
    assert fingerprint(bag, values, None, job) != fingerprint(bag, values, None, Job(write_mcap=False, plot=False))
    bad = subprocess.run([sys.executable, "-m", "npts_roll.cli.main", "batch", str(bag), "--out", str(tmp_path / "c"),
                          "--csv-rate-hz", "10"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--csv-rate-hz" in bad.stderr and "--csv" in bad.stderr
