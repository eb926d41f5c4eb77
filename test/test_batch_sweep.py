"""Design studies (``batch --sweep``) and resume that does no work twice, through the real CLI on a
real LocalCluster; the NPTS's motion numbers against predictions.mcap decoded by rosbags itself."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from batch_helpers import FROM_SUMMARY, REPO, cli, dig, read_rows
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from npts_roll.analysis.motion import MotionMeter
from npts_roll.core.params import RollParams
from npts_roll.jobs.makebag import BagSpec, make_bag

MOTION = ("npts_deflection_rms_m", "npts_deflection_range_m", "mattress_deflection_rms_m",
          "mattress_deflection_range_m", "npts_roll_rms_rad", "npts_roll_range_rad")


def bag(path: Path, seed: int, road: str = "C", duration_s: float = 5.0) -> Path:
    make_bag(path, BagSpec(duration_s=duration_s, imu_rate_hz=200.0, seed=seed, measured=False, road_class=road),
             RollParams(), command="test")
    return path


@pytest.fixture(scope="module")
def drives(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("drives")
    bag(root / "a", 1, "C")
    bag(root / "b", 2, "B")
    (root / "drives.csv").write_text("path,road\na,C\nb,B\n")
    return root


def test_motion_meter_in_pieces_equals_numpy_on_the_whole_record() -> None:
    rng = np.random.default_rng(3)
    state = np.column_stack([0.011 + 1e-3 * rng.standard_normal(5000), 1e-2 * rng.standard_normal(5000),
                             0.04 + 2e-3 * np.sin(np.arange(5000) / 30.0), *rng.standard_normal((3, 5000))])
    meter = MotionMeter()
    for piece in np.array_split(state, 7):
        meter.push(piece)
    got = meter.summary()
    for name, col, unit in (("npts_deflection", 0, "m"), ("npts_roll", 1, "rad"), ("mattress_deflection", 2, "m")):
        # np.std is the r.m.s. about the mean; np.ptp the range. Shifted sums: rounding only.
        assert got[f"{name}_rms_{unit}"] == pytest.approx(np.std(state[:, col]), rel=1e-9)
        assert got[f"{name}_range_{unit}"] == np.ptp(state[:, col])
    assert MotionMeter().summary()["npts_deflection_rms_m"] is None


def test_replay_motion_summary_equals_the_state_in_predictions_mcap(drives: Path, tmp_path: Path) -> None:
    run = cli("replay", str(drives / "a"), "--offline", "--out", str(tmp_path / "r"))
    assert run.returncode == 0, run.stderr
    motion = json.loads((tmp_path / "r" / "summary.json").read_text())["npts_motion"]
    store = get_typestore(Stores.ROS2_JAZZY)
    positions = []
    with AnyReader([tmp_path / "r" / "predictions.mcap"]) as reader:
        conns = [c for c in reader.connections if c.topic == "/npts/state"]
        for c, _, raw in reader.messages(connections=conns):
            positions.append(store.deserialize_cdr(raw, c.msgtype).position)  # [s, q2, q3] as published
    p = np.array(positions)
    assert p.shape == (1000, 3)
    for name, col in (("npts_deflection", 0), ("mattress_deflection", 2)):
        assert motion[f"{name}_rms_m"] == pytest.approx(np.std(p[:, col]), rel=1e-9)
        assert motion[f"{name}_range_m"] == pytest.approx(np.ptp(p[:, col]), rel=1e-12)
    # The mattress moves, by millimetres, on a road of class C at 5 s: not a column of zeros.
    assert 1e-4 < motion["mattress_deflection_range_m"] < 0.05


def test_a_sweep_runs_every_recording_under_every_design_each_row_a_single_replay(drives: Path,
                                                                                 tmp_path: Path) -> None:
    out = tmp_path / "study"
    args = ["batch", str(drives / "drives.csv"), "--out", str(out), "--workers", "2", "--no-predictions",
            "--no-plot", "--sweep", "model.k_n_per_m=4000,16000", "--sweep", "c_ns_per_m=30"]
    run = cli(*args)
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout)
    assert (summary["recordings"], summary["designs"], summary["reused"]) == (4, 2, 0)
    header = (out / "campaign.csv").read_text().splitlines()[0].split(",")
    assert header[:7] == ["name", "path", "recording", "design", "road", "model.k_n_per_m", "model.c_ns_per_m"]
    rows = {r["name"]: r for r in read_rows(out / "campaign.csv")}
    assert sorted(rows) == ["a~k_n_per_m=16000~c_ns_per_m=30", "a~k_n_per_m=4000~c_ns_per_m=30",
                            "b~k_n_per_m=16000~c_ns_per_m=30", "b~k_n_per_m=4000~c_ns_per_m=30"]
    soft = rows["a~k_n_per_m=4000~c_ns_per_m=30"]
    assert (soft["recording"], soft["design"], soft["road"]) == ("a", "k_n_per_m=4000,c_ns_per_m=30", "C")
    assert (soft["model.k_n_per_m"], soft["model.c_ns_per_m"]) == ("4000.0", "30.0")

    # Each row is the single replay of its recording with the design's parameters, exactly.
    for k in (4000, 16000):
        params = tmp_path / f"k{k}.yaml"
        params.write_text(f"/**/roll_node:\n  ros__parameters:\n    model.k_n_per_m: {k}.0\n"
                          "    model.c_ns_per_m: 30.0\n")
        single = tmp_path / f"single{k}"
        ref = cli("replay", str(drives / "a"), "--offline", "--out", str(single), "--params", str(params),
                  "--no-predictions")
        assert ref.returncode == 0, ref.stderr
        doc = json.loads((single / "summary.json").read_text())
        row = rows[f"a~k_n_per_m={k}~c_ns_per_m=30"]
        for column, keys in FROM_SUMMARY.items():
            if column.startswith("measured_"):
                continue
            assert float(row[column]) == dig(doc, keys), column
        for column in MOTION:
            assert float(row[column]) == doc["npts_motion"][column], column
    # The softer mattress moves its mode down and travels further (docs/model.md).
    stiff = rows["a~k_n_per_m=16000~c_ns_per_m=30"]
    assert float(soft["mattress_deflection_range_m"]) > float(stiff["mattress_deflection_range_m"])

    # design.csv: per design over the campaign, and per road class, computed here from the rows.
    table = read_rows(out / "design.csv")
    assert [(t["design"], t["road_class"]) for t in table] == [
        ("k_n_per_m=4000,c_ns_per_m=30", "all"), ("k_n_per_m=16000,c_ns_per_m=30", "all"),
        ("k_n_per_m=4000,c_ns_per_m=30", "C"), ("k_n_per_m=4000,c_ns_per_m=30", "B"),
        ("k_n_per_m=16000,c_ns_per_m=30", "C"), ("k_n_per_m=16000,c_ns_per_m=30", "B")]
    for t in table[:2]:
        k = t["model.k_n_per_m"].removesuffix(".0")
        members = [rows[f"{r}~k_n_per_m={k}~c_ns_per_m=30"] for r in "ab"]
        aw = [float(m["patient_vertical_a_w_rms_m_s2"]) for m in members]
        dur = [float(m["duration_s"]) for m in members]
        # ISO 2631-1 6.4.1: a_w is an r.m.s. over time, so recordings combine by their durations.
        assert float(t["patient_vertical_a_w_rms_m_s2"]) == pytest.approx(
            math.sqrt((aw[0] ** 2 * dur[0] + aw[1] ** 2 * dur[1]) / (dur[0] + dur[1])), rel=1e-12)
        vdv = [float(m["patient_vertical_vdv_m_s175"]) for m in members]
        assert float(t["patient_vertical_vdv_m_s175"]) == pytest.approx((vdv[0] ** 4 + vdv[1] ** 4) ** 0.25, rel=1e-12)
        a8 = [float(m["patient_a8_m_s2"]) for m in members]
        assert float(t["patient_a8_m_s2"]) == pytest.approx(math.hypot(*a8), rel=1e-12)
        assert float(t["mattress_deflection_range_m"]) == max(float(m["mattress_deflection_range_m"]) for m in members)
    c_row = next(t for t in table if t["road_class"] == "C" and t["model.k_n_per_m"] == "4000.0")
    assert float(c_row["patient_vertical_a_w_rms_m_s2"]) == float(soft["patient_vertical_a_w_rms_m_s2"])
    assert (out / "design.png").read_bytes()[:4] == b"\x89PNG"

    # Resume per pair: a third design runs only its two pairs; a changed recording only its own rows.
    stamps = {n: (out / n / "summary.json").stat().st_mtime_ns for n in rows}
    more = cli(*[a if a != "model.k_n_per_m=4000,16000" else "model.k_n_per_m=4000,8000,16000" for a in args])
    assert more.returncode == 0, more.stderr
    assert (json.loads(more.stdout)["recordings"], json.loads(more.stdout)["reused"]) == (6, 4)
    assert {n: (out / n / "summary.json").stat().st_mtime_ns for n in rows} == stamps
    shutil.rmtree(drives / "b")
    bag(drives / "b", 5, "B")
    changed = cli(*args)
    assert changed.returncode == 0, changed.stderr
    assert json.loads(changed.stdout)["reused"] == 2
    after = {n: (out / n / "summary.json").stat().st_mtime_ns for n in rows}
    assert sorted(n for n in rows if after[n] != stamps[n]) == ["b~k_n_per_m=16000~c_ns_per_m=30",
                                                                "b~k_n_per_m=4000~c_ns_per_m=30"]


def test_resume_after_sigkill_mid_sweep_runs_only_the_unfinished_pairs(drives: Path, tmp_path: Path) -> None:
    out = tmp_path / "study"
    args = ["batch", str(drives / "a"), "--out", str(out), "--workers", "1", "--no-predictions", "--no-plot",
            "--sweep", "k_n_per_m=4000,6000,8000,12000,16000"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    # A session of its own: the kill reaches the command and its cluster's processes, as a power cut would.
    proc = subprocess.Popen([sys.executable, "-m", "npts_roll.cli.main", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None and not list(out.glob("*/batch.json")):
            time.sleep(0.05)
        assert proc.poll() is None, "the sweep ended before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
    done = sorted(p.parent.name for p in out.glob("*/batch.json"))
    assert 1 <= len(done) < 5
    stamps = {n: (out / n / "summary.json").stat().st_mtime_ns for n in done}
    again = cli(*args)
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["reused"] == len(done)
    assert {n: (out / n / "summary.json").stat().st_mtime_ns for n in done} == stamps
    rows = read_rows(out / "campaign.csv")
    assert len(rows) == 5 and all(r["status"] == "ok" for r in rows)


def test_a_failed_recording_keeps_its_failure_until_its_file_changes_or_retry_failed(drives: Path,
                                                                                     tmp_path: Path) -> None:
    data = next((drives / "a").glob("*.mcap")).read_bytes()
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(data[: len(data) // 3])
    out = tmp_path / "campaign"
    args = ["batch", str(drives / "a"), str(broken), "--out", str(out), "--workers", "1", "--no-predictions",
            "--no-plot"]
    first = cli(*args)
    assert first.returncode == 1, first.stderr
    error = {r["name"]: r for r in read_rows(out / "campaign.csv")}["broken"]["error"]
    assert error
    drawn = (out / "campaign.png").stat().st_mtime_ns
    again = cli(*args)
    assert again.returncode == 1, again.stderr
    assert json.loads(again.stdout)["reused"] == 2
    assert "1 recordings failed before on the same input" in again.stderr and "--retry-failed" in again.stderr
    assert {r["name"]: r for r in read_rows(out / "campaign.csv")}["broken"]["error"] == error
    assert (out / "campaign.png").stat().st_mtime_ns == drawn  # nothing ran, the table is the same: not redrawn
    retried = cli(*args, "--retry-failed")
    assert retried.returncode == 1, retried.stderr
    assert json.loads(retried.stdout)["reused"] == 1
    broken.write_bytes(data)  # mended: its file changed, so it runs, and its failure is forgotten
    mended = cli(*args)
    assert mended.returncode == 0, mended.stderr
    assert json.loads(mended.stdout)["reused"] == 1
    assert not (out / "failures.json").exists()
    assert (out / "campaign.png").stat().st_mtime_ns != drawn
    assert "--retry-failed" in cli("batch", "--help").stdout


def test_a_campaign_without_fit_does_not_import_the_fit() -> None:
    from npts_roll.analysis.identify import DEFAULT_FREE
    from npts_roll.batch.task import FIT_FREE

    assert FIT_FREE == DEFAULT_FREE  # written out in task.py so that the fit's module stays unimported
    probe = ("import sys, npts_roll.cli.batch, npts_roll.batch.task, npts_roll.batch.campaign; "
             "print(sorted(m for m in ('scipy.optimize', 'npts_roll.analysis.identify') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, check=False,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
