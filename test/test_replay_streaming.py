"""The offline replay in pieces: the same numbers as the whole record at once, bounded memory, its guarantees kept.

The reference here is computed in the test from the whole record with the batch functions
(:func:`~npts_roll.analysis.spectra.welch`, :class:`~npts_roll.analysis.monitoring.Exposure` fed
once, :func:`~npts_roll.core.rate.estimate_rate_hz`, ``np.std``), as the replay did before it ran
in pieces; the replay runs with a small ``chunk_samples`` so that a short record spans many pieces.
Tolerances: 1e-9 relative, the rounding of sums taken in another order over some 1e5 samples
(eps * sqrt(n) ~ 1e-13, with margin); stamps, counts and messages must be identical.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from npts_roll.analysis.monitoring import Exposure, prediction_spectra
from npts_roll.analysis.spectra import adapt_welch
from npts_roll.core.rate import estimate_rate_hz, estimate_rate_hz_chunked
from npts_roll.io.bags import iter_raw, open_bag, read_imu, write_bag
from npts_roll.io.cdr import ImuBatch, encode_imu_batch
from npts_roll.jobs.replay import offline, read_psd_csv
from npts_roll.jobs.settings import Settings, load_settings

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "bags" / "arterial_small"
RTOL = 1e-9


def _floor_bag(path: Path, *, seconds: float, fs_hz: float = 500.0, bodies: bool = False, seed: int = 3) -> Path:
    """A floor IMU (gravity, broadband heave and roll, a few bumps) and optionally NPTS and patient IMUs."""
    rng = np.random.default_rng(seed)
    n = round(seconds * fs_hz)
    t = np.arange(n) / fs_hz
    stamps = (1_700_000_000_000_000_000 + np.round(t * 1e9)).astype(np.int64)
    acc = np.column_stack([0.3 * rng.standard_normal(n), 0.4 * rng.standard_normal(n),
                           9.81 + 1.2 * rng.standard_normal(n) + 2.0 * np.sin(2 * np.pi * 0.05 * t)])
    gyro = 0.05 * rng.standard_normal((n, 3))
    topics = {"/floor/imu": (acc, gyro)}
    if bodies:
        topics["/npts/imu"] = (acc + 0.2 * rng.standard_normal((n, 3)), gyro * 1.5)
        topics["/patient/imu"] = (acc + 0.3 * rng.standard_normal((n, 3)), gyro * 1.2)
    with write_bag(path, storage="mcap") as sink:
        for topic, (a, g) in topics.items():
            sink.add_topic(topic, "sensor_msgs/msg/Imu")
            batch = ImuBatch(stamp_ns=stamps, orientation=np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)),
                             orientation_cov=np.zeros((n, 9)), angular_velocity=g, angular_velocity_cov=np.zeros((n, 9)),
                             linear_acceleration=a, linear_acceleration_cov=np.zeros((n, 9)), frame_id="imu")
            sink.write_raw_batch(topic, stamps, encode_imu_batch(batch))
    return path


def _messages(bag: Path) -> dict[str, list[tuple[int, bytes]]]:
    out: dict[str, list[tuple[int, bytes]]] = {}
    with open_bag(bag) as src:
        for m in iter_raw(src):
            out.setdefault(m.topic, []).append((m.log_time_ns, bytes(m.rawdata)))
    return out


def _assert_numbers_equal(a: object, b: object, where: str = "") -> None:
    """Every number equal to RTOL, everything else identical (wall times left out)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            if k not in ("wall_s", "real_time_factor"):
                _assert_numbers_equal(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_numbers_equal(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and not isinstance(b, bool):
        # A unit vector's components (gravity's direction) are summed in another order in pieces: a
        # component that is zero in exact arithmetic differs at the rounding of its norm of 1.
        unit = where.startswith("/gravity_check/up_")
        assert b == pytest.approx(a, rel=RTOL, abs=1e-12 if unit else 1e-300), where
    else:
        assert a == b, where


def _run(bag: Path, out: Path, **kw: object) -> dict[str, object]:
    offline(bag, out, progress=False, **kw)  # type: ignore[arg-type]
    return json.loads((out / "summary.json").read_text())


def test_the_bundled_bag_in_many_pieces_equals_it_in_one(tmp_path: Path) -> None:
    # 30000 samples: one piece at the default size, 38 pieces of 797 (a prime, so the seams fall
    # anywhere in a Welch segment, an ISO window and an mcap chunk).
    whole = _run(BUNDLED, tmp_path / "whole", plot=False)
    pieces = _run(BUNDLED, tmp_path / "pieces", plot=False, chunk_samples=797)
    _assert_numbers_equal(whole, pieces)
    a, b = read_psd_csv(tmp_path / "whole" / "psd.csv"), read_psd_csv(tmp_path / "pieces" / "psd.csv")
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-7)  # psd.csv keeps 8 digits
    assert _messages(tmp_path / "whole" / "predictions.mcap") == _messages(tmp_path / "pieces" / "predictions.mcap")

    # And both are what the whole record gives through the batch functions.
    with open_bag(BUNDLED) as src:
        imu = read_imu(src).imu
    settings = Settings.defaults()
    _, pred = settings.make_pipeline().push_batch(imu.stamp_ns, imu.linear_acceleration, imu.angular_velocity,
                                                   imu.orientation)
    rate = estimate_rate_hz(pred.stamp_ns)
    assert pieces["rate"] == rate.as_dict() and pieces["fs_hz"] == rate.rate_hz  # exact: integer sums
    config = adapt_welch(settings.welch_at(rate.rate_hz), len(pred)).config
    spectra = prediction_spectra(pred, config)
    for key, s in spectra.items():
        assert pieces["psd_peak_hz"][key] == s.peak_hz()  # type: ignore[index]
    exposure = Exposure(rate.rate_hz)
    exposure.push(pred)
    ref = exposure.metrics()["patient_vertical"]
    assert ref is not None
    got = pieces["iso2631"]["patient_vertical"]  # type: ignore[index]
    for field in ("a_w_rms_m_s2", "vdv_m_s175", "mtvv_linear_m_s2", "mtvv_exp_m_s2", "peak_m_s2"):
        assert got[field] == pytest.approx(getattr(ref, field), rel=RTOL), field
    assert pieces["patient_vertical_rms_m_s2"] == pytest.approx(float(np.std(pred.patient_vertical_m_s2)), rel=RTOL)
    assert pieces["record_duration_s"] == (pred.stamp_ns.max() - pred.stamp_ns.min()) * 1e-9


def test_a_record_with_body_imus_over_many_pieces_equals_the_batch_result(tmp_path: Path) -> None:
    bag = _floor_bag(tmp_path / "bag", seconds=40.0, bodies=True)
    whole = _run(bag, tmp_path / "whole", plot=False)
    pieces = _run(bag, tmp_path / "pieces", plot=False, chunk_samples=1009)
    _assert_numbers_equal(whole, pieces)
    assert set(whole["measured_psd_peak_hz"]) == {"npts_vertical", "npts_roll", "patient_vertical"}  # type: ignore[arg-type]
    a, b = read_psd_csv(tmp_path / "whole" / "psd.csv"), read_psd_csv(tmp_path / "pieces" / "psd.csv")
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-7)
    assert _messages(tmp_path / "whole" / "predictions.mcap") == _messages(tmp_path / "pieces" / "predictions.mcap")
    # level: auto levels from the whole record before the first piece, not part-way like a live stream.
    params = tmp_path / "level.yaml"
    params.write_text("roll_node:\n  ros__parameters:\n    conditioning.level: auto\n")
    settings = load_settings(params, overrides={"conditioning.mount_roll_rad": 0.05})
    lw = _run(bag, tmp_path / "lw", plot=False, settings=settings)
    lp = _run(bag, tmp_path / "lp", plot=False, settings=settings, chunk_samples=1009)
    assert str(lw["gravity_check"]["level_note"]).startswith("levelled")  # type: ignore[index]
    _assert_numbers_equal(lw, lp)


