"""make-bag in chunks: the same messages whatever the chunk size, the bundled bag regenerated to
rounding, and long records as cross-faded road tiles that keep ISO 8608 statistics."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
from numpy.testing import assert_allclose, assert_array_equal, assert_array_less
from rosbags.highlevel import AnyReader
from scipy import signal

from npts_roll.core.params import RollParams
from npts_roll.io.cdr import ImuBatch, decode_imu_batch
from npts_roll.jobs.makebag import BagSpec, make_bag
from npts_roll.sim import road, roadgen
from npts_roll.sim.stream import FloorStream, TilePlan, Tiling, fork, skip_normals
from npts_roll.sim.vehicle import MountPoint, VehicleParams

ROOT = Path(__file__).resolve().parent.parent
BUNDLED = ROOT / "bags" / "arterial_small"


def _messages(bag: Path) -> list[tuple[str, int, bytes]]:
    with AnyReader([bag]) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


def _same_messages(a: Path, b: Path) -> None:
    ma, mb = _messages(a), _messages(b)
    assert len(ma) == len(mb)
    # Message for message: topic, log time and every CDR byte (stamps, readings, covariances).
    for i, (x, y) in enumerate(zip(ma, mb, strict=True)):
        assert x == y, f"message {i} differs: {x[:2]} against {y[:2]}"


def test_small_chunks_write_the_one_shot_messages(tmp_path: Path) -> None:
    spec = BagSpec(duration_s=7.3, imu_rate_hz=200.0, seed=5)
    whole = make_bag(tmp_path / "whole", spec, RollParams(), command="test", chunk_s=1e9)
    # 0.37 s at 400 Hz: 148 samples, so chunks end mid-way through filter and RK memory.
    small = make_bag(tmp_path / "small", spec, RollParams(), command="test", chunk_s=0.37)
    assert whole["messages"] == small["messages"] == 3 * 1460
    _same_messages(tmp_path / "whole", tmp_path / "small")
    # The summary's RMS is summed in pieces: equal to rounding.
    assert_allclose(small["floor_vertical_rms_m_s2"], whole["floor_vertical_rms_m_s2"], rtol=1e-12)


def test_one_shot_chain_gives_the_chunked_floor_motion() -> None:
    spec = road.RoadSpec("C", speed_m_s=19.0, duration_s=40.0, fs_hz=400.0)
    one = roadgen.road_floor_motion(spec, VehicleParams(), MountPoint(), np.random.default_rng(3))
    rng = np.random.default_rng(3)
    parts = list(FloorStream(spec, VehicleParams(), MountPoint(), rng).chunks(999))
    assert_array_equal(np.concatenate([p.zdd_m_s2 for p in parts]), one.zdd_m_s2)
    assert_array_equal(np.concatenate([p.theta_rad for p in parts]), one.theta_rad)
    assert_array_equal(np.concatenate([p.t_s for p in parts]), one.t_s)
    # The stream leaves rng where the one-shot generation leaves it (the IMU noise comes next).
    after = np.random.default_rng(3)
    roadgen.road_floor_motion(spec, VehicleParams(), MountPoint(), after)
    assert rng.standard_normal() == after.standard_normal()


def _readings(bag: Path) -> tuple[list[tuple[str, int]], ImuBatch]:
    """(topic, log time) of every message, and the messages decoded by the replay's decoder."""
    with AnyReader([bag]) as reader:
        messages = [(c.topic, t, raw) for c, t, raw in reader.messages()]
    return [(topic, t) for topic, t, _ in messages], decode_imu_batch([raw for _, _, raw in messages])


def test_bundled_bag_is_regenerated_in_chunks(tmp_path: Path) -> None:
    # bags/arterial_small was written by the one-shot generator (`make bag`, its metadata's
    # command); writing it in 1.5 s chunks must give every message again. Bit for bit only on the
    # CPU that wrote it: numpy's FFT and sums take other SIMD paths elsewhere (AVX2 against
    # AVX-512), which moves readings by about 1e-15 of full scale. So stamps, frames, covariances
    # and the message count are compared exactly and the readings to 1e-12 of each channel's
    # full scale; chunked against one-shot on one machine is bit for bit above.
    spec = BagSpec(duration_s=60.0, imu_rate_hz=500.0, seed=1, compression="chunk")
    make_bag(tmp_path / "again", spec, RollParams(), command="test", chunk_s=1.5)
    keys_a, a = _readings(BUNDLED)
    keys_b, b = _readings(tmp_path / "again")
    assert len(keys_a) == 3 * 30000
    assert keys_a == keys_b
    assert a.frame_ids() == b.frame_ids()
    for exact in ("stamp_ns", "orientation", "orientation_cov", "angular_velocity_cov", "linear_acceleration_cov"):
        assert_array_equal(getattr(a, exact), getattr(b, exact), err_msg=exact)
    read_a = np.hstack([a.linear_acceleration, a.angular_velocity])
    read_b = np.hstack([b.linear_acceleration, b.angular_velocity])
    full_scale = np.abs(read_a).max(axis=0)
    assert np.all(full_scale > 0)
    assert_array_less(np.abs(read_a - read_b).max(axis=0), 1e-12 * full_scale)


def test_skip_and_fork_follow_one_stream() -> None:
    rng = np.random.default_rng(11)
    ahead = fork(rng)
    skip_normals(ahead, 2_500_000)  # more than one skip block
    whole = np.random.default_rng(11).standard_normal(2_500_003)
    assert_array_equal(ahead.standard_normal(3), whole[-3:])
    assert_array_equal(rng.standard_normal(3), whole[:3])  # the fork left rng alone


