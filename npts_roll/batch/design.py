"""``design.csv`` and ``design.png``: a design study's verdict, the patient's exposure per design
against what it costs in the NPTS's motion.

Per design, over the whole campaign and per road class (the first label, as ``campaign.png``
groups), from the rows of ``campaign.csv`` whose status is ``ok``:

* exposure: the patient's vertical Wk a_w, energy-equivalent over the recordings,
  ``sqrt(sum(a_w_i^2 T_i) / sum(T_i))`` (ISO 2631-1 Sec. 6.4.1: a_w is a time average of the
  square); the VDV of the recordings together, ``(sum VDV_i^4)^(1/4)`` (Sec. 6.3.2: VDV is a
  fourth-power dose); A(8), ``sqrt(sum A(8)_i^2)`` (daily exposures add as energies,
  ISO 2631-1 Annex B / Directive 2002/44/EC);
* cost: the largest range of the NPTS's deflection (its suspension's rattle space) and of the
  patient's displacement on the mattress (the mattress's) over the recordings, a space the design
  must have on every road, and their r.m.s. energy-equivalent as the exposure.

A design is *better* (``pareto``: true) when no other design is at most as high in every one of
a_w, VDV, suspension range and mattress range and lower in one, over the whole campaign: the
trade-off's front, ringed on the figure.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .sweep import Design
from .table import csv_cell
from .task import OK

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: The group of every recording of the campaign, beside the road classes.
ALL = "all"
#: design.csv's columns after the design's name, its parameters and the group.
RESULT_COLUMNS = (
    "recordings", "ok", "duration_s",
    "patient_vertical_a_w_rms_m_s2", "patient_vertical_vdv_m_s175", "patient_a8_m_s2",
    "npts_deflection_range_m", "mattress_deflection_range_m", "npts_deflection_rms_m", "mattress_deflection_rms_m",
    "pareto",
)
#: What decides the front: lower is better in each.
FRONT_KEYS = ("patient_vertical_a_w_rms_m_s2", "patient_vertical_vdv_m_s175", "npts_deflection_range_m",
              "mattress_deflection_range_m")


def _num(value: Any) -> float | None:
    """A cell as a finite float (rows reused from an earlier table are text), else None."""
    if value is None or value == "" or isinstance(value, bool):
        return None
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _aggregate(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if r.get("status") == OK]
    out: dict[str, Any] = {"recordings": len(rows), "ok": len(ok)}
    t = [_num(r.get("duration_s")) for r in ok]
    out["duration_s"] = sum(x for x in t if x is not None) if ok else None

    def energy(key: str) -> float | None:
        pairs = [(v, d) for r, d in zip(ok, t, strict=True) if (v := _num(r.get(key))) is not None and d]
        if not pairs or len(pairs) < len(ok):
            return None  # a recording without the number: no campaign figure that leaves it out silently
        return math.sqrt(sum(v * v * d for v, d in pairs) / sum(d for _, d in pairs))

    def combined(key: str, power: float) -> float | None:
        vals = [_num(r.get(key)) for r in ok]
        if not vals or any(v is None for v in vals):
            return None
        return float(sum(v ** power for v in vals if v is not None) ** (1.0 / power))

    def largest(key: str) -> float | None:
        vals = [_num(r.get(key)) for r in ok]
        if not vals or any(v is None for v in vals):
            return None
        return max(v for v in vals if v is not None)

    out["patient_vertical_a_w_rms_m_s2"] = energy("patient_vertical_a_w_rms_m_s2")
    out["patient_vertical_vdv_m_s175"] = combined("patient_vertical_vdv_m_s175", 4.0)
    out["patient_a8_m_s2"] = combined("patient_a8_m_s2", 2.0)
    out["npts_deflection_range_m"] = largest("npts_deflection_range_m")
    out["mattress_deflection_range_m"] = largest("mattress_deflection_range_m")
    out["npts_deflection_rms_m"] = energy("npts_deflection_rms_m")
    out["mattress_deflection_rms_m"] = energy("mattress_deflection_rms_m")
    return out


def _dominates(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    pa, pb = [a[k] for k in FRONT_KEYS], [b[k] for k in FRONT_KEYS]
    return all(x <= y for x, y in zip(pa, pb, strict=True)) and any(x < y for x, y in zip(pa, pb, strict=True))


def design_table(rows: Sequence[Mapping[str, Any]], designs: Sequence[Design], *,
                 label: str | None = None) -> list[dict[str, Any]]:
    """One row per design over the campaign (group ``all``), then per design and road class (``label``'s values)."""
    by_design: dict[str, list[Mapping[str, Any]]] = {d.name: [] for d in designs}
    for r in rows:
        if r.get("design") in by_design:
            by_design[str(r["design"])].append(r)
    groups = [] if label is None else list(dict.fromkeys(
        str(r.get("labels", {}).get(label, "")) for r in rows if r.get("design") in by_design))
    table: list[dict[str, Any]] = []
    for d in designs:
        table.append({"design": d.name, **d.values, "road_class": ALL, **_aggregate(by_design[d.name])})
    overall = list(table)
    complete = [t for t in overall if all(t[k] is not None for k in FRONT_KEYS)]
    for t in overall:
        t["pareto"] = (t in complete and not any(_dominates(o, t) for o in complete if o is not t))
    for d in designs:
        for g in groups:
            members = [r for r in by_design[d.name] if str(r.get("labels", {}).get(label, "")) == g]
            table.append({"design": d.name, **d.values, "road_class": g, **_aggregate(members), "pareto": None})
    return table


def write_design_csv(path: Path, table: Sequence[Mapping[str, Any]], params: Sequence[str]) -> Path:
    names = ["design", *params, "road_class", *RESULT_COLUMNS]
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    with tmp.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=names, restval="", extrasaction="ignore")
        writer.writeheader()
        for row in table:
            writer.writerow({k: csv_cell(v) for k, v in row.items()})
    os.replace(tmp, path)
    return path


