"""The patient's weight offline: ``replay --patient-kg``, the caveat without it, ``--strict``, a
``batch`` manifest column, through the real CLI on real bags in tmp_path.

The reference for the weight's effect is the other way a user has of setting it: a parameters file
with only ``model.m_kg`` changed (the model's patient mass, Table 1's m), replayed the same way.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from npts_roll.core.params import RollParams
from npts_roll.jobs.caveats import STRICT_EXIT
from npts_roll.jobs.makebag import BagSpec, make_bag

BIN = Path(sys.executable).parent
NOT_GIVEN = "patient weight not given: figures for the 2.55 kg manikin"


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "MPLBACKEND": "Agg"}
    return subprocess.run([str(BIN / "npts-roll"), *args], capture_output=True, text=True, timeout=600, env=env)


@pytest.fixture(scope="module")
def long_bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """240 s at 200 Hz (over ISO 2631-1's 227 s, the whole 0.5-80 Hz band) and a params file giving
    the day's exposure (1 h, inside Fig. B.1): a record with no caveat but the patient's weight."""
    root = tmp_path_factory.mktemp("weight")
    bag = root / "drive"
    make_bag(bag, BagSpec(duration_s=240.0, imu_rate_hz=200.0, seed=11, measured=True), RollParams(), command="test")
    params = root / "day.yaml"
    params.write_text("iso.exposure_duration_s: 3600.0\n")
    return bag, params


def _replay(bag: Path, out: Path, *extra: str) -> tuple[subprocess.CompletedProcess[str], dict]:
    r = _cli("replay", str(bag), "--offline", "--out", str(out), "--no-predictions", "--no-plot", *extra)
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").is_file() else {}
    return r, summary


def test_no_weight_is_a_caveat_that_names_the_manikin_and_strict_counts_it(long_bag: tuple[Path, Path],
                                                                              tmp_path: Path) -> None:
    bag, params = long_bag
    r, s = _replay(bag, tmp_path / "none", "--params", str(params), "--strict")
    assert r.returncode == STRICT_EXIT, r.stderr
    assert [c["kind"] for c in s["caveats"]] == ["patient_weight"], s["caveats"]  # the only one
    assert s["caveats"][0]["text"] == NOT_GIVEN
    assert NOT_GIVEN in r.stderr
    assert s["patient"] == {"mass_kg": 2.55, "given": False, "source": "model.m_kg"}
    r, s = _replay(bag, tmp_path / "given", "--params", str(params), "--strict", "--patient-kg", "1.9")
    assert r.returncode == 0, r.stderr
    assert s["caveats"] == [] and s["patient"] == {"mass_kg": 1.9, "given": True, "source": "patient.mass_kg"}
    assert s["settings"]["patient.mass_kg"] == 1.9 and s["model"]["m_kg"] == 1.9


def test_the_weight_is_the_model_mass_and_changes_the_patient_figures(long_bag: tuple[Path, Path],
                                                                        tmp_path: Path) -> None:
    bag, _ = long_bag
    _, light = _replay(bag, tmp_path / "light", "--patient-kg", "0.8")
    ref_params = tmp_path / "m.yaml"
    ref_params.write_text("model.m_kg: 0.8\n")
    _, ref = _replay(bag, tmp_path / "ref", "--params", str(ref_params))
    _, manikin = _replay(bag, tmp_path / "manikin")
    for axis in ("patient_vertical", "patient_lateral"):
        for key in ("a_w_rms_m_s2", "vdv_m_s175", "mtvv_exp_m_s2"):
            assert light["iso2631"][axis][key] == ref["iso2631"][axis][key], (axis, key)  # the same model, bit for bit
    # ...and not the manikin's: the weight moves the mattress mode (sqrt(k/m): 15.9 Hz at 0.8 kg, 8.9 at 2.55).
    assert abs(light["iso2631"]["patient_vertical"]["a_w_rms_m_s2"] /
               manikin["iso2631"]["patient_vertical"]["a_w_rms_m_s2"] - 1) > 0.05
    # model.m_kg set by hand is still not the patient's weight given: the caveat names it.
    assert any(c["text"] == "patient weight not given (patient.mass_kg): figures for model.m_kg = 0.8 kg"
               for c in ref["caveats"])
    assert not any(c["kind"] == "patient_weight" for c in light["caveats"])


@pytest.mark.parametrize("value", ["19", "0.1", "-1", "nan"])
def test_a_weight_out_of_range_is_one_line_and_exit_2(long_bag: tuple[Path, Path], tmp_path: Path, value: str) -> None:
    r, _ = _replay(long_bag[0], tmp_path / "bad", "--patient-kg", value)
    assert r.returncode == 2 and "patient.mass_kg must be 0 (not given) or within [0.3, 10] kg" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "bad" / "summary.json").exists()


def test_a_manifest_column_gives_each_recording_its_weight(long_bag: tuple[Path, Path], tmp_path: Path) -> None:
    bag = long_bag[0]
    manifest = tmp_path / "drives.csv"
    manifest.write_text(f"path,name,patient.mass_kg\n{bag},twins_a,1.9\n{bag},unknown,\n")
    out = tmp_path / "campaign"
    r = _cli("batch", str(manifest), "--out", str(out), "--workers", "1", "--no-predictions", "--no-plot", "--strict")
    assert r.returncode == STRICT_EXIT, r.stderr  # the row without a weight carries the caveat
    with (out / "campaign.csv").open(newline="") as fh:
        rows = {row["name"]: row for row in csv.DictReader(fh)}
    assert (rows["twins_a"]["patient_mass_kg"], rows["twins_a"]["patient_weight_given"]) == ("1.9", "true")
    assert (rows["unknown"]["patient_mass_kg"], rows["unknown"]["patient_weight_given"]) == ("2.55", "false")
    assert "patient_weight" in rows["unknown"]["caveat_kinds"].split()
    assert "patient_weight" not in rows["twins_a"]["caveat_kinds"].split()
    assert NOT_GIVEN in rows["unknown"]["caveats"]
    assert rows["twins_a"]["patient_vertical_a_w_rms_m_s2"] != rows["unknown"]["patient_vertical_a_w_rms_m_s2"]
