"""The test suite's wall time on N pytest-xdist workers against one process, side by side.

A loaded machine makes absolute times meaningless; each round runs the same test files once per
worker count, one after the other, and the ratio to the one-process run of that round is what the
table reports (best of the rounds), with the load average before and after each run.

    python bench/bench_suite.py                       # the default subset, -n 0 against -n 2, 3, 4
    python bench/bench_suite.py --workers 0,4 --rounds 2 test/test_node.py test/test_trip_node.py

ROS_DOMAIN_ID is the base domain (80 when unset): worker gwN runs in base + N (test/conftest.py).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: Waiting-bound and compute-bound modules both: ROS nodes, subprocess replays, DDS players, pure numerics.
DEFAULT_FILES = ["test/test_node.py", "test/test_trip_node.py", "test/test_faults.py", "test/test_replay.py",
                 "test/test_replay_live.py", "test/test_iso2631.py", "test/test_spectra.py", "test/test_monitor.py"]


def _load() -> str:
    return Path("/proc/loadavg").read_text().split(" ", 3)[0] if Path("/proc/loadavg").exists() else "?"


def run_once(files: list[str], workers: int, base_domain: str) -> tuple[float, int, str]:
    env = {**os.environ, "ROS_DOMAIN_ID": base_domain, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}
    env.pop("NPTS_ROLL_TEST_DOMAIN_BASE", None)  # the run picks its own base from ROS_DOMAIN_ID
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", str(workers), "--dist", "loadfile",
           *files]
    start = time.monotonic()
    done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=3600)
    wall_s = time.monotonic() - start
    last = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else done.stderr.strip()[-200:]
    return wall_s, done.returncode, last


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="*", default=DEFAULT_FILES, help="test files (default: a mixed subset)")
    ap.add_argument("--workers", default="0,2,3,4", help="worker counts, comma separated; 0 = one process (the baseline)")
    ap.add_argument("--rounds", type=int, default=1, help="interleaved rounds; the best ratio of each count is kept")
    args = ap.parse_args(argv)
    counts = [int(w) for w in args.workers.split(",")]
    if counts[0] != 0:
        counts.insert(0, 0)
    base = os.environ.get("ROS_DOMAIN_ID", "80")
    ratios: dict[int, list[float]] = {n: [] for n in counts}
    failed = False
    for round_ in range(args.rounds):
        walls: dict[int, float] = {}
        for n in counts:
            before = _load()
            wall_s, code, last = run_once(args.files, n, base)
            walls[n] = wall_s
            failed |= code != 0
            print(f"round {round_ + 1} -n {n}: {wall_s:7.1f} s  load {before} -> {_load()}  exit {code}  {last}",
                  flush=True)
        for n in counts:
            ratios[n].append(walls[0] / walls[n])
    print(f"\n{len(args.files)} files; speed-up over one process (best of {args.rounds} round(s)):")
    for n in counts[1:]:
        print(f"  -n {n}: {max(ratios[n]):.2f}x")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
