"""Reading and writing a 278 s, 1 kHz Imu bag: rosbags alone versus npts_roll.io.bags / npts_roll.io.cdr.

Writes the bag to a temporary directory, then times, in one run and side by side:

* bare rosbags iteration over raw messages (``for conn, ts, raw in reader.messages()``),
* ``read_imu`` (open + read + decode to arrays; its own mcap chunk reader where it applies),
* ``iter_raw`` + ``decode_imu_batch`` (the generic path: rosbags iteration, join, decode),
* rosbags ``deserialize_cdr`` per message, and rosbags ``serialize_cdr`` per message versus
  ``encode_imu_batch`` / ``encode_accel_stamped_batch`` / ``encode_joint_state_batch``,
* rosbags ``Writer.write`` per message versus ``BagSink.write_raw_batch``.

Each timing is the best of ``--repeat`` runs (the machine is shared, so the minimum is the
figure to compare). The first call of each numba kernel, which loads it from numba's cache
(or compiles it), is timed apart. Not part of the test suite.

Usage: ``.venv/bin/python bench/bench_bag_iter.py [--seconds 278] [--rate-hz 1000] [--storage mcap]``
"""

from __future__ import annotations

import argparse
import gc
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from npts_roll.io import bags, cdr

IMU = "sensor_msgs/msg/Imu"


