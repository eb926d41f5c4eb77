"""The offline replay's measured transmission (jobs/transmission.py): H1 and coherence of a make-bag
recording's body IMUs against the model's transmissibility, and "not measured" without body IMUs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from npts_roll.analysis.spectra import WelchConfig
from npts_roll.batch.task import summary_columns, transmission_columns
from npts_roll.core import model
from npts_roll.core.params import RollParams
from npts_roll.io.spill import Spill
from npts_roll.jobs import transmission as tj
from npts_roll.jobs.makebag import BagSpec, make_bag
from npts_roll.jobs.replay import offline
from npts_roll.jobs.replay_stream import BODY_DTYPE

FS_HZ = 200.0


@pytest.fixture(scope="module")
def measured_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    src = tmp_path_factory.mktemp("h1") / "src"
    # The bag's NPTS and patient IMUs are the model's own response (default parameters) plus
    # sensor noise: the measured transmission must find the model's resonance.
    make_bag(src, BagSpec(duration_s=60.0, imu_rate_hz=FS_HZ, measured=True, seed=4), RollParams(), command="test")
    return src


def test_measured_h1_finds_the_models_resonance(measured_bag: Path, tmp_path: Path) -> None:
    s = offline(measured_bag, tmp_path / "out", plot=True, chunk_samples=3_001)
    t = s["transmission"]
    assert t["status"] == "measured"
    assert t["bodies"] == ["/npts/imu", "/patient/imu"]
    assert set(t["pairs"]) == set(tj.PAIRS)
    res = t["resolution_hz"]
    # The model's peak, by hand from the linearized model on a fine grid (not the replay's bins).
    f = np.arange(2.0, 20.0, 0.01)
    h = model.transmissibility(RollParams(), f)
    for pair, key in (("floor_to_npts_vertical", "npts_vertical"), ("floor_to_patient_vertical", "patient_vertical")):
        p = t["pairs"][pair]
        f_model = float(f[np.argmax(h[key])])
        assert abs(p["model_peak_hz"] - f_model) <= res
        assert abs(p["peak_hz"] - f_model) <= 2 * res, (pair, p)
        # Gain at the peak within 15 %: 14 segments at coherence ~0.9 (random error ~5 %, Bendat and
        # Piersol Eq. 9.90) and the Hamming window's smoothing of a resonance a few bins wide.
        assert p["peak_gain"] == pytest.approx(float(h[key].max()), rel=0.15)
        assert p["coherence_at_peak"] >= tj.COHERENCE_RELIABLE
        # Base excitation through a spring and damper: the output lags at resonance (0..-180 deg).
        assert -180.0 < p["peak_phase_deg"] < -20.0
    assert set(s["files"]) >= {"transmission.csv", "transmission.png"}
    assert (tmp_path / "out" / "transmission.png").stat().st_size > 10_000
    csv = tj.read_csv(tmp_path / "out" / "transmission.csv")
    gain, phase, coh, model_gain = tj.csv_columns("floor_to_npts_vertical")
    fr = csv["frequency_hz"]
    # Conventions by hand: below the resonance the NPTS moves with the floor, gain 1, in phase
    # (both verticals up); far above it the NPTS is isolated (gain < 1).
    low = (fr >= 1.0) & (fr <= 2.0)
    assert np.all(np.abs(csv[gain][low] - 1.0) < 0.1)
    assert np.all(np.abs(csv[phase][low]) < 10.0)
    assert np.all(csv[model_gain][low] == pytest.approx(1.0, abs=0.1))
    assert np.nanmax(csv[coh]) <= 1.0
    # summary.json's unreliable ranges are the CSV's in-band bins with coherence below the threshold.
    lo, hi = t["band_hz"]
    band = (fr >= lo) & (fr <= hi)
    p = t["pairs"]["floor_to_npts_vertical"]
    listed = np.zeros(fr.size, dtype=bool)
    half = res / 4  # the CSV's frequencies are rounded to 8 digits
    for a, b in p["unreliable_hz"]:
        listed |= (fr >= a - half) & (fr <= b + half)
    assert p["unreliable_ranges_not_listed"] == 0
    assert np.array_equal(listed, band & (np.nan_to_num(csv[coh]) < tj.COHERENCE_RELIABLE))
    # The file on disk says the same as the returned summary.
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["transmission"] == json.loads(json.dumps(t))
    # campaign.csv's columns of this recording carry the same peaks.
    cols = summary_columns(s, tmp_path / "out" / "psd.csv")
    assert cols["transmission"] == "measured"
    assert set(cols) >= set(transmission_columns(None))
    for pair in tj.PAIRS:
        for key in ("peak_hz", "peak_gain", "coherence_at_peak", "model_peak_hz"):
            assert cols[f"transmission_{pair}_{key}"] == t["pairs"][pair][key]


def test_the_pieces_do_not_change_the_transmission(measured_bag: Path, tmp_path: Path) -> None:
    a = offline(measured_bag, tmp_path / "a", plot=False, write_mcap=False, chunk_samples=1_777)
    b = offline(measured_bag, tmp_path / "b", plot=False, write_mcap=False, chunk_samples=1 << 17)
    ta, tb = a["transmission"]["pairs"], b["transmission"]["pairs"]  # type: ignore[index]
    for pair in tj.PAIRS:
        for key in ("peak_hz", "peak_gain", "coherence_at_peak", "segments_averaged"):
            assert ta[pair][key] == pytest.approx(tb[pair][key], rel=1e-9), (pair, key)
    ca, cb = tj.read_csv(tmp_path / "a" / "transmission.csv"), tj.read_csv(tmp_path / "b" / "transmission.csv")
    for name in ca:
        np.testing.assert_allclose(ca[name], cb[name], rtol=1e-6, atol=1e-9)


def test_a_bag_without_body_imus_says_not_measured(tmp_path: Path) -> None:
    src = tmp_path / "src"
    make_bag(src, BagSpec(duration_s=8.0, imu_rate_hz=FS_HZ, measured=False), RollParams(), command="test")
    s = offline(src, tmp_path / "out", plot=False, write_mcap=False)
    t = s["transmission"]
    assert t["status"] == "not measured"
    assert "no body IMU" in t["note"]
    assert t["pairs"] == {}
    assert "transmission.csv" not in s["files"]
    assert not (tmp_path / "out" / "transmission.csv").exists()
    cols = summary_columns(s, tmp_path / "out" / "psd.csv")
    assert cols["transmission"] == "not measured"
    assert cols["transmission_floor_to_npts_vertical_peak_hz"] is None  # an empty cell, never a zero


def _spills(tmp_path: Path, t: np.ndarray, x: np.ndarray, body_t: np.ndarray, body_z: np.ndarray,
            status: np.ndarray | None = None) -> tuple[Spill, Spill]:
    pred = Spill(tmp_path / "pred.bin", np.dtype([("t", "<i8"), ("status", "<i1"), ("floor_vertical_m_s2", "<f8")]))
    pred.append({"t": t, "status": np.zeros(t.size, dtype=np.int8) if status is None else status,
                 "floor_vertical_m_s2": x})
    body = Spill(tmp_path / "body.bin", BODY_DTYPE)
    acc = np.zeros((body_t.size, 3))
    acc[:, 2] = body_z  # FLU z up: the vertical, up, in SAE body axes is -(-z)
    body.append({"t": body_t, "acc": acc, "gyro": np.zeros((body_t.size, 3))})
    return pred, body


def _conditioning_highpass(a: np.ndarray, t_ns: np.ndarray, fc_hz: float) -> np.ndarray:
    # The floor's bias tracker by hand (core.conditioning.condition_step): b += max(1 - exp(-wc dt),
    # 1/n) (a - b), output a - b, 0 at the start.
    out = np.zeros(a.size)
    b = a[0]
    for i in range(1, a.size):
        g = max(1.0 - math.exp(-2 * math.pi * fc_hz * (t_ns[i] - t_ns[i - 1]) * 1e-9), 1.0 / (i + 1))
        b += g * (a[i] - b)
        out[i] = a[i] - b
    return out


def test_body_gaps_bad_samples_and_late_stamps_start_segments_afresh(tmp_path: Path) -> None:
    # A known system (gain 0.5) measured by a body IMU with a 2 s gap, a NaN
    # sample and a stamp out of order: no segment spans any of them, and H1 is still the system's.
    fs = 200.0
    n = 12_000
    rng = np.random.default_rng(5)
    t = (1_000_000_000_000 + np.arange(n) * 5_000_000).astype(np.int64)
    raw = rng.normal(size=n)
    y = 0.5 * raw + 9.81
    x = _conditioning_highpass(raw, t, 0.05)  # the floor heave as the conditioning gives it
    keep = np.ones(n, dtype=bool)
    keep[4_000:4_400] = False  # 2 s without the body IMU
    body_t, body_z = t[keep].copy(), y[keep].copy()
    body_z[7_000] = np.nan
    body_t[9_000] = body_t[8_990]  # a stamp that goes back: dropped and counted
    pred, body = _spills(tmp_path, t, x, body_t, body_z)
    config = WelchConfig(fs_hz=fs, nperseg=400, noverlap=200, nfft=400, window="hann", symmetric_window=False)
    res = tj.measured_transmission(pred, {"/npts/imu": body}, config, RollParams(), floor_mean_m_s2=float(x.mean()),
                                   floor_measured=True, chunk_samples=997)
    assert res.summary["status"] == "measured"
    assert res.summary["body_samples_out_of_order"] == {"npts": 1}
    assert res.summary["body_samples_nonfinite"] == {"npts": 1}
    # The 400 floor stamps of the gap (and the two by the NaN and the late stamp) have no body value.
    assert res.summary["floor_samples_without_body"] == {"npts": 402}
    est = res.estimates["floor_to_npts_vertical"]
    # Runs of valid floor stamps, each cut into its own segments (none across a break).
    body_idx = np.flatnonzero(keep)
    breaks = sorted({*range(4_000, 4_400), int(body_idx[7_000]), int(body_idx[9_000])})
    runs = np.diff([-1, *breaks, n]) - 1
    expected = sum(1 + (r - 400) // 200 for r in runs if r >= 400)
    assert est.n_segments == expected
    band = (est.freq_hz > 1.0) & (est.freq_hz < 60.0)
    # No noise: the body's high-pass holds its bias across the gap while the floor's tracks on, so
    # the two differ by a slowly decaying bias after it (time constant 3 s): within 1 %.
    np.testing.assert_allclose(est.h1[band], 0.5, atol=5e-3)
    assert np.all(est.coherence[band] > 0.999)
    # The measured r.m.s. ratio of the band is the system's gain too.
    assert res.summary["pairs"]["floor_to_npts_vertical"]["rms_ratio"] == pytest.approx(0.5, abs=5e-3)
    assert "floor_to_patient_vertical" in res.summary["not_measured"]


def test_no_floor_heave_or_too_little_overlap_is_not_measured(tmp_path: Path) -> None:
    t = (np.arange(300) * 5_000_000).astype(np.int64)
    x = np.random.default_rng(1).normal(size=300)
    pred, body = _spills(tmp_path, t, x, t, x)
    config = WelchConfig(fs_hz=200.0, nperseg=400, noverlap=200, nfft=400)
    args = {"floor_mean_m_s2": 0.0, "chunk_samples": 100}
    r = tj.measured_transmission(pred, {"/patient/imu": body}, config, RollParams(), floor_measured=False, **args)
    assert r.summary["status"] == "not measured" and "heave" in r.summary["note"] and not r.measured
    r = tj.measured_transmission(pred, {"/patient/imu": body}, config, RollParams(), floor_measured=True, **args)
    assert r.summary["status"] == "not measured" and "fewer than one segment" in r.summary["note"]


def test_batch_clears_every_file_the_replay_writes() -> None:
    # A changed recording is run again into its directory, which batch clears of the replay's own
    # files first: a file it did not know (transmission.csv) would leave the directory "not empty".
    from npts_roll.batch.task import OWN_FILES
    from npts_roll.jobs.replay_stages import OUTPUTS

    assert set(OUTPUTS) <= OWN_FILES


def _white_gain_one(tmp_path: Path, offset_periods: float) -> tj.TransmissionResult:
    # Floor and body at 200 Hz, true gain 1, the body's stamps offset by a fraction of its period.
    fs, n = 200.0, 16_000
    rng = np.random.default_rng(11)
    t = (1_000_000_000_000 + np.arange(n) * 5_000_000).astype(np.int64)
    raw = rng.normal(size=n)
    x = _conditioning_highpass(raw, t, 0.05)
    # The body's samples are the floor's signal at the body's own stamps (band-limited: an FFT shift).
    spec = np.fft.rfft(raw)
    f = np.fft.rfftfreq(n, 1 / fs)
    y = np.fft.irfft(spec * np.exp(2j * np.pi * f * offset_periods / fs), n)
    body_t = t + round(offset_periods * 5_000_000)
    pred, body = _spills(tmp_path, t, x, body_t, y + 9.81)
    config = WelchConfig(fs_hz=fs, nperseg=400, noverlap=200, nfft=400, window="hann", symmetric_window=False)
    return tj.measured_transmission(pred, {"/npts/imu": body}, config, RollParams(), floor_mean_m_s2=float(x.mean()),
                                    floor_measured=True, chunk_samples=1_009)


def test_interpolated_body_stamps_limit_the_reliable_band(tmp_path: Path) -> None:
    res = _white_gain_one(tmp_path, 0.5)
    s = res.summary
    assert "docs/transmission.md" in s["source"]
    interp = s["interpolation"]["npts"]
    assert interp["mode"] == "interpolated"
    assert interp["worst_fractional_position"] == pytest.approx(0.5, abs=1e-6)
    # cos(pi f / fs) >= 0.98 up to 0.0638 fs.
    assert interp["band_limit_hz"] == pytest.approx(math.acos(0.98) / math.pi * 200.0, rel=1e-3)
    assert interp["max_attenuation_in_band"] <= tj.INTERP_MAX_ATTENUATION + 1e-9
    est = res.estimates["floor_to_npts_vertical"]
    lo, hi = res.pair_band_hz["floor_to_npts_vertical"]
    reliable = (est.freq_hz >= lo) & (est.freq_hz <= hi) & (est.coherence >= tj.COHERENCE_RELIABLE)
    assert np.count_nonzero(reliable) > 10
    assert np.all(est.gain[reliable] >= 0.98)
    # The attenuation is there beyond the limit, with a coherence that would not show it.
    at40 = np.argmin(np.abs(est.freq_hz - 40.0))
    assert est.gain[at40] == pytest.approx(math.cos(math.pi * 40.0 / 200.0), abs=0.02)
    assert est.coherence[at40] > 0.99
    p = s["pairs"]["floor_to_npts_vertical"]
    assert p["peak_hz"] <= hi
    assert p["peak_gain"] >= 0.98


def test_body_on_the_floor_stamps_keeps_the_whole_band(tmp_path: Path) -> None:
    res = _white_gain_one(tmp_path, 0.0)
    interp = res.summary["interpolation"]["npts"]
    assert interp["mode"] == "on floor stamps"
    assert interp["band_limit_hz"] is None
    assert res.pair_band_hz["floor_to_npts_vertical"] == res.band_hz


def test_an_frd_body_imu_on_another_clock_is_read_with_the_runs_settings(tmp_path: Path) -> None:
    # The body IMU reports FRD (z down) and stamps 0.25 s behind the floor's clock; the true gain
    # is 0.5 in phase. Given estimation.npts_imu.sensor_frame and estimation.stamp_offset_s, the
    # H1 is 0.5 at 0 deg; without them it is 180 deg off, and summary.json says what was assumed.
    from npts_roll.core.conditioning import ConditioningConfig

    fs, n = 200.0, 12_000
    rng = np.random.default_rng(3)
    t = (1_000_000_000_000 + np.arange(n) * 5_000_000).astype(np.int64)
    raw = rng.normal(size=n)
    x = _conditioning_highpass(raw, t, 0.05)
    pred, body = _spills(tmp_path, t, x, t - 250_000_000, -(0.5 * raw + 9.81))  # acc z = -up (FRD)
    config = WelchConfig(fs_hz=fs, nperseg=400, noverlap=200, nfft=400, window="hann", symmetric_window=False)
    args = {"floor_mean_m_s2": float(x.mean()), "floor_measured": True, "chunk_samples": 1_013}
    given = tj.measured_transmission(pred, {"/npts/imu": body}, config, RollParams(),
                                     body_conditioning={"npts": ConditioningConfig(sensor_frame="frd")},
                                     stamp_offset_s=0.25, **args)
    est = given.estimates["floor_to_npts_vertical"]
    band = (est.freq_hz >= 1.0) & (est.freq_hz <= 5.0)  # the Hann window leaks the means into bins 0, 1
    np.testing.assert_allclose(est.h1[band], 0.5, atol=1e-6)
    assert np.all(np.abs(est.phase_deg[band]) < 1.0)
    assert given.summary["body_mounting"]["npts"]["sensor_frame"] == "frd"
    assert given.summary["body_stamp_offset_s"] == 0.25
    (tmp_path / "same_clock").mkdir()
    pred, body = _spills(tmp_path / "same_clock", t, x, t, -(0.5 * raw + 9.81))
    assumed = tj.measured_transmission(pred, {"/npts/imu": body}, config, RollParams(), **args)
    est = assumed.estimates["floor_to_npts_vertical"]
    band = (est.freq_hz >= 0.5) & (est.freq_hz <= 5.0)
    assert np.all(np.abs(np.abs(est.phase_deg[band]) - 180.0) < 1.0)
    assert "assumed" in assumed.summary["body_mounting"]["npts"]
    assert "not given" in assumed.summary["body_stamp_offset_s"]


def test_the_body_goes_through_the_floors_high_pass(tmp_path: Path) -> None:
    # The floor heave the replay gives is high-passed at 0.05 Hz by the conditioning; a body moving
    # with the floor (gain 1) must measure gain 1 in phase at the band's low edge (0.5 Hz) too, not
    # the high-pass's 1/H(f) (+0.5 %, -5.7 deg).
    from npts_roll.core.conditioning import ConditioningConfig

    fs, n = 200.0, 60_000
    rng = np.random.default_rng(8)
    t = (1_000_000_000_000 + np.arange(n) * 5_000_000).astype(np.int64)
    raw = np.cumsum(rng.normal(size=n)) * 0.01 + rng.normal(size=n)  # power at low frequencies
    raw -= raw.mean()
    floor = _conditioning_highpass(raw, t, 0.05)
    pred, body = _spills(tmp_path, t, floor, t, raw + 9.81)
    config = WelchConfig(fs_hz=fs, nperseg=2_000, noverlap=1_000, nfft=2_000, window="hann", symmetric_window=False)
    res = tj.measured_transmission(pred, {"/npts/imu": body}, config, RollParams(), floor_mean_m_s2=float(floor.mean()),
                                   floor_measured=True, chunk_samples=4_099,
                                   floor_conditioning=ConditioningConfig(highpass_hz=0.05))
    est = res.estimates["floor_to_npts_vertical"]
    at = (est.freq_hz >= 0.5) & (est.freq_hz <= 2.0)
    np.testing.assert_allclose(est.gain[at], 1.0, atol=2e-3)
    assert np.all(np.abs(est.phase_deg[at]) < 0.5)


def test_a_body_record_long_before_the_floor_does_not_pile_up(tmp_path: Path) -> None:
    # The body IMU records 100 s before the floor starts and through a 50 s floor gap: the reader
    # holds a piece or two of body samples, not the 20 000 before the floor, and the values are
    # the body's at the floor stamps.
    period = 5_000_000
    body_t = (np.arange(60_000) * period).astype(np.int64)
    body_z = np.sin(body_t * 1e-9)
    floor_t = np.concatenate((body_t[20_000:30_000], body_t[40_000:50_000]))
    _, body = _spills(tmp_path, floor_t, np.zeros(floor_t.size), body_t, body_z)
    reader = tj._BodyOnFloor(body, 0.0, float(period), 1_000)
    for lo in range(0, floor_t.size, 1_000):
        v, ok = reader.at(floor_t[lo:lo + 1_000])
        assert ok.all()
        np.testing.assert_allclose(v, body_z[np.searchsorted(body_t, floor_t[lo:lo + 1_000])], atol=1e-12)
    assert reader.held_max <= 2_001


def _resume(pid: int) -> None:
    import contextlib
    import os
    import signal

    with contextlib.suppress(ProcessLookupError):  # killed already
        os.kill(pid, signal.SIGCONT)


def test_the_figure_is_waited_for_however_slow_the_machine(tmp_path: Path) -> None:
    # The drawing process is stopped (a machine too loaded to run it) and resumed later: wait()
    # has no deadline of its own and the figure is there; with a deadline given, it is refused.
    import multiprocessing
    import os
    import signal
    import threading

    res = _white_gain_one(tmp_path, 0.0)
    for name, limit in (("slow.png", None), ("late.png", 0.5)):
        before = set(multiprocessing.active_children())
        wait = tj.plot_aside(tmp_path / name, res, title="t")
        (child,) = set(multiprocessing.active_children()) - before
        assert child.pid is not None
        os.kill(child.pid, signal.SIGSTOP)
        timer = threading.Timer(1.5, _resume, (child.pid,))
        timer.start()
        try:
            if limit is None:
                import inspect

                assert inspect.signature(wait).parameters["timeout_s"].default is None  # no fixed limit
                wait()
                assert (tmp_path / name).stat().st_size > 10_000
            else:
                with pytest.raises(RuntimeError, match="not drawn within"):
                    wait(limit)
        finally:
            timer.join(timeout=10)
