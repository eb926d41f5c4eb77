"""The online estimator against independent figures: synthetic road tests with known parameters.

The truth comes from :func:`npts_roll.sim.road_test.road_test`, which runs the model with the true
parameters on the exact floor motion at twice the IMU rate and samples IMUs through an anti-alias
filter with noise and bias (the make-bag chain); the estimator sees only the IMUs.
"""

from __future__ import annotations

import numpy as np
import pytest

from npts_roll.core.errors import ParameterError
from npts_roll.core.estimator import (
    COL_PARAM,
    COL_PARAM_RATIO,
    COL_PATIENT_FROM_FILTER,
    PARAM_NAMES,
    Estimator,
    EstimatorConfig,
    fit_track,
)
from npts_roll.core.params import RollParams
from npts_roll.core.pipeline import Pipeline, Predictions
from npts_roll.sim.imu_sim import ImuNoise
from npts_roll.sim.road_test import Imu, RoadTest, road_test

DEFAULT = RollParams()
# 15-30 % off the paper's values (the scenario).
TRUTH = DEFAULT.replace(K_n_per_m=DEFAULT.K_n_per_m * 1.2, C_ns_per_m=DEFAULT.C_ns_per_m * 0.8,
                        k_n_per_m=DEFAULT.k_n_per_m * 1.25, c_ns_per_m=DEFAULT.c_ns_per_m * 0.85)


def _floor_rows(rt: RoadTest) -> Predictions:
    _, pred = Pipeline().push_batch(rt.floor.stamp_ns, rt.floor.acc, rt.floor.gyro)
    return pred


def _estimate(rt: RoadTest, config: EstimatorConfig, *, npts: Imu | None = None,
              prior: RollParams = DEFAULT) -> tuple[Estimator, np.ndarray, np.ndarray, Predictions]:
    pred = _floor_rows(rt)
    est = Estimator(params=prior, config=config)
    for site in config.measure:
        imu = npts if (site == "npts" and npts is not None) else getattr(rt, site)
        est.push_measured_batch(site, imu.stamp_ns, imu.acc, imu.gyro)
    est.push_floor(pred.stamp_ns, pred.status, pred.raw)
    est.flush()
    t, rows = est.take()
    return est, t, rows, pred


def _value(est: Estimator, name: str) -> float:
    return next(p.value for p in est.parameters() if p.name == name)


@pytest.fixture(scope="module")
def road() -> RoadTest:
    return road_test(TRUTH, duration_s=12.0, seed=3)


def _inside(p: object, truth: float, z: float = 1.96) -> bool:
    """Whether ``truth`` lies in the estimate's stated interval (log-normal, as summary.json's)."""
    value, sd = p.value, p.sd  # type: ignore[attr-defined]
    return bool(abs(np.log(truth / value)) <= z * sd / value)


def test_default_learns_all_four_from_the_npts_imu_and_waits_for_the_mattress(road: RoadTest) -> None:
    est, t, rows, pred = _estimate(road, EstimatorConfig(measure=("npts",)))
    params = {p.name: p for p in est.parameters()}
    # Issue target: K and C within 5 % within 60 s of road; here after 12 s.
    for name in ("K_n_per_m", "C_ns_per_m"):
        assert params[name].value == pytest.approx(getattr(TRUTH, name), rel=0.05), name
        assert params[name].resolved
    # The mattress, 25 % and 15 % off its prior, learnt through the patient's absorber effect on
    # the NPTS: the truth inside the stated 95 % interval, and much nearer than the prior.
    for name in ("k_n_per_m", "c_ns_per_m"):
        p = params[name]
        assert p.estimated and p.resolved, p
        assert _inside(p, getattr(TRUTH, name)), p
        assert abs(p.value / getattr(TRUTH, name) - 1) < 0.5 * abs(p.prior / getattr(TRUTH, name) - 1), p
    assert est.fit().ok, est.fit().message
    # The patient estimate: the open loop's (the pipeline's own rows) until k and c are resolved
    # (a standard deviation below 4.7 % of a 30 % prior), the filter's after; then far nearer the
    # recorded patient than the open loop.
    from_filter = rows[:, COL_PATIENT_FROM_FILTER] > 0.5
    sd_rel = 0.3 * np.sqrt(rows[:, COL_PARAM_RATIO][:, 2:])
    np.testing.assert_array_equal(from_filter, np.all(sd_rel < 0.3 * np.sqrt(0.025), axis=1))
    opened = int(np.argmax(from_filter))
    assert 0 < opened < 0.75 * t.size and from_filter[opened:].all()
    est_pred = Predictions.from_rows(t, np.zeros(t.size, dtype=np.int8), rows[:, :18])
    np.testing.assert_array_equal(est_pred.patient_vertical_m_s2[~from_filter], pred.patient_vertical_m_s2[~from_filter])
    assert not np.array_equal(est_pred.npts_vertical_m_s2[~from_filter], pred.npts_vertical_m_s2[~from_filter])
    late = slice(opened, None)
    err_est = np.sqrt(np.mean((est_pred.patient_vertical_m_s2[late] - road.patient_vertical_m_s2[late]) ** 2))
    err_open = np.sqrt(np.mean((pred.patient_vertical_m_s2[late] - road.patient_vertical_m_s2[late]) ** 2))
    assert err_est < err_open / 3.0  # the target
    assert est.patient_from_filter


