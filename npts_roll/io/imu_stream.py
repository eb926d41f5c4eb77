"""Imu topics of a bag read in pieces, so that a recording of any length is read in bounded memory.

:func:`iter_imu_chunks` reads one or more Imu topics (the floor one may be a message path to a
nested Imu) in a single pass over the bag and yields :class:`ImuChunk` pieces, each topic's in
log-time order: the same messages, in the same order, decoded by the same decoder as
:func:`npts_roll.io.bags.read_imu`, which holds a whole topic at once. Every message read is
accepted or counted as rejected by reason; at the end each topic's count is checked against the
bag's metadata, as :func:`~npts_roll.io.bags.read_imu` does.

On indexed mcap storage (the fast path of :mod:`npts_roll.io.mcap_read`) the pieces follow the
file's chunks: chunks whose time ranges overlap are read together and their messages sorted by
log time (stable, so equal times keep storage order), which gives exactly the order of a sort over
the whole topic. Elsewhere rosbags' own log-time-ordered stream is cut every ``chunk_messages``
messages per topic.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from npts_roll.core.errors import BagError
from npts_roll.io.bag_source import BagSource
from npts_roll.io.cdr import ImuBatch, decode_imu_buffer, join_raw
from npts_roll.io.fast_paths import fast_paths_enabled
from npts_roll.io.mcap_read import _mcap_storages, damaged_bag, read_chunk_into, scan_records
from npts_roll.io.message_path import ImuExtractor, ImuPath

if TYPE_CHECKING:
    from collections.abc import Iterator, Mapping, Sequence

    from rosbags.rosbag2.storage_mcap import ChunkInfo, McapReader

#: Messages per topic handed on at a time by the generic (non-mcap) path.
CHUNK_MESSAGES = 1 << 15


@dataclass(frozen=True, eq=False)
class ImuChunk:
    """Consecutive messages of one topic: the decoded ones and the reasons the others were rejected."""

    topic: str
    """The topic as asked for (a message path for a nested Imu)."""
    imu: ImuBatch
    n_read: int
    rejected: dict[str, int] = field(default_factory=dict)


def _decode(
    name: str, buf: bytes | np.ndarray, offsets: np.ndarray, lengths: np.ndarray, pre_rejected: Mapping[int, str]
) -> ImuChunk:
    result = decode_imu_buffer(buf, offsets, lengths)
    counts: dict[str, int] = {}
    for i, reason in zip(result.rejected_index.tolist(), result.rejected_reason, strict=True):
        why = pre_rejected.get(i, reason)
        counts[why] = counts.get(why, 0) + 1
    return ImuChunk(name, result.batch, int(offsets.shape[0]), counts)


def iter_imu_chunks(
    source: BagSource, paths: Sequence[ImuPath], *, chunk_messages: int = CHUNK_MESSAGES
) -> Iterator[ImuChunk]:
    """Every message of the Imu ``paths`` (resolved with :func:`~npts_roll.io.bags.resolve_imu_path`) in pieces.

    Raises :class:`BagError` for damage found while reading and, after the last piece, when a
    topic yielded fewer messages than the bag's metadata lists.
    """
    if chunk_messages < 1:
        raise ValueError(f"chunk_messages must be >= 1, got {chunk_messages}")
    read = dict.fromkeys((str(p) for p in paths), 0)
    plain = [p for p in paths if not p.nested]
    nested = [p for p in paths if p.nested]
    fast = _mcap_plan(source, [p.topic for p in plain]) if plain else None
    if fast is not None:
        for chunk in _iter_mcap(source, fast):
            read[chunk.topic] += chunk.n_read
            yield chunk
        generic = nested
    else:
        generic = list(paths)
    if generic:
        for chunk in _iter_generic(source, generic, chunk_messages):
            read[chunk.topic] += chunk.n_read
            yield chunk
    expected = source.topic_message_counts()
    for p in paths:
        n = read[str(p)]
        if n < expected.get(p.topic, 0):
            msg = (
                f"bag {source.path}: its metadata lists {expected[p.topic]} messages on {p.topic} but only {n} "
                f"could be read; the bag is damaged or its metadata is stale (try `ros2 bag reindex`)"
            )
            raise BagError(msg)


def _iter_generic(source: BagSource, paths: Sequence[ImuPath], chunk_messages: int) -> Iterator[ImuChunk]:
    """rosbags' stream (ROS 1 converted to CDR), cut into pieces per topic; nested Imus extracted."""
    by_topic: dict[str, list[ImuPath]] = {}
    for p in paths:
        by_topic.setdefault(p.topic, []).append(p)
    extractors = {str(p): ImuExtractor(source, p) for p in paths if p.nested}
    pending: dict[str, tuple[list[bytes | memoryview], dict[int, str]]] = {str(p): ([], {}) for p in paths}

    def flush(name: str) -> ImuChunk:
        raws, pre = pending[name]
        pending[name] = ([], {})
        buf, offsets, lengths = join_raw(raws)
        return _decode(name, buf, offsets, lengths, pre)

    for topic, _msgtype, _log_time, raw, error in source._messages(set(by_topic)):
        for p in by_topic[topic]:
            name = str(p)
            raws, pre = pending[name]
            if error is not None:
                pre[len(raws)] = error
                raws.append(b"")
            elif p.nested:
                got = extractors[name].extract(raw)
                if isinstance(got, str):
                    pre[len(raws)] = got
                    raws.append(b"")
                else:
                    raws.append(got)
            else:
                raws.append(raw)
            if len(raws) >= chunk_messages:
                yield flush(name)
    for name, (raws, _) in pending.items():
        if raws:
            yield flush(name)


