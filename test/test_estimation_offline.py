"""``replay --offline`` with ``estimation.measure``: a real make-bag bag with known parameters in,
estimates in predictions.mcap, final parameters in summary.json, parameter tracks in estimation.png."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from npts_roll.core.params import RollParams
from npts_roll.core.pipeline import Predictions
from npts_roll.io.bags import open_bag, read_imu
from npts_roll.jobs.settings import save_params

TRUTH = RollParams(K_n_per_m=396000.0, C_ns_per_m=1360.0, k_n_per_m=10000.0, c_ns_per_m=51.0)


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "npts_roll.cli.main", *args], capture_output=True, text=True,
                          timeout=600)


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("estim")
    params = d / "truth.yaml"
    save_params(TRUTH, params)
    out = d / "road"
    r = _cli("make-bag", str(out), "--duration", "8", "--rate", "500", "--seed", "11", "--params", str(params))
    assert r.returncode == 0, r.stderr
    return out


def test_offline_replay_writes_estimates_parameters_and_tracks(bag: Path, tmp_path: Path) -> None:
    settings = tmp_path / "estimate.yaml"
    settings.write_text("estimation.measure: npts/imu,patient/imu\n")
    out = tmp_path / "out"
    r = _cli("replay", str(bag), "--offline", "--topic", "/floor/imu", "--params", str(settings), "--out", str(out),
             "--no-plot")
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    est = summary["estimation"]
    assert est["measure"] == ["npts", "patient"]
    for name in ("K_n_per_m", "C_ns_per_m", "k_n_per_m", "c_ns_per_m"):
        p = est["parameters"][name]
        assert p["resolved"], p
        assert p["value"] == pytest.approx(getattr(TRUTH, name), rel=0.05), p
        lo, hi = p["interval_95"]
        assert lo <= getattr(TRUTH, name) <= hi, p  # the truth, not the value it was built around
    assert est["fit"]["ok"], est["fit"]["message"]
    assert "estimation.png" in summary["files"] and (out / "estimation.png").stat().st_size > 10_000
    with open_bag(out / "predictions.mcap") as source:
        topics = source.topics()
        assert topics["/estimate/npts/accel"] == "geometry_msgs/msg/AccelStamped"
        assert topics["/estimate/patient/accel"] == "geometry_msgs/msg/AccelStamped"
        assert topics["/estimate/parameters"] == "sensor_msgs/msg/JointState"
        assert topics["/diagnostics"] == "diagnostic_msgs/msg/DiagnosticArray"
    # Five outputs per answered sample, and the parameters and status once a second of the 8 s
    # record (at 1..7 s and at the end).
    assert summary["outputs_written"] == 5 * summary["answered"] + 2 * 8


def test_a_measured_topic_the_bag_lacks_is_refused(tmp_path: Path) -> None:
    bag = tmp_path / "floor_only"
    assert _cli("make-bag", str(bag), "--duration", "2", "--rate", "200", "--no-measured").returncode == 0
    settings = tmp_path / "estimate.yaml"
    settings.write_text("estimation.measure: npts/imu\n")
    r = _cli("replay", str(bag), "--offline", "--params", str(settings), "--out", str(tmp_path / "o"), "--no-plot")
    assert r.returncode != 0
    assert "no sensor_msgs/Imu /npts/imu" in r.stderr
    assert not (tmp_path / "o" / "summary.json").exists()


def test_bag_measurements_are_read_back_as_written(bag: Path) -> None:
    with open_bag(bag) as source:
        npts = read_imu(source, "/npts/imu").imu
    assert npts.stamp_ns.size == 4000 and np.all(np.diff(npts.stamp_ns) > 0)


def test_batch_table_carries_the_final_parameters_only_when_estimated(tmp_path: Path) -> None:
    import csv

    from npts_roll.batch.table import write_campaign_csv
    from npts_roll.batch.task import estimation_columns

    estimation = {"parameters": {"K_n_per_m": {"value": 396000.0, "sd": 900.0, "resolved": True},
                                 "k_n_per_m": {"value": 8000.0, "sd": 2400.0, "resolved": False}},
                  "fit": {"ok": True}}
    cols = estimation_columns(estimation)
    assert cols == {"estimate.K_n_per_m": 396000.0, "estimate.K_n_per_m.sd": 900.0,
                    "estimate.K_n_per_m.resolved": True, "estimate.k_n_per_m": 8000.0,
                    "estimate.k_n_per_m.sd": 2400.0, "estimate.k_n_per_m.resolved": False, "estimate.fit_ok": True}
    assert estimation_columns(None) == {}
    with_est = write_campaign_csv(tmp_path / "a.csv", [{"path": "x", **cols}, {"path": "y"}])
    with with_est.open() as fh:
        rows = list(csv.DictReader(fh))
    assert rows[0]["estimate.K_n_per_m"] == "396000.0" and rows[1]["estimate.K_n_per_m"] == ""
    without = write_campaign_csv(tmp_path / "b.csv", [{"path": "x"}])
    assert "estimate." not in without.read_text().splitlines()[0]


def _estimates(mcap: Path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    from npts_roll.io.bags import iter_raw
    from npts_roll.io.cdr import decode_message

    stamps, values = [], []
    with open_bag(mcap) as src:
        for msg in iter_raw(src, [topic]):
            m = decode_message(msg.rawdata, "geometry_msgs/msg/AccelStamped")
            stamps.append(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)  # type: ignore[attr-defined]
            a = m.accel  # type: ignore[attr-defined]
            values.append([a.linear.y, a.linear.z, a.angular.x])
    order = np.argsort(stamps)
    return np.asarray(stamps)[order], np.asarray(values)[order]


def test_estimates_streamed_in_pieces_equal_the_whole_record_path(bag: Path, tmp_path: Path) -> None:
    from npts_roll.core.estimator import COL_PARAM
    from npts_roll.jobs import estimation_offline
    from npts_roll.jobs.replay import offline
    from npts_roll.jobs.settings import load_settings

    params = tmp_path / "estimate.yaml"
    params.write_text("estimation.measure: npts/imu,patient/imu\n")
    settings = load_settings(params)
    # The earlier path: the whole record in memory, every measurement before the predictions.
    with open_bag(bag) as source:
        floor = read_imu(source, "/floor/imu").imu
        bodies = {t: read_imu(source, t).imu for t in ("/npts/imu", "/patient/imu")}
    _, pred = settings.make_pipeline().push_batch(floor.stamp_ns, floor.linear_acceleration, floor.angular_velocity)
    whole = estimation_offline.run(settings, bodies, pred)
    ref = Predictions.from_rows(whole.stamp_ns, np.zeros(whole.stamp_ns.size, dtype=np.int8), whole.rows[:, :18])
    # The replay in pieces of 700 floor samples (4000 in the record): measurements pulled per piece.
    summary = offline(bag, tmp_path / "pieces", settings=settings, topic="/floor/imu", plot=False, progress=False,
                      chunk_samples=700, report_in_process=True)
    t, patient = _estimates(tmp_path / "pieces" / "predictions.mcap", "/estimate/patient/accel")
    _, npts = _estimates(tmp_path / "pieces" / "predictions.mcap", "/estimate/npts/accel")
    np.testing.assert_array_equal(t, whole.stamp_ns)
    # Same kernel, same samples in the same order: equal to rounding (the CDR float64 is exact).
    np.testing.assert_allclose(patient[:, 1], ref.patient_vertical_m_s2, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(patient[:, 0], ref.patient_lateral_m_s2, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(npts[:, 1], ref.npts_vertical_m_s2, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(npts[:, 2], ref.npts_roll_acc_rad_s2, rtol=1e-9, atol=1e-9)
    est = summary["estimation"]
    assert isinstance(est, dict)
    for i, name in enumerate(("K_n_per_m", "C_ns_per_m", "k_n_per_m", "c_ns_per_m")):
        assert est["parameters"][name]["value"] == pytest.approx(whole.rows[-1, COL_PARAM][i], rel=1e-12)
    assert est["measurements"]["updates"] == whole.estimator.counts["updates"]
    assert est["patient_vertical_rms_m_s2"] == pytest.approx(float(np.std(ref.patient_vertical_m_s2)), rel=1e-9)
    assert summary["outputs_written"] == 5 * summary["answered"] + 2 * 8


def _synthetic_floor(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 1_000_000
    s = np.arange(n) * 1e-3
    acc = np.column_stack([0.3 * np.sin(2 * np.pi * 1.3 * s), 0.5 * np.sin(2 * np.pi * 2.1 * s),
                           9.81 + 1.5 * np.sin(2 * np.pi * 5.0 * s)]) + 0.02 * rng.standard_normal((n, 3))
    gyro = np.column_stack([0.05 * np.sin(2 * np.pi * 3.0 * s), np.zeros(n), np.zeros(n)])
    return t, acc, gyro


def _peak_bytes(n: int, piece: int) -> int:
    """tracemalloc's peak while an offline estimation takes ``n`` floor and NPTS samples in pieces."""
    import tracemalloc

    from npts_roll.core.pipeline import Pipeline
    from npts_roll.jobs.estimation_offline import OfflineEstimation
    from npts_roll.jobs.settings import settings_from

    rng = np.random.default_rng(5)
    t, acc, gyro = _synthetic_floor(n, rng)
    npts = acc + 0.02 * rng.standard_normal(acc.shape)  # what an NPTS IMU gives matters not here
    settings = settings_from(None, {"estimation.measure": "npts/imu"})
    pipe = Pipeline()
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        est = OfflineEstimation(settings)
        est.attach_measured("npts", ((t[i:i + piece], npts[i:i + piece], gyro[i:i + piece])
                                     for i in range(0, n, piece)))
        for i in range(0, n, piece):
            _, pred = pipe.push_batch(t[i:i + piece], acc[i:i + piece], gyro[i:i + piece])
            est.push_predictions(pred)
        result = est.finish()
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    assert result.tracks.rows == n - 1 or result.tracks.rows == n  # every answered row reduced
    return peak


