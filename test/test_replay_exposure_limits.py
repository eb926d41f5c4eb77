"""The offline replay's summary.json carries the trips' figures (exposure_limits), consistent with its
own ISO 2631-1 section: A(8) is the highest axis' a_w times sqrt(T / 8 h), the total value Eq. (10)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def test_offline_summary_has_the_exposure_limits(tmp_path: Path) -> None:
    out = tmp_path / "out"
    r = subprocess.run([str(BIN / "npts-roll"), "replay", str(REPO / "bags" / "arterial_small"), "--offline",
                        "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    lim, iso = s["exposure_limits"], s["iso2631"]
    v, lat = iso["patient_vertical"], iso["patient_lateral"]
    # No gap in this bag: the trip accumulator's weighting sees the same record as the replay's meters.
    assert lim["measured_s"] == pytest.approx(v["duration_s"])
    assert lim["a8_m_s2"] == pytest.approx(max(v["a_w_rms_m_s2"], lat["a_w_rms_m_s2"])
                                           * math.sqrt(v["duration_s"] / 28800.0), rel=1e-9)
    assert lim["total_value_m_s2"] == pytest.approx(math.hypot(v["a_w_rms_m_s2"], lat["a_w_rms_m_s2"]), rel=1e-9)
    assert lim["total_vdv_m_s175"] == pytest.approx((v["vdv_m_s175"] ** 4 + lat["vdv_m_s175"] ** 4) ** 0.25, rel=1e-9)
    assert lim["eu_zone"] == "too_short"  # 60 s: under ISO 2631-1's 227 s, no zone, the Directive's included
    assert "recumbent" in lim["k_factors"]
    # campaign.csv carries the same figures under patient_* (batch/task.py summary_columns).
    from npts_roll.batch.task import EXPOSURE_LIMIT_KEYS, summary_columns

    cols = summary_columns(s, out / "psd.csv")
    for key in ("total_vdv_m_s175", "time_to_action_s", "floor_to_patient_vertical_rms_ratio"):
        assert key in EXPOSURE_LIMIT_KEYS
    assert {f"patient_{k}": cols[f"patient_{k}"] for k in EXPOSURE_LIMIT_KEYS} == \
        {f"patient_{k}": lim[k] for k in EXPOSURE_LIMIT_KEYS}
    assert cols["patient_floor_to_patient_vertical_rms_ratio"] > 0