def test_the_chunked_rate_is_the_whole_record_rate_for_jitter_gaps_duplicates_and_resets() -> None:
    rng = np.random.default_rng(7)
    d = rng.integers(18_000_000, 30_000_000, 20_001)  # host-stamped 40 Hz: every interval distinct
    d[100] = 0  # a duplicate
    d[5000] = -3_000_000_000  # a reset
    d[9000] = 2_000_000_000  # a gap
    stamps = 1_000_000_000_000 + np.cumsum(d)
    whole = estimate_rate_hz(stamps)
    for size in (1, 7, 4096, 50_000):
        got = estimate_rate_hz_chunked(lambda size=size: (stamps[i : i + size] for i in range(0, stamps.size, size)))
        assert (got.rate_hz, got.median_rate_hz, got.n_intervals, got.n_duplicates, got.n_resets, got.n_gaps) == (
            whole.rate_hz, whole.median_rate_hz, whole.n_intervals, whole.n_duplicates, whole.n_resets, whole.n_gaps)
        assert got.jitter_s == pytest.approx(whole.jitter_s, rel=RTOL)


def _peak_traced_bytes(bag: Path, out: Path) -> int:
    tracemalloc.start()
    try:
        offline(bag, out, plot=False, progress=False, chunk_samples=4096)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_memory_does_not_grow_with_the_record(tmp_path: Path) -> None:
    # numpy reports its buffers to tracemalloc, so the traced peak is what the replay holds at
    # once. Four times the record must not need much more: a replay that kept every sample would
    # hold some 4 x 120 bytes x 100000 more (48 MB) for the long one.
    short = _floor_bag(tmp_path / "short", seconds=50.0, bodies=True)
    long = _floor_bag(tmp_path / "long", seconds=200.0, bodies=True)
    _peak_traced_bytes(short, tmp_path / "warm")  # compile and import outside the measurement
    peak_short = _peak_traced_bytes(short, tmp_path / "s")
    peak_long = _peak_traced_bytes(long, tmp_path / "l")
    assert peak_long < 1.3 * peak_short + 2_000_000, (peak_short, peak_long)
    assert peak_long < 40_000_000, peak_long


