"""Reading and writing bags through rosbags, with raw CDR in and out.

Reading: :func:`open_bag` accepts a rosbag2 directory (metadata.yaml; sqlite3 or mcap storage;
file or message compression; split into several files), a bare ``.mcap`` or ``.db3`` file, or a
ROS 1 ``.bag`` file, and returns a :class:`BagSource`. :func:`iter_raw` yields raw little-endian
CDR in log-time order whatever the bag format (ROS 1 messages are converted byte-wise with
rosbags' ``ros1_to_cdr``). :func:`read_imu` turns a whole Imu topic into arrays with the fast
decoder in :mod:`npts_roll.io.cdr` and counts every message it could not decode, so nothing read is
silently dropped.

Writing: :class:`BagSink` (``write_bag``) writes rosbag2 version 9 bags, mcap or sqlite3, with
optional zstd compression, ``custom_data`` in metadata.yaml, and optional splitting into several
files. :func:`write_ros1_bag` writes ROS 1 bags for tests of the ROS 1 path.

Every problem a user can cause (missing path, not a bag, truncated or corrupt file, empty bag,
missing topic, wrong message type) raises :class:`npts_roll.core.errors.BagError` with a one-line
message that says what was wrong and what to do. Errors raised by rosbags while iterating are
converted too.

rosbags 0.11.9 quirk worked around here: a rosbag2 directory whose metadata.yaml QoS text
differs from the QoS stored in the storage file (several bags written by rosbag2 itself, e.g. its
``talker`` test bags) yields *zero* messages through ``Reader.messages()``, silently. We ask the
directory reader for the storage files' own connections instead, which yields every message, and
:func:`read_imu` checks the count against the metadata.
"""

from __future__ import annotations

import heapq
import shutil
import sys
import zlib
from collections import defaultdict
from dataclasses import dataclass, field
from functools import lru_cache
from itertools import repeat
from pathlib import Path
from typing import TYPE_CHECKING, Final, Literal, NamedTuple, cast

import numpy as np
from numba import njit

from npts_roll.core.errors import BagError
from npts_roll.io.cdr import IMU_MSGTYPE, ImuBatch, decode_imu_buffer, jazzy_typestore, join_raw

if TYPE_CHECKING:
    import os
    from collections.abc import Iterable, Iterator, Mapping, Sequence
    from io import BufferedReader
    from types import TracebackType

    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import Connection, Qos
    from rosbags.interfaces.typing import Typesdict as Fielddefs
    from rosbags.rosbag2 import Reader as Reader2
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.rosbag2.storage_mcap import McapReader
    from rosbags.typesys.store import Typestore

#: The IMU topic chosen when a bag has several Imu topics and none is named.
DEFAULT_IMU_TOPIC: Final = "/floor/imu"

StorageName = Literal["mcap", "sqlite3"]
#: ``file`` and ``message`` are rosbag2's zstd compression modes; ``chunk`` is mcap's own zstd
#: chunk compression (rosbag2's "storage preset" compression), mcap only.
CompressionName = Literal["none", "file", "message", "chunk"]

_STORAGE_SUFFIXES: Final = (".mcap", ".db3")
_MCAP_MAGIC: Final = b"\x89MCAP0\r\n"
_SQLITE_MAGIC: Final = b"SQLite format 3\x00"
_ROS1_MAGIC: Final = b"#ROSBAG V2.0"


class RawMessage(NamedTuple):
    """One message as stored: topic, type, log (receive) time in ns, raw little-endian CDR."""

    topic: str
    msgtype: str
    log_time_ns: int
    rawdata: bytes | memoryview


@dataclass(frozen=True)
class RejectedMessage:
    """A message that was read from the bag but could not be used, and why."""

    index: int
    """Position in the topic's message stream (0-based, log-time order)."""
    log_time_ns: int
    reason: str


@dataclass(frozen=True, eq=False)
class ImuRead:
    """An Imu topic read in full: accepted messages as arrays plus an account of the rest.

    ``topic`` is the message path read (``/imu/data``, or ``/vendor/imu.imu`` for a nested Imu).
    ``n_read == len(imu) + len(rejected)`` always holds: every message read is accepted or
    counted. ``log_time_ns[i]`` is when the recorder received ``imu`` row i (the bag's log time);
    ``imu.stamp_ns`` is the sensor's header stamp.
    """

    topic: str
    imu: ImuBatch
    log_time_ns: np.ndarray
    n_read: int
    rejected: tuple[RejectedMessage, ...]

    @property
    def n_accepted(self) -> int:
        return len(self.imu)

    @property
    def n_rejected(self) -> int:
        return len(self.rejected)

    def rejected_by_reason(self) -> dict[str, int]:
        """How many messages were rejected for each reason."""
        counts: dict[str, int] = {}
        for r in self.rejected:
            counts[r.reason] = counts.get(r.reason, 0) + 1
        return counts


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _describe_topics(topics: Mapping[str, str]) -> str:
    if not topics:
        return "(no topics)"
    return ", ".join(f"{name} [{msgtype}]" for name, msgtype in sorted(topics.items()))


def _detail(err: BaseException) -> str:
    text = _one_line(str(err))
    if len(text) > 160:  # rosbags quotes whole message definitions in some errors
        text = text[:157] + "..."
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def _read_hint(path: Path, detail: str) -> str:
    low = detail.lower()
    if "magic" in low or "footer" in low or "summary" in low or "seems to be empty" in low:
        return (
            "the mcap file is truncated or is not an mcap file; if the recording was cut short, "
            "rebuild it with `mcap recover`, otherwise re-record it"
        )
    if "malformed" in low or "not a database" in low or "missing tables" in low:
        return "the .db3 file is damaged or is not a rosbag2 sqlite3 file; re-record it or restore a copy"
    if "serialization format" in low:
        return "its messages are not CDR-serialized; only CDR bags (the ROS 2 default) can be read"
    if "could not parse" in low or "hash mismatch" in low:
        return "rosbags cannot use a message definition stored in it; report the bag and its ROS distribution"
    if "metadata" in low or "yaml" in low:
        return f"metadata.yaml in {path} is invalid or too old for rosbags; rebuild it with `ros2 bag reindex {path}`"
    return "the bag is damaged or is not a rosbag2 or ROS 1 bag; re-record it or restore a copy"


# ---------------------------------------------------------------------------------------------
# Reading


