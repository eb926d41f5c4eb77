"""Fast read path for mcap storage: read the chunks rosbags indexed, scan their records in one loop.

It reaches into rosbags 0.11.9's ``McapReader`` (its open file, its chunk index and its
``decompress``), so it runs only where :func:`npts_roll.io.fast_paths.fast_paths_enabled` says
so; :func:`read_topic_mcap` returns None otherwise and the caller takes rosbags' public
iteration. MCAP record layout: https://mcap.dev/spec (Message, op 0x05; Chunk, op 0x06).
"""

from __future__ import annotations

import zlib
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from numba import njit

from npts_roll.core.errors import BagError
from npts_roll.io.bag_source import BagSource, _detail, _read_hint
from npts_roll.io.fast_paths import fast_paths_enabled

if TYPE_CHECKING:
    from collections.abc import Iterator
    from io import BufferedReader

    from rosbags.rosbag2.storage_mcap import McapReader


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


@contextmanager
def damaged_bag(source: BagSource, topic: str) -> Iterator[None]:
    """Errors of reading ``topic``'s chunks from ``source`` as one BagError that names the bag as damaged.

    A :class:`BagError` raised inside (a chunk cut short, failing its checksum, a malformed
    record) keeps its own words; any other error (decompression, I/O on a damaged file) is named
    with its detail. Either way the message ends with what to do about it (``_read_hint``).
    """
    try:
        yield
    except BagError as err:
        msg = f"bag {source.path} is damaged: {err}; {_read_hint(source.path, '')}"
        raise BagError(msg) from err
    except Exception as err:  # decompression and I/O errors on a damaged file
        detail = _detail(err)
        msg = f"bag {source.path} is damaged: reading {topic} failed ({detail}); {_read_hint(source.path, detail)}"
        raise BagError(msg) from err


def scan_records(
    buf: np.ndarray, start: int, end: int, wanted: np.ndarray, out_off: np.ndarray, out_len: np.ndarray,
    out_time: np.ndarray, n: int, *, chunk: str,
) -> int:
    """:func:`_scan_mcap_records`, raising :class:`BagError` ("``chunk`` holds a malformed record") where it fails.

    Called inside :func:`damaged_bag`, which names the bag as damaged and says what to do.
    """
    n = int(_scan_mcap_records(buf, start, end, wanted, out_off, out_len, out_time, n))
    if n < 0:
        raise BagError(f"{chunk} holds a malformed record")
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


def read_topic_mcap(source: BagSource, topic: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """(buffer, offsets, lengths, log times) of every message on ``topic``, file by file in log-time order.

    Returns None (use the generic path) unless every storage file is an indexed mcap and the
    installed rosbags is the one these internals were written for.
    """
    if not fast_paths_enabled():
        return None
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
    with damaged_bag(source, topic):
        for st, ids, chunks in plans:
            wanted = np.zeros(1 << 16, np.uint8)
            wanted[ids] = 1
            bio = st.bio
            assert bio is not None
            for c in chunks:
                size = read_chunk_into(bio, c, view, pos, path=st.path, decompress=decompress)
                n = scan_records(buf, pos, pos + size, wanted, off, lens, times, n,
                                 chunk=f"chunk at byte {c.chunk_start_offset} of {st.path}")
                pos += size
    off, lens, times = off[:n], lens[:n], times[:n]
    # Log-time order across chunks and files; a stable sort keeps storage order for equal times.
    if n > 1 and np.any(np.diff(times) < 0):
        order = np.argsort(times, kind="stable")
        return buf, off[order], lens[order], times[order]
    return buf, off.copy(), lens.copy(), times.copy()


def read_chunk_into(bio: Any, info: Any, view: memoryview, pos: int, *, path: object, decompress: Any) -> int:
    """One mcap chunk's records (``info``: rosbags' chunk info) into ``view[pos:]``; returns their size.

    The chunk record is opcode (1) + length (8), then message start/end times (16), the
    uncompressed size (8) and CRC (4), the compression string and the records (the mcap
    specification, "Chunk"). A checksum that does not match, or a chunk cut short, is a BagError.
    """
    size = int(info.uncompressed_size)
    _ = bio.seek(info.chunk_start_offset + 9 + 24)
    crc = int.from_bytes(bio.read(4), "little")
    _ = bio.seek(info.chunk_start_offset + 9 + 40 + len(info.compression))
    if info.compression:
        data = bio.read(info.compressed_size)
        got = len(data)
        if got == info.compressed_size:
            view[pos : pos + size] = decompress(data, info.compression, size, crc)
    else:
        got = cast("BufferedReader", bio).readinto(view[pos : pos + size]) if size == info.compressed_size else -1
        if crc and got == size and zlib.crc32(view[pos : pos + size]) != crc:
            raise BagError(f"chunk at byte {info.chunk_start_offset} of {path} fails its checksum")
    if got != info.compressed_size:
        raise BagError(f"chunk at byte {info.chunk_start_offset} of {path} is cut short")
    return size
