"""Per-update cost of RollingWelch versus recomputing scipy.signal.welch over the same window.

Run from the repository root::

    .venv/bin/python bench/bench_spectra.py [--repeats 2000]

Each update is one hop (500 samples at 1 kHz, the seed paper's 1000-point MATLAB segments
with 50 % overlap) into a window of K = 30 segments (15.5 s). The two contenders are timed
alternately, update by update, in one run, so both see the same machine state. Target: the
streaming update costs at most 10 % of the full recompute. Not part of the test suite.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from scipy import signal

# Runnable from a plain checkout: the package lives next to bench/.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from npts_roll.analysis.spectra import RollingWelch, WelchConfig

FS_HZ = 1000.0
K_SEGMENTS = 30
TARGET_RATIO = 0.10


def _microseconds(samples_s: list[float]) -> tuple[float, float, float]:
    return (
        1e6 * statistics.median(samples_s),
        1e6 * statistics.fmean(samples_s),
        1e6 * min(samples_s),
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2000, help="updates timed per contender")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    config = WelchConfig.matlab(FS_HZ, n_segments=K_SEGMENTS)
    hop, span = config.hop, config.span_samples
    kwargs = config.scipy_welch_kwargs()
    warmup = 50
    n_updates = warmup + args.repeats
    x = np.random.default_rng(args.seed).standard_normal(span + n_updates * hop)

    stream = RollingWelch(config, units="(m/s^2)^2/Hz")
    stream.push(x[:span])  # window full: every timed push subtracts one segment and adds one
    push_s: list[float] = []
    push_read_s: list[float] = []
    welch_s: list[float] = []
    worst_rel = 0.0
    for i in range(n_updates):
        chunk = x[span + i * hop : span + (i + 1) * hop]
        window = x[(i + 1) * hop : span + (i + 1) * hop]

        t0 = time.perf_counter()
        completed = stream.push(chunk)
        t1 = time.perf_counter()
        spectrum = stream.spectrum
        t2 = time.perf_counter()
        _, psd = signal.welch(window, **kwargs)
        t3 = time.perf_counter()

        assert completed == 1 and spectrum is not None
        if i >= warmup:
            push_s.append(t1 - t0)
            push_read_s.append(t2 - t0)
            welch_s.append(t3 - t2)
        if i % 100 == 0:  # same numbers, or the timing compares different work
            worst_rel = max(worst_rel, float(np.max(np.abs(spectrum.psd / psd - 1.0))))

    welch_med, welch_mean, welch_min = _microseconds(welch_s)
    rows = [
        ("scipy.signal.welch, K-segment window", (welch_med, welch_mean, welch_min)),
        ("RollingWelch.push (one hop)", _microseconds(push_s)),
        ("RollingWelch.push + .spectrum", _microseconds(push_read_s)),
    ]
    print(f"fs = {FS_HZ:g} Hz, nperseg = {config.nperseg}, noverlap = {config.noverlap}, nfft = {config.nfft}, "
          f"K = {K_SEGMENTS} segments ({span} samples), {args.repeats} updates each")
    print(f"{'method':40s} {'median us':>10s} {'mean us':>10s} {'min us':>10s} {'ratio':>8s}")
    for name, (med, mean, low) in rows:
        print(f"{name:40s} {med:10.1f} {mean:10.1f} {low:10.1f} {med / welch_med:8.3f}")
    ratio = statistics.median(push_s) / statistics.median(welch_s)
    verdict = "meets" if ratio <= TARGET_RATIO else "MISSES"
    print(f"per-update cost ratio (median push / median welch) = {ratio:.3f}: {verdict} the <= {TARGET_RATIO:.0%} target")
    print(f"largest relative PSD difference to scipy.signal.welch on the sampled updates: {worst_rel:.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
