"""``npts-roll trips``: the table and one trip's report, from a real journal written in tmp_path."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from npts_roll.analysis.trip import TRIP_AXES, TripExposure
from npts_roll.core.pipeline import Predictions
from npts_roll.io.journal import Journal, TripRecord, trip_id

BIN = Path(sys.executable).parent
FS = 500.0
START_NS = 1_766_000_000_000_000_000  # 2025-12-17 19:33:20 UTC


def _trip(amp: float, seconds: float) -> TripExposure:
    n = int(FS * seconds)
    t = np.arange(n) / FS
    stamps = START_NS + np.round(t * 1e9).astype(np.int64)
    x = amp * np.sin(2 * np.pi * 6.0 * t)
    z = np.zeros(n)
    series = {attr: z for attr, _ in TRIP_AXES.values()}
    series["patient_vertical_m_s2"] = x
    pred = Predictions(stamp_ns=stamps, status=np.zeros(n, dtype=np.int8), npts_lateral_m_s2=z, npts_roll_rate_rad_s=z,
                       npts_roll_acc_rad_s2=z, state=np.zeros((n, 6)), raw=np.zeros((n, 1)), **series)
    trip = TripExposure(FS)
    trip.push(pred)
    return trip


def _write(jdir: Path, trip: TripExposure, start_ns: int, state: str, sessions: int = 1) -> str:
    tid = trip_id(start_ns)
    rec = TripRecord(id=tid, started_wall_ns=start_ns, updated_wall_ns=start_ns + 60 * 10**9,
                     ended_wall_ns=start_ns + 60 * 10**9 if state == "ended" else None,
                     end_reason="ended on request (trip/end)" if state == "ended" else None, state=state,
                     node="/roll_node", settings={"dt_s": 0.001}, exposure=trip.state(), summary=trip.summary(),
                     measured_s=trip.measured_s, wall_s=60.0, sessions=sessions, journal_failures=0)
    s = trip.summary()
    with Journal(jdir) as j:
        for k in range(3):  # three syncs of progress
            j.write(TripRecord(**{**rec.__dict__, "updated_wall_ns": rec.updated_wall_ns - (2 - k) * 10**9}),
                    {"measured_s": s["measured_s"] * (k + 1) / 3, "a_w_rms_m_s2": s["patient"]["a_w_rms_m_s2"],
                     "vdv_m_s175": s["patient"]["vdv_m_s175"] * ((k + 1) / 3) ** 0.25, "a8_m_s2": s["patient"]["a8_m_s2"]})
    return tid


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(BIN / "npts-roll"), "trips", *args], capture_output=True, text=True, timeout=120)


@pytest.fixture
def journal(tmp_path: Path) -> tuple[Path, str, str, TripExposure]:
    jdir = tmp_path / "journal"
    loud = _trip(2.0, 40.0)
    first = _write(jdir, _trip(0.5, 30.0), START_NS, "ended")
    second = _write(jdir, loud, START_NS + 3600 * 10**9, "open", sessions=3)
    return jdir, first, second, loud


def test_the_table_lists_every_trip_with_its_figures_and_caveats(journal: tuple[Path, str, str, TripExposure]) -> None:
    jdir, first, second, loud = journal
    r = _cli(str(jdir))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("id") and "A(8)" in lines[0] and "caveats" in lines[0]
    rows = {line.split()[0]: line for line in lines[2:]}
    assert set(rows) == {first, second}
    p = loud.summary()["patient"]
    row = rows[second]
    assert "2025-12-17 20:33:20" in row  # the start, UTC
    assert "0:00:40" in row  # measured 40 s
    assert f"{p['a_w_rms_m_s2']:.3g}" in row and f"{p['vdv_m_s175']:.3g}" in row and f"{p['a8_m_s2']:.3g}" in row
    assert "3 node sessions" in row and "open (last written" in row
    assert "/too_short" in row and "too short for a verdict" in row  # 40 s: under ISO 2631-1's 227 s
    assert "3 node sessions" not in rows[first]


def test_a_report_is_a_figure_and_json_with_the_journal_numbers(journal: tuple[Path, str, str, TripExposure],
                                                                tmp_path: Path) -> None:
    jdir, _, second, loud = journal
    out = tmp_path / "report"
    r = _cli(str(jdir), "--report", second, "--out", str(out))
    assert r.returncode == 0, r.stderr
    data = json.loads((out / f"trip_{second}.json").read_text())
    png = (out / f"trip_{second}.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert data["id"] == second and data["state"] == "open" and data["sessions"] == 3
    assert data["summary"]["patient"]["a8_m_s2"] == pytest.approx(loud.summary()["patient"]["a8_m_s2"])
    assert data["reference_values"]["action_a8_m_s2"] == 0.5 and data["reference_values"]["limit_vdv_m_s175"] == 21.0
    assert len(data["progress"]) == 3
    assert any("recumbent" in c for c in data["caveats"])
    # The figure says the trip's own caveats in its red box and its PNG metadata (40 s: too short
    # for a verdict; three sessions; still open), the notes every trip has only in its footer.
    from PIL import Image

    from npts_roll.jobs.report import CAVEATS_KEY

    shown = json.loads(Image.open(out / f"trip_{second}.png").text[CAVEATS_KEY])
    assert "3 node sessions" in shown and "too short for a verdict: provisional" not in shown  # said at length:
    assert sum(c.startswith("only 40.0 s measured") for c in shown) == 1
    assert any(c.startswith("open (last written") for c in shown)
    assert not any("recumbent" in c for c in shown)
    assert data["summary"]["patient"]["health_zone"] == "too_short"
    latest = _cli(str(jdir), "--report", "latest", "--out", str(tmp_path / "latest"))
    assert latest.returncode == 0 and (tmp_path / "latest" / f"trip_{second}.json").is_file()


def test_user_errors_are_one_line_and_exit_2(journal: tuple[Path, str, str, TripExposure], tmp_path: Path) -> None:
    jdir = journal[0]
    for args, text in (((str(tmp_path / "nowhere"),), "no trip journal here"),
                       ((str(jdir), "--report", "20000101T000000.000Z", "--out", str(tmp_path / "o")), "no trip"),
                       ((str(jdir), "--report", "latest"), "--report needs --out"),
                       ((str(jdir), "--out", str(tmp_path)), "--out goes with --report")):
        r = _cli(*args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and text in r.stderr, r.stderr
        assert "Traceback" not in r.stderr