def test_offline_estimation_memory_does_not_grow_with_the_record() -> None:
    # The input arrays are made before tracing starts; what is traced is the estimation's own.
    # Both records are longer than the tracks' points (TRACK_POINTS to twice it), so what stays
    # is bounded in both; the long one is four times the short one.
    piece = 3000
    _peak_bytes(piece, piece)  # compiles (or loads) the kernels, which tracemalloc would count
    short = _peak_bytes(4 * piece, piece)
    long = _peak_bytes(16 * piece, piece)
    # Holding the rows (33 float64 per sample) and the queued measurements would add more than
    # 12 MB for the 36 000 samples more; the bounded path's peak is the pieces' (0.5 MB spare).
    assert long < short + 500_000, (short, long)


def test_tracks_are_the_rows_decimated_and_the_fit_bins_keep_their_largest_value() -> None:
    from npts_roll.core.estimator import COL_PARAM, fit_track
    from npts_roll.core.pipeline import Pipeline
    from npts_roll.jobs.estimation_offline import EstimateTracks, OfflineEstimation
    from npts_roll.jobs.settings import settings_from

    rng = np.random.default_rng(8)
    n, piece = 7000, 900  # pieces that split the bins, and several doublings of the stride
    t, acc, gyro = _synthetic_floor(n, rng)
    settings = settings_from(None, {"estimation.measure": "npts/imu"})
    est = OfflineEstimation(settings, keep_rows=True)
    est.tracks = EstimateTracks(est.estimator.config, capacity=100)
    est.attach_measured("npts", ((t[i:i + piece], acc[i:i + piece] + 0.01, gyro[i:i + piece])
                                 for i in range(0, n, piece)))
    pipe = Pipeline()
    for i in range(0, n, piece):
        est.push_predictions(pipe.push_batch(t[i:i + piece], acc[i:i + piece], gyro[i:i + piece])[1])
    result = est.finish()
    tr = result.tracks.arrays()
    stride = result.tracks.stride
    assert 100 <= tr["t_ns"].size <= 200 and stride == 64  # 6999 rows: 110 points of 64
    np.testing.assert_array_equal(tr["t_ns"], est.stamp_ns[::stride])
    np.testing.assert_array_equal(tr["value"], est.rows[::stride, COL_PARAM])
    per, _ = fit_track(est.stamp_ns, est.rows, est.estimator.config)
    bins = [per[i:i + stride] for i in range(0, per.size, stride)]
    expected = np.array([np.nanmax(b) if np.isfinite(b).any() else np.nan for b in bins])
    np.testing.assert_allclose(tr["fit_per_dof"], expected, rtol=1e-12)
    summary = result.summary()
    warned = np.isfinite(per) & (per > fit_track(est.stamp_ns, est.rows, est.estimator.config)[1])
    assert summary["fit"]["warn_fraction"] == pytest.approx(float(np.mean(warned)))