# --- records longer than one tile ------------------------------------------------------------

# Short tiles so a test sees several fades: 120 s tiles cross-faded over 20 s.
TILING = Tiling(single_tile_max_s=100.0, tile_s=120.0, fade_s=20.0)
# 20.05 m/s puts the rear axle (4.01 m) exactly 40 samples at 200 Hz behind the front.
LONG = road.RoadSpec("C", speed_m_s=20.05, duration_s=655.36, fs_hz=200.0)


def test_tile_plan_covers_the_record_with_equal_tiles() -> None:
    plan = TilePlan.for_spec(LONG, TILING)
    # ceil((131072 - 4000) / (24000 - 4000)) = 7 tiles of (131072 + 6 * 4000) / 7 -> 22154 samples.
    assert (plan.count, plan.length, plan.fade) == (7, 22154, 4000)
    assert plan.start(plan.count - 1) + plan.length >= plan.n_samples > plan.start(plan.count - 1) + plan.fade
    pos = np.arange(plan.n_samples)
    for lag in (0.0, 40.0, 17.25):
        weights = np.array([plan.weight(j, pos, lag) for j in range(plan.count)])
        # Power-complementary: squares add to one everywhere, so the variance is kept through fades.
        assert_allclose(np.sum(weights**2, axis=0), 1.0, rtol=1e-12)
        # Tile 1 fades in over its first 4000 samples: sin(pi/2 * 0.5) half-way, hand-computed.
        assert_allclose(plan.weight(1, np.array([plan.start(1) + 2000]), lag), math.sin(math.pi / 4) if lag == 0 else
                        math.sin(0.5 * math.pi * (2000 - lag) / 4000), rtol=1e-12)
    assert TilePlan.for_spec(replace(LONG, duration_s=90.0), TILING).count == 1


def test_tiled_road_is_one_road_for_front_and_rear() -> None:
    stream = FloorStream(LONG, VehicleParams(), MountPoint(), np.random.default_rng(2), tiling=TILING)
    u = stream.road_chunk(0, LONG.n_samples)
    # Rear tyres drive over the front tracks 40 samples later, through every fade too.
    assert_allclose(u[40:, 2:], u[:-40, :2], atol=1e-12 * np.max(np.abs(u)))


def test_tiled_road_keeps_the_iso8608_spectrum_and_level_through_fades() -> None:
    stream = FloorStream(LONG, VehicleParams(), MountPoint(), np.random.default_rng(4), tiling=TILING)
    left = -stream.road_chunk(0, LONG.n_samples)[:, 0]  # elevation, up positive
    nperseg = 4096
    fs_per_m = 1.0 / LONG.dx_m
    n, psd = signal.welch(left, fs=fs_per_m, nperseg=nperseg)
    band = (n >= 0.03) & (n <= 2.5)
    ratio = psd[band] / road.iso8608_psd_m3(n[band], "C")
    # Welch scatter of a bin (see test_roadgen._welch_relative_std): ~9 % here; the mean of
    # ~500 bins within 4 standard errors, as for one periodic road.
    k = 2 * LONG.n_samples // nperseg - 1
    rel_std = math.sqrt(2.0 / (2.0 * k / (1.0 + 2.0 * 0.167**2)))
    assert abs(ratio.mean() - 1.0) < 4.0 * rel_std / math.sqrt(band.sum()) + 0.01
    # No jump where one tile hands over to the next: slopes in the fades are as elsewhere.
    plan = stream.tiles
    slope = np.diff(left)
    in_fade = np.zeros(slope.size, bool)
    for j in range(1, plan.count):
        in_fade[plan.start(j):plan.start(j) + plan.fade] = True
    assert np.max(np.abs(slope[in_fade])) < 1.5 * np.max(np.abs(slope[~in_fade]))
    assert_allclose(np.std(left[:-1][in_fade]), np.std(left[:-1][~in_fade]), rtol=0.25)


def test_tiled_floor_motion_is_the_same_in_any_chunks() -> None:
    def run(chunk: int) -> np.ndarray:
        stream = FloorStream(LONG, VehicleParams(), MountPoint(), np.random.default_rng(8), tiling=TILING)
        return np.concatenate([p.zdd_m_s2 for p in stream.chunks(chunk)])

    a, b = run(5000), run(7777)
    assert_array_equal(a, b)
    assert a.size == LONG.n_samples and np.all(np.isfinite(a))


# --- memory ----------------------------------------------------------------------------------

_PEAK = (
    "import resource, sys\n"
    "from pathlib import Path\n"
    "from npts_roll.core.params import RollParams\n"
    "from npts_roll.jobs.makebag import BagSpec, make_bag\n"
    "make_bag(Path(sys.argv[1]), BagSpec(duration_s=float(sys.argv[2]), imu_rate_hz=500.0), RollParams(), command='t')\n"
    "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)\n"  # KiB on Linux
)


def _peak_mib(out: Path, duration_s: float) -> float:
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-c", _PEAK, str(out), str(duration_s)], capture_output=True, text=True,
                         timeout=600, check=True)
    return int(run.stdout.split()[-1]) / 1024


def test_make_bag_memory_does_not_grow_with_the_record(tmp_path: Path) -> None:
    short = _peak_mib(tmp_path / "short", 10.0)
    long = _peak_mib(tmp_path / "long", 150.0)
    # Held whole, 140 s more of three IMUs at 500 Hz (1 kHz inside) is ~150 MB of arrays and
    # encoded messages; in chunks only the 150 s road (~5 MB) and its making grow.
    assert long - short < 60.0, (short, long)
