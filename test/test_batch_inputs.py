"""``npts-roll batch`` without a cluster: manifest columns, directory names, the table's encoding, the figure.

The recordings here are stand-ins (a rosbag2 directory is a folder with a metadata.yaml), but for
one CSV that the campaign's task function runs in this process; each test takes a second or less.
What runs on a cluster is in test_batch.py.
"""

from __future__ import annotations

import csv
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.transforms import Bbox

from npts_roll.batch.inputs import collect, resolve_values, unique_names
from npts_roll.batch.plot import PATIENT_PSD_COLUMN, campaign_figure, caveats
from npts_roll.batch.table import varying_settings, write_campaign_csv
from npts_roll.batch.task import Job, Recording, run_recording
from npts_roll.core.errors import ParameterError
from npts_roll.jobs.settings import Settings, flat_values

REPO = Path(__file__).resolve().parents[1]


def fake_bag(path: Path) -> Path:
    path.mkdir(parents=True)
    (path / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    return path


def names_of(manifest: Path) -> list[str]:
    """The directory name of each recording of the manifest, in its order."""
    entries = collect([str(manifest)])
    base = flat_values(Settings.defaults())
    return unique_names(entries, [resolve_values(e, base) for e in entries])


def test_a_changed_label_keeps_the_directory_of_a_recording_whose_name_is_shared(tmp_path: Path) -> None:
    # Two drives called "drive" (so their directories get a hash), and the first listed again with a
    # softer support. Relabelling the roads must not rename any directory: the rerun would run them
    # again into new ones and leave the old ones behind.
    fake_bag(tmp_path / "north" / "drive")
    fake_bag(tmp_path / "south" / "drive")
    manifest = tmp_path / "drives.csv"
    manifest.write_text("path,road,K_n_per_m\nnorth/drive,arterial,\nsouth/drive,highway,\nnorth/drive,arterial,200000\n")
    before = names_of(manifest)
    assert len(set(before)) == 3 and all(n.startswith("drive-") for n in before)
    manifest.write_text("path,road,K_n_per_m\nnorth/drive,collector,\nsouth/drive,gravel,\nnorth/drive,collector,200000\n")
    assert names_of(manifest) == before
    # A changed parameter is another run, in a directory of its own.
    manifest.write_text("path,road,K_n_per_m\nnorth/drive,collector,\nsouth/drive,gravel,\nnorth/drive,collector,250000\n")
    changed = names_of(manifest)
    assert changed[:2] == before[:2] and changed[2] not in before


def test_a_column_named_by_the_last_part_of_a_parameter_sets_it(tmp_path: Path) -> None:
    fake_bag(tmp_path / "drive")
    manifest = tmp_path / "m.csv"
    manifest.write_text("path,road,mount_roll_rad,sensor_frame,exposure_duration_s\ndrive,arterial,1.5708,frd,3600\n")
    [entry] = collect([str(manifest)])
    assert entry.labels == {"road": "arterial"}
    assert entry.overrides == {"conditioning.mount_roll_rad": 1.5708, "conditioning.sensor_frame": "frd",
                               "iso.exposure_duration_s": 3600.0}


def test_a_mounting_column_in_degrees_sets_the_radian_parameter(tmp_path: Path) -> None:
    # Degrees, as the command line takes angles (--mount-rpy-deg): mount_roll_deg is mount_roll_rad.
    fake_bag(tmp_path / "drive")
    manifest = tmp_path / "m.csv"
    manifest.write_text("path,mount_roll_deg,conditioning.mount_yaw_deg,estimation.npts_imu.mount_pitch_deg\n"
                        "drive,90,-45,1.5\n")
    [entry] = collect([str(manifest)])
    assert entry.overrides == pytest.approx({"conditioning.mount_roll_rad": math.pi / 2,
                                             "conditioning.mount_yaw_rad": -math.pi / 4,
                                             "estimation.npts_imu.mount_pitch_rad": math.radians(1.5)})
    manifest.write_text("path,mount_roll_deg\ndrive,ninety\n")
    with pytest.raises(ParameterError, match="column mount_roll_deg is an angle in degrees, got 'ninety'"):
        collect([str(manifest)])
    manifest.write_text("path,mount_roll_deg\ndrive,400\n")
    with pytest.raises(ParameterError, match=r"must be within \+-360 deg, got 400"):
        collect([str(manifest)])
    manifest.write_text("path,mount_roll_rad,mount_roll_deg\ndrive,1,57\n")
    with pytest.raises(ParameterError, match=r"two columns set conditioning\.mount_roll_rad"):
        collect([str(manifest)])


@pytest.mark.parametrize(("header", "message"), [
    ("path,model.K_n_per_mm", "column model.K_n_per_mm is not a parameter of the node (did you mean model.K_n_per_m?)"),
    ("path,K_n_per_m,model.K_n_per_m", "two columns set model.K_n_per_m"),
])
def test_a_column_that_almost_names_a_parameter_is_refused(tmp_path: Path, header: str, message: str) -> None:
    fake_bag(tmp_path / "drive")
    manifest = tmp_path / "m.csv"
    manifest.write_text(f"{header}\n" + "drive" + ",1" * (header.count(",")) + "\n")
    with pytest.raises(ParameterError, match=r"^manifest .*m\.csv: ") as info:
        collect([str(manifest)])
    assert message in str(info.value)


def test_a_repeated_row_is_one_row_and_says_so(tmp_path: Path) -> None:
    fake_bag(tmp_path / "drive")
    fake_bag(tmp_path / "other")
    manifest = tmp_path / "m.csv"
    manifest.write_text("path,road\ndrive,arterial\nother,highway\ndrive,arterial\n")
    notes: list[str] = []
    entries = collect([str(manifest)], notes=notes)
    assert [e.path.name for e in entries] == ["drive", "other"]
    assert len(notes) == 1 and "row 3: the same recording, labels and settings as" in notes[0] and "row 1" in notes[0]


def test_a_missing_params_file_names_the_manifest_row(tmp_path: Path) -> None:
    fake_bag(tmp_path / "drive")
    manifest = tmp_path / "m.csv"
    manifest.write_text("path,params\ndrive,\ndrive,stiff.yaml\n")
    entries = collect([str(manifest)])
    with pytest.raises(ParameterError, match=r"row 2: .*stiff.yaml"):
        resolve_values(entries[1], flat_values(Settings.defaults()))


def test_a_name_keeps_its_letters(tmp_path: Path) -> None:
    fake_bag(tmp_path / "ründe fahrt")
    entries = collect([str(tmp_path / "ründe fahrt")])
    assert unique_names(entries, [{}]) == ["ründe_fahrt"]


def test_the_settings_that_differ_between_rows_are_columns() -> None:
    base = flat_values(Settings.defaults())
    soft = {**base, "model.K_n_per_m": 200000.0}
    assert varying_settings([base, soft, base]) == ["model.K_n_per_m"]
    assert varying_settings([base, base]) == []


def test_campaign_csv_is_utf8_whatever_the_locale(tmp_path: Path) -> None:
    # An ASCII locale (LC_ALL=C without Python's UTF-8 coercion), as on a bare cluster node: the table
    # must still hold the manifest's labels and paths, in UTF-8 as the manifest is read.
    code = ("import sys; from pathlib import Path; from npts_roll.batch.table import write_campaign_csv; "
            "write_campaign_csv(Path(sys.argv[1]), [{'name': 'r\\u00fcnde', 'path': '/d/\\u00fcn\\u00ef', "
            "'labels': {'road': 'Stra\\u00dfe'}, 'status': 'error', 'error': 'x'}])")
    env = {**os.environ, "PYTHONPATH": str(REPO), "LC_ALL": "C", "LANG": "C", "PYTHONCOERCECLOCALE": "0",
           "PYTHONUTF8": "0"}
    table = tmp_path / "campaign.csv"
    run = subprocess.run([sys.executable, "-c", code, str(table)], capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 0, run.stderr
    with table.open(newline="", encoding="utf-8") as fh:
        [row] = list(csv.DictReader(fh))
    assert (row["name"], row["path"], row["road"]) == ("ründe", "/d/ünï", "Straße")


def test_write_campaign_csv_puts_the_settings_after_the_labels(tmp_path: Path) -> None:
    rows = [{"name": "a", "path": "/a", "labels": {"road": "x"}, "settings": {"model.K_n_per_m": 330000.0},
             "status": "ok"},
            {"name": "b", "path": "/b", "labels": {"road": "y"}, "settings": {"model.K_n_per_m": 200000.0},
             "status": "ok"}]
    table = write_campaign_csv(tmp_path / "campaign.csv", rows)
    with table.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        got = list(reader)
    assert list(reader.fieldnames or [])[:5] == ["name", "path", "road", "model.K_n_per_m", "status"]
    assert [r["model.K_n_per_m"] for r in got] == ["330000.0", "200000.0"]


def campaign_rows(out_dir: Path, n: int, *, label: bool) -> list[dict[str, object]]:
    """n recordings as the table holds them, every fifth band-limited, each with a patient PSD."""
    rows: list[dict[str, object]] = []
    f_hz = np.linspace(0.0, 50.0, 129)
    for i in range(n):
        name = f"recording_{i:03d}_of_a_long_and_descriptive_drive"
        (out_dir / name).mkdir(parents=True)
        psd = np.column_stack([f_hz, (1.0 + i / n) / (1.0 + (f_hz - 8.0) ** 2)])
        np.savetxt(out_dir / name / "psd.csv", psd, delimiter=",", header=f"frequency_hz,{PATIENT_PSD_COLUMN}",
                   comments="")
        rows.append({"name": name, "status": "ok", "labels": {"road": ("arterial", "gravel")[i % 2]} if label else {},
                     "patient_vertical_a_w_rms_m_s2": 2.0 + i / n, "patient_vertical_health_zone": "caution",
                     "patient_vertical_hgcz_lower_m_s2": 3.0, "patient_vertical_hgcz_upper_m_s2": 6.0,
                     "band_limit_hz": 40.0 if i % 5 == 0 else 80.0, "gravity_check": "ok"})
    return rows


def overlaps(boxes: list[Bbox]) -> bool:
    return any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1:])