class BagSource:
    """An open bag (use :func:`open_bag`). Close it, or use it as a context manager."""

    def __init__(self, path: Path, reader: AnyReader | Reader2, *, storage: str) -> None:
        from rosbags.rosbag2 import Reader as Reader2

        self.path = path
        # rosbag2 goes through rosbag2.Reader: raw CDR needs no types, and AnyReader's parsing of
        # the stored definitions refuses whole bags over one schema it cannot parse (service
        # events). ROS 1 goes through AnyReader, whose types ros1_to_cdr needs.
        self._reader = reader
        self._r2 = reader if isinstance(reader, Reader2) else None
        self._any = None if isinstance(reader, Reader2) else reader
        self.storage = storage
        """``mcap``, ``sqlite3`` or ``rosbag1``."""
        self.is_ros1 = self._any is not None
        self._cdr_store: Typestore | None = None
        self._bag_store: Typestore | None = None
        self._type_errors: dict[str, str] = {}
        self._is_open = True

    # context management
    def close(self) -> None:
        if self._is_open:
            self._is_open = False
            self._reader.close()

    def __enter__(self) -> BagSource:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"BagSource({str(self.path)!r}, storage={self.storage!r}, messages={self.message_count})"

    # metadata
    def topics(self) -> dict[str, str]:
        """Topic name -> message type (``"<several types>"`` if a topic carries more than one)."""
        return {name: info.msgtype or "<several types>" for name, info in self._reader.topics.items()}

    def topic_message_counts(self) -> dict[str, int]:
        """Topic name -> message count as the bag's metadata or index states it."""
        return {name: int(info.msgcount) for name, info in self._reader.topics.items()}

    @property
    def message_count(self) -> int:
        return int(self._reader.message_count)

    @property
    def start_ns(self) -> int:
        """Log time of the first message (0 for an empty bag)."""
        return int(self._reader.start_time) if self.message_count else 0

    @property
    def end_ns(self) -> int:
        """Log time of the last message (0 for an empty bag)."""
        # rosbags reports one past the last message.
        return int(self._reader.end_time) - 1 if self.message_count else 0

    @property
    def duration_ns(self) -> int:
        """Last minus first log time, as rosbag2's metadata.yaml ``duration`` (0 if empty)."""
        return self.end_ns - self.start_ns

    @property
    def custom_data(self) -> dict[str, str]:
        """metadata.yaml ``custom_data`` (rosbag2 directories of version >= 6; else empty)."""
        if self._r2 is None:
            return {}
        return dict(self._r2.storage.metadata.custom or {})

    @property
    def compression_mode(self) -> str | None:
        """rosbag2 compression mode (``file`` or ``message``), or None."""
        return (self._r2.compression_mode or None) if self._r2 is not None else None

    # raw access used by iter_raw and read_imu
    def _cdr_typestore(self) -> Typestore:
        """Types of a ROS 1 bag with the ROS 2 Header, so ``ros1_to_cdr`` drops ``seq``."""
        if self._cdr_store is None:
            from rosbags.typesys import Stores, get_typestore

            store = get_typestore(Stores.EMPTY)
            store.register(
                {
                    **(self._any.typestore.fielddefs if self._any is not None else {}),
                    "std_msgs/msg/Header": jazzy_typestore().fielddefs["std_msgs/msg/Header"],
                }
            )
            self._cdr_store = store
        return self._cdr_store

    def typestore(self) -> Typestore:
        """Message types as the bag itself defines them, for nested-Imu extraction.

        ROS 1: the connection headers' definitions (with the ROS 2 Header, for CDR converted by
        :meth:`_to_cdr`). rosbag2: the definitions stored with each topic (metadata.yaml / sqlite3
        ``message_definitions`` / mcap schemas), parsed like rosbags' AnyReader does
        (``get_types_from_msg`` / ``get_types_from_idl``), then the Jazzy types for any type the
        bag does not define. A definition that cannot be parsed is remembered per topic
        (:meth:`type_error`) instead of refusing the whole bag.
        """
        if self.is_ros1:
            return self._cdr_typestore()
        if self._bag_store is None:
            from rosbags.interfaces import MessageDefinitionFormat
            from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

            store = get_typestore(Stores.EMPTY)
            for conn in self._reader.connections:
                fmt, data = conn.msgdef.format, conn.msgdef.data
                if fmt == MessageDefinitionFormat.NONE or not data:
                    continue
                try:
                    if fmt == MessageDefinitionFormat.MSG:
                        typs = get_types_from_msg(data, conn.msgtype)
                    else:
                        typs = {}
                        sep = "=" * 80 + "\n"
                        parts = data.split(sep)[1:] if data.startswith(f"{sep}IDL: ") else [f"IDL: -\n{data}"]
                        for part in parts:
                            typs.update(get_types_from_idl(part.split("\n", 1)[1]))
                    store.register(typs)
                except Exception as err:  # a definition rosbags cannot parse or that conflicts
                    self._type_errors.setdefault(conn.topic, _detail(err))
            jazzy = jazzy_typestore().fielddefs
            store.register({k: v for k, v in jazzy.items() if k not in store.fielddefs})
            self._bag_store = store
        return self._bag_store

    def type_error(self, topic: str) -> str | None:
        """Why the bag's own definition of ``topic``'s type could not be used, or None."""
        if not self.is_ros1:
            self.typestore()
        return self._type_errors.get(topic)

    def _raw_stream(self, topics: set[str] | None) -> Iterator[tuple[Connection, int, bytes | memoryview]]:
        """rosbags' raw stream for ``topics`` (None = all), with rosbags errors left unconverted."""
        from rosbags.rosbag2.reader import DirectoryReader

        if not self._is_open:
            msg = f"bag {self.path} is already closed; open it again with open_bag()"
            raise BagError(msg)
        if self._r2 is not None and isinstance(self._r2.storage, DirectoryReader):
            # Storage-level connections (see the module docstring for why), and a merge across
            # the files of a split bag: rosbags would yield them one after the other.
            directory = self._r2.storage
            streams: list[Iterator[tuple[Connection, int, bytes]]] = []
            for st in directory.storages:
                conns = [c for c in st.connections if topics is None or c.topic in topics]
                if conns:
                    streams.append(st.messages(conns))
            if directory.metadata.compression_mode == "message":
                streams = [_decompressed(x) for x in streams]
            if len(streams) == 1:
                yield from streams[0]
            else:
                yield from heapq.merge(*streams, key=lambda m: m[1])
            return
        wanted = [c for c in self._reader.connections if topics is None or c.topic in topics]
        if wanted:
            yield from self._reader.messages(connections=wanted)

    def _damaged(self, err: Exception, n: int) -> BagError:
        detail = _detail(err)
        msg = f"bag {self.path} is damaged: reading stopped after {n} messages ({detail}); {_read_hint(self.path, detail)}"
        return BagError(msg)

    def _to_cdr(self, raw: bytes | memoryview, msgtype: str) -> tuple[bytes | memoryview, str | None]:
        """ROS 1 bytes -> (CDR, None), or (b"", reason) for a malformed message."""
        try:
            return self._cdr_typestore().ros1_to_cdr(raw, msgtype), None
        except Exception as err:  # a malformed ROS 1 message: the caller decides
            return b"", f"cannot convert ROS 1 message to CDR: {_detail(err)}"

    def _messages(self, topics: set[str] | None) -> Iterator[tuple[str, str, int, bytes | memoryview, str | None]]:
        """(topic, msgtype, log_time_ns, raw CDR, conversion error or None), damage -> BagError."""
        n = 0
        stream = self._raw_stream(topics)
        while True:
            try:
                conn, log_time, raw = next(stream)
            except StopIteration:
                return
            except BagError:
                raise
            except Exception as err:  # rosbags raises many types on damaged files
                raise self._damaged(err, n) from err
            n += 1
            if self.is_ros1:
                cdr_raw, error = self._to_cdr(raw, conn.msgtype)
                yield conn.topic, conn.msgtype, log_time, cdr_raw, error
            else:
                yield conn.topic, conn.msgtype, log_time, raw, None

    def _collect(self, topic: str) -> tuple[list[int], list[bytes | memoryview], dict[int, str]]:
        """Every message of one topic: log times, raw CDR, and ROS 1 conversion failures by index."""
        log_times: list[int] = []
        raws: list[bytes | memoryview] = []
        add_time, add_raw = log_times.append, raws.append
        try:
            # The hot loop of the generic path: no per-message wrapping beyond the append.
            for _conn, log_time, raw in self._raw_stream({topic}):
                add_time(log_time)
                add_raw(raw)
        except BagError:
            raise
        except Exception as err:  # rosbags raises many types on damaged files
            raise self._damaged(err, len(raws)) from err
        failed: dict[int, str] = {}
        if self.is_ros1:
            msgtype = self.topics()[topic]
            for i, raw in enumerate(raws):
                raws[i], error = self._to_cdr(raw, msgtype)
                if error is not None:
                    failed[i] = error
        return log_times, raws, failed


