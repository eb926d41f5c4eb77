"""What qualifies a run's numbers, from its summary: the caveats a report, a table and ``--strict`` share.

A number that looks clean but stands on a wrong mounting, a record too short for ISO 2631-1, a
band narrower than the standard's, channels not measured, clipped samples or gaps is the worst
output there is: a silent wrong number. :func:`caveats` reads them all from the summary dict of
an offline replay (``summary.json``), so report.png, campaign.csv, campaign.png and the exit
status of ``--strict`` say the same thing, in the same words.

Kinds (:data:`KINDS`), in the order they are listed:

* ``mounting``: gravity is not on vehicle up with the configured mounting (the check's advice);
* ``gravity``: the check could not be made, or the mean specific force is not g (a unit error);
* ``short_record``: shorter than ISO 2631-1's minimum duration (clause 5.5): provisional values;
* ``caution_zone``: the exposure is outside Fig. B.1's 10 min .. 24 h, its nearer end is used;
* ``low_rate``: the metrics cover less than 0.5-80 Hz, or none at all (below 20 Hz);
* ``missing_channels``: outputs not measured (no gyro, a single-axis accelerometer);
* ``clipping``: samples at the saturation limit, rejected;
* ``gaps``: model restarts (gaps, backward jumps, divergence) and samples not usable
  (non-finite, duplicate or out-of-order stamps, not decodable);
* ``patient_weight``: the patient's weight was not given (``patient.mass_kg``): the numbers are
  for ``model.m_kg``, Table 1's manikin, and the caveat names that weight.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

from ..analysis.iso2631 import HGCZ_MAX_DURATION_S, HGCZ_MIN_DURATION_S, ISO_BAND_HZ, MIN_DURATION_S
from ..core import patient

KINDS: Final = ("mounting", "gravity", "short_record", "caution_zone", "low_rate", "missing_channels", "clipping",
                "gaps", "patient_weight")
#: Exit status of ``replay --offline --strict`` and ``batch --strict`` when any caveat holds: the
#: outputs are written, but their numbers are qualified (docs/cli.md, exit status table).
STRICT_EXIT: Final = 3


@dataclass(frozen=True)
class Caveat:
    """One thing that qualifies the numbers of a run: its kind (:data:`KINDS`) and one line."""

    kind: str
    text: str

    def __str__(self) -> str:
        kind = self.kind.replace("_", " ")
        return self.text if self.text.startswith(kind) else f"{kind}: {self.text}"


def caveats(summary: Mapping[str, Any]) -> list[Caveat]:
    """Every caveat of an offline replay's summary, in :data:`KINDS` order."""
    out: list[Caveat] = []
    out += _gravity(summary.get("gravity_check"))
    out += _iso(summary.get("iso2631") or {}, summary.get("record_duration_s"))
    band = summary.get("band_limit_hz")
    if band is None and "band_limit_hz" in summary:
        out.append(Caveat("low_rate", f"no ISO 2631-1 metrics: the record is at {_g(summary.get('fs_hz'))} Hz, "
                          "below the 20 Hz the weighting needs"))
    elif band is not None and float(band) < ISO_BAND_HZ[1]:
        out.append(Caveat("low_rate", f"ISO 2631-1 metrics cover {ISO_BAND_HZ[0]:g}-{float(band):.3g} Hz only, not "
                          f"{ISO_BAND_HZ[0]:g}-{ISO_BAND_HZ[1]:g} Hz (the IMU's rate)"))
    channels = summary.get("measured_channels") or {}
    missing = [c for c in ("heave", "sway", "roll") if channels.get(c) is False]
    if missing:
        outputs = ", ".join(channels.get("outputs_not_measured") or ())
        out.append(Caveat("missing_channels", f"{', '.join(missing)} not measured, so no {outputs}"))
    rejected = dict(summary.get("rejected") or {})
    if rejected.get("saturated"):
        out.append(Caveat("clipping", f"{rejected['saturated']} samples at the saturation limit, rejected"))
    out += _gaps(summary.get("resets") or {}, rejected, summary.get("decode_rejected") or {})
    weight = patient.caveat_text(summary.get("settings"))  # a summary without its settings cannot tell
    if weight is not None:
        out.append(Caveat("patient_weight", weight))
    return out


def texts(found: Sequence[Caveat]) -> list[str]:
    """One line per caveat, as report.png, campaign.csv and stderr write them."""
    return [str(c) for c in found]


def _g(value: Any) -> str:
    return f"{float(value):.4g}" if isinstance(value, (int, float)) else "?"


def _gravity(check: Any) -> list[Caveat]:
    if not isinstance(check, Mapping):
        return [Caveat("gravity", "gravity not checked: no usable accelerometer samples")]
    if check.get("ok"):
        return []
    message = str(check.get("message") or "")
    if check.get("checked") is False or not check.get("suggestion"):
        return [Caveat("gravity", message)]
    return [Caveat("mounting", message)]


def _iso(iso: Mapping[str, Any], duration_s: Any) -> list[Caveat]:
    rows = [m for m in iso.values() if isinstance(m, Mapping)]
    out = []
    if any(m.get("provisional") for m in rows):
        d = rows[0].get("duration_s", duration_s)
        out.append(Caveat("short_record", f"{_g(d)} s is shorter than the {MIN_DURATION_S:g} s ISO 2631-1 clause 5.5 "
                          "asks for a verdict: the values are provisional, the health zone is 'too short'"))
    clamped = [m for m in rows if m.get("hgcz_clamped")]
    if clamped:
        t = float(clamped[0].get("exposure_duration_s") or 0.0)
        end = "10 min" if t < HGCZ_MIN_DURATION_S else "24 h"
        out.append(Caveat("caution_zone", f"the exposure of {t:.4g} s is outside ISO 2631-1 Fig. B.1 "
                          f"({HGCZ_MIN_DURATION_S / 60:g} min to {HGCZ_MAX_DURATION_S / 3600:g} h): the caution zone "
                          f"drawn is the one at {end} (set iso.exposure_duration_s for the day's exposure)"))
    return out


def _gaps(resets: Mapping[str, Any], rejected: Mapping[str, Any], decode: Mapping[str, Any]) -> list[Caveat]:
    restarts = {k: int(v) for k, v in resets.items() if v}
    dropped = {k: int(v) for k, v in rejected.items() if v and k != "saturated"}
    undecodable = sum(int(v) for v in decode.values() if v)
    if not (restarts or dropped or undecodable):
        return []
    parts = []
    if restarts:
        parts.append("model restarted: " + ", ".join(f"{k} {v}" for k, v in restarts.items()))
    if dropped:
        parts.append("samples rejected: " + ", ".join(f"{k} {v}" for k, v in dropped.items()))
    if undecodable:
        parts.append(f"{undecodable} messages not decodable")
    return [Caveat("gaps", "; ".join(parts) + ": the metrics cover less than the record")]
