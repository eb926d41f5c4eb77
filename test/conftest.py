"""Shared test set-up: DDS stays on this machine, each test process gets its own domain, and the
ROS test files share one harness fixture (its classes live in ros_harness.py)."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# A domain per test process (ROS_DOMAIN_ID must be < 102 with default ports; the CI and make pick
# the base, the pid spreads parallel runs).
os.environ.setdefault("ROS_DOMAIN_ID", str(30 + os.getpid() % 60))
os.environ.setdefault("MPLBACKEND", "Agg")

# After the environment: rclpy reads it at init.
from ros_harness import Harness


@pytest.fixture(scope="module")
def harness(request: pytest.FixtureRequest) -> Iterator[Harness]:
    """This process's side of the ROS tests: one rclpy context and executor per test module."""
    h = Harness(f"{request.module.__name__.rsplit('.', 1)[-1]}_harness")
    yield h
    h.close()
