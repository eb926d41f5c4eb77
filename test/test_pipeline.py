from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from npts_roll.core import model
from npts_roll.core.conditioning import ConditioningConfig
from npts_roll.core.errors import ParameterError
from npts_roll.core.integrate import simulate
from npts_roll.core.params import RollParams
from npts_roll.core.pipeline import Pipeline
from npts_roll.sim.imu_sim import ImuNoise, floor_imu
from npts_roll.sim.roadgen import sines_motion

P = RollParams()
T0_NS = 1_700_000_000_000_000_000


def sines_1_40_hz(t: np.ndarray, seed: int = 1) -> np.ndarray:
    """Floor inputs [z, zd, zdd, ydd, theta, thetad] from sums of sines over 1-40 Hz (SAE)."""
    rng = np.random.default_rng(seed)
    freqs = (1, 2, 3, 5, 8, 9, 12, 16, 20, 30, 40)
    phases = [rng.uniform(0, 2 * np.pi, 3) for _ in freqs]
    return sines_motion(
        t,
        heave=[(f, 0.3, ph[0]) for f, ph in zip(freqs, phases, strict=True)],
        sway=[(f, 0.2, ph[1]) for f, ph in zip(freqs, phases, strict=True)],
        roll=[(f, 0.5, ph[2]) for f, ph in zip(freqs, phases, strict=True)],
    ).model_inputs()


def rel_rms(got: np.ndarray, ref: np.ndarray) -> float:
    return float(np.sqrt(np.mean((got - ref) ** 2)) / np.sqrt(np.mean(ref**2)))


MOUNTS = [
    ConditioningConfig(),
    ConditioningConfig(mount_roll_rad=np.pi),  # upside down
    ConditioningConfig(mount_yaw_rad=np.pi / 2, mount_pitch_rad=0.05),  # sideways, slightly pitched
    ConditioningConfig(sensor_frame="frd", mount_yaw_rad=-0.3),
]


@pytest.mark.parametrize("fs_hz", [200.0, 1000.0])
@pytest.mark.parametrize("cfg", MOUNTS, ids=["flu", "upside-down", "sideways", "frd"])
def test_predictions_match_the_model_driven_by_exact_inputs(fs_hz: float, cfg: ConditioningConfig) -> None:
    t = np.arange(0.0, 15.0, 1 / fs_hz)
    w = sines_1_40_hz(t)
    truth = simulate(P, t, w, form=model.ABSOLUTE).outputs
    acc, gyro = floor_imu(w[:, 2], w[:, 3], w[:, 4], w[:, 5], cfg)  # gravity, tilt leak, mounting
    status, pred = Pipeline(P, conditioning=cfg).push_batch(T0_NS + np.round(t * 1e9).astype(np.int64), acc, gyro)
    assert len(pred) == t.size and np.all(status == 0)
    settled = t > 5.0
    # ROS convention: z up, y left (the SAE outputs change sign); roll is the same number.
    pairs = {
        "npts_vertical": (pred.npts_vertical_m_s2, -truth[:, 5]),
        "patient_vertical": (pred.patient_vertical_m_s2, -truth[:, 7]),
        "npts_roll_acc": (pred.npts_roll_acc_rad_s2, truth[:, 1]),
        "patient_lateral": (pred.patient_lateral_m_s2, -truth[:, 6]),
    }
    for name, (got, ref) in pairs.items():
        assert rel_rms(got[settled], ref[settled]) < 0.03, name  # the 3 % RMS


