"""Recordings of any length: the four targets of long records, measured side by side in one run.

1. ``memory``: peak RSS (``/usr/bin/time -f %M``) of ``npts-roll replay BAG --offline`` with
   report and predictions, on synthetic bags with floor, NPTS and patient IMUs at 1 kHz, at each
   of ``--hours`` (default 0.5, 2, 8). Targets: the longest at most 1.2x the shortest, and at
   most 1 GB. The peak RSS of the ``make-bag`` that wrote each bag is shown too (it writes in
   chunks: flat with length). Bags are written with mcap chunk compression and deleted after
   their replay (``--keep`` keeps them).
2. ``throughput``: a ``--throughput-s`` (default 3600 s) 1 kHz floor-IMU bag (uncompressed, as
   ``bench_replay.py``'s): the replay process
   (report and predictions) against a process that only iterates the bag's raw messages with
   rosbags (``bench_replay.BARE``). Target: at most 1.3x.
3. ``short``: the same on a 278 s floor-IMU bag. Target: at most 2x.
4. ``batch``: ``npts-roll batch`` of 4 recordings of ``--batch-s`` (default 600 s) at 1 kHz
   (three IMUs), ``--workers 2`` against ``--workers 1``. Target: at least 1.6x.

5. ``make-bag``: peak RSS of ``make-bag`` (three IMUs at 1 kHz, chunk compression) at each of
   ``--make-bag-s`` (default 600, 2400, 28800 s: 8 h). Targets: 2400 s at most 1.2x 600 s, and
   8 h under 1 GB. Each bag is deleted once measured.

Every timed pair runs interleaved, ``--rounds`` times (best of each shown), so that a busy spell
of the shared machine slows both sides alike. The load average before and after is printed:
figures taken while it is above the core count are "measured under load".

    python bench/bench_long.py [--hours 0.5,2,8] [--only memory,throughput,short,batch,make-bag] [--quick]
                               [--keep] [--against CHECKOUT]

``--quick`` is a smoke run of every part in a few minutes (0.05, 0.1 and 0.2 h; a 300 s
throughput bag; 4 x 60 s campaign): its ratios say little about the targets.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
from bench_replay import BARE  # noqa: E402

PARTS = ("memory", "throughput", "short", "batch", "make-bag")
#: Bytes per Imu message in a chunk-compressed bag of make-bag, measured (for the disk estimate).
BYTES_PER_MESSAGE_CHUNK_ZSTD = 150
GB = 1024**3


#: The checkout whose replay and batch are measured (``--against``); bags are always made by this one.
MEASURED_ROOT = ROOT
#: Added to the name of every output directory, so that runs against two checkouts can share bags.
OUT_TAG = ""


def _env(root: Path = ROOT) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(root)
    env["MPLBACKEND"] = "Agg"
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return env


def _run(cmd: list[str], root: Path | None = None) -> tuple[float, int, str]:
    """(wall s, peak RSS in KiB from /usr/bin/time -f %M, stdout) of one process run from ``root``
    (default: the measured checkout)."""
    root = root or MEASURED_ROOT
    with tempfile.NamedTemporaryFile("r", suffix=".rss") as rss:
        t0 = time.perf_counter()
        done = subprocess.run(["/usr/bin/time", "-o", rss.name, "-f", "%M", *cmd], capture_output=True, text=True,
                              env=_env(root), cwd=root, check=False)
        wall = time.perf_counter() - t0
        if done.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-3000:]}")
        peak_kib = int(rss.read().split()[-1])
    return wall, peak_kib, done.stdout


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "npts_roll.cli", *args]


def make(path: Path, duration_s: float, *, measured: bool, seed: int = 1, compression: str = "chunk") -> tuple[float, int]:
    """Write a 1 kHz synthetic bag unless it exists; (wall s, peak KiB), or (nan, 0) if it existed."""
    if path.exists():
        return float("nan"), 0
    path.parent.mkdir(parents=True, exist_ok=True)
    args = ["make-bag", str(path), "--duration", f"{duration_s:g}", "--rate", "1000", "--seed", str(seed),
            "--compression", compression]
    if not measured:
        args.append("--no-measured")
    wall, peak, _ = _run(_cli(*args), ROOT)
    return wall, peak


def bag_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.iterdir())


def replay(bag: Path, out: Path) -> tuple[float, int, dict[str, object]]:
    """(wall, peak KiB, summary.json) of ``replay --offline`` with report and predictions."""
    shutil.rmtree(out, ignore_errors=True)
    wall, peak, _ = _run(_cli("replay", str(bag.resolve()), "--offline", "--out", str(out)))
    summary = json.loads((out / "summary.json").read_text())
    return wall, peak, summary


def bare(bag: Path) -> float:
    wall, _, _ = _run([sys.executable, "-c", BARE, str(bag.resolve())])
    return wall


def warm(work: Path) -> None:
    """One small replay first: numba's cache is loaded (or compiled) outside every measurement."""
    bag = work / "warm_2s"
    make(bag, 2.0, measured=True)
    replay(bag, work / f"warm_2s_out{OUT_TAG}_{os.getpid()}")
    shutil.rmtree(work / f"warm_2s_out{OUT_TAG}_{os.getpid()}", ignore_errors=True)


