"""The trip journal on real files: round trip, a writer killed with SIGKILL mid-stream, a full and a
read-only filesystem (real tmpfs mounts; skipped with the reason where mounting is refused)."""

from __future__ import annotations

import contextlib
import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from npts_roll.core.errors import JournalError
from npts_roll.io.journal import FILE_NAME, Journal, JournalWriter, TripRecord, trip_id


def _record(seq: int, *, tid: str = "20261219T120000.000Z", state: str = "open") -> TripRecord:
    start = 1_800_000_000_000_000_000 + (3600 * 10**9 if tid.endswith("130000.000Z") else 0)
    return TripRecord(id=tid, started_wall_ns=start, updated_wall_ns=start + seq,
                      ended_wall_ns=None, end_reason=None, state=state, node="/roll_node", settings={"dt_s": 0.001},
                      exposure={"seq": seq}, summary={"measured_s": float(seq), "patient": {"a_w_rms_m_s2": 0.1}},
                      measured_s=float(seq), wall_s=float(seq), sessions=1, journal_failures=0)


def _progress(seq: int) -> dict[str, float]:
    return {"measured_s": float(seq), "a_w_rms_m_s2": 0.1, "vdv_m_s175": 0.2, "a8_m_s2": 0.01}


def test_trip_id_is_the_utc_start() -> None:
    assert trip_id(1_766_000_000_123_456_789) == "20251217T193320.123Z"


def test_round_trip_upsert_and_progress(tmp_path: Path) -> None:
    with Journal(tmp_path / "j") as j:
        assert j.db_mode() == ("wal", 2)  # WAL, synchronous=FULL (sqlite's code 2), see the module doc
        j.write(_record(1), _progress(1))
        j.write(_record(2), _progress(2))
        j.write(_record(5, tid="20261219T130000.000Z", state="ended"), _progress(5))
    with Journal(tmp_path / "j", readonly=True) as j:
        trips = j.trips()
        assert [t.id for t in trips] == ["20261219T120000.000Z", "20261219T130000.000Z"]
        assert trips[0].exposure == {"seq": 2}  # the upsert kept one row per trip, the newest
        assert j.latest_open() is not None and j.latest_open().id == trips[0].id  # type: ignore[union-attr]
        assert [p["measured_s"] for p in j.progress(trips[0].id)] == [1.0, 2.0]
        with pytest.raises(JournalError, match=r"no trip 'nope' \(latest: 20261219T130000.000Z, 20261219T120000"):
            j.trip("nope")


def test_nan_and_inf_are_stored_as_strict_json(tmp_path: Path) -> None:
    rec = _record(1)
    rec.summary["x"] = float("nan")
    rec.summary["y"] = float("inf")
    with Journal(tmp_path) as j:
        j.write(rec)
        raw = j._db.execute("SELECT summary_json FROM trips").fetchone()[0]
    assert "NaN" not in raw and "Infinity" not in raw
    with Journal(tmp_path, readonly=True) as j:
        assert j.trips()[0].summary["x"] is None and j.trips()[0].summary["y"] == "inf"


def test_readonly_open_refuses_what_is_not_a_journal(tmp_path: Path) -> None:
    with pytest.raises(JournalError, match="no trip journal here"):
        Journal(tmp_path / "missing", readonly=True)
    (tmp_path / FILE_NAME).write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(JournalError, match="cannot open"):
        Journal(tmp_path, readonly=True)
    other = tmp_path / "other"
    other.mkdir()
    sqlite3.connect(other / FILE_NAME).execute("CREATE TABLE x (a)").connection.commit()
    with pytest.raises(JournalError, match="not a trip journal"):
        Journal(other, readonly=True)


_WRITER = """
import sys, time
from npts_roll.io.journal import Journal, TripRecord
sys.path.insert(0, {test_dir!r})
from test_journal import _record, _progress
j = Journal(sys.argv[1])
seq = 0
while True:
    seq += 1
    j.write(_record(seq), _progress(seq))
    print(seq, flush=True)
"""


