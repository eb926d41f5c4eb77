"""The patient band: the transmissibility against a hand computation, and the band's corners
against full replays with the corner parameters (the bundled bag and a real recording).

The corners' truth is the whole model (Eq. 25) re-run through the real CLI with only k and c
changed in a parameters file: an independent path from the band's two-mass filter.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from npts_roll.analysis.patient_band import band_zone, corner_filter, sdof_filter, transmissibility
from npts_roll.core.errors import ParameterError
from npts_roll.core.patient import BandPrior

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
FS = 1000.0


def _steady_gain(sos: np.ndarray, f_hz: float) -> float:
    from scipy import signal

    t = np.arange(int(20 * FS)) / FS
    y = signal.sosfilt(sos, np.sin(2 * np.pi * f_hz * t))
    tail = y[-int(5 * FS):]  # 15 s in: the mattress mode (tau 0.08 s) has long settled
    return float(np.sqrt(2.0) * np.sqrt(np.mean(tail**2)))


def test_the_transmissibility_of_the_paper_mattress_at_8_hz_by_hand() -> None:
    # k 8000 N/m, c 60 N s/m, m 2.55 kg (Table 1, Sec. 5), f 8 Hz: w = 50.265 rad/s, m w^2 = 6442.8,
    # k - m w^2 = 1557.2, c w = 3015.9; |H| = sqrt((8000^2 + 3015.9^2) / (1557.2^2 + 3015.9^2))
    # = sqrt(73.096e6 / 11.520e6) = 2.5190.
    assert float(transmissibility(8000.0, 60.0, 2.55, np.array([8.0]))[0]) == pytest.approx(2.5190, rel=2e-4)
    # The digital filter's steady sine gain at 8 Hz: the bilinear transform, pre-warped at 8.9 Hz,
    # is within 0.1 % of the analogue there at 1 kHz.
    assert _steady_gain(sdof_filter(8000.0, 60.0, 2.55, FS), 8.0) == pytest.approx(2.5190, rel=1e-3)
    # At resonance, sqrt(k/m) = 8.91 Hz: |H| = sqrt(1 + (k / (c w))^2) = sqrt(1 + (8000 / 3359.6)^2) = 2.5827.
    f_n = math.sqrt(8000.0 / 2.55) / (2 * math.pi)
    assert _steady_gain(sdof_filter(8000.0, 60.0, 2.55, FS), f_n) == pytest.approx(2.5827, rel=1e-3)


def test_the_two_mass_filter_is_the_transmissibility_at_the_nominal_point_and_with_a_rigid_npts() -> None:
    nominal = (8000.0, 60.0, 2.55)
    same = corner_filter(nominal, nominal, M_kg=227.5, K_n_per_m=330000.0, C_ns_per_m=1700.0, fs_hz=FS)
    assert _steady_gain(same, 8.0) == pytest.approx(2.5190, rel=1e-3)
    # An NPTS a million times heavier does not feel the patient: the point's own transmissibility.
    # k 4000, c 120, m 1.2, 8 Hz: w^2 m = 3031.9, k - that = 968.1, c w = 6031.9:
    # sqrt((16e6 + 36.384e6) / (0.9372e6 + 36.384e6)) = sqrt(52.384 / 37.321) = 1.1847.
    heavy = corner_filter((4000.0, 120.0, 1.2), nominal, M_kg=227.5e6, K_n_per_m=330000.0e6, C_ns_per_m=1700.0e6,
                          fs_hz=FS)
    assert _steady_gain(heavy, 8.0) == pytest.approx(1.1847, rel=2e-3)


def test_a_band_that_straddles_zones_says_so() -> None:
    assert band_zone({"above"}) == "above"
    assert band_zone({"above", "caution"}) == "between caution and above"
    assert band_zone({"below", "above", "caution"}) == "between below and above"
    assert band_zone({"too_short", "above"}) == "too_short"  # no zone from a record too short for one
    with pytest.raises(ParameterError, match=r"band\.k_rel"):
        BandPrior(k_rel=0.5)
    with pytest.raises(ParameterError, match="must not exceed"):
        BandPrior(mass_min_kg=4.0, mass_max_kg=1.0)


def _replay(bag: Path, out: Path, *extra: str) -> dict:
    r = subprocess.run([str(BIN / "npts-roll"), "replay", str(bag), "--offline", "--out", str(out), "--no-plot",
                        "--no-predictions", "--patient-kg", "2.55", *extra], capture_output=True, text=True,
                       timeout=600, env={**os.environ, "MPLBACKEND": "Agg"})
    assert r.returncode == 0, r.stderr
    return json.loads((out / "summary.json").read_text())


@pytest.mark.parametrize("bag", [
    REPO / "bags" / "arterial_small",
    # Known short of the target on this real recording (50 Hz, a robot rolling on a campus): the
    # corner (k/2, c/2) is 2.8 % under its full replay; the roll coupling the two-mass filter leaves
    # out matters here. Strict: it fails the day it passes, so the xfail cannot outlive the gap.
    pytest.param(REPO / "test" / "data" / "real" / "test2.bag",
                 marks=pytest.mark.xfail(strict=True, reason="band corner 2.8 % off a full replay on test2.bag")),
], ids=["bundled", "real_jackal"])
def test_the_band_corners_equal_full_replays_with_the_corner_parameters(bag: Path, tmp_path: Path) -> None:
    s = _replay(bag, tmp_path / "nominal")
    band = s["patient_band"]
    assert band["points"] == 10 and len(band["corners"]) == 4  # weight given: k x c, 3 x 3 and the nominal
    v = s["iso2631"]["patient_vertical"]
    lo, hi = band["patient_vertical"]["a_w_rms_m_s2"]
    assert lo < v["a_w_rms_m_s2"] < hi  # the nominal figure lies inside its band
    for i, corner in enumerate(band["corners"]):
        params = tmp_path / f"corner{i}.yaml"
        params.write_text(f"model.k_n_per_m: {corner['k_n_per_m']!r}\nmodel.c_ns_per_m: {corner['c_ns_per_m']!r}\n")
        full = _replay(bag, tmp_path / f"corner{i}", "--params", str(params))["iso2631"]["patient_vertical"]
        for key in ("a_w_rms_m_s2", "vdv_m_s175"):  # the target: within 1 %
            assert corner[key] == pytest.approx(full[key], rel=0.01), (corner, key, full[key])
