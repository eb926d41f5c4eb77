"""The node's measured transmission, without a node: floor rows and body samples in any interleaving
line up on the floor's stamps, gaps and restarts start the segments afresh, and a known system's
gain and r.m.s. ratio come out."""

from __future__ import annotations

import math

import numpy as np
import pytest

from npts_roll.analysis.cross_spectra import CrossSpectra
from npts_roll.analysis.live_transmission import LiveTransmission
from npts_roll.analysis.spectra import WelchConfig

FS = 200.0
PERIOD_NS = 5_000_000
CONFIG = WelchConfig(fs_hz=FS, nperseg=400, noverlap=200, nfft=400, window="hann", symmetric_window=False)
T0 = 1_000_000_000_000


def _signal(n: int, seed: int = 4) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=n)


def test_a_body_on_the_floors_stamps_gives_the_systems_gain_and_the_offline_spectra() -> None:
    n = 8000
    t = T0 + np.arange(n, dtype=np.int64) * PERIOD_NS
    x = _signal(n)
    tx = LiveTransmission(CONFIG, ["npts"], window_segments=1000, max_delay_ns=100_000_000)
    for i in range(n):  # the body a sample ahead, as a second sensor may be
        tx.push_body("npts", int(t[i]), 0.5 * float(x[i]))
        tx.push_floor(int(t[i]), float(x[i]), False)
    est = tx.estimates()["floor_to_npts_vertical"]
    ref = CrossSpectra(CONFIG, window_segments=1000)
    ref.push(x[:tx.floor_rows], 0.5 * x[:tx.floor_rows])
    expected = ref.estimate()
    assert expected is not None and est.n_segments == expected.n_segments == 1 + (tx.floor_rows - 400) // 200
    np.testing.assert_allclose(est.h1, expected.h1, rtol=1e-12)
    np.testing.assert_allclose(est.gain[1:], 0.5, atol=1e-9)
    assert set(tx.pairs) == {"floor_to_npts_vertical"} and tx.without_body == {"npts": 0}


def test_interleaving_does_not_change_the_estimate_and_interpolation_is_linear() -> None:
    # The body at its own stamps, 0.3 of a period after the floor's; a slow sine (2 Hz) so linear
    # interpolation is near exact; pushed all body first, then all floor, or interleaved.
    n = 6000
    t_floor = T0 + np.arange(n, dtype=np.int64) * PERIOD_NS
    t_body = t_floor + int(0.3 * PERIOD_NS)
    f = lambda ts: np.sin(2 * math.pi * 2.0 * (ts - T0) * 1e-9)  # noqa: E731
    results = []
    for order in ("body first", "interleaved"):
        tx = LiveTransmission(CONFIG, ["patient"], window_segments=8, max_delay_ns=10**12)
        if order == "body first":
            for tb in t_body:
                tx.push_body("patient", int(tb), 2.0 * float(f(tb)))
            for tf in t_floor:
                tx.push_floor(int(tf), float(f(tf)), False)
        else:
            for tb, tf in zip(t_body, t_floor, strict=True):
                tx.push_floor(int(tf), float(f(tf)), False)
                tx.push_body("patient", int(tb), 2.0 * float(f(tb)))
        results.append(tx.estimates()["floor_to_patient_vertical"])
        # The first floor stamp is before the first body sample: no value there; the rest have one.
        assert tx.without_body["patient"] == 1
        assert tx.body_q_max("patient") == pytest.approx(0.7 * 0.3)
        assert tx.body_period_ns("patient") == PERIOD_NS
    a, b = results
    assert a.n_segments == b.n_segments == 8  # the last K only
    np.testing.assert_allclose(a.h1, b.h1, rtol=1e-12, equal_nan=True)
    at2 = int(np.argmin(np.abs(a.freq_hz - 2.0)))
    assert abs(a.h1[at2]) == pytest.approx(2.0, rel=2e-3)


