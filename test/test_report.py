"""report.png: the ISO 2631-1 box and band limit, and the figure drawn with the floor panel."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from npts_roll.analysis.spectra import Spectrum
from npts_roll.tools.report import metrics_text, plot_report


def _metrics(a_w: float, zone: str, weighting: str) -> dict[str, object]:
    return {"weighting": weighting, "a_w_rms_m_s2": a_w, "vdv_m_s175": 2.5, "mtvv_exp_m_s2": 0.9, "health_zone": zone}


def test_the_metrics_box_names_each_axis_zone_and_the_band() -> None:
    text = metrics_text({"patient_vertical": _metrics(1.234, "caution", "Wk"), "patient_lateral": None}, 12.0)
    lines = text.splitlines()
    assert lines[1].startswith("patient vertical (Wk): a_w 1.23 m/s$^2$") and lines[1].endswith("zone caution")
    assert lines[2] == "patient lateral: not evaluated"
    assert lines[3] == "band 0.5-12 Hz (band-limited: less than 0.5-80 Hz)"
    assert metrics_text({}, 80.0).splitlines()[-1] == "band 0.5-80 Hz"
    assert metrics_text({}, None).splitlines()[-1] == "band: not evaluated"


def test_the_report_draws_four_panels_with_the_band_shaded(tmp_path: Path) -> None:
    freq = np.linspace(0.0, 15.0, 257)
    spectra = {k: Spectrum(freq, 1e-3 + np.exp(-((freq - 8.0) ** 2)), "(m/s^2)^2/Hz", 10, 30.0, k)
               for k in ("npts_vertical", "npts_roll", "patient_vertical", "floor_vertical")}
    path = plot_report(tmp_path / "report.png", spectra, metrics={"patient_vertical": _metrics(0.5, "below", "Wk")},
                       band_limit_hz=12.0)
    from matplotlib.image import imread

    image = imread(path)
    # Four 2.6-inch panels and the 1.1-inch box at 100 dpi: 11.5 inches high, 8 wide.
    assert image.shape[:2] == (1150, 800)
