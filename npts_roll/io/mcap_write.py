"""Fast write path for mcap storage: whole batches of one topic into rosbags' mcap writer.

The writer subclasses rosbags 0.11.9's ``McapWriter`` and fills its pending chunk and chunk index
itself, so the file is byte for byte the one rosbags writes message by message; it is used only
where :func:`npts_roll.io.fast_paths.fast_paths_enabled` says so. MCAP record layout:
https://mcap.dev/spec (Message, op 0x05; Chunk, op 0x06; MessageIndex, op 0x07).
"""

from __future__ import annotations

from collections import defaultdict
from functools import lru_cache
from typing import TYPE_CHECKING, Final, cast

import numpy as np
from numba import njit

from npts_roll.io.cdr_encode import PackedMessages

if TYPE_CHECKING:
    from rosbags.interfaces import Connection
    from rosbags.rosbag2 import Writer as Writer2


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


def _u64(value: int) -> bytes:
    return value.to_bytes(8, "little")


def _mcap_string(text: str) -> bytes:
    data = text.encode()
    return len(data).to_bytes(4, "little") + data


@lru_cache(maxsize=1)
def batch_writer_class() -> type[Writer2]:
    """rosbags' rosbag2 Writer with an mcap storage writer that also takes whole batches.

    Built on first use so that importing this module does not import rosbags' writer. Only for
    the rosbags release :mod:`npts_roll.io.fast_paths` names: it fills ``McapWriter.chunk`` and
    replaces ``close_chunk``, neither of which is public API.
    """
    from io import BytesIO

    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.rosbag2.storage_mcap import McapWriter, PendingChunk, write_record, write_uint16, write_uint32, write_uint64
    from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer

    class BatchMcapWriter(McapWriter):
        """Writes the same file layout as rosbags' McapWriter; records and chunk indexes built with numpy."""

        def write_batch(self, connection: Connection, times: np.ndarray, msgs: PackedMessages) -> None:
            n = len(msgs)
            if n == 0:
                return
            sizes = msgs.lengths + 31
            ends = np.cumsum(sizes)
            starts = ends - sizes
            cid = connection.id
            data = msgs.data
            # Records are built one chunk at a time in a reused buffer: no whole-bag copies.
            scratch = np.empty(_CHUNK_BYTES + int(sizes.max()), np.uint8)
            i = 0
            while i < n:
                chunk = self.chunk
                pos0 = chunk.bio.tell()
                # rosbags closes the chunk after the message that takes it past 1 MiB: take that
                # message too, then close.
                k = min(int(np.searchsorted(ends, starts[i] + _CHUNK_BYTES - pos0, side="right")) + 1, n)
                seg_bytes = int(ends[k - 1] - starts[i])
                if seg_bytes > scratch.shape[0]:  # one record bigger than a chunk
                    scratch = np.empty(seg_bytes, np.uint8)
                rec_off = np.empty(k - i, np.int64)
                seg_times = times[i:k]
                _build_mcap_records(data, msgs.offsets[i:k], msgs.lengths[i:k], seg_times, cid, scratch, rec_off)
                # Into the chunk's own index list, so index order is insertion order as in rosbags.
                entries = cast("list[object]", chunk.msgs[cid])
                entries.append(np.stack([seg_times, rec_off + pos0], axis=1))
                t_min, t_max = int(seg_times.min()), int(seg_times.max())
                chunk.message_start_time = min(chunk.message_start_time, t_min)
                chunk.message_end_time = max(chunk.message_end_time, t_max)
                self.message_start_time = min(self.message_start_time, t_min)
                self.message_end_time = max(self.message_end_time, t_max)
                self.channel_stats[cid] += k - i
                if pos0 + seg_bytes > _CHUNK_BYTES:
                    self._write_chunk(scratch[:seg_bytes].data if pos0 == 0 else None, scratch[:seg_bytes].data)
                else:
                    _ = chunk.bio.write(scratch[:seg_bytes].data)
                i = k

        def close_chunk(self) -> None:
            """rosbags' close_chunk, with the per-message index written from arrays."""
            self._write_chunk(None, None)

        def _write_chunk(self, whole: memoryview | None, tail: memoryview | None) -> None:
            """Close the pending chunk; ``whole`` is its entire content when the chunk buffer is empty,
            else ``tail`` (if any) is appended to the chunk buffer first. No record is copied twice."""
            chunk = self.chunk
            if whole is None and tail is not None:
                _ = chunk.bio.write(tail)
            with chunk.bio.getbuffer() if whole is None else whole as payload:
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

                size = payload.nbytes
                # Identity (the view itself, typed bytes by rosbags) or zstd.compress, which takes any buffer.
                compressed = self.compressor(cast("bytes", payload))
                head = b"".join(
                    (
                        _u64(chunk.message_start_time),
                        _u64(chunk.message_end_time),
                        _u64(size),
                        b"\x00\x00\x00\x00",  # uncompressed_crc 0: not computed, as rosbags
                        _mcap_string(self.compression),
                        _u64(len(compressed)),
                    )
                )
                chunk_start = self.bio.tell()
                # write_record(bio, 0x06, rec) with rec = head + compressed, without building rec.
                _ = self.bio.write(b"\x06" + _u64(len(head) + len(compressed)) + head)
                _ = self.bio.write(compressed)
                compressed_size = len(compressed)
                del compressed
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
            _ = rec.write(_mcap_string(self.compression))
            write_uint64(rec, compressed_size)
            write_uint64(rec, size)
            self.chunks.append(rec)

            self.chunk = PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))

    class BatchWriter(Writer2):
        STORAGE_PLUGINS = {StoragePlugin.SQLITE3: Sqlite3Writer, StoragePlugin.MCAP: BatchMcapWriter}  # noqa: RUF012

    return BatchWriter