def _decompressed(
    stream: Iterator[tuple[Connection, int, bytes]],
) -> Iterator[tuple[Connection, int, bytes]]:
    """Undo rosbag2's per-message zstd compression (``compression_mode: message``)."""
    if sys.version_info >= (3, 14):
        from compression import zstd
    else:
        from backports import zstd
    for conn, log_time, data in stream:
        yield conn, log_time, zstd.decompress(data)


def _sniff(path: Path) -> str | None:
    try:
        with path.open("rb") as f:
            head = f.read(16)
    except OSError:
        return None
    if head.startswith(_MCAP_MAGIC):
        return ".mcap"
    if head.startswith(_SQLITE_MAGIC):
        return ".db3"
    if head.startswith(_ROS1_MAGIC):
        return ".bag"
    return None


def _resolve(path: Path) -> tuple[Path, str]:
    """The path to hand to rosbags and what it is: ``dir``, ``.mcap``, ``.db3`` or ``.bag``."""
    what = "pass a rosbag2 directory (with metadata.yaml), a .mcap or .db3 file, or a ROS 1 .bag file"
    if not path.exists():
        msg = f"bag {path} does not exist; {what}"
        raise BagError(msg)
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return path, "dir"
        files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix in (*_STORAGE_SUFFIXES, ".bag"))
        if len(files) == 1:
            return files[0], files[0].suffix
        if not files:
            msg = f"directory {path} holds no bag (no metadata.yaml, .mcap, .db3 or .bag file); {what}"
            raise BagError(msg)
        names = ", ".join(p.name for p in files)
        msg = (
            f"directory {path} has no metadata.yaml but several bag files ({names}); "
            f"rebuild the metadata with `ros2 bag reindex {path}` or pass one file"
        )
        raise BagError(msg)
    suffix = path.suffix
    if suffix in (*_STORAGE_SUFFIXES, ".bag"):
        return path, suffix
    if path.name.endswith((".mcap.zstd", ".db3.zstd")):
        msg = f"{path} is a compressed rosbag2 storage file; open the bag directory that holds it and its metadata.yaml"
        raise BagError(msg)
    sniffed = _sniff(path)
    if sniffed:
        msg = f"{path} looks like a {sniffed} file but is named {path.name!r}; rename it to end in {sniffed}"
        raise BagError(msg)
    msg = f"{path} is not a bag; {what}"
    raise BagError(msg)


def open_bag(path: str | os.PathLike[str], *, allow_empty: bool = False) -> BagSource:
    """Open a bag for reading (see the module docstring for the forms accepted).

    Raises :class:`BagError` if the path is missing, is not a bag, cannot be read, or (unless
    ``allow_empty``) holds no messages.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader as Reader2

    bag = Path(path)
    target, kind = _resolve(bag)
    reader: AnyReader | Reader2
    try:
        if kind == ".bag":
            reader = AnyReader([target])
        else:
            reader = Reader2(target)
        reader.open()
    except BagError:
        raise
    except Exception as err:  # rosbags raises many types on damaged or foreign files
        detail = _detail(err)
        msg = f"cannot read bag {bag}: {detail}; {_read_hint(bag, detail)}"
        raise BagError(msg) from err

    if kind == ".bag":
        storage = "rosbag1"
    elif kind == "dir":
        storage = _dir_storage_id(reader)
    else:
        storage = "mcap" if kind == ".mcap" else "sqlite3"
    source = BagSource(bag, reader, storage=storage)

    if not allow_empty and source.message_count == 0:
        topics = source.topics()
        source.close()
        msg = (
            f"bag {bag} holds no messages (topics: {_describe_topics(topics)}); "
            "check that the recording captured data, or pick another bag"
        )
        raise BagError(msg)
    return source


def _dir_storage_id(reader: AnyReader | Reader2) -> str:
    from rosbags.rosbag2 import Reader as Reader2
    from rosbags.rosbag2.reader import DirectoryReader
    from rosbags.rosbag2.storage_mcap import McapReader

    directory = reader.storage if isinstance(reader, Reader2) else None
    if isinstance(directory, DirectoryReader) and directory.storages:
        return "mcap" if isinstance(directory.storages[0], McapReader) else "sqlite3"
    return "unknown"


def iter_raw(source: BagSource, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
    """Yield every message (of ``topics``, default all) as raw little-endian CDR in log-time order.

    ROS 1 messages are converted to CDR. Raises :class:`BagError` for a topic the bag lacks, for
    damage found while reading, and for a ROS 1 message that cannot be converted.
    """
    wanted = _check_topics(source, topics)
    for topic, msgtype, log_time, raw, error in source._messages(wanted):
        if error is not None:
            msg = f"bag {source.path}, topic {topic}: {error}; the bag is damaged"
            raise BagError(msg)
        yield RawMessage(topic, msgtype, log_time, raw)


def _check_topics(source: BagSource, topics: Iterable[str] | None) -> set[str] | None:
    if topics is None:
        return None
    wanted = {topics} if isinstance(topics, str) else set(topics)
    present = source.topics()
    if missing := sorted(wanted - present.keys()):
        msg = f"bag {source.path} has no topic {', '.join(missing)}; topics present: {_describe_topics(present)}"
        raise BagError(msg)
    return wanted


@dataclass(frozen=True)
class ImuPath:
    """Where the floor Imu is: a topic, and the fields leading to a nested ``sensor_msgs/Imu``.

    Written as a Foxglove-style message path: the topic, then ``.field`` per level, e.g.
    ``/vendor/imu.imu`` or ``/ins.data.imu``; a plain Imu topic has no fields.
    """

    topic: str
    fields: tuple[str, ...] = ()
    msgtype: str = IMU_MSGTYPE
    """Type of the topic's messages (the wrapper when ``fields`` is not empty)."""

    def __str__(self) -> str:
        return self.topic + "".join(f".{f}" for f in self.fields)

    @property
    def nested(self) -> bool:
        return bool(self.fields)


def parse_message_path(text: str) -> tuple[str, tuple[str, ...]]:
    """``"/imu.imu"`` -> ``("/imu", ("imu",))``. ROS names have no dots, so the first one ends the topic."""
    topic, *fields = text.split(".")
    if not topic or any(not f.isidentifier() for f in fields):
        msg = f"{text!r} is not a message path; write the topic, then .field for each level, e.g. /imu.imu"
        raise BagError(msg)
    return topic, tuple(fields)


#: Deepest nesting searched for an Imu (vendor wrappers are one or two levels deep).
_MAX_NESTING: Final = 8


