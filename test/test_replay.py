from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from npts_roll.analysis.iso2631 import magnitude
from npts_roll.core.params import RollParams
from npts_roll.core.pipeline import Pipeline
from npts_roll.io.bags import open_bag, read_imu, write_bag
from npts_roll.io.cdr import encode_imu_batch
from npts_roll.jobs.makebag import BagSpec, make_bag
from npts_roll.jobs.replay import offline

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "arterial_small"
SHARED = REPO / "test" / "data" / "rosbag2-interop"


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "npts_roll.cli.main", *args], capture_output=True, text=True, timeout=300)


def test_offline_replay_of_the_bundled_bag_writes_everything_and_loses_nothing(tmp_path: Path) -> None:
    summary = offline(BUNDLED, tmp_path / "out")
    # The files hold what they claim: summary.json the summary returned, report.png a PNG (its
    # signature, PNG spec 5.2); psd.csv and predictions.mcap are read back below.
    assert json.loads((tmp_path / "out" / "summary.json").read_text()) == json.loads(json.dumps(summary))
    assert (tmp_path / "out" / "report.png").read_bytes()[:8] == PNG_SIGNATURE
    assert summary["messages_read"] == summary["answered"] + sum(summary["rejected"].values())  # type: ignore[union-attr,operator,arg-type]
    assert summary["unaccounted"] == 0
    assert summary["outputs_written"] == 3 * summary["answered"]  # type: ignore[operator]
    # The model's modes show in the spectra: vertical near 8-9 Hz, roll near 4 Hz (docs/model.md).
    peaks = summary["psd_peak_hz"]
    assert 7.5 < peaks["npts_vertical"] < 9.5 and 3.5 < peaks["npts_roll"] < 5.0  # type: ignore[index]
    # The measured channels of the bag (same model, same parameters) peak at the same place.
    assert abs(summary["measured_psd_peak_hz"]["patient_vertical"] - peaks["patient_vertical"]) < 0.6  # type: ignore[index]
    iso = summary["iso2631"]["patient_vertical"]  # type: ignore[index]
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
    # 500 Hz, 60 s: the paper's preset over the whole ISO band, and the r.m.s. of what was predicted.
    welch = summary["welch"]
    assert (welch["nperseg"], welch["noverlap"], welch["nfft"], welch["rule"]) == (1000, 500, 1024, "configured")
    assert summary["band_limit_hz"] == 80.0 and summary["warnings"] == []
    assert summary["floor_vertical_rms_m_s2"] == pytest.approx(float(np.std(pred.floor_vertical_m_s2)), rel=1e-9)
    assert summary["patient_vertical_rms_m_s2"] == pytest.approx(float(np.std(pred.patient_vertical_m_s2)), rel=1e-9)
    # a_w and VDV against the analog Wk applied in the frequency domain (no digital filter, no
    # streaming meter): 1 % for the digital-analog difference and the record's edges.
    weighted = _weighted_by_fft(pred.patient_vertical_m_s2, 500.0, "Wk")
    assert iso["a_w_rms_m_s2"] == pytest.approx(float(np.sqrt(np.mean(weighted**2))), rel=0.01)
    assert iso["vdv_m_s175"] == pytest.approx(float(np.sum(weighted**4) / 500.0) ** 0.25, rel=0.01)


#: The first eight bytes of every PNG file (PNG specification, section 5.2).
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _weighted_by_fft(x: np.ndarray, fs_hz: float, weighting: str) -> np.ndarray:
    """``x`` (mean removed) through the analog ISO 2631-1 weighting H(j 2 pi f), applied to its DFT."""
    from npts_roll.analysis.iso2631 import analog_weighting

    spectrum = np.fft.rfft(x - np.mean(x))
    s = 2j * np.pi * np.fft.rfftfreq(x.size, 1.0 / fs_hz)
    b, a = analog_weighting(weighting)
    return np.fft.irfft(spectrum * np.polyval(b, s) / np.polyval(a, s), x.size)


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
    out = cli("replay", str(talker), "--offline", "--out", str(tmp_path / "o"))
    assert out.returncode == 2
    assert "/topic" in out.stderr and "Imu" in out.stderr


def test_a_real_empty_rosbag2_bag_is_a_clear_error(tmp_path: Path) -> None:
    empty = SHARED / "head" / "ros2bag" / "test" / "resources" / "empty_bag"
    import shutil

    copy = tmp_path / "empty_bag"
    shutil.copytree(empty, copy)
    out = cli("replay", str(copy), "--offline", "--out", str(tmp_path / "o"))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "empty" in out.stderr.lower() or "no messages" in out.stderr.lower()


