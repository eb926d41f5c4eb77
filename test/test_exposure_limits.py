"""A(8), the EU values, the total value, combining records, the trip accumulator and the transmission,
against figures computed by hand in each test (sines of known amplitude, uncorrelated axes, a known
linear system)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import signal

from npts_roll.analysis import exposure_limits as el
from npts_roll.analysis.iso2631 import magnitude
from npts_roll.analysis.spectra import WelchConfig
from npts_roll.analysis.transmission import h1_transfer, rms_ratio
from npts_roll.analysis.trip import TRIP_AXES, TripExposure
from npts_roll.core.conditioning import ACCEPTED, GAP_RESET
from npts_roll.core.errors import ParameterError
from npts_roll.core.pipeline import Predictions

FS = 500.0


def test_directive_values_as_published() -> None:
    # Directive 2002/44/EC Art. 3(2): limit 1.15 m/s^2 or VDV 21; action 0.5 m/s^2 or VDV 9.1.
    assert (el.EU_ACTION_A8_M_S2, el.EU_ACTION_VDV_M_S175) == (0.5, 9.1)
    assert (el.EU_LIMIT_A8_M_S2, el.EU_LIMIT_VDV_M_S175) == (1.15, 21.0)


def test_a8_by_hand() -> None:
    # 1 m/s^2 for 2 h: 1 * sqrt(2/8) = 0.5, the action value exactly.
    assert el.a8_m_s2(1.0, 7200.0) == pytest.approx(0.5)
    # 0.3 m/s^2 for 8 h is 0.3; for 30 min 0.3 * sqrt(1/16) = 0.075.
    assert el.a8_m_s2(0.3, 8 * 3600.0) == pytest.approx(0.3)
    assert el.a8_m_s2(0.3, 1800.0) == pytest.approx(0.075)
    # At 1 m/s^2 the action value is reached after 8 h * 0.25 = 2 h.
    assert el.time_to_a8_s(1.0) == pytest.approx(7200.0)
    assert el.time_to_a8_s(0.0) == math.inf
    with pytest.raises(ParameterError, match="duration_s"):
        el.a8_m_s2(1.0, -1.0)


def test_eu_zone_takes_the_worse_of_a8_and_vdv() -> None:
    assert el.eu_zone(0.4) == "below_action"
    assert el.eu_zone(0.6) == "above_action"
    assert el.eu_zone(1.2) == "above_limit"
    assert el.eu_zone(0.4, 10.0) == "above_action"
    assert el.eu_zone(0.4, 22.0) == "above_limit"


def test_total_value_of_two_uncorrelated_axes() -> None:
    # ISO 2631-1 Eq. (10): 0.3 and 0.4 make 0.5; with k = 1.4 on the first, sqrt(0.42^2 + 0.4^2).
    assert el.total_value_m_s2([0.3, 0.4]) == pytest.approx(0.5)
    assert el.total_value_m_s2([0.3, 0.4], [1.4, 1.0]) == pytest.approx(math.hypot(0.42, 0.4))
    # Two uncorrelated signals (sines at 3 and 7 Hz of amplitude 1 and 2): the r.m.s. of their sum
    # is the total value of their r.m.s. values, sqrt(0.5 + 2).
    t = np.arange(int(FS * 20)) / FS
    x, y = np.sin(2 * np.pi * 3 * t), 2 * np.sin(2 * np.pi * 7 * t)
    rms = [math.sqrt(np.mean(x**2)), math.sqrt(np.mean(y**2))]
    assert el.total_value_m_s2(rms) == pytest.approx(math.sqrt(2.5), rel=1e-6)
    assert el.total_vdv_m_s175([1.0, 1.0]) == pytest.approx(2 ** 0.25)
    with pytest.raises(ParameterError, match="k factors"):
        el.total_value_m_s2([1.0, 2.0], [1.0])


def test_combining_records() -> None:
    # 1 m/s^2 for 1 h and 2 m/s^2 for 3 h: sqrt((1 + 12) / 4).
    assert el.combine_a_w_m_s2([(1.0, 3600.0), (2.0, 10800.0)]) == pytest.approx(math.sqrt(13 / 4))
    assert el.combine_vdv_m_s175([2.0, 2.0]) == pytest.approx(2.0 * 2 ** 0.25)


def _pred(stamps: np.ndarray, series: dict[str, np.ndarray], status: np.ndarray | None = None) -> Predictions:
    n = stamps.size
    z = np.zeros(n)
    kw = {attr: series.get(attr, z) for attr, _ in TRIP_AXES.values()}
    return Predictions(stamp_ns=stamps, status=np.zeros(n, dtype=np.int8) if status is None else status,
                       npts_lateral_m_s2=z, npts_roll_rate_rad_s=z, npts_roll_acc_rad_s2=z,
                       state=np.zeros((n, 6)), raw=np.zeros((n, 1)), **kw)


def _sine_trip(amp: float, f_hz: float, seconds: float, chunks: int = 7) -> tuple[TripExposure, np.ndarray]:
    n = int(FS * seconds)
    t = np.arange(n) / FS
    stamps = 1_700_000_000_000_000_000 + np.round(t * 1e9).astype(np.int64)
    x = amp * np.sin(2 * np.pi * f_hz * t)
    trip = TripExposure(FS)
    for idx in np.array_split(np.arange(n), chunks):
        trip.push(_pred(stamps[idx], {"patient_vertical_m_s2": x[idx], "npts_vertical_m_s2": 2 * x[idx]}))
    return trip, x


def test_trip_sine_of_known_amplitude() -> None:
    # 8 Hz sine of amplitude 1 m/s^2 for 60 s through Wk: a_w = |Wk(8)| / sqrt(2); VDV of a sine is
    # a (3/8 T)^(1/4) (mean of sin^4 is 3/8); A(8) = a_w sqrt(60 / 28800). Tolerance 0.3 %: the
    # weighting's start-up transient (ISO 2631-1 filters start at rest) over 60 s.
    amp, f = 1.0, 8.0
    trip, _ = _sine_trip(amp, f, 60.0)
    w = float(magnitude("Wk", f))
    a_w = amp * w / math.sqrt(2)
    s = trip.summary()
    pv = s["axes"]["patient_vertical"]
    assert pv["a_w_rms_m_s2"] == pytest.approx(a_w, rel=3e-3)
    assert pv["vdv_m_s175"] == pytest.approx(amp * w * (3 / 8 * 60.0) ** 0.25, rel=3e-3)
    assert pv["a8_m_s2"] == pytest.approx(a_w * math.sqrt(60.0 / 28800.0), rel=3e-3)
    assert pv["measured_s"] == pytest.approx(60.0)
    # The peak is at least the steady amplitude |Wk(8)|; the abrupt start overshoots it by at most
    # the high pass's step response (measured 7 % here; 15 % is a bound, not a fit).
    assert amp * w * (1 - 1e-3) <= pv["peak_m_s2"] <= 1.15 * amp * w
    # 1 s running r.m.s. of a steady sine is its a_w; it passes 0.5 once the ring holds 0.25 / a_w^2
    # of a second of it: time above = 60 - 0.25 / a_w^2 (within the filter's settling, 0.1 s).
    assert a_w > 0.5
    assert pv["time_above_action_s"] == pytest.approx(60.0 - 0.25 / a_w**2, abs=0.1)
    assert pv["mtvv_linear_m_s2"] == pytest.approx(a_w, rel=2e-2)
    # The NPTS carries twice the patient's motion: base-to-patient ratio 1/2.
    assert s["transmission"]["npts_to_patient_vertical_rms_ratio"] == pytest.approx(0.5, rel=1e-6)
    assert s["patient"]["total_value_m_s2"] == pytest.approx(pv["a_w_rms_m_s2"])  # lateral is zero
    assert s["patient"]["eu_zone"] == "too_short"  # one minute: under ISO 2631-1's 227 s, no zone at all


@pytest.mark.parametrize(("duration_s", "zone", "provisional", "said"), [
    (1.8, "too_short", True, "only 1.8 s measured: under the 227 s ISO 2631-1 (clause 5.5) asks for"),
    (300.0, "above", False, "5.0 min measured: ISO 2631-1 Fig. B.1 starts at 10 min"),
    (900.0, "above", False, None),
])
def test_a_short_trip_has_no_health_verdict_and_a_clamped_zone_is_said(duration_s: float, zone: str,
                                                                       provisional: bool, said: str | None) -> None:
    # 8 Hz at 10 m/s^2: a_w about 7.4 m/s^2, above the caution zone's 6 m/s^2 upper bound at 10 min
    # (ISO 2631-1 Eq. B.1) and so above it at any longer duration.
    trip, _ = _sine_trip(10.0, 8.0, duration_s)
    s = trip.summary()
    assert (s["patient"]["health_zone"], s["provisional"]) == (zone, provisional)
    clamp_or_short = [c for c in s["caveats"] if "Fig. B.1" in c or "clause 5.5" in c]
    if said is None:
        assert clamp_or_short == []
    else:
        assert len(clamp_or_short) == 1 and clamp_or_short[0].startswith(said)


def test_trip_state_round_trip_and_gap_restart_equal_uninterrupted() -> None:
    # A record with a gap, fed to one trip, equals two trips (the second resumed from the first's
    # JSON state) fed the two halves: sums add, the weighting restarts at the gap in both.
    n = int(FS * 30)
    t = np.arange(n) / FS
    rng = np.random.default_rng(5)
    x = rng.normal(0.0, 0.8, n)
    stamps = 1_700_000_000_000_000_000 + np.round(t * 1e9).astype(np.int64)
    stamps[n // 2:] += 5_000_000_000  # a 5 s gap
    status = np.full(n, ACCEPTED, dtype=np.int8)
    status[n // 2] = GAP_RESET
    whole = TripExposure(FS)
    whole.push(_pred(stamps, {"patient_vertical_m_s2": x}, status))
    first = TripExposure(FS)
    first.push(_pred(stamps[: n // 2], {"patient_vertical_m_s2": x[: n // 2]}, status[: n // 2]))
    resumed = TripExposure.from_state(json.loads(json.dumps(first.state())), FS)
    resumed.push(_pred(stamps[n // 2:], {"patient_vertical_m_s2": x[n // 2:]}, status[n // 2:]))
    a, b = whole.summary(), resumed.summary()
    for key in ("a_w_rms_m_s2", "vdv_m_s175", "a8_m_s2", "time_above_action_s", "mtvv_linear_m_s2", "peak_m_s2"):
        assert b["axes"]["patient_vertical"][key] == pytest.approx(a["axes"]["patient_vertical"][key], rel=1e-12)
    assert b["measured_s"] == pytest.approx(30.0)
    assert b["span_s"] == pytest.approx(35.0 - 1 / FS)
    assert b["gap_s"] == pytest.approx(5.0 - 1 / FS, abs=1e-6)
    # VDV combines as a fourth-power sum of the halves, each measured on a trip of its own (the
    # second half alone, its weighting at rest from its first sample as the gap restarts it).
    second = TripExposure(FS)
    second.push(_pred(stamps[n // 2:], {"patient_vertical_m_s2": x[n // 2:]}, status[n // 2:]))
    h1 = first.summary()["axes"]["patient_vertical"]["vdv_m_s175"]
    h2 = second.summary()["axes"]["patient_vertical"]["vdv_m_s175"]
    assert 0.5 < h2 / h1 < 2.0  # the halves have the same statistics: neither is empty
    assert el.combine_vdv_m_s175([h1, h2]) == pytest.approx(a["axes"]["patient_vertical"]["vdv_m_s175"], rel=1e-9)
    assert el.combine_vdv_m_s175([h1, h2]) == pytest.approx((h1**4 + h2**4) ** 0.25, rel=1e-12)


def test_trip_below_iso_rate_says_why() -> None:
    trip = TripExposure(10.0)
    trip.push(_pred(np.arange(100, dtype=np.int64) * 100_000_000, {"patient_vertical_m_s2": np.ones(100)}))
    assert trip.measured_s == 0.0
    assert "no ISO 2631-1 exposure" in trip.summary()["caveats"][0]


def test_trip_state_refuses_unknown_version() -> None:
    with pytest.raises(ParameterError, match="version"):
        TripExposure.from_state({"version": 99})
    with pytest.raises(ParameterError, match="finite"):
        TripExposure.from_state({"version": 1, "doses": {"patient_vertical": {"energy_m2_s3": -1.0}}})


def test_rms_ratio_by_hand() -> None:
    t = np.arange(1000) / FS
    x = np.sin(2 * np.pi * 5 * t)
    assert rms_ratio(x, 0.3 * x) == pytest.approx(0.3)
    with pytest.raises(ParameterError, match="same non-zero length"):
        rms_ratio(x, x[:-1])
    with pytest.raises(ParameterError, match="all zeros"):
        rms_ratio(np.zeros(10), np.ones(10))


def test_h1_of_a_known_linear_system() -> None:
    # y = H x + noise with H a 2nd-order low pass at 10 Hz (zeta 0.2): H1 recovers |H| and its
    # phase where the input has power; output noise lowers the coherence but does not bias H1.
    fs = 200.0
    rng = np.random.default_rng(11)
    x = rng.normal(size=int(fs * 600))
    wn = 2 * np.pi * 10.0
    b, a = signal.bilinear([wn**2], [1.0, 2 * 0.2 * wn, wn**2], fs=fs)
    noise = 0.1
    y = signal.lfilter(b, a, x) + rng.normal(scale=noise, size=x.size)
    config = WelchConfig(fs_hz=fs, nperseg=1024, noverlap=512, nfft=1024, window="hann", symmetric_window=False)
    est = h1_transfer(x, y, config)
    _, h_true = signal.freqz(b, a, worN=est.freq_hz, fs=fs)
    band = (est.freq_hz > 1.0) & (est.freq_hz < 40.0)
    g_true = np.abs(h_true) ** 2 / (np.abs(h_true) ** 2 + noise**2)  # coherence with white output noise
    # Random error of |H1| and of its phase [rad]: sqrt((1 - g2) / (2 g2 n)) (Bendat and Piersol
    # Eq. 9.90 and 9.92, n averaged segments); 4 sigma, plus 2 % for the window's bias at the peak.
    sigma = np.sqrt((1 - g_true) / (2 * g_true * est.n_segments))
    assert np.all(np.abs(est.gain[band] / np.abs(h_true[band]) - 1) < 4 * sigma[band] + 0.02)
    assert np.all(np.abs(np.angle(est.h1[band] / h_true[band])) < 4 * sigma[band] + 0.02)
    # Coherence: random error sqrt(2) (1 - g2) / (|g| sqrt(n)) (Bendat and Piersol Eq. 9.82), 4 sigma.
    sigma_g = np.sqrt(2) * (1 - g_true) / (np.sqrt(g_true) * np.sqrt(est.n_segments))
    assert np.all(np.abs(est.coherence[band] - g_true[band]) < 4 * sigma_g[band] + 0.01)
    assert est.n_segments == 1 + (x.size - 1024) // 512
    with pytest.raises(ParameterError, match="fewer than one segment"):
        h1_transfer(x[:100], y[:100], config)


def test_record_exposure_limits_nulls_what_needs_an_axis_not_measured() -> None:
    from npts_roll.analysis.trip import record_exposure_limits

    n = int(FS * 20)
    t = np.arange(n) / FS
    stamps = 1_700_000_000_000_000_000 + np.round(t * 1e9).astype(np.int64)
    pred = _pred(stamps, {"patient_vertical_m_s2": np.sin(2 * np.pi * 8 * t), "patient_lateral_m_s2": np.zeros(n),
                          "npts_vertical_m_s2": 2 * np.sin(2 * np.pi * 8 * t)})
    full = record_exposure_limits(pred, FS)
    assert full is not None
    a_w = TripExposure(FS)
    a_w.push(pred)
    assert full["a8_m_s2"] == pytest.approx(a_w.doses["patient_vertical"].a_w_m_s2 * math.sqrt(20.0 / 28800.0))
    assert full["npts_to_patient_vertical_rms_ratio"] == pytest.approx(0.5)
    no_lateral = record_exposure_limits(pred, FS, lambda axis: axis != "patient_lateral")
    assert no_lateral is not None
    assert no_lateral["a8_m_s2"] is None and no_lateral["total_value_m_s2"] is None and no_lateral["eu_zone"] is None
    assert no_lateral["time_above_action_s"] == full["time_above_action_s"]
    no_heave = record_exposure_limits(pred, FS, lambda axis: not axis.endswith("vertical"))
    assert no_heave is not None and no_heave["npts_to_patient_vertical_rms_ratio"] is None
    assert record_exposure_limits(pred, 10.0) is None  # below ISO 2631-1's 20 Hz
