"""The online estimator against the targets of its design, measured side by side in one run.

A synthetic road test (ISO 8608 class C at 70 km/h, ``npts_roll.sim.road_test``, the make-bag chain)
whose true K, C, k, c are 20 % stiffer, 20 % less damped, 25 % stiffer and 15 % less damped than
the paper's; the estimator sees the floor IMU and the NPTS IMU (and, in one row, the patient IMU).

* patient vertical RMS error against the recorded ``/patient/imu`` (vertical specific force minus
  g, mean removed), the estimate's over the open-loop prediction's with the default parameters
  (target <= 1/3);
* K and C within 5 % within 60 s: the error at 60 s and the time after which it stays within 5 %;
* the patient's Wk-weighted a_w from the estimate against that of the recorded patient IMU
  (target within 3 %);
* a 20 % step of K halfway through a record: the delay of the fit diagnostic's first warning
  (target within 10 s) and the error of K at the end against the new value;
* cost per floor sample in the node's shape (one ``Pipeline.push`` and the estimator's
  ``push_measured`` / ``push_floor`` / ``take``, and the live measured transmission's
  ``push_body`` / ``push_floor``), beside ``Pipeline.push`` alone: median and p99
  microseconds, and the share of one core at 1 kHz.

    .venv/bin/python bench/bench_estimator.py            # 60 s records
    .venv/bin/python bench/bench_estimator.py --seconds 30
    .venv/bin/python bench/bench_estimator.py --seed 7 --truth 0.8,1.25,0.8,1.2   # other records
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

from npts_roll.analysis.iso2631 import WeightingFilter
from npts_roll.analysis.live_transmission import LiveTransmission
from npts_roll.analysis.spectra import WelchConfig
from npts_roll.core.conditioning import ACCEPTED
from npts_roll.core.estimator import (
    COL_PARAM,
    COL_PATIENT_FROM_FILTER,
    PARAM_NAMES,
    Estimator,
    EstimatorConfig,
    fit_track,
)
from npts_roll.core.params import RollParams
from npts_roll.core.pipeline import COL_W, N_COLS, Pipeline, Predictions
from npts_roll.sim.road_test import RoadTest, road_test

DEFAULT = RollParams()
TRUTH = DEFAULT.replace(K_n_per_m=DEFAULT.K_n_per_m * 1.2, C_ns_per_m=DEFAULT.C_ns_per_m * 0.8,
                        k_n_per_m=DEFAULT.k_n_per_m * 1.25, c_ns_per_m=DEFAULT.c_ns_per_m * 0.85)


def _run(rt: RoadTest, config: EstimatorConfig, prior: RollParams = DEFAULT,
         pipe: Pipeline | None = None) -> tuple[Estimator, np.ndarray, np.ndarray, Predictions]:
    # The pipeline at the estimator's priors, as in the node (its open loop is the patient's
    # until k and c are resolved).
    _, pred = (pipe or Pipeline(params=prior)).push_batch(rt.floor.stamp_ns, rt.floor.acc, rt.floor.gyro)
    est = Estimator(params=prior, config=config)
    for site in config.measure:
        imu = getattr(rt, site)
        est.push_measured_batch(site, imu.stamp_ns, imu.acc, imu.gyro)
    est.push_floor(pred.stamp_ns, pred.status, pred.raw)
    est.flush()
    t, rows = est.take()
    return est, t, rows, pred


#: Where the accuracy figures start [s of the record]: the targets are "from 60 s of road on"
#: (set by accuracy(); the step and decimated parts keep 2 s, the conditioning's start).
FROM_S = 2.0
FS_HZ = 1000.0


def _a_w(x: np.ndarray, fs_hz: float) -> float:
    y = WeightingFilter("Wk", fs_hz).apply(x - np.mean(x))
    return float(np.sqrt(np.mean(y[int(fs_hz * FROM_S):] ** 2)))


def _err(e: np.ndarray, recorded: np.ndarray) -> float:
    skip = slice(int(FS_HZ * FROM_S), None)
    d = e[skip] - e[skip].mean() - (recorded[skip] - recorded[skip].mean())
    return float(np.sqrt(np.mean(d ** 2)))


def accuracy(seconds: float, truth: RollParams, seed: int, rate_hz: float, from_s: float) -> None:
    global FROM_S, FS_HZ
    FROM_S, FS_HZ = from_s, rate_hz
    rt = road_test(truth, duration_s=seconds, seed=seed, rate_hz=rate_hz)
    recorded = rt.patient.acc[:, 2] - 9.81
    recorded = recorded - recorded.mean()
    f = [getattr(truth, n) / getattr(DEFAULT, n) for n in PARAM_NAMES]
    print(f"road test: {seconds:g} s at {rate_hz:g} Hz, seed {seed}, truth K x{f[0]:.3g}, C x{f[1]:.3g}, "
          f"k x{f[2]:.3g}, c x{f[3]:.3g} of the paper's values; errors and a_w from {from_s:g} s on")
    err_open = _err(Pipeline().push_batch(rt.floor.stamp_ns, rt.floor.acc, rt.floor.gyro)[1].patient_vertical_m_s2,
                    recorded)
    # What a K, C-only estimate can reach at best: the model with the true K and C and the paper's
    # k and c, open loop; and the model with every parameter true (sensor noise only).
    for label, p in (("open loop, true K, C, paper's k, c", DEFAULT.replace(K_n_per_m=truth.K_n_per_m,
                                                                             C_ns_per_m=truth.C_ns_per_m)),
                     ("open loop, all true", truth)):
        e = Pipeline(params=p).push_batch(rt.floor.stamp_ns, rt.floor.acc, rt.floor.gyro)[1].patient_vertical_m_s2
        print(f"{label:<40} pat. RMS err {_err(e, recorded):.3f}/{err_open:.3f} = {_err(e, recorded) / err_open:.3f}"
              f"   a_w {_a_w(e, rate_hz) / _a_w(recorded, rate_hz):.3f}")
    e_open = Pipeline().push_batch(rt.floor.stamp_ns, rt.floor.acc, rt.floor.gyro)[1].patient_vertical_m_s2
    print(f"{'open loop, paper values':<40} a_w {_a_w(e_open, rate_hz) / _a_w(recorded, rate_hz):.3f}")
    print(f"{'measured / estimated':<40} {'K err@end':>9} {'C err@end':>9} {'K,C<5% after':>12} "
          f"{'pat. RMS err est/open':>22} {'a_w est/rec':>11} {'k,c resolved':>12}")
    true_kc = DEFAULT.replace(k_n_per_m=truth.k_n_per_m, c_ns_per_m=truth.c_ns_per_m)
    held = PARAM_NAMES[:2]
    for label, config, prior in (
            ("npts, default (K, C, k, c)", EstimatorConfig(measure=("npts",)), DEFAULT),
            ("npts (K, C; k, c held)", EstimatorConfig(measure=("npts",), estimate=held), DEFAULT),
            ("npts (K, C; k, c held at the truth)", EstimatorConfig(measure=("npts",), estimate=held), true_kc),
            ("npts + patient, default (K, C, k, c)", EstimatorConfig(measure=("npts", "patient")), DEFAULT)):
        pipe = Pipeline(params=prior)
        est, t, rows, _ = _run(rt, config, prior, pipe)
        p = {q.name: q for q in est.parameters()}
        rel = rows[:, COL_PARAM] / np.array([getattr(truth, n) for n in PARAM_NAMES]) - 1
        bad = np.flatnonzero(np.any(np.abs(rel[:, :2]) > 0.05, axis=1))
        settle_s = (t[bad[-1]] - t[0]) * 1e-9 if bad.size else 0.0
        e = Predictions.from_rows(t, np.zeros(t.size, dtype=np.int8), rows[:, :N_COLS]).patient_vertical_m_s2
        err_est = _err(e, recorded)
        aw = _a_w(e, rate_hz) / _a_w(recorded, rate_hz)
        resolved = f"{int(p['k_n_per_m'].resolved)},{int(p['c_ns_per_m'].resolved)}"
        verdict = "meets" if err_est / err_open <= 1 / 3 and abs(aw - 1) <= 0.03 else "MISSES"
        closed = np.flatnonzero(rows[:, COL_PATIENT_FROM_FILTER] < 0.5)
        gate = f", patient from the filter from {(t[closed[-1]] - t[0]) * 1e-9 + 1 / rate_hz:.1f} s" if closed.size else ""
        inside = [abs(math.log(getattr(truth, q.name) / q.value)) <= 1.96 * q.sd / q.value for q in est.parameters()]
        i60 = min(int(60 * rate_hz), t.size - 1)
        print(f"{label:<40} {rel[-1, 0]:>+9.2%} {rel[-1, 1]:>+9.2%} {settle_s:>10.1f} s "
              f"{err_est:>8.3f}/{err_open:.3f} = {err_est / err_open:.3f} {aw:>11.3f} {resolved:>12}  {verdict}"
              + (f" (k {rel[-1, 2]:+.1%}, c {rel[-1, 3]:+.1%}; K, C at 60 s {rel[i60, 0]:+.1%}, {rel[i60, 1]:+.1%}"
                 f"{gate}; truth in the 95 % intervals: {','.join(str(int(x)) for x in inside)})"
                 if config.estimate == PARAM_NAMES else ""))
    print("targets: K, C within 5 % within 60 s; patient RMS error ratio <= 0.333; a_w ratio within 0.97..1.03."
          "\nThe patient targets need the true k and c: held at the paper's, the estimate is the model's at them.")


def step(seconds: float) -> None:
    global FROM_S, FS_HZ
    FROM_S, FS_HZ = 2.0, 1000.0
    half = seconds / 2
    after = TRUTH.replace(K_n_per_m=TRUTH.K_n_per_m * 1.2)
    rt = road_test(TRUTH, duration_s=seconds, seed=22, params_after=after, step_at_s=half)
    config = EstimatorConfig(measure=("npts",))
    est, t, rows, _ = _run(rt, config)
    rel_s = (t - t[0]) * 1e-9
    nis, upper = fit_track(t, rows, config)
    warned_before = float(np.mean(nis[(rel_s > 3) & (rel_s < half)] > upper[(rel_s > 3) & (rel_s < half)]))
    warned = np.flatnonzero((rel_s >= half) & (nis > upper))
    delay = rel_s[warned[0]] - half if warned.size else float("nan")
    k = rows[:, COL_PARAM][:, 0]
    within = np.abs(k / after.K_n_per_m - 1) <= 0.05
    late_bad = np.flatnonzero((rel_s >= half) & ~within)
    settle = rel_s[late_bad[-1]] - half if late_bad.size else 0.0
    print(f"K step x1.2 at {half:g} s of {seconds:g} s: first warning {delay:.2f} s after the step (target <= 10 s); "
          f"warnings before it {warned_before:.1%} of the time; K at the end {k[-1] / after.K_n_per_m - 1:+.2%} "
          f"of the new value, within 5 % from {settle:.1f} s after the step; fit at the end: {est.fit().message}")


def decimated(seconds: float, rate_hz: float) -> None:
    """Fewer measurement updates, the prediction still at every floor sample: the NPTS IMU at
    1 kHz with ``update_rate_hz`` (every sample conditioned, one update per 1/rate), beside every
    sample updating; default configuration otherwise, with the paper's and with the true k, c as priors."""
    global FROM_S, FS_HZ
    FROM_S, FS_HZ = 2.0, 1000.0
    rt = road_test(TRUTH, duration_s=seconds, seed=21)
    recorded = rt.patient.acc[:, 2] - 9.81
    recorded = recorded - recorded.mean()
    err_open = _err(Pipeline().push_batch(rt.floor.stamp_ns, rt.floor.acc, rt.floor.gyro)[1].patient_vertical_m_s2,
                    recorded)
    true_kc = DEFAULT.replace(k_n_per_m=TRUTH.k_n_per_m, c_ns_per_m=TRUTH.c_ns_per_m)
    for update_hz in (0.0, rate_hz):
        for prior, label in ((DEFAULT, "k, c priors: paper's"), (true_kc, "k, c priors: the truth")):
            est, t, rows, _ = _run(rt, EstimatorConfig(measure=("npts",), update_rate_hz=update_hz), prior)
            rel = rows[:, COL_PARAM] / np.array([getattr(TRUTH, n) for n in PARAM_NAMES]) - 1
            e = Predictions.from_rows(t, np.zeros(t.size, dtype=np.int8), rows[:, :N_COLS]).patient_vertical_m_s2
            print(f"updates {'every sample' if not update_hz else f'at {update_hz:g} Hz':<13} {label:<23} "
                  f"K {rel[-1, 0]:+.2%}, C {rel[-1, 1]:+.2%}; patient RMS err ratio {_err(e, recorded) / err_open:.3f}, "
                  f"a_w {_a_w(e, 1000.0) / _a_w(recorded, 1000.0):.3f} ({est.counts['updates']} updates)")


