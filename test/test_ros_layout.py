"""The package is a real ROS 2 package: rclpy works in the venv, and colcon builds an ament layout
in which `ros2 run npts_roll roll_node` would find and start the node."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def test_imu_round_trip_over_loopback_dds() -> None:
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu

    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("layout_round_trip", context=context)
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        got: list[Imu] = []
        pub = node.create_publisher(Imu, "round_trip/imu", qos)
        node.create_subscription(Imu, "round_trip/imu", got.append, qos)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + 20.0
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        for i in range(10):
            msg = Imu()
            msg.header.stamp.sec = 100 + i
            msg.header.frame_id = "floor_imu"
            msg.linear_acceleration.z = 9.81 + i * 0.5
            pub.publish(msg)
        while len(got) < 10 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert [m.header.stamp.sec for m in got] == list(range(100, 110))
        assert [m.linear_acceleration.z for m in got] == [9.81 + i * 0.5 for i in range(10)]
        assert got[0].header.frame_id == "floor_imu"
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory: pytest.TempPathFactory) -> Path:
    colcon = BIN / "colcon"
    assert colcon.exists(), "colcon-core is installed into the venv by `make venv`"
    ws = tmp_path_factory.mktemp("ws")
    ignore = shutil.ignore_patterns(".venv", ".git", "build", "install", "log", "out", "__pycache__", "*.egg-info",
                                    ".mypy_cache", ".ruff_cache", ".pytest_cache", "bags")
    shutil.copytree(REPO, ws / "src" / "npts_roll", ignore=ignore)
    env = dict(os.environ, PATH=f"{BIN}:{os.environ['PATH']}")
    out = subprocess.run([str(colcon), "build", "--base-paths", "src"], cwd=ws, env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    return ws / "install"


def ament_env(install: Path) -> dict[str, str]:
    prefix = install / "npts_roll"
    site = prefix / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    return dict(os.environ, AMENT_PREFIX_PATH=str(prefix), PYTHONPATH=str(site))


# The lookup `ros2 run` performs (ros2pkg.api.get_executable_path): package prefix from the ament
# index, then an executable file of that name in <prefix>/lib/<package>.
LOOKUP = """
import os, sys
from ament_index_python.packages import get_package_prefix
prefix = get_package_prefix("npts_roll")
base = os.path.join(prefix, "lib", "npts_roll")
exe = os.path.join(base, sys.argv[1])
assert os.path.isfile(exe) and os.access(exe, os.X_OK), exe
import npts_roll
print(exe)
print(npts_roll.__file__)
"""


def test_colcon_layout_is_found_through_the_ament_index(colcon_install: Path) -> None:
    env = ament_env(colcon_install)
    out = subprocess.run([sys.executable, "-c", LOOKUP, "roll_node"], env=env, capture_output=True, text=True,
                         cwd=colcon_install,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    exe, module = out.stdout.split()
    assert Path(exe) == colcon_install / "npts_roll" / "lib" / "npts_roll" / "roll_node"
    assert Path(module).is_relative_to(colcon_install)  # the installed copy, not the source tree
    assert (colcon_install / "npts_roll" / "share" / "npts_roll" / "package.xml").is_file()
    # The CLI from the install space runs the model.
    cli = colcon_install / "npts_roll" / "lib" / "npts_roll" / "npts-roll"
    modes = subprocess.run([str(cli), "modes", "--json"], env=env, capture_output=True, text=True, timeout=120)
    assert modes.returncode == 0 and "undamped_hz" in modes.stdout, modes.stderr


def test_roll_node_from_the_install_space_comes_up_publishes_and_shuts_down(colcon_install: Path) -> None:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray

    env = ament_env(colcon_install)
    exe = colcon_install / "npts_roll" / "lib" / "npts_roll" / "roll_node"
    proc = subprocess.Popen([str(exe), "--ros-args", "-r", "__ns:=/layout_probe"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)  # type: ignore[union-attr]
    reader.start()
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("layout_listener", context=context)
        got: list[DiagnosticArray] = []
        node.create_subscription(DiagnosticArray, "/diagnostics", got.append, 10)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + 60.0
        while not got and time.monotonic() < deadline and proc.poll() is None:
            executor.spin_once(timeout_sec=0.1)
        assert got, "roll_node published no /diagnostics:\n" + "".join(lines)
        assert any("roll_node" in s.name for s in got[0].status)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = None
        reader.join(timeout=5)
    assert code == 130, "".join(lines)  # 128 + SIGINT, as docs/cli.md says
    assert any("npts_roll roll_node ready" in line for line in lines), "".join(lines)