def _named_paths(stdout: str) -> dict[str, Path]:
    """The final line's ``label: path`` pairs."""
    words = stdout.strip().splitlines()[-1].split()
    return {label.rstrip(":"): Path(path) for label, path in zip(words[::2], words[1::2], strict=True)}


def test_demo_command_line_prints_summary_and_only_the_files_written(tmp_path: Path) -> None:
    out = cli("replay", str(BUNDLED), "--offline", "--out", str(tmp_path / "demo"), "--no-plot")
    assert out.returncode == 0, out.stderr
    head = out.stdout[: out.stdout.rindex("}") + 1]
    with open_bag(BUNDLED) as src:  # the bag's own index: every floor IMU message is a good sample
        assert json.loads(head)["answered"] == src.topic_message_counts()["/floor/imu"] == 30_000  # 500 Hz, 60 s
    # The bundled bag is 500 Hz: the whole ISO band, no band warning; but 60 s is short of the 227 s
    # ISO 2631-1 clause 5.5 asks for a verdict, and that is said.
    assert json.loads(head)["band_limit_hz"] == 80.0
    assert "ISO 2631-1 metrics cover" not in out.stderr
    warned = [line for line in out.stderr.splitlines() if "warning" in line]
    assert len(warned) == 3 and "short record: 60 s" in warned[0] and "caution zone" in warned[1], out.stderr
    # No --patient-kg: the numbers are the manikin's, and that is said too.
    assert warned[2].endswith("warning: patient weight not given: figures for the 2.55 kg manikin"), out.stderr
    named = _named_paths(out.stdout)
    # No report after --no-plot; the bundled bag has body IMUs: their measured transmission.
    assert set(named) == {"summary", "psd", "predictions", "transmission"}
    assert all(p.is_file() for p in named.values())  # predictions.mcap too: one .mcap file
    assert not (tmp_path / "demo" / "report.png").exists()
    out = cli("replay", str(BUNDLED), "--offline", "--out", str(tmp_path / "lean"), "--no-plot", "--no-predictions")
    assert out.returncode == 0, out.stderr
    assert set(_named_paths(out.stdout)) == {"summary", "psd", "transmission"}
    assert sorted(p.name for p in (tmp_path / "lean").iterdir()) == ["psd.csv", "summary.json", "transmission.csv"]


REAL = REPO / "test" / "data" / "real"
BAND_WARNING = "ISO 2631-1 metrics cover"


@pytest.mark.parametrize(("bag", "fs_hz", "extra"), [("test1.bag", 30.0, ("--no-predictions",)), ("test2.bag", 50.0, ())])
def test_real_slow_bags_give_predictions_spectra_to_nyquist_and_band_limited_metrics(
    tmp_path: Path, bag: str, fs_hz: float, extra: tuple[str, ...]
) -> None:
    out_dir = tmp_path / "out"
    out = cli("replay", str(REAL / bag), "--offline", "--out", str(out_dir), *extra)
    assert out.returncode == 0, out.stderr
    assert "Traceback" not in out.stderr
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["answered"] == summary["messages_read"]
    # Husky 30.01 Hz (stamps 33.32 ms apart), Jackal 50 Hz: the rate to 0.1 %.
    assert summary["fs_hz"] == pytest.approx(fs_hz, rel=1e-3)
    # Band limit 0.4 fs (docs/iso2631.md), carried by every metric.
    assert summary["band_limit_hz"] == pytest.approx(0.4 * summary["fs_hz"], rel=1e-12)
    for axis in ("patient_vertical", "patient_lateral"):
        iso = summary["iso2631"][axis]
        assert iso["band_limit_hz"] == summary["band_limit_hz"] and iso["full_band"] is False
        for key in ("a_w_rms_m_s2", "vdv_m_s175", "mtvv_exp_m_s2", "crest_factor"):
            assert np.isfinite(iso[key]), (axis, key)
        # What ISO 2631-1 defines and what must hold for any signal: crest factor = peak / a_w
        # (6.2.1); VDV^4 = integral of a^4 >= (integral of a^2)^2 / T (Cauchy-Schwarz), so
        # VDV >= a_w T^(1/4); a running r.m.s. never exceeds the peak; and by Parseval a_w is at
        # most the weighting's largest gain times the unweighted r.m.s. (2 % for the start-up).
        assert iso["crest_factor"] == pytest.approx(iso["peak_m_s2"] / iso["a_w_rms_m_s2"], rel=1e-12)
        assert iso["vdv_m_s175"] >= iso["a_w_rms_m_s2"] * iso["duration_s"] ** 0.25
        assert iso["mtvv_exp_m_s2"] <= iso["peak_m_s2"]
        gain = float(np.max(magnitude(iso["weighting"], np.geomspace(0.1, 400.0, 20_000))))  # Wk 1.054, Wd 1.013
        assert iso["a_w_rms_m_s2"] <= 1.02 * gain * summary[f"{axis}_rms_m_s2"], (axis, iso, gain)
    # The PSD axis reaches Nyquist, in summary.json and in psd.csv.
    psd = np.loadtxt(out_dir / "psd.csv", delimiter=",", skiprows=1)
    assert summary["psd_max_frequency_hz"] == pytest.approx(summary["fs_hz"] / 2, rel=1e-12)
    assert psd[-1, 0] == pytest.approx(summary["fs_hz"] / 2, rel=1e-7)  # psd.csv keeps 8 digits
    assert np.all(np.isfinite(psd)) and np.all(psd[1:, 1:] > 0.0)
    assert summary["welch"]["rule"] in ("configured", "shortened") and summary["welch"]["reason"]
    # The floor's vertical with the default mounting (FLU, no rotation) is the sensor's z, high-passed
    # at 0.05 Hz: its r.m.s. is the raw z's standard deviation, less the slow part the high-pass
    # removes (a few % here).
    with open_bag(REAL / bag) as src:
        raw_z = read_imu(src, "/imu/data").imu.linear_acceleration[:, 2]
    assert summary["floor_vertical_rms_m_s2"] == pytest.approx(float(np.std(raw_z)), rel=0.06)
    # The band warning, once, on stderr and in summary.json.
    assert out.stderr.count(BAND_WARNING) == 1, out.stderr
    assert sum(BAND_WARNING in w for w in summary["warnings"]) == 1
    assert f"0.5-{summary['band_limit_hz']:.3g} Hz" in out.stderr
    named = _named_paths(out.stdout)
    assert set(named) == {"summary", "psd"} | ({"report"}) | (set() if extra else {"predictions"})
    assert (out_dir / "report.png").read_bytes()[:8] == PNG_SIGNATURE


