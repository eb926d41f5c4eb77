"""Report figures (matplotlib Agg, headless): the PSDs like the seed paper's Fig. 5.

Three panels as in the paper (NPTS vertical, NPTS roll, patient vertical), a fourth with the
floor (input) vertical PSD the predictions come from, and a box with the ISO 2631-1 metrics and
health zone of the patient. Above the usable band limit (``band_limit_hz``: 0.4 fs below 200 Hz,
see :mod:`npts_roll.iso2631`) the frequency axis is shaded: the metrics do not cover it and a
real IMU's anti-alias filter is already rolling off there.

The figure is drawn with matplotlib's object API (``Figure`` + ``FigureCanvasAgg``), not pyplot:
no global state, no GUI backend selection, and a cheaper import. :class:`ReportWorker` draws it in
a forked process, so that importing matplotlib and loading its fonts (about a second on a busy
2-core machine) overlaps the replay's own work instead of adding to it.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import traceback
from collections.abc import Mapping
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from .spectra import Spectrum

PANELS = (
    ("npts_vertical", "(a) NPTS, vertical", "PSD [(m/s$^2$)$^2$/Hz]"),
    ("npts_roll", "(b) NPTS, roll", "PSD [(rad/s$^2$)$^2$/Hz]"),
    ("patient_vertical", "(c) patient, vertical", "PSD [(m/s$^2$)$^2$/Hz]"),
)
#: The input panel, drawn when the floor spectrum is among the predicted ones.
FLOOR_PANEL = ("floor_vertical", "(d) floor, vertical (input)", "PSD [(m/s$^2$)$^2$/Hz]")
#: Rows of the metrics box: (axis key, label).
METRIC_ROWS = (("patient_vertical", "patient vertical"), ("patient_lateral", "patient lateral"))


def metrics_text(metrics: Mapping[str, Mapping[str, Any] | None], band_limit_hz: float | None) -> str:
    """The ISO 2631-1 box: a_w, VDV, MTVV and health zone per axis, and the band they cover."""
    lines = ["ISO 2631-1 (indicators, adult-derived)"]
    for key, label in METRIC_ROWS:
        m = metrics.get(key)
        if not m:
            lines.append(f"{label}: not evaluated")
            continue
        lines.append(
            f"{label} ({m['weighting']}): a_w {m['a_w_rms_m_s2']:.3g} m/s$^2$, VDV {m['vdv_m_s175']:.3g} m/s$^{{1.75}}$, "
            f"MTVV {m['mtvv_exp_m_s2']:.3g} m/s$^2$, zone {m['health_zone']}"
        )
    if band_limit_hz is None:
        lines.append("band: not evaluated")
    else:
        full = band_limit_hz >= 80.0
        lines.append(f"band 0.5-{band_limit_hz:.3g} Hz" + ("" if full else " (band-limited: less than 0.5-80 Hz)"))
    return "\n".join(lines)


def plot_report(
    path: str | Path,
    predicted: dict[str, Spectrum],
    measured: dict[str, Spectrum] | None = None,
    *,
    title: str = "",
    before: dict[str, Spectrum] | None = None,
    fmax_hz: float = 40.0,
    metrics: Mapping[str, Mapping[str, Any] | None] | None = None,
    band_limit_hz: float | None = None,
) -> Path:
    """PSD panels (the floor's too when given); measured spectra overlaid, a 'before' prediction for fits.

    ``metrics`` (summary.json's ``iso2631``) adds the ISO 2631-1 box; ``band_limit_hz`` shades the
    frequencies above it. The axis ends at ``fmax_hz`` or at Nyquist, whichever is lower.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    panels = list(PANELS) + ([FLOOR_PANEL] if FLOOR_PANEL[0] in predicted else [])
    nyquist = min((s.freq_hz[-1] for s in predicted.values()), default=fmax_hz)
    fmax_hz = min(fmax_hz, float(nyquist))
    box = metrics is not None
    fig = Figure(figsize=(8, 2.6 * len(panels) + (1.1 if box else 0.0)), dpi=100)
    axes = fig.subplots(len(panels), 1, sharex=True)
    for ax, (key, label, ylabel) in zip(axes, panels, strict=True):
        curves = []
        if before and key in before:
            curves.append((before[key], dict(color="0.6", lw=1.0, ls="--", label="model, before fit")))
        if key in predicted:
            label = "floor IMU, conditioned" if key == FLOOR_PANEL[0] else ("model, fitted" if before else "model")
            curves.append((predicted[key], dict(color="C0", lw=1.4, label=label)))
        if measured and key in measured:
            curves.append((measured[key], dict(color="C3", lw=1.0, alpha=0.8, label="measured")))
        for spectrum, style in curves:
            # Only what is shown (cheaper to draw); no DC bin, which mean removal empties.
            keep = (spectrum.freq_hz > 0.0) & (spectrum.freq_hz <= fmax_hz * 1.05)
            ax.semilogy(spectrum.freq_hz[keep], spectrum.psd[keep], **style)
        ax.set_title(label, loc="left", fontsize=10)
        ax.set_ylabel(ylabel)
        if band_limit_hz is not None and band_limit_hz < fmax_hz:
            ax.axvspan(band_limit_hz, fmax_hz, color="0.85", zorder=0,
                       label=f"above the {band_limit_hz:.3g} Hz band limit")
        ax.set_xlim(0.0, fmax_hz)
        ax.grid(True, which="major", alpha=0.3)
        if curves:
            ax.legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("frequency [Hz]")
    if title:
        fig.suptitle(title, fontsize=11)
    height_in = fig.get_figheight()
    bottom = (1.1 + 0.45) / height_in if box else 0.45 / height_in
    if metrics is not None:
        fig.text(0.02, 0.01, metrics_text(metrics, band_limit_hz), fontsize=8, family="monospace", va="bottom")
    fig.subplots_adjust(left=0.12, right=0.97, top=1.0 - (0.6 if title else 0.35) / height_in, bottom=bottom,
                        hspace=0.35)
    out = Path(path)
    FigureCanvasAgg(fig).print_png(out)
    return out


def _worker(conn: Connection) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        warm = Figure(figsize=(1, 1))  # load fonts and the Agg renderer while the parent computes
        warm.add_subplot().semilogy([1, 2], [1, 10])
        FigureCanvasAgg(warm).draw()
        request = conn.recv()
        if request is None:
            return
        args, kwargs = request
        plot_report(*args, **kwargs)
        conn.send(None)
    except Exception:  # report the failure to the parent rather than die silently
        conn.send(traceback.format_exc())
    finally:
        conn.close()


class ReportWorker:
    """A forked process that draws one report: ``start()`` early, ``submit()``, then ``wait()``.

    Falls back to drawing in-process where fork is unavailable.
    """

    def __init__(self) -> None:
        self._proc: Any = None
        self._conn: Connection | None = None
        self._inline: tuple[tuple[Any, ...], dict[str, Any]] | None = None

    def start(self) -> ReportWorker:
        if "fork" in mp.get_all_start_methods():
            ctx = mp.get_context("fork")
            parent, child = ctx.Pipe()
            self._proc = ctx.Process(target=_worker, args=(child,), daemon=True)
            self._proc.start()
            child.close()
            self._conn = parent
        return self

    def submit(self, *args: Any, **kwargs: Any) -> None:
        if self._conn is None:
            self._inline = (args, kwargs)
            return
        self._conn.send((args, kwargs))

    def wait(self, timeout_s: float = 120.0) -> None:
        """Block until the figure is written; raise RuntimeError if drawing it failed."""
        if self._conn is None:
            if self._inline is not None:
                plot_report(*self._inline[0], **self._inline[1])
            return
        try:
            if not self._conn.poll(timeout_s):
                raise RuntimeError(f"the report was not drawn within {timeout_s} s")
            error = self._conn.recv()
        except EOFError:
            error = "the report process ended without drawing"
        finally:
            self._conn.close()
            self._proc.join(timeout=5)
        if error:
            raise RuntimeError(f"drawing the report failed: {error}")

    def cancel(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.send(None)
            self._conn.close()
            self._proc.join(timeout=5)
            self._conn = None
