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
from typing import Any

import numpy as np

from ..analysis.iso2631 import ISO_BAND_HZ
from .task import OK

#: Marker colour per health zone (ISO 2631-1 Annex B: below, within, above the caution zone).
ZONE_COLOURS = {"below": "tab:green", "caution": "tab:orange", "above": "tab:red"}
#: psd.csv's column of the patient's vertical PSD.
PATIENT_PSD_COLUMN = "patient_vertical_(m/s^2)^2/Hz"
#: Frequency axis of the PSD panel, as the report's [Hz].
FMAX_HZ = 40.0
#: At most this many entries in a legend; more recordings are drawn but not listed.
MAX_LEGEND = 12


def _patient_psd(psd_csv: Path) -> tuple[np.ndarray, np.ndarray] | None:
    try:
        header = psd_csv.read_text().split("\n", 1)[0].split(",")
        if PATIENT_PSD_COLUMN not in header:
            return None
        data = np.loadtxt(psd_csv, delimiter=",", skiprows=1, ndmin=2)
    except (OSError, ValueError):
        return None
    return data[:, 0], data[:, header.index(PATIENT_PSD_COLUMN)]


def plot_campaign(path: Path, rows: Sequence[Mapping[str, Any]], out_dir: Path, *, label: str | None = None) -> Path:
    """Draw the campaign figure into ``path``; ``label`` groups the recordings (the first label column)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ok = [r for r in rows if r.get("status") == OK]
    def group(r: Mapping[str, Any]) -> str:
        return str(r.get("labels", {}).get(label, "")) if label else str(r["name"])
    groups = list(dict.fromkeys(group(r) for r in ok))
    colours = {g: f"C{i % 10}" for i, g in enumerate(groups)}
    fig = Figure(figsize=(9, 8), dpi=100)
    ax_aw, ax_psd = fig.subplots(2, 1)
    zones_seen: set[str] = set()
    caveated = 0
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
                ax_aw.plot([x], [a_w], "o", ms=13, mfc="none", mec="tab:red", mew=1.2,
                           label=None if caveated else "caveat (see campaign.csv warnings)")
                ax_aw.annotate(caveat, (x, a_w), xytext=(9, -3), textcoords="offset points", fontsize=7,
                               color="tab:red")
                caveated += 1
    ax_aw.add_patch(_rect(-10.0, 1.0, 1.0, label="ISO 2631-1 Annex B caution zone at the record's duration"))
    ax_aw.set_xticks(range(len(groups)))
    ax_aw.set_xticklabels(groups, rotation=30 if len(groups) > 6 else 0, ha="right" if len(groups) > 6 else "center",
                          fontsize=8)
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
        show = g not in listed and len(listed) < MAX_LEGEND
        ax_psd.semilogy(f_hz[keep], p[keep], color=colours[g], lw=1.0, alpha=0.8, label=g if show else None)
        listed.add(g)
    ax_psd.set_xlim(0.0, FMAX_HZ)
    ax_psd.set_xlabel("frequency [Hz]")
    ax_psd.set_ylabel("PSD [(m/s$^2$)$^2$/Hz]")
    ax_psd.set_title("(b) patient, vertical (model), by " + (label or "recording"), loc="left", fontsize=10)
    ax_psd.grid(True, alpha=0.3)
    if listed:
        ax_psd.legend(fontsize=8, loc="upper right", title=label)
    fig.suptitle("campaign: ISO 2631-1 indicators (adult-derived) and spectra", fontsize=11)
    fig.subplots_adjust(left=0.1, right=0.97, top=0.92, bottom=0.08, hspace=0.4)
    FigureCanvasAgg(fig).print_png(path)
    return path


def caveats(row: Mapping[str, Any]) -> str:
    """What qualifies a row's metrics, short: a band narrower than ISO 2631-1's, a suspect mounting."""
    out = []
    band = row.get("band_limit_hz")
    if band is not None and float(band) < ISO_BAND_HZ[1]:
        out.append(f"{ISO_BAND_HZ[0]:g}-{float(band):.3g} Hz only")
    if row.get("gravity_check") == "warn":
        out.append("mounting?")
    return ", ".join(out)


def _rect(x: float, lo: float, hi: float, *, label: str | None = None) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle((x - 0.06, lo), 0.12, hi - lo, color="tab:orange", alpha=0.25, lw=0, label=label)
