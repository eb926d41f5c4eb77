"""Campaigns on Dask: N recordings on 1 and on 2 workers against N sequential ``replay --offline``
processes, the scheduling overhead per task, and a worker's peak memory per recording-hour.

All measured in one run, side by side:

* ``sequential``: N ``npts-roll replay REC --offline --out D`` processes one after the other (what a
  shell loop does); ``batch --workers 1`` and ``--workers 2``: one ``npts-roll batch`` process each
  (cluster start-up included). Speed-up = sequential wall / batch wall.
* overhead per task: M no-op tasks through ``client.map`` + ``as_completed`` on a one-worker
  LocalCluster, against M direct calls; and M tiny recordings (2 s at 200 Hz) through the batch
  machinery against :func:`~npts_roll.batch.task.run_recording` called directly in this process.
* memory: a fresh one-worker LocalCluster, warmed with a tiny recording, then one record of 139 s
  and one of 278 s at 1 kHz (floor, NPTS and patient IMUs, the paper's record): the worker's peak
  RSS (``getrusage`` ru_maxrss, read in the worker with ``client.run``) above its warm RSS, which
  grows with the record's length; scaled to an hour.

* fixed costs (``--only fixed``): where the seconds of a small campaign go, interleaved rounds
  (median of each): ``replay --offline`` of a 5 s record; ``batch`` of it (one recording to run:
  in the batch process, no cluster); the same with ``--memory-limit auto`` (which keeps the
  cluster); a rerun of the finished campaign; a rerun of a campaign of one good and one broken
  recording (the failure kept); a LocalCluster of 2 workers started and closed alone; the
  imports of a worker's first task (``npts_roll.jobs.replay``) and of ``distributed``.

    python bench/bench_batch.py [--n 8] [--rounds 3] [--duration 60] [--rate 500] [--dir out/bench_batch]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from npts_roll.batch.task import Job, Recording, fingerprint, run_recording
from npts_roll.core.params import RollParams
from npts_roll.jobs.makebag import BagSpec, make_bag
from npts_roll.jobs.settings import Settings, flat_values

CLI = [sys.executable, "-m", "npts_roll.cli.main"]


def _bag(path: Path, seed: int, duration_s: float, rate_hz: float, *, measured: bool = True) -> Path:
    if not path.exists():
        make_bag(path, BagSpec(duration_s=duration_s, imu_rate_hz=rate_hz, seed=seed, measured=measured), RollParams(),
                 command="bench/bench_batch.py")
    return path


def _timed(args: list[str]) -> float:
    t0 = time.perf_counter()
    run = subprocess.run(args, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if run.returncode not in (0,):
        raise SystemExit(f"{' '.join(args)} failed ({run.returncode}): {run.stderr.strip()}")
    return wall


def _noop(i: int) -> int:
    return i


def _rss_mb() -> tuple[float, float]:
    """(current RSS, peak RSS) of this process [MB] (Linux: /proc/self/status, ru_maxrss in KiB)."""
    with open("/proc/self/status") as fh:
        current = next(int(line.split()[1]) for line in fh if line.startswith("VmRSS"))
    return current / 1024, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _recording(path: Path, name: str) -> Recording:
    values = flat_values(Settings.defaults())
    return Recording(name, str(path), {}, values, None, fingerprint(path, values, None, Job()))


def throughput(work: Path, n: int, duration_s: float, rate_hz: float, rounds: int) -> None:
    recs = work / "recordings"
    for i in range(n):
        _bag(recs / f"drive{i:02d}", 10 + i, duration_s, rate_hz)
    walls: dict[str, list[float]] = {"sequential": [], "1": [], "2": []}
    for _ in range(rounds):  # interleaved: a busy spell of the shared machine hits every configuration
        seq_out = work / "sequential"
        shutil.rmtree(seq_out, ignore_errors=True)
        walls["sequential"].append(sum(
            _timed([*CLI, "replay", str(recs / f"drive{i:02d}"), "--offline", "--out", str(seq_out / str(i))])
            for i in range(n)))
        for workers in (1, 2):
            out = work / f"batch{workers}"
            shutil.rmtree(out, ignore_errors=True)
            walls[str(workers)].append(_timed([*CLI, "batch", str(recs), "--out", str(out), "--workers", str(workers)]))
    best = {k: min(v) for k, v in walls.items()}
    t_seq = best["sequential"]
    print(f"{n} recordings of {duration_s:g} s at {rate_hz:g} Hz (floor + 2 body IMUs), every output written, "
          f"on {os.cpu_count()} cores, best of {rounds} interleaved rounds:")
    print(f"  sequential replay --offline processes: {t_seq:7.1f} s  ({t_seq / n:.2f} s per recording)")
    for workers in (1, 2):
        wall = best[str(workers)]
        print(f"  batch --workers {workers}:                  {wall:7.1f} s  speed-up {t_seq / wall:4.2f}x "
              f"(all rounds: {', '.join(f'{w:.1f}' for w in walls[str(workers)])} s)")
    print(f"  2 workers over 1: {best['1'] / best['2']:.2f}x")


def overhead(work: Path, m: int) -> None:
    from distributed import Client, LocalCluster, as_completed

    tiny = [_bag(work / "tiny" / f"t{i:03d}", 100 + i, 2.0, 200.0, measured=False) for i in range(m)]
    job = Job(write_mcap=False, plot=False)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        client.submit(_noop, -1, pure=False).result()  # connections up
        t0 = time.perf_counter()
        for f in as_completed(client.map(_noop, range(m), pure=False)):
            f.result()
        t_noop = (time.perf_counter() - t0) / m
        warm = work / "overhead" / "warm"
        shutil.rmtree(warm.parent, ignore_errors=True)
        client.submit(run_recording, _recording(tiny[0], "warm"), job, str(warm.parent), pure=False).result()
        out = work / "overhead" / "dask"
        out.mkdir(parents=True)
        t0 = time.perf_counter()
        for f in as_completed(client.map(run_recording, [_recording(p, p.name) for p in tiny], job=job, out_dir=str(out),
                                         pure=False)):
            assert f.result()["status"] == "ok"
        t_dask = (time.perf_counter() - t0) / m
    direct = work / "overhead" / "direct"
    direct.mkdir(parents=True)
    run_recording(_recording(tiny[0], "warm"), job, str(direct / "w"))
    t0 = time.perf_counter()
    for p in tiny:
        assert run_recording(_recording(p, p.name), job, str(direct))["status"] == "ok"
    t_direct = (time.perf_counter() - t0) / m
    print(f"scheduling overhead per task, {m} tasks on 1 worker:")
    print(f"  no-op task through client.map + as_completed: {1e3 * t_noop:6.2f} ms (a direct call: ~0)")
    print(f"  tiny recording (2 s, 200 Hz) through Dask: {1e3 * t_dask:6.1f} ms, called directly: "
          f"{1e3 * t_direct:6.1f} ms, overhead {1e3 * (t_dask - t_direct):+6.1f} ms per task")


def _worker_rss() -> tuple[float, float]:
    return _rss_mb()


def memory(work: Path) -> None:
    from distributed import Client, LocalCluster

    # Warmed on a tiny record with body IMUs too, so that every compiled path (numba's cache) is loaded
    # before the measurement; a cold cache compiles once, on a worker's first record, and costs more.
    tiny = _bag(work / "tiny_measured", 100, 2.0, 200.0)
    records = {d: _bag(work / f"mem_{d:g}s", 1, d, 1000.0) for d in (139.0, 278.0)}
    print("worker peak memory (all outputs written, report drawn in the worker):")
    results: dict[float, Any] = {}
    for duration_s, bag in records.items():
        out = work / f"mem_out_{duration_s:g}"
        shutil.rmtree(out, ignore_errors=True)
        # A fresh worker per record: ru_maxrss is the process's high-water mark.
        with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
                Client(cluster) as client:
            client.submit(run_recording, _recording(tiny, "warm"), Job(), str(out), pure=False).result()
            (base, _), = client.run(_worker_rss).values()
            row = client.submit(run_recording, _recording(bag, "big"), Job(), str(out), pure=False).result()
            assert row["status"] == "ok", row["error"]
            (_, peak), = client.run(_worker_rss).values()
        results[duration_s] = (base, peak)
        print(f"  {duration_s:5g} s at 1 kHz: warm worker {base:5.0f} MB, peak {peak:5.0f} MB, "
              f"the record's share {peak - base:5.0f} MB")
    (b1, p1), (b2, p2) = results[139.0], results[278.0]
    per_s = ((p2 - b2) - (p1 - b1)) / (278.0 - 139.0)
    print(f"  growth {per_s:.2f} MB per record-second at 1 kHz -> {per_s * 3600 / 1024:.1f} GB per recording-hour, "
          f"plus the worker's own ~{b2:.0f} MB; the 278 s record alone scaled: "
          f"{(p2 - b2) * 3600 / 278.0 / 1024:.1f} GB per hour")
    print(json.dumps({"mb_per_record_s_1khz": per_s, "worker_base_mb": b2, "peak_278s_mb": p2}))


def _median(xs: list[float]) -> float:
    return sorted(xs)[len(xs) // 2]


def fixed(work: Path, rounds: int) -> None:
    print(f"fixed costs: load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores", flush=True)
    one = _bag(work / "fixed" / "five", 11, 5.0, 1000.0)
    broken = work / "fixed" / "broken.mcap"
    data = next(one.glob("*.mcap")).read_bytes()
    broken.write_bytes(data[: len(data) // 3])
    cluster = ("from distributed import LocalCluster, Client\n"
               "c = LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=':0'); Client(c).close(); c.close()")
    times: dict[str, list[float]] = {}
    for r in range(rounds):
        for label, args in (
            ("replay --offline, 5 s", [*CLI, "replay", str(one), "--offline", "--out", str(work / "fixed" / f"r{r}")]),
            ("batch of it (no cluster)", [*CLI, "batch", str(one), "--out", str(work / "fixed" / f"b{r}")]),
            ("rerun of that batch", [*CLI, "batch", str(one), "--out", str(work / "fixed" / f"b{r}")]),
            ("batch of it on a cluster", [*CLI, "batch", str(one), "--out", str(work / "fixed" / f"c{r}"),
                                          "--memory-limit", "auto"]),
            ("LocalCluster(2) start+close", [sys.executable, "-c", cluster]),
            ("import npts_roll.jobs.replay", [sys.executable, "-c", "import npts_roll.jobs.replay"]),
            ("import distributed", [sys.executable, "-c", "import distributed"]),
        ):
            shutil.rmtree(work / "fixed" / f"r{r}", ignore_errors=True)
            if label.startswith("batch of it"):
                shutil.rmtree(args[args.index("--out") + 1], ignore_errors=True)
            times.setdefault(label, []).append(_timed(args))
        out = work / "fixed" / f"f{r}"
        shutil.rmtree(out, ignore_errors=True)
        for label in ("good+broken, first run", "good+broken, rerun"):
            t0 = time.perf_counter()
            subprocess.run([*CLI, "batch", str(one), str(broken), "--out", str(out)], capture_output=True, check=False)
            times.setdefault(label, []).append(time.perf_counter() - t0)
    for label, xs in times.items():
        print(f"  {label:32s} {_median(xs):6.2f} s (median of {len(xs)})")
    m = {k: _median(v) for k, v in times.items()}
    print(f"  batch - replay: {m['batch of it (no cluster)'] - m['replay --offline, 5 s']:+.2f} s (goal <= 1.5); "
          f"with a cluster {m['batch of it on a cluster'] - m['replay --offline, 5 s']:+.2f} s")
    print(f"  reruns over first runs: {m['rerun of that batch'] / m['batch of it (no cluster)']:.2f}, "
          f"{m['good+broken, rerun'] / m['good+broken, first run']:.2f} (goal <= 0.33)")
    print(f"  load average after: {os.getloadavg()[0]:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=8, help="recordings (default 8)")
    parser.add_argument("--duration", type=float, default=60.0, help="each recording's length [s] (default 60)")
    parser.add_argument("--rate", type=float, default=500.0, help="IMU rate [Hz] (default 500)")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds of the throughput runs (default 3)")
    parser.add_argument("--tasks", type=int, default=40, help="tasks of the overhead measurement (default 40)")
    parser.add_argument("--dir", type=Path, default=Path("out/bench_batch"))
    parser.add_argument("--skip", nargs="*", default=[], choices=["throughput", "overhead", "memory", "fixed"])
    parser.add_argument("--only", choices=["throughput", "overhead", "memory", "fixed"],
                        help="run this part alone")
    args = parser.parse_args()
    if args.only:
        args.skip = [p for p in ("throughput", "overhead", "memory", "fixed") if p != args.only]
    args.dir.mkdir(parents=True, exist_ok=True)
    if "fixed" not in args.skip:
        fixed(args.dir, args.rounds)
    if "throughput" not in args.skip:
        throughput(args.dir, args.n, args.duration, args.rate, args.rounds)
    if "overhead" not in args.skip:
        overhead(args.dir, args.tasks)
    if "memory" not in args.skip:
        memory(args.dir)


if __name__ == "__main__":
    main()