def test_campaign_figure_stays_readable_with_many_recordings(tmp_path: Path) -> None:
    rows = campaign_rows(tmp_path, 80, label=False)
    fig = campaign_figure(rows, tmp_path)
    renderer = FigureCanvasAgg(fig).get_renderer()
    fig.draw(renderer)  # the layout as campaign.png has it
    ax_aw, ax_psd = fig.axes[:2]
    ticks = [t for t in ax_aw.get_xticklabels() if t.get_text()]
    assert 0 < len(ticks) <= 30
    boxes = [t.get_window_extent(renderer) for t in ticks]
    assert not overlaps(boxes)  # no name written over another
    psd_top = ax_psd.get_tightbbox(renderer)
    assert psd_top is not None and all(b.y0 > psd_top.y1 for b in boxes)  # nor over panel (b)
    # 16 band-limited points: no text beside each (it would pile up), the legend says it with the count.
    assert not ax_aw.texts
    legend = ax_aw.get_legend()
    assert legend is not None and "caveat: low rate (16)" in [t.get_text() for t in legend.get_texts()]
    # 80 PSDs in 10 colours would repeat them: one colour, no legend that lists a colour for several.
    assert ax_psd.get_legend() is None and len({line.get_color() for line in ax_psd.get_lines()}) == 1
    # Grouped by a label of two values, the PSDs have two colours and a legend of them.
    grouped = campaign_figure(campaign_rows(tmp_path / "labelled", 80, label=True), tmp_path / "labelled",
                              label="road")
    psd_legend = grouped.axes[1].get_legend()
    assert psd_legend is not None and [t.get_text() for t in psd_legend.get_texts()] == ["arterial", "gravel"]


