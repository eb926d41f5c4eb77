"""report.png: the ISO 2631-1 box and band limit, and the figure drawn with the floor panel."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from npts_roll.analysis.spectra import Spectrum
from npts_roll.jobs.report import metrics_text, plot_report


def _metrics(a_w: float, zone: str, weighting: str) -> dict[str, object]:
    return {"weighting": weighting, "a_w_rms_m_s2": a_w, "vdv_m_s175": 2.5, "mtvv_exp_m_s2": 0.9, "health_zone": zone}


def test_the_metrics_box_names_each_axis_zone_and_the_band() -> None:
    text = metrics_text({"patient_vertical": _metrics(1.234, "caution", "Wk"), "patient_lateral": None}, 12.0)
    lines = text.splitlines()
    assert lines[1].startswith("patient vertical (Wk): a_w 1.23 m/s²") and lines[1].endswith("zone caution")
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


def _spectra(keys: tuple[str, ...], nyquist_hz: float) -> dict[str, Spectrum]:
    freq = np.linspace(0.0, nyquist_hz, 257)
    return {k: Spectrum(freq, 1e-3 + np.exp(-((freq - 8.0) ** 2)), "(m/s^2)^2/Hz", 10, 2 * nyquist_hz, k) for k in keys}


def test_each_panel_is_titled_by_its_quantity_and_a_missing_one_says_not_measured() -> None:
    from npts_roll.jobs.report import report_figure

    fig = report_figure(_spectra(("npts_vertical", "patient_vertical", "floor_vertical"), 25.0), band_limit_hz=20.0)
    titles = [ax.get_title(loc="left") for ax in fig.axes]
    assert titles == ["(a) NPTS, vertical", "(b) NPTS, roll", "(c) patient, vertical", "(d) floor, vertical (input)"]
    roll_texts = [t.get_text() for t in fig.axes[1].texts]
    assert roll_texts == ["not measured"]  # no gyro: the roll panel is empty and says why
    assert not fig.axes[0].texts


def test_a_band_limited_record_is_drawn_to_nyquist_so_the_shaded_band_shows() -> None:
    from npts_roll.jobs.report import report_figure

    keys = ("npts_vertical", "npts_roll", "patient_vertical")
    # 100 Hz record: band limit 0.4 fs = 40 Hz, Nyquist 50 Hz: the axis reaches 50, 40-50 shaded.
    assert report_figure(_spectra(keys, 50.0), band_limit_hz=40.0).axes[0].get_xlim() == (0.0, 50.0)
    # A full-band record keeps the paper's 0-40 Hz view.
    assert report_figure(_spectra(keys, 250.0), band_limit_hz=80.0).axes[0].get_xlim() == (0.0, 40.0)


def _history(events: list[tuple[float, float]], count: int) -> dict[str, object]:
    edges = np.arange(600) * 0.1
    wave = 3.0 * np.sin(edges)
    lo = {"floor_vertical_m_s2": wave - 1.0, "patient_vertical_m_s2": 2 * wave - 1.0}
    hi = {"floor_vertical_m_s2": wave + 1.0, "patient_vertical_m_s2": 2 * wave + 1.0,
          "floor_vertical_m_s2:running_rms": np.full(600, 0.7), "patient_vertical_m_s2:running_rms": np.full(600, 1.4)}
    return {"edges_s": edges, "bin_s": 0.1, "lo": lo, "hi": hi, "threshold_m_s2": 5.0, "count": count,
            "events": [{"time_from_start_s": t, "peak_m_s2": p, "stamp_ns": 0, "above_threshold_s": 0.0} for t, p in events]}


def test_the_time_panels_have_their_titles_events_and_no_text_over_another(tmp_path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from npts_roll.jobs.report import HISTORY_PANELS, read_history, report_figure

    spectra = _spectra(("npts_vertical", "npts_roll", "patient_vertical", "floor_vertical"), 250.0)
    events = [(5.0, -7.0), (12.0, 7.5), (40.5, -7.9), (41.2, 7.1)]
    history = _history(events, count=6)
    fig = report_figure(spectra, metrics={"patient_vertical": _metrics(0.5, "below", "Wk")}, band_limit_hz=80.0,
                        caveats=["short record: 60 s"], title="drive.mcap: /imu", history=history)
    titles = [ax.get_title(loc="left") for ax in fig.axes]
    assert titles[4:] == [label for _, label in HISTORY_PANELS]
    patient = fig.axes[5]
    assert patient.get_title(loc="right") == "6 shock events over 5 m/s², 2 more not listed"
    assert patient.get_xlabel() == "time from record start [s]" and patient.get_xlim() == pytest.approx((0.0, 60.0))
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    renderer = canvas.get_renderer()
    numbers = [t for t in patient.texts if t.get_text().isdigit()]
    assert [t.get_text() for t in numbers] == ["1", "2", "3", "4"]  # in time order, as in summary.json
    boxes = [t.get_window_extent(renderer) for t in numbers]
    legend = patient.get_legend().get_window_extent(renderer)
    inside = patient.get_window_extent(renderer)
    for box in boxes:
        assert inside.x0 <= box.x0 and box.x1 <= inside.x1 and inside.y0 <= box.y0 and box.y1 <= inside.y1
        assert not box.overlaps(legend)
    left = patient.title.get_window_extent(renderer)
    right = patient._right_title.get_window_extent(renderer)  # type: ignore[attr-defined]
    assert left.x1 < right.x0
    # The frequency label of the last spectrum is clear of the first time panel's title.
    freq_label = fig.axes[3].xaxis.label.get_window_extent(renderer)
    assert freq_label.y0 > fig.axes[4].title.get_window_extent(renderer).y1
    path = tmp_path / "report.png"
    from npts_roll.jobs.report import plot_report

    plot_report(path, spectra, history=history)
    carried = read_history(path)
    assert carried is not None and carried["shock_count"] == 6 and len(carried["shock_events"]) == 4


def test_plot_report_takes_exactly_the_options_of_report_figure() -> None:
    # plot_report forwards its keyword options to report_figure (ReportOptions types them): an option
    # added to one and not the other would be refused by plot_report, or never reach the figure.
    import inspect

    from npts_roll.jobs.report import ReportOptions, report_figure

    params = inspect.signature(report_figure).parameters
    drawn = {name: p.annotation for name, p in params.items() if p.kind is inspect.Parameter.KEYWORD_ONLY}
    typed = {name: getattr(t, "__forward_arg__", t) for name, t in ReportOptions.__annotations__.items()}
    assert drawn == typed
    assert set(drawn) >= {"title", "metrics", "band_limit_hz", "caveats", "history"}  # what the replay passes