@pytest.mark.parametrize("cfg", MOUNTS[1:3], ids=["upside-down", "sideways"])
def test_conditioned_inputs_are_the_floor_motion(cfg: ConditioningConfig) -> None:
    """The model's inputs themselves: the outputs alone barely see sway (the Ix ydd / (r - s)
    moment is ~1 % of the spring moment), so a tilt-compensation error must be caught here."""
    fs_hz = 1000.0
    t = np.arange(0.0, 30.0, 1 / fs_hz)
    w = sines_1_40_hz(t, seed=9)
    acc, gyro = floor_imu(w[:, 2], w[:, 3], w[:, 4], w[:, 5], cfg)
    _, pred = Pipeline(P, conditioning=cfg).push_batch(T0_NS + np.round(t * 1e9).astype(np.int64), acc, gyro)
    settled = t > 16.0  # five time constants of the 0.05 Hz corner: the start-up offsets are gone
    zdd, ydd, theta, thetad = (pred.raw[settled, 14 + j] for j in range(4))
    # First-order high-pass at 0.05 Hz: |H - 1| <= fc / f = 5 % at the 1 Hz component, less above;
    # the components are equal in acceleration, so the r.m.s. error is ~1.5 %.
    assert rel_rms(zdd, w[settled, 2]) < 0.03
    assert rel_rms(ydd, w[settled, 3]) < 0.03
    # theta is dominated by its 1 Hz component (amplitude ~ 1/f^2), where the leaky integrator's
    # error is fc / f = 5 %.
    assert rel_rms(theta, w[settled, 4]) < 0.08
    assert rel_rms(thetad, w[settled, 5]) < 0.05


def test_still_tilted_imu_with_bias_and_noise_stays_quiet_for_ten_minutes() -> None:
    fs_hz = 200.0
    t = np.arange(0.0, 600.0, 1 / fs_hz)
    tilt = np.full(t.size, np.deg2rad(4.0))
    cfg = ConditioningConfig()
    noise = ImuNoise(accel_sigma_m_s2=0.02, gyro_sigma_rad_s=0.002,
                     accel_bias_m_s2=(0.05, 0.05, 0.05), gyro_bias_rad_s=(0.01, 0.01, 0.01))
    acc, gyro = floor_imu(np.zeros(t.size), np.zeros(t.size), tilt, np.zeros(t.size), cfg,
                          noise=noise, rng=np.random.default_rng(7))
    _, pred = Pipeline(P, conditioning=cfg).push_batch(T0_NS + np.round(t * 1e9).astype(np.int64), acc, gyro)
    patient = pred.patient_vertical_m_s2
    rms_all = np.sqrt(np.mean(patient**2))
    minute = int(60 * fs_hz)
    rms_first, rms_last = (np.sqrt(np.mean(patient[sl] ** 2)) for sl in (slice(minute, 2 * minute), slice(-minute, None)))
    assert rms_all < 0.05
    assert rms_last < 1.5 * rms_first + 1e-3  # no growth: bias and drift do not accumulate
    assert np.isfinite(pred.raw).all()
    assert np.abs(pred.state[:, 1]).max() < 0.2  # roll estimate bounded (gyro bias / wc)


