"""The start-up path of every process that joins DDS: a check before, signals that work during.

Imports no rclpy. Every DDS entry point (the node, a live replay, the monitor, the dashboard's
tap, ``end-trip``) creates its participant inside :func:`joining`:

* **Before**, the Fast DDS segments in ``/dev/shm`` are looked at (:mod:`npts_roll.io.dds_shm`).
  A segment that was never initialised makes participant creation spin for ever inside the
  middleware, in every domain. One with no living owner that has been so for
  :data:`~npts_roll.io.dds_shm.STALE_AFTER_S` is removed, with one line on stderr: nobody can use it, every
  participant that opens it hangs, and Fast DDS makes it again. One that a living process owns
  (or that is younger, its creator may still be finishing it) is not touched: the process exits
  2 with one line naming the file and the fix, before it would hang.
* **During** participant creation SIGINT and SIGTERM have their default action: the native
  code holds the interpreter's lock there, so a Python handler (rclpy's too) would not run
  until it returns, which it may never do. The process ends at once, the shell reports 130 or
  143; nothing has been written yet. The handlers in place before are put back afterwards.
* **A bound**: should the join not return within :data:`JOIN_TIMEOUT_S` for another reason, a
  forked watchdog prints one line (what it found in ``/dev/shm``) and ends the process with
  SIGTERM.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ..core.errors import NptsRollError
from ..io import dds_shm

#: How long a participant may take to join before the watchdog ends the process [s].
JOIN_TIMEOUT_S = 10.0
_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StartupError(NptsRollError):
    """The process would hang joining DDS; the message names the file and the fix."""


def check_segments(prog: str, shm_dir: Path = dds_shm.SHM_DIR, *, remove: bool = True) -> list[str]:
    """Remove the dead owners' never-initialised segments; raise :class:`StartupError` for the others.

    Returns the lines to print about what was removed. ``remove`` False removes nothing and
    raises for every such segment (the test suite's helpers, which leave /dev/shm alone).
    """
    quick = dds_shm.scan(shm_dir, with_maps=False)
    if not quick.hanging():
        return []
    found = dds_shm.scan(shm_dir)
    said: list[str] = []
    blocking: list[dds_shm.Segment] = []
    for seg in found.hanging():
        if remove and dds_shm.removable(seg, found) and dds_shm.remove([seg], shm_dir):
            said.append(f"{prog}: removed {seg.describe()}: a Fast DDS shared-memory segment left by a process "
                        "that died while making it, on which every participant would wait for ever")
        else:
            blocking.append(seg)
    if blocking:
        seg = blocking[0]
        why = ("this process was told to remove nothing" if not remove else
               "a living process owns it" if seg.owned else
               f"it is {seg.age_s:.1f} s old, its maker may still be writing it")
        raise StartupError(
            f"would hang joining DDS: {seg.describe()} is a Fast DDS shared-memory segment that was never "
            f"initialised and {why}; stop the process that holds it (or wait) and run `npts-roll doctor`, "
            "then start again" + (f" ({len(blocking) - 1} more such)" if len(blocking) > 1 else ""))
    return said


def join_timeout_s() -> float:
    """:data:`JOIN_TIMEOUT_S`, or ``NPTS_ROLL_JOIN_TIMEOUT_S`` from the environment (0: no watchdog)."""
    text = os.environ.get("NPTS_ROLL_JOIN_TIMEOUT_S", "")
    try:
        value = float(text) if text else JOIN_TIMEOUT_S
    except ValueError:
        raise StartupError(f"NPTS_ROLL_JOIN_TIMEOUT_S={text!r}: expected seconds (0 for none)") from None
    if not (math.isfinite(value) and value >= 0):
        raise StartupError(f"NPTS_ROLL_JOIN_TIMEOUT_S={text!r}: expected seconds >= 0")
    return value


def _watchdog(prog: str, timeout_s: float, shm_dir: Path) -> tuple[int, int] | None:
    """A forked process that ends this one if the join has not returned within ``timeout_s``.

    No thread of this process can do it: the stuck native call holds the interpreter's lock.
    The child only waits on a pipe, reads ``shm_dir`` and signals; it never returns into the
    caller's code. Returns (child PID, the pipe's write end) or None where fork is unavailable.
    """
    if timeout_s <= 0 or not hasattr(os, "fork"):
        return None
    read_fd, write_fd = os.pipe()
    parent = os.getpid()
    pid = os.fork()
    if pid:
        os.close(read_fd)
        return pid, write_fd
    try:  # the child
        os.close(write_fd)
        ready, _, _ = select.select([read_fd], [], [], timeout_s)
        if not ready:
            hanging = dds_shm.scan(shm_dir, exclude=(parent,)).hanging()
            cause = (f"{hanging[0].describe()} is a Fast DDS shared-memory segment that was never initialised; "
                     "run `npts-roll doctor`, then start again" if hanging else
                     "no never-initialised Fast DDS segment was found; check the middleware (RMW_IMPLEMENTATION, "
                     "its XML profile) and `npts-roll doctor`")
            os.write(2, f"{prog}: error: did not join DDS within {timeout_s:g} s: {cause}; stopping it "
                        "(SIGTERM)\n".encode())
            os.kill(parent, signal.SIGTERM)
            time.sleep(2.0)
            with contextlib.suppress(ProcessLookupError):
                os.kill(parent, signal.SIGKILL)
    finally:
        os._exit(0)


@contextmanager
def joining(prog: str, shm_dir: Path = dds_shm.SHM_DIR, *, remove: bool = True) -> Iterator[None]:
    """Wrap the creation of a DDS participant (the first rclpy node of a context).

    ``remove`` is :func:`check_segments`'s.
    """
    timeout_s = join_timeout_s()
    # NPTS_ROLL_SHM_CHECK=off skips the look at /dev/shm, to see what it prevents (the watchdog stays).
    if os.environ.get("NPTS_ROLL_SHM_CHECK", "on") != "off":
        for line in check_segments(prog, shm_dir, remove=remove):
            print(line, file=sys.stderr, flush=True)
    if threading.current_thread() is not threading.main_thread():
        yield  # signal dispositions belong to the main thread
        return
    before: list[Any] = [signal.getsignal(s) for s in _SIGNALS]
    for s in _SIGNALS:
        signal.signal(s, signal.SIG_DFL)
    dog = _watchdog(prog, timeout_s, shm_dir)
    try:
        yield
    finally:
        if dog is not None:
            os.close(dog[1])  # the watchdog sees the pipe close and exits
            os.waitpid(dog[0], 0)
        for s, handler in zip(_SIGNALS, before, strict=True):
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