def test_held_mattress_reports_its_prior_uncertainty(road: RoadTest) -> None:
    est, _, rows, _ = _estimate(road, EstimatorConfig(measure=("npts",), estimate=PARAM_NAMES[:2]))
    params = {p.name: p for p in est.parameters()}
    for name in ("k_n_per_m", "c_ns_per_m"):
        p = params[name]
        assert not p.resolved and not p.estimated
        # Held, it reports its prior's standard deviation (30 % of 8000 N/m, 60 N s/m), not zero.
        assert p.sd == pytest.approx(0.3 * {"k_n_per_m": 8000.0, "c_ns_per_m": 60.0}[name], rel=1e-9)
    # Nothing to wait for: the patient estimate is the filter's from the start.
    assert np.all(rows[:, COL_PATIENT_FROM_FILTER] == 1.0)


def _a_w(x: np.ndarray) -> float:
    from npts_roll.analysis.iso2631 import WeightingFilter

    y = WeightingFilter("Wk", 1000.0).apply(x - np.mean(x))
    return float(np.sqrt(np.mean(y[2000:] ** 2)))


def test_with_the_true_mattress_held_the_npts_imu_meets_the_patient_targets(road: RoadTest) -> None:
    # k and c held at their true values, K and C found from the NPTS IMU: the model is then exact
    # and the patient estimate must be the model's at the truth, not an average over the held
    # parameters' prior spread (which attenuated it: a_w 9 % low, 15 times the open-loop error).
    prior = DEFAULT.replace(k_n_per_m=TRUTH.k_n_per_m, c_ns_per_m=TRUTH.c_ns_per_m)
    _, t, rows, pred = _estimate(road, EstimatorConfig(measure=("npts",), estimate=PARAM_NAMES[:2]), prior=prior)
    est = Predictions.from_rows(t, np.zeros(t.size, dtype=np.int8), rows[:, :18]).patient_vertical_m_s2
    truth = road.patient_vertical_m_s2
    late = slice(t.size // 2, None)
    err_est = np.sqrt(np.mean((est[late] - truth[late]) ** 2))
    err_open = np.sqrt(np.mean((pred.patient_vertical_m_s2[late] - truth[late]) ** 2))
    assert err_est < err_open / 10.0  # the target is a third; an exact model does far better
    assert _a_w(est) == pytest.approx(_a_w(truth), rel=0.03)  # the a_w target


def test_patient_imu_resolves_the_mattress_and_the_patient_estimate(road: RoadTest) -> None:
    est, t, rows, pred = _estimate(road, EstimatorConfig(measure=("npts", "patient")))
    for p in est.parameters():
        assert p.resolved, p
        assert p.value == pytest.approx(getattr(TRUTH, p.name), rel=0.05), p
    est_pred = Predictions.from_rows(t, np.zeros(t.size, dtype=np.int8), rows[:, :18])
    late = slice(t.size // 2, None)
    err_est = np.sqrt(np.mean((est_pred.patient_vertical_m_s2[late] - road.patient_vertical_m_s2[late]) ** 2))
    err_open = np.sqrt(np.mean((pred.patient_vertical_m_s2[late] - road.patient_vertical_m_s2[late]) ** 2))
    # Issue target: at most a third of the open-loop error.
    assert err_est < err_open / 3.0


def test_parked_vehicle_leaves_parameters_at_their_priors_unresolved() -> None:
    rt = road_test(TRUTH, duration_s=5.0, seed=4, still=True)
    est, _, rows, _ = _estimate(rt, EstimatorConfig(measure=("npts", "patient")))
    for p in est.parameters():
        assert not p.resolved, p
        assert p.variance_ratio > 0.5, p
        # Stayed at the prior: within a tenth of a prior standard deviation.
        assert abs(np.log(p.value / p.prior)) < 0.1 * 0.3, p
    assert np.all(rows[:, COL_PARAM_RATIO] > 0.5)


def test_a_stiffness_step_is_flagged_within_10_s_and_tracked() -> None:
    after = TRUTH.replace(K_n_per_m=TRUTH.K_n_per_m * 1.2)
    rt = road_test(TRUTH, duration_s=20.0, seed=5, params_after=after, step_at_s=8.0)
    config = EstimatorConfig(measure=("npts",))
    est, t, rows, _ = _estimate(rt, config)
    rel_s = (t - t[0]) * 1e-9
    nis, upper = fit_track(t, rows, config)
    before = (rel_s > 3.0) & (rel_s < 8.0)
    assert np.nanmax(nis[before] - upper[before]) < 0.0, "the fit diagnostic warned before the step"
    warned = np.flatnonzero((rel_s >= 8.0) & (nis > upper))
    assert warned.size, "no warning after the step"
    assert rel_s[warned[0]] - 8.0 < 10.0
    k_before = rows[np.searchsorted(rel_s, 7.9), COL_PARAM][0]
    assert k_before == pytest.approx(TRUTH.K_n_per_m, rel=0.05)
    assert _value(est, "K_n_per_m") == pytest.approx(after.K_n_per_m, rel=0.05)
    assert est.fit().ok, est.fit().message


def _thin(imu: Imu, *, every: int, offset_ns: int, drop: float, seed: int) -> Imu:
    rng = np.random.default_rng(seed)
    idx = np.arange(0, imu.stamp_ns.size, every)
    idx = idx[rng.random(idx.size) >= drop]
    return Imu(imu.stamp_ns[idx] + offset_ns, imu.acc[idx], imu.gyro[idx])


def test_second_imu_at_another_rate_with_a_clock_offset_and_drops(road: RoadTest) -> None:
    # The NPTS IMU at 250 Hz, its clock 0.3 s ahead of the floor IMU's, 10 % of samples lost.
    npts = _thin(road.npts, every=4, offset_ns=300_000_000, drop=0.1, seed=1)
    est, _, _, _ = _estimate(road, EstimatorConfig(measure=("npts",), stamp_offset_s=-0.3), npts=npts)
    assert _value(est, "K_n_per_m") == pytest.approx(TRUTH.K_n_per_m, rel=0.05)
    assert _value(est, "C_ns_per_m") == pytest.approx(TRUTH.C_ns_per_m, rel=0.05)
    assert est.fit().ok, est.fit().message
    assert est.counts["late"] <= 1
    # Unaligned (offset not configured), the model cannot explain the measurements.
    wrong, _, _, _ = _estimate(road, EstimatorConfig(measure=("npts",)), npts=_thin(road.npts, every=4,
                                                                                     offset_ns=20_000_000, drop=0.1,
                                                                                     seed=1))
    assert not wrong.fit().ok


def test_streaming_in_any_arrival_order_gives_the_batch_numbers(road: RoadTest) -> None:
    rt = road  # 12 s: the patient gate opens on the way, so both of its paths run
    config = EstimatorConfig(measure=("npts",))
    _, t_batch, rows_batch, pred = _estimate(rt, config)
    gate = rows_batch[:, COL_PATIENT_FROM_FILTER]
    assert gate[0] == 0.0 and gate[-1] == 1.0
    est = Estimator(config=config)
    n = rt.npts
    # The NPTS samples arrive 3 floor samples late, one at a time, the floor rows one at a time.
    for i in range(pred.stamp_ns.size):
        if i >= 3:
            est.push_measured("npts", int(n.stamp_ns[i - 3]), n.acc[i - 3], n.gyro[i - 3])
        est.push_floor(pred.stamp_ns[i:i + 1], pred.status[i:i + 1], pred.raw[i:i + 1])
    for i in range(max(0, pred.stamp_ns.size - 3), pred.stamp_ns.size):
        est.push_measured("npts", int(n.stamp_ns[i]), n.acc[i], n.gyro[i])
    est.flush()
    t_live, rows_live = est.take()
    np.testing.assert_array_equal(t_live, t_batch)
    # Same kernel, same order of operations: equal to rounding.
    np.testing.assert_allclose(rows_live, rows_batch, rtol=1e-12, atol=1e-12)
    assert est.counts["late"] == 0


def test_bad_measured_samples_are_counted_not_used() -> None:
    est = Estimator(config=EstimatorConfig(measure=("npts",)))
    t0 = 1_700_000_000_000_000_000
    assert est.push_measured("npts", t0, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0)) == 0
    assert est.push_measured("npts", t0 + 1_000_000, (np.nan, 0.0, 9.81), (0.0, 0.0, 0.0)) == 1
    assert est.push_measured("npts", t0 + 1_000_000, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0)) == 0
    assert est.push_measured("npts", t0 + 1_000_000, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0)) == 3  # duplicate
    assert est.measured_counters["npts"].by_status["nonfinite"] == 1
    with pytest.raises(ParameterError, match="not measured"):
        est.push_measured("patient", t0, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0))