def _best(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        gc.collect()  # earlier runs' garbage is not charged to this one
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def _synthetic_imu(n: int, rate_hz: float) -> cdr.ImuBatch:
    rng = np.random.default_rng(278)
    t0_ns = 1_700_000_000_000_000_000
    return cdr.ImuBatch(
        stamp_ns=t0_ns + (np.arange(n) * (1e9 / rate_hz)).astype(np.int64),
        orientation=np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)),
        orientation_cov=np.tile([-1.0] + [0.0] * 8, (n, 1)),
        angular_velocity=rng.normal(0.0, 0.02, size=(n, 3)),
        angular_velocity_cov=np.zeros((n, 9)),
        linear_acceleration=rng.normal([0.0, 0.0, 9.81], 0.3, size=(n, 3)),
        linear_acceleration_cov=np.zeros((n, 9)),
        frame_id="floor_imu_link",
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=278.0)
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--storage", choices=["mcap", "sqlite3"], default="mcap")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--deserialize-sample", type=int, default=20_000, help="messages for the per-message rosbags timings")
    args = ap.parse_args()

    from rosbags.rosbag2 import Reader, StoragePlugin, Writer

    n = round(args.seconds * args.rate_hz)
    batch = _synthetic_imu(n, args.rate_hz)
    store = cdr.jazzy_typestore()
    rows: list[tuple[str, float, int]] = []  # (what, seconds, messages)

    # First calls: numba kernels come from the on-disk cache (or compile on a fresh checkout).
    t0 = time.perf_counter()
    small = cdr.encode_imu_batch(batch.select(np.arange(2)))
    cdr.decode_imu_batch(small)
    first_call_s = time.perf_counter() - t0

    raws = cdr.encode_imu_batch(batch)
    rows.append(("encode_imu_batch", _best(lambda: cdr.encode_imu_batch(batch), args.repeat), n))
    z3 = np.zeros((n, 3))
    rows.append(
        (
            "encode_accel_stamped_batch",
            _best(lambda: cdr.encode_accel_stamped_batch(batch.stamp_ns, "npts", z3, z3), args.repeat),
            n,
        )
    )
    rows.append(
        (
            "encode_joint_state_batch (3 joints)",
            _best(lambda: cdr.encode_joint_state_batch(batch.stamp_ns, "npts", ["q1", "q2", "q3"], z3, z3), args.repeat),
            n,
        )
    )
    k = min(args.deserialize_sample, n)
    msgs = [store.deserialize_cdr(r, IMU) for r in raws[:k]]
    rows.append(("rosbags serialize_cdr per message", _best(lambda: [store.serialize_cdr(m, IMU) for m in msgs], 1), k))

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "imu_278s"

        def write_ours() -> None:
            target = Path(tmp) / f"ours_{time.perf_counter_ns()}"
            with bags.write_bag(target, storage=args.storage) as sink:
                sink.add_topic("/floor/imu", IMU)
                sink.write_raw_batch("/floor/imu", batch.stamp_ns, raws)

        def write_rosbags() -> None:
            target = Path(tmp) / f"rosbags_{time.perf_counter_ns()}"
            plugin = StoragePlugin.MCAP if args.storage == "mcap" else StoragePlugin.SQLITE3
            with Writer(target, version=9, storage_plugin=plugin) as writer:
                conn = writer.add_connection("/floor/imu", IMU, typestore=store)
                for t, raw in zip(batch.stamp_ns.tolist(), raws, strict=True):
                    writer.write(conn, t, raw)

        rows.append(("rosbags Writer.write per message", _best(write_rosbags, 1), n))
        rows.append(("BagSink.write_raw_batch", _best(write_ours, args.repeat), n))

        with bags.write_bag(path, storage=args.storage, custom_data={"synthetic": "true"}) as sink:
            sink.add_topic("/floor/imu", IMU)
            sink.write_raw_batch("/floor/imu", batch.stamp_ns, raws)

        def bare() -> None:
            with Reader(path) as reader:
                for _conn, _ts, _raw in reader.messages():
                    pass

        def ours() -> None:
            with bags.open_bag(path) as source:
                got = bags.read_imu(source)
            assert got.n_accepted == n

        def generic() -> None:
            with bags.open_bag(path) as source:
                out = [m.rawdata for m in bags.iter_raw(source, ["/floor/imu"])]
            cdr.decode_imu_batch(out)

        t0 = time.perf_counter()
        with bags.open_bag(path) as source:
            bags.read_imu(source)
        first_read_s = time.perf_counter() - t0

        rows.append(("rosbags bare iteration (reader.messages())", _best(bare, args.repeat), n))
        rows.append(("read_imu (iterate + join + decode)", _best(ours, args.repeat), n))
        rows.append(("iter_raw + decode_imu_batch (generic path)", _best(generic, args.repeat), n))
        rows.append(
            ("rosbags deserialize_cdr per message", _best(lambda: [store.deserialize_cdr(r, IMU) for r in raws[:k]], 1), k)
        )

    buf, offsets, lengths = cdr.join_raw(raws)
    rows.append(("join_raw (bytes list -> one buffer)", _best(lambda: cdr.join_raw(raws), args.repeat), n))
    rows.append(("decode_imu_buffer (decode only)", _best(lambda: cdr.decode_imu_buffer(buf, offsets, lengths), args.repeat), n))

    per = {what: s / m * 1e6 for what, s, m in rows}
    ref = per["rosbags bare iteration (reader.messages())"]
    print(f"{n} Imu messages ({args.seconds:g} s at {args.rate_hz:g} Hz), {args.storage}, best of {args.repeat}")
    print(f"first numba calls (cache load or compile): {first_call_s * 1e3:.0f} ms; first read_imu: {first_read_s * 1e3:.0f} ms")
    print(f"{'':48s} {'us/msg':>8s} {'x bare iter':>12s} {'x real time':>12s}")
    for what, s, m in rows:
        us = s / m * 1e6
        realtime = (m / args.rate_hz) / s
        print(f"{what:48s} {us:8.3f} {us / ref:12.2f} {realtime:12.0f}")
    ours_us = per["read_imu (iterate + join + decode)"]
    print(
        f"read_imu: {ours_us:.2f} us/msg = {ours_us / ref:.2f}x the bare rosbags iteration and "
        f"1/{per['rosbags deserialize_cdr per message'] / ours_us:.0f} of rosbags deserialize per message"
    )


if __name__ == "__main__":
    main()