def nested_imu_fields(fielddefs: Fielddefs, msgtype: str) -> list[tuple[str, ...]]:
    """Field paths from ``msgtype`` to every ``sensor_msgs/msg/Imu`` it holds as a plain field.

    Imus inside arrays or sequences are not single samples and are not offered.
    """
    from rosbags.interfaces import Nodetype

    found: list[tuple[str, ...]] = []

    def walk(name: str, prefix: tuple[str, ...], seen: frozenset[str]) -> None:
        if len(prefix) >= _MAX_NESTING or name not in fielddefs:
            return
        for field_name, (node, detail) in fielddefs[name][1]:
            if node != Nodetype.NAME or not isinstance(detail, str):
                continue
            path = (*prefix, field_name)
            if detail == IMU_MSGTYPE:
                found.append(path)
            elif detail not in seen:
                walk(detail, path, seen | {detail})

    walk(msgtype, (), frozenset({msgtype}))
    return found


def _check_fields(source: BagSource, topic: str, msgtype: str, fields: tuple[str, ...]) -> None:
    """Raise unless ``fields`` lead from ``msgtype`` to a sensor_msgs/msg/Imu in the bag's types."""
    from rosbags.interfaces import Nodetype

    problem = source.type_error(topic)
    if problem is not None:
        msg = f"bag {source.path}: the stored definition of {msgtype} on {topic} cannot be used ({problem})"
        raise BagError(msg)
    defs = source.typestore().fielddefs
    current = msgtype
    for depth, name in enumerate(fields):
        if current not in defs:
            msg = f"bag {source.path} holds no definition of {current}; it cannot be read on {topic}"
            raise BagError(msg)
        kinds = dict(defs[current][1])
        hint = _path_hint(source, topic, msgtype)
        where = topic + "".join(f".{f}" for f in fields[:depth])
        if name not in kinds:
            msg = f"{where} ({current}) has no field {name!r}; its fields: {', '.join(kinds)}{hint}"
            raise BagError(msg)
        node, detail = kinds[name]
        if node != Nodetype.NAME or not isinstance(detail, str):
            msg = f"{where}.{name} is not a message field (arrays and plain values cannot hold the Imu){hint}"
            raise BagError(msg)
        current = detail
    if current != IMU_MSGTYPE:
        path = topic + "".join(f".{f}" for f in fields)
        msg = f"{path} is a {current}, not a {IMU_MSGTYPE}{_path_hint(source, topic, msgtype)}"
        raise BagError(msg)


def _path_hint(source: BagSource, topic: str, msgtype: str) -> str:
    paths = [str(ImuPath(topic, f, msgtype)) for f in nested_imu_fields(source.typestore().fielddefs, msgtype)]
    return f"; the Imu inside it is at {', '.join(paths)}" if paths else ""


def _nested_candidates(source: BagSource) -> list[ImuPath]:
    """Every nested Imu in the bag's non-Imu topics (definitions that fail to parse are skipped)."""
    present = source.topics()
    out: list[ImuPath] = []
    for name, msgtype in sorted(present.items()):
        if msgtype == IMU_MSGTYPE or source.type_error(name) is not None:
            continue
        try:
            defs = source.typestore().fielddefs
        except Exception:  # the bag's definitions do not even load: no nested Imu can be found
            return []
        out.extend(ImuPath(name, f, msgtype) for f in nested_imu_fields(defs, msgtype))
    return out


def resolve_imu_path(source: BagSource, topic: str | None = None) -> ImuPath:
    """The floor Imu to read (see :func:`find_imu_topic`), as a topic and nested fields."""
    present = source.topics()
    listing = _describe_topics(present)
    if topic is not None:
        name, fields = parse_message_path(topic)
        if name not in present:
            msg = f"bag {source.path} has no topic {name}; topics present: {listing}"
            raise BagError(msg)
        msgtype = present[name]
        if fields:
            _check_fields(source, name, msgtype, fields)
            return ImuPath(name, fields, msgtype)
        if msgtype != IMU_MSGTYPE:
            msg = (
                f"topic {name} in bag {source.path} carries {msgtype}, not {IMU_MSGTYPE}"
                f"{_path_hint(source, name, msgtype) or f'; name an Imu topic (topics present: {listing})'}"
            )
            raise BagError(msg)
        return ImuPath(name)
    imu_topics = sorted(name for name, msgtype in present.items() if msgtype == IMU_MSGTYPE)
    if len(imu_topics) == 1:
        return ImuPath(imu_topics[0])
    if not imu_topics:
        nested = _nested_candidates(source)
        if len(nested) == 1:
            return nested[0]
        if nested:
            msg = (
                f"bag {source.path} has no plain {IMU_MSGTYPE} topic and several nested ones "
                f"({', '.join(map(str, nested))}); name one with --topic"
            )
            raise BagError(msg)
        msg = f"bag {source.path} has no {IMU_MSGTYPE} topic; topics present: {listing} (none holds a nested Imu)"
        raise BagError(msg)
    if DEFAULT_IMU_TOPIC in imu_topics:
        return ImuPath(DEFAULT_IMU_TOPIC)
    msg = (
        f"bag {source.path} has several {IMU_MSGTYPE} topics ({', '.join(imu_topics)}) and none is "
        f"{DEFAULT_IMU_TOPIC}; name the one to use (topics present: {listing})"
    )
    raise BagError(msg)


def find_imu_topic(source: BagSource, topic: str | None = None) -> str:
    """The Imu to read, as a message path: ``topic`` if given (checked), else the only Imu topic,
    else /floor/imu, else the only Imu nested in another message (``/topic.field...``).

    ``topic`` may itself be a message path (``/imu.imu``). Raises :class:`BagError` listing the
    topics and types present when the choice fails.
    """
    return str(resolve_imu_path(source, topic))


class ImuExtractor:
    """Takes the nested Imu out of wrapper messages and re-serializes it as plain Imu CDR.

    Uses the bag's own type definitions (:meth:`BagSource.typestore`). rosbags' Python
    (de)serializers cost tens of microseconds a message: fine for the 20-1000 Hz of an IMU.
    """

    def __init__(self, source: BagSource, path: ImuPath) -> None:
        self.path = path
        self._store = source.typestore()

    def extract(self, raw: bytes | memoryview) -> bytes | str:
        """Plain little-endian CDR ``sensor_msgs/msg/Imu``, or the reason it cannot be had."""
        try:
            obj = self._store.deserialize_cdr(raw, self.path.msgtype)
        except Exception as err:  # any malformed wrapper: counted by the caller
            return f"cannot decode {self.path.msgtype}: {_detail(err)}"
        for name in self.path.fields:
            obj = getattr(obj, name)
        try:
            return bytes(self._store.serialize_cdr(obj, IMU_MSGTYPE, little_endian=True))
        except Exception as err:  # values that do not fit the Imu definition
            return f"cannot re-encode the nested Imu: {_detail(err)}"


