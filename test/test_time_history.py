"""The time history's parts: the envelope (bounded, exact per bin), the shock detector, the running values."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from npts_roll.analysis.iso2631 import ExposureMeter
from npts_roll.analysis.time_history import Envelope, RunningMeter, ShockDetector, ShockSettings
from npts_roll.core.errors import ParameterError

T0_NS = 1_700_000_000_000_000_000


def _feed(env: Envelope, t: np.ndarray, x: np.ndarray, piece: int) -> None:
    for i in range(0, t.size, piece):
        env.push(t[i:i + piece], {"x": x[i:i + piece]})


@pytest.mark.parametrize("seconds", [5.0, 50.0, 5000.0])
def test_the_envelope_has_one_size_for_any_length_and_the_exact_min_max_in_each_bin(seconds: float) -> None:
    fs_hz = 200.0
    rng = np.random.default_rng(7)
    n = round(seconds * fs_hz)
    t = T0_NS + np.round(np.arange(n) * 1e9 / fs_hz).astype(np.int64)
    x = rng.standard_normal(n)
    x[n // 3] = np.nan  # a NaN sample counts for nothing
    env = Envelope(["x"], origin_ns=T0_NS, n_bins=256)
    before = env.nbytes
    _feed(env, t, x, 997)  # pieces that do not line up with the bins
    assert env.nbytes == before == 2 * 256 * 8 + 256 * 8  # min, max and a count per bin, whatever the length
    edges_s, lo, hi = env.bins()
    assert len(edges_s) <= 256
    assert np.nanmin(lo["x"]) == np.nanmin(x) and np.nanmax(hi["x"]) == np.nanmax(x)
    # Each bin, by hand: the samples whose time falls into it.
    which = (t - T0_NS) // env.bin_ns
    for k in range(len(edges_s)):
        inside = x[(which == k) & np.isfinite(x)]
        if inside.size:
            assert lo["x"][k] == inside.min() and hi["x"][k] == inside.max()
        else:
            assert np.isnan(lo["x"][k]) and np.isnan(hi["x"][k])
    assert edges_s[-1] <= seconds < edges_s[-1] + 2 * env.bin_ns * 1e-9


def test_the_envelope_takes_stamps_out_of_order_as_in_order() -> None:
    rng = np.random.default_rng(1)
    t = T0_NS + np.arange(4000, dtype=np.int64) * 1_000_000
    x = rng.standard_normal(4000)
    a, b = Envelope(["x"], origin_ns=T0_NS, n_bins=64), Envelope(["x"], origin_ns=T0_NS, n_bins=64)
    _feed(a, t, x, 500)
    order = rng.permutation(4000)
    _feed(b, t[order], x[order], 500)
    for got, want in zip(b.bins()[1:], a.bins()[1:], strict=True):
        np.testing.assert_array_equal(got["x"], want["x"])


def test_shock_events_are_found_at_their_times_merged_when_close_and_capped_to_the_largest() -> None:
    fs_hz = 1000.0
    n = 60_000
    t = T0_NS + np.arange(n, dtype=np.int64) * 1_000_000
    x = 0.5 * np.sin(np.arange(n) * 0.01)  # below the threshold everywhere
    # (time s, value): two peaks 0.4 s apart are one event (the larger one's), one below the threshold is none.
    for ts, v in [(5.0, 8.0), (20.0, -9.0), (20.4, 12.0), (41.0, 6.0), (50.0, 4.9)]:
        x[round(ts * fs_hz)] = v
    det = ShockDetector(ShockSettings(threshold_m_s2=5.0, min_separation_s=1.0, max_events=50), origin_ns=T0_NS)
    for i in range(0, n, 4099):  # the 20.0 s and 20.4 s peaks fall into different pieces
        det.push(t[i:i + 4099], x[i:i + 4099])
    events = det.finish()
    assert [(e.time_from_start_s, e.peak_m_s2) for e in events] == [(5.0, 8.0), (20.4, 12.0), (41.0, 6.0)]
    assert events[1].above_threshold_s == pytest.approx(0.4)
    assert events[1].stamp_ns == T0_NS + 20_400_000_000
    capped = ShockDetector(ShockSettings(threshold_m_s2=5.0, max_events=2), origin_ns=T0_NS)
    capped.push(t, x)
    assert [e.peak_m_s2 for e in capped.finish()] == [8.0, 12.0] and capped.count == 3  # 6.0 counted, not listed


@pytest.mark.parametrize("bad", [{"threshold_m_s2": 0.0}, {"threshold_m_s2": float("nan")},
                                 {"min_separation_s": -1.0}, {"max_events": -1}, {"max_events": 2.5}])
def test_shock_settings_refuse_what_cannot_be_a_threshold(bad: dict[str, float]) -> None:
    with pytest.raises(ParameterError):
        ShockSettings(**bad)  # type: ignore[arg-type]


def test_running_values_are_the_meters_own_its_maxima_the_mtvv_its_last_vdv_the_vdv() -> None:
    rng = np.random.default_rng(3)
    x = rng.standard_normal(20_000)
    x[12_345] = 30.0
    whole, pieces = ExposureMeter(400.0, "Wk"), RunningMeter(400.0, "Wk")
    whole.push(x)
    parts = [pieces.push_running(x[i:i + 1777]) for i in range(0, x.size, 1777)]
    m, mp = whole.metrics, pieces.metrics
    assert m is not None and mp is not None
    # The same state as push, to rounding: the linear window's cumulative sums restart at each
    # piece, and np.sum's rounding depends on the CPU's vector width (exact on some machines only).
    for field in dataclasses.fields(m):
        a, b = getattr(mp, field.name), getattr(m, field.name)
        assert a == (pytest.approx(b, rel=1e-12) if isinstance(b, float) else b), field.name
    exp = np.concatenate([p.running_rms_exp_m_s2 for p in parts])
    lin = np.concatenate([p.running_rms_linear_m_s2 for p in parts])
    vdv = np.concatenate([p.vdv_m_s175 for p in parts])
    assert exp.size == lin.size == vdv.size == x.size
    assert exp.max() == mp.mtvv_exp_m_s2 and lin.max() == mp.mtvv_linear_m_s2  # the meter's own maxima
    assert vdv[-1] == pytest.approx(mp.vdv_m_s175, rel=1e-12) and np.all(np.diff(vdv) >= 0.0)
    # Eq. 2 by hand at one sample: the r.m.s. of the weighted samples over the last second.
    y = np.concatenate([p.weighted_m_s2 for p in parts])
    k = 15_000
    assert lin[k] == pytest.approx(np.sqrt(np.mean(y[k - 399:k + 1] ** 2)), rel=1e-9)
