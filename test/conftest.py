"""Shared test set-up: DDS stays on this machine, each test process gets its own domain, and the
ROS test files share one harness fixture (its classes live in ros_harness.py)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("MPLBACKEND", "Agg")


def worker_domain_id(base: int, worker: str | None) -> int:
    """The DDS domain of one pytest-xdist worker (``gw0``, ``gw1``, ...; None without xdist): the
    base plus the worker's index, so workers never hear each other's nodes. ROS_DOMAIN_ID must be
    < 102 with default ports; a replaced worker (a new index) wraps back within [base, 101]."""
    if not 0 <= base <= 101:
        raise pytest.UsageError(f"ROS_DOMAIN_ID {base}: must be 0 .. 101 (the tests' base domain)")
    index = int(worker.removeprefix("gw")) if worker else 0
    return base + index % (102 - base)


# A domain per test process. The base: ROS_DOMAIN_ID as make or CI set it (else one from the pid,
# so two runs on one machine rarely meet), kept in NPTS_ROLL_TEST_DOMAIN_BASE by the first process
# (xdist's controller) so that its workers add their index to the base, not to each other's.
# Every subprocess a test starts (nodes, players, the CLI) inherits this environment.
os.environ.setdefault("NPTS_ROLL_TEST_DOMAIN_BASE", os.environ.get("ROS_DOMAIN_ID", str(30 + os.getpid() % 60)))
os.environ["ROS_DOMAIN_ID"] = str(worker_domain_id(int(os.environ["NPTS_ROLL_TEST_DOMAIN_BASE"]),
                                                   os.environ.get("PYTEST_XDIST_WORKER")))
# Fast DDS over UDP on loopback only: a process a test kills with SIGKILL can leave a shared-memory
# segment behind, and a stale one can stall every later participant on the machine.
os.environ.setdefault("FASTDDS_BUILTIN_TRANSPORTS", "UDPv4")

# After the environment: rclpy reads it at init.
from ros_harness import Harness  # noqa: E402  (after the environment above)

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