@pytest.mark.parametrize("kwargs, match", [
    ({"measure": ()}, "measure"),
    ({"measure": ("floor",)}, "measure"),
    ({"estimate": ("M_kg",)}, "estimate"),
    ({"prior_rel_sd": 0.0}, "prior_rel_sd"),
    ({"accel_noise_m_s2": float("nan")}, "accel_noise"),
])
def test_invalid_configuration_is_refused(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ParameterError, match=match):
        EstimatorConfig(**kwargs)  # type: ignore[arg-type]


def test_default_estimates_all_four() -> None:
    assert EstimatorConfig(measure=("npts",)).estimate == PARAM_NAMES
    assert EstimatorConfig(measure=("patient", "npts")).estimate == PARAM_NAMES
    assert EstimatorConfig(measure=("npts",), estimate=("k_n_per_m", "K_n_per_m")).estimate == ("K_n_per_m",
                                                                                                 "k_n_per_m")


def test_noise_figures_reach_the_filter() -> None:
    noisy = road_test(TRUTH, duration_s=3.0, seed=7, noise=ImuNoise(0.2, 0.02, (0.0,) * 3, (0.0,) * 3))
    # With R set ten times below the true noise the fit diagnostic must say so.
    est, _, _, _ = _estimate(noisy, EstimatorConfig(measure=("npts",), accel_noise_m_s2=0.02, gyro_noise_rad_s=0.002,
                                                    floor_accel_noise_m_s2=0.2, floor_gyro_noise_rad_s=0.02))
    assert not est.fit().ok
    est, _, _, _ = _estimate(noisy, EstimatorConfig(measure=("npts",), accel_noise_m_s2=0.2, gyro_noise_rad_s=0.02,
                                                    floor_accel_noise_m_s2=0.2, floor_gyro_noise_rad_s=0.02))
    assert est.fit().ok, est.fit().message


