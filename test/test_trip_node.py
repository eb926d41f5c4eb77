"""roll_node's trips over real loopback DDS and real files: a trip that survives three SIGKILLs, the
trip/end service, trip/current, and a journal on a full and on a read-only filesystem."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import time
from collections.abc import Iterator
from itertools import count
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from ros_harness import FS_HZ, LOSSLESS_ARGS, START_TIMEOUT_S, T0_NS, Client, Harness, NodeProcess, node_command, samples

from npts_roll.io import topics
from npts_roll.io.journal import Journal

_NAMESPACES = count()
SEGMENT = 2048  # 8 s at 256 Hz
GAP_NS = 3_000_000_000  # between segments: longer than conditioning.sensor_timeout_s, a gap
TRIP_ARGS = [*LOSSLESS_ARGS, f"imu_rate_hz:={FS_HZ}", "max_lag_s:=0.0", "trip.sync_period_s:=0.5"]
DOSE_KEYS = ("energy_m2_s3", "quartic_m4_s7", "measured_s", "samples", "above_action_s", "peak_m_s2", "mtvv_m_s2")


class TripClient:
    """A Client of one namespace, plus trip/current and the trip/end service."""

    def __init__(self, harness: Harness, ns: str) -> None:
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_srvs.srv import Trigger

        self.h = harness
        self.c = Client(harness, ns)
        self.current: list[Any] = []
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.sub = harness.node.create_subscription(JointState, f"{ns}/{topics.TRIP_CURRENT}", self.current.append, latched)
        self.end_client = harness.node.create_client(Trigger, f"{ns}/{topics.TRIP_END}")

    def end(self) -> Any:
        from std_srvs.srv import Trigger

        assert self.end_client.wait_for_service(timeout_sec=START_TIMEOUT_S)
        return self.h.call(self.end_client.call_async(Trigger.Request()))

    def close(self) -> None:
        self.c.close()
        self.h.node.destroy_subscription(self.sub)
        self.h.node.destroy_client(self.end_client)


def _start(ns: str, journal_dir: Path, *extra: str) -> NodeProcess:
    node = NodeProcess(node_command(ns, *TRIP_ARGS, f"trip.journal_dir:={journal_dir}", *extra))
    node.wait_for("npts_roll roll_node ready")
    return node


def _segments() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Four segments of known floor motion, each after a gap in the stamps."""
    stamps, acc, gyro = samples(4 * SEGMENT, T0_NS, seed=7)
    stamps = stamps + np.repeat(np.arange(4) * GAP_NS, SEGMENT)
    return [(stamps[i * SEGMENT:(i + 1) * SEGMENT], acc[i * SEGMENT:(i + 1) * SEGMENT], gyro[i * SEGMENT:(i + 1) * SEGMENT])
            for i in range(4)]


def _journal_trip(journal_dir: Path) -> Any:
    with Journal(journal_dir, readonly=True) as j:
        trips = j.trips()
        assert len(trips) == 1, [t.id for t in trips]
        return trips[0]


def _samples_in_journal(journal_dir: Path) -> int:
    return int(_journal_trip(journal_dir).exposure["doses"]["patient_vertical"]["samples"])


def _wait_journal(journal_dir: Path, n: int, timeout_s: float = 60.0, node: NodeProcess | None = None) -> None:
    # 60 s: generous for a loaded 2-core machine; the module passes in under a minute.
    deadline = time.monotonic() + timeout_s
    last: object = "nothing read"
    while time.monotonic() < deadline:
        try:
            last = _samples_in_journal(journal_dir)
            if last >= n:  # type: ignore[operator]
                return
        except Exception as exc:  # the journal being written: read it again
            last = repr(exc)
        time.sleep(0.1)
    output = f"; the node printed:\n{node.output}" if node is not None else ""
    raise AssertionError(f"the journal never held {n} samples in {timeout_s:g} s (last read: {last}){output}")