def stream(n: int = 400, fs_hz: float = 500.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(n) / fs_hz
    w = sines_1_40_hz(t, seed=4)
    acc, gyro = floor_imu(w[:, 2], w[:, 3], w[:, 4], w[:, 5], ConditioningConfig())
    return T0_NS + np.round(t * 1e9).astype(np.int64), acc, gyro


def test_bad_input_matrix_is_counted_and_outputs_stay_finite() -> None:
    stamps, acc, gyro = stream()
    acc[10] = np.nan
    gyro[20, 1] = np.inf
    acc[30, 2] = 200.0  # beyond 16 g
    gyro[40, 0] = 40.0  # beyond 2000 deg/s
    stamps[51] = stamps[50]  # duplicate
    stamps[61] = stamps[60] - 1_000_000  # 1 ms back: out of order
    stamps[100:] += 500_000_000  # a 0.5 s gap: reset
    stamps[200:] -= 5_000_000_000  # 5 s back: a looped bag, reset
    pipe = Pipeline(P)
    _status, pred = pipe.push_batch(stamps, acc, gyro)
    c = pipe.counters.by_status
    assert (c["nonfinite"], c["saturated"], c["duplicate"], c["out_of_order"]) == (2, 2, 1, 1)
    assert (c["gap_reset"], c["backjump_reset"]) == (1, 1)
    assert pipe.counters.received == stamps.size
    assert pipe.counters.answered == len(pred) == stamps.size - 6  # nothing lost: answered or counted
    assert np.isfinite(pred.raw).all()
    # A reset restarts at equilibrium: zero dynamic acceleration at that very sample.
    at_reset = pred.status != 0
    assert np.abs(pred.patient_vertical_m_s2[at_reset]).max() < 1e-9


def test_single_sample_pushes_equal_the_batch_bit_for_bit() -> None:
    stamps, acc, gyro = stream(300)
    acc[5] = np.nan
    stamps[100:] += 300_000_000
    _, batch = Pipeline(P).push_batch(stamps, acc, gyro)
    pipe = Pipeline(P)
    rows = [r for i in range(stamps.size) if (r := pipe.push(int(stamps[i]), acc[i], gyro[i])[1]) is not None]
    assert_allclose(np.array(rows), batch.raw, rtol=0, atol=1e-12)
    assert pipe.counters.by_status["nonfinite"] == 1


def test_orientation_gives_the_floor_roll_when_enabled() -> None:
    fs_hz = 500.0
    t = np.arange(0.0, 4.0, 1 / fs_hz)
    theta = 0.02 * np.sin(2 * np.pi * 3 * t) + 0.05  # includes a static tilt the gyro cannot see
    thetad = 0.02 * 2 * np.pi * 3 * np.cos(2 * np.pi * 3 * t)
    cfg = ConditioningConfig(use_orientation=True, mount_yaw_rad=0.4)
    acc, gyro = floor_imu(np.zeros(t.size), np.zeros(t.size), theta, thetad, cfg)
    # Sensor orientation in the z-up world: vehicle roll theta, then the mounting yaw.
    from npts_roll.core.frames import rotation_rpy

    quats = []
    for th in theta:
        r = rotation_rpy(th, 0.0, 0.0) @ rotation_rpy(0.0, 0.0, 0.4)
        wq = np.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
        quats.append([(r[2, 1] - r[1, 2]) / (4 * wq), (r[0, 2] - r[2, 0]) / (4 * wq), (r[1, 0] - r[0, 1]) / (4 * wq), wq])
    stamps = T0_NS + np.round(t * 1e9).astype(np.int64)
    _, pred = Pipeline(P, conditioning=cfg).push_batch(stamps, acc, gyro, np.array(quats))
    assert_allclose(pred.raw[:, 16], theta, atol=1e-9)  # input column theta
    # A still NPTS follows a static tilt: q2 at equilibrium equals the tilt.
    assert pred.state[0, 1] == pytest.approx(np.sin(theta[0]), abs=1e-9)


def test_invalid_conditioning_options_are_refused() -> None:
    with pytest.raises(ParameterError, match="sensor_frame"):
        ConditioningConfig(sensor_frame="enu")
    with pytest.raises(ParameterError, match="highpass_hz"):
        ConditioningConfig(highpass_hz=5.0)
    with pytest.raises(ParameterError, match="sensor_timeout_s"):
        ConditioningConfig(sensor_timeout_s=0.0)


def test_a_stamp_before_the_epoch_is_rejected_as_bad_stamp_and_the_stream_goes_on() -> None:
    """One flipped sign bit in header.stamp.sec among 5000 samples: that sample is counted as
    bad_stamp, the rest are answered as if it had never come, and no output is stamped < 0."""
    stamps, acc, gyro = stream(5000)
    sec = stamps // 1_000_000_000
    flipped = stamps.copy()
    flipped[2500] = (sec[2500] - 2**31) * 1_000_000_000 + stamps[2500] % 1_000_000_000  # int32 sign bit
    assert flipped[2500] < 0
    pipe = Pipeline(P)
    _status, pred = pipe.push_batch(flipped, acc, gyro)
    assert pipe.counters.rejected["bad_stamp"] == 1 and pipe.counters.answered == 4999
    assert pipe.counters.by_status["gap_reset"] == 0 and pipe.counters.by_status["backjump_reset"] == 0
    assert len(pred) == 4999 and int(pred.stamp_ns.min()) >= 0
    keep = np.arange(5000) != 2500
    _, clean = Pipeline(P).push_batch(stamps[keep], acc[keep], gyro[keep])
    assert_allclose(pred.raw, clean.raw, rtol=0, atol=0)  # as if it had never come
    # The same one sample at a time (the node's path).
    single = Pipeline(P)
    codes = [single.push(int(flipped[i]), acc[i], gyro[i])[0] for i in range(2490, 2510)]
    assert codes.count(8) == 1 and single.counters.rejected["bad_stamp"] == 1


def test_the_rejection_causes_are_named_in_the_counters() -> None:
    assert set(Pipeline(P).counters.rejected) == {"nonfinite", "saturated", "duplicate", "out_of_order", "bad_stamp"}