def part_memory(work: Path, hours: list[float], keep: bool) -> None:
    messages = sum(3 * 1000 * 3600 * h for h in hours)
    need = messages * BYTES_PER_MESSAGE_CHUNK_ZSTD
    free = shutil.disk_usage(work).free
    print(f"memory: bags of {', '.join(f'{h:g}' for h in hours)} h, 3 IMUs at 1 kHz, about "
          f"{need / GB:.1f} GB if all were kept (one at a time is on disk; {free / GB:.0f} GB free)")
    rows = []
    for h in hours:
        bag = work / f"long_{h:g}h"
        make_wall, make_peak = make(bag, 3600.0 * h, measured=True)
        size = bag_bytes(bag)
        wall, peak, summary = replay(bag, work / f"long_{h:g}h_out{OUT_TAG}")
        rows.append((h, make_wall, make_peak, size, wall, peak, summary))
        print(f"  {h:5g} h: make-bag {make_wall:7.0f} s peak {make_peak / 1024:6.0f} MB, bag {size / GB:6.2f} GB; "
              f"replay {wall:7.0f} s peak {peak / 1024:6.0f} MB", flush=True)
        if not keep:
            shutil.rmtree(bag, ignore_errors=True)
            shutil.rmtree(work / f"long_{h:g}h_out{OUT_TAG}", ignore_errors=True)
    base = rows[0]
    print(f"  {'hours':>6}{'make MB':>9}{'make/first':>11}{'replay s':>10}{'x rt':>7}{'replay MB':>10}"
          f"{'/first':>8}  (replay with report and predictions)")
    for h, _mw, mp, _size, wall, peak, _s in rows:
        print(f"  {h:6g}{mp / 1024:9.0f}{mp / max(base[2], 1):11.2f}{wall:10.0f}{3600 * h / wall:7.0f}"
              f"{peak / 1024:10.0f}{peak / base[5]:8.2f}")
    last = rows[-1]
    print(f"  goals: replay peak at {last[0]:g} h <= 1.2x the {base[0]:g} h one (got {last[5] / base[5]:.2f}x), "
          f"<= 1 GB (got {last[5] / 1024**2:.2f} GB)")


def _pair(bag: Path, work: Path, rounds: int, label: str, goal: float) -> None:
    bare(bag)
    replay(bag, work / f"warm_out{OUT_TAG}")  # numba cache and page cache for both sides
    walls_bare, walls_replay = [], []
    summary: dict[str, object] = {}
    for _ in range(rounds):
        walls_bare.append(bare(bag))
        wall, _, summary = replay(bag, work / f"pair_out{OUT_TAG}")
        walls_replay.append(wall)
    b, r = min(walls_bare), min(walls_replay)
    record_s = float(summary["record_duration_s"])  # type: ignore[arg-type]
    print(f"{label}: {record_s:.0f} s floor IMU at 1 kHz, best of {rounds} interleaved rounds")
    print(f"  bare rosbags iteration process: {b:8.2f} s ({record_s / b:6.0f}x real time)")
    print(f"  replay --offline, report + predictions: {r:8.2f} s ({record_s / r:6.0f}x real time)")
    print(f"  replay / bare: {r / b:.2f} (goal <= {goal:g}); all rounds bare {', '.join(f'{w:.1f}' for w in walls_bare)}, "
          f"replay {', '.join(f'{w:.1f}' for w in walls_replay)}")
    shutil.rmtree(work / f"pair_out{OUT_TAG}", ignore_errors=True)
    shutil.rmtree(work / f"warm_out{OUT_TAG}", ignore_errors=True)


def part_throughput(work: Path, seconds: float, rounds: int, keep: bool) -> None:
    bag = work / f"floor_{seconds:g}s"
    make(bag, seconds, measured=False, compression="none")  # as bench_replay's: no decompression on either side
    _pair(bag, work, rounds, "throughput", 1.3)
    if not keep:
        shutil.rmtree(bag, ignore_errors=True)


def part_short(work: Path, rounds: int) -> None:
    bag = work / "floor_278s"  # kept: small, and the same as bench_replay's
    make(bag, 278.0, measured=False, compression="none")
    _pair(bag, work, rounds, "short record", 2.0)


