"""Fast DDS shared-memory files: which a living process owns, which were left by a dead one.

Fast DDS's shared-memory transport keeps its state as files in ``/dev/shm``: per port a segment
``fastrtps_port<N>`` with the lock file ``fastrtps_port<N>_el`` (``_sl`` for a shared listener)
and the named mutex ``sem.fastrtps_port<N>_mutex``; per participant a data segment
``fastrtps_<16 hex>`` with its ``_el`` lock file. A process holds an ``flock`` on the lock file of
every port and segment it listens on for as long as it lives, so a lock file nobody holds marks
a dead owner: the rule of Fast DDS's own ``fastdds shm clean`` (``tools/fastdds/shm/clean.py``).
Two things are added here:

* a file without a lock file is in use while a living process maps it (``/proc/PID/maps``, by
  device and inode): a port that a writer made has no lock file until a listener opens it;
* a segment whose boost.interprocess header (the ``uint32`` at offset 0: 0 uninitialised,
  1 initialising, 2 initialised, 3 corrupted) never reached "initialised", or that is shorter
  than the header, is the state a process killed during its own start leaves behind. Every
  participant that opens it spins in ``SharedMemGlobal::open_port_internal`` for ever (with
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` even with ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``).

Pure file work, no DDS: :func:`scan` reads, :func:`remove` deletes only what a fresh look still
finds unowned, holding the segment's lock file while it does.
"""

from __future__ import annotations

import errno
import fcntl
import os
import re
import struct
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

#: Where Fast DDS keeps its segments on Linux (boost.interprocess's shm_open directory).
SHM_DIR = Path("/dev/shm")
#: boost.interprocess ``managed_open_or_create_impl`` states (the header's first uint32).
STATE_INITIALISED = 2
STATE_NAMES = {0: "uninitialised", 1: "initialising", 2: "initialised", 3: "corrupted"}
#: A never-initialised segment without an owner this old [s] is a dead maker's, not one being made.
STALE_AFTER_S = 2.0
_PORT_RE = re.compile(r"^fastrtps_port\d{1,5}$")
_SEGMENT_RE = re.compile(r"^fastrtps_[0-9a-z]{16}$")
_LOCK_SUFFIXES = ("_el", "_sl")


@dataclass(frozen=True)
class Segment:
    """One Fast DDS segment file and what is known of its owner."""

    name: str
    path: Path
    kind: str  # "port" or "segment"
    size_bytes: int
    state: int | None  # the header's state, None when the file is shorter than the header
    age_s: float  # since the file's last modification
    lock_files: tuple[Path, ...]
    locked: bool  # some lock file is held by a living process
    mapped_by: tuple[int, ...]  # living processes that map it (as far as /proc could be read)
    extra_files: tuple[Path, ...]  # the port's named mutex, when it exists

    @property
    def initialised(self) -> bool:
        return self.state == STATE_INITIALISED

    @property
    def hangs_openers(self) -> bool:
        """A participant that opens it waits for its creator to finish, for ever."""
        return self.state is None or self.state in (0, 1)

    @property
    def owned(self) -> bool:
        """By its lock where it has a lock file: the listener that made it holds that lock while it
        lives, and the peers that still map a dead listener's files (to write to it, to read
        from it) are not its owners; Fast DDS itself replaces such a port. Without a lock file,
        by whether a living process maps it."""
        return self.locked if self.lock_files else bool(self.mapped_by)

    def describe(self) -> str:
        state = STATE_NAMES.get(self.state, f"state {self.state}") if self.state is not None else "shorter than its header"
        owner = ("locked by a living process" if self.locked else
                 f"mapped by PID {', '.join(map(str, self.mapped_by))}" if self.mapped_by else "no living owner")
        return f"{self.path} ({self.size_bytes} bytes, {state}, {owner})"


@dataclass(frozen=True)
class Scan:
    """Every Fast DDS segment in one directory; ``unreadable_processes`` whose maps were hidden."""

    shm_dir: Path
    segments: tuple[Segment, ...]
    unreadable_processes: int

    def stale(self) -> tuple[Segment, ...]:
        """The segments no living process owns, that :func:`remove` may delete."""
        return tuple(s for s in self.segments if removable(s, self))

    def hanging(self) -> tuple[Segment, ...]:
        """The never-initialised segments, on which every new participant would wait for ever."""
        return tuple(s for s in self.segments if s.hangs_openers)


def removable(seg: Segment, scan: Scan) -> bool:
    """Unowned (:attr:`Segment.owned`), and where ownership rests on maps alone, every map read.

    A never-initialised segment must also be :data:`STALE_AFTER_S` old: its maker finishes it
    within microseconds of making it, so one that old is a dead maker's, and a process that maps
    it can only be one waiting on it for ever. Any other segment without a lock file is only
    taken for unowned when every process's maps could be read, for a writer maps a port without
    locking it.
    """
    if seg.owned:
        return False
    if seg.hangs_openers:
        return seg.age_s >= STALE_AFTER_S
    return bool(seg.lock_files) or scan.unreadable_processes == 0


