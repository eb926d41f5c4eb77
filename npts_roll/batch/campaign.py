"""A campaign on Dask: one task per recording, rows collected as they complete.

The same code runs on a :class:`distributed.LocalCluster` of worker processes on this machine
(``--workers N``, one thread each, so a worker holds one recording at a time) and on an existing
cluster (``--scheduler tcp://HOST:PORT``): tasks are :func:`~.task.run_recording` mapped over the
recordings with ``client.map(..., pure=False)`` and gathered with ``distributed.as_completed``
(the distributed docs, "Futures"). Nothing is shared between tasks but the output directory,
where each writes only its own ``<name>/``.

A worker that dies while running a recording (killed for memory by its nanny, a segfault) is
retried once on another or a restarted worker, then reported: the LocalCluster's scheduler runs
with ``distributed.scheduler.allowed-failures: 1`` (distributed's configuration reference: a
task whose workers died more often than that is "suspicious" and fails with ``KilledWorker``).
An external scheduler uses its own setting (``DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES=1``
in its environment gives the same).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import FrameType
from typing import Any, TextIO

from ..core.errors import InputDataError
from .task import ERROR, INPUT_FAILURE, Job, Recording, one_line, reusable_row, run_recording, write_json_atomic

#: Retries of a recording whose worker died, before it is reported (distributed's allowed-failures).
ALLOWED_FAILURES = 1
#: Off a terminal, the progress line is printed at most this often [s] (and at the end).
PROGRESS_EVERY_S = 5.0


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM wait until the block is done, then are handled as usual.

    Starting a cluster is a few seconds of threads and processes coming up; an interrupt in the
    middle would leave a half-made cluster that nobody closes (and distributed's exit hook prints a
    traceback over it). Deferred, it comes right after, where the ``finally`` closes the cluster.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []

    def remember(signum: int, frame: FrameType | None) -> None:
        pending.append(signum)

    previous = {s: signal.signal(s, remember) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if pending:
            os.kill(os.getpid(), pending[0])  # delivered again, now to the handler in effect


@contextlib.contextmanager
def dask_client(*, workers: int | None = None, scheduler: str | None = None,
                memory_limit: str | None = None) -> Iterator[Any]:
    """A distributed Client: of a new LocalCluster of processes, or of the scheduler at ``scheduler``.

    The LocalCluster and the client are closed on every way out (an error, Ctrl-C, SIGTERM as
    the CLI's KeyboardInterrupt), which ends its worker processes: nothing outlives the command.
    """
    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            with _signals_deferred():
                # distributed.comm.timeouts.connect (30 s by default; DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT)
                client = Client(scheduler, timeout=dask.config.get("distributed.comm.timeouts.connect"))
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputDataError(f"cannot reach the Dask scheduler at {scheduler}: {one_line(str(exc))}") from None
        try:
            yield client
        finally:
            client.close()
        return
    n = workers or os.cpu_count() or 1
    with dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES}):
        with _signals_deferred():
            # The scheduler's HTTP endpoint on a free port (":0"): two campaigns at once do not meet on 8787.
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                                   silence_logs=logging.CRITICAL, memory_limit=memory_limit or "auto")
        try:
            with _signals_deferred():
                client = Client(cluster)
            try:
                yield client
            finally:
                client.close()
        finally:
            cluster.close()


class Progress:
    """``npts-roll batch: 12/300 done, 1 failed`` on stderr: rewritten in place on a terminal, else now and then."""

    def __init__(self, total: int, reused: int, *, stream: TextIO | None = None) -> None:
        self.total, self.reused = total, reused
        self.done, self.failed = reused, 0
        self._stream = stream or sys.stderr
        self._tty = self._stream.isatty()
        self._last = -PROGRESS_EVERY_S
        self._shown = ""

    def line(self) -> str:
        text = f"npts-roll batch: {self.done}/{self.total} done, {self.failed} failed"
        return text + (f" ({self.reused} reused from an earlier run)" if self.reused else "")

    def update(self, row: dict[str, Any]) -> None:
        self.done += 1
        if row.get("status") == ERROR:
            self.failed += 1
            self._print(f"npts-roll batch: {row['name']}: error: {row['error']}", end="\n", clear=True)
        now = time.monotonic()
        if self._tty:
            self._print(self.line(), end="")
        elif now - self._last >= PROGRESS_EVERY_S:
            self._print(self.line(), end="\n")
            self._last = now

    def _print(self, text: str, *, end: str, clear: bool = False) -> None:
        prefix = "\r\x1b[K" if self._tty else ""
        print(prefix + text, end=end, file=self._stream, flush=True)
        self._shown = text
        if clear and self._tty:
            print(self.line(), end="", file=self._stream, flush=True)

    def finish(self) -> None:
        if self._tty or self._shown != self.line():
            self._print(self.line(), end="\n")


def _lost_row(rec: Recording, exc: BaseException) -> dict[str, Any]:
    from distributed import KilledWorker

    if isinstance(exc, KilledWorker):
        text = ("the worker running it died on every attempt (over the worker's memory limit, or a crash; "
                "Dask's KilledWorker)")
    else:
        text = f"{type(exc).__name__}: {exc}"
    return {"name": rec.name, "path": rec.path, "labels": dict(rec.labels), "status": ERROR, "error": one_line(text)}


def _warn_threads(client: Any) -> None:
    """One recording at a time per worker process: a worker of several threads may hold several."""
    with contextlib.suppress(Exception):
        workers = client.scheduler_info().get("workers", {})
        many = [w for w in workers.values() if int(w.get("nthreads", 1)) > 1]
        if many:
            print(f"npts-roll batch: warning: {len(many)} of the cluster's {len(workers)} workers run "
                  f"{many[0]['nthreads']} threads, so each may hold that many recordings in memory at once; "
                  "start them with --nthreads 1", file=sys.stderr, flush=True)


def run_campaign(recordings: Sequence[Recording], job: Job, out_dir: Path,
                 client: Callable[[], contextlib.AbstractContextManager[Any]],
                 *, resume: bool = True, retry_failed: bool = False,
                 in_process: bool = False) -> tuple[list[dict[str, Any]], int]:
    """Every recording's row, in the recordings' order, and how many came from an earlier run.

    ``client`` opens the Dask client (:func:`dask_client`), only when there is something to run:
    with ``resume``, a recording whose directory holds a complete run of the same inputs
    (:func:`~.task.reusable_row`) is not run again, nor (unless ``retry_failed``) one whose run
    of the same inputs failed on its input (:data:`FAILURES`). With ``in_process``, a single
    recording to run is run here, without starting a cluster for it.
    """
    rows: list[dict[str, Any] | None] = [None] * len(recordings)
    failures = read_failures(out_dir)
    todo: list[int] = []
    for i, rec in enumerate(recordings):
        stored = reusable_row(rec, out_dir) if resume else None
        if stored is None and resume and not retry_failed:
            stored = kept_failure(rec, failures.get(rec.name))
        if stored is not None:
            rows[i] = stored
        else:
            todo.append(i)
    reused = len(recordings) - len(todo)
    kept = sum(1 for r in rows if r is not None and r.get("status") == ERROR)
    if kept:
        print(f"npts-roll batch: note: {kept} recordings failed before on the same input and are not run again "
              "(their rows keep the error; --retry-failed runs them)", file=sys.stderr, flush=True)
    progress = Progress(len(recordings), reused)

    def record(i: int, row: dict[str, Any]) -> None:
        rec = recordings[i]
        if row.pop(INPUT_FAILURE, False):
            failures[rec.name] = {"fingerprint": rec.fingerprint, "row": row}
            write_failures(out_dir, failures)  # at once: a campaign killed later keeps it
        elif failures.pop(rec.name, None) is not None:
            write_failures(out_dir, failures)
        rows[i] = row
        progress.update(row)

    if len(todo) == 1 and in_process:
        # One recording: a cluster would cost seconds more than the recording (docs/campaigns.md).
        record(todo[0], run_recording(recordings[todo[0]], job, str(out_dir)))
    elif todo:
        with client() as c:
            for i, row in _run(c, [recordings[i] for i in todo], todo, job, out_dir):
                record(i, row)
    progress.finish()
    return [r for r in rows if r is not None], reused


#: The campaign directory's file of recordings that failed on their input: name -> fingerprint and row.
FAILURES = "failures.json"


def read_failures(out_dir: Path) -> dict[str, dict[str, Any]]:
    try:
        doc = json.loads((out_dir / FAILURES).read_text())
    except (OSError, ValueError):
        return {}
    return {k: v for k, v in doc.items() if isinstance(v, dict)} if isinstance(doc, dict) else {}


def write_failures(out_dir: Path, failures: dict[str, dict[str, Any]]) -> None:
    if failures:
        write_json_atomic(out_dir / FAILURES, failures)
    else:
        with contextlib.suppress(FileNotFoundError):
            (out_dir / FAILURES).unlink()


def kept_failure(rec: Recording, stored: dict[str, Any] | None) -> dict[str, Any] | None:
    """The earlier failure of the same inputs, kept (its row with today's labels), else None."""
    if not stored or stored.get("fingerprint") != rec.fingerprint or not isinstance(stored.get("row"), dict):
        return None
    return {**stored["row"], "path": rec.path, "labels": dict(rec.labels)}


def _run(client: Any, recordings: Sequence[Recording], index: Sequence[int], job: Job,
         out_dir: Path) -> Iterator[tuple[int, dict[str, Any]]]:
    """(index, row) of each recording as its task completes; unfinished tasks cancelled on the way out."""
    from distributed import as_completed

    _warn_threads(client)
    futures = client.map(run_recording, list(recordings), job=job, out_dir=str(out_dir), pure=False)
    where = {f.key: (i, rec) for f, i, rec in zip(futures, index, recordings, strict=True)}
    try:
        for future in as_completed(futures):
            i, rec = where[future.key]
            try:
                row = future.result()
            except Exception as exc:  # the task never returned: its worker died, or could not run it
                row = _lost_row(rec, exc)
            future.release()
            yield i, row
    finally:
        with contextlib.suppress(Exception):
            client.cancel([f for f in futures if not f.done()])
