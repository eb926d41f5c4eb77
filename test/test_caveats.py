"""Caveats where the user looks: on report.png (and its PNG text chunks), in summary.json, on
stderr, and in the exit status of --strict; mounting advice that converges when applied."""

from __future__ import annotations

import json
import math
import re
import shlex
from pathlib import Path

import numpy as np
import pytest

from npts_roll.cli.main import main
from npts_roll.jobs.caveats import STRICT_EXIT, Caveat, caveats
from npts_roll.jobs.report import read_caveats, report_figure

REAL = Path(__file__).resolve().parent / "data" / "real"
G = 9.81


def write_csv(path: Path, t_s: np.ndarray, acc: np.ndarray | None, gyro: np.ndarray | None,
              *, only_z: bool = False) -> Path:
    """A data-logger CSV: t, ax, ay, az, gx, gy, gz (or t, az for a single-axis sensor)."""
    if only_z:
        assert acc is not None
        cols, header = [t_s, acc[:, 2]], "t,az"
    else:
        assert acc is not None and gyro is not None
        cols, header = [t_s, *acc.T, *gyro.T], "t,ax,ay,az,gx,gy,gz"
    np.savetxt(path, np.column_stack(cols), delimiter=",", header=header, comments="", fmt="%.9g")
    return path


def tilted(roll_deg: float, pitch_deg: float, seconds: float, fs_hz: float = 100.0, heave_m_s2: float = 0.5,
           seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Stamps and specific force of a FLU sensor mounted v_vehicle = Ry(p) Rx(r) v_sensor on a heaving floor.

    The sensor reads R^T (0, 0, g + h) = (g + h) (-sin p, sin r cos p, cos r cos p), written out by
    hand (not through the code's rotation helpers): r = 165 deg puts gravity near -z, "z down".
    """
    r, p = math.radians(roll_deg), math.radians(pitch_deg)
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 1.0 / fs_hz)
    h = heave_m_s2 * np.sin(2 * np.pi * 3.0 * t) + 0.1 * rng.standard_normal(t.size)
    axis = np.array([-math.sin(p), math.sin(r) * math.cos(p), math.cos(r) * math.cos(p)])
    return t, np.outer(G + h, axis)


def replay(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    code = main(["replay", *args])
    return code, capsys.readouterr().err


ADVICE = re.compile(r"rerun with ((?:--sensor-frame \w+ )?--mount-rpy-deg \S+ \S+ [-0-9.]+)")


def advice_round_trip(capsys: pytest.CaptureFixture[str], record: Path, out: Path, *extra: str) -> dict[str, object]:
    """Replay, take the advice from stderr as a user pastes it, replay again; the second summary."""
    code, err = replay(capsys, str(record), "--offline", "--out", str(out / "first"), "--no-predictions",
                       "--no-plot", *extra)
    assert code == 0, err
    found = ADVICE.search(err)
    assert found, err
    first = json.loads((out / "first" / "summary.json").read_text())
    assert first["gravity_check"]["advice"] == found.group(1)
    code, err = replay(capsys, str(record), "--offline", "--out", str(out / "second"), "--no-predictions",
                       "--no-plot", *extra, *shlex.split(found.group(1)))
    assert code == 0, err
    assert "gravity is on" not in err and "rerun with" not in err, err  # the warning is gone
    second: dict[str, object] = json.loads((out / "second" / "summary.json").read_text())
    return second


def test_advice_for_a_tilted_z_down_sensor_converges_when_pasted(capsys: pytest.CaptureFixture[str],
                                                                tmp_path: Path) -> None:
    # 15 deg off upside down and 8 deg of pitch: snapped to the nearest axis (roll 180, pitch 0), as
    # before, the advice left 17 deg and the same warning.
    t, acc = tilted(165.0, 8.0, 60.0)
    record = write_csv(tmp_path / "zdown.csv", t, acc, np.zeros_like(acc))
    second = advice_round_trip(capsys, record, tmp_path)
    check = second["gravity_check"]
    assert check["ok"] and check["angle_from_up_deg"] < 0.1, check  # type: ignore[index]
    assert "mounting" not in {c["kind"] for c in second["caveats"]}  # type: ignore[attr-defined, index]
    # The flags are degrees, as the CLI takes them: the exact roll and pitch, to 0.1 deg.
    roll = second["settings"]["conditioning.mount_roll_rad"]  # type: ignore[index]
    pitch = second["settings"]["conditioning.mount_pitch_rad"]  # type: ignore[index]
    assert math.degrees(roll) == pytest.approx(165.0, abs=0.06)
    assert math.degrees(pitch) == pytest.approx(8.0, abs=0.06)


def test_the_yaw_gravity_cannot_show_is_asked_not_guessed(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    t, acc = tilted(165.0, 8.0, 20.0)
    record = write_csv(tmp_path / "zdown.csv", t, acc, np.zeros_like(acc))
    code, err = replay(capsys, str(record), "--offline", "--out", str(tmp_path / "o"), "--no-predictions", "--no-plot")
    assert code == 0
    assert "gravity cannot show the yaw" in err and "Is that the sensor axis pointing to the front" in err
    assert "mount_roll_rad" not in err  # no radian YAML keys in the advice: the CLI's degrees only


def test_advice_on_the_real_husky_bag_lying_on_its_side_converges(capsys: pytest.CaptureFixture[str],
                                                                  tmp_path: Path) -> None:
    second = advice_round_trip(capsys, REAL / "test1.bag", tmp_path)
    check = second["gravity_check"]
    assert check["ok"] and check["angle_from_up_deg"] < 0.2, check  # type: ignore[index]


def test_level_auto_levels_any_tilt_gravity_determines(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    t, acc = tilted(165.0, 8.0, 30.0)
    record = write_csv(tmp_path / "zdown.csv", t, acc, np.zeros_like(acc))
    params = tmp_path / "level.yaml"
    params.write_text("conditioning.level: auto\n")
    code, err = replay(capsys, str(record), "--offline", "--out", str(tmp_path / "o"), "--no-predictions",
                       "--no-plot", "--params", str(params))
    assert code == 0, err
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    check = summary["gravity_check"]
    assert check["level_note"].startswith("levelled: removed a tilt of"), check
    assert "forward is taken as" in check["level_note"]  # the yaw it assumed, said
    assert check["ok"] and check["angle_from_up_deg"] < 1e-6 and "gravity is on" not in err


def test_a_short_record_is_too_short_on_the_report_in_the_summary_and_under_strict(
        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    # The 1.8 s record, strongly shaken: it was scored "above" the health zone, silently.
    t, acc = tilted(0.0, 0.0, 1.8, fs_hz=200.0, heave_m_s2=6.0)
    record = write_csv(tmp_path / "short.csv", t, acc, np.zeros_like(acc))
    out = tmp_path / "o"
    code, err = replay(capsys, str(record), "--offline", "--out", str(out), "--no-predictions", "--strict")
    assert code == STRICT_EXIT == 3, err
    summary = json.loads((out / "summary.json").read_text())
    vert = summary["iso2631"]["patient_vertical"]
    assert vert["health_zone"] == "too_short" and vert["provisional"] and vert["hgcz_clamped"]
    kinds = [c["kind"] for c in summary["caveats"]]
    assert "short_record" in kinds and "caution_zone" in kinds
    shown = read_caveats(out / "report.png")  # the PNG's own text chunks, read back
    assert shown is not None and any(line.startswith("short record: 1.8 s is shorter than the 227 s") for line in shown)
    assert shown == [str(Caveat(c["kind"], c["text"])) for c in summary["caveats"]]
    # A text that starts with its kind's words is shown once, not "patient weight: patient weight ...".
    assert "patient weight not given: figures for the 2.55 kg manikin" in shown
    assert "short record: 1.8 s" in err  # and on stderr
    assert "--strict: " in err


def test_a_clean_record_has_no_caveat_and_strict_exits_0(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    t, acc = tilted(0.0, 0.0, 240.0, fs_hz=200.0)
    record = write_csv(tmp_path / "clean.csv", t, acc, np.zeros_like(acc))
    params = tmp_path / "day.yaml"
    # The day it stands for (inside Fig. B.1), and the patient's weight (the manikin's, given).
    params.write_text("iso.exposure_duration_s: 28800.0\npatient.mass_kg: 2.55\n")
    out = tmp_path / "o"
    code, err = replay(capsys, str(record), "--offline", "--out", str(out), "--no-predictions", "--strict",
                       "--params", str(params))
    assert code == 0, err
    assert read_caveats(out / "report.png") == []
    assert json.loads((out / "summary.json").read_text())["caveats"] == []


def test_the_real_husky_report_carries_its_mounting_and_rate_caveats(capsys: pytest.CaptureFixture[str],
                                                                     tmp_path: Path) -> None:
    """The issue's case: a2.06 instead of 1.08 on a clean-looking report.png, exit 0."""
    out = tmp_path / "husky"
    code, err = replay(capsys, str(REAL / "test1.bag"), "--offline", "--out", str(out), "--no-predictions",
                       "--strict")
    assert code == STRICT_EXIT, err
    shown = read_caveats(out / "report.png")
    assert shown is not None
    assert any(line.startswith("mounting: gravity is on +y of the sensor") for line in shown), shown
    assert any(line.startswith("low rate: ISO 2631-1 metrics cover 0.5-") for line in shown), shown


def test_a_single_axis_sensor_is_not_gravity_ok_and_its_missing_channels_are_said(
        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    t, acc = tilted(0.0, 0.0, 30.0)
    record = write_csv(tmp_path / "z_only.csv", t, acc, None, only_z=True)
    out = tmp_path / "o"
    code, err = replay(capsys, str(record), "--offline", "--out", str(out), "--no-predictions", "--no-plot")
    assert code == 0, err
    summary = json.loads((out / "summary.json").read_text())
    check = summary["gravity_check"]
    assert not check["ok"] and check["checked"] is False and check["angle_from_up_deg"] is None
    assert "gravity not checked: the accelerometer's x, y axis is not measured" in err
    assert "missing channels: sway, roll not measured" in err  # on stderr, not only in summary.json
    kinds = {c["kind"] for c in summary["caveats"]}
    assert {"gravity", "missing_channels"} <= kinds


def test_a_long_report_title_wraps_inside_the_figure() -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from npts_roll.analysis.spectra import Spectrum

    f = np.linspace(0.0, 50.0, 101)
    spectra = {k: Spectrum(f, np.ones_like(f), "(m/s^2)^2/Hz", 4, 100.0, k) for k in ("npts_vertical", "patient_vertical")}
    title = "road_test_2024_03_14_ambulance_7_left_rear_floor_logger_export_v2.csv (not measured: sway, roll)"
    fig = report_figure(spectra, title=title, caveats=["missing channels: sway, roll not measured, so no " + "x" * 120])
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    renderer = canvas.get_renderer()
    width = fig.bbox.width
    for text in [fig._suptitle, *fig.texts]:  # type: ignore[attr-defined]
        box = text.get_window_extent(renderer)
        assert box.x0 >= 0.0 and box.x1 <= width, (text.get_text(), box, width)
    assert fig._suptitle.get_text().replace("\n", " ") == title  # type: ignore[attr-defined]  # whole, wrapped


def test_caveats_read_every_kind_from_a_summary_by_hand() -> None:
    summary = {
        "gravity_check": {"ok": False, "checked": True, "message": "gravity is on +y", "suggestion": {"a": 1.0}},
        "iso2631": {"patient_vertical": {"provisional": True, "duration_s": 1.8, "hgcz_clamped": True,
                                         "exposure_duration_s": 1.8}},
        "band_limit_hz": 12.0, "fs_hz": 30.0,
        "measured_channels": {"heave": True, "sway": False, "roll": False,
                              "outputs_not_measured": ["npts_roll", "patient_lateral"]},
        "rejected": {"saturated": 4, "nonfinite": 2}, "resets": {"gap": 1, "backjump": 0},
        "decode_rejected": {"empty": 3},
    }
    found = caveats(summary)
    assert [c.kind for c in found] == ["mounting", "short_record", "caution_zone", "low_rate", "missing_channels",
                                       "clipping", "gaps"]
    assert found[-1].text == ("model restarted: gap 1; samples rejected: nonfinite 2; 3 messages not decodable: the "
                              "metrics cover less than the record")
    assert caveats({"gravity_check": None})[0].kind == "gravity"
