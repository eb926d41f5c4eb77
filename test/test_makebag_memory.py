"""make-bag's memory does not grow with the record: peak RSS of a real make-bag process at two lengths.

Each length runs in a fresh interpreter (``ru_maxrss`` is a process's peak). 600 s is the longest
record made as one periodic road (one inverse FFT over the record); 1200 s is made of tiles. Floor
IMU only, for time: the road and the vehicle are what grows with the length (the model and the
body IMUs run chunk by chunk, as the test of chunked generation shows).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

PROBE = """
import json, resource, sys
from pathlib import Path
from npts_roll.core.params import RollParams
from npts_roll.jobs.makebag import BagSpec, make_bag
summary = make_bag(Path(sys.argv[1]), BagSpec(duration_s=float(sys.argv[2]), imu_rate_hz=1000.0, measured=False,
                   compression="chunk"), RollParams(), command="test")
print(json.dumps({"peak_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "messages": summary["messages"]}))
"""


def peak_kib(bag: Path, duration_s: float) -> int:
    done = subprocess.run([sys.executable, "-c", PROBE, str(bag), f"{duration_s:g}"], capture_output=True, text=True,
                          timeout=600, check=False)
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    assert doc["messages"] == round(duration_s * 1000.0)
    return int(doc["peak_kib"])


def test_peak_memory_of_make_bag_does_not_grow_with_the_record(tmp_path: Path) -> None:
    short = peak_kib(tmp_path / "short", 600.0)  # sim.stream.SINGLE_TILE_MAX_S: one road
    long = peak_kib(tmp_path / "long", 1200.0)  # tiles
    # The target of bench/bench_long.py --only make-bag: 2400 s at most 1.2x 600 s. Made as one
    # periodic road, 1200 s peaks above 1.2x the 600 s record (2400 s: 2.0x); tiled, 1.01x here.
    assert long <= 1.2 * short, (short, long)
