"""Data flows one way and only node.py (and the live player) touch ROS: the core imports no rclpy."""

from __future__ import annotations

import subprocess
import sys

CORE = ["params", "model", "integrate", "conditioning", "pipeline", "spectra", "iso2631", "monitoring", "bags",
        "cdr", "imu_sim", "roadgen", "makebag", "identify", "fit", "replay", "player", "report", "cmd_model", "cli",
        "monitor", "topics", "rate", "resample"]


def test_importing_everything_but_the_node_leaves_rclpy_out() -> None:
    code = "import sys\n" + "".join(f"import npts_roll.{m}\n" for m in CORE) + (
        "bad = sorted(m for m in sys.modules if m == 'rclpy' or m.startswith('rclpy.') or m.endswith('_msgs.msg'))\n"
        "print(bad)\nassert not bad, bad\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


def test_the_node_module_does_import_rclpy() -> None:
    # The check above would pass vacuously if the node did not use rclpy either.
    out = subprocess.run([sys.executable, "-c", "import sys, npts_roll.node; assert 'rclpy' in sys.modules"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
