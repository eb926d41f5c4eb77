"""``npts-roll batch``: campaigns on a real LocalCluster of worker processes, through the real CLI.

Small synthetic bags (make-bag at 200 Hz) keep each run to seconds; one truncated bag stands for
a corrupt recording. Every number of a row is checked against the ``summary.json`` that a single
``npts-roll replay --offline`` of the same recording writes, by field names written out here.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
from batch_helpers import FROM_SUMMARY, REPO, cli, dig, read_rows

from npts_roll.batch.inputs import collect, unique_names
from npts_roll.batch.plot import campaign_figure, caveats, short_names
from npts_roll.core.params import RollParams
from npts_roll.jobs.makebag import BagSpec, make_bag
from npts_roll.jobs.settings import Settings, flat_values

BUNDLED = REPO / "bags" / "arterial_small"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def small_bag(path: Path, seed: int, *, duration_s: float = 10.0, rate_hz: float = 200.0, measured: bool = True) -> Path:
    make_bag(path, BagSpec(duration_s=duration_s, imu_rate_hz=rate_hz, seed=seed, measured=measured), RollParams(),
             command="test")
    return path


def logger_csv(path: Path) -> Path:
    """A data logger's export: 10 s at 200 Hz, heave and sway sines with seeded noise, gravity on +z."""
    rng = np.random.default_rng(7)
    t = np.arange(2000) / 200.0
    az = 9.81 + 0.8 * np.sin(2 * np.pi * 3.0 * t) + 0.05 * rng.standard_normal(t.size)
    ay = 0.3 * np.sin(2 * np.pi * 1.5 * t)
    gx = 0.05 * np.sin(2 * np.pi * 2.0 * t)
    data = np.column_stack([t, np.zeros_like(t), ay, az, gx, np.zeros_like(t), np.zeros_like(t)])
    np.savetxt(path, data, delimiter=",", header="t,ax,ay,az,gx,gy,gz", comments="", fmt="%.9g")
    return path


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("recordings")
    small_bag(root / "small1", 1)
    small_bag(root / "small2", 2)
    shutil.copytree(BUNDLED, root / "arterial")
    data = (BUNDLED / "arterial_small_0.mcap").read_bytes()
    (root / "bad.mcap").write_bytes(data[: len(data) // 3])  # cut short, as a recorder that lost power
    logger_csv(root / "logger.csv")
    return root


def test_inputs_search_directories_and_name_recordings_uniquely_and_stably(tmp_path: Path) -> None:
    root = tmp_path / "campaign"
    for bag in (root / "north" / "drive", root / "south" / "drive"):
        bag.mkdir(parents=True)
        (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
        (bag / "drive_0.mcap").write_bytes(b"")  # inside a rosbag2 directory: not a recording of its own
    (root / "south" / "drive.mcap").write_bytes(b"")
    (root / "logger.csv").write_text("t,ax,ay,az\n0,0,0,9.81\n")
    (root / "manifest.csv").write_text("path,road\nnorth/drive,arterial\n")  # a manifest, not a recording
    (root / ".trash").mkdir()
    (root / ".trash" / "old.mcap").write_bytes(b"")
    (root / "out" / "drive").mkdir(parents=True)
    (root / "out" / "drive" / "x.mcap").write_bytes(b"")  # the campaign's own output
    entries = collect([str(root)], skip=root / "out")
    assert [e.path.relative_to(root).as_posix() for e in entries] == [
        "logger.csv", "north/drive", "south/drive", "south/drive.mcap"]
    values = [flat_values(Settings.defaults())] * len(entries)
    names = unique_names(entries, values)
    assert names[0] == "logger"
    # Three recordings called "drive": each gets a hash of its own path, so names are unique ...
    assert len(set(names)) == 4 and all(n.startswith("drive-") and len(n) == len("drive-") + 8 for n in names[1:])
    # ... and the same whatever the order of the inputs.
    again = collect([str(root / "south"), str(root / "north"), str(root / "logger.csv")])
    by_path = dict(zip([e.path.resolve() for e in again], unique_names(again, values[:3] + values[:1]), strict=True))
    assert [by_path[e.path.resolve()] for e in entries] == names


def test_campaign_on_a_local_cluster_error_row_single_replay_equality_and_resume(recordings: Path, tmp_path: Path) -> None:
    out = tmp_path / "campaign"
    args = ["batch", str(recordings), "--out", str(out), "--workers", "2"]
    run = cli(*args)
    assert run.returncode == 1, run.stderr  # one recording failed, the others completed
    assert "Traceback" not in run.stderr
    summary_line = json.loads(run.stdout)
    assert summary_line == {"recordings": 5, "ok": 4, "failed": 1, "reused": 0, "kept_from_earlier": 0,
                            "with_caveats": summary_line["with_caveats"],
                            "campaign_csv": str(out / "campaign.csv"), "campaign_png": str(out / "campaign.png")}
    rows = {r["name"]: r for r in read_rows(out / "campaign.csv")}
    assert sorted(rows) == ["arterial", "bad", "logger", "small1", "small2"]
    bad = rows["bad"]
    assert bad["status"] == "error" and "bad.mcap" in bad["error"] and "\n" not in bad["error"]
    assert bad["patient_vertical_a_w_rms_m_s2"] == ""
    assert f"bad: error: {bad['error']}" in run.stderr
    for name in ("arterial", "logger", "small1", "small2"):
        assert rows[name]["status"] == "ok" and rows[name]["error"] == ""
        assert {"predictions.mcap", "psd.csv", "report.png", "summary.json", "batch.json"} <= {
            p.name for p in (out / name).iterdir()}
    assert not (out / "bad").exists()  # all or nothing, as the single replay
    assert rows["logger"]["topic"] == "logger.csv" and rows["logger"]["answered"] == "2000"
    measured = "measured_psd_npts_vertical_peak_hz"
    assert rows["arterial"][measured] != "" and rows["logger"][measured] == ""  # a CSV has no body IMUs
    assert (out / "campaign.png").read_bytes()[:8] == PNG_SIGNATURE

    # A row equals the single offline replay of the same recording, exactly.
    single = tmp_path / "single"
    ref = cli("replay", str(recordings / "arterial"), "--offline", "--out", str(single))
    assert ref.returncode == 0, ref.stderr
    summary = json.loads((single / "summary.json").read_text())
    row = rows["arterial"]
    for column, keys in FROM_SUMMARY.items():
        assert float(row[column]) == dig(summary, keys), column
    assert row["patient_vertical_health_zone"] == summary["iso2631"]["patient_vertical"]["health_zone"]
    assert int(row["rejected"]) == sum(summary["rejected"].values())
    # The value at the peak is psd.csv's at the peak's frequency.
    psd = np.loadtxt(single / "psd.csv", delimiter=",", skiprows=1)
    header = (single / "psd.csv").read_text().splitlines()[0].split(",")
    at = np.flatnonzero(np.abs(psd[:, 0] - summary["psd_peak_hz"]["patient_vertical"]) < 1e-6)[0]  # psd.csv: 8 digits
    assert float(row["psd_patient_vertical_peak_m2_s4_per_hz"]) == psd[at, header.index("patient_vertical_(m/s^2)^2/Hz")]
    # And the recording's directory is the single replay's: same spectra, same summary but for timings.
    assert (out / "arterial" / "psd.csv").read_bytes() == (single / "psd.csv").read_bytes()
    batch_summary = json.loads((out / "arterial" / "summary.json").read_text())
    timing = ("wall_s", "real_time_factor")
    assert {k: v for k, v in batch_summary.items() if k not in timing} == {k: v for k, v in summary.items() if k not in timing}

    # Resume: the same command again runs nothing; the corrupt bag's failure is kept, as its file is the same.
    stamps = {n: (out / n / "summary.json").stat().st_mtime_ns for n in ("arterial", "logger", "small1", "small2")}
    again = cli(*args)
    assert again.returncode == 1, again.stderr
    assert json.loads(again.stdout)["reused"] == 5
    assert "1 recordings failed before on the same input" in again.stderr
    assert {n: (out / n / "summary.json").stat().st_mtime_ns for n in stamps} == stamps
    def untimed(table: list[dict[str, str]]) -> list[dict[str, str]]:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in table]

    assert untimed(read_rows(out / "campaign.csv")) == untimed(list(rows.values()))  # complete, and the same

    # A changed input is run again; the others are not.
    shutil.rmtree(recordings / "small2")
    small_bag(recordings / "small2", 3)
    changed = cli(*args)
    assert changed.returncode == 1, changed.stderr
    assert json.loads(changed.stdout)["reused"] == 4
    new = {r["name"]: r for r in read_rows(out / "campaign.csv")}
    new_summary = json.loads((out / "small2" / "summary.json").read_text())
    assert float(new["small2"]["patient_vertical_a_w_rms_m_s2"]) == new_summary["iso2631"]["patient_vertical"]["a_w_rms_m_s2"]
    assert new["small2"]["patient_vertical_a_w_rms_m_s2"] != rows["small2"]["patient_vertical_a_w_rms_m_s2"]
    assert (out / "small1" / "summary.json").stat().st_mtime_ns == stamps["small1"]


def test_manifest_labels_and_per_row_parameters_and_resume_on_a_changed_parameter(
    recordings: Path, tmp_path: Path
) -> None:
    folder = tmp_path / "manifests"
    folder.mkdir()
    (folder / "stiff.yaml").write_text("/**/roll_node:\n  ros__parameters:\n    model.C_ns_per_m: 3000.0\n")
    rel = os.path.relpath(recordings, folder)
    manifest = folder / "drives.csv"

    def write(k_soft: str, road: str = "arterial") -> None:
        manifest.write_text(
            "path,name,road,speed_kmh,K_n_per_m,params\n"
            f"{rel}/small1,base,{road},50,,\n"
            f"{rel}/small1,soft,arterial,50,{k_soft},\n"
            f"{rel}/small2,damped,highway,90,,stiff.yaml\n"
            f"{os.path.relpath(REPO / 'test' / 'data' / 'real', folder)}/test2.bag,jackal,campus,5,,\n"  # ROS 1
            f"{os.path.relpath(REPO / 'test' / 'data' / 'real', folder)}/test1.bag,husky,campus,5,,\n")  # on its side

    write("200000")
    out = tmp_path / "campaign"
    args = ["batch", str(manifest), "--out", str(out), "--workers", "2", "--no-predictions", "--no-plot"]
    run = cli(*args)
    assert run.returncode == 0, run.stderr
    header = (out / "campaign.csv").read_text().splitlines()[0].split(",")
    # The labels, then the settings the rows differ by (a column, a params file), then the results.
    assert header[:8] == ["name", "path", "road", "speed_kmh", "model.K_n_per_m", "model.C_ns_per_m", "status", "error"]
    rows = {r["name"]: r for r in read_rows(out / "campaign.csv")}
    k0, c0 = repr(RollParams().K_n_per_m), repr(RollParams().C_ns_per_m)
    assert [rows[n]["model.K_n_per_m"] for n in ("base", "soft", "damped")] == [k0, "200000.0", k0]
    assert [rows[n]["model.C_ns_per_m"] for n in ("base", "soft", "damped")] == [c0, c0, "3000.0"]
    assert (rows["base"]["road"], rows["soft"]["speed_kmh"], rows["damped"]["road"]) == ("arterial", "50", "highway")
    settings = {n: json.loads((out / n / "summary.json").read_text())["settings"] for n in rows}
    assert settings["base"]["model.K_n_per_m"] == 330000.0 and settings["soft"]["model.K_n_per_m"] == 200000.0
    assert settings["damped"]["model.C_ns_per_m"] == 3000.0
    # The Jackal's 50 Hz IMU: metrics band-limited to 20 Hz (0.4 fs), and the row says so.
    assert (rows["jackal"]["rate_hz"], rows["jackal"]["band_limit_hz"]) == ("50.0", "20.0")
    assert "0.5-20 Hz only" in rows["jackal"]["warnings"]
    # The Husky's IMU lies on its side (gravity on +y): with the default mounting its numbers are
    # suspect, and its row says so in a column of its own, not only in the warnings text.
    assert [rows[n]["gravity_check"] for n in ("base", "jackal", "husky")] == ["ok", "ok", "warn"]
    assert "mounted on its side" in rows["husky"]["warnings"]
    # A softer support moves the vertical mode down (docs/model.md): the override did take effect.
    assert float(rows["soft"]["psd_npts_vertical_peak_hz"]) < float(rows["base"]["psd_npts_vertical_peak_hz"])
    assert rows["soft"]["patient_vertical_a_w_rms_m_s2"] != rows["base"]["patient_vertical_a_w_rms_m_s2"]

    write("250000", road="collector")  # one parameter changed: that row alone runs again; a label, the table
    again = cli(*args)
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["reused"] == 4
    assert json.loads((out / "soft" / "summary.json").read_text())["settings"]["model.K_n_per_m"] == 250000.0
    rows = {r["name"]: r for r in read_rows(out / "campaign.csv")}
    assert (rows["base"]["road"], rows["soft"]["model.K_n_per_m"]) == ("collector", "250000.0")


def test_an_output_directory_that_is_the_recordings_folder_is_refused(tmp_path: Path) -> None:
    # --out the folder searched: the rosbag2 directory "drive" would be its own output directory
    # (and the replay's "not empty, delete it" would point at the recording).
    small_bag(tmp_path / "drive", 1, duration_s=2.0)
    before = sorted(p.name for p in (tmp_path / "drive").iterdir())
    run = cli("batch", str(tmp_path), "--out", str(tmp_path), "--workers", "1")
    assert run.returncode == 2, run.stderr
    assert run.stderr.count("\n") == 1 and "the recording itself; choose an --out outside" in run.stderr
    assert sorted(p.name for p in (tmp_path / "drive").iterdir()) == before
    assert not (tmp_path / "campaign.csv").exists()


@pytest.mark.parametrize(("manifest", "args", "message"), [
    (None, ["missing_dir"], "missing_dir: no such file or directory"),
    ("path,K_n_per_m\n{r}/small1,stiff\n", [], "K_n_per_m must be a double"),
    ("path,road\n{r}/nowhere.mcap,x\n", [], "nowhere.mcap: no such file or directory"),
    ("path,road\n", [], "a header but no recordings"),
    ("path,road\n{r}/small1,x,extra\n", [], "row 1: more cells than columns"),
    ("path,status\n{r}/small1,x\n", [], "column status is a column of campaign.csv"),
    ("path,topic\n{r}/logger.csv,/floor/imu\n", [], "row 1: {r}/logger.csv is a CSV recording, it has no topics"),
    (None, ["small1", "--workers", "0"], "--workers must be at least 1"),
    (None, ["small1", "--memory-limit", "lots"], "--memory-limit: 'lots' is not a size"),
])
def test_usage_errors_are_one_line_and_exit_2(recordings: Path, tmp_path: Path, manifest: str | None,
                                              args: list[str], message: str) -> None:
    inputs = [str(recordings / args[0]), *args[1:]] if args else []
    if manifest is not None:
        (tmp_path / "m.csv").write_text(manifest.format(r=recordings))
        inputs = [str(tmp_path / "m.csv"), *inputs]
    run = cli("batch", *inputs, "--out", str(tmp_path / "out"))
    assert run.returncode == 2
    assert run.stderr.count("\n") == 1 and message.format(r=recordings) in run.stderr and "Traceback" not in run.stderr
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_a_worker_over_its_memory_limit_is_retried_once_then_reported(recordings: Path, tmp_path: Path) -> None:
    # A real cause of worker death. The replay's memory no longer grows with the record (not even
    # with --resample), so no recording is too long for a limit; but a replay's imports alone
    # (numpy, numba and its compiled kernels, rosbags) take some 230 MB, over a 200 MiB limit,
    # while an idle worker (distributed alone, some 60 MB) is under it. Dask's nanny kills the
    # worker (at 95 % of the limit) and restarts it, the scheduler retries each recording once,
    # the worker dies again, and each recording is reported.
    out = tmp_path / "campaign"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "npts_roll.cli.main", "batch", str(recordings / "small1"),
                             str(recordings / "small2"), "--out", str(out), "--workers", "1", "--memory-limit", "200MiB",
                             "--no-plot"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    workers: set[int] = set()  # every worker process the nanny started, seen by pid
    try:
        parent = psutil.Process(proc.pid)
        deadline = time.monotonic() + 240  # four worker starts and deaths: a minute on a loaded machine
        while proc.poll() is None and time.monotonic() < deadline:
            with contextlib.suppress(psutil.Error):  # a child that ended while we looked
                workers |= {c.pid for c in parent.children(recursive=True) if "spawn_main" in " ".join(c.cmdline())}
            time.sleep(0.05)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == 1, err
    rows = {r["name"]: r for r in read_rows(out / "campaign.csv")}
    for name in ("small1", "small2"):
        assert rows[name]["status"] == "error" and "died on every attempt" in rows[name]["error"], rows[name]
    # KilledWorker (the row's "died on every attempt") comes only once a recording's worker died
    # more than allowed-failures (1) times; the restarted workers were seen too (a worker that dies
    # within one 50 ms poll of the process table may be missed on a busy machine, so not all four).
    assert len(workers) >= 2, workers


def test_sigterm_shuts_the_cluster_down_and_leaves_no_process(recordings: Path, tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "npts_roll.cli.main", "batch", str(recordings / "arterial"),
                             str(recordings / "small1"), "--out", str(tmp_path / "out"), "--workers", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        parent = psutil.Process(proc.pid)
        deadline = time.monotonic() + 60
        children: list[psutil.Process] = []
        while time.monotonic() < deadline and len(children) < 2:  # both workers up
            children = [c for c in parent.children(recursive=True) if "spawn_main" in " ".join(c.cmdline())]
            time.sleep(0.2)
        assert len(children) >= 2
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == 143, err
    assert "interrupted by SIGTERM" in err and "Traceback" not in err
    _, alive = psutil.wait_procs(children, timeout=10)
    assert not alive


def test_fit_runs_where_a_recording_holds_measured_imus_and_equals_the_fit_verb(recordings: Path, tmp_path: Path) -> None:
    out = tmp_path / "campaign"
    run = cli("batch", str(recordings / "arterial"), str(recordings / "logger.csv"), str(recordings / "small1"),
              "--out", str(out), "--workers", "2", "--fit", "--no-plot", "--no-predictions")
    assert run.returncode == 0, run.stderr
    rows = {r["name"]: r for r in read_rows(out / "campaign.csv")}
    assert rows["logger"]["fit_status"] == "not measured" and rows["logger"]["fit_K_n_per_m"] == ""
    # 10 s is too short for the fit's 8 segments: refused with its reason, the replay's row kept.
    assert rows["small1"]["status"] == "ok" and rows["small1"]["fit_status"] == "refused"
    assert "32 s" in rows["small1"]["fit_problems"]
    ref = cli("fit", str(recordings / "arterial"), "--json")
    assert ref.returncode == 0, ref.stderr
    fitted = json.loads(ref.stdout)
    assert rows["arterial"]["fit_status"] == "ok"
    for short, name in (("K", "K_n_per_m"), ("C", "C_ns_per_m"), ("k", "k_n_per_m"), ("c", "c_ns_per_m")):
        assert float(rows["arterial"][f"fit_{name}"]) == fitted[short]
    assert float(rows["arterial"]["fit_mode2_hz"]) == fitted["modes_hz"][1]


def test_campaign_figure_names_each_caveat_kind_of_a_row() -> None:
    # A row of this version carries its caveat kinds (jobs/caveats.py); an older table's columns say them too.
    assert caveats({"caveat_kinds": "mounting low_rate"}) == "mounting, low rate"
    assert caveats({"band_limit_hz": 80.0, "gravity_check": "ok"}) == ""
    assert caveats({"band_limit_hz": "12.0053", "gravity_check": "warn", "rejected": "0"}) == "low rate, mounting"
    assert caveats({"band_limit_hz": None, "gravity_check": "not checked"}) == ""

def test_campaign_png_with_200_recordings_rings_the_exceptions_only(tmp_path: Path) -> None:
    """The issue's figure: 204 recordings named by UUIDs at 30 Hz, all band-limited, 3 of them
    mounted wrong and above the zone; red rings were on 201 points and the legend over them."""
    import uuid

    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from npts_roll.batch.plot import plot_campaign
    from npts_roll.jobs.report import read_caveats

    rng = np.random.default_rng(5)
    names = [str(uuid.UUID(int=int(rng.integers(0, 2**62)) << 64 | i)) for i in range(204)]
    odd = {17, 101, 180}
    rows = [{"name": n, "path": f"/data/{n}.bag", "labels": {}, "status": "ok",
             "patient_vertical_a_w_rms_m_s2": 2.5 if i in odd else 0.3 + 0.001 * i,
             "patient_vertical_hgcz_lower_m_s2": 0.9, "patient_vertical_hgcz_upper_m_s2": 1.8,
             "patient_vertical_health_zone": "above" if i in odd else "below",
             "caveat_kinds": "mounting low_rate" if i in odd else "low_rate",
             "caveats": "low rate: ISO 2631-1 metrics cover 0.5-12 Hz only"} for i, n in enumerate(names)]
    short = short_names(names)
    assert len(set(short)) == len(names) and max(len(s) for s in short) <= 10, short[:5]
    assert all(n.startswith(s.rstrip("\u2026")) for n, s in zip(names, short, strict=True))
    fig = campaign_figure(rows, tmp_path)
    FigureCanvasAgg(fig).draw()
    ax = fig.axes[0]
    rings = [ln for ln in ax.lines if ln.get_markeredgecolor() == "tab:red" and ln.get_markerfacecolor() == "none"
             and ln.get_markersize() == 13]
    assert len(rings) == 3  # the exceptions, not every band-limited point
    legend = ax.get_legend()
    assert legend.get_window_extent().x0 >= ax.get_window_extent().x1  # outside the points
    labels = [t.get_text() for t in legend.get_texts()]
    assert "zone: above" in labels and "zone: below" in labels and "caveat (campaign.csv: caveats)" in labels
    assert [t.get_text() for t in ax.texts].count("mounting") == 3  # beside its 3 points, no more
    above = [ln for ln in ax.lines if ln.get_marker() == "^"]
    assert len(above) == 3 and all(ln.get_markerfacecolor() == "tab:red" for ln in above)
    assert "caveat on most points, not ringed: low rate (204 of 204)" in ax.get_title(loc="left")
    path = plot_campaign(tmp_path / "campaign.png", rows, tmp_path)
    lines = read_caveats(path)
    assert lines is not None and len(lines) == 204 and lines[17].startswith(names[17])


def test_a_partial_rerun_merges_campaign_csv_with_the_rows_already_there(recordings: Path, tmp_path: Path) -> None:
    out = tmp_path / "campaign"
    first = cli("batch", str(recordings / "small1"), str(recordings / "small2"), "--out", str(out), "--workers", "1",
                "--no-plot", "--no-predictions")
    assert first.returncode == 0, first.stderr
    before = {r["name"]: r for r in read_rows(out / "campaign.csv")}
    assert sorted(before) == ["small1", "small2"]
    again = cli("batch", str(recordings / "small2"), "--out", str(out), "--workers", "1", "--no-plot",
                "--no-predictions")
    assert again.returncode == 0, again.stderr
    after = read_rows(out / "campaign.csv")
    assert [r["name"] for r in after] == ["small1", "small2"]  # 2 rows stay 2, in their place (1 before)
    assert after[0] == before["small1"]  # kept as it was, text for text
    assert after[1]["status"] == "ok"
    assert "campaign.csv keeps 1 rows of an earlier run" in again.stderr
    assert json.loads(again.stdout)["kept_from_earlier"] == 1


def test_a_campaign_dir_whose_campaign_csv_is_not_a_table_is_refused_before_any_work(recordings: Path,
                                                                                    tmp_path: Path) -> None:
    out = tmp_path / "campaign"
    out.mkdir()
    (out / "campaign.csv").write_text("my notes, not a table\n")
    run = cli("batch", str(recordings / "small1"), "--out", str(out), "--workers", "1", "--no-plot")
    assert run.returncode == 2, run.stderr
    assert "is not a campaign table" in run.stderr and "move it away" in run.stderr
    assert (out / "campaign.csv").read_text() == "my notes, not a table\n"  # untouched
    assert not (out / "small1").exists()  # refused before any work