def read_imu(source: BagSource, topic: str | None = None) -> ImuRead:
    """Read a whole Imu (default: :func:`find_imu_topic`; a message path for a nested one) into arrays.

    Messages that cannot be decoded are counted in ``rejected`` with their reason, never dropped
    silently. Raises :class:`BagError` for a missing or wrong topic, damage found while reading,
    or when fewer messages could be read than the bag's metadata lists.
    """
    path = resolve_imu_path(source, topic)
    name = path.topic
    if not path.nested:
        fast = _read_topic_mcap(source, name)
        if fast is not None:
            return _finish_imu_read(source, path, *fast, {})
    log_times, raws, pre_rejected = source._collect(name)
    if path.nested:
        extractor = ImuExtractor(source, path)
        for i, raw in enumerate(raws):
            if i in pre_rejected:
                continue
            got = extractor.extract(raw)
            if isinstance(got, str):
                pre_rejected[i] = got
                raws[i] = b""
            else:
                raws[i] = got
    buf, offsets, lengths = join_raw(raws)
    del raws
    return _finish_imu_read(source, path, buf, offsets, lengths, np.asarray(log_times, dtype=np.int64), pre_rejected)


def _finish_imu_read(
    source: BagSource,
    path: ImuPath,
    buf: bytes | np.ndarray,
    offsets: np.ndarray,
    lengths: np.ndarray,
    log_time_ns: np.ndarray,
    pre_rejected: Mapping[int, str],
) -> ImuRead:
    n_read = int(offsets.shape[0])
    name = path.topic
    expected = source.topic_message_counts().get(name, 0)
    if n_read < expected:
        msg = (
            f"bag {source.path}: its metadata lists {expected} messages on {name} but only {n_read} "
            f"could be read; the bag is damaged or its metadata is stale (try `ros2 bag reindex`)"
        )
        raise BagError(msg)
    result = decode_imu_buffer(buf, offsets, lengths)
    rejected = tuple(
        RejectedMessage(index=i, log_time_ns=int(log_time_ns[i]), reason=pre_rejected.get(i, reason))
        for i, reason in zip(result.rejected_index.tolist(), result.rejected_reason, strict=True)
    )
    return ImuRead(
        topic=str(path),
        imu=result.batch,
        log_time_ns=log_time_ns[result.accepted_index] if rejected else log_time_ns,
        n_read=n_read,
        rejected=rejected,
    )


# ---------------------------------------------------------------------------------------------
# Fast path for mcap storage: read the chunks rosbags indexed, scan their records in one loop.


@njit(cache=True, nogil=True)
def _u64(buf: np.ndarray, p: int | np.int64) -> np.int64:
    v = np.int64(0)
    for k in range(8):
        v |= np.int64(buf[p + k]) << (8 * k)
    return v


@njit(cache=True, nogil=True)
def _scan_mcap_records(
    buf: np.ndarray,
    start: int,
    end: int,
    wanted: np.ndarray,
    out_off: np.ndarray,
    out_len: np.ndarray,
    out_time: np.ndarray,
    n: int,
) -> int:
    """Append the Message records (op 0x05) of wanted channels in ``buf[start:end]``.

    MCAP record: opcode u8, content length u64, content. Message content: channel_id u16,
    sequence u32, log_time u64, publish_time u64, data. Writes absolute data offsets, lengths and
    log times from index ``n`` on; returns the new count, or -1 if a record overruns the chunk.
    """
    p = np.int64(start)
    while p < end:
        if end - p < 9:
            return -1
        op = buf[p]
        ln = _u64(buf, p + 1)
        if ln < 0 or ln > end - p - 9:
            return -1
        if op == 0x05:
            if ln < 22:
                return -1
            channel = np.int64(buf[p + 9]) | (np.int64(buf[p + 10]) << 8)
            if wanted[channel]:
                if n >= out_off.shape[0]:
                    return -1
                out_off[n] = p + 31
                out_len[n] = ln - 22
                out_time[n] = _u64(buf, p + 15)
                n += 1
        p += 9 + ln
    return n


def _mcap_storages(source: BagSource) -> list[McapReader] | None:
    """The open mcap storage readers behind ``source``, or None when the fast path does not apply."""
    from rosbags.rosbag2.reader import DirectoryReader
    from rosbags.rosbag2.storage_mcap import McapReader

    if source._r2 is None:
        return None
    storage = source._r2.storage
    candidates: list[object]
    if isinstance(storage, McapReader):
        candidates = [storage]
    elif isinstance(storage, DirectoryReader):
        if storage.metadata.compression_mode == "message":
            return None  # every message is zstd-compressed on its own: nothing to gain
        candidates = list(storage.storages)
    else:
        return None
    storages = [s for s in candidates if isinstance(s, McapReader) and s.bio is not None]
    return storages if len(storages) == len(candidates) else None