def test_campaign_figure_writes_the_caveat_beside_each_of_a_few_points(tmp_path: Path) -> None:
    fig = campaign_figure(campaign_rows(tmp_path, 6, label=False), tmp_path)
    assert [t.get_text() for t in fig.axes[0].texts] == ["low rate", "low rate"]  # the two band-limited of six


def test_a_name_column_cannot_leave_the_output_directory(tmp_path: Path) -> None:
    fake_bag(tmp_path / "a")
    fake_bag(tmp_path / "b")
    fake_bag(tmp_path / "c")
    manifest = tmp_path / "m.csv"
    manifest.write_text("path,name\na,..\nb,../../etc\nc,.hidden\n")
    entries = collect([str(manifest)])
    names = unique_names(entries, [{}] * 3)
    assert names == ["recording", "_.._etc", "hidden"]
    assert all(Path(n).name == n and not n.startswith(".") for n in names)


def test_a_row_says_why_samples_were_rejected_and_the_figure_rings_it(tmp_path: Path) -> None:
    # A logger's export with 300 non-finite rows, 10 repeated stamps and a 3 s gap, run by the very
    # replay a campaign task runs: the row gives the causes beside the totals, and the point is ringed.
    rng = np.random.default_rng(3)
    fs_hz, n = 200.0, 6000
    t = np.arange(n) / fs_hz
    data = np.column_stack([t, np.zeros(n), np.zeros(n), 9.81 + 0.8 * np.sin(2 * np.pi * 3.0 * t)
                            + 0.05 * rng.standard_normal(n), 0.05 * np.sin(2 * np.pi * 2.0 * t), np.zeros(n), np.zeros(n)])
    data[100:400, 3] = np.nan
    data[4000:4010, 0] = data[3999, 0]
    data = np.delete(data, np.s_[3000:3600], axis=0)
    recording = tmp_path / "logger.csv"
    np.savetxt(recording, data, delimiter=",", header="t,ax,ay,az,gx,gy,gz", comments="", fmt="%.9g")
    rec = Recording("logger", str(recording), {}, flat_values(Settings.defaults()))
    row = run_recording(rec, Job(write_mcap=False, plot=False), str(tmp_path / "out"))
    assert row["status"] == "ok", row["error"]
    assert row["rejected"] == 310 and "nonfinite 300" in row["rejected_reasons"] and "duplicate 10" in row["rejected_reasons"]
    assert row["resets"] >= 1 and row["reset_reasons"].startswith("gap ")
    # The figure's short form is the caveat kind; the row's text says the counts behind it.
    assert "gaps" in caveats(row).split(", ")
    assert "nonfinite 300, duplicate 10" in row["caveats"] and "restarted: gap" in row["caveats"], row["caveats"]


def test_campaign_figure_of_a_campaign_where_every_recording_failed(tmp_path: Path) -> None:
    rows = [{"name": "bad", "path": "/bad.mcap", "labels": {}, "status": "error", "error": "cannot read it"}]
    fig = campaign_figure(rows, tmp_path)
    assert "(1 failed, not shown)" in fig.axes[0].get_title(loc="left")


def test_a_label_column_taken_for_a_parameter_says_so(tmp_path: Path) -> None:
    # "level" is conditioning.level's last part: a road-level label is refused with a way out.
    fake_bag(tmp_path / "drive")
    manifest = tmp_path / "m.csv"
    manifest.write_text("path,level\ndrive,high\n")
    [entry] = collect([str(manifest)])
    with pytest.raises(ParameterError) as info:
        resolve_values(entry, flat_values(Settings.defaults()))
    assert str(info.value).endswith("(column level is taken for conditioning.level; if it is a label, rename it)")
