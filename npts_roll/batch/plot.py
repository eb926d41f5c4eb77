"""``campaign.png``: the patient's ISO 2631-1 a_w per recording (or per label) against the health
guidance caution zone, and the patient's vertical PSDs overlaid, coloured by label.

The caution zone of ISO 2631-1 Annex B (Eq. B.1) depends on the exposure duration, and each
recording's is its own (``iso.exposure_duration_s``, by default the record's length), so every
point is drawn in front of its own zone, as ``summary.json`` gives it (``hgcz_lower_m_s2``,
``hgcz_upper_m_s2``), and coloured by its zone as :mod:`npts_roll.tools.report` names it.
Matplotlib's object API on Agg, as the report (no pyplot state, headless).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..analysis.iso2631 import ISO_BAND_HZ
from ..analysis.monitoring import SPECTRA
from ..tools.replay import psd_csv_column, read_psd_csv
from .task import OK

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: Marker colour per health zone (ISO 2631-1 Annex B: below, within, above the caution zone).
ZONE_COLOURS = {"below": "tab:green", "caution": "tab:orange", "above": "tab:red"}
#: psd.csv's column of the patient's vertical PSD.
PATIENT_PSD_COLUMN = psd_csv_column("patient_vertical", SPECTRA["patient_vertical"][1])
#: Frequency axis of the PSD panel, as the report's [Hz].
FMAX_HZ = 40.0
#: At most this many entries in a legend; more recordings are drawn but not listed.
MAX_LEGEND = 12
#: Colours of the PSD panel (matplotlib's cycle): more groups than this would share colours, so
#: they are drawn in one colour, unlisted.
N_COLOURS = 10
#: At most this many tick labels under panel (a); more groups get every k-th one.
MAX_TICK_LABELS = 30
#: Longest tick label [characters]; longer names are cut with an ellipsis (campaign.csv has them whole).
TICK_CHARS = 24
#: Caveats are written beside their points when there are at most this many points (more would
#: run into each other); otherwise the legend lists each caveat with its count.
MAX_NOTES = 12


def _patient_psd(psd_csv: Path) -> tuple[np.ndarray, np.ndarray] | None:
    try:
        psd = read_psd_csv(psd_csv)
    except (OSError, ValueError):
        return None
    return (psd["frequency_hz"], psd[PATIENT_PSD_COLUMN]) if PATIENT_PSD_COLUMN in psd else None


def plot_campaign(path: Path, rows: Sequence[Mapping[str, Any]], out_dir: Path, *, label: str | None = None) -> Path:
    """Draw the campaign figure into ``path``; ``label`` groups the recordings (the first label column)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(campaign_figure(rows, out_dir, label=label)).print_png(path)
    return path