def _subsampled(tmp_path: Path, step_ms: list[int], n: int, *, duration_s: float) -> Path:
    """A 1 kHz synthetic floor record, kept at the samples ``step_ms`` apart (cycled): real stamps, real data."""
    src = tmp_path / "src"
    make_bag(src, BagSpec(duration_s=duration_s, imu_rate_hz=1000.0, measured=False), RollParams(), command="test")
    with open_bag(src) as s:
        imu = read_imu(s, "/floor/imu").imu
    index = np.concatenate(([0], np.cumsum(np.resize(step_ms, n - 1))))
    index = index[index < len(imu)]
    sub = imu.select(index)
    with write_bag(tmp_path / "slow", storage="sqlite3") as sink:
        sink.add_topic("/floor/imu", "sensor_msgs/msg/Imu")
        sink.write_raw_batch("/floor/imu", sub.stamp_ns, encode_imu_batch(sub))
    return tmp_path / "slow"


def test_a_6_s_record_at_50_hz_still_has_a_psd_up_to_nyquist(tmp_path: Path) -> None:
    bag = _subsampled(tmp_path, [20], 300, duration_s=6.5)
    summary = offline(bag, tmp_path / "out", plot=False, write_mcap=False)
    assert summary["fs_hz"] == pytest.approx(50.0, rel=1e-12)
    welch = summary["welch"]
    # docs/iso2631.md rule: 300 samples give 8 segments of 64 points (0.78 Hz), zero-padded to 256.
    assert (welch["nperseg"], welch["noverlap"], welch["nfft"]) == (64, 32, 256)
    assert welch["segments_averaged"] == 8 and welch["rule"] == "shortened"
    psd = np.loadtxt(tmp_path / "out" / "psd.csv", delimiter=",", skiprows=1)
    assert psd[-1, 0] == 25.0 and psd.shape[0] == 129


def test_jittered_stamps_around_40_hz_give_the_true_rate(tmp_path: Path) -> None:
    # Samples 22, 22, 22, 34 ms apart: 40 Hz on average, 45.5 Hz by the median interval.
    bag = _subsampled(tmp_path, [22, 22, 22, 34], 801, duration_s=21.0)
    summary = offline(bag, tmp_path / "out", plot=False, write_mcap=False)
    assert summary["fs_hz"] == pytest.approx(40.0, rel=1e-9)
    assert summary["rate"]["median_rate_hz"] == pytest.approx(1000.0 / 22.0, rel=1e-9)
    assert summary["band_limit_hz"] == pytest.approx(16.0, rel=1e-9)
    assert summary["psd_max_frequency_hz"] == pytest.approx(20.0, rel=1e-9)