def _read_topic_mcap(source: BagSource, topic: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """(buffer, offsets, lengths, log times) of every message on ``topic``, file by file in log-time order.

    Returns None (use the generic path) unless every storage file is an indexed mcap.
    """
    from rosbags.rosbag2.storage_mcap import decompress

    storages = _mcap_storages(source)
    if storages is None:
        return None
    plans = []
    for st in storages:
        ids = [c.id for c in st.connections if c.topic == topic]
        if not ids:
            continue
        if not st.chunks:
            return None  # unchunked or unindexed file: rosbags scans it
        chunks = [
            c
            for c in sorted(st.chunks, key=lambda c: c.chunk_start_offset)
            # A chunk without message indexes may hold anything, so only skip indexed ones.
            if not c.message_index_offsets or any(c.channel_count.get(i, 0) for i in ids)
        ]
        plans.append((st, ids, chunks))

    total = sum(c.uncompressed_size for _, _, chunks in plans for c in chunks)
    buf = np.empty(total, np.uint8)
    # Capacity from the message index, else from the 31-byte minimum size of a message record.
    cap = sum(
        sum(c.channel_count.get(i, 0) for i in ids) if c.message_index_offsets else c.uncompressed_size // 31 + 1
        for _, ids, chunks in plans
        for c in chunks
    )
    off = np.empty(cap, np.int64)
    lens = np.empty(cap, np.int64)
    times = np.empty(cap, np.int64)
    n = 0
    pos = 0
    view = buf.data
    try:
        for st, ids, chunks in plans:
            wanted = np.zeros(1 << 16, np.uint8)
            wanted[ids] = 1
            bio = st.bio
            assert bio is not None
            for c in chunks:
                size = c.uncompressed_size
                _ = bio.seek(c.chunk_start_offset + 9 + 24)
                crc = int.from_bytes(bio.read(4), "little")
                _ = bio.seek(c.chunk_start_offset + 9 + 40 + len(c.compression))
                if c.compression:
                    data = bio.read(c.compressed_size)
                    got = len(data)
                    if got == c.compressed_size:
                        view[pos : pos + size] = decompress(data, c.compression, size, crc)
                else:
                    got = cast("BufferedReader", bio).readinto(view[pos : pos + size]) if size == c.compressed_size else -1
                    if crc and got == size and zlib.crc32(view[pos : pos + size]) != crc:
                        msg = f"chunk at byte {c.chunk_start_offset} of {st.path} fails its checksum"
                        raise BagError(msg)
                if got != c.compressed_size:
                    msg = f"chunk at byte {c.chunk_start_offset} of {st.path} is cut short"
                    raise BagError(msg)
                n = int(_scan_mcap_records(buf, pos, pos + size, wanted, off, lens, times, n))
                if n < 0:
                    msg = f"chunk at byte {c.chunk_start_offset} of {st.path} holds a malformed record"
                    raise BagError(msg)
                pos += size
    except BagError as err:
        msg = f"bag {source.path} is damaged: {err}; {_read_hint(source.path, '')}"
        raise BagError(msg) from err
    except Exception as err:  # decompression and I/O errors on a damaged file
        detail = _detail(err)
        msg = f"bag {source.path} is damaged: reading {topic} failed ({detail}); {_read_hint(source.path, detail)}"
        raise BagError(msg) from err
    off, lens, times = off[:n], lens[:n], times[:n]
    # Log-time order across chunks and files; a stable sort keeps storage order for equal times.
    if n > 1 and np.any(np.diff(times) < 0):
        order = np.argsort(times, kind="stable")
        return buf, off[order], lens[order], times[order]
    return buf, off.copy(), lens.copy(), times.copy()


# ---------------------------------------------------------------------------------------------
# Writing


@dataclass
class _Piece:
    """One storage file of a (possibly split) bag being written."""

    writer: Writer2
    staging: Path
    conns: dict[str, Connection] = field(default_factory=dict)
    bytes_written: int = 0


@njit(cache=True, nogil=True)
def _put_le(out: np.ndarray, p: int | np.int64, value: int | np.int64, size: int) -> None:
    v = np.int64(value)
    for k in range(size):
        out[p + k] = (v >> (8 * k)) & 0xFF


@njit(cache=True, nogil=True)
def _build_mcap_records(
    data: np.ndarray,
    offsets: np.ndarray,
    lengths: np.ndarray,
    times: np.ndarray,
    channel: int,
    out: np.ndarray,
    rec_off: np.ndarray,
) -> None:
    """MCAP Message records (op 0x05; log and publish time both ``times[i]``, sequence 0) into ``out``.

    The same bytes rosbags' ``McapWriter.write`` produces, one record after the other.
    """
    p = np.int64(0)
    for i in range(offsets.shape[0]):
        ln = lengths[i]
        rec_off[i] = p
        out[p] = 0x05
        _put_le(out, p + 1, 22 + ln, 8)
        _put_le(out, p + 9, channel, 2)
        _put_le(out, p + 11, 0, 4)
        _put_le(out, p + 15, times[i], 8)
        _put_le(out, p + 23, times[i], 8)
        out[p + 31 : p + 31 + ln] = data[offsets[i] : offsets[i] + ln]
        p += 31 + ln


_CHUNK_BYTES: Final = 1 << 20  # rosbags closes a chunk once it passes 1 MiB


@lru_cache(maxsize=1)
def _batch_writer_class() -> type[Writer2]:
    """rosbags' rosbag2 Writer with an mcap storage writer that also takes whole batches.

    Built on first use so that importing this module does not import rosbags' writer.
    """
    from io import BytesIO

    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.rosbag2.storage_mcap import (
        McapWriter,
        PendingChunk,
        write_record,
        write_string,
        write_uint16,
        write_uint32,
        write_uint64,
    )
    from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer

    class BatchMcapWriter(McapWriter):
        """Writes the same file layout as rosbags' McapWriter; chunk indexes built with numpy."""

        def write_batch(self, connection: Connection, times: np.ndarray, raws: Sequence[bytes | memoryview]) -> None:
            n = len(raws)
            if n == 0:
                return
            sizes = np.fromiter(map(len, raws), np.int64, count=n) + 31
            ends = np.cumsum(sizes)
            starts = ends - sizes
            cid = connection.id
            # Records are built one chunk at a time in a reused buffer: no whole-bag copies.
            scratch = np.empty(_CHUNK_BYTES + int(sizes.max()), np.uint8)
            i = 0
            while i < n:
                chunk = self.chunk
                pos0 = chunk.bio.tell()
                k = max(int(np.searchsorted(ends, starts[i] + _CHUNK_BYTES - pos0, side="right")), i + 1)
                buf, offsets, lengths = join_raw(raws[i:k])
                rec_off = np.empty(k - i, np.int64)
                seg_times = times[i:k]
                _build_mcap_records(np.frombuffer(buf, np.uint8), offsets, lengths, seg_times, cid, scratch, rec_off)
                seg_bytes = int(ends[k - 1] - starts[i])
                if seg_bytes > scratch.shape[0]:  # one record bigger than a chunk
                    scratch = np.empty(seg_bytes, np.uint8)
                    _build_mcap_records(np.frombuffer(buf, np.uint8), offsets, lengths, seg_times, cid, scratch, rec_off)
                _ = chunk.bio.write(scratch[:seg_bytes].data)
                # Into the chunk's own index list, so index order is insertion order as in rosbags.
                entries = cast("list[object]", chunk.msgs[cid])
                entries.append(np.stack([seg_times, rec_off + pos0], axis=1))
                t_min, t_max = int(seg_times.min()), int(seg_times.max())
                chunk.message_start_time = min(chunk.message_start_time, t_min)
                chunk.message_end_time = max(chunk.message_end_time, t_max)
                self.message_start_time = min(self.message_start_time, t_min)
                self.message_end_time = max(self.message_end_time, t_max)
                self.channel_stats[cid] += k - i
                if chunk.bio.tell() > _CHUNK_BYTES:
                    self.close_chunk()
                i = k

        def close_chunk(self) -> None:
            """rosbags' close_chunk, with the per-message index written from arrays."""
            chunk = self.chunk
            index: dict[int, list[np.ndarray]] = {}
            for cid, items in chunk.msgs.items():
                # (log_time, offset) tuples from write() and (n, 2) arrays from write_batch().
                arrays: list[np.ndarray] = []
                run: list[tuple[int, int]] = []
                for item in cast("list[object]", items):
                    if isinstance(item, np.ndarray):
                        if run:
                            arrays.append(np.asarray(run, dtype=np.int64))
                            run = []
                        arrays.append(item)
                    else:
                        run.append(cast("tuple[int, int]", item))
                if run:
                    arrays.append(np.asarray(run, dtype=np.int64))
                index[cid] = arrays

            rec = BytesIO()
            write_uint64(rec, chunk.message_start_time)
            write_uint64(rec, chunk.message_end_time)
            write_uint64(rec, chunk.bio.tell())
            write_uint32(rec, 0)
            compressed = self.compressor(chunk.bio.getvalue())
            write_string(rec, self.compression)
            write_uint64(rec, len(compressed))
            _ = rec.write(compressed)
            chunk_start = self.bio.tell()
            write_record(self.bio, 0x06, rec)
            chunk_end = self.bio.tell()

            offsets: list[tuple[int, int]] = []
            for cid, arrays in index.items():
                entries = np.concatenate(arrays).astype("<u8")  # (log_time, offset) rows
                offsets.append((cid, self.bio.tell()))
                rec = BytesIO()
                write_uint16(rec, cid)
                write_uint32(rec, entries.size * 8)
                _ = rec.write(entries.tobytes())
                write_record(self.bio, 0x07, rec)

            rec = BytesIO()
            write_uint64(rec, chunk.message_start_time)
            write_uint64(rec, chunk.message_end_time)
            write_uint64(rec, chunk_start)
            write_uint64(rec, chunk_end - chunk_start)
            write_uint32(rec, len(offsets) * 10)
            for cid, offset in offsets:
                write_uint16(rec, cid)
                write_uint64(rec, offset)
            write_uint64(rec, self.bio.tell() - chunk_end)
            write_string(rec, self.compression)
            write_uint64(rec, len(compressed))
            write_uint64(rec, chunk.bio.tell())
            self.chunks.append(rec)

            self.chunk = PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))

    class BatchWriter(Writer2):
        STORAGE_PLUGINS = {StoragePlugin.SQLITE3: Sqlite3Writer, StoragePlugin.MCAP: BatchMcapWriter}  # noqa: RUF012

    return BatchWriter