def _header_state(path: Path) -> tuple[int, int | None]:
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        head = f.read(4)
    return size, (struct.unpack("<I", head)[0] if len(head) == 4 else None)


def is_locked(lock_file: Path) -> bool:
    """Whether a living process holds an flock on ``lock_file`` (opened read-only, never created)."""
    try:
        fd = os.open(lock_file, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        return False
    except PermissionError:
        return True  # another user's: assume its owner lives
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
            return True
        raise
    finally:
        os.close(fd)  # releases the probe's lock at once
    return False


FileId = tuple[int, int, int]  # (device major, device minor, inode)


def file_id(path: Path) -> FileId:
    st = os.stat(path)
    return os.major(st.st_dev), os.minor(st.st_dev), st.st_ino


def mapped_files(proc: Path = Path("/proc"), *, exclude: Iterable[int] = ()) -> tuple[dict[FileId, set[int]], int]:
    """Every file some process maps, by device and inode -> the PIDs mapping it, and how many
    processes' maps could not be read. By inode, not by name: a process in another mount
    namespace maps a file of the same name in another ``/dev/shm``."""
    out: dict[FileId, set[int]] = {}
    unreadable = 0
    skip = {os.getpid(), *exclude}
    for entry in os.scandir(proc):
        if not entry.name.isdigit() or int(entry.name) in skip:
            continue
        try:
            text = Path(entry.path, "maps").read_text(errors="replace")
        except FileNotFoundError:
            continue  # exited meanwhile
        except OSError:
            unreadable += 1
            continue
        for line in text.splitlines():
            fields = line.split(maxsplit=5)
            if len(fields) < 6 or fields[4] == "0":
                continue
            major, _, minor = fields[3].partition(":")
            try:
                key = (int(major, 16), int(minor, 16), int(fields[4]))
            except ValueError:
                continue
            out.setdefault(key, set()).add(int(entry.name))
    return out, unreadable


def scan(shm_dir: Path = SHM_DIR, *, now_s: float | None = None, with_maps: bool = True,
         exclude: Iterable[int] = ()) -> Scan:
    """The Fast DDS segments in ``shm_dir``. ``with_maps`` False skips /proc (owners by lock only);
    the processes in ``exclude`` are not counted as owners (this one never is)."""
    try:
        names = set(os.listdir(shm_dir))
    except FileNotFoundError:
        return Scan(shm_dir, (), 0)
    now = time.time() if now_s is None else now_s
    candidates = sorted(n for n in names if _PORT_RE.match(n) or _SEGMENT_RE.match(n))
    maps: dict[FileId, set[int]] = {}
    unreadable = 0
    if with_maps and candidates:
        maps, unreadable = mapped_files(exclude=exclude)
    segments = []
    for name in candidates:
        path = shm_dir / name
        try:
            size, state = _header_state(path)
            age_s = max(0.0, now - path.stat().st_mtime)
            ident = file_id(path)
        except FileNotFoundError:
            continue
        except PermissionError:
            size, state, age_s, ident = -1, STATE_INITIALISED, 0.0, (-1, -1, -1)  # another user's: not ours to judge
        locks = tuple(shm_dir / (name + s) for s in _LOCK_SUFFIXES if name + s in names)
        kind = "port" if name.startswith("fastrtps_port") else "segment"
        mutex = shm_dir / f"sem.{name}_mutex"
        segments.append(Segment(
            name=name, path=path, kind=kind, size_bytes=size, state=state, age_s=age_s, lock_files=locks,
            locked=any(is_locked(f) for f in locks), mapped_by=tuple(sorted(maps.get(ident, ()))),
            extra_files=(mutex,) if kind == "port" and mutex.name in names else ()))
    return Scan(shm_dir, tuple(segments), unreadable)


def remove(segments: Iterable[Segment], shm_dir: Path = SHM_DIR) -> list[Segment]:
    """Delete the given segments and their lock and mutex files; returns those deleted.

    Each is looked at again first, and its lock file held (``LOCK_EX``) while its files go, so a
    process that took the lock since the scan keeps its segment.
    """
    done: list[Segment] = []
    for seg in segments:
        fresh = scan(shm_dir)
        match = next((s for s in fresh.segments if s.name == seg.name), None)
        if match is None or not removable(match, fresh):
            continue
        held: list[int] = []
        try:
            for lock in match.lock_files:
                fd = os.open(lock, os.O_RDONLY | os.O_CLOEXEC)
                held.append(fd)
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # raises if a process took it meanwhile
            for f in (match.path, *match.extra_files, *match.lock_files):
                f.unlink(missing_ok=True)
            done.append(match)
        except (BlockingIOError, FileNotFoundError):
            continue
        finally:
            for fd in held:
                os.close(fd)
    return done