def test_resample_puts_a_slow_real_bag_on_a_uniform_grid_without_widening_the_band(tmp_path: Path) -> None:
    out = cli("replay", str(REAL / "test2.bag"), "--offline", "--out", str(tmp_path / "r"), "--no-plot",
              "--no-predictions", "--resample", "200")
    assert out.returncode == 0, out.stderr
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    info = summary["resample"]
    assert (info["input_rate_hz"], info["output_rate_hz"], info["up"], info["down"]) == (50.0, 200.0, 4, 1)
    # 3061 samples over 61.2 s at 50 Hz -> 61.2 s at 200 Hz, both ends included.
    assert info["samples_out"] == 12241 and info["runs"] == 1 and info["gaps"] == 0
    assert summary["samples"] == summary["answered"] == 12241 and summary["unaccounted"] == 0
    assert summary["fs_hz"] == pytest.approx(200.0, rel=1e-9)
    assert summary["psd_max_frequency_hz"] == pytest.approx(100.0, rel=1e-9)
    # The sensor measured up to 25 Hz: the metrics still cover 0.5-20 Hz, and say so once.
    assert summary["band_limit_hz"] == pytest.approx(20.0, rel=1e-9)
    assert out.stderr.count(BAND_WARNING) == 1
    assert summary["iso2631"]["patient_vertical"]["band_limit_hz"] == pytest.approx(20.0, rel=1e-9)


def test_resample_rejects_a_bad_rate_in_one_line(tmp_path: Path) -> None:
    out = cli("replay", str(REAL / "test2.bag"), "--offline", "--out", str(tmp_path / "r"), "--resample", "-5")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "--resample" in out.stderr


def test_below_20_hz_there_are_predictions_and_spectra_but_no_metrics(tmp_path: Path) -> None:
    bag = _subsampled(tmp_path, [100], 300, duration_s=31.0)  # 10 Hz, 30 s
    out = cli("replay", str(bag), "--offline", "--out", str(tmp_path / "out"), "--no-predictions")
    assert out.returncode == 0, out.stderr
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["answered"] == 300 and summary["fs_hz"] == pytest.approx(10.0, rel=1e-12)
    assert summary["iso2631"] == {"patient_vertical": None, "patient_lateral": None}
    assert summary["band_limit_hz"] is None
    assert summary["psd_max_frequency_hz"] == pytest.approx(5.0, rel=1e-12)
    assert out.stderr.count("no ISO 2631-1 metrics") == 1 and "Traceback" not in out.stderr
    assert (tmp_path / "out" / "report.png").read_bytes()[:8] == PNG_SIGNATURE


def test_progress_shows_on_a_terminal_and_stays_quiet_in_a_pipe(tmp_path: Path) -> None:
    import os
    import pty

    master, slave = pty.openpty()
    try:
        proc = subprocess.run([sys.executable, "-m", "npts_roll.cli.main", "replay", str(BUNDLED), "--offline", "--out",
                               str(tmp_path / "tty"), "--no-plot", "--no-predictions"],
                              stdout=subprocess.PIPE, stderr=slave, text=True, timeout=300)
        os.close(slave)
        chunks = []
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO once the pty is drained and closed
                break
            if not data:
                break
            chunks.append(data)
    finally:
        os.close(master)
    assert proc.returncode == 0
    tty_err = b"".join(chunks).decode()
    assert "running the model on 30000 samples" in tty_err and "analysing 30000 predictions" in tty_err
    assert tty_err.rstrip().endswith("done")
    # The same run into a pipe (a test, a log): a short run prints nothing at all.
    piped = cli("replay", str(BUNDLED), "--offline", "--out", str(tmp_path / "pipe"), "--no-plot", "--no-predictions")
    # (Only the record's caveats: 60 s is too short for an ISO 2631-1 verdict.)
    assert piped.returncode == 0 and all("warning: " in line for line in piped.stderr.splitlines()), piped.stderr
    assert "[" not in piped.stderr  # no progress line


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


@pytest.mark.parametrize("option", [["--resample", "100"], ["--out", "DIR"], ["--no-plot"], ["--no-predictions"],
                                    ["--sample-rate", "50"], ["--accel-unit", "g"], ["--gyro-unit", "deg/s"]])
def test_offline_only_options_are_refused_live_in_one_line(option: list[str], tmp_path: Path) -> None:
    """Played live, these would be ignored without a word: the run would not be the one asked for."""
    args = [str(tmp_path / "o") if a == "DIR" else a for a in option]
    out = cli("replay", str(BUNDLED), *args)
    assert out.returncode == 2
    assert out.stderr.splitlines() == [
        f"npts-roll replay: error: {option[0]} applies with --offline only; add --offline, or leave it out to play "
        "the bag live"]
    assert not (tmp_path / "o").exists()
