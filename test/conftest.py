"""Shared test set-up: DDS stays on this machine, each test process gets its own domain, and the
ROS test files share one harness fixture (its classes live in ros_harness.py)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# A domain per test process (ROS_DOMAIN_ID must be < 102 with default ports; the CI and make pick
# the base, the pid spreads parallel runs).
os.environ.setdefault("ROS_DOMAIN_ID", str(30 + os.getpid() % 60))
os.environ.setdefault("MPLBACKEND", "Agg")

# After the environment: rclpy reads it at init.
from ros_harness import Harness

#: Test modules that start ROS nodes, browsers, clusters, builds or long replays in processes of
#: their own: the quick tier (`make test-quick`, `pytest -m "not slow"`) leaves them out, the whole
#: suite (`make test`, CI) runs them. A name here that is no test module is an error, so the list
#: cannot rot when a module is renamed.
SLOW_MODULES = frozenset({
    "test_node", "test_faults", "test_trip_node", "test_ros_layout", "test_replay_live", "test_estimation_node",
    "test_wheel", "test_monitor", "test_dashboard_live", "test_dashboard_tablet", "test_dashboard_browser_link",
    "test_dashboard_paired", "test_batch", "test_batch_scheduler", "test_real_data", "test_replay_streaming",
    "test_caveats", "test_makebag_chunked", "test_estimator", "test_estimation_offline", "test_journal",
    "test_cli_startup", "test_dashboard_tls", "test_diagnostics", "test_namespace", "test_dashboard_web",
    "test_dashboard_stale", "test_dashboard_link", "test_replay", "test_csv", "test_gravity", "test_fit",
    "test_makebag_yaw", "test_trip_end", "test_trip_weight_node", "test_patient_weight", "test_short_record",
    "test_patient_band",
})


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: starts processes, nodes, browsers or clusters (left out of make test-quick)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    here = {p.stem for p in Path(__file__).parent.glob("test_*.py")}
    unknown = SLOW_MODULES - here
    if unknown:
        raise pytest.UsageError(f"conftest.SLOW_MODULES names no test module: {sorted(unknown)}")
    for item in items:
        if item.path.stem in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="module")
def harness(request: pytest.FixtureRequest) -> Iterator[Harness]:
    """This process's side of the ROS tests: one rclpy context and executor per test module."""
    h = Harness(f"{request.module.__name__.rsplit('.', 1)[-1]}_harness")
    yield h
    h.close()