def _mcap_messages(path: Path, topic: str, msgtype: str) -> list[tuple[int, object]]:
    """(log time, decoded message) of ``topic``, read with the MCAP format's own reader (not rosbags)."""
    from mcap.reader import make_reader

    from npts_roll.io.cdr import decode_message

    out = []
    with path.open("rb") as fh:
        for schema, _channel, message in make_reader(fh).iter_messages(topics=[topic]):
            assert schema is not None and schema.name == msgtype
            out.append((message.log_time, decode_message(message.data, msgtype)))
    return out


def _stamp_ns(msg: object) -> int:
    h = msg.header  # type: ignore[attr-defined]
    return int(h.stamp.sec) * 1_000_000_000 + int(h.stamp.nanosec)


def test_offline_parameters_and_status_read_back_with_the_mcap_library(bag: Path, tmp_path: Path) -> None:
    """NPTS IMU only, the default settings: every estimate/parameters message holds the filter's
    numbers at its own stamp (the whole-record path's row there), once a second; /diagnostics
    says the same at the same stamps; summary.json's convergence times are the rows'."""
    from npts_roll.core.estimator import COL_PARAM, COL_PARAM_RATIO, COL_PARAM_SD, COL_PATIENT_FROM_FILTER, PARAM_NAMES
    from npts_roll.io import topics as topic_names
    from npts_roll.jobs import estimation_offline
    from npts_roll.jobs.settings import load_settings

    params = tmp_path / "estimate.yaml"
    params.write_text("estimation.measure: npts/imu\n")
    out = tmp_path / "out"
    r = _cli("replay", str(bag), "--offline", "--topic", "/floor/imu", "--params", str(params), "--out", str(out),
             "--no-plot")
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    settings = load_settings(params)
    with open_bag(bag) as source:
        floor = read_imu(source, "/floor/imu").imu
        bodies = {"/npts/imu": read_imu(source, "/npts/imu").imu}
    _, pred = settings.make_pipeline().push_batch(floor.stamp_ns, floor.linear_acceleration, floor.angular_velocity)
    whole = estimation_offline.run(settings, bodies, pred)
    t, rows = whole.stamp_ns, whole.rows

    mcap = out / "predictions.mcap"
    msgs = _mcap_messages(mcap, "/estimate/parameters", "sensor_msgs/msg/JointState")
    diags = _mcap_messages(mcap, "/diagnostics", "diagnostic_msgs/msg/DiagnosticArray")
    assert len(msgs) == len(diags) == 8  # at 1..7 s of floor time and at the end of the 8 s record
    names = topic_names.estimate_parameter_names(PARAM_NAMES)
    for (log_ns, m), (dlog_ns, d) in zip(msgs, diags, strict=True):
        stamp = _stamp_ns(m)
        assert log_ns == stamp == dlog_ns == _stamp_ns(d)
        i = int(np.searchsorted(t, stamp))
        assert t[i] == stamp
        v = dict(zip(m.name, m.position, strict=True))  # type: ignore[attr-defined]
        assert list(m.name) == names  # type: ignore[attr-defined]
        for j, name in enumerate(PARAM_NAMES):
            assert v[name] == pytest.approx(rows[i, COL_PARAM][j], rel=1e-12), (stamp, name)
            assert v[f"{name}.sd"] == pytest.approx(rows[i, COL_PARAM_SD][j], rel=1e-12), (stamp, name)
            assert v[f"{name}.resolved"] == float(rows[i, COL_PARAM_RATIO][j] < 0.025)
        assert v["patient.from_filter"] == rows[i, COL_PATIENT_FROM_FILTER]
        (entry,) = d.status  # type: ignore[attr-defined]
        assert entry.name == "npts_roll: estimation"
        kv = {x.key: x.value for x in entry.values}
        assert kv["measurements.numerical_restarts"] == "0"
        # A good record: never blind; the fit warns only while 30 %-off priors converge (2 s).
        assert kv["blind"] == "", entry.message
        assert entry.level == 0 or (stamp - t[0] <= 2_000_000_000 and "no longer explains" in entry.message), entry.message
        assert (kv["patient.source"] == "filter") == bool(rows[i, COL_PATIENT_FROM_FILTER])
    ts = (np.array([_stamp_ns(m) for _, m in msgs]) - t[0]) * 1e-9
    np.testing.assert_allclose(np.diff(ts[:-1]), 1.0, atol=0.0021)  # a floor sample is 2 ms at 500 Hz
    # K converged (resolved without a break to the end) at the rows' time of it.
    est = summary["estimation"]
    resolved_k = rows[:, COL_PARAM_RATIO][:, 0] < 0.025
    since = int(np.flatnonzero(~resolved_k)[-1]) + 1 if (~resolved_k).any() else 0
    assert est["parameters"]["K_n_per_m"]["converged_s"] == pytest.approx((t[since] - t[0]) * 1e-9, abs=1e-9)
    assert est["numerical_restarts"] == 0
    assert [(w["code"], w["start_s"]) for w in est["warnings"]] in ([], [("fit", 1.0)])
    assert all(w["end_s"] <= 2.0 for w in est["warnings"])
    assert est["parameters"]["K_n_per_m"]["value"] == pytest.approx(TRUTH.K_n_per_m, rel=0.05)