def test_a_body_gap_a_rejected_sample_and_a_floor_restart_start_segments_afresh() -> None:
    n = 6000
    t = T0 + np.arange(n, dtype=np.int64) * PERIOD_NS
    x = _signal(n, seed=9)
    body_ok = np.ones(n, dtype=bool)
    body_ok[2000:2100] = False  # 0.5 s without the body IMU
    tx = LiveTransmission(CONFIG, ["npts"], window_segments=1000, max_delay_ns=50_000_000)
    for i in range(n):
        if body_ok[i]:
            tx.push_body("npts", int(t[i]), 0.5 * float(x[i]))
        if i == 4000:
            tx.push_body("npts", int(t[i]) + 1, None)  # a sample its conditioning did not answer
        tx.push_floor(int(t[i]), float(x[i]), i == 5000)  # the model restarts at floor row 5000
    est = tx.estimates()["floor_to_npts_vertical"]
    # Floor rows released before a body reached them (max_delay 10 rows) have no body value.
    assert tx.without_body["npts"] == 100
    # Runs: [0, 2000), [2100, 4001) (the body sample after the rejected one starts a run, so the
    # floor row between them has no value), [4001, 5000), [5000, n): segments in each.
    runs = [2000, 4000 - 2100, 5000 - 4001, n - 5000]
    assert est.n_segments == sum(1 + (r - 400) // 200 for r in runs if r >= 400)
    np.testing.assert_allclose(est.gain[1:], 0.5, atol=1e-9)


def test_a_repeated_or_late_body_stamp_is_dropped_without_breaking_the_segments() -> None:
    n = 4000
    t = T0 + np.arange(n, dtype=np.int64) * PERIOD_NS
    x = _signal(n, seed=2)
    tx = LiveTransmission(CONFIG, ["npts"], window_segments=1000, max_delay_ns=10**12)
    for i in range(n):
        tx.push_body("npts", int(t[i]), 0.5 * float(x[i]))
        if i % 500 == 499:  # a driver that repeats a stamp now and then, and one from the past
            tx.push_body("npts", int(t[i]), 9.0)
            tx.push_body("npts", int(t[i - 3]), 9.0)
        tx.push_floor(int(t[i]), float(x[i]), False)
    est = tx.estimates()["floor_to_npts_vertical"]
    assert tx.body_dropped("npts") == 2 * (n // 500)
    assert est.n_segments == 1 + (tx.floor_rows - 400) // 200  # one run: nothing broke it
    np.testing.assert_allclose(est.gain[1:], 0.5, atol=1e-9)


def test_only_known_sites_are_measured() -> None:
    with pytest.raises(Exception, match="npts and/or patient"):
        LiveTransmission(CONFIG, ["wheel"], window_segments=4, max_delay_ns=0)
    both = LiveTransmission(CONFIG, ["npts", "patient"], window_segments=4, max_delay_ns=0)
    assert set(both.pairs) == {"floor_to_npts_vertical", "floor_to_patient_vertical", "npts_to_patient_vertical"}


def test_the_topic_names_the_pairs_the_analysis_measures() -> None:
    from npts_roll.analysis.transmission import PAIRS
    from npts_roll.batch.task import TRANSMISSION_PAIRS
    from npts_roll.io import topics

    # As docs/topics.md words them, written out here: the pairs in order, then per pair its figures.
    pairs = ["floor_to_npts_vertical", "floor_to_patient_vertical", "npts_to_patient_vertical"]
    keys = ["peak_hz", "peak_gain", "peak_phase_deg", "coherence_at_peak", "rms_ratio", "model_peak_hz",
            "model_gain_at_peak", "reliable_fraction", "segments_averaged", "band_max_hz"]
    assert list(topics.TRANSMISSION_PAIRS) == pairs
    assert list(PAIRS) == pairs and list(TRANSMISSION_PAIRS) == pairs  # the offline analysis, the campaign table
    assert list(LiveTransmission(CONFIG, ["npts", "patient"], window_segments=4, max_delay_ns=0).pairs) == pairs
    assert list(topics.TRANSMISSION_NAMES) == [f"{pair}.{key}" for pair in pairs for key in keys]