def part_batch(work: Path, seconds: float, rounds: int) -> None:
    recs = work / f"campaign_{seconds:g}s"
    for i in range(4):
        make(recs / f"drive{i}", seconds, measured=True, seed=10 + i)
    walls: dict[int, list[float]] = {1: [], 2: []}
    for _ in range(rounds):
        for workers in (1, 2):
            out = work / f"campaign_out{workers}{OUT_TAG}"
            shutil.rmtree(out, ignore_errors=True)
            wall, _, _ = _run(_cli("batch", str(recs), "--out", str(out), "--workers", str(workers)))
            walls[workers].append(wall)
            shutil.rmtree(out, ignore_errors=True)
    one, two = min(walls[1]), min(walls[2])
    print(f"batch: 4 recordings of {seconds:g} s at 1 kHz (3 IMUs), every output, best of {rounds} interleaved rounds")
    print(f"  --workers 1: {one:7.1f} s (all {', '.join(f'{w:.1f}' for w in walls[1])})")
    print(f"  --workers 2: {two:7.1f} s (all {', '.join(f'{w:.1f}' for w in walls[2])})")
    print(f"  2 workers over 1: {one / two:.2f}x (goal >= 1.6)")


def part_make_bag(work: Path, lengths_s: list[float]) -> None:
    print(f"make-bag: peak RSS, 3 IMUs at 1 kHz, at {', '.join(f'{x:g}' for x in lengths_s)} s")
    peaks = []
    for length in lengths_s:
        bag = work / f"makebag_{length:g}s"
        shutil.rmtree(bag, ignore_errors=True)
        wall, peak = make(bag, length, measured=True)
        shutil.rmtree(bag, ignore_errors=True)
        peaks.append(peak)
        print(f"  {length:7g} s: {wall:7.0f} s, peak {peak / 1024:6.0f} MB", flush=True)
    base = peaks[0]
    for length, peak in zip(lengths_s[1:], peaks[1:], strict=True):
        print(f"  {length:g} s over {lengths_s[0]:g} s: {peak / base:.2f}x; {peak / 1024 / 1024:.2f} GB")
    print("  goals: 2400 s at most 1.2x 600 s; 8 h (28800 s) under 1 GB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hours", default=None, help="record lengths of the memory part, comma-separated (0.5,2,8)")
    parser.add_argument("--only", default=",".join(PARTS), help=f"parts to run, comma-separated ({','.join(PARTS)})")
    parser.add_argument("--throughput-s", type=float, default=None, help="floor-IMU bag of the throughput part (3600)")
    parser.add_argument("--batch-s", type=float, default=None, help="length of each campaign recording (600)")
    parser.add_argument("--make-bag-s", default=None, help="lengths of the make-bag part [s], comma-separated "
                        "(600,2400,28800)")
    parser.add_argument("--rounds", type=int, default=None, help="interleaved rounds of timed pairs (3; quick 1)")
    parser.add_argument("--quick", action="store_true", help="short everything: a smoke run, not the targets")
    parser.add_argument("--dir", type=Path, default=ROOT / "out" / "bench_long", help="work directory (out/bench_long)")
    parser.add_argument("--keep", action="store_true", help="keep the long bags (several GB each)")
    parser.add_argument("--against", type=Path, help="measure the replay and batch of this checkout (an export of "
                        "an older commit, say) on bags made by this one")
    args = parser.parse_args()
    global MEASURED_ROOT, OUT_TAG
    if args.against:
        MEASURED_ROOT = args.against.resolve()
        OUT_TAG = f"_{MEASURED_ROOT.name}"
        print(f"replay and batch from {MEASURED_ROOT}")
    hours = [float(h) for h in (args.hours or ("0.05,0.1,0.2" if args.quick else "0.5,2,8")).split(",")]
    throughput_s = args.throughput_s or (300.0 if args.quick else 3600.0)
    batch_s = args.batch_s or (60.0 if args.quick else 600.0)
    rounds = args.rounds or (1 if args.quick else 3)
    parts = [p for p in args.only.split(",") if p]
    unknown = set(parts) - set(PARTS)
    if unknown:
        parser.error(f"unknown part(s) {', '.join(sorted(unknown))}; choose from {', '.join(PARTS)}")
    args.dir.mkdir(parents=True, exist_ok=True)
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores", flush=True)
    warm(args.dir)
    if "memory" in parts:
        part_memory(args.dir, hours, args.keep)
    if "throughput" in parts:
        part_throughput(args.dir, throughput_s, rounds, args.keep)
    if "short" in parts:
        part_short(args.dir, rounds)
    if "batch" in parts:
        part_batch(args.dir, batch_s, rounds)
    if "make-bag" in parts:
        part_make_bag(args.dir, [float(x) for x in (args.make_bag_s or ("60,240" if args.quick else
                                                                         "600,2400,28800")).split(",")])
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