def _write_batch(writer: Writer2, conn: Connection, times: np.ndarray, raws: Sequence[bytes | memoryview]) -> None:
    """Writer.write for many messages of one connection, with the Writer's own bookkeeping."""
    from rosbags.rosbag2 import CompressionMode
    from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer

    n = len(raws)
    if n == 0:
        return
    storage = writer.storage
    if writer.compression_mode == CompressionMode.MESSAGE or storage is None:
        for t, raw in zip(times.tolist(), raws, strict=True):
            writer.write(conn, t, raw)
        return
    write_batch = getattr(storage, "write_batch", None)
    if write_batch is not None:
        write_batch(conn, times, raws)
    elif isinstance(storage, Sqlite3Writer):
        _ = storage.cursor.executemany(
            "INSERT INTO messages (topic_id, timestamp, data) VALUES(?, ?, ?)",
            zip(repeat(conn.id, n), times.tolist(), raws, strict=False),
        )
    else:
        for t, raw in zip(times.tolist(), raws, strict=True):
            storage.write(conn, t, raw)
    writer.counts[conn.id] += n
    writer.min_timestamp = min(writer.min_timestamp, int(times.min()))
    writer.max_timestamp = max(writer.max_timestamp, int(times.max()))


#: Bytes an mcap message record adds to its payload (opcode, length, channel, sequence, two
#: times) plus its message-index entry; used to estimate file size for splitting.
_RECORD_OVERHEAD_BYTES: Final = 31 + 16