def test_updates_at_a_lower_rate_keep_the_estimate_and_every_floor_row(road: RoadTest) -> None:
    full, t_full, _, _ = _estimate(road, EstimatorConfig(measure=("npts",)))
    est, t, _, _ = _estimate(road, EstimatorConfig(measure=("npts",), update_rate_hz=250.0))
    # A 1 kHz NPTS IMU, one update in four: the other samples conditioned but not applied.
    assert est.counts["updates"] == pytest.approx(full.counts["updates"] / 4, abs=2)
    assert est.counts["late"] == 0
    np.testing.assert_array_equal(t, t_full)  # no floor row waits longer or is lost
    assert est.measured_counters["npts"].by_status["accepted"] == full.measured_counters["npts"].by_status["accepted"]
    for name in ("K_n_per_m", "C_ns_per_m"):
        assert _value(est, name) == pytest.approx(getattr(TRUTH, name), rel=0.05), name
    with pytest.raises(ParameterError, match="update_rate_hz"):
        EstimatorConfig(update_rate_hz=-1.0)


# --- blindness: each case against the good record, which must give no reason -----------------


def _stream_reasons(rt: RoadTest, npts: Imu, config: EstimatorConfig | None = None, *, chunk_s: float = 0.25,
                    corrupt_at_s: float | None = None, arrival_ns: np.ndarray | None = None,
                    ) -> tuple[Estimator, dict[str, float]]:
    """Floor and NPTS IMU in chunks of ``chunk_s`` of arrival time (the NPTS chunk first, as a
    second sensor a little ahead; ``arrival_ns``: when each NPTS sample arrives, on the floor's
    clock, by default its stamp); after each chunk, :meth:`Estimator.blind`. Returns the first
    time [s of floor time] each reason code appeared."""
    arrival = npts.stamp_ns if arrival_ns is None else arrival_ns
    pred = _floor_rows(rt)
    est = Estimator(config=config or EstimatorConfig(measure=("npts",)))
    t0 = int(rt.floor.stamp_ns[0])
    first: dict[str, float] = {}
    step = round(chunk_s * 1e9)
    for lo in range(t0, int(rt.floor.stamp_ns[-1]) + 1, step):
        m = (arrival >= lo) & (arrival < lo + step)
        if m.any():
            est.push_measured_batch("npts", npts.stamp_ns[m], npts.acc[m], npts.gyro[m])
        f = (pred.stamp_ns >= lo) & (pred.stamp_ns < lo + step)
        est.push_floor(pred.stamp_ns[f], pred.status[f], pred.raw[f])
        est.take()
        if corrupt_at_s is not None and lo - t0 >= corrupt_at_s * 1e9:
            est._cov[:] = np.nan  # a covariance gone bad, as rounding over a long run can leave it
            corrupt_at_s = None
        for r in est.blind():
            first.setdefault(r.code, (lo + step - t0) * 1e-9)
    return est, first


