"""``npts-roll batch``'s inputs and table without a cluster: manifest columns, directory names, the CSV's encoding.

The recordings here are stand-ins (a rosbag2 directory is a folder with a metadata.yaml); nothing
is run, so each test takes milliseconds. What runs on a cluster is in test_batch.py.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

from npts_roll.batch.inputs import collect, resolve_values, unique_names
from npts_roll.batch.table import varying_settings, write_campaign_csv
from npts_roll.core.errors import ParameterError
from npts_roll.tools.settings import Settings, flat_values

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


@pytest.mark.parametrize(("header", "message"), [
    ("path,model.K_n_per_mm", "column model.K_n_per_mm is not a parameter of the node (did you mean model.K_n_per_m?)"),
    ("path,K_n_per_m,model.K_n_per_m", "two columns set model.K_n_per_m"),
])
def test_a_column_that_almost_names_a_parameter_is_refused(tmp_path: Path, header: str, message: str) -> None:
    fake_bag(tmp_path / "drive")
    manifest = tmp_path / "m.csv"
    manifest.write_text(f"{header}\n" + "drive" + ",1" * (header.count(",")) + "\n")
    with pytest.raises(ParameterError, match="^manifest .*m.csv: ") as info:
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