def _wait_sessions(journal_dir: Path, n: int, node: NodeProcess, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    last: object = "nothing read"
    while time.monotonic() < deadline:
        try:
            last = _journal_trip(journal_dir).sessions
            if last == n:
                return
        except Exception as exc:  # the journal being written: read it again
            last = repr(exc)
        time.sleep(0.1)
    raise AssertionError(f"the journal never said session {n} in {timeout_s:g} s (last read: {last}); "
                         f"the node printed:\n{node.output}")


def _set_sync_period(harness: Harness, ns: str, period_s: float) -> None:
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    pc = AsyncParameterClient(harness.node, f"{ns}/{topics.NODE_NAME}")
    try:
        assert pc.wait_for_services(timeout_sec=START_TIMEOUT_S), f"no parameter services in {ns}"
        result = harness.call(pc.set_parameters([Parameter("trip.sync_period_s", value=period_s)])).results[0]
        assert result.successful, result.reason
    finally:  # the clients off the shared harness node (rclpy's parameter client has no destroy)
        for name in ("get_parameter", "list_parameter", "set_parameter", "get_parameter_types", "describe_parameters",
                     "set_parameters_atomically"):
            harness.node.destroy_client(getattr(pc, f"_{name}_client"))


def _run_reference(harness: Harness, journal_dir: Path, parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> Any:
    ns = f"/t_trip_ref_{next(_NAMESPACES)}"
    node = _start(ns, journal_dir)
    tc = TripClient(harness, ns)
    try:
        tc.c.wait_connected()
        for st, acc, gyro in parts:
            if st.size:
                tc.c.publish(st, acc, gyro)
        _wait_journal(journal_dir, sum(p[0].size for p in parts))
        assert tc.end().success
    finally:
        tc.close()
        node.stop(signal.SIGINT)
    return _journal_trip(journal_dir)


def test_a_trip_survives_three_sigkills_with_the_totals_of_an_uninterrupted_run(harness: Harness, tmp_path: Path) -> None:
    ns = f"/t_trip_{next(_NAMESPACES)}"
    jdir = tmp_path / "journal"
    segs = _segments()
    counted: list[int] = []  # samples of each segment the trip counted (a prefix: samples go in order)
    trip_id = None
    stale: frozenset[bytes] = frozenset()  # endpoints of the killed nodes, listed until their lease ends
    for round_, (st, acc, gyro) in enumerate(segs):
        node = _start(ns, jdir)
        tc = TripClient(harness, ns)
        try:
            tc.c.wait_connected(stale=stale)
            before = _samples_in_journal(jdir) if round_ else 0
            if round_ == 0:  # killed once the journal holds the whole segment
                tc.c.publish(st, acc, gyro)
                _wait_journal(jdir, SEGMENT, node=node)
            elif round_ == 1:  # killed mid-segment: half published, the rest sent while it is down
                tc.c.publish(st[:SEGMENT // 2], acc[:SEGMENT // 2], gyro[:SEGMENT // 2])
                # Mid-segment means the journal already holds some of this segment: wait for that.
                _wait_journal(jdir, before + 1, node=node)
            elif round_ == 2:  # killed at once after the last sample, before it can sync
                # The stage made certain, not left to timing: this session is in the journal (its
                # first write), then writes are put off for an hour, the whole segment is answered,
                # and the kill lands before any write of it.
                _wait_sessions(jdir, round_ + 1, node=node)
                _set_sync_period(harness, ns, 3600.0)
                tc.c.publish(st, acc, gyro)
                harness.spin_until(lambda npts=tc.c.out.npts, last=int(st[-1]): last in npts, 60,
                                   "the answer to the segment's last sample")
            else:  # the last segment, then the trip is ended on request
                tc.c.publish(st, acc, gyro)
                _wait_journal(jdir, before + SEGMENT, node=node)
                response = tc.end()
                assert response.success, response.message
                assert "ended" in response.message and "recorded" in response.message
                harness.spin_until(lambda current=tc.current: bool(current) and current[-1].position[0] == 2.0, 10,
                                   "an ended trip")
            if round_ < 3:
                stale |= tc.c.endpoints()
                node.proc.send_signal(signal.SIGKILL)
                node.proc.wait(timeout=10)
                assert node.proc.returncode == -signal.SIGKILL
            else:
                assert node.stop(signal.SIGINT) == 130  # SIGINT: 130, as docs/cli.md says
        finally:
            tc.close()
            if node.proc.poll() is None:
                node.proc.kill()
        # Readable after every kill, one trip, the same id, one more session.
        rec = _journal_trip(jdir)
        trip_id = trip_id or rec.id
        assert rec.id == trip_id and rec.sessions == round_ + 1
        assert rec.state == ("open" if round_ < 3 else "ended")
        n = _samples_in_journal(jdir)
        counted.append(n - before)
        assert 0 <= counted[-1] <= SEGMENT
    assert counted[0] == SEGMENT and counted[3] == SEGMENT
    assert 0 < counted[1] <= SEGMENT // 2  # some, at most what was published before the kill
    assert counted[2] == 0  # answered, never written: a kill loses what came since the last write

    # The uninterrupted run over the same measured samples (each segment's counted prefix).
    parts = [(st[:k], acc[:k], gyro[:k]) for (st, acc, gyro), k in zip(segs, counted, strict=True)]
    ref = _run_reference(harness, tmp_path / "reference", parts)
    killed = _journal_trip(jdir)
    assert ref.sessions == 1 and killed.sessions == 4
    for axis in ("patient_vertical", "patient_lateral", "npts_vertical", "floor_vertical"):
        a, b = killed.exposure["doses"][axis], ref.exposure["doses"][axis]
        for key in DOSE_KEYS:
            # Same samples, same kernel, filters restarted at rest at each gap in both runs: rounding only.
            assert a[key] == pytest.approx(b[key], rel=1e-9, abs=1e-12), (axis, key)
    for key in ("a_w_rms_m_s2", "vdv_m_s175", "a8_m_s2", "total_value_m_s2", "time_above_action_s"):
        assert killed.summary["patient"][key] == pytest.approx(ref.summary["patient"][key], rel=1e-9), key
    assert killed.summary["measured_s"] == pytest.approx(sum(counted) / FS_HZ)
    assert killed.summary["gap_s"] > 3 * GAP_NS / 1e9 * 0.99  # gaps are not measured time


def test_trip_current_and_diagnostics_without_a_journal(harness: Harness) -> None:
    ns = f"/t_trip_mem_{next(_NAMESPACES)}"
    node = NodeProcess(node_command(ns, *TRIP_ARGS))
    tc = TripClient(harness, ns)
    try:
        node.wait_for("npts_roll roll_node ready")
        tc.c.wait_connected()
        st, acc, gyro = _segments()[0]
        tc.c.publish(st, acc, gyro)
        names = list(topics.TRIP_NAMES)
        harness.spin_until(lambda: bool(tc.current) and tc.current[-1].position[names.index("trip.measured_s")]
                           >= SEGMENT / FS_HZ - 1e-9, 20, "the whole segment in trip/current")
        msg = tc.current[-1]
        values = dict(zip(msg.name, msg.position, strict=True))
        assert list(msg.name) == names
        assert values["trip.state"] == 1.0 and msg.header.frame_id  # open, with its id
        assert values["patient.a_w_rms_m_s2"] > 0 and values["patient.a8_m_s2"] > 0
        assert np.isnan(values["journal.ok"])  # no journal: not a failure, not a success either
        harness.spin_until(lambda: "trip.journal" in tc.c.latest_diag(), 10, "the trip in /diagnostics")
        diag = tc.c.latest_diag()
        assert diag["trip.state"] == "open" and diag["trip.journal"].startswith("off")
        response = tc.end()
        assert response.success and msg.header.frame_id in response.message
        assert not tc.end().success  # nothing in progress any more
    finally:
        tc.close()
        node.stop(signal.SIGINT)


@contextlib.contextmanager
def _tmpfs(path: Path, size: str, *, readonly: bool = False) -> Iterator[None]:
    path.mkdir(parents=True, exist_ok=True)
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True,
                            text=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root or CAP_SYS_ADMIN): {result.stderr.strip()}")
    try:
        if readonly:
            result = subprocess.run(["mount", "-o", "remount,ro", str(path)], capture_output=True, text=True)
            if result.returncode != 0:
                pytest.skip(f"cannot remount the tmpfs read-only: {result.stderr.strip()}")
        else:  # full: filled to the last byte
            with open(path / "filler", "wb", buffering=0) as f:
                for chunk in (b"\0" * 4096, b"\0"):
                    with contextlib.suppress(OSError):
                        while f.write(chunk):
                            pass
        yield
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


@pytest.mark.parametrize("kind", ["full", "read-only"])
def test_a_journal_that_cannot_be_written_leaves_the_samples_answered_and_says_why(
        harness: Harness, tmp_path: Path, kind: str) -> None:
    mnt = tmp_path / "disk"
    with _tmpfs(mnt, "64k", readonly=kind == "read-only"):
        ns = f"/t_trip_bad_{next(_NAMESPACES)}"
        node = NodeProcess(node_command(ns, *TRIP_ARGS, f"trip.journal_dir:={mnt / 'journal'}"))
        tc = TripClient(harness, ns)
        try:
            node.wait_for("npts_roll roll_node ready")
            tc.c.wait_connected()
            st, acc, gyro = _segments()[0]
            tc.c.publish(st, acc, gyro)
            harness.spin_until(lambda: len(tc.c.out.patient) == SEGMENT, 60, "every sample answered")
            harness.spin_until(lambda: tc.c.latest_diag().get("trip.journal", "").startswith("failing"), 20,
                               "the journal failure in /diagnostics")
            status = tc.c.out.diagnostics[-1]
            assert status.level >= b"\x01"  # WARN (or worse)
            assert "trip not recorded" in status.message
            reason = tc.c.latest_diag()["trip.journal"]
            assert ("full" in reason or "No space" in reason) if kind == "full" else "ead-only" in reason, reason
            assert int(tc.c.latest_diag()["trip.journal_failures"]) >= 1
            names = list(topics.TRIP_NAMES)
            harness.spin_until(lambda: bool(tc.current) and tc.current[-1].position[names.index("journal.ok")] == 0.0,
                               10, "journal.ok = 0 on trip/current")
            # The trip itself is still kept and published.
            assert tc.current[-1].position[names.index("trip.measured_s")] > 0
            assert node.proc.poll() is None
        finally:
            tc.close()
            code = node.stop(signal.SIGINT)
        assert code == 130, node.output  # SIGINT: 130, as docs/cli.md says