# --- interrupts and output faults in the middle of a long run -----------------------------------


def _spawn(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "npts_roll.cli.main", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def _scratch_dirs(pid: int) -> list[Path]:
    return list(Path(tempfile.gettempdir()).glob(f"npts-roll-replay-{pid}-*"))


def _bag_size_in_staging(out: Path) -> int:
    # predictions.mcap is written in predictions.mcap.writing/ and becomes one file when complete.
    return sum(p.stat().st_size for p in out.glob(".partial-*/predictions.mcap*/**/*.mcap") if p.is_file())


@pytest.mark.parametrize(("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_while_predictions_are_being_written_leaves_nothing(
    tmp_path: Path, sig: signal.Signals, status: int
) -> None:
    bag = _floor_bag(tmp_path / "bag", seconds=240.0, fs_hz=1000.0)
    out = tmp_path / "out"
    proc = _spawn("replay", str(bag), "--offline", "--out", str(out), "--no-plot")
    deadline = time.monotonic() + 120
    # Mid-run: predictions.mcap has pieces in it already, and the scratch files exist.
    while _bag_size_in_staging(out) < 2_000_000 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    # The stage is checked, not assumed: a replay that has not reached its predictions by the
    # deadline (or has finished them) would make this a test of another moment.
    staged = _bag_size_in_staging(out)
    assert proc.poll() is None, proc.communicate(timeout=60)
    assert staged >= 2_000_000, f"predictions.mcap held only {staged} bytes in its staging after 120 s"
    assert list(out.glob(".partial-*/predictions.mcap.writing")), "predictions.mcap is no longer being written"
    assert _scratch_dirs(proc.pid)
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise
    assert proc.returncode == status, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()  # it created out: nothing of it is left
    assert not _scratch_dirs(proc.pid)


@contextlib.contextmanager
def _tmpfs(path: Path, options: str) -> Iterator[Path]:
    path.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command on this machine")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip() or done.returncode})")
    try:
        yield path
    finally:
        subprocess.run(["umount", str(path)], check=True)


def test_a_filesystem_that_fills_part_way_through_predictions_is_one_line_and_leaves_nothing(tmp_path: Path) -> None:
    bag = _floor_bag(tmp_path / "bag", seconds=120.0, fs_hz=1000.0)  # predictions.mcap about 50 MB
    with _tmpfs(tmp_path / "full", "size=8m") as mnt:
        proc = _spawn("replay", str(bag), "--offline", "--out", str(mnt / "o"))
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 2, err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "No space left on device" in lines[0] and str(mnt / "o") in lines[0], err
        assert ".partial-" not in lines[0]
        assert list(mnt.iterdir()) == []
        assert not _scratch_dirs(proc.pid)


# --- start-up: the replay's own filters and windows, without scipy.signal ----------------------


def test_the_compiled_filters_and_windows_are_scipys_to_the_bit() -> None:
    from scipy import signal

    from npts_roll.analysis import iso2631
    from npts_roll.analysis.spectra import get_window

    for name in ("hamming", "hann"):
        for n in (2, 3, 256, 1000, 1001):
            for symmetric in (True, False):
                assert np.array_equal(get_window(name, n, symmetric=symmetric),
                                      signal.get_window(name, n, fftbins=not symmetric)), (name, n, symmetric)
    x = np.random.default_rng(5).standard_normal(5000)
    for weighting in ("Wk", "Wd", "Wj"):
        for fs_hz in (1000.0, 400.0, 200.0, 50.0):
            sos = iso2631.design_sos(weighting, fs_hz)
            zi = np.zeros((sos.shape[0], 2))
            ref, ref_zi = signal.sosfilt(sos, x, zi=zi.copy())
            got_zi = zi.copy()
            assert np.array_equal(iso2631._sosfilt(sos, x.copy(), got_zi), ref) and np.array_equal(got_zi, ref_zi)
            p = iso2631.weighting_params(weighting)
            section = iso2631._highpass(iso2631._prewarp(p.f1_hz, fs_hz), p.q1)
            b, a = signal.bilinear(section[0], section[1], fs=fs_hz)
            assert np.array_equal(iso2631._bilinear_biquad(section, fs_hz), np.concatenate((b / a[0], a / a[0])))
    alpha = float(np.exp(-1.0 / 1000.0))
    ref, ref_zi = signal.lfilter([1.0 - alpha], [1.0, -alpha], x * x, zi=np.zeros(1))
    zi = np.zeros(1)
    assert np.array_equal(iso2631._first_order(1.0 - alpha, -alpha, x * x, zi), ref) and np.array_equal(zi, ref_zi)


def test_an_offline_replay_does_not_import_scipy_signal_or_matplotlib(tmp_path: Path) -> None:
    # scipy.signal imports scipy.stats, optimize and interpolate: most of a short replay's start-up.
    code = (f"import sys; from npts_roll.jobs.replay import offline; "
            f"offline({str(BUNDLED)!r}, {str(tmp_path / 'o')!r}, plot=False, progress=False); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'matplotlib' or m.startswith('scipy.signal') "
            "or m.startswith('scipy.optimize') or m.startswith('npts_roll.analysis.identify')))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", done.stdout


# --- reading in pieces: the same messages as reading a topic whole ---------------------------------


def _imu_bag(path: Path, **kw: object) -> Path:
    rng = np.random.default_rng(11)
    n = 3000
    stamps = (1_000_000_000 + np.arange(n) * 2_000_000).astype(np.int64)
    batch = ImuBatch(stamp_ns=stamps, orientation=np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)),
                     orientation_cov=np.zeros((n, 9)), angular_velocity=rng.standard_normal((n, 3)),
                     angular_velocity_cov=np.zeros((n, 9)), linear_acceleration=rng.standard_normal((n, 3)),
                     linear_acceleration_cov=np.zeros((n, 9)), frame_id="imu")
    raws = encode_imu_batch(batch)
    with write_bag(path, **kw) as sink:  # type: ignore[arg-type]
        for topic in ("/floor/imu", "/npts/imu"):
            sink.add_topic(topic, "sensor_msgs/msg/Imu")
        # Interleaved as a recorder writes them, with one message out of log-time order.
        times = stamps.copy()
        times[100], times[101] = times[101], times[100]
        for i in range(0, n, 250):
            sink.write_raw_batch("/floor/imu", times[i:i + 250], raws[i:i + 250])
            sink.write_raw_batch("/npts/imu", times[i:i + 250], raws[i:i + 250])
    return path