@dataclass(frozen=True)
class _McapChunk:
    storage: int
    info: ChunkInfo
    start_ns: int
    end_ns: int


#: The mcap storages, and per topic its wanted-channel mask in each storage and its chunk groups.
_Plan = tuple["list[McapReader]", dict[str, tuple[list[np.ndarray], list[list["_McapChunk"]]]]]


def _mcap_plan(source: BagSource, topics: Sequence[str]) -> _Plan | None:
    """How to read ``topics`` chunk group by chunk group; None when the generic path must."""
    if not fast_paths_enabled():
        return None
    storages = _mcap_storages(source)
    if storages is None:
        return None
    plan: dict[str, tuple[list[np.ndarray], list[list[_McapChunk]]]] = {}
    for topic in topics:
        masks: list[np.ndarray] = []
        chunks: list[_McapChunk] = []
        for k, st in enumerate(storages):
            ids = [c.id for c in st.connections if c.topic == topic]
            mask = np.zeros(1 << 16, np.uint8)
            mask[ids] = 1
            masks.append(mask)
            if not ids:
                continue
            if not st.chunks:
                return None  # unchunked or unindexed file: rosbags scans it
            for info in sorted(st.chunks, key=lambda c: c.chunk_start_offset):
                # A chunk without message indexes may hold anything, so only skip indexed ones.
                if not info.message_index_offsets or any(info.channel_count.get(i, 0) for i in ids):
                    start, end = _topic_times(st, info, ids)
                    chunks.append(_McapChunk(k, info, start, end))
        plan[topic] = (masks, _groups(chunks))
    return storages, plan


def _topic_times(st: McapReader, info: ChunkInfo, ids: list[int]) -> tuple[int, int]:
    """Earliest and latest log time of the topic's messages in a chunk, from its message indexes.

    A chunk's own range covers every channel in it, so one that holds the end of one topic and the
    start of the next spans the whole record; the topic's own range keeps the groups small. Without
    indexes the chunk's range (a bound, not the exact range) is used.
    """
    bio = st.bio
    lo: int | None = None
    hi: int | None = None
    if bio is not None and info.message_index_offsets:
        for cid in ids:
            offset = info.message_index_offsets.get(cid)
            if offset is None:
                continue
            # MessageIndex record (op 0x07): opcode, u64 length, u16 channel, u32 records length, then
            # (u64 log time, u64 offset) pairs.
            _ = bio.seek(offset)
            head = bio.read(15)
            if len(head) < 15 or head[0] != 0x07:
                return int(info.message_start_time), int(info.message_end_time)
            n_bytes = int.from_bytes(head[11:15], "little")
            pairs = np.frombuffer(bio.read(n_bytes), "<u8")
            if pairs.size < 2 or pairs.size % 2:
                continue
            times = pairs[0::2].astype(np.int64)
            t_lo, t_hi = int(times.min()), int(times.max())
            lo = t_lo if lo is None else min(lo, t_lo)
            hi = t_hi if hi is None else max(hi, t_hi)
    if lo is None or hi is None:
        return int(info.message_start_time), int(info.message_end_time)
    return lo, hi


def _groups(chunks: list[_McapChunk]) -> list[list[_McapChunk]]:
    """A topic's chunks in groups whose time ranges touch, the groups in time order, storage order within.

    A stable sort of each group's messages by log time then gives the order of a stable sort over
    the whole topic (storage order on equal times). A topic is read chunk by chunk in any bag
    whose chunks of that topic follow one another in time, however its topics were interleaved.
    """
    ordered = sorted(chunks, key=lambda c: c.start_ns)
    groups: list[list[_McapChunk]] = []
    group_end = -1
    for c in ordered:
        if groups and c.start_ns <= group_end:
            groups[-1].append(c)
            group_end = max(group_end, c.end_ns)
        else:
            groups.append([c])
            group_end = c.end_ns
    order = {id(c): i for i, c in enumerate(chunks)}
    return [sorted(g, key=lambda c: order[id(c)]) for g in groups]


def _iter_mcap(source: BagSource, plan: _Plan) -> Iterator[ImuChunk]:
    storages, topics = plan
    for topic, (per_storage, groups) in topics.items():
        yield from _iter_mcap_topic(source, storages, topic, per_storage, groups)


def _iter_mcap_topic(
    source: BagSource, storages: list[McapReader], topic: str, per_storage: list[np.ndarray],
    groups: list[list[_McapChunk]],
) -> Iterator[ImuChunk]:
    from rosbags.rosbag2.storage_mcap import decompress

    for group in groups:
        total = sum(int(c.info.uncompressed_size) for c in group)
        buf = np.empty(total, np.uint8)
        view = buf.data
        spans: list[tuple[int, int, int]] = []  # (storage, start, end) in buf
        pos = 0
        with damaged_bag(source, topic):
            for c in group:
                info = c.info
                st = storages[c.storage]
                bio = st.bio
                assert bio is not None
                size = read_chunk_into(bio, info, view, pos, path=st.path, decompress=decompress)
                spans.append((c.storage, pos, pos + size))
                pos += size
        cap = total // 31 + 1  # the 31-byte minimum size of a message record
        off = np.empty(cap, np.int64)
        lens = np.empty(cap, np.int64)
        times = np.empty(cap, np.int64)
        n = 0
        with damaged_bag(source, topic):
            for k, lo, hi in spans:
                n = scan_records(buf, lo, hi, per_storage[k], off, lens, times, n, chunk="a chunk")
        if n == 0:
            continue
        off, lens, times = off[:n], lens[:n], times[:n]
        if n > 1 and np.any(np.diff(times) < 0):
            order = np.argsort(times, kind="stable")
            off, lens = off[order], lens[order]
        yield _decode(topic, buf, off, lens, {})