@pytest.fixture(scope="module")
def good_reasons(road: RoadTest) -> dict[str, float]:
    return _stream_reasons(road, road.npts)[1]


def test_a_good_record_gives_no_blind_reason(good_reasons: dict[str, float]) -> None:
    assert good_reasons == {}


def test_a_silent_imu_is_warned_within_5_s(road: RoadTest) -> None:
    stop = road.npts.stamp_ns[0] + 5_000_000_000
    keep = road.npts.stamp_ns < stop
    _, first = _stream_reasons(road, Imu(road.npts.stamp_ns[keep], road.npts.acc[keep], road.npts.gyro[keep]))
    assert set(first) == {"silent"}
    assert 5.0 < first["silent"] <= 10.0


def test_an_imu_mounted_180_deg_off_in_yaw_is_warned_within_5_s_as_reversed(road: RoadTest) -> None:
    # Rz(180 deg): the sensor's x and y read the vehicle's -x and -y (accelerations and rates).
    flip = np.array([-1.0, -1.0, 1.0])
    est, first = _stream_reasons(road, Imu(road.npts.stamp_ns, road.npts.acc * flip, road.npts.gyro * flip))
    assert "reversed" in first and first["reversed"] <= 5.0, first
    assert est.roll_rate_correlation("npts") < -0.5


def test_the_configured_mounting_undoes_the_reversal(road: RoadTest) -> None:
    import math

    from npts_roll.core.conditioning import ConditioningConfig

    flip = np.array([-1.0, -1.0, 1.0])
    pred = _floor_rows(road)
    est = Estimator(config=EstimatorConfig(measure=("npts",)),
                    conditioning={"npts": ConditioningConfig(mount_yaw_rad=math.pi)})
    est.push_measured_batch("npts", road.npts.stamp_ns, road.npts.acc * flip, road.npts.gyro * flip)
    est.push_floor(pred.stamp_ns, pred.status, pred.raw)
    assert est.blind() == []
    assert est.roll_rate_correlation("npts") > 0.9
    assert _value(est, "K_n_per_m") == pytest.approx(TRUTH.K_n_per_m, rel=0.05)


def test_stamps_behind_the_floor_are_warned_as_late(road: RoadTest) -> None:
    n = road.npts  # its clock 1 s behind: each sample arrives with the floor's of its true time
    _, first = _stream_reasons(road, Imu(n.stamp_ns - 1_000_000_000, n.acc, n.gyro), arrival_ns=n.stamp_ns)
    assert "late" in first and first["late"] <= 5.0, first


def test_stamps_ahead_of_the_floor_are_warned_as_ahead(road: RoadTest) -> None:
    n = road.npts  # its clock 4 s ahead
    _, first = _stream_reasons(road, Imu(n.stamp_ns + 4_000_000_000, n.acc, n.gyro), arrival_ns=n.stamp_ns)
    assert "ahead" in first and first["ahead"] <= 5.0, first


def test_an_imu_too_slow_for_the_modes_is_warned_as_rate(road: RoadTest) -> None:
    n = road.npts
    _, first = _stream_reasons(road, Imu(n.stamp_ns[::100], n.acc[::100], n.gyro[::100]))  # 10 Hz
    assert "rate" in first and first["rate"] <= 5.0, first
    assert "silent" not in first
    # Updates thinned on purpose (update_rate_hz: 10) from a good 1 kHz IMU: not a rate problem.
    _, thinned = _stream_reasons(road, n, EstimatorConfig(measure=("npts",), update_rate_hz=10.0))
    assert "rate" not in thinned, thinned


