"""Helpers of the campaign tests (test_batch*.py): the CLI as a user runs it, and campaign.csv read back."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: campaign.csv column -> where the single replay's summary.json has the same number.
FROM_SUMMARY = {
    "duration_s": ("record_duration_s",),
    "rate_hz": ("fs_hz",),
    "messages_read": ("messages_read",),
    "answered": ("answered",),
    "band_limit_hz": ("band_limit_hz",),
    "floor_vertical_rms_m_s2": ("floor_vertical_rms_m_s2",),
    "patient_vertical_a_w_rms_m_s2": ("iso2631", "patient_vertical", "a_w_rms_m_s2"),
    "patient_vertical_vdv_m_s175": ("iso2631", "patient_vertical", "vdv_m_s175"),
    "patient_vertical_mtvv_exp_m_s2": ("iso2631", "patient_vertical", "mtvv_exp_m_s2"),
    "patient_vertical_crest_factor": ("iso2631", "patient_vertical", "crest_factor"),
    "patient_lateral_a_w_rms_m_s2": ("iso2631", "patient_lateral", "a_w_rms_m_s2"),
    "psd_patient_vertical_peak_hz": ("psd_peak_hz", "patient_vertical"),
    "psd_npts_roll_peak_hz": ("psd_peak_hz", "npts_roll"),
    "measured_psd_npts_vertical_peak_hz": ("measured_psd_peak_hz", "npts_vertical"),
}


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "npts_roll.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


def read_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def dig(doc: dict[str, object], keys: tuple[str, ...]) -> object:
    value: object = doc
    for k in keys:
        value = value[k]  # type: ignore[index]
    return value
