"""Offline replay of a 278 s, 1 kHz floor-IMU bag: wall time, real-time factor, and the ratio to a
bare iteration over the same bag's raw messages with rosbags, measured side by side in one run.

Targets (issue): at least 300 x real time, at most twice the bare iteration. The cost of also
writing predictions.mcap is reported on its own line.

    python bench/bench_replay.py [--bag DIR]   (default: makes out/bench_floor_278s once)
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from rosbags.highlevel import AnyReader

from npts_roll.core.params import RollParams
from npts_roll.tools.makebag import BagSpec, make_bag
from npts_roll.tools.replay import offline


def bare_iteration(bag: Path) -> tuple[float, int]:
    t0 = time.perf_counter()
    n = 0
    with AnyReader([bag]) as reader:
        for _conn, _ts, _raw in reader.messages():
            n += 1
    return time.perf_counter() - t0, n


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--bag", type=Path, default=Path("out/bench_floor_278s"))
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    if not args.bag.exists():
        make_bag(args.bag, BagSpec(duration_s=278.0, imu_rate_hz=1000.0, measured=False), RollParams(),
                 command="bench/bench_replay.py")
    offline(args.bag, Path(tempfile.mkdtemp()) / "warm", plot=False, write_mcap=False)  # JIT cache, page cache
    rows = []
    for _ in range(args.repeat):
        bare, n = bare_iteration(args.bag)
        runs = {}
        for label, mcap, plot in (("summary+PSD+report", False, True), ("+ predictions.mcap", True, True),
                                  ("summary+PSD, no report", False, False)):
            out = Path(tempfile.mkdtemp())
            t0 = time.perf_counter()
            summary = offline(args.bag, out / "o", write_mcap=mcap, plot=plot)
            runs[label] = (time.perf_counter() - t0, summary)
            shutil.rmtree(out)
        rows.append((bare, n, runs))
    bare = min(r[0] for r in rows)
    n = rows[0][1]
    duration = 278.0
    print(f"bag: {args.bag}  messages: {n}  record: {duration:.0f} s")
    print(f"{'what':<28}{'wall s':>9}{'x realtime':>12}{'/ bare iter':>13}{'us/msg':>9}")
    print(f"{'bare rosbags iteration':<28}{bare:9.3f}{duration / bare:12.0f}{1.0:13.2f}{bare / n * 1e6:9.2f}")
    for label in rows[0][2]:
        wall = min(r[2][label][0] for r in rows)
        print(f"{label:<28}{wall:9.3f}{duration / wall:12.0f}{wall / bare:13.2f}{wall / n * 1e6:9.2f}")
    parts = rows[-1][2]["+ predictions.mcap"][1]["wall_s"]
    print("breakdown of the last run with predictions.mcap (s): "
          + ", ".join(f"{k} {v:.3f}" for k, v in parts.items()))


if __name__ == "__main__":
    main()