#: Exposure panels: (design.csv column, axis label).
EXPOSURE_PANELS = (("patient_vertical_a_w_rms_m_s2", "patient a_w (Wk) [m/s²]"),
                   ("patient_vertical_vdv_m_s175", "patient VDV [m/s^1.75]"),
                   ("patient_a8_m_s2", "patient A(8) [m/s²]"))
#: Cost rows: (design.csv column, axis label); ranges drawn in mm.
COST_ROWS = (("mattress_deflection_range_m", "mattress rattle space (range of q3) [mm]"),
             ("npts_deflection_range_m", "NPTS rattle space (range of deflection s) [mm]"))
#: Designs named beside their point when there are at most this many.
MAX_NAMED = 16


def design_figure(table: Sequence[Mapping[str, Any]], *, title: str = "") -> Figure:
    """Exposure (columns: a_w, VDV, A(8)) against cost (rows: mattress, suspension rattle space) per design.

    Black: each design over the campaign, the front's designs filled and named; coloured, smaller:
    the same designs per road class.
    """
    from matplotlib.figure import Figure

    overall = [t for t in table if t["road_class"] == ALL]
    classes = list(dict.fromkeys(t["road_class"] for t in table if t["road_class"] != ALL))
    colours = {g: f"C{i % 10}" for i, g in enumerate(classes)}
    fig = Figure(figsize=(15, 9), layout="constrained")
    axes = fig.subplots(len(COST_ROWS), len(EXPOSURE_PANELS), squeeze=False)
    for i, (cost, cost_label) in enumerate(COST_ROWS):
        for j, (exposure, exposure_label) in enumerate(EXPOSURE_PANELS):
            ax = axes[i][j]
            for g in classes:
                pts = [(t[cost], t[exposure]) for t in table if t["road_class"] == g
                       and t[cost] is not None and t[exposure] is not None]
                if pts:
                    ax.scatter([1e3 * x for x, _ in pts], [y for _, y in pts], s=14, color=colours[g], alpha=0.7,
                               label=f"road: {g}" if i == 0 and j == 0 else None)
            drawn = [t for t in overall if t[cost] is not None and t[exposure] is not None]
            front = [t for t in drawn if t["pareto"]]
            rest = [t for t in drawn if not t["pareto"]]
            if rest:
                ax.scatter([1e3 * t[cost] for t in rest], [t[exposure] for t in rest], s=40, facecolors="none",
                           edgecolors="k", label="design, whole campaign" if i == 0 and j == 0 else None)
            if front:
                ax.scatter([1e3 * t[cost] for t in front], [t[exposure] for t in front], s=60, color="k",
                           label="design on the front (no other is better in every respect)"
                           if i == 0 and j == 0 else None)
            if len(drawn) <= MAX_NAMED:
                for t in drawn:
                    ax.annotate(str(t["design"]), (1e3 * t[cost], t[exposure]), fontsize=7,
                                xytext=(4, 3), textcoords="offset points",
                                fontweight="bold" if t["pareto"] else "normal")
            ax.set_xlabel(cost_label)
            ax.set_ylabel(exposure_label)
            ax.grid(True, alpha=0.3)
    if any(ax.get_legend_handles_labels()[0] for ax in axes.flat):
        fig.legend(*axes[0][0].get_legend_handles_labels(), loc="outside lower center", ncol=4, fontsize=8)
    fig.suptitle(title or f"Design study: {len(overall)} designs, patient exposure against the NPTS's travel "
                 "(lower left is better)")
    return fig


def plot_design(path: Path, table: Sequence[Mapping[str, Any]]) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    tmp = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")
    FigureCanvasAgg(design_figure(table)).print_png(tmp, metadata={"Title": "npts_roll design study"})
    os.replace(tmp, path)
    return path
