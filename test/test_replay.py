from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from npts_roll.bags import open_bag, read_imu, write_bag
from npts_roll.cdr import encode_imu_batch
from npts_roll.makebag import BagSpec, make_bag
from npts_roll.params import RollParams
from npts_roll.pipeline import Pipeline
from npts_roll.replay import offline

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "arterial_small"
SHARED = REPO / "test" / "data" / "rosbag2-interop"


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "npts_roll.cli", *args], capture_output=True, text=True, timeout=300)


def test_offline_replay_of_the_bundled_bag_writes_everything_and_loses_nothing(tmp_path: Path) -> None:
    summary = offline(BUNDLED, tmp_path / "out")
    for name in ("predictions.mcap", "psd.csv", "summary.json", "report.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0, name
    assert summary["messages_read"] == summary["answered"] + sum(summary["rejected"].values())  # type: ignore[union-attr,operator,arg-type]
    assert summary["unaccounted"] == 0
    assert summary["outputs_written"] == 3 * summary["answered"]  # type: ignore[operator]
    # The model's modes show in the spectra: vertical near 8-9 Hz, roll near 4 Hz (docs/model.md).
    peaks = summary["psd_peak_hz"]
    assert 7.5 < peaks["npts_vertical"] < 9.5 and 3.5 < peaks["npts_roll"] < 5.0  # type: ignore[index]
    # The measured channels of the bag (same model, same parameters) peak at the same place.
    assert abs(summary["measured_psd_peak_hz"]["patient_vertical"] - peaks["patient_vertical"]) < 0.6  # type: ignore[index]
    iso = summary["iso2631"]["patient_vertical"]  # type: ignore[index]
    assert iso["a_w_rms_m_s2"] > 0 and iso["vdv_m_s175"] > 0
    # predictions.mcap holds exactly the pipeline's answers.
    with open_bag(tmp_path / "out" / "predictions.mcap") as src:
        counts = src.topic_message_counts()
    assert counts == {"/npts/accel": summary["answered"], "/patient/accel": summary["answered"],
                      "/npts/state": summary["answered"]}
    with open_bag(BUNDLED) as src:
        imu = read_imu(src, "/floor/imu").imu
    _, pred = Pipeline(RollParams()).push_batch(imu.stamp_ns, imu.linear_acceleration, imu.angular_velocity)
    psd = np.loadtxt(tmp_path / "out" / "psd.csv", delimiter=",", skiprows=1)
    assert psd.shape[0] == 513 and np.all(np.isfinite(psd))
    assert len(pred) == summary["answered"]


def test_bad_samples_in_a_bag_are_counted_not_lost(tmp_path: Path) -> None:
    src = tmp_path / "src"
    make_bag(src, BagSpec(duration_s=5.0, imu_rate_hz=500.0, measured=False), RollParams(), command="test")
    with open_bag(src) as s:
        imu = read_imu(s, "/floor/imu").imu
    acc = imu.linear_acceleration.copy()
    acc[100] = np.nan
    acc[200, 2] = 1000.0
    stamps = imu.stamp_ns.copy()
    stamps[301] = stamps[300]
    from dataclasses import replace

    bad = replace(imu, linear_acceleration=acc, stamp_ns=stamps)
    with write_bag(tmp_path / "bad", storage="sqlite3") as sink:
        sink.add_topic("/floor/imu", "sensor_msgs/msg/Imu")
        sink.write_raw_batch("/floor/imu", stamps, encode_imu_batch(bad))
    summary = offline(tmp_path / "bad", tmp_path / "out", plot=False)
    assert summary["rejected"] == {"nonfinite": 1, "saturated": 1, "duplicate": 1, "out_of_order": 0, "bad_stamp": 0}
    assert summary["answered"] == len(imu) - 3


@pytest.mark.parametrize(
    ("make", "fragment"),
    [
        (lambda p: p / "missing", "does not exist"),
        (lambda p: (p / "garbage.mcap").write_bytes(b"not a bag at all" * 10) or p / "garbage.mcap", ""),
    ],
)
def test_unusable_bags_are_one_line_errors(tmp_path: Path, make, fragment: str) -> None:
    out = cli("replay", str(make(tmp_path)), "--offline", "--out", str(tmp_path / "o"))
    assert out.returncode == 2, out.stderr
    assert fragment in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_a_real_rosbag2_bag_without_imu_names_what_it_has(tmp_path: Path) -> None:
    talker = SHARED / "head" / "rosbag2_py" / "test" / "resources" / "mcap" / "talker"
    if not talker.exists():
        pytest.skip(f"rosbag2 interop data not found at {SHARED}")
    out = cli("replay", str(talker), "--offline", "--out", str(tmp_path / "o"))
    assert out.returncode == 2
    assert "/topic" in out.stderr and "Imu" in out.stderr


def test_a_real_empty_rosbag2_bag_is_a_clear_error(tmp_path: Path) -> None:
    empty = SHARED / "head" / "ros2bag" / "test" / "resources" / "empty_bag"
    if not empty.exists():
        pytest.skip(f"rosbag2 interop data not found at {SHARED}")
    import shutil

    copy = tmp_path / "empty_bag"
    shutil.copytree(empty, copy)
    out = cli("replay", str(copy), "--offline", "--out", str(tmp_path / "o"))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "empty" in out.stderr.lower() or "no messages" in out.stderr.lower()


def test_demo_command_line_prints_summary_and_report_path(tmp_path: Path) -> None:
    out = cli("replay", str(BUNDLED), "--offline", "--out", str(tmp_path / "demo"), "--no-plot")
    assert out.returncode == 0, out.stderr
    head = out.stdout[: out.stdout.rindex("}") + 1]
    assert json.loads(head)["answered"] > 0
    assert "report:" in out.stdout


def test_a_negative_stamp_in_a_bag_is_counted_and_the_replay_completes(tmp_path: Path) -> None:
    """5000 messages, one with the sign bit of header.stamp.sec flipped: through the CLI, the run
    completes, counts it as bad_stamp and writes a readable predictions bag of the others."""
    src = tmp_path / "src"
    make_bag(src, BagSpec(duration_s=10.0, imu_rate_hz=500.0, measured=False), RollParams(), command="test")
    with open_bag(src) as s:
        imu = read_imu(s, "/floor/imu").imu
    assert len(imu) == 5000
    stamps = imu.stamp_ns.copy()
    stamps[1234] -= 2**31 * 1_000_000_000  # sec - 2^31: the int32 sign bit flipped
    from dataclasses import replace

    with write_bag(tmp_path / "bad", storage="mcap") as sink:
        sink.add_topic("/floor/imu", "sensor_msgs/msg/Imu")
        sink.write_raw_batch("/floor/imu", imu.stamp_ns, encode_imu_batch(replace(imu, stamp_ns=stamps)))
    out = tmp_path / "out"
    proc = cli("replay", str(tmp_path / "bad"), "--offline", "--out", str(out), "--no-plot")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rejected"]["bad_stamp"] == 1 and summary["answered"] == 4999 and summary["unaccounted"] == 0
    assert 9.9 < summary["record_duration_s"] < 10.0  # the bad stamp is no time: 4999 intervals of 2 ms
    with open_bag(out / "predictions.mcap") as pred:
        assert pred.topic_message_counts() == {"/npts/accel": 4999, "/patient/accel": 4999, "/npts/state": 4999}