@pytest.mark.parametrize("kw", [{"storage": "mcap"}, {"storage": "sqlite3"}, {"storage": "mcap", "compression": "chunk"},
                                {"storage": "mcap", "compression": "message"},
                                {"storage": "mcap", "max_file_size_bytes": 200_000}],
                         ids=["mcap", "sqlite3", "mcap-zstd-chunks", "message-compressed", "split"])
def test_reading_in_pieces_gives_the_messages_of_reading_whole(tmp_path: Path, kw: dict[str, object]) -> None:
    from npts_roll.io.bags import resolve_imu_path
    from npts_roll.io.imu_stream import iter_imu_chunks

    bag = _imu_bag(tmp_path / "bag", **kw)
    with open_bag(bag) as src:
        whole = {t: read_imu(src, t) for t in ("/floor/imu", "/npts/imu")}
        paths = [resolve_imu_path(src, t) for t in ("/floor/imu", "/npts/imu")]
        pieces: dict[str, list[ImuBatch]] = {}
        n_read = dict.fromkeys(whole, 0)
        for chunk in iter_imu_chunks(src, paths, chunk_messages=333):
            pieces.setdefault(chunk.topic, []).append(chunk.imu)
            n_read[chunk.topic] += chunk.n_read
    for topic, read in whole.items():
        assert n_read[topic] == read.n_read == 3000
        got = pieces[topic]
        for field in ("stamp_ns", "linear_acceleration", "angular_velocity", "orientation"):
            assert np.array_equal(np.concatenate([getattr(b, field) for b in got]), getattr(read.imu, field)), field


def test_the_real_ros1_bags_read_in_pieces_as_whole() -> None:
    from npts_roll.io.bags import find_imu_topic, resolve_imu_path
    from npts_roll.io.imu_stream import iter_imu_chunks

    for name in ("test1.bag", "test2.bag"):
        with open_bag(REPO / "test" / "data" / "real" / name) as src:
            topic = find_imu_topic(src)
            read = read_imu(src, topic)
            got = [c for c in iter_imu_chunks(src, [resolve_imu_path(src, topic)], chunk_messages=97)]
        assert sum(c.n_read for c in got) == read.n_read
        assert np.array_equal(np.concatenate([c.imu.stamp_ns for c in got]), read.imu.stamp_ns)
        assert np.array_equal(np.concatenate([c.imu.linear_acceleration for c in got]), read.imu.linear_acceleration)
