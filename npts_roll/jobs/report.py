"""Report figures (matplotlib Agg, headless): the PSDs like the seed paper's Fig. 5.

Caveats (:mod:`npts_roll.jobs.caveats`: mounting, gravity, short record, low rate, missing
channels, clipping, gaps) are written in a red box at the top of the figure, and into the PNG's
text chunks (:data:`CAVEATS_KEY`, a JSON list of lines), so a report never looks clean when its
numbers are not, and a script can read them back (:func:`read_caveats`).

Three panels as in the paper (NPTS vertical, NPTS roll, patient vertical), a fourth with the
floor (input) vertical PSD the predictions come from, and a box with the ISO 2631-1 metrics and
health zone of the patient, each patient vertical figure with the band the unknown mattress
leaves (summary.json ``patient_band``, in brackets; also in the :data:`BAND_KEY` text chunk,
:func:`read_band`). Above the usable band limit (``band_limit_hz``: 0.4 fs below 200 Hz,
see :mod:`npts_roll.analysis.iso2631`) the frequency axis is shaded: the metrics do not cover it and a
real IMU's anti-alias filter is already rolling off there.

The figure is drawn with matplotlib's object API (``Figure`` + ``FigureCanvasAgg``), not pyplot:
no global state, no GUI backend selection, and a cheaper import. :class:`ReportWorker` draws it in
a forked process, so that importing matplotlib and loading its fonts (about a second on a busy
2-core machine) overlaps the replay's own work instead of adding to it.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import multiprocessing as mp
import os
import signal
import sys
import textwrap
import traceback
from collections.abc import Mapping, Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, TypedDict, Unpack

import numpy as np

from ..analysis.spectra import Spectrum

PANELS = (
    ("npts_vertical", "(a) NPTS, vertical", "PSD [(m/s²)²/Hz]"),
    ("npts_roll", "(b) NPTS, roll", "PSD [(rad/s²)²/Hz]"),
    ("patient_vertical", "(c) patient, vertical", "PSD [(m/s²)²/Hz]"),
)
#: The input panel, drawn when the floor spectrum is among the predicted ones.
FLOOR_PANEL = ("floor_vertical", "(d) floor, vertical (input)", "PSD [(m/s²)²/Hz]")
#: Band limit of a record that covers the whole ISO 2631-1 band [Hz].
FULL_BAND_LIMIT_HZ = 80.0
#: PNG text chunk (tEXt keyword) holding the caveats as a JSON list of lines.
CAVEATS_KEY = "npts_roll.caveats"
#: Characters per line of the title and the caveat box (8 in at 8-11 pt).
WRAP_CHARS = 95
#: PNG text chunk holding the time-history panels' titles and the shock events (JSON object).
HISTORY_KEY = "npts_roll.time_history"
#: The time-history panels: (series, title).
HISTORY_PANELS = (
    ("floor_vertical_m_s2", "(e) floor, vertical (input), over time"),
    ("patient_vertical_m_s2", "(f) patient, vertical, over time"),
)
#: Height a time-history panel adds, as a spectrum's, and the second gap above them [in].
HISTORY_PANEL_IN = 2.6
HISTORY_GAP_IN = 0.7
#: Height ratio of the spacer row between the spectra and the time panels (its two gaps make the room).
_SPACER = 0.02
#: Up to this many shock events are numbered on the plot (more would cover one another).
HISTORY_NUMBERED = 12
#: Rows of the metrics box: (axis key, label).
METRIC_ROWS = (("patient_vertical", "patient vertical"), ("patient_lateral", "patient lateral"))
#: PNG text chunk holding the patient band the figure shows (JSON object, :func:`band_metadata`).
BAND_KEY = "npts_roll.patient_band"
#: The figures of the metrics box that carry the band (summary.json ``patient_band.patient_vertical``).
BAND_SHOWN = (("a_w", "a_w_rms_m_s2"), ("VDV", "vdv_m_s175"), ("MTVV", "mtvv_exp_m_s2"))


def _range(lo_hi: Sequence[float]) -> str:
    return f"[{lo_hi[0]:.3g}-{lo_hi[1]:.3g}]"


def _band_row(band: Mapping[str, Any] | None, key: str) -> Mapping[str, Any] | None:
    """The band of one axis of summary.json's ``patient_band`` (only the patient's vertical axis has one)."""
    if not band:
        return None
    row = band.get(key)
    return row if isinstance(row, Mapping) else None


def metrics_text(metrics: Mapping[str, Mapping[str, Any] | None], band_limit_hz: float | None,
                 band: Mapping[str, Any] | None = None) -> str:
    """The ISO 2631-1 box: a_w, VDV, MTVV and health zone per axis, and the band they cover.

    ``band`` (summary.json's ``patient_band``) puts the range the unknown mattress leaves in
    brackets beside each patient vertical figure, and the zone the band says ("between caution
    and above" where it straddles) beside the zone; an empty mapping says the record has none
    (too short for a verdict); None (a fit's report) leaves the band out.
    """
    lines = ["ISO 2631-1 (indicators, adult-derived)"]
    for key, label in METRIC_ROWS:
        m = metrics.get(key)
        if not m:
            lines.append(f"{label}: not evaluated")
            continue
        b = _band_row(band, key)
        figures = ", ".join(
            f"{name} {m[field]:.3g}{' ' + _range(b[field]) if b is not None else ''} {unit}"
            for (name, field), unit in zip(BAND_SHOWN, ("m/s²", "m/s¹·⁷⁵", "m/s²"), strict=True))
        zone = f"zone {str(m['health_zone']).replace('_', ' ')}" + (" (provisional)" if m.get("provisional") else "")
        if b is None:
            lines.append(f"{label} ({m['weighting']}): {figures}, {zone}")
        else:  # the band makes the line long: the zones on their own line
            lines.append(f"{label} ({m['weighting']}): {figures},")
            lines.append(f"  {zone} [band: {str(b['health_zone']).replace('_', ' ')}]")
    if band_limit_hz is None:
        lines.append("band: not evaluated")
    else:
        full = band_limit_hz >= FULL_BAND_LIMIT_HZ
        lines.append(f"band 0.5-{band_limit_hz:.3g} Hz" + ("" if full else " (band-limited: less than 0.5-80 Hz)"))
    if band and _band_row(band, "patient_vertical") is not None:
        lines.append("[...]: the patient's band over the mattress prior " + _prior_text(band.get("prior", {})))
    elif band is not None:  # asked for, and none: the record is too short for a verdict
        lines.append("patient band: none (record too short for a verdict)")
    return "\n".join(lines)


class ReportOptions(TypedDict, total=False):
    """The keyword options of :func:`report_figure` and :func:`plot_report` (defaults: report_figure's)."""

    title: str
    before: dict[str, Spectrum] | None
    fmax_hz: float
    metrics: Mapping[str, Mapping[str, Any] | None] | None
    band_limit_hz: float | None
    caveats: Sequence[str] | None
    history: Mapping[str, Any] | None
    band: Mapping[str, Any] | None


def _prior_text(prior: Mapping[str, Any]) -> str:
    """The prior box in a few words: ``k ×/÷ 2, c ×/÷ 2, m 0.5-5 kg`` (``m as given`` with a weight)."""
    parts = []
    for name, rel in (("k", "k_rel"), ("c", "c_rel")):
        if rel in prior:
            parts.append(f"{name} ×/÷ {float(prior[rel]):g}")
    mass = prior.get("mass_kg")
    if mass == "given":
        parts.append("m as given")
    elif isinstance(mass, Sequence) and len(mass) == 2:
        parts.append(f"m {float(mass[0]):g}-{float(mass[1]):g} kg")
    return ", ".join(parts) or "(as configured)"


def band_metadata(band: Mapping[str, Any] | None) -> dict[str, Any]:
    """What :data:`BAND_KEY` holds: the band of each patient vertical figure and its zone, and the prior.

    ``{"patient_vertical": None}`` when the record has no band (too short for a verdict).
    :func:`plot_report` adds ``box``: the lines of the ISO 2631-1 box as drawn."""
    row = _band_row(band, "patient_vertical")
    if not band or row is None:
        return {"patient_vertical": None}
    return {"patient_vertical": dict(row), "prior": band.get("prior"),
            "method": band.get("method"), "points": band.get("points")}


def plot_report(
    path: str | Path,
    predicted: dict[str, Spectrum],
    measured: dict[str, Spectrum] | None = None,
    **options: Unpack[ReportOptions],
) -> Path:
    """:func:`report_figure` into the PNG ``path``, its caveats (and time history) in the PNG's text chunks.

    ``history`` (:meth:`npts_roll.jobs.timeseries.ReplayTimeSeries.plot_data`) adds
    :data:`HISTORY_KEY` to the text chunks, beside :data:`CAVEATS_KEY`.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = report_figure(predicted, measured, **options)
    title, caveats, history = options.get("title", ""), options.get("caveats"), options.get("history")
    out = Path(path)
    # PNG tEXt chunks (matplotlib's print_png metadata, PNG spec 11.3.4): the caveats travel with the image.
    metadata = {"Title": title or "npts_roll report", CAVEATS_KEY: json.dumps(list(caveats or []))}
    metrics = options.get("metrics")
    if metrics is not None:  # the band the figure prints beside the patient's figures, and the box as drawn
        metadata[BAND_KEY] = json.dumps({**band_metadata(options.get("band")), "box": metrics_text(
            metrics, options.get("band_limit_hz"), options.get("band")).splitlines()}, ensure_ascii=True)
    if history is not None:
        metadata[HISTORY_KEY] = json.dumps({
            "panels": [label for _, label in HISTORY_PANELS], "bin_s": history["bin_s"],
            "threshold_m_s2": history["threshold_m_s2"], "shock_events": list(history["events"]),
            "shock_count": history["count"]})
    FigureCanvasAgg(fig).print_png(out, metadata=metadata)
    return out


def read_caveats(path: str | Path) -> list[str] | None:
    """The caveats a report PNG carries (:data:`CAVEATS_KEY`), None for a PNG without them."""
    text = read_png_text(path, CAVEATS_KEY)
    return None if text is None else [str(line) for line in json.loads(text)]


def read_band(path: str | Path) -> dict[str, Any] | None:
    """The patient band a report PNG prints (:data:`BAND_KEY`), None for a PNG without the key."""
    text = read_png_text(path, BAND_KEY)
    return None if text is None else dict(json.loads(text))


def read_history(path: str | Path) -> dict[str, Any] | None:
    """The time-history panels' titles and shock events a report PNG carries (:data:`HISTORY_KEY`), or None."""
    text = read_png_text(path, HISTORY_KEY)
    return None if text is None else dict(json.loads(text))


def read_png_text(path: str | Path, key: str) -> str | None:
    """The text of a PNG's tEXt chunk ``key``, None without one.

    Reads the tEXt chunks directly (PNG spec 11.3.4: keyword, NUL, Latin-1 text), no imaging library.
    """
    data = Path(path).read_bytes()
    pos = 8  # the signature
    while pos + 8 <= len(data):
        length = int.from_bytes(data[pos:pos + 4], "big")
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        if kind == b"tEXt" and b"\0" in body:
            name, _, text = body.partition(b"\0")
            if name.decode("latin-1") == key:
                return text.decode("latin-1")
        if kind == b"IEND":
            break
        pos += 12 + length
    return None


def report_figure(
    predicted: dict[str, Spectrum],
    measured: dict[str, Spectrum] | None = None,
    *,
    title: str = "",
    before: dict[str, Spectrum] | None = None,
    fmax_hz: float = 40.0,
    metrics: Mapping[str, Mapping[str, Any] | None] | None = None,
    band_limit_hz: float | None = None,
    caveats: Sequence[str] | None = None,
    history: Mapping[str, Any] | None = None,
    band: Mapping[str, Any] | None = None,
) -> Any:
    """The matplotlib Figure :func:`plot_report` draws (Agg, no pyplot state): PSD panels (the floor's
    too when given), measured spectra overlaid, a 'before' prediction for fits.

    ``history`` (:meth:`npts_roll.jobs.timeseries.ReplayTimeSeries.plot_data`) adds the time-history
    panels below the spectra.

    ``metrics`` (summary.json's ``iso2631``) adds the ISO 2631-1 box, ``band`` (its ``patient_band``)
    the patient's band in it; ``band_limit_hz`` shades the
    frequencies above it. The axis ends at ``fmax_hz`` or at Nyquist, whichever is lower; for a
    band-limited record (a slow IMU) at Nyquist (up to 100 Hz), so the shaded band shows.
    """
    from matplotlib.figure import Figure
    from matplotlib.ticker import NullLocator

    panels = list(PANELS) + ([FLOOR_PANEL] if FLOOR_PANEL[0] in predicted else [])
    nyquist = min((s.freq_hz[-1] for s in predicted.values()), default=fmax_hz)
    if band_limit_hz is not None and band_limit_hz < FULL_BAND_LIMIT_HZ:
        fmax_hz = max(fmax_hz, min(float(nyquist), 100.0))
    fmax_hz = min(fmax_hz, float(nyquist))
    box = metrics is not None
    head = FigureHead(title, caveats)
    time_in = (HISTORY_GAP_IN + HISTORY_PANEL_IN * len(HISTORY_PANELS)) if history is not None else 0.0
    fig = Figure(figsize=(8, 2.6 * len(panels) + time_in + (1.1 if box else 0.0) + head.height_in - 0.35), dpi=100)
    if history is None:
        axes = fig.subplots(len(panels), 1, sharex=True)
    else:
        # The spectra share a frequency axis, the time panels a time axis; a spacer row between
        # them leaves room for the frequency label and the next title.
        ratios = [1.0] * len(panels) + [_SPACER] + [1.0] * len(HISTORY_PANELS)
        grid = fig.add_gridspec(len(ratios), 1, height_ratios=ratios)
        axes = [fig.add_subplot(grid[i]) for i in range(len(panels))]
        for ax in axes[1:]:
            ax.sharex(axes[0])
        for ax in axes[:-1]:
            ax.tick_params(labelbottom=False)
        time_axes = [fig.add_subplot(grid[len(panels) + 1 + i]) for i in range(len(HISTORY_PANELS))]
        time_axes[1].sharex(time_axes[0])
        time_axes[0].tick_params(labelbottom=False)
    for ax, (key, label, ylabel) in zip(axes, panels, strict=True):
        curves = []
        if before and key in before:
            curves.append((before[key], dict(color="0.6", lw=1.0, ls="--", label="model, before fit")))
        if key in predicted:
            legend = "floor IMU, conditioned" if key == FLOOR_PANEL[0] else ("model, fitted" if before else "model")
            curves.append((predicted[key], dict(color="C0", lw=1.4, label=legend)))
        if measured and key in measured:
            curves.append((measured[key], dict(color="C3", lw=1.0, alpha=0.8, label="measured")))
        drawn = 0
        for spectrum, style in curves:
            # Only what is shown (cheaper to draw); no DC bin, which mean removal empties.
            # Nor zeros, which a log axis cannot show (matplotlib warns "no positive values").
            keep = (spectrum.freq_hz > 0.0) & (spectrum.freq_hz <= fmax_hz * 1.05) & (spectrum.psd > 0.0)
            if keep.any():
                ax.semilogy(spectrum.freq_hz[keep], spectrum.psd[keep], **style)
                drawn += 1
        # y given: matplotlib then skips placing the title above every tick label it can find
        # (Axes._update_title_position); no axis here has tick labels on top.
        ax.set_title(label, loc="left", fontsize=10, y=1.0)
        ax.set_ylabel(ylabel)
        if band_limit_hz is not None and band_limit_hz < fmax_hz:
            ax.axvspan(band_limit_hz, fmax_hz, color="0.85", zorder=0,
                       label=f"above the {band_limit_hz:.3g} Hz band limit")
        ax.set_xlim(0.0, fmax_hz)
        # No minor ticks on the log axis: unlabelled and off the grid, they were eight Tick artists
        # a decade, a third of the figure's drawing time (matplotlib creates each one in Python).
        ax.yaxis.set_minor_locator(NullLocator())
        ax.grid(True, which="major", alpha=0.3)
        if drawn:
            ax.legend(fontsize=8, loc="upper right")
        elif curves:
            ax.text(0.5, 0.5, "PSD zero everywhere", transform=ax.transAxes, ha="center", va="center")
        else:  # left out of the spectra: its input channel was not measured (docs/inputs.md)
            ax.text(0.5, 0.5, "not measured", transform=ax.transAxes, ha="center", va="center", fontsize=12)
    axes[-1].set_xlabel("frequency [Hz]")
    if history is not None:
        _draw_history(time_axes, history)
    height_in = fig.get_figheight()
    head.draw(fig)
    bottom = (1.1 + 0.45) / height_in if box else 0.45 / height_in
    if metrics is not None:
        fig.text(0.02, 0.01, metrics_text(metrics, band_limit_hz, band), fontsize=8, family="monospace", va="bottom")
    if history is None:
        fig.subplots_adjust(left=0.12, right=0.97, top=1.0 - head.top_in / height_in, bottom=bottom, hspace=0.35)
    else:
        # hspace is a fraction of the mean row height, the spacer's included: this keeps the spectra's
        # gap of 0.35 panel heights, and twice that above the time panels (the spacer's two gaps).
        fig.subplots_adjust(left=0.12, right=0.97, top=1.0 - head.top_in / height_in, bottom=bottom,
                            hspace=0.35 * len(ratios) / sum(ratios))
    return fig


def _time_axis(span_s: float) -> tuple[float, str]:
    """Seconds up to 5 min, minutes beyond: (divisor, axis label)."""
    return (1.0, "time from record start [s]") if span_s <= 300.0 else (60.0, "time from record start [min]")


def _draw_history(axes: Sequence[Any], history: Mapping[str, Any]) -> None:
    """Envelope (min/max per bin, mean removed), running r.m.s. (Wk, 1 s) and, for the patient, the shocks."""
    edges = np.asarray(history["edges_s"], dtype=float)
    bin_s = float(history["bin_s"])
    span_s = float(edges[-1] + bin_s) if edges.size else 0.0
    div, xlabel = _time_axis(span_s)
    x = np.append(edges, span_s) / div  # bin edges: a step per bin, drawn to the right end of the last
    measured = history.get("measured", {})
    threshold = float(history["threshold_m_s2"])
    for ax, (series, label) in zip(axes, HISTORY_PANELS, strict=True):
        key = series.removesuffix("_m_s2")
        ax.set_title(label, loc="left", fontsize=10, y=1.0)
        ax.set_ylabel("acceleration [m/s²]")
        ax.grid(True, alpha=0.3)
        if not measured.get(key, True):
            ax.text(0.5, 0.5, "not measured", transform=ax.transAxes, ha="center", va="center", fontsize=12)
            continue
        lo, hi = history["lo"][series], history["hi"][series]
        if edges.size:
            ax.fill_between(x, np.append(lo, lo[-1]), np.append(hi, hi[-1]), step="post", color="C0", alpha=0.45, lw=0,
                            label=f"min/max per {bin_s:.3g} s, mean removed")
        running = history["hi"].get(f"{series}:running_rms")
        if running is not None and edges.size:
            ax.stairs(running, x, color="C1", lw=1.2, baseline=None, label="running r.m.s. (Wk, 1 s)")
        if series == "patient_vertical_m_s2":
            events = list(history["events"])
            ax.axhline(threshold, color="0.35", ls="--", lw=0.9, label=f"shock threshold ±{threshold:.3g} m/s²")
            ax.axhline(-threshold, color="0.35", ls="--", lw=0.9)
            if events:
                t = np.array([e["time_from_start_s"] for e in events]) / div
                peak = np.array([e["peak_m_s2"] for e in events])
                ax.plot(t, peak, "v", color="tab:red", ms=6, label="shock events", zorder=3)
                if len(events) <= HISTORY_NUMBERED:  # numbered in time order, as in summary.json
                    for i, (ti, pi) in enumerate(zip(t, peak, strict=True), 1):
                        ax.annotate(str(i), (ti, pi), xytext=(0, 5 if pi >= 0 else -11), textcoords="offset points",
                                    ha="center", fontsize=7, color="tab:red")
            count = int(history["count"])
            listed = f", {count - len(events)} more not listed" if count > len(events) else ""
            ax.set_title(f"{count} shock event{'s' if count != 1 else ''} over {threshold:.3g} m/s²{listed}",
                         loc="right", fontsize=8, y=1.0)
        # Headroom above the data for the legend and the event numbers: nothing is drawn over a curve.
        peaks = [abs(float(e["peak_m_s2"])) for e in history["events"]] if series == "patient_vertical_m_s2" else []
        reach = max([float(np.nanmax(np.abs(np.r_[lo, hi]))) if edges.size and np.isfinite(np.r_[lo, hi]).any() else 0.0,
                     threshold if series == "patient_vertical_m_s2" else 0.0, 1e-3, *peaks])
        ax.set_ylim(-1.45 * reach, 2.2 * reach)  # below: room for a number under a negative peak
        ax.legend(fontsize=7, loc="upper left", ncol=3, frameon=False)
    axes[-1].set_xlabel(xlabel)
    axes[-1].set_xlim(0.0, span_s / div if span_s > 0 else 1.0)


class FigureHead:
    """The title block and the red caveat box at the top of a report figure, and the height they take.

    One place for their wrapping (:data:`WRAP_CHARS`, no break at a hyphen, so "--mount-rpy-deg"
    stays whole, to copy), their sizes in inches and where they are drawn, so every panel layout
    below them leaves the same room.
    """

    def __init__(self, title: str, caveats: Sequence[str] | None) -> None:
        self.title_lines = textwrap.wrap(title, WRAP_CHARS) if title else []
        self.caveat_lines = [w for c in (caveats or ()) for w in textwrap.wrap(c, WRAP_CHARS, subsequent_indent="  ",
                                                                             break_on_hyphens=False)]
        caveat_in = 0.17 * len(self.caveat_lines) + 0.2 if self.caveat_lines else 0.0
        #: Height of the head [in] (0.35 with neither: the first panel's own title).
        self.height_in = (0.35 + 0.22 * len(self.title_lines) if self.title_lines else 0.35) + caveat_in
        #: Where the first panel may start, from the top of the figure [in].
        self.top_in = self.height_in + (0.25 if self.title_lines else 0.0)

    def draw(self, fig: Any) -> None:
        height_in = fig.get_figheight()
        if self.title_lines:
            fig.suptitle("\n".join(self.title_lines), fontsize=11, y=1.0 - 0.08 / height_in, va="top")
        if self.caveat_lines:
            # At the top, in red: what qualifies the numbers is read before the numbers.
            top_in = 0.08 + 0.22 * len(self.title_lines) + 0.08
            fig.text(0.02, 1.0 - top_in / height_in, "\n".join(self.caveat_lines), fontsize=8, color="tab:red",
                     va="top", family="monospace", bbox=dict(boxstyle="round", fc="#fff0f0", ec="tab:red"))


#: prctl(2) option: the signal the kernel sends this process when its parent dies (linux/prctl.h).
_PR_SET_PDEATHSIG = 1


def _die_with_parent(parent_pid: int) -> None:
    """Tie the forked worker's life to its parent's, and let go of the caller's terminal and pipes.

    On Linux the kernel sends SIGKILL to the worker as soon as its parent dies, however the parent
    dies (prctl(2), PR_SET_PDEATHSIG), so even a SIGKILL of the command leaves no orphan. Elsewhere
    the worker notices the parent's end of the pipe closing (EOFError on ``recv``). Its standard
    streams go to /dev/null: a worker must not hold the caller's stdout and stderr open, or a
    script's ``communicate()`` waits for it.
    """
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the line above took effect
        os._exit(0)
    null = os.open(os.devnull, os.O_RDWR)
    for fd in (0, 1, 2):
        os.dup2(null, fd)
    os.close(null)


def _warm_figure(figure: Any) -> Any:
    """A small figure with the report's kinds of text, drawn while the parent computes.

    The fonts (sans and monospace), the Agg renderer and matplotlib's mathtext parser load once
    per process, and mathtext caches each (string, size) it has laid out: the log axes' tick
    labels (``10^-4``) are mathtext, drawn here over the decades a PSD spans. The report's own
    text spells units in Unicode (m/s², m/s¹·⁷⁵), not mathtext, so that a line with numbers in it
    is not parsed anew in every report.
    """
    fig = figure(figsize=(4, 3), dpi=100)
    ax, tx = fig.subplots(2, 1)
    ax.semilogy(np.arange(1.0, 81.0), np.logspace(-12, 2, 80), label="m/s²")
    ax.set_ylabel(PANELS[0][2])
    ax.set_title("(a)", loc="left", fontsize=10)
    ax.legend(fontsize=8)
    tx.plot([0.0, 1.0], [0.0, 1.0], label="m/s²")
    tx.set_ylabel("acceleration [m/s²]")
    tx.set_title("over 5 m/s²", loc="right", fontsize=8)
    tx.legend(fontsize=7)
    tx.text(0.5, 0.5, "1", fontsize=7)
    tx.text(0.5, 0.5, "m/s¹·⁷⁵ m/s²", fontsize=8, family="monospace")
    fig.suptitle("npts-roll", fontsize=11)
    fig.text(0.0, 0.0, "caveat", fontsize=8)
    return fig


def _worker(conn: Connection, parent_pid: int) -> None:
    # The parent owns the interrupt: the worker ignores Ctrl-C sent to the whole process group and
    # dies on SIGTERM by default, instead of running the parent's Python handlers it inherited.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    _die_with_parent(parent_pid)
    try:
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        FigureCanvasAgg(_warm_figure(Figure)).draw()
        request = conn.recv()
    except EOFError:  # the parent went away or cancelled: nothing to draw
        return
    if request is None:
        return
    args, kwargs = request
    try:
        plot_report(*args, **kwargs)
        reply: tuple[str, ...] | None = None
    except OSError as exc:  # the parent turns it into a one-line output error naming the path
        reply = ("oserror", str(exc.errno or 0), exc.strerror or str(exc), str(exc.filename or ""))
    except Exception as exc:  # report the failure to the parent rather than die silently
        reply = ("error", f"{type(exc).__name__}: {exc}", traceback.format_exc())
    with contextlib.suppress(OSError):
        conn.send(reply)
    conn.close()


class ReportWorker:
    """A forked process that draws one report: ``start()`` early, ``submit()``, then ``wait()``.

    ``close()`` ends the process on every path (``offline`` calls it in a ``finally``): the worker
    never outlives the command, not even a SIGKILL of it on Linux (see :func:`_die_with_parent`).
    Falls back to drawing in-process where fork is unavailable.
    """

    def __init__(self, *, in_process: bool = False) -> None:
        #: Draw in the calling process (a long-lived campaign worker: matplotlib is imported once
        #: there, not once per recording in a fresh drawing process).
        self._in_process = in_process
        self._proc: Any = None
        self._conn: Connection | None = None
        self._inline: tuple[tuple[Any, ...], dict[str, Any]] | None = None

    @property
    def pid(self) -> int | None:
        """The worker's process id while it runs (None when drawing in-process or closed)."""
        return None if self._proc is None else int(self._proc.pid)

    def start(self) -> ReportWorker:
        # A daemonic process (a pool's worker) may not have children: draw in-process there.
        # PR_SET_PDEATHSIG follows the forking *thread*; the worker lives only within the call
        # that started it, so the thread outlives it.
        if not self._in_process and "fork" in mp.get_all_start_methods() and not mp.current_process().daemon:
            ctx = mp.get_context("fork")
            parent, child = ctx.Pipe()
            self._proc = ctx.Process(target=_worker, args=(child, os.getpid()), daemon=True)
            # No signal may reach the child before it has replaced the handlers it inherits; one
            # that arrives meanwhile waits, blocked, and is handled by the parent right after.
            masked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
            try:
                self._proc.start()
                self._conn = parent
                child.close()
                # Dropped while masked: a pending signal handled in its __del__ would be lost
                # ("Exception ignored in ... __del__") and the run would go on.
                del child
            finally:
                signal.pthread_sigmask(signal.SIG_SETMASK, masked)
        return self

    def submit(self, *args: Any, **kwargs: Any) -> None:
        if self._conn is None:
            self._inline = (args, kwargs)
            return
        self._conn.send((args, kwargs))

    def wait(self, timeout_s: float = 120.0) -> None:
        """Block until the figure is written.

        Raises OSError (errno, reason and file as the worker saw them) when the file could not
        be written, RuntimeError when drawing failed otherwise or the worker died.
        """
        if self._conn is None:
            if self._inline is not None:
                plot_report(*self._inline[0], **self._inline[1])
            return
        try:
            if not self._conn.poll(timeout_s):
                raise RuntimeError(f"the report was not drawn within {timeout_s} s")
            reply = self._conn.recv()
        except EOFError:
            reply = ("error", "the report process ended without drawing", "")
        finally:
            self.close()
        if reply is None:
            return
        if reply[0] == "oserror":
            raise OSError(int(reply[1]), reply[2], reply[3] or None)
        raise RuntimeError(f"drawing the report failed: {reply[1]}")

    def close(self, *, grace_s: float = 2.0) -> None:
        """End the worker: ask it to stop, then terminate and, failing that, kill it; always join.

        Idempotent; safe on any exit path, including while the worker is still warming up.
        """
        if self._proc is None:
            return
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        if conn is not None:
            with contextlib.suppress(OSError, ValueError):
                conn.send(None)
            conn.close()
        proc.join(timeout=grace_s)
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=grace_s)
        if proc.is_alive():
            proc.kill()
            proc.join()

    def cancel(self) -> None:
        """End the worker without drawing (same as :meth:`close`)."""
        self.close(grace_s=0.5)