def test_a_numerical_restart_is_counted_warned_and_recovered(road: RoadTest) -> None:
    est, first = _stream_reasons(road, road.npts, corrupt_at_s=6.0)
    assert est.counts["numerical_restarts"] >= 1
    assert 6.0 <= first["numerical_restart"] <= 7.0
    assert est.blind() == []  # 2 s later the window holds no restart: seen again
    assert np.all(np.isfinite(est._z)) and _value(est, "K_n_per_m") == pytest.approx(TRUTH.K_n_per_m, rel=0.05)


# --- unsynchronised stamps, model mismatch, interval coverage -----------------------------------


def test_unsynchronised_imus_at_different_rates_with_an_offset_are_applied_at_their_own_time() -> None:
    # Simulated at 1 kHz: the floor IMU takes every tenth sample (100 Hz), the NPTS IMU every
    # fourth from the third (250 Hz: 3, 7, 11 ms ... never on a floor stamp, up to 9 ms between),
    # its clock 0.25 s ahead. Applied at the next floor stamp instead, the fit fails.
    rt1 = road_test(TRUTH, duration_s=10.0, rate_hz=1000.0, seed=12)
    f, n = rt1.floor, rt1.npts
    floor = Imu(f.stamp_ns[::10], f.acc[::10], f.gyro[::10])
    npts = Imu(n.stamp_ns[3::4] + 250_000_000, n.acc[3::4], n.gyro[3::4])
    assert np.all(np.isin(npts.stamp_ns - 250_000_000, floor.stamp_ns, invert=True))
    rt = RoadTest(floor, npts, rt1.patient, rt1.patient_vertical_m_s2, rt1.params, None, None)
    config = EstimatorConfig(measure=("npts",), stamp_offset_s=-0.25)
    est, t, rows, _ = _estimate(rt, config, npts=npts)
    assert est.counts["late"] == 0 and est.counts["updates"] > 2400
    for name in ("K_n_per_m", "C_ns_per_m"):
        assert _value(est, name) == pytest.approx(getattr(TRUTH, name), rel=0.05), name
    rel_s = (t - t[0]) * 1e-9
    nis, upper = fit_track(t, rows, config)
    assert np.all(nis[rel_s > 3.0] <= upper[rel_s > 3.0]), "the fit warned on a consistent record"
    assert est.blind() == []


def test_a_model_the_filter_does_not_share_stays_in_its_intervals_or_warns() -> None:
    # The truth's geometry differs from the filter's (springs 30 % further apart, the NPTS centre
    # of mass 20 % higher): not a parameter the filter knows. No silent failure: each estimate's
    # stated interval holds the truth, or the fit warns.
    base = TRUTH
    other = base.replace(d_m=base.d_m * 1.3, h_m=base.h_m * 1.2)
    rt = road_test(other, duration_s=12.0, seed=13)
    config = EstimatorConfig(measure=("npts", "patient"))
    est, t, rows, _ = _estimate(rt, config)
    rel_s = (t - t[0]) * 1e-9
    nis, upper = fit_track(t, rows, config)
    warned = bool(np.any(nis[rel_s > 3.0] > upper[rel_s > 3.0]))
    inside = all(_inside(p, getattr(other, p.name)) for p in est.parameters())
    assert inside or warned, [(p.name, p.value, p.sd, getattr(other, p.name)) for p in est.parameters()]


def test_stated_intervals_cover_the_truth_over_seeds() -> None:
    # Eight road tests, K, C, k, c each 15-30 % off, both IMUs: the 95 % intervals must hold the
    # truth about 95 % of the time. With 32 draws, 26 or fewer inside has probability 1.6 % for
    # a calibrated 95 % interval (binomial); an overconfident filter lands there.
    inside = 0
    rng = np.random.default_rng(40)
    for seed in range(8):
        f = rng.uniform(0.15, 0.3, 4) * rng.choice([-1.0, 1.0], 4) + 1.0
        truth = DEFAULT.replace(**{n: getattr(DEFAULT, n) * x for n, x in zip(PARAM_NAMES, f, strict=True)})
        rt = road_test(truth, duration_s=8.0, seed=100 + seed)
        est, _, _, _ = _estimate(rt, EstimatorConfig(measure=("npts", "patient")))
        inside += sum(_inside(p, getattr(truth, p.name)) for p in est.parameters())
    assert inside >= 27, inside
