"""Opening a bag and iterating its raw CDR, whatever the format.

:func:`open_bag` accepts a rosbag2 directory (metadata.yaml; sqlite3 or mcap storage; file or
message compression; split into several files), a bare ``.mcap`` or ``.db3`` file, or a ROS 1
``.bag`` file, and returns a :class:`BagSource`. :func:`iter_raw` yields raw little-endian CDR in
log-time order whatever the bag format (ROS 1 messages are converted byte-wise with rosbags'
``ros1_to_cdr``).

Every problem a user can cause (missing path, not a bag, truncated or corrupt file, empty bag,
missing topic) raises :class:`npts_roll.core.errors.BagError` with a one-line message that says
what was wrong and what to do. Errors raised by rosbags while iterating are converted too.

rosbags 0.11.9 quirk worked around here: a rosbag2 directory whose metadata.yaml QoS text
differs from the QoS stored in the storage file (several bags written by rosbag2 itself, e.g. its
``talker`` test bags) yields *zero* messages through ``Reader.messages()``, silently. We ask the
directory reader for the storage files' own connections instead, which yields every message, and
:func:`npts_roll.io.bags.read_imu` checks the count against the metadata.
"""

from __future__ import annotations

import heapq
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Final, NamedTuple

import numpy as np

from npts_roll.core.errors import BagError
from npts_roll.io.cdr import jazzy_typestore
from npts_roll.io.fast_paths import fast_paths_enabled

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator, Mapping
    from types import TracebackType

    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import Connection
    from rosbags.rosbag2 import Reader as Reader2
    from rosbags.typesys.store import Typestore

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
        fast = fast_paths_enabled()
        if fast and self._r2 is not None and isinstance(self._r2.storage, DirectoryReader):
            # Storage-level connections (see the module docstring for why), and a merge across
            # the files of a split bag: rosbags would yield them one after the other. Both use
            # DirectoryReader internals, so only on the rosbags release they were written for.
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
        if not wanted:
            return
        if fast or self._r2 is None:
            yield from self._reader.messages(connections=wanted)
            return
        # Public API only: rosbags yields the files of a split bag one after the other, each in
        # log-time order; a stable sort gives the order of the merge above (file order on ties).
        items = list(self._reader.messages(connections=wanted))
        times = np.fromiter((m[1] for m in items), np.int64, count=len(items))
        if items and bool(np.any(np.diff(times) < 0)):
            items = [items[i] for i in np.argsort(times, kind="stable").tolist()]
        yield from items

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