class BagSink:
    """Writes a rosbag2 (version 9) bag; use :func:`write_bag`. Close it or use ``with``.

    ``max_file_size_bytes`` splits the bag into several storage files, like rosbag2's
    ``--max-bag-size``: a new file starts once the current one holds that many bytes of
    messages (payload plus record overhead, before compression), so files end a little larger.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        storage: StorageName = "mcap",
        compression: CompressionName = "none",
        custom_data: Mapping[str, str] | None = None,
        max_file_size_bytes: int | None = None,
    ) -> None:
        self.path = Path(path)
        if storage not in ("mcap", "sqlite3"):
            msg = f"storage must be 'mcap' or 'sqlite3', got {storage!r}"
            raise BagError(msg)
        if compression not in ("none", "file", "message", "chunk"):
            msg = f"compression must be 'none', 'file', 'message' or 'chunk', got {compression!r}"
            raise BagError(msg)
        if compression == "chunk" and storage != "mcap":
            msg = "compression 'chunk' is mcap's own chunk compression; use storage='mcap' or compression 'file'/'message'"
            raise BagError(msg)
        if max_file_size_bytes is not None and max_file_size_bytes <= 0:
            msg = f"max_file_size_bytes must be positive, got {max_file_size_bytes}"
            raise BagError(msg)
        if self.path.exists():
            msg = f"output bag {self.path} already exists; choose a new path or delete the old bag"
            raise BagError(msg)
        self.storage: StorageName = storage
        self.compression: CompressionName = compression
        self.max_file_size_bytes = max_file_size_bytes
        self._custom: dict[str, str] = {}
        self._topics: dict[str, tuple[str, tuple[Qos, ...], Typestore | None]] = {}
        self._pieces: list[_Piece] = []
        for key, value in (custom_data or {}).items():
            self.set_custom_data(key, value)
        self._done: list[Path] = []
        self._message_count = 0
        self._closed = False
        try:
            self.path.mkdir(parents=True)
        except OSError as err:
            msg = f"cannot create output bag {self.path}: {err.strerror or err}; check the parent directory"
            raise BagError(msg) from err
        self._open_piece()

    @property
    def message_count(self) -> int:
        return self._message_count

    def set_custom_data(self, key: str, value: str) -> None:
        """Add a ``custom_data`` entry to metadata.yaml (both must be strings)."""
        if not isinstance(key, str) or not isinstance(value, str):
            msg = f"custom_data keys and values must be strings, got {key!r}: {value!r}"
            raise BagError(msg)
        self._custom[key] = value
        for piece in self._pieces:
            piece.writer.set_custom_data(key, value)

    def _open_piece(self) -> None:
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin

        index = len(self._done)
        staging = self.path / f"{self.path.name}_{index}"
        writer = _batch_writer_class()(
            staging,
            version=9,
            storage_plugin=StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3,
        )
        mode = {
            "none": CompressionMode.NONE,
            "file": CompressionMode.FILE,
            "message": CompressionMode.MESSAGE,
            "chunk": CompressionMode.STORAGE,
        }[self.compression]
        writer.set_compression(mode, CompressionFormat.ZSTD)
        for key, value in self._custom.items():
            writer.set_custom_data(key, value)
        writer.open()
        piece = _Piece(writer, staging)
        self._pieces = [piece]
        for topic, (msgtype, qos, store) in self._topics.items():
            piece.conns[topic] = self._add_connection(writer, topic, msgtype, qos, store)

    @staticmethod
    def _add_connection(
        writer: Writer2, topic: str, msgtype: str, qos: Sequence[Qos], typestore: Typestore | None = None
    ) -> Connection:
        store = typestore or jazzy_typestore()
        if msgtype not in store.fielddefs:
            msg = (
                f"message type {msgtype!r} is not a ROS 2 Jazzy type; spell it like sensor_msgs/msg/Imu, "
                "or pass the typestore that defines it"
            )
            raise BagError(msg)
        return writer.add_connection(topic, msgtype, typestore=store, offered_qos_profiles=list(qos))

    def add_topic(self, name: str, msgtype: str, *, qos: Sequence[Qos] = (), typestore: Typestore | None = None) -> None:
        """Declare a topic before writing to it. ``qos`` are rosbags ``Qos`` offered profiles.

        ``typestore`` defines ``msgtype`` when it is no Jazzy type (a vendor message); its
        definition is stored in the bag, as rosbag2 does, so readers need nothing installed.
        """
        self._check_open()
        if name in self._topics:
            if self._topics[name][0] != msgtype:
                msg = f"topic {name} was added as {self._topics[name][0]}, cannot add it again as {msgtype}"
                raise BagError(msg)
            return
        piece = self._pieces[0]
        piece.conns[name] = self._add_connection(piece.writer, name, msgtype, qos, typestore)
        self._topics[name] = (msgtype, tuple(qos), typestore)

    def write_raw(self, topic: str, stamp_ns: int, raw: bytes | memoryview) -> None:
        """Write one raw CDR message at log time ``stamp_ns``."""
        self._check_open()
        piece = self._pieces[0]
        conn = piece.conns.get(topic)
        if conn is None:
            msg = f"topic {topic} was not added to {self.path}; call add_topic({topic!r}, msgtype) first"
            raise BagError(msg)
        if stamp_ns < 0:
            msg = f"log times must be >= 0 ns since the epoch; got {stamp_ns} on {topic}"
            raise BagError(msg)
        piece.writer.write(conn, int(stamp_ns), raw)
        self._message_count += 1
        if self.max_file_size_bytes is not None:
            piece.bytes_written += len(raw) + _RECORD_OVERHEAD_BYTES
            if piece.bytes_written >= self.max_file_size_bytes:
                self._rotate()

    def write_raw_batch(self, topic: str, stamp_ns: np.ndarray | Sequence[int], raws: Sequence[bytes | memoryview]) -> None:
        """Write many raw CDR messages of one topic; ``stamp_ns[i]`` is the log time of ``raws[i]``.

        Much faster than calling :meth:`write_raw` in a loop: mcap records and indexes are built
        with numpy, sqlite3 rows go in with one ``executemany`` (the files are the same).
        """
        self._check_open()
        stamps = np.ascontiguousarray(stamp_ns, dtype=np.int64).reshape(-1)
        if stamps.shape[0] != len(raws):
            msg = f"write_raw_batch got {stamps.shape[0]} stamps for {len(raws)} messages"
            raise BagError(msg)
        if stamps.size and int(stamps.min()) < 0:
            msg = f"log times must be >= 0 ns since the epoch; got {int(stamps.min())} on {topic}"
            raise BagError(msg)
        if topic not in self._topics:
            msg = f"topic {topic} was not added to {self.path}; call add_topic({topic!r}, msgtype) first"
            raise BagError(msg)
        start = 0
        n = len(raws)
        while start < n:
            piece = self._pieces[0]
            stop = n
            if self.max_file_size_bytes is not None:
                # Same split points as write_raw one message at a time: rotate after the message
                # that brings the file to the limit.
                cost = np.cumsum(np.fromiter((len(r) for r in raws[start:]), np.int64, count=n - start) + _RECORD_OVERHEAD_BYTES)
                room = self.max_file_size_bytes - piece.bytes_written
                stop = start + min(int(np.searchsorted(cost, room, side="left")) + 1, n - start)
                piece.bytes_written += int(cost[stop - start - 1])
            _write_batch(piece.writer, piece.conns[topic], stamps[start:stop], raws[start:stop])
            self._message_count += stop - start
            start = stop
            if self.max_file_size_bytes is not None and piece.bytes_written >= self.max_file_size_bytes:
                self._rotate()

    def _check_open(self) -> None:
        if self._closed:
            msg = f"bag {self.path} is already closed; open a new BagSink to write more"
            raise BagError(msg)

    def _close_piece(self) -> None:
        piece = self._pieces.pop()
        piece.writer.close()
        for item in piece.staging.iterdir():
            if item.name != "metadata.yaml":
                item.rename(self.path / item.name)
        self._done.append(piece.staging / "metadata.yaml")

    def _rotate(self) -> None:
        self._close_piece()
        self._open_piece()

    def close(self) -> None:
        """Finish the storage files and write metadata.yaml."""
        if self._closed:
            return
        self._closed = True
        self._close_piece()
        if len(self._done) == 1:
            self._done[0].rename(self.path / "metadata.yaml")
        else:
            _write_merged_metadata(self.path / "metadata.yaml", self._done)
        for meta in self._done:
            if meta.parent.exists():
                shutil.rmtree(meta.parent)

    def abort(self) -> None:
        """Stop without finishing; the partial output directory is removed."""
        self._closed = True
        for piece in self._pieces:
            piece.writer.abort()
        self._pieces = []
        shutil.rmtree(self.path, ignore_errors=True)

    def __enter__(self) -> BagSink:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _write_merged_metadata(target: Path, pieces: Sequence[Path]) -> None:
    """One metadata.yaml for a split bag from the per-file ones rosbags wrote."""
    from ruamel.yaml import YAML

    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    infos = [yaml.load(p.read_text())["rosbag2_bagfile_information"] for p in pieces]
    merged = dict(infos[0])
    merged["relative_file_paths"] = [name for info in infos for name in info["relative_file_paths"]]
    merged["files"] = [f for info in infos for f in info["files"]]
    merged["message_count"] = sum(int(info["message_count"]) for info in infos)
    nonempty = [info for info in infos if info["message_count"]]
    if nonempty:
        start = min(int(i["starting_time"]["nanoseconds_since_epoch"]) for i in nonempty)
        end = max(int(i["starting_time"]["nanoseconds_since_epoch"]) + int(i["duration"]["nanoseconds"]) for i in nonempty)
        merged["starting_time"] = {"nanoseconds_since_epoch": start}
        merged["duration"] = {"nanoseconds": end - start}
    topics = []
    for k, entry in enumerate(infos[0]["topics_with_message_count"]):
        total = sum(int(info["topics_with_message_count"][k]["message_count"]) for info in infos)
        topics.append({**entry, "message_count": total})
    merged["topics_with_message_count"] = topics
    tmp = target.with_suffix(".yaml.tmp")
    with tmp.open("w") as f:
        yaml.dump({"rosbag2_bagfile_information": merged}, f)
    tmp.replace(target)


def write_bag(
    path: str | os.PathLike[str],
    *,
    storage: StorageName = "mcap",
    compression: CompressionName = "none",
    custom_data: Mapping[str, str] | None = None,
    max_file_size_bytes: int | None = None,
) -> BagSink:
    """Start writing a rosbag2 bag at ``path`` (which must not exist); see :class:`BagSink`."""
    return BagSink(
        path,
        storage=storage,
        compression=compression,
        custom_data=custom_data,
        max_file_size_bytes=max_file_size_bytes,
    )


def write_ros1_bag(
    path: str | os.PathLike[str],
    topics: Mapping[str, str],
    messages: Iterable[tuple[str, int, bytes | memoryview]],
    *,
    extra_types: Mapping[str, str] | None = None,
) -> int:
    """Write a ROS 1 bag from ROS 2 CDR messages; returns the number written.

    ``topics`` maps topic -> ROS 2 type name (``sensor_msgs/msg/Imu``); ``messages`` yields
    ``(topic, log_time_ns, raw CDR)``. The bag carries ROS 1 (Noetic) definitions; headers get
    ``seq = 0``. ``extra_types`` adds message types by name -> ``.msg`` text (vendor messages,
    written into the connection headers as rosbag does). Used by the tests of the ROS 1 read path.
    """
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    noetic = get_typestore(Stores.ROS1_NOETIC)
    jazzy_extra: dict[str, object] = {}
    for name, text in (extra_types or {}).items():
        noetic.register(get_types_from_msg(text, name))
        jazzy_extra.update(get_types_from_msg(text, name))
    convert_store = get_typestore(Stores.EMPTY)
    convert_store.register({**noetic.fielddefs, "std_msgs/msg/Header": jazzy_typestore().fielddefs["std_msgs/msg/Header"]})
    out = Path(path)
    if out.exists():
        msg = f"output bag {out} already exists; choose a new path or delete the old bag"
        raise BagError(msg)
    count = 0
    with Writer1(out) as writer:
        conns = {}
        for topic, msgtype in topics.items():
            if msgtype not in noetic.fielddefs:
                msg = f"message type {msgtype!r} has no ROS 1 Noetic definition in rosbags"
                raise BagError(msg)
            conns[topic] = writer.add_connection(topic, msgtype, typestore=noetic)
        for topic, log_time, raw in messages:
            if topic not in conns:
                msg = f"topic {topic} is not in the topics given to write_ros1_bag"
                raise BagError(msg)
            writer.write(conns[topic], int(log_time), convert_store.cdr_to_ros1(raw, topics[topic]))
            count += 1
    return count