def cost(seconds: float, rate_hz: float) -> None:
    rt = road_test(TRUTH, duration_s=seconds, seed=23)
    f, n = rt.floor, rt.npts
    out = {}
    for label in ("pipeline", "pipeline + estimator", f"pipeline + estimator, updates at {rate_hz:g} Hz"):
        pipe = Pipeline()
        est = None if label == "pipeline" else Estimator(config=EstimatorConfig(
            measure=("npts",), update_rate_hz=rate_hz if label.endswith("Hz") else 0.0))
        tx = LiveTransmission(WelchConfig.matlab(1000.0, n_segments=30), ["npts"], window_segments=30,
                              max_delay_ns=50_000_000)
        lat = np.zeros(f.stamp_ns.size)
        stamp1 = np.zeros(1, dtype=np.int64)
        code1 = np.zeros(1, dtype=np.int8)
        no_t, no_c, no_rows = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int8), np.zeros((0, N_COLS))
        for i in range(f.stamp_ns.size):
            t0 = time.perf_counter_ns()
            code, row = pipe.push(int(f.stamp_ns[i]), f.acc[i], f.gyro[i])
            if est is not None:
                # As the node does (ros/estimation.py): a measured sample, then the rows it releases,
                # each sample also into the live measured transmission.
                m_code = est.push_measured("npts", int(n.stamp_ns[i]), n.acc[i], n.gyro[i])
                tx.push_body("npts", int(n.stamp_ns[i]), float(est.last_conditioned()[1]) if m_code == ACCEPTED else None)
                est.push_floor(no_t, no_c, no_rows)
                est.take()
                if row is not None:
                    stamp1[0] = f.stamp_ns[i]
                    code1[0] = code
                    tx.push_floor(int(f.stamp_ns[i]), float(row[COL_W.start]), code != ACCEPTED)
                    est.push_floor(stamp1, code1, row.reshape(1, N_COLS))
                est.take()
            lat[i] = (time.perf_counter_ns() - t0) * 1e-3
        lat = lat[1000:]
        out[label] = lat
        print(f"{label:<40} per sample: median {np.median(lat):7.1f} us, p99 {np.percentile(lat, 99):7.1f} us, "
              f"mean {lat.mean():7.1f} us = {lat.mean() / 10:.1f} % of a core at 1 kHz")
    base = np.median(out["pipeline"])
    for label, lat in out.items():
        if label != "pipeline":
            print(f"{label} / pipeline median cost: {np.median(lat) / base:.1f} x (same process, same samples, "
                  "one after the other)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=180.0, help="length of the accuracy record [s]")
    parser.add_argument("--rate", type=float, default=500.0, help="IMU rate of the accuracy record [Hz]")
    parser.add_argument("--from-s", type=float, default=60.0, help="accuracy figures from this time on [s]")
    parser.add_argument("--step-seconds", type=float, default=40.0, help="length of the step record [s]")
    parser.add_argument("--cost-seconds", type=float, default=6.0, help="samples timed one by one [s at 1 kHz]")
    parser.add_argument("--update-rate", type=float, default=250.0, help="update_rate_hz of the reduced-rate rows")
    parser.add_argument("--seed", type=int, default=21, help="road realisation of the accuracy record")
    parser.add_argument("--truth", default="1.2,0.8,1.25,0.85",
                        help="true K, C, k, c as factors of the paper's values (15-30 %% off: the target's scenario)")
    parser.add_argument("--only", default="accuracy,step,decimated,cost",
                        help="parts to run, comma separated (accuracy, step, decimated, cost)")
    args = parser.parse_args()
    parts = {p for p in args.only.split(",") if p}
    if not parts <= {"accuracy", "step", "decimated", "cost"}:
        parser.error(f"--only: unknown parts {sorted(parts - {'accuracy', 'step', 'decimated', 'cost'})}")
    factors = [float(v) for v in args.truth.split(",")]
    if len(factors) != 4:
        parser.error("--truth takes four factors: K,C,k,c")
    truth = DEFAULT.replace(**{n: getattr(DEFAULT, n) * f for n, f in zip(PARAM_NAMES, factors, strict=True)})
    if "accuracy" in parts:
        accuracy(args.seconds, truth, args.seed, args.rate, args.from_s)
    if "step" in parts:
        step(args.step_seconds)
    if "decimated" in parts:
        decimated(60.0, args.update_rate)
    if "cost" in parts:
        cost(args.cost_seconds, args.update_rate)
    load = os.getloadavg()[0]
    print(f"load average {load:.2f}" + (": UNDER LOAD, the cost figures are not a quiet machine's" if load > 2 else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
