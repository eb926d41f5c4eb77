"""The trip record: a table of a journal's trips, and one trip's report (a figure and JSON).

Pure reading of :mod:`npts_roll.io.journal` (``npts-roll trips`` is the front door). The figure is
drawn with matplotlib's object API (``Figure`` + ``FigureCanvasAgg``), headless, as the replay's
report is.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

from ..analysis.exposure_limits import (
    EU_ACTION_A8_M_S2,
    EU_ACTION_VDV_M_S175,
    EU_LIMIT_A8_M_S2,
    EU_LIMIT_VDV_M_S175,
)
from ..analysis.trip import STANDING_NOTES
from ..core.errors import OutputError
from ..io.journal import TripRecord
from .report import CAVEATS_KEY, FigureHead

#: Table columns: header, width.
COLUMNS = (("id", 20), ("start (UTC)", 19), ("patient kg", 10), ("measured", 9), ("wall", 9), ("a_w m/s^2", 9),
           ("VDV m/s^1.75", 12), ("A(8) m/s^2", 10), ("zone", 22), ("caveats", 0))


#: The table's note for a trip under ISO 2631-1's least duration (analysis.iso2631.MIN_DURATION_S).
TOO_SHORT_NOTE = "too short for a verdict: provisional"


def _utc(ns: int) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(ns / 1e9))


def _duration(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _age(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    if seconds < 172800:
        return f"{seconds / 3600:.0f} h"
    return f"{seconds / 86400:.0f} d"


def caveats(record: TripRecord, *, now_ns: int | None = None) -> list[str]:
    """Short notes a reader of the table must see beside the numbers."""
    out: list[str] = []
    s = record.summary
    if record.state == "open":
        age_s = ((now_ns or time.time_ns()) - record.updated_wall_ns) / 1e9
        out.append(f"open (last written {_age(age_s)} ago)")
    elif record.end_reason and record.end_reason.startswith("not resumed"):
        out.append("closed unfinished: " + record.end_reason)
    if record.sessions > 1:
        out.append(f"{record.sessions} node sessions")
    if record.journal_failures:
        out.append(f"{record.journal_failures} journal write failures: totals may miss periods")
    gap = float(s.get("gap_s", 0.0) or 0.0)
    if gap > 1.0:
        out.append(f"{gap:.0f} s not measured")
    counts = s.get("counts", {})
    rejected = sum(v for k, v in counts.items() if k.startswith("rejected."))
    if rejected:
        out.append(f"{rejected} samples rejected")
    rates = s.get("rates_hz", [])
    if rates and min(rates) < 199.8:
        out.append(f"band 0.5-{0.4 * min(rates):.3g} Hz")
    weight = _weight_note(s.get("patient", {}))
    if weight:
        out.append(weight)
    if not record.summary.get("measured_s"):
        out.append("nothing measured")
    elif s.get("provisional"):
        out.append(TOO_SHORT_NOTE)
    return out


def patient_kg(patient: dict[str, Any]) -> str:
    """The weights a trip's totals cover, as the table writes them: ``1.9``, ``1.9/2.1``, ``2.55?``
    (not given: the model's patient mass), ``-`` (a trip recorded before weights were kept)."""
    weights = patient.get("weights_kg")
    if not weights:
        return "-"
    return "/".join(f"{w:g}" for w in weights) + ("" if patient.get("weight_given") else "?")


def _weight_note(patient: dict[str, Any]) -> str:
    if not patient.get("weights_kg") or patient.get("weight_given"):
        return ""
    return "patient weight not given"


def figure_caveats(record: TripRecord) -> list[str]:
    """What the trip's figure shows in its red box: the table's notes and the trip's own caveats,
    without the standing notes every trip has (those are the figure's footer)."""
    own = [c for c in record.summary.get("caveats", []) if c not in STANDING_NOTES]
    # The table's short "too short" and weight notes are said at length among the trip's own.
    return [c for c in caveats(record) if (c != TOO_SHORT_NOTE or not any("clause 5.5" in o for o in own))
            and (c != "patient weight not given" or not any(o.startswith(c) for o in own))] + own


def table(records: list[TripRecord], *, now_ns: int | None = None) -> str:
    """The trips as a fixed-width text table, one line each."""
    head = " ".join(h.ljust(w) if w else h for h, w in COLUMNS)
    lines = [head, "-" * len(head)]
    for r in records:
        p = r.summary.get("patient", {})
        zone = f"{p.get('eu_zone', '-')}/{p.get('health_zone', '-')}"
        cells = [r.id, _utc(r.started_wall_ns), patient_kg(p), _duration(r.measured_s), _duration(r.wall_s),
                 _num(p.get("a_w_rms_m_s2")), _num(p.get("vdv_m_s175")), _num(p.get("a8_m_s2")), zone,
                 "; ".join(caveats(r, now_ns=now_ns)) or "-"]
        lines.append(" ".join(c.ljust(w) if w else c for c, (_, w) in zip(cells, COLUMNS, strict=True)))
    if not records:
        lines.append("(no trips)")
    return "\n".join(lines)


def _num(value: Any) -> str:
    return f"{value:.3g}" if isinstance(value, (int, float)) and math.isfinite(value) else "-"


def report_json(record: TripRecord, progress: list[dict[str, float]]) -> dict[str, Any]:
    """One trip's report as data: the record, its caveats and the reference values it is read against."""
    return {
        "id": record.id,
        "state": record.state,
        "start_utc": _utc(record.started_wall_ns),
        "started_wall_ns": record.started_wall_ns,
        "updated_wall_ns": record.updated_wall_ns,
        "ended_wall_ns": record.ended_wall_ns,
        "end_reason": record.end_reason,
        "node": record.node,
        "sessions": record.sessions,
        "journal_failures": record.journal_failures,
        "measured_s": record.measured_s,
        "wall_s": record.wall_s,
        "patient_kg": patient_kg(record.summary.get("patient", {})),
        "summary": record.summary,
        "caveats": caveats(record) + list(record.summary.get("caveats", [])),
        "reference_values": {
            "source": "Directive 2002/44/EC Art. 3(2) (workers, whole body)",
            "action_a8_m_s2": EU_ACTION_A8_M_S2, "limit_a8_m_s2": EU_LIMIT_A8_M_S2,
            "action_vdv_m_s175": EU_ACTION_VDV_M_S175, "limit_vdv_m_s175": EU_LIMIT_VDV_M_S175,
        },
        "settings": record.settings,
        "progress": progress,
    }


def write_report(record: TripRecord, progress: list[dict[str, float]], out_dir: str | Path) -> tuple[Path, Path]:
    """``trip_<id>.json`` and ``trip_<id>.png`` in ``out_dir`` (created); raises OutputError."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out} is a file, not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create {out}: {exc.strerror or exc}") from None
    data = report_json(record, progress)
    json_path = out / f"trip_{record.id}.json"
    png_path = out / f"trip_{record.id}.png"
    try:
        json_path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
        _figure(record, progress, png_path)
    except OSError as exc:
        raise OutputError(f"cannot write the report into {out}: {exc.strerror or exc}") from None
    return json_path, png_path


def _figure(record: TripRecord, progress: list[dict[str, float]], path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    p = record.summary.get("patient", {})
    title = (f"Trip {record.id} ({record.state}), patient {patient_kg(p)} kg: measured {_duration(record.measured_s)}, "
             f"A(8) {_num(p.get('a8_m_s2'))} m/s², VDV {_num(p.get('vdv_m_s175'))} m/s¹·⁷⁵, "
             f"{p.get('eu_zone', '-')}, health zone {p.get('health_zone', '-')}")
    shown = figure_caveats(record)
    head = FigureHead(title, shown)
    height_in = 7.0 + head.top_in
    fig = Figure(figsize=(8.27, height_in), dpi=110)
    canvas = FigureCanvasAgg(fig)
    head.draw(fig)
    fig.subplots_adjust(top=1.0 - head.top_in / height_in, bottom=0.9 / height_in, hspace=0.15)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    t_min = [p["measured_s"] / 60.0 for p in progress]
    ax1.plot(t_min, [p["a8_m_s2"] for p in progress], label="A(8) (highest patient axis)")
    ax1.plot(t_min, [p["a_w_rms_m_s2"] for p in progress], color="tab:green", label="a_w, patient vertical (Wk)")
    ax1.axhline(EU_ACTION_A8_M_S2, color="tab:orange", ls="--", lw=1, label="EU action value 0.5 m/s²")
    ax1.axhline(EU_LIMIT_A8_M_S2, color="tab:red", ls="--", lw=1, label="EU limit value 1.15 m/s²")
    ax1.set_ylabel("m/s²")
    ax1.legend(fontsize=7, loc="upper left")
    ax2.plot(t_min, [p["vdv_m_s175"] for p in progress], color="tab:purple", label="VDV, patient vertical")
    ax2.axhline(EU_ACTION_VDV_M_S175, color="tab:orange", ls="--", lw=1, label="EU action VDV 9.1")
    ax2.axhline(EU_LIMIT_VDV_M_S175, color="tab:red", ls="--", lw=1, label="EU limit VDV 21")
    ax2.set_ylabel("m/s¹·⁷⁵")
    ax2.set_xlabel("measured time [min] (gaps removed)")
    ax2.legend(fontsize=7, loc="upper left")
    fig.text(0.01, 0.005, "\n".join(STANDING_NOTES), fontsize=6, va="bottom")
    # PNG tEXt chunks, as report.png's: the caveats travel with the image.
    canvas.print_png(path, metadata={"Title": title, CAVEATS_KEY: json.dumps(shown)})
