"""report.png prints the patient band beside every patient figure, and its PNG metadata says it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from npts_roll.analysis.spectra import Spectrum
from npts_roll.jobs.report import BAND_KEY, metrics_text, read_band, read_png_text, report_figure

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _texts(fig: object) -> str:
    return "\n".join(t.get_text() for t in fig.texts)  # type: ignore[attr-defined]


def _spectra() -> dict[str, Spectrum]:
    freq = np.linspace(0.0, 100.0, 257)
    return {k: Spectrum(freq, 1e-3 + np.exp(-((freq - 8.0) ** 2)), "(m/s^2)^2/Hz", 10, 30.0, k)
            for k in ("npts_vertical", "npts_roll", "patient_vertical")}


def test_the_replay_report_prints_and_carries_the_band_of_its_summary(tmp_path: Path) -> None:
    out = tmp_path / "out"
    r = subprocess.run([str(BIN / "npts-roll"), "replay", str(REPO / "bags" / "arterial_small"), "--offline",
                        "--out", str(out), "--no-predictions", "--patient-kg", "2.55"],
                       capture_output=True, text=True, timeout=600, env={**os.environ, "MPLBACKEND": "Agg"})
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    band = summary["patient_band"]["patient_vertical"]
    shown = read_band(out / "report.png")  # the PNG's own text chunk, read back
    assert shown is not None
    assert shown["patient_vertical"] == band
    assert shown["prior"] == summary["patient_band"]["prior"]
    # Each end is a number the summary's nominal lies within (the ends are not the nominal twice).
    v = summary["iso2631"]["patient_vertical"]
    for key in ("a_w_rms_m_s2", "vdv_m_s175", "mtvv_exp_m_s2"):
        lo, hi = shown["patient_vertical"][key]
        assert lo < v[key] < hi, key
    # The box drawn on the figure prints the same ends (3 significant digits), beside each figure.
    box = "\n".join(shown["box"])
    assert box == metrics_text(summary["iso2631"], summary["band_limit_hz"], summary["patient_band"])
    for key, unit in (("a_w_rms_m_s2", "m/s²"), ("vdv_m_s175", "m/s¹·⁷⁵"), ("mtvv_exp_m_s2", "m/s²")):
        lo, hi = band[key]
        assert f"{v[key]:.3g} [{lo:.3g}-{hi:.3g}] {unit}" in box, (key, box)
    assert f"[band: {band['health_zone'].replace('_', ' ')}]" in box


def test_a_band_that_straddles_zones_is_printed_so_not_as_one_zone(tmp_path: Path) -> None:
    metrics = {"patient_vertical": {"weighting": "Wk", "a_w_rms_m_s2": 1.0, "vdv_m_s175": 2.5, "mtvv_exp_m_s2": 1.5,
                                    "health_zone": "caution"}, "patient_lateral": None}
    band = {"prior": {"k_rel": 2.0, "c_rel": 2.0, "mass_kg": [0.5, 5.0]},
            "patient_vertical": {"a_w_rms_m_s2": [0.8, 1.3], "vdv_m_s175": [2.0, 3.1], "mtvv_exp_m_s2": [1.1, 2.0],
                                 "vdv_exposure_m_s175": [2.0, 3.1], "health_zone": "between caution and above",
                                 "health_zones": ["caution", "above"]}}
    fig = report_figure(_spectra(), metrics=metrics, band_limit_hz=80.0, band=band)
    text = _texts(fig)
    assert "a_w 1 [0.8-1.3] m/s²" in text and "VDV 2.5 [2-3.1] m/s¹·⁷⁵" in text and "MTVV 1.5 [1.1-2] m/s²" in text
    assert "zone caution [band: between caution and above]" in text
    assert "k ×/÷ 2, c ×/÷ 2, m 0.5-5 kg" in text
    from npts_roll.jobs.report import plot_report

    path = plot_report(tmp_path / "r.png", _spectra(), metrics=metrics, band_limit_hz=80.0, band=band)
    assert read_band(path)["patient_vertical"]["health_zone"] == "between caution and above"  # type: ignore[index]


def test_a_record_without_a_band_says_so_and_a_fit_report_has_no_band_key(tmp_path: Path) -> None:
    from npts_roll.jobs.report import plot_report

    metrics = {"patient_vertical": {"weighting": "Wk", "a_w_rms_m_s2": 1.0, "vdv_m_s175": 2.5, "mtvv_exp_m_s2": 1.5,
                                    "health_zone": "too_short"}}
    path = plot_report(tmp_path / "short.png", _spectra(), metrics=metrics, band_limit_hz=80.0, band={})
    assert read_band(path)["patient_vertical"] is None  # type: ignore[index]
    assert "patient band: none" in metrics_text(metrics, 80.0, {})
    assert "[" not in metrics_text(metrics, 80.0, None)
    plain = plot_report(tmp_path / "fit.png", _spectra())  # no metrics: no band claimed either way
    assert read_png_text(plain, BAND_KEY) is None


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
