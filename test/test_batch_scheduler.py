"""``npts-roll batch --scheduler``: the same tasks on a cluster the batch did not start.

The test starts a ``dask scheduler`` and a ``dask worker`` on 127.0.0.1 (the CLI that comes with
distributed), as a deployment would, and always stops them; the worker imports this checkout of
npts_roll (PYTHONPATH), as a cluster's workers import the installed one.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from npts_roll.core.params import RollParams
from npts_roll.jobs.makebag import BagSpec, make_bag

REPO = Path(__file__).resolve().parents[1]
DASK = Path(sys.executable).with_name("dask")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM to the process group it leads (the worker's nanny has a child), then SIGKILL."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


@pytest.fixture()
def cluster(tmp_path: Path) -> Iterator[str]:
    if not DASK.exists():
        pytest.fail(f"{DASK} is missing: distributed installs it")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": str(REPO), "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "1"}
    log = (tmp_path / "dask.log").open("wb")
    worker_dir = tmp_path / "worker"  # not where the batch runs: relative paths would not resolve there
    worker_dir.mkdir()
    procs: list[subprocess.Popen[bytes]] = []
    try:
        procs.append(subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                       "--no-dashboard"], env=env, stdout=log, stderr=log, start_new_session=True))
        procs.append(subprocess.Popen([str(DASK), "worker", address, "--nthreads", "1", "--nworkers", "1",
                                       "--no-dashboard", "--host", "127.0.0.1"], env=env, stdout=log, stderr=log,
                                      start_new_session=True, cwd=worker_dir))
        from distributed import Client

        deadline = time.monotonic() + 60
        while True:  # the scheduler takes a moment to listen
            try:
                with Client(address, timeout="5s") as client:
                    client.wait_for_workers(1, timeout=60)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        yield address
    finally:
        for proc in reversed(procs):
            _stop(proc)
        log.close()


def test_a_campaign_runs_on_an_existing_scheduler_and_worker(cluster: str, tmp_path: Path) -> None:
    bags = tmp_path / "bags"
    for seed in (1, 2):
        make_bag(bags / f"drive{seed}", BagSpec(duration_s=10.0, imu_rate_hz=200.0, seed=seed), RollParams(),
                 command="test")
    (bags / "broken.db3").write_bytes(b"SQLite format 3\x00" + b"\x00" * 200)  # a torn sqlite file
    out = tmp_path / "campaign"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    # Relative to the batch's own directory, which the worker does not share.
    run = subprocess.run([sys.executable, "-m", "npts_roll.cli.main", "batch", "bags", "--out", "campaign",
                          "--scheduler", cluster, "--no-plot"], capture_output=True, text=True, timeout=300, env=env,
                         cwd=tmp_path)
    assert run.returncode == 1, run.stderr
    assert f"on the Dask scheduler at {cluster}" in run.stderr and "Traceback" not in run.stderr
    with (out / "campaign.csv").open(newline="") as fh:
        rows = {r["name"]: r for r in csv.DictReader(fh)}
    assert rows["broken"]["status"] == "error" and "broken.db3" in rows["broken"]["error"]
    for name in ("drive1", "drive2"):
        summary = json.loads((out / name / "summary.json").read_text())
        assert rows[name]["status"] == "ok"
        assert float(rows[name]["patient_vertical_vdv_m_s175"]) == summary["iso2631"]["patient_vertical"]["vdv_m_s175"]
        assert int(rows[name]["answered"]) == summary["answered"] == 2000

    # The same recordings on a LocalCluster give the same rows (but for the timing).
    local = tmp_path / "local"
    ref = subprocess.run([sys.executable, "-m", "npts_roll.cli.main", "batch", str(bags), "--out", str(local),
                          "--workers", "1", "--no-plot"], capture_output=True, text=True, timeout=300, env=env)
    assert ref.returncode == 1, ref.stderr
    with (local / "campaign.csv").open(newline="") as fh:
        local_rows = {r["name"]: r for r in csv.DictReader(fh)}
    for name in ("drive1", "drive2"):
        assert {k: v for k, v in rows[name].items() if k != "wall_s"} == \
            {k: v for k, v in local_rows[name].items() if k != "wall_s"}


def test_an_unreachable_scheduler_is_a_usage_error(tmp_path: Path) -> None:
    bag = tmp_path / "drive"
    make_bag(bag, BagSpec(duration_s=2.0, imu_rate_hz=200.0, seed=1, measured=False), RollParams(), command="test")
    env = {**os.environ, "PYTHONPATH": str(REPO), "DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "2s"}
    run = subprocess.run([sys.executable, "-m", "npts_roll.cli.main", "batch", str(bag), "--out", str(tmp_path / "o"),
                          "--scheduler", f"tcp://127.0.0.1:{_free_port()}"], capture_output=True, text=True,
                         timeout=120, env=env)
    assert run.returncode == 2
    assert "cannot reach the Dask scheduler" in run.stderr and "Traceback" not in run.stderr
