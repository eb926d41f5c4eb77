"""Each pytest-xdist worker has a DDS domain of its own: the base plus the worker's index."""

from __future__ import annotations

import os

import pytest
from conftest import worker_domain_id


def test_a_worker_gets_the_base_plus_its_index_and_stays_below_102() -> None:
    assert worker_domain_id(61, None) == 61  # one process: the base itself
    assert [worker_domain_id(61, f"gw{i}") for i in range(4)] == [61, 62, 63, 64]
    # A worker xdist starts in place of a crashed one gets a new index; it wraps within [base, 101].
    assert worker_domain_id(99, "gw2") == 101
    assert worker_domain_id(99, "gw3") == 99
    with pytest.raises(pytest.UsageError, match=r"must be 0 \.\. 101"):
        worker_domain_id(102, None)


def test_this_process_runs_in_its_workers_domain() -> None:
    base = int(os.environ["NPTS_ROLL_TEST_DOMAIN_BASE"])
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    index = int(worker[2:]) if worker else 0
    assert os.environ["ROS_DOMAIN_ID"] == str(base + index)  # runs here have fewer workers than room