def campaign_figure(rows: Sequence[Mapping[str, Any]], out_dir: Path, *, label: str | None = None) -> Figure:
    """The campaign figure (see :func:`plot_campaign`), readable with a few recordings or hundreds."""
    from matplotlib.figure import Figure

    ok = [r for r in rows if r.get("status") == OK]
    def group(r: Mapping[str, Any]) -> str:
        return str(r.get("labels", {}).get(label, "")) if label else str(r["name"])
    groups = list(dict.fromkeys(group(r) for r in ok))
    few = len(groups) <= N_COLOURS
    colours = {g: f"C{i}" if few else "C0" for i, g in enumerate(groups)}
    # Constrained layout: long, rotated tick labels under (a) push (b) down instead of running into it.
    fig = Figure(figsize=(9, 8), dpi=100, layout="constrained")
    ax_aw, ax_psd = fig.subplots(2, 1)
    zones_seen: set[str] = set()
    caveated: list[tuple[float, float, str]] = []
    n_points = sum(1 for r in ok if r.get("patient_vertical_a_w_rms_m_s2") is not None)
    for gi, g in enumerate(groups):
        members = [r for r in ok if group(r) == g and r.get("patient_vertical_a_w_rms_m_s2") is not None]
        offsets = np.linspace(-0.25, 0.25, len(members)) if len(members) > 1 else np.zeros(len(members))
        for x_off, r in zip(offsets, members, strict=True):
            x = gi + float(x_off)
            lo, hi = r.get("patient_vertical_hgcz_lower_m_s2"), r.get("patient_vertical_hgcz_upper_m_s2")
            if lo is not None and hi is not None:
                ax_aw.add_patch(_rect(x, float(lo), float(hi)))
            zone = str(r.get("patient_vertical_health_zone") or "")
            a_w = float(r["patient_vertical_a_w_rms_m_s2"])
            ax_aw.plot([x], [a_w], "o", ms=7,
                       color=ZONE_COLOURS.get(zone, "0.3"), mec="k", mew=0.6,
                       label=None if zone in zones_seen else f"zone: {zone or 'none'}")
            zones_seen.add(zone)
            # A number with a caveat must not read like one without: the caveat is written beside it.
            caveat = caveats(r)
            if caveat:
                caveated.append((x, a_w, caveat))
    _draw_caveats(ax_aw, caveated, beside=n_points <= MAX_NOTES)
    ax_aw.add_patch(_rect(-10.0, 1.0, 1.0, label="ISO 2631-1 Annex B caution zone at the record's duration"))
    step = max(1, -(-len(groups) // MAX_TICK_LABELS))  # every k-th, so at most MAX_TICK_LABELS are written
    ticks = list(range(0, len(groups), step))
    ax_aw.set_xticks(ticks)
    rotation = 0 if len(ticks) <= 6 else 30 if len(ticks) <= 12 else 90  # upright, the names of many fit side by side
    ax_aw.set_xticklabels([_short(groups[i]) for i in ticks], rotation=rotation, fontsize=8,
                          ha="right" if rotation == 30 else "center",
                          rotation_mode="anchor" if rotation == 30 else "default")
    ax_aw.set_xlim(-0.6, max(len(groups) - 0.4, 0.6))
    ax_aw.set_yscale("log")
    from matplotlib.ticker import FuncFormatter

    # 0.5, 1, 2 rather than 5x10^-1: the zones are read off in m/s^2. Minor ticks labelled at 2, 3, 5.
    ax_aw.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax_aw.yaxis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}" if f"{v:.0e}"[0] in "235" else ""))
    ax_aw.set_ylabel("patient vertical a_w (Wk) [m/s$^2$]")
    ax_aw.set_xlabel(label or "recording")
    ax_aw.grid(True, which="both", axis="y", alpha=0.3)
    ax_aw.legend(fontsize=8, loc="best")
    failed = len(rows) - len(ok)
    ax_aw.set_title(f"(a) patient a_w, {len(ok)} recordings" + (f" ({failed} failed, not shown)" if failed else ""),
                    loc="left", fontsize=10)
    listed: set[str] = set()
    for r in ok:
        psd = _patient_psd(out_dir / str(r["name"]) / "psd.csv")
        if psd is None:
            continue
        f_hz, p = psd
        keep = (f_hz > 0.0) & (f_hz <= FMAX_HZ * 1.05) & (p > 0.0)
        g = group(r)
        show = few and g not in listed and len(listed) < MAX_LEGEND
        ax_psd.semilogy(f_hz[keep], p[keep], color=colours[g], lw=1.0, alpha=0.8 if few else 0.35,
                        label=_short(g) if show else None)
        listed.add(g)
    ax_psd.set_xlim(0.0, FMAX_HZ)
    ax_psd.set_xlabel("frequency [Hz]")
    ax_psd.set_ylabel("PSD [(m/s$^2$)$^2$/Hz]")
    by = f"by {label or 'recording'}" if few else f"{len(groups)} {'values of ' + label if label else 'recordings'}, " \
        "overlaid in one colour"
    ax_psd.set_title(f"(b) patient, vertical (model), {by}", loc="left", fontsize=10)
    ax_psd.grid(True, alpha=0.3)
    if listed and few:
        ax_psd.legend(fontsize=8, loc="upper right", title=label)
    fig.suptitle("campaign: ISO 2631-1 indicators (adult-derived) and spectra", fontsize=11)
    return fig


def _short(text: str) -> str:
    return text if len(text) <= TICK_CHARS else text[: TICK_CHARS - 1] + "\u2026"


def _draw_caveats(ax: Any, caveated: Sequence[tuple[float, float, str]], *, beside: bool) -> None:
    """A red ring on each qualified point; its caveat beside it, or in the legend with a count."""
    counts: dict[str, int] = {}
    for _, _, caveat in caveated:
        counts[caveat] = counts.get(caveat, 0) + 1
    labelled: set[str] = set()
    for x, a_w, caveat in caveated:
        if beside:
            text = None if labelled else "caveat (see campaign.csv: warnings, rejected, resets)"
            ax.annotate(caveat, (x, a_w), xytext=(9, -3), textcoords="offset points", fontsize=7, color="tab:red")
        else:  # written beside dozens of points they would cover each other
            text = None if caveat in labelled else f"caveat: {caveat} ({counts[caveat]})"
        ax.plot([x], [a_w], "o", ms=13, mfc="none", mec="tab:red", mew=1.2, label=text)
        labelled.add("" if beside else caveat)


def caveats(row: Mapping[str, Any]) -> str:
    """What qualifies a row's metrics, short: a band narrower than ISO 2631-1's, a suspect mounting."""
    out = []
    band = row.get("band_limit_hz")
    if band is not None and float(band) < ISO_BAND_HZ[1]:
        out.append(f"{ISO_BAND_HZ[0]:g}-{float(band):.3g} Hz only")
    if row.get("gravity_check") == "warn":
        out.append("mounting?")
    # Samples left out (non-finite, saturated, duplicate stamps, ...) and integrator restarts (gaps):
    # the metrics cover less than the record.
    if row.get("rejected"):
        out.append(f"{int(row['rejected'])} rejected")
    if row.get("resets"):
        out.append(f"{int(row['resets'])} resets")
    return ", ".join(out)


def _rect(x: float, lo: float, hi: float, *, label: str | None = None) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle((x - 0.06, lo), 0.12, hi - lo, color="tab:orange", alpha=0.25, lw=0, label=label)
