"""The patient band: its cost beside the patient's own ISO 2631-1 meter, and its corners against
full replays with the corner parameters.

In one run, side by side:

* ``PatientBand.push`` (10 points with a weight given, 28 without: a 3-level grid of the prior
  box and the nominal point) over 60 s of predictions at 1 kHz, in 0.5 s pieces as the node
  flushes them, beside one ``ExposureMeter`` (Wk) over the same samples; the ratio, and the band's
  share of one core at 1 kHz (``seconds of CPU per second of record``);
* with ``--corners``, the bundled bag replayed offline with ``--patient-kg 2.55`` and once per
  corner of the band with that corner's k and c in a params file: each corner's a_w and VDV
  against its full replay (the target: within 1 %).

Each timing is the best of ``--repeat`` runs (the machine is shared). Not part of the test suite.

Usage: ``.venv/bin/python bench/bench_patient_band.py [--repeat 5] [--corners]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from npts_roll.analysis.iso2631 import ExposureMeter
from npts_roll.jobs.settings import Settings

REPO = Path(__file__).resolve().parents[1]
FS_HZ = 1000.0
PIECE = 500  # 0.5 s at 1 kHz, the node's flush period


def _series(seconds: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    n = int(seconds * FS_HZ)
    t = np.arange(n) / FS_HZ
    npts = 9.81 + 0.8 * np.sin(2 * np.pi * 3.0 * t) + 0.3 * rng.standard_normal(n)
    return np.zeros(n, dtype=np.int8), npts, npts * 1.1


def _time_band(settings: Settings, status: np.ndarray, npts: np.ndarray, patient: np.ndarray) -> float:
    band = settings.make_band(FS_HZ)
    t0 = time.process_time()
    for lo in range(0, npts.size, PIECE):
        band.push(status[lo:lo + PIECE], npts[lo:lo + PIECE], patient[lo:lo + PIECE])
    return time.process_time() - t0


def _time_meter(patient: np.ndarray) -> float:
    meter = ExposureMeter(FS_HZ, "Wk")
    t0 = time.process_time()
    for lo in range(0, patient.size, PIECE):
        meter.push(patient[lo:lo + PIECE])
    return time.process_time() - t0


def _replay(out: Path, *extra: str) -> dict:
    subprocess.run([sys.executable, "-m", "npts_roll.cli.main", "replay", str(REPO / "bags" / "arterial_small"),
                    "--offline", "--out", str(out), "--no-plot", "--no-predictions", "--patient-kg", "2.55", *extra],
                   check=True, capture_output=True, env={**os.environ, "MPLBACKEND": "Agg"})
    return json.loads((out / "summary.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--corners", action="store_true", help="also replay the bundled bag at each corner")
    args = ap.parse_args()
    status, npts, patient = _series(args.seconds)
    given = Settings.from_values({"patient.mass_kg": 2.55})
    not_given = Settings.defaults()
    _time_band(given, status[:PIECE], npts[:PIECE], patient[:PIECE])  # the kernels' first load, apart
    meter = min(_time_meter(patient) for _ in range(args.repeat))
    print(f"load average {Path('/proc/loadavg').read_text().split()[:3]}")
    print(f"ExposureMeter (Wk), {args.seconds:g} s at {FS_HZ:g} Hz: {meter * 1e3:.1f} ms "
          f"({100 * meter / args.seconds:.2f} % of a core)")
    for label, settings in (("weight given (10 points)", given), ("weight not given (28 points)", not_given)):
        band = min(_time_band(settings, status, npts, patient) for _ in range(args.repeat))
        print(f"PatientBand, {label}: {band * 1e3:.1f} ms, {band / meter:.1f} x the meter, "
              f"{100 * band / args.seconds:.2f} % of a core at {FS_HZ:g} Hz")
    if args.corners:
        with tempfile.TemporaryDirectory() as tmp:
            nominal = _replay(Path(tmp) / "nominal")
            for i, corner in enumerate(nominal["patient_band"]["corners"]):
                params = Path(tmp) / f"c{i}.yaml"
                params.write_text(f"model.k_n_per_m: {corner['k_n_per_m']!r}\nmodel.c_ns_per_m: {corner['c_ns_per_m']!r}\n")
                full = _replay(Path(tmp) / f"c{i}", "--params", str(params))["iso2631"]["patient_vertical"]
                errs = [100 * (corner[k] / full[k] - 1) for k in ("a_w_rms_m_s2", "vdv_m_s175")]
                print(f"corner k {corner['k_n_per_m']:g} c {corner['c_ns_per_m']:g}: a_w {corner['a_w_rms_m_s2']:.4g} "
                      f"vs {full['a_w_rms_m_s2']:.4g} ({errs[0]:+.2f} %), VDV {errs[1]:+.2f} % (target 1 %)")


if __name__ == "__main__":
    main()
