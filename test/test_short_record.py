"""A record too short for an ISO 2631-1 verdict gets no zone in any field, wherever it is read.

ISO 2631-1:1997 clause 5.5 (note) asks for 227 s of record before a verdict; a 2 s record is
replayed through the real CLI, batched, and kept as a trip in a real journal, and every field
whose name says "zone" is checked: "too_short" or empty, never "below", "caution", "above" or
one of the Directive's zones.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from npts_roll.analysis.trip import TRIP_AXES, TripExposure
from npts_roll.core.params import RollParams
from npts_roll.core.pipeline import Predictions
from npts_roll.io.journal import Journal, TripRecord, trip_id
from npts_roll.jobs.makebag import BagSpec, make_bag

BIN = Path(sys.executable).parent
#: Every zone word a verdict could carry (ISO 2631-1 Annex B; Directive 2002/44/EC Art. 3).
VERDICTS = {"below", "caution", "above", "below_action", "above_action", "above_limit"}


def _zones(tree: Any, path: str = "") -> Iterator[tuple[str, Any]]:
    if isinstance(tree, Mapping):
        for k, v in tree.items():
            yield from _zones(v, f"{path}.{k}")
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            yield from _zones(v, f"{path}[{i}]")
    elif "zone" in path.rsplit(".", 1)[-1]:
        yield path, tree


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "MPLBACKEND": "Agg"}
    return subprocess.run([str(BIN / "npts-roll"), *args], capture_output=True, text=True, timeout=300, env=env)


def test_a_two_second_record_has_no_zone_in_summary_json_or_campaign_csv(tmp_path: Path) -> None:
    bag = tmp_path / "short"
    # 2 s of the synthetic road at 8 times the paper's roughness: loud enough that every
    # comparison, made, would say "above" (it did: health_zone_rms and _vdv were "above").
    make_bag(bag, BagSpec(duration_s=2.0, imu_rate_hz=500.0, seed=3, measured=True), RollParams(), command="test")
    out = tmp_path / "replay"
    r = _cli("replay", str(bag), "--offline", "--out", str(out), "--no-predictions", "--no-plot")
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    zones = dict(_zones(summary))
    assert {".iso2631.patient_vertical.health_zone", ".iso2631.patient_vertical.health_zone_rms",
            ".iso2631.patient_vertical.health_zone_vdv", ".exposure_limits.eu_zone"} <= set(zones)
    assert all(v in ("too_short", None) for v in zones.values()), zones
    batch = tmp_path / "campaign"
    r = _cli("batch", str(bag), "--out", str(batch), "--workers", "1", "--no-plot", "--no-predictions")
    assert r.returncode == 0, r.stderr
    with (batch / "campaign.csv").open(newline="") as fh:
        (row,) = list(csv.DictReader(fh))
    cells = {k: v for k, v in row.items() if "zone" in k}
    assert {"patient_vertical_health_zone", "patient_eu_zone"} <= set(cells)
    assert all(v in ("too_short", "") for v in cells.values()), cells
    assert not VERDICTS & set(row.values())


def test_a_two_second_trip_has_no_zone_in_the_trips_table(tmp_path: Path) -> None:
    fs, n = 500.0, 1000
    t = np.arange(n) / fs
    start_ns = 1_766_000_000_000_000_000
    z = np.zeros(n)
    series = {attr: z for attr, _ in TRIP_AXES.values()}
    series["patient_vertical_m_s2"] = 20.0 * np.sin(2 * np.pi * 6.0 * t)  # a_w about 13 m/s^2: "above", were it judged
    pred = Predictions(stamp_ns=start_ns + np.round(t * 1e9).astype(np.int64), status=np.zeros(n, dtype=np.int8),
                       npts_lateral_m_s2=z, npts_roll_rate_rad_s=z, npts_roll_acc_rad_s2=z, state=np.zeros((n, 6)),
                       raw=np.zeros((n, 1)), **series)
    trip = TripExposure(fs)
    trip.push(pred)
    tid = trip_id(start_ns)
    with Journal(tmp_path) as j:
        j.write(TripRecord(id=tid, started_wall_ns=start_ns, updated_wall_ns=start_ns + 2 * 10**9,
                           ended_wall_ns=start_ns + 2 * 10**9, end_reason="ended on request (trip/end)", state="ended",
                           node="/roll_node", settings={}, exposure=trip.state(), summary=trip.summary(),
                           measured_s=trip.measured_s, wall_s=2.0, sessions=1, journal_failures=0))
    r = _cli("trips", str(tmp_path))
    assert r.returncode == 0, r.stderr
    row = next(line for line in r.stdout.splitlines() if line.startswith(tid))
    words = set(row.replace("/", " ").split())
    assert "too_short/too_short" in row and not VERDICTS & words, row
    assert all(v in ("too_short", None) for v in dict(_zones(trip.summary())).values())