def test_offline_status_warns_of_a_reversed_mounting_with_its_time(bag: Path, tmp_path: Path) -> None:
    """The NPTS IMU configured 180 deg off in yaw (as if mounted so): the stamped /diagnostics in
    predictions.mcap WARN within 5 s with the reason, and summary.json keeps the episode."""
    params = tmp_path / "estimate.yaml"
    params.write_text("estimation.measure: npts/imu\nestimation.npts_imu.mount_yaw_rad: 3.141592653589793\n")
    out = tmp_path / "out"
    r = _cli("replay", str(bag), "--offline", "--topic", "/floor/imu", "--params", str(params), "--out", str(out),
             "--no-plot")
    assert r.returncode == 0, r.stderr
    diags = _mcap_messages(out / "predictions.mcap", "/diagnostics", "diagnostic_msgs/msg/DiagnosticArray")
    t0 = int(read_imu(open_bag(bag).__enter__(), "/floor/imu").imu.stamp_ns[0])
    warned = [(_stamp_ns(d) - t0) * 1e-9 for _, d in diags if d.status[0].level == 1  # type: ignore[attr-defined]
              and "reads the roll rate reversed" in d.status[0].message]  # type: ignore[attr-defined]
    assert warned and warned[0] <= 5.0, [d.status[0].message for _, d in diags]  # type: ignore[attr-defined]
    episodes = json.loads((out / "summary.json").read_text())["estimation"]["warnings"]
    rev = [e for e in episodes if e["code"] == "reversed"]
    assert rev and rev[0]["site"] == "npts" and rev[0]["start_s"] == pytest.approx(warned[0], abs=1e-6)
    assert rev[0]["end_s"] >= rev[0]["start_s"]