def test_sigkill_mid_stream_leaves_a_readable_journal_with_every_committed_record(tmp_path: Path) -> None:
    # A writer commits as fast as it can and prints each sequence number once write() returned;
    # SIGKILL lands at an arbitrary point, three times over the same journal. What was committed
    # (printed) is there after each kill, and the journal reads without repair.
    code = _WRITER.format(test_dir=str(Path(__file__).parent))
    for round_ in range(3):
        proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
        assert proc.stdout is not None
        acked = 0
        deadline = time.monotonic() + 60
        while acked < 30 + 17 * round_ and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            acked = int(line)
        # Mid-stream: the writer is still writing when the kill lands (a writer that died on its
        # own, or stopped, would make this a test of a clean exit); the kill is what ended it.
        assert acked >= 30 + 17 * round_, f"the writer committed only {acked} records in 60 s"
        assert proc.poll() is None, f"the writer exited with {proc.returncode} before the kill"
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
        with Journal(tmp_path, readonly=True) as j:
            rec = j.trip("20261219T120000.000Z")
            # The writer restarts its sequence each round: the row holds this round's latest commit.
            assert rec.exposure["seq"] >= acked
            assert len(j.progress(rec.id)) >= acked
            assert j._db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        proc.stdout.close()


@contextlib.contextmanager
def _tmpfs(path: Path, size: str) -> Iterator[None]:
    path.mkdir(parents=True, exist_ok=True)
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                            capture_output=True, text=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root or CAP_SYS_ADMIN): {result.stderr.strip()}")
    try:
        yield
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def fill(path: Path) -> None:
    """Fill the filesystem of ``path`` to the last byte."""
    with open(path / "filler", "wb", buffering=0) as f:
        for chunk in (b"\0" * 4096, b"\0"):
            with contextlib.suppress(OSError):
                while f.write(chunk):
                    pass


def test_full_disk_is_a_counted_failure_then_recovers(tmp_path: Path) -> None:
    # 1 MiB, filled to the last byte: a WAL journal needs ~64 KiB (its -shm index alone is 32 KiB),
    # so the recovery half of the test needs the room once the filler goes.
    mnt = tmp_path / "full"
    with _tmpfs(mnt, "1m"):
        fill(mnt)
        with pytest.raises(JournalError, match=r"full|No space"):
            Journal(mnt).write(_record(1))
        writer = JournalWriter(mnt)
        assert writer.flush(10)  # the journal is opened at once: known to fail before any trip
        assert writer.failures == 1 and not writer.ok
        writer.submit(_record(1))
        assert writer.flush(10)
        writer.submit(_record(2))
        assert writer.flush(10)
        assert writer.failures == 3 and not writer.ok
        assert "full" in writer.last_error or "No space" in writer.last_error, writer.last_error
        # Space comes back: the next record is written, the whole trip with it.
        (mnt / "filler").unlink()
        writer.submit(_record(3))
        assert writer.flush(10)
        writer.close()
        assert writer.ok and writer.writes == 1
        with Journal(mnt, readonly=True) as j:
            assert j.trips()[0].exposure == {"seq": 3}


def test_read_only_filesystem_is_a_clear_failure(tmp_path: Path) -> None:
    mnt = tmp_path / "ro"
    with _tmpfs(mnt, "1m"):
        result = subprocess.run(["mount", "-o", "remount,ro", str(mnt)], capture_output=True, text=True)
        if result.returncode != 0:
            pytest.skip(f"cannot remount the tmpfs read-only: {result.stderr.strip()}")
        with pytest.raises(JournalError, match=r"[Rr]ead-only"):
            Journal(mnt / "journal")
        writer = JournalWriter(mnt / "journal")
        writer.submit(_record(1))
        assert writer.flush(10)
        writer.close()
        assert writer.failures == 2 and not writer.ok and "ead-only" in writer.last_error  # the open, the write
